//! Tile buffers and the film that merges them.
//!
//! Every sample's radiance is turned into fixed-point integers
//! ([`FIXED_ONE`] per unit of radiance) before it is summed. Integer addition
//! is associative, so a pixel's sum is the same whatever splits the samples
//! into tiles and passes and in whatever order the pieces arrive: a farm's
//! image is byte-identical to a local one (DESIGN.md section 3). A non-finite
//! sample contributes zero but is counted and reported; so is a clipped one,
//! which contributes its channels saturated at [`CLIP_RADIANCE`].

use std::fmt;

use thiserror::Error;

/// Fixed-point scale of accumulated radiance: 2^32 per unit.
pub const FIXED_FRAC_BITS: u32 = 32;
pub const FIXED_ONE: f64 = (1u64 << FIXED_FRAC_BITS) as f64;
/// The radiance at which a sample's channel saturates the i64 of
/// [`to_fixed`]: 2^63 / [`FIXED_ONE`] = 2^31.
pub const CLIP_RADIANCE: f64 = (1u64 << (63 - FIXED_FRAC_BITS)) as f64;

/// A pixel rectangle, half-open: `x0 <= x < x1`, `y0 <= y < y1`, with `y`
/// growing downwards from the top row of the image.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
pub struct Rect {
    pub x0: u32,
    pub y0: u32,
    pub x1: u32,
    pub y1: u32,
}

impl Rect {
    pub fn new(x0: u32, y0: u32, x1: u32, y1: u32) -> Rect {
        Rect { x0, y0, x1, y1 }
    }
    pub fn width(&self) -> u32 {
        self.x1.saturating_sub(self.x0)
    }
    pub fn height(&self) -> u32 {
        self.y1.saturating_sub(self.y0)
    }
    pub fn area(&self) -> usize {
        self.width() as usize * self.height() as usize
    }
    /// Whether the rectangle is non-empty and inside a `w x h` frame.
    pub fn in_frame(&self, w: u32, h: u32) -> bool {
        self.x0 < self.x1 && self.y0 < self.y1 && self.x1 <= w && self.y1 <= h
    }
    /// Splits a `width x height` frame into tiles of `tile` pixels, row-major.
    pub fn tiles(width: u32, height: u32, tile: u32) -> Vec<Rect> {
        let tile = tile.max(1);
        let mut out = Vec::new();
        for y0 in (0..height).step_by(tile as usize) {
            for x0 in (0..width).step_by(tile as usize) {
                out.push(Rect::new(
                    x0,
                    y0,
                    (x0 + tile).min(width),
                    (y0 + tile).min(height),
                ));
            }
        }
        out
    }
}

impl fmt::Display for Rect {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{},{})x[{},{})", self.x0, self.x1, self.y0, self.y1)
    }
}

/// One sample's fixed-point value: `(c * FIXED_ONE).round() as i64` (half
/// away from zero, saturating at the i64 range, i.e. radiance 2^31 per
/// channel per sample), computed without the library calls behind `round`,
/// which were about a tenth of a sample's instructions on
/// `scenes/spheres.obj`.
#[inline]
pub fn to_fixed(c: f64) -> i64 {
    let y = c * FIXED_ONE;
    if y.abs() < (1u64 << 62) as f64 {
        // Below 2^62 truncation fits an i64 (one instruction) and is exact,
        // and so is the fraction `y - t` (Sterbenz; 0 once |y| >= 2^52).
        let t = y as i64;
        let frac = y - t as f64;
        // Branch-free: the fraction is random, and a branch on it was a
        // third of the tracer's mispredictions.
        t + i64::from(frac >= 0.5) - i64::from(frac <= -0.5)
    } else {
        // Past 2^62 every f64 is an integer; `as` saturates.
        y as i64
    }
}

/// Whether `to_fixed(c)` saturated: `c * FIXED_ONE` (exact, a power of two)
/// is outside the i64 range, whose low end -2^63 is itself exact.
#[inline]
fn saturates(c: f64) -> bool {
    let end = (1u64 << 63) as f64;
    !(-end..end).contains(&(c * FIXED_ONE))
}

/// What [`PixelSum::add_sample`] did with a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Added {
    /// Every channel summed as it is (rounded to the fixed point).
    Exact,
    /// Summed, but a channel saturated at [`CLIP_RADIANCE`] in magnitude.
    Clipped,
    /// NaN or infinite: counted in the pixel's samples, adds zero.
    NonFinite,
}

/// One accumulated pixel: fixed-point sums per channel and the sample count.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PixelSum {
    pub sum: [i128; 3],
    pub count: u32,
}

impl PixelSum {
    /// Adds one sample. Non-finite samples are counted but add zero, and
    /// clipped ones add their saturated value; the caller reports both.
    #[inline]
    pub fn add_sample(&mut self, rgb: [f64; 3]) -> Added {
        self.count += 1;
        // The test the finite check was, with a lower bound: below it a
        // channel is finite and never saturates, so the common case costs
        // what it did (no clipping check per sample).
        let mut added = Added::Exact;
        if !rgb.iter().all(|c| c.abs() < CLIP_RADIANCE) {
            added = Self::unusual(rgb);
            if added == Added::NonFinite {
                return added;
            }
        }
        // Each term is below 2^63 in magnitude and a pixel holds at most
        // u32::MAX samples, so the sum stays below 2^95: no overflow, and
        // no saturating arithmetic in the innermost loop. (Merging peers'
        // sums, which may be anything, saturates.)
        for (s, c) in self.sum.iter_mut().zip(rgb) {
            *s += i128::from(to_fixed(c));
        }
        added
    }

    /// A sample with a channel at or past [`CLIP_RADIANCE`] in magnitude, or
    /// not finite: which of the two (-2^31 exactly still fits).
    #[cold]
    fn unusual(rgb: [f64; 3]) -> Added {
        if !rgb.iter().all(|c| c.is_finite()) {
            Added::NonFinite
        } else if rgb.iter().any(|&c| saturates(c)) {
            Added::Clipped
        } else {
            Added::Exact
        }
    }

