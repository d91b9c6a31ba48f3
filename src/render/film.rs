//! Tile buffers and the film that merges them.
//!
//! Every sample's radiance is turned into fixed-point integers
//! ([`FIXED_ONE`] per unit of radiance) before it is summed. Integer addition
//! is associative, so a pixel's sum is the same whatever splits the samples
//! into tiles and passes and in whatever order the pieces arrive: a farm's
//! image is byte-identical to a local one (DESIGN.md section 3). A non-finite
//! sample contributes zero but is counted and reported.

use std::fmt;

use thiserror::Error;

/// Fixed-point scale of accumulated radiance: 2^32 per unit.
pub const FIXED_FRAC_BITS: u32 = 32;
pub const FIXED_ONE: f64 = (1u64 << FIXED_FRAC_BITS) as f64;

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
        if frac >= 0.5 {
            t + 1
        } else if frac <= -0.5 {
            t - 1
        } else {
            t
        }
    } else {
        // Past 2^62 every f64 is an integer; `as` saturates.
        y as i64
    }
}

/// One accumulated pixel: fixed-point sums per channel and the sample count.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PixelSum {
    pub sum: [i128; 3],
    pub count: u32,
}

impl PixelSum {
    /// Adds one sample. Non-finite samples are counted but add zero; the
    /// caller reports them.
    #[inline]
    pub fn add_sample(&mut self, rgb: [f64; 3]) -> bool {
        self.count += 1;
        if !rgb.iter().all(|c| c.is_finite()) {
            return false;
        }
        // Each term is below 2^63 in magnitude and a pixel holds at most
        // u32::MAX samples, so the sum stays below 2^95: no overflow, and
        // no saturating arithmetic in the innermost loop. (Merging peers'
        // sums, which may be anything, saturates.)
        for (s, c) in self.sum.iter_mut().zip(rgb) {
            *s += i128::from(to_fixed(c));
        }
        true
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

/// The result of one work unit: a rectangle of pixel sums over a range of
/// sample indices.
#[derive(Debug, Clone, PartialEq)]
pub struct TileBuffer {
    pub rect: Rect,
    /// Row-major over `rect`.
    pub pixels: Vec<PixelSum>,
    pub non_finite: Vec<NonFinite>,
    /// Rays traced while rendering this buffer (camera, bounce, shadow).
    pub rays: u64,
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum DecodeError {
    #[error("result body is {got} bytes, expected {expected}")]
    Length { expected: usize, got: usize },
    #[error("result body has a bad header")]
    Header,
}

const MAGIC: &[u8; 4] = b"PFT1";
const PIXEL_BYTES: usize = 3 * 16 + 4;

impl TileBuffer {
    pub fn new(rect: Rect) -> TileBuffer {
        TileBuffer {
            rect,
            pixels: vec![PixelSum::default(); rect.area()],
            non_finite: Vec::new(),
            rays: 0,
        }
    }

    /// Exact size of the encoding of a buffer over `rect` with `non_finite`
    /// reported samples. Saturates: `decode` is given any rectangle, and no body is
    /// `usize::MAX` bytes long, so an absurd one ends in a length error.
    pub fn encoded_len(rect: Rect, non_finite: usize) -> usize {
        rect.area()
            .saturating_mul(PIXEL_BYTES)
            .saturating_add(non_finite.saturating_mul(12))
            .saturating_add(4 + 16 + 8 + 4)
    }

    /// Little-endian binary encoding: magic, rect, rays, non-finite count,
    /// per pixel three i128 sums and a u32 count, then the non-finite list.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(Self::encoded_len(self.rect, self.non_finite.len()));
        out.extend_from_slice(MAGIC);
        for v in [self.rect.x0, self.rect.y0, self.rect.x1, self.rect.y1] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.rays.to_le_bytes());
        out.extend_from_slice(&(self.non_finite.len() as u32).to_le_bytes());
        for p in &self.pixels {
            for s in p.sum {
                out.extend_from_slice(&s.to_le_bytes());
            }
            out.extend_from_slice(&p.count.to_le_bytes());
        }
        for n in &self.non_finite {
            for v in [n.x, n.y, n.sample] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }

    /// Decodes a buffer that must cover exactly `expected` (a peer's body is
    /// never trusted to name its own rectangle).
    pub fn decode(bytes: &[u8], expected: Rect) -> Result<TileBuffer, DecodeError> {
        let header = 4 + 16 + 8 + 4;
        if bytes.len() < header || &bytes[..4] != MAGIC {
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
        let mut rays = [0u8; 8];
        rays.copy_from_slice(&bytes[20..28]);
        let rays = u64::from_le_bytes(rays);
        let nf = u32_at(28) as usize;
        let expected_len = Self::encoded_len(rect, nf);
        if bytes.len() != expected_len {
            return Err(DecodeError::Length {
                expected: expected_len,
                got: bytes.len(),
            });
        }
        let mut pixels = Vec::with_capacity(rect.area());
        let mut i = header;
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
        let mut non_finite = Vec::with_capacity(nf);
        for _ in 0..nf {
            let nfs = NonFinite {
                x: u32_at(i),
                y: u32_at(i + 4),
                sample: u32_at(i + 8),
            };
            i += 12;
            if nfs.x < rect.x0 || nfs.x >= rect.x1 || nfs.y < rect.y0 || nfs.y >= rect.y1 {
                return Err(DecodeError::Header);
            }
            non_finite.push(nfs);
        }
        Ok(TileBuffer {
            rect,
            pixels,
            non_finite,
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
            values.push(((z >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * mag);
        }
        for v in values {
            assert_eq!(to_fixed(v), reference(v), "{v:e}");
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
