//! Per-sample random numbers (DESIGN.md section 3).
//!
//! The numbers of sample `s` of pixel `(x, y)` are a pure function of
//! `(job seed, x, y, s, dimension)`: never of the tile, thread, worker or
//! time. The first [`SOBOL_DIMS`] dimensions come from an Owen-scrambled
//! Sobol sequence (`sobol_burley`) seeded by a hash of the pixel, which
//! stratifies pixel, lens and first-bounce samples, where stratification
//! pays; later dimensions come from a counter-based hash, which is several
//! times cheaper and never runs out.

/// Dimensions served by Sobol (camera and first bounce); the rest are
/// hashed. Must stay below `sobol_burley::NUM_DIMENSIONS`.
pub const SOBOL_DIMS: u32 = 12;

/// What the samplers of one pixel share: its seed and the Owen scrambles
/// `sobol_burley` derives from it, hashed once per pixel instead of once
/// per sample and set.
#[derive(Debug, Clone, Copy)]
pub struct PixelSampler {
    pixel_seed: u64,
    /// `hash(shuffle seed ^ 0x79c68e4a)` ([`sobol_seeds`]): the scramble of
    /// the sample index (`sample_4d`'s shuffle).
    index_scramble: u32,
    /// `hash_int4` of each Sobol set's scramble.
    set_scrambles: [[u32; 4]; SOBOL_SETS],
    /// The nibble tables, looked up once per pixel (a `LazyLock` check is a
    /// load and a branch at every use).
    tables: &'static SobolTables,
}

impl PixelSampler {
    #[inline]
    pub fn new(seed: u64, x: u32, y: u32) -> PixelSampler {
        let pixel = (u64::from(y) << 32) | u64::from(x);
        PixelSampler::from_seed(mix64(mix64(seed ^ 0x5851_f42d_4c95_7f2d) ^ pixel))
    }

    #[inline]
    fn from_seed(pixel_seed: u64) -> PixelSampler {
        use sobol_burley::parts::{hash, hash_int4};
        let (shuffle_seed, words) = sobol_seeds(pixel_seed);
        let mut set_scrambles = [[0u32; 4]; SOBOL_SETS];
        for (set, out) in set_scrambles.iter_mut().enumerate() {
            *out = hash_int4(set_words(words, set as u32).into()).into();
        }
        PixelSampler {
            pixel_seed,
            index_scramble: hash(shuffle_seed ^ 0x79c6_8e4a),
            set_scrambles,
            tables: &SOBOL_TABLES,
        }
    }

    #[inline]
    fn camera_set(&self, shuffled_rev: u32) -> [u32; 4] {
        camera_set(self.tables, shuffled_rev, self.set_scrambles[0])
    }

    /// The sampler of sample `index` of this pixel, with the camera's Sobol
    /// set (dimensions 0 to 3) already computed: every sample reads it.
    #[inline]
    pub fn sample(&self, index: u32) -> Sampler {
        let shuffled_rev =
            sobol_burley::parts::owen_scramble_rev(index.reverse_bits(), self.index_scramble);
        // Sobol supports 2^16 samples per pixel; past that (a coordinator's
        // --max-spp allows more) every dimension is hashed.
        let sobol = index < (1 << 16);
        let mut cache = [[0u32; 4]; CACHE_SETS];
        if sobol {
            cache[0] = self.camera_set(shuffled_rev);
        }
        Sampler {
            pixel: *self,
            index,
            shuffled_rev,
            dim: 0,
            filled: if sobol { 4 } else { 0 },
            sobol_end: if sobol { SOBOL_DIMS } else { 0 },
            cache,
        }
    }
}

/// Room for the Sobol sets, rounded up to a power of two so that a set
/// index masked into it needs no bounds check.
const CACHE_SETS: usize = SOBOL_SETS.next_power_of_two();

#[derive(Debug, Clone)]
pub struct Sampler {
    pixel: PixelSampler,
    index: u32,
    /// The sample index shuffled by the pixel's seed, bit-reversed, as
    /// `sobol_burley` computes it at the start of every `sample_4d`.
    shuffled_rev: u32,
    dim: u32,
    /// Dimensions `0..filled` are in `cache`: 4 from the start (the camera
    /// set), [`SOBOL_DIMS`] once the first bounce asked for one (its sets
    /// are computed together), 0 when the index is past the Sobol range.
    filled: u32,
    /// [`SOBOL_DIMS`], or 0 past the Sobol range.
    sobol_end: u32,
    /// Sobol dimensions as 32-bit fractions (of 2^32), by set.
    cache: [[u32; 4]; CACHE_SETS],
}