    #[inline]
    pub fn merge(&mut self, other: &PixelSum) {
        for (a, b) in self.sum.iter_mut().zip(other.sum) {
            *a = a.saturating_add(b);
        }
        self.count = self.count.saturating_add(other.count);
    }

    /// Mean radiance, or `None` where no sample landed.
    pub fn mean(&self) -> Option<[f32; 3]> {
        if self.count == 0 {
            return None;
        }
        let n = f64::from(self.count);
        Some(self.sum.map(|s| (s as f64 / FIXED_ONE / n) as f32))
    }
}

/// A sample whose radiance was NaN or infinite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct NonFinite {
    pub x: u32,
    pub y: u32,
    pub sample: u32,
}

/// How many non-finite samples are listed (the first in frame order: by
/// row, then column, then sample index); all are counted. A scene that is
/// NaN everywhere would otherwise list every sample: 12 bytes each, in
/// memory and on the wire.
pub const NON_FINITE_LISTED: usize = 16;

/// The non-finite samples of a tile or a frame: all counted, the first
/// [`NON_FINITE_LISTED`] listed (more only in what older versions stored).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct NonFiniteSamples {
    pub first: Vec<NonFinite>,
    /// At least `first.len()`.
    pub count: u64,
}

impl NonFiniteSamples {
    pub fn note(&mut self, n: NonFinite) {
        self.count += 1;
        if self.first.len() < NON_FINITE_LISTED {
            self.first.push(n);
        }
    }

    /// Adds the samples of another part of the frame. The list keeps the
    /// first of both in frame order, so a frame's list is the same whatever
    /// order its parts are added in (a farm's units arrive as they finish,
    /// and after a restart come back folded first): each part's list is its
    /// own first in frame order, as a tile notes them (row by row, samples
    /// innermost), and the first of a union are among the first of its
    /// parts.
    pub fn extend(&mut self, other: &NonFiniteSamples) {
        self.count = self.count.saturating_add(other.count);
        self.first.extend_from_slice(&other.first);
        self.first.sort_unstable_by_key(|n| (n.y, n.x, n.sample));
        self.first.truncate(NON_FINITE_LISTED);
    }
}

/// The result of one work unit: a rectangle of pixel sums over a range of
/// sample indices.
#[derive(Debug, Clone, PartialEq)]
pub struct TileBuffer {
    pub rect: Rect,
    /// Row-major over `rect`.
    pub pixels: Vec<PixelSum>,
    pub non_finite: NonFiniteSamples,
    /// Samples added with a channel saturated ([`Added::Clipped`]).
    pub clipped: u64,
    /// Rays traced while rendering this buffer (camera, bounce, shadow).
    pub rays: u64,
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum DecodeError {
    #[error("result body is {got} bytes, expected {expected}")]
    Length { expected: usize, got: usize },
    #[error("result body has a bad header")]
    Header,
    /// A PFT2 number that is cut short, not in its shortest form, or too
    /// wide for its field.
    #[error("result body has a malformed number at byte {at}")]
    Number { at: usize },
}

/// The wire formats of a [`TileBuffer`]. All start with a header of magic,
/// rect as four u32, rays as u64 and the length of the non-finite list as
/// u32 (all little-endian; `PFT3` adds the count of all non-finite samples
/// as u64, `PFT4` then the count of clipped samples as u64) and end with
/// the listed non-finite samples, three u32 each; they differ in how the
/// pixels between are written. [`TileBuffer::encode`] writes `PFT4`;
/// `PFT1` to `PFT3` are read because older versions wrote them (stored
/// units and films), and read as no clipped samples (those versions did not
/// count them). `PFT1` and `PFT2` have no room for a count beyond the list:
/// written from a buffer that counts more than it lists, they lose the
/// difference; all but `PFT4` lose the clipped count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TileEncoding {
    /// `PFT1`: per pixel three i128 sums and a u32 count, fixed width (52
    /// bytes a pixel).
    Fixed,
    /// `PFT2`: per pixel the count as an unsigned LEB128 varint, then each
    /// of the three sums zigzag-mapped to u128 and written as a length byte
    /// `n` (0..=16) and its low `n` bytes, little-endian; every number in its
    /// shortest form (no high zero byte, zero as `n = 0`). A unit's sums are
    /// below 2^95 in magnitude and a 64-sample sum of radiance near 1 takes
    /// 5 bytes, so a pixel is about 19 bytes instead of 52. A length byte
    /// rather than LEB128 for the sums: decoding is a bounds check and a
    /// copy instead of a loop over 7-bit groups of a u128 (under callgrind,
    /// a quarter of LEB128's instructions to decode).
    Compact,
    /// `PFT3`: `PFT2`'s pixels, and the header's count of all non-finite
    /// samples, so a unit that is NaN everywhere is 16 list entries and a
    /// number, not 12 bytes a sample.
    Counted,
    /// `PFT4`: `PFT3` and the header's count of clipped samples.
    Clipped,
}

impl TileEncoding {
    /// Header bytes: magic, rect, rays, the non-finite list's length, and
    /// the counts the format has.
    fn header_bytes(self) -> usize {
        match self {
            TileEncoding::Fixed | TileEncoding::Compact => HEADER_BYTES,
            TileEncoding::Counted => HEADER_BYTES + 8,
            TileEncoding::Clipped => HEADER_BYTES + 16,
        }
    }
}

