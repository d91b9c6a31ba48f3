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

#[derive(Debug, Clone)]
pub struct Sampler {
    pixel_seed: u64,
    index: u32,
    dim: u32,
    /// Sobol dimensions come four at a time (`sample_4d`, SIMD): the last
    /// set computed, and which set it is (`u32::MAX`: none yet).
    cache: [f32; 4],
    cache_set: u32,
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
fn unit(bits: u64) -> f64 {
    (bits >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

impl Sampler {
    /// Sampler for sample `index` of pixel `(x, y)` of a job with `seed`.
    #[inline]
    pub fn new(seed: u64, x: u32, y: u32, index: u32) -> Sampler {
        let pixel = (u64::from(y) << 32) | u64::from(x);
        Sampler {
            pixel_seed: mix64(mix64(seed ^ 0x5851_f42d_4c95_7f2d) ^ pixel),
            index,
            dim: 0,
            cache: [0.0; 4],
            cache_set: u32::MAX,
        }
    }

    /// Jumps to dimension `dim`, so each stage of a path reads its own
    /// dimensions however many the stages before it consumed.
    #[inline]
    pub fn set_dimension(&mut self, dim: u32) {
        self.dim = dim;
    }

    #[inline]
    pub fn dimension(&self) -> u32 {
        self.dim
    }

    #[inline]
    pub fn next_1d(&mut self) -> f64 {
        let d = self.dim;
        self.dim = self.dim.wrapping_add(1);
        // Sobol supports 2^16 samples per pixel (settings enforce it).
        if d < SOBOL_DIMS && self.index < (1 << 16) {
            let set = d / 4;
            if set != self.cache_set {
                self.cache = sobol_burley::sample_4d(self.index, set, self.pixel_seed as u32);
                self.cache_set = set;
            }
            let v = f64::from(self.cache[(d % 4) as usize]);
            // f32 in [0, 1) stays below 1 as f64.
            v.min(1.0 - f64::EPSILON)
        } else {
            unit(mix64(
                self.pixel_seed ^ mix64((u64::from(self.index) << 32) | u64::from(d)),
            ))
        }
    }

    #[inline]
    pub fn next_2d(&mut self) -> [f64; 2] {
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