/// Sets of four Sobol dimensions served by [`sobol_4d`].
const SOBOL_SETS: usize = SOBOL_DIMS.div_ceil(4) as usize;

/// The Sobol generator matrices of the first [`SOBOL_SETS`] sets, applied to
/// each nibble of the (reversed, top 16 bits of the) index: the product is
/// linear over GF(2), so the XOR of four looked-up entries equals
/// `sobol_burley`'s loop over every set bit of the index, in fewer steps.
#[derive(Debug)]
struct SobolTables([[[[u32; 4]; 16]; 4]; SOBOL_SETS]);

static SOBOL_TABLES: std::sync::LazyLock<SobolTables> = std::sync::LazyLock::new(|| {
    let mut t = [[[[0u32; 4]; 16]; 4]; SOBOL_SETS];
    for (set, tables) in t.iter_mut().enumerate() {
        for (k, table) in tables.iter_mut().enumerate() {
            for (nibble, entry) in table.iter_mut().enumerate() {
                let rev = (nibble as u32) << (28 - 4 * k);
                *entry = sobol_burley::parts::sobol_int4_rev(rev, set as u32).into();
            }
        }
    }
    SobolTables(t)
});

// Both entry points are compiled twice, for plain x86-64 and for SSE4.1,
// and pick the second at run time where the CPU has it (the check is a
// cached load). Integer lanes give the same bits either way; with SSE4.1 a
// lane multiply is one `pmulld`, without it about eight instructions, which
// made these two functions 10 % of a path-traced sample's instructions.

/// The camera's Sobol set (set 0) of a sample. Out of line also where no
/// dispatch is needed (a build for SSE4.1, another architecture): inlined
/// into its caller, LLVM splits the lanes into two halves of two (for the
/// scalar reads that follow), doubling the vector work.
#[multiversion::multiversion(targets("x86_64+sse4.1"))]
#[inline(never)]
fn camera_set(tables: &SobolTables, shuffled_rev: u32, scramble: [u32; 4]) -> [u32; 4] {
    sobol_4d(tables, shuffled_rev, 0, scramble)
}

/// The first bounce's Sobol sets (1 to `SOBOL_SETS - 1`) into `cache`.
#[multiversion::multiversion(targets("x86_64+sse4.1"))]
fn bounce_sets(
    tables: &SobolTables,
    shuffled_rev: u32,
    scrambles: &[[u32; 4]; SOBOL_SETS],
    cache: &mut [[u32; 4]; CACHE_SETS],
) {
    for set in 1..SOBOL_SETS {
        cache[set] = sobol_4d(tables, shuffled_rev, set, scrambles[set]);
    }
}

/// `sobol_burley::sample_4d(index, set, seed)` for `set < SOBOL_SETS`,
/// given the shuffled index and the set's hashed scramble, as 32-bit
/// fractions: `sample_4d`'s f32 keeps the top 23 bits of each. All 32 are
/// kept because a choice among lights by one of them is only as fine as
/// they are: at 2^-23 a light of pmf 1e-7 beside a bright one was never
/// chosen at a first bounce, and each triangle of a 2-million-triangle
/// emitter was chosen 0.95 or 1.19 times as often as its pmf says.
/// Plain integer lanes rather than the crate's `Int4`: without SSE4.1 its
/// lane multiply is emulated in eight instructions, LLVM's own lowering of
/// the same arithmetic is shorter. Always inlined, so each version of its
/// callers gets it compiled for that version's instructions.
#[inline(always)]
fn sobol_4d(tables: &SobolTables, shuffled_rev: u32, set: usize, scramble: [u32; 4]) -> [u32; 4] {
    let tables = &tables.0[set];
    let mut n = [0u32; 4];
    for (k, table) in tables.iter().enumerate() {
        let e = table[((shuffled_rev >> (28 - 4 * k)) & 0xf) as usize];
        for (s, v) in n.iter_mut().zip(e) {
            *s ^= v;
        }
    }
    // `sobol_burley::parts::owen_scramble_int4_rev`, then `reverse_bits`,
    // lane by lane.
    let mut out = [0u32; 4];
    for ((o, mut x), sc) in out.iter_mut().zip(n).zip(scramble) {
        x ^= x.wrapping_mul(0x3d20_adea);
        x = x.wrapping_add(sc);
        x = x.wrapping_mul((sc >> 16) | 1);
        x ^= x.wrapping_mul(0x0552_6c56);
        x ^= x.wrapping_mul(0x53a2_2864);
        *o = x.reverse_bits();
    }
    out
}