const MAGIC_V1: &[u8; 4] = b"PFT1";
const MAGIC_V2: &[u8; 4] = b"PFT2";
const MAGIC_V3: &[u8; 4] = b"PFT3";
const MAGIC_V4: &[u8; 4] = b"PFT4";
/// Magic, rect, rays, length of the non-finite list (`PFT1`, `PFT2`).
const HEADER_BYTES: usize = 4 + 16 + 8 + 4;
const PIXEL_BYTES: usize = 3 * 16 + 4;
const NON_FINITE_BYTES: usize = 12;
/// The fewest bytes a PFT2 pixel takes: a count byte and three length bytes.
const MIN_PIXEL_BYTES_V2: usize = 4;
/// The most: a 5-byte count and three 17-byte sums.
const MAX_PIXEL_BYTES_V2: usize = 5 + 3 * 17;

/// Zigzag: small magnitudes of either sign become small unsigned numbers.
#[inline]
fn zigzag(v: i128) -> u128 {
    ((v << 1) ^ (v >> 127)) as u128
}

#[inline]
fn unzigzag(u: u128) -> i128 {
    ((u >> 1) as i128) ^ -((u & 1) as i128)
}

/// Writes `v` as LEB128 at the start of `out` (room for 5 bytes); returns
/// the bytes written.
#[inline]
fn put_varint(out: &mut [u8], mut v: u32) -> usize {
    let mut n = 0;
    while v >= 0x80 {
        out[n] = v as u8 | 0x80;
        v >>= 7;
        n += 1;
    }
    out[n] = v as u8;
    n + 1
}

#[inline]
fn varint_len(v: u32) -> usize {
    // Bits used, seven a byte; zero still takes one byte.
    (32 - v.leading_zeros() as usize).div_ceil(7).max(1)
}

/// Bytes of a PFT2 sum after its length byte: the fewest that hold `z`.
#[inline]
fn sum_len(z: u128) -> usize {
    16 - z.leading_zeros() as usize / 8
}

/// Writes a PFT2 sum at the start of `out` (room for 17 bytes); returns the
/// bytes written.
#[inline]
fn put_sum(out: &mut [u8], s: i128) -> usize {
    let z = zigzag(s);
    let n = sum_len(z);
    out[0] = n as u8;
    out[1..1 + n].copy_from_slice(&z.to_le_bytes()[..n]);
    1 + n
}

/// Reads a u32 LEB128 varint at `*i`, advancing `*i`. Only the shortest
/// form is accepted (no trailing zero byte), so every value has exactly
/// one encoding and decode-then-encode gives back the body; a number past
/// 32 bits is refused, never truncated.
#[inline]
fn get_varint(bytes: &[u8], i: &mut usize) -> Result<u32, DecodeError> {
    let at = *i;
    let bad = || DecodeError::Number { at };
    let mut v = 0u32;
    let mut shift = 0u32;
    loop {
        let b = *bytes.get(*i).ok_or_else(bad)?;
        *i += 1;
        let low = u32::from(b & 0x7f);
        // The fifth byte holds the top 4 bits.
        if shift == 28 && (low >> 4 != 0 || b & 0x80 != 0) {
            return Err(bad());
        }
        v |= low << shift;
        if b & 0x80 == 0 {
            if b == 0 && shift > 0 {
                return Err(bad());
            }
            return Ok(v);
        }
        shift += 7;
    }
}

/// Reads a PFT2 sum (length byte, then that many bytes) at `*i`.
#[inline]
fn get_sum(bytes: &[u8], i: &mut usize) -> Result<i128, DecodeError> {
    let at = *i;
    let bad = || DecodeError::Number { at };
    let n = usize::from(*bytes.get(at).ok_or_else(bad)?);
    let digits = bytes.get(at + 1..at + 1 + n).ok_or_else(bad)?;
    let mut b = [0u8; 16];
    // More than 16 bytes has no room in a u128.
    b.get_mut(..n).ok_or_else(bad)?.copy_from_slice(digits);
    if n > 0 && digits[n - 1] == 0 {
        return Err(bad());
    }
    *i += 1 + n;
    Ok(unzigzag(u128::from_le_bytes(b)))
}

impl TileBuffer {
    pub fn new(rect: Rect) -> TileBuffer {
        TileBuffer {
            rect,
            pixels: vec![PixelSum::default(); rect.area()],
            non_finite: NonFiniteSamples::default(),
            clipped: 0,
            rays: 0,
        }
    }

    /// The most bytes [`encode`] gives for a buffer over `rect` that lists
    /// `non_finite` samples (every pixel at its widest), and more than any
    /// `PFT1` or `PFT2` body of that buffer, so receivers may refuse any
    /// longer body unread. Saturates: `decode` is given any rectangle, and
    /// no body is `usize::MAX` bytes long, so an absurd one ends in a length
    /// error.
    ///
    /// [`encode`]: TileBuffer::encode
    pub fn encoded_len(rect: Rect, non_finite: usize) -> usize {
        rect.area()
            .saturating_mul(MAX_PIXEL_BYTES_V2)
            .saturating_add(non_finite.saturating_mul(NON_FINITE_BYTES))
            .saturating_add(TileEncoding::Clipped.header_bytes())
    }

    /// The encoding peers exchange and the store keeps (`PFT4`).
    pub fn encode(&self) -> Vec<u8> {
        self.encode_as(TileEncoding::Clipped)
    }

    /// Little-endian binary encoding in the given format (see
    /// [`TileEncoding`]).
    pub fn encode_as(&self, encoding: TileEncoding) -> Vec<u8> {
        TileView {
            rect: self.rect,
            pixels: &self.pixels,
            non_finite: &self.non_finite,
            clipped: self.clipped,
            rays: self.rays,
        }
        .encode_as(encoding)
    }

    /// Decodes a buffer in either format that must cover exactly `expected`
    /// (a peer's body is never trusted to name its own rectangle). Every
    /// byte must be used; nothing is allocated beyond what the body's
    /// length can fill.
    pub fn decode(bytes: &[u8], expected: Rect) -> Result<TileBuffer, DecodeError> {
        let encoding = match bytes.get(..4) {
            Some(m) if m == MAGIC_V1 => TileEncoding::Fixed,
            Some(m) if m == MAGIC_V2 => TileEncoding::Compact,
            Some(m) if m == MAGIC_V3 => TileEncoding::Counted,
            Some(m) if m == MAGIC_V4 => TileEncoding::Clipped,
            _ => return Err(DecodeError::Header),
        };
        let header = encoding.header_bytes();
        if bytes.len() < header {
            return Err(DecodeError::Header);
        }
        let u32_at = |i: usize| {
            let mut b = [0u8; 4];
            b.copy_from_slice(&bytes[i..i + 4]);
            u32::from_le_bytes(b)
        };
        let rect = Rect::new(u32_at(4), u32_at(8), u32_at(12), u32_at(16));
        if rect != expected {
            return Err(DecodeError::Header);
        }
        let u64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[i..i + 8]);
            u64::from_le_bytes(b)
        };
        let rays = u64_at(20);
        let nf = u32_at(28) as usize;
        let count = match encoding {
            TileEncoding::Fixed | TileEncoding::Compact => nf as u64,
            TileEncoding::Counted | TileEncoding::Clipped => u64_at(32),
        };
        let clipped = match encoding {
            TileEncoding::Clipped => u64_at(40),
            _ => 0,
        };
        if count < nf as u64 {
            return Err(DecodeError::Header);
        }
        let tail = nf.saturating_mul(NON_FINITE_BYTES);
        // The shortest body these counts allow; checked before allocating,
        // so a huge rectangle or count costs nothing.
        let least = match encoding {
            TileEncoding::Fixed => rect.area().saturating_mul(PIXEL_BYTES),
            TileEncoding::Compact | TileEncoding::Counted | TileEncoding::Clipped => {
                rect.area().saturating_mul(MIN_PIXEL_BYTES_V2)
            }
        }
        .saturating_add(tail)
        .saturating_add(header);
        let length_error = |expected: usize| DecodeError::Length {
            expected,
            got: bytes.len(),
        };
        if bytes.len() < least || (encoding == TileEncoding::Fixed && bytes.len() != least) {
            return Err(length_error(least));
        }
        let mut pixels = Vec::with_capacity(rect.area());
        let mut i = header;
        match encoding {
            TileEncoding::Fixed => {
                for _ in 0..rect.area() {
                    let mut sum = [0i128; 3];
                    for s in &mut sum {
                        let mut b = [0u8; 16];
                        b.copy_from_slice(&bytes[i..i + 16]);
                        *s = i128::from_le_bytes(b);
                        i += 16;
                    }
                    let count = u32_at(i);
                    i += 4;
                    pixels.push(PixelSum { sum, count });
                }
            }
            TileEncoding::Compact | TileEncoding::Counted | TileEncoding::Clipped => {
                // The non-finite list is fixed-width at the end: pixels may
                // not run into it.
                let pixel_bytes = &bytes[..bytes.len() - tail];
                for _ in 0..rect.area() {
                    let count = get_varint(pixel_bytes, &mut i)?;
                    let mut sum = [0i128; 3];
                    for s in &mut sum {
                        *s = get_sum(pixel_bytes, &mut i)?;
                    }
                    pixels.push(PixelSum { sum, count });
                }
                if i != pixel_bytes.len() {
                    return Err(length_error(i + tail));
                }
            }
        }
        let mut first = Vec::with_capacity(nf);
        for _ in 0..nf {
            let nfs = NonFinite {
                x: u32_at(i),
                y: u32_at(i + 4),
                sample: u32_at(i + 8),
            };
            i += NON_FINITE_BYTES;
            if nfs.x < rect.x0 || nfs.x >= rect.x1 || nfs.y < rect.y0 || nfs.y >= rect.y1 {
                return Err(DecodeError::Header);
            }
            first.push(nfs);
        }
        Ok(TileBuffer {
            rect,
            pixels,
            non_finite: NonFiniteSamples { first, count },
            clipped,
            rays,
        })
    }
}

/// The whole frame's accumulation buffer. Memory is O(pixels), however many
/// units are merged into it.
#[derive(Debug, Clone, PartialEq)]
pub struct Film {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<PixelSum>,
}

impl Film {
    pub fn new(width: u32, height: u32) -> Film {
        Film {
            width,
            height,
            pixels: vec![PixelSum::default(); width as usize * height as usize],
        }
    }

    /// Adds a tile's sums into the film. Tiles outside the frame are clipped
    /// (callers validate rectangles; this never panics).
    pub fn merge(&mut self, tile: &TileBuffer) {
        let r = tile.rect;
        let tw = r.width() as usize;
        for y in r.y0..r.y1.min(self.height) {
            for x in r.x0..r.x1.min(self.width) {
                let src = (y - r.y0) as usize * tw + (x - r.x0) as usize;
                let dst = y as usize * self.width as usize + x as usize;
                if let Some(p) = tile.pixels.get(src) {
                    self.pixels[dst].merge(p);
                }
            }
        }
    }

    /// Linear RGBA, row-major from the top; alpha 0 where no sample landed.
    pub fn to_rgba(&self) -> Vec<[f32; 4]> {
        self.pixels
            .iter()
            .map(|p| match p.mean() {
                Some([r, g, b]) => [r, g, b, 1.0],
                None => [0.0, 0.0, 0.0, 0.0],
            })
            .collect()
    }
}

/// A tile buffer's parts, borrowed: what is encoded. (A whole film is
/// encoded as one without copying its pixels, [`encode_film`].)
struct TileView<'a> {
    rect: Rect,
    pixels: &'a [PixelSum],
    non_finite: &'a NonFiniteSamples,
    clipped: u64,
    rays: u64,
}