/// What a pixel's Sobol points are seeded by: its index shuffle's seed (the
/// pixel seed's high word) and one scramble word per lane, all from the
/// 64-bit pixel seed. `sample_4d` seeds its shuffle and all four lanes by one
/// 32-bit word, which pixels meet in at birthday odds (~500 pairs in a 1080p
/// frame): those drew the same points for every sample, one noise in two
/// places. Nor may the scrambles take one word while the shuffle takes
/// another: a pixel's first 2^k samples are one aligned block of 2^k Sobol
/// indices, chosen by the shuffle among 2^(16-k), so pixels sharing the
/// scramble word would still share their point set (permuted) whenever their
/// blocks met, always at 2^16 samples. Here two pixels share a dimension's
/// points only if that lane's word and the shuffle's both meet (2^-64 a pair).
fn sobol_seeds(pixel_seed: u64) -> (u32, [u32; 4]) {
    let (a, b) = (
        mix64(pixel_seed ^ 0x2545_f491_4f6c_dd1d),
        mix64(pixel_seed ^ 0x94d0_49bb_1331_11eb),
    );
    (
        (pixel_seed >> 32) as u32,
        [a as u32, (a >> 32) as u32, b as u32, (b >> 32) as u32],
    )
}

/// Sobol set `set`'s Owen scramble before hashing: the lanes' words keyed
/// by the set (`hash_int4` of it is the scramble, as in `sample_4d`).
fn set_words(words: [u32; 4], set: u32) -> [u32; 4] {
    let key = set.wrapping_mul(0x9e37_79b9);
    words.map(|w| w ^ key)
}