impl TileView<'_> {
    /// Size of the `PFT2` encoding (`PFT3`, `PFT4`: with their `header`).
    fn varint_len(&self, header: usize) -> usize {
        let pixels: usize = self
            .pixels
            .iter()
            .map(|p| {
                varint_len(p.count) + p.sum.iter().map(|&s| 1 + sum_len(zigzag(s))).sum::<usize>()
            })
            .sum();
        header + pixels + self.non_finite.first.len() * NON_FINITE_BYTES
    }

    /// Little-endian binary encoding in the given format (see
    /// [`TileEncoding`]).
    fn encode_as(&self, encoding: TileEncoding) -> Vec<u8> {
        let mut out = Vec::with_capacity(match encoding {
            TileEncoding::Fixed => {
                HEADER_BYTES
                    + self.pixels.len() * PIXEL_BYTES
                    + self.non_finite.first.len() * NON_FINITE_BYTES
            }
            e => self.varint_len(e.header_bytes()),
        });
        out.extend_from_slice(match encoding {
            TileEncoding::Fixed => MAGIC_V1,
            TileEncoding::Compact => MAGIC_V2,
            TileEncoding::Counted => MAGIC_V3,
            TileEncoding::Clipped => MAGIC_V4,
        });
        for v in [self.rect.x0, self.rect.y0, self.rect.x1, self.rect.y1] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.rays.to_le_bytes());
        out.extend_from_slice(&(self.non_finite.first.len() as u32).to_le_bytes());
        if matches!(encoding, TileEncoding::Counted | TileEncoding::Clipped) {
            out.extend_from_slice(&self.non_finite.count.to_le_bytes());
        }
        if encoding == TileEncoding::Clipped {
            out.extend_from_slice(&self.clipped.to_le_bytes());
        }
        match encoding {
            TileEncoding::Fixed => {
                for p in self.pixels {
                    for s in p.sum {
                        out.extend_from_slice(&s.to_le_bytes());
                    }
                    out.extend_from_slice(&p.count.to_le_bytes());
                }
            }
            TileEncoding::Compact | TileEncoding::Counted | TileEncoding::Clipped => {
                // A pixel goes together on the stack and into `out` in one
                // copy: a push per byte checked capacity each time.
                let mut px = [0u8; MAX_PIXEL_BYTES_V2];
                for p in self.pixels {
                    let mut n = put_varint(&mut px, p.count);
                    for s in p.sum {
                        n += put_sum(&mut px[n..], s);
                    }
                    out.extend_from_slice(&px[..n]);
                }
            }
        }
        for n in &self.non_finite.first {
            for v in [n.x, n.y, n.sample] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }
}

/// A whole film as one tile buffer's encoding (how the store keeps a
/// finished film), read in place: a copy was 64 bytes a pixel more, 4.3 GB
/// for the largest frame.
pub fn encode_film(film: &Film) -> Vec<u8> {
    TileView {
        rect: Rect::new(0, 0, film.width, film.height),
        pixels: &film.pixels,
        non_finite: &NonFiniteSamples::default(),
        clipped: 0,
        rays: 0,
    }
    .encode_as(TileEncoding::Clipped)
}

#[cfg(test)]
mod fixed_tests {
    use super::*;

    #[test]
    fn to_fixed_is_round_then_saturating_cast() {
        let reference = |c: f64| (c * FIXED_ONE).round() as i64;
        // Exact halves, both signs, around every power of two up to past
        // 2^62 (where the fast path hands over), and a hashed spread.
        let mut values = vec![0.0, -0.0, 1e300, -1e300, f64::MIN_POSITIVE, 5e-324];
        for e in -40..=40 {
            let p = 2f64.powi(e);
            for k in [-1.5, -0.5, 0.5, 1.0, 1.5, 2.5, 3.0] {
                for ulps in -2i64..=2 {
                    let v = k * p / FIXED_ONE;
                    let v = f64::from_bits((v.to_bits() as i64 + ulps) as u64);
                    values.extend([v, -v]);
                }
            }
        }
        let mut z = 1u64;
        for _ in 0..100_000 {
            z = crate::render::sampler::mix64(z);
            let mag = 2f64.powi((z % 128) as i32 - 64);
            values.push((crate::render::sampler::unit(z) - 0.5) * mag);
        }
        for v in values {
            assert_eq!(to_fixed(v), reference(v), "{v:e}");
        }
    }
}

#[cfg(test)]
mod clip_tests {
    use super::*;

    /// A sample is clipped exactly when `to_fixed` saturates a channel
    /// (at 2^31, and past -2^31, which itself fits), and still adds the
    /// saturated value; a non-finite one is that, whatever else it holds.
    #[test]
    fn a_sample_is_clipped_exactly_when_a_channel_saturates() {
        let up = |v: f64| f64::from_bits(v.to_bits() + 1);
        let c = CLIP_RADIANCE;
        for (rgb, want) in [
            ([0.5, 1.0, 2.0], Added::Exact),
            ([c / 2.0, 0.0, 0.0], Added::Exact),
            ([0.0, c.next_down(), 0.0], Added::Exact),
            ([0.0, 0.0, -c], Added::Exact),
            ([c, 0.0, 0.0], Added::Clipped),
            ([0.0, 0.0, -up(c)], Added::Clipped),
            ([1e300, 1.0, -1e300], Added::Clipped),
            ([f64::NAN, 0.0, 1e300], Added::NonFinite),
            ([1.0, f64::INFINITY, 0.0], Added::NonFinite),
        ] {
            let mut p = PixelSum::default();
            assert_eq!(p.add_sample(rgb), want, "{rgb:?}");
            if want == Added::NonFinite {
                assert_eq!(p.sum, [0; 3], "{rgb:?}");
                continue;
            }
            let saturated = rgb
                .iter()
                .any(|&v| i128::from(to_fixed(v)) != (v * FIXED_ONE).round() as i128);
            assert_eq!(saturated, want == Added::Clipped, "{rgb:?}");
            assert_eq!(p.sum, rgb.map(|v| i128::from(to_fixed(v))), "{rgb:?}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Found by the `decode_tile` fuzz target: a rectangle whose encoded
    /// size overflows `usize` panicked in `encoded_len` (debug) or wrapped
    /// to a small size (release) instead of being a length error.
    #[test]
    fn decode_with_a_huge_rectangle_is_a_length_error() {
        let huge = Rect::new(0, 0, u32::MAX, u32::MAX);
        let mut body = TileBuffer::new(Rect::new(0, 0, 1, 1)).encode();
        body[4..20].copy_from_slice(
            &[0, 0, u32::MAX, u32::MAX]
                .iter()
                .flat_map(|v: &u32| v.to_le_bytes())
                .collect::<Vec<u8>>(),
        );
        assert!(matches!(
            TileBuffer::decode(&body, huge),
            Err(DecodeError::Length { .. })
        ));
        let t = TileBuffer::new(Rect::new(2, 3, 5, 4));
        assert_eq!(TileBuffer::decode(&t.encode(), t.rect), Ok(t));
    }
}

#[cfg(test)]
mod encoding_tests {
    use super::*;

    /// A film encoded in place is byte for byte the encoding of its pixels
    /// moved into a tile buffer.
    #[test]
    fn a_film_encodes_in_place_as_its_tile_buffer_would() {
        let mut t = varied(Rect::new(0, 0, 13, 7));
        t.non_finite = NonFiniteSamples::default();
        t.rays = 0;
        let film = Film {
            width: 13,
            height: 7,
            pixels: t.pixels.clone(),
        };
        assert!(encode_film(&film) == t.encode(), "encodings differ");
    }

    /// A buffer with sums of every size class: zero, +-1, the varint byte
    /// boundaries, what a real unit holds, and both ends of i128.
    fn varied(rect: Rect) -> TileBuffer {
        let mut t = TileBuffer::new(rect);
        let mut z = 7u64;
        let edges = [
            0i128,
            1,
            -1,
            63,
            64,
            -64,
            -65,
            (1 << 95) - 1,
            -(1 << 95),
            i128::MAX,
            i128::MIN,
        ];
        for (k, p) in t.pixels.iter_mut().enumerate() {
            z = crate::render::sampler::mix64(z);
            let real = ((z >> 24) as i128) * if z & 1 == 0 { 1 } else { -1 };
            p.sum = [
                edges[k % edges.len()],
                real,
                edges[(k * 7 + 3) % edges.len()],
            ];
            p.count = [0, 1, 127, 128, u32::MAX][k % 5];
        }
        t.non_finite.note(NonFinite {
            x: rect.x0,
            y: rect.y0,
            sample: 3,
        });
        t.non_finite.note(NonFinite {
            x: rect.x1 - 1,
            y: rect.y1 - 1,
            sample: u32::MAX,
        });
        t.rays = u64::MAX - 5;
        t
    }

    const ALL: [TileEncoding; 4] = [
        TileEncoding::Fixed,
        TileEncoding::Compact,
        TileEncoding::Counted,
        TileEncoding::Clipped,
    ];

    #[test]
    fn every_encoding_round_trips_every_value() {
        let t = varied(Rect::new(3, 5, 14, 12));
        for e in ALL {
            let body = t.encode_as(e);
            assert_eq!(TileBuffer::decode(&body, t.rect).as_ref(), Ok(&t), "{e:?}");
            assert!(body.len() <= TileBuffer::encoded_len(t.rect, 2), "{e:?}");
        }
        // Only PFT3 and PFT4 say that more were seen than they list.
        let mut more = t.clone();
        more.non_finite.count = u64::MAX;
        assert_eq!(TileBuffer::decode(&more.encode(), t.rect), Ok(more));
    }

    /// PFT4 carries the clipped count; the older formats, which stored
    /// units and films were written in, read as none clipped, the rest of
    /// the buffer as it was.
    #[test]
    fn only_pft4_carries_the_clipped_count() {
        let mut t = varied(Rect::new(3, 5, 14, 12));
        t.clipped = u64::MAX - 1;
        let body = t.encode();
        assert_eq!(&body[..4], b"PFT4");
        assert_eq!(TileBuffer::decode(&body, t.rect).as_ref(), Ok(&t));
        let unclipped = TileBuffer {
            clipped: 0,
            ..t.clone()
        };
        for e in [TileEncoding::Compact, TileEncoding::Counted] {
            let old = t.encode_as(e);
            assert_eq!(TileBuffer::decode(&old, t.rect).as_ref(), Ok(&unclipped));
        }
    }

    /// A 1x1 PFT3 body as the previous version wrote it (the bytes spelled
    /// out, not made by this encoder): 7 rays, one of 2 samples non-finite
    /// at sample 1, sums 1, -1 and 2^32.
    #[test]
    fn a_pft3_body_of_the_previous_version_decodes() {
        let mut body = b"PFT3".to_vec();
        for v in [4u32, 9, 5, 10] {
            body.extend(v.to_le_bytes());
        }
        body.extend(7u64.to_le_bytes());
        body.extend(1u32.to_le_bytes());
        body.extend(1u64.to_le_bytes());
        // Count 2; zigzag 1 -> 2, -1 -> 1, 2^32 -> 2^33 (five bytes).
        body.extend([2, 1, 2, 1, 1, 5, 0, 0, 0, 0, 2]);
        for v in [4u32, 9, 1] {
            body.extend(v.to_le_bytes());
        }
        let r = Rect::new(4, 9, 5, 10);
        let t = TileBuffer::decode(&body, r).expect("a PFT3 body decodes");
        assert_eq!(
            t.pixels,
            vec![PixelSum {
                sum: [1, -1, 1 << 32],
                count: 2
            }]
        );
        assert_eq!((t.rays, t.clipped, t.non_finite.count), (7, 0, 1));
        assert_eq!(
            t.non_finite.first,
            vec![NonFinite {
                x: 4,
                y: 9,
                sample: 1
            }]
        );
        assert_eq!(t.encode_as(TileEncoding::Counted), body);
    }

    /// A frame's list of non-finite samples is the same whatever order its
    /// parts are added in, and it is the first of them in frame order: the
    /// farm adds units as they finish (they used to be listed in that
    /// order, so the same job reported different samples run to run).
    #[test]
    fn non_finite_samples_list_the_same_in_any_merge_order() {
        // Four units of a frame (two tiles side by side, two passes each),
        // with NaN at every sample of some pixels, noted as a tile notes.
        let unit = |x0: u32, samples: std::ops::Range<u32>, nan: &dyn Fn(u32, u32) -> bool| {
            let mut part = NonFiniteSamples::default();
            for y in 0..4 {
                for x in x0..x0 + 4 {
                    for sample in samples.clone() {
                        if nan(x, y) {
                            part.note(NonFinite { x, y, sample });
                        }
                    }
                }
            }
            part
        };
        let nan = |x: u32, y: u32| (x + 3 * y) % 4 == 1;
        let parts = [
            unit(0, 0..3, &nan),
            unit(4, 0..3, &nan),
            unit(0, 3..6, &nan),
            unit(4, 3..6, &nan),
        ];
        let mut all: Vec<NonFinite> = parts.iter().flat_map(|p| p.first.clone()).collect();
        let count: u64 = parts.iter().map(|p| p.count).sum();
        assert!(all.len() as u64 == count && count > NON_FINITE_LISTED as u64);
        all.sort_unstable_by_key(|n| (n.y, n.x, n.sample));
        all.truncate(NON_FINITE_LISTED);
        // Every order of the four (Heap's algorithm's 24).
        let mut order = [0, 1, 2, 3];
        let mut c = [0; 4];
        let mut orders = vec![order];
        let mut i = 0;
        while i < 4 {
            if c[i] < i {
                order.swap(if i % 2 == 0 { 0 } else { c[i] }, i);
                orders.push(order);
                c[i] += 1;
                i = 0;
            } else {
                c[i] = 0;
                i += 1;
            }
        }
        assert_eq!(orders.len(), 24);
        for order in orders {
            let mut frame = NonFiniteSamples::default();
            for k in order {
                frame.extend(&parts[k]);
            }
            assert_eq!(frame.count, count, "{order:?}");
            assert_eq!(frame.first, all, "{order:?}");
        }
    }

    /// A unit whose every sample is NaN: all counted, the first 16 listed,
    /// and its body is no longer than one without them but for those 16.
    #[test]
    fn a_unit_of_nan_lists_sixteen_and_counts_all() {
        let rect = Rect::new(0, 0, 16, 16);
        let mut t = TileBuffer::new(rect);
        for (k, p) in t.pixels.iter_mut().enumerate() {
            for s in 0..64 {
                assert_eq!(p.add_sample([f64::NAN, 0.0, 0.0]), Added::NonFinite);
                t.non_finite.note(NonFinite {
                    x: k as u32 % 16,
                    y: k as u32 / 16,
                    sample: s,
                });
            }
        }
        assert_eq!(t.non_finite.count, 256 * 64);
        assert_eq!(t.non_finite.first.len(), NON_FINITE_LISTED);
        assert_eq!(
            t.non_finite.first[15],
            NonFinite {
                x: 0,
                y: 0,
                sample: 15
            }
        );
        let body = t.encode();
        assert!(body.len() <= TileBuffer::encoded_len(rect, NON_FINITE_LISTED));
        let clean = TileBuffer {
            non_finite: NonFiniteSamples::default(),
            ..t.clone()
        };
        assert_eq!(body.len(), clean.encode().len() + 16 * NON_FINITE_BYTES);
        assert_eq!(TileBuffer::decode(&body, rect), Ok(t));
    }

    #[test]
    fn a_count_below_the_list_is_refused() {
        let t = varied(Rect::new(0, 0, 2, 2));
        let mut body = t.encode();
        body[32..40].copy_from_slice(&1u64.to_le_bytes());
        assert_eq!(TileBuffer::decode(&body, t.rect), Err(DecodeError::Header));
    }

    #[test]
    fn a_rendered_unit_is_under_half_the_fixed_size() {
        // 64 samples of radiance in [0, 2): what a unit of a lit scene sums.
        let mut t = TileBuffer::new(Rect::new(0, 0, 32, 32));
        let mut z = 1u64;
        for p in &mut t.pixels {
            for _ in 0..64 {
                z = crate::render::sampler::mix64(z);
                let c = 2.0 * crate::render::sampler::unit(z);
                p.add_sample([c, c * 0.5, c * 0.25]);
            }
        }
        let compact = t.encode();
        assert_eq!(&compact[..4], b"PFT4");
        let fixed = t.encode_as(TileEncoding::Fixed).len();
        assert!(compact.len() * 2 < fixed, "{} of {fixed}", compact.len());
        assert_eq!(TileBuffer::decode(&compact, t.rect), Ok(t));
    }

    #[test]
    fn encode_never_exceeds_encoded_len() {
        // Every number at its widest: 17 bytes a sum, 5 the count.
        let mut t = TileBuffer::new(Rect::new(0, 0, 4, 4));
        for p in &mut t.pixels {
            p.sum = [i128::MIN, i128::MAX, i128::MIN];
            p.count = u32::MAX;
        }
        let body = t.encode();
        assert_eq!(body.len(), TileBuffer::encoded_len(t.rect, 0));
        assert!(t.encode_as(TileEncoding::Fixed).len() < body.len());
        let v = varied(Rect::new(0, 0, 9, 9));
        assert!(v.encode().len() <= TileBuffer::encoded_len(v.rect, v.non_finite.first.len()));
        assert_eq!(TileBuffer::decode(&t.encode(), t.rect), Ok(t));
    }

    /// A one-pixel PFT2 body with the given pixel bytes and no non-finite
    /// samples.
    fn one_pixel(pixel: &[u8]) -> Vec<u8> {
        let mut b = TileBuffer::new(Rect::new(0, 0, 1, 1)).encode_as(TileEncoding::Compact);
        b.truncate(HEADER_BYTES);
        b.extend_from_slice(pixel);
        b
    }

    #[test]
    fn pft2_refuses_what_is_not_the_one_shortest_form() {
        let r = Rect::new(0, 0, 1, 1);
        let t = TileBuffer::decode(&one_pixel(&[1, 0, 1, 3, 2, 4, 1]), r).expect("valid");
        // Zigzag: 3 is -2, 260 (4 + 256) is 130.
        assert_eq!(t.pixels[0].sum, [0, -2, 130]);
        let mut seventeen = vec![1u8, 17];
        seventeen.extend([1; 17]);
        seventeen.extend([0, 0]);
        let bad: &[&[u8]] = &[
            // Overlong count: 1 written as two bytes.
            &[0x81, 0x00, 0, 0, 0],
            // A sum with a high zero byte, and zero written as one byte.
            &[1, 2, 5, 0, 0, 0],
            &[1, 1, 0, 0, 0],
            // Cut short inside a sum, and one sum missing.
            &[1, 2, 5],
            &[1, 0, 0],
            // A count past u32 (five bytes, fifth above 4 bits).
            &[0xff, 0xff, 0xff, 0xff, 0x10, 0, 0, 0],
            // A sum of 17 bytes.
            &seventeen,
            // A byte after the last pixel.
            &[1, 0, 0, 0, 5],
        ];
        for p in bad {
            assert!(TileBuffer::decode(&one_pixel(p), r).is_err(), "{p:?}");
        }
        // The widest sums decode: i128::MIN zigzags to u128::MAX.
        let mut widest = vec![0xff, 0xff, 0xff, 0xff, 0x0f, 16];
        widest.extend([0xff; 16]);
        widest.extend([0, 0]);
        let t = TileBuffer::decode(&one_pixel(&widest), r).expect("u128::MAX is a valid sum");
        assert_eq!(t.pixels[0].sum, [i128::MIN, 0, 0]);
        assert_eq!(t.pixels[0].count, u32::MAX);
    }

    #[test]
    fn compact_pixels_may_not_run_into_the_non_finite_list() {
        let mut t = TileBuffer::new(Rect::new(0, 0, 2, 1));
        t.non_finite.note(NonFinite {
            x: 1,
            y: 0,
            sample: 0,
        });
        for e in [
            TileEncoding::Compact,
            TileEncoding::Counted,
            TileEncoding::Clipped,
        ] {
            let header = e.header_bytes();
            let body = t.encode_as(e);
            assert_eq!(TileBuffer::decode(&body, t.rect).as_ref(), Ok(&t));
            // Drop one pixel byte: the last pixel would need the list's first.
            let mut short = body.clone();
            short.remove(header);
            assert!(TileBuffer::decode(&short, t.rect).is_err(), "{e:?}");
            // List more non-finite samples than there are bytes for (and,
            // in PFT3 and PFT4, count them).
            let mut more = body;
            more[28] = 9;
            if e != TileEncoding::Compact {
                more[32] = 9;
            }
            assert!(
                matches!(
                    TileBuffer::decode(&more, t.rect),
                    Err(DecodeError::Length { .. })
                ),
                "{e:?}"
            );
        }
    }

    #[test]
    fn every_prefix_and_byte_change_decodes_or_errs_without_panic() {
        let t = varied(Rect::new(0, 0, 3, 2));
        for e in ALL {
            let body = t.encode_as(e);
            for n in 0..body.len() {
                assert!(TileBuffer::decode(&body[..n], t.rect).is_err(), "{e:?} {n}");
            }
            for i in 0..body.len() {
                for x in [0x01u8, 0x80, 0xff] {
                    let mut b = body.clone();
                    b[i] ^= x;
                    if let Ok(d) = TileBuffer::decode(&b, t.rect) {
                        // Whatever decodes is the one reading of those bytes.
                        assert_eq!(d.encode_as(e), b, "{e:?} byte {i} ^ {x:#x}");
                    }
                }
            }
        }
    }

    /// The fuzz target's PFT2, PFT3 and PFT4 seeds stay valid bodies (they decode
    /// and encode back to themselves), so fuzzing starts inside the pixel
    /// loop.
    #[test]
    fn fuzz_seeds_in_compact_formats_decode() {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/fuzz/seeds/decode_tile");
        let mut seen = 0;
        for entry in std::fs::read_dir(dir).expect("fuzz seed folder") {
            let path = entry.expect("seed entry").path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            let e = match name.get(..5) {
                Some("pft2-") => TileEncoding::Compact,
                Some("pft3-") => TileEncoding::Counted,
                Some("pft4-") => TileEncoding::Clipped,
                _ => continue,
            };
            let data = std::fs::read(&path).expect("seed file");
            // Mode byte odd: the expected rectangle is the body's own.
            assert_eq!(data[0] % 2, 1, "{name}");
            let body = &data[1..];
            let r = |i: usize| u32::from_le_bytes([body[i], body[i + 1], body[i + 2], body[i + 3]]);
            let rect = Rect::new(r(4), r(8), r(12), r(16));
            if name.contains("bad") {
                assert!(TileBuffer::decode(body, rect).is_err(), "{name} decodes");
                continue;
            }
            let t = TileBuffer::decode(body, rect).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(t.encode_as(e), body, "{name}");
            seen += 1;
        }
        assert!(seen >= 4, "compact seeds found: {seen}");
    }
}