/// A 64-bit finaliser (SplitMix64 / Stafford variant 13).
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Maps 53 random bits to `[0, 1)`.
#[inline]
pub(crate) fn unit(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

impl Sampler {
    /// Sampler for sample `index` of pixel `(x, y)` of a job with `seed`.
    #[inline]
    pub fn new(seed: u64, x: u32, y: u32, index: u32) -> Sampler {
        PixelSampler::new(seed, x, y).sample(index)
    }

    /// The Sobol sets after the camera's (the first bounce's), all at once:
    /// a bounce reads from both. Out of line, so the common path of
    /// [`Sampler::next_1d`] stays small enough to inline at every call.
    #[inline(never)]
    fn fill_bounce(&mut self) {
        bounce_sets(
            self.pixel.tables,
            self.shuffled_rev,
            &self.pixel.set_scrambles,
            &mut self.cache,
        );
        self.filled = SOBOL_DIMS;
    }
}

/// Where one sample's random numbers come from, by dimension: a
/// [`Sampler`], or in tests a recorder of the dimensions a sample reads.
/// The transport code is generic over it, so the recorder costs renders
/// nothing: every use outside tests is compiled for `Sampler` alone.
pub trait SampleSource {
    /// Jumps to dimension `dim`, so each stage of a path reads its own
    /// dimensions however many the stages before it consumed.
    fn set_dimension(&mut self, dim: u32);

    /// The dimension the next number comes from.
    fn dimension(&self) -> u32;

    /// The number at the current dimension, in `[0, 1)`; moves to the next.
    fn next_1d(&mut self) -> f64;

    /// Two numbers from consecutive dimensions.
    #[inline]
    fn next_2d(&mut self) -> [f64; 2] {
        [self.next_1d(), self.next_1d()]
    }
}

impl SampleSource for Sampler {
    #[inline]
    fn set_dimension(&mut self, dim: u32) {
        self.dim = dim;
    }

    #[inline]
    fn dimension(&self) -> u32 {
        self.dim
    }

    #[inline]
    fn next_1d(&mut self) -> f64 {
        let d = self.dim;
        self.dim = self.dim.wrapping_add(1);
        if d < self.sobol_end {
            if d >= self.filled {
                self.fill_bounce();
            }
            // Exact, and at most 1 - 2^-32. The mask is a no-op (d / 4 <
            // SOBOL_SETS <= CACHE_SETS) that spares a bounds check.
            let set = (d / 4) as usize & (CACHE_SETS - 1);
            f64::from(self.cache[set][(d % 4) as usize]) * (1.0 / 4_294_967_296.0)
        } else {
            unit(mix64(
                self.pixel.pixel_seed ^ mix64((u64::from(self.index) << 32) | u64::from(d)),
            ))
        }
    }

    // Overrides the default to force inlining: with `#[inline]` alone the
    // generic transport code called it out of line (renders 4 % slower).
    #[inline(always)]
    fn next_2d(&mut self) -> [f64; 2] {
        [self.next_1d(), self.next_1d()]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pure_function_of_seed_pixel_sample_dimension() {
        let mut a = Sampler::new(7, 3, 4, 5);
        let mut b = Sampler::new(7, 3, 4, 5);
        let va: Vec<f64> = (0..400).map(|_| a.next_1d()).collect();
        let vb: Vec<f64> = (0..400).map(|_| b.next_1d()).collect();
        assert_eq!(va, vb);
        let mut c = Sampler::new(7, 4, 3, 5);
        assert_ne!(
            va[0..4],
            [c.next_1d(), c.next_1d(), c.next_1d(), c.next_1d()]
        );
        assert!(va.iter().all(|v| (0.0..1.0).contains(v)));
        let mut d = Sampler::new(7, 3, 4, 5);
        d.set_dimension(300);
        assert_eq!(d.next_1d(), va[300]);
        d.set_dimension(5);
        assert_eq!(d.next_1d(), va[5]);
    }

    /// `sobol_burley`'s `to_f32_norm`: the top 23 bits of a fraction.
    fn to_f32_norm(bits: u32) -> f32 {
        f32::from_bits((bits >> 9) | 0x3f80_0000) - 1.0
    }

    #[test]
    fn sobol_tables_equal_sample_4d() {
        let mut z = 3u64;
        for i in 0..20_000u32 {
            z = mix64(z);
            // Every index of the first 1024, then random ones up to 2^16.
            let index = if i < 1024 {
                i
            } else {
                (z >> 40) as u32 & 0xffff
            };
            let seed = z as u32;
            // `sample_4d`'s shuffle and per-set scramble words for `seed`.
            let shuffle = sobol_burley::parts::hash(seed ^ 0x79c6_8e4a);
            let shuffled_rev =
                sobol_burley::parts::owen_scramble_rev(index.reverse_bits(), shuffle);
            for set in 0..SOBOL_SETS as u32 {
                let s = seed.wrapping_mul(0x9c8f_2d3b) ^ set;
                let words = [
                    s ^ 0x912f_69ba,
                    s ^ 0x174f_18ab,
                    s ^ 0x691e_72ca,
                    s ^ 0xb40c_c1b8,
                ];
                let want = sobol_burley::sample_4d(index, set, seed);
                let scramble = sobol_burley::parts::hash_int4(words.into()).into();
                assert_eq!(
                    sobol_4d(&SOBOL_TABLES, shuffled_rev, set as usize, scramble).map(to_f32_norm),
                    want,
                    "index {index} set {set} seed {seed}"
                );
                assert_eq!(crate_point(index, set, seed, words), want, "crate_point");
            }
        }
    }

    /// A point of `sobol_burley`'s sequence composed from the crate's parts
    /// as `sample_4d` composes them, with the shuffle seeded by
    /// `shuffle_seed` and set `set` scrambled by `hash_int4(words)`
    /// (checked against `sample_4d` in `sobol_tables_equal_sample_4d`).
    fn crate_point(index: u32, set: u32, shuffle_seed: u32, words: [u32; 4]) -> [f32; 4] {
        use sobol_burley::parts::{
            hash, hash_int4, owen_scramble_int4_rev, owen_scramble_rev, sobol_int4_rev,
        };
        let shuffled_rev =
            owen_scramble_rev(index.reverse_bits(), hash(shuffle_seed ^ 0x79c6_8e4a));
        owen_scramble_int4_rev(sobol_int4_rev(shuffled_rev, set), hash_int4(words.into()))
            .reverse_bits()
            .to_f32_norm()
    }

    /// Whatever order the dimensions are read in (the camera's, a jump into
    /// the bounce's, back), each Sobol dimension is the lane of the crate's
    /// point for the pixel's [`sobol_seeds`].
    /// This reads the version dispatched at run time (SSE4.1 on a CPU that
    /// has it); `sobol_tables_equal_sample_4d` checks the plain lanes.
    #[test]
    fn sobol_dimensions_equal_sample_4d_in_any_order() {
        let mut z = 5u64;
        for _ in 0..2_000 {
            z = mix64(z);
            let (x, y, index) = (
                z as u32 & 0x3ff,
                (z >> 10) as u32 & 0x3ff,
                (z >> 20) as u32 & 0xffff,
            );
            let pixel = PixelSampler::new(9, x, y);
            let (shuffle_seed, words) = sobol_seeds(pixel.pixel_seed);
            let want: Vec<f32> = (0..SOBOL_DIMS)
                .map(|d| {
                    let set = d / 4;
                    crate_point(index, set, shuffle_seed, set_words(words, set))[(d % 4) as usize]
                })
                .collect();
            let start = (z >> 40) as u32 % SOBOL_DIMS;
            let mut smp = pixel.sample(index);
            for k in 0..2 * SOBOL_DIMS {
                let d = (start + 5 * k) % SOBOL_DIMS;
                smp.set_dimension(d);
                let bits = smp.next_1d() * 4_294_967_296.0;
                assert_eq!(bits.fract(), 0.0, "a 32-bit fraction");
                assert_eq!(
                    to_f32_norm(bits as u32),
                    want[d as usize],
                    "dim {d} index {index}"
                );
            }
        }
    }

    /// Sobol dimensions carry all 32 bits of the scrambled fraction, not
    /// `sample_4d`'s 23: a light of pmf below 2^-23 is then still chosen at
    /// a first bounce. The bits below 2^-23 are scrambled, so each value's
    /// nine of them are zero with probability 1/512.
    #[test]
    fn sobol_dimensions_carry_32_bits() {
        let (mut values, mut fine) = (0u32, 0u32);
        for s in 0..1000 {
            let mut smp = Sampler::new(3, 7, 11, s);
            for _ in 0..SOBOL_DIMS {
                let bits = (smp.next_1d() * 4_294_967_296.0) as u32;
                values += 1;
                fine += u32::from(bits & 0x1ff != 0);
            }
        }
        // One-sided, the normal quantile of 1e-6: 46 misses allowed where
        // 23.4 are expected, whose exact binomial tail is 1.2e-5.
        let (n, p) = (f64::from(values), 511.0 / 512.0);
        let bound = n * p - crate::test_stats::z_two_sided(2e-6) * (n * p * (1.0 - p)).sqrt();
        assert!(f64::from(fine) >= bound, "{fine} of {values} below {bound}");
    }

    /// Two pixels whose seeds share a word (about 500 pairs of a 1080p
    /// frame's share each) still draw different point sets in every Sobol
    /// dimension, even over all 2^16 samples, where any two pixels of one
    /// scramble draw the same set. Seeded by the low word alone, the pairs
    /// sharing it drew the same values; with the shuffle from the high word
    /// and the scrambles from the low, the same sets in another order.
    #[test]
    fn pixels_sharing_half_their_seed_draw_different_point_sets() {
        let points = |p: PixelSampler| -> Vec<Vec<f64>> {
            let mut dims = vec![Vec::with_capacity(1 << 16); SOBOL_DIMS as usize];
            for s in 0..1 << 16 {
                let mut smp = p.sample(s);
                for d in &mut dims {
                    d.push(smp.next_1d());
                }
            }
            dims.iter_mut().for_each(|d| d.sort_by(f64::total_cmp));
            dims
        };
        let mut z = 17u64;
        for shared in [0xffff_ffff_u64, 0xffff_ffff << 32] {
            for _ in 0..2 {
                z = mix64(z);
                let other = (z & shared) | (mix64(z) & !shared);
                assert_ne!(other, z);
                let (a, b) = (
                    points(PixelSampler::from_seed(z)),
                    points(PixelSampler::from_seed(other)),
                );
                for d in 0..SOBOL_DIMS as usize {
                    assert_ne!(a[d], b[d], "dim {d} of seeds {z:#x} and {other:#x}");
                }
            }
        }
    }

    #[test]
    fn first_dimensions_are_stratified() {
        // 64 Sobol samples in 2D put exactly one point in each 8x8 cell.
        let mut cells = [0u32; 64];
        for s in 0..64 {
            let mut smp = Sampler::new(1, 10, 20, s);
            let [u, v] = smp.next_2d();
            cells[(u * 8.0) as usize * 8 + (v * 8.0) as usize] += 1;
        }
        assert!(cells.iter().all(|&c| c == 1), "{cells:?}");
    }
}
