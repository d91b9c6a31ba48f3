//! Light sources the integrators sample directly.
//!
//! Area lights are emissive surfaces (quads, discs, spheres, triangles) that
//! emit from their front side; point lights have an intensity in W/sr.
//! Lights are chosen in proportion to their power, a fixed table built with
//! the scene, so the choice is a pure function of the sample's numbers.

use glam::DVec3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Light {
    /// Emissive surface `surface` (index into the scene's surfaces).
    Area {
        surface: u32,
        radiance: DVec3,
        area: f64,
    },
    Point {
        position: DVec3,
        intensity: DVec3,
    },
}

/// A point chosen on a light.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightPoint {
    pub p: DVec3,
    /// Unit front normal of the emitter at `p` (zero for a point light).
    pub n: DVec3,
    /// Emitted radiance (area) or intensity (point).
    pub emission: DVec3,
    /// Area density of choosing `p` given this light; 0 for a point light.
    pub pdf_area: f64,
}

impl LightPoint {
    /// How far short of this point a shadow ray to it must stop, beyond
    /// the ray's relative slack: the point is known to about an ulp of each
    /// of its coordinates, so up to `sum ulp(p_i) |n_i|` off the emitter's
    /// surface along its normal, and that much over `cos` along a ray in
    /// direction `d` at `acos(cos)` to the normal (four times over, grazing
    /// angles counted as 2^-10). Near the origin it is far below the
    /// relative slack and changes nothing; a sphere light of radius 1 at
    /// 1e13 (an ulp of 2e-3) shadowed its own samples about half the time
    /// without it. Zero for a point light, which is its own exact point.
    pub fn shadow_slack(&self, d: DVec3) -> f64 {
        if self.pdf_area == 0.0 {
            return 0.0;
        }
        let off = (self.p.abs() * f64::EPSILON).dot(self.n.abs());
        4.0 * off / d.dot(self.n).abs().max(1.0 / 1024.0)
    }
}

pub fn luminance(c: DVec3) -> f64 {
    0.2126 * c.x + 0.7152 * c.y + 0.0722 * c.z
}

impl Light {
    pub fn is_delta(&self) -> bool {
        matches!(self, Light::Point { .. })
    }
    /// Emitted power (luminance), the weight for choosing this light.
    pub fn power(&self) -> f64 {
        match *self {
            Light::Area { radiance, area, .. } => luminance(radiance) * area * std::f64::consts::PI,
            Light::Point { intensity, .. } => luminance(intensity) * 4.0 * std::f64::consts::PI,
        }
    }
}

/// Power-proportional choice among lights.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LightTable {
    /// Inclusive running sums of power, normalised to end at 1.
    cdf: Vec<f64>,
    pmf: Vec<f64>,
}

impl LightTable {
    pub fn new(lights: &[Light]) -> LightTable {
        let powers: Vec<f64> = lights.iter().map(|l| l.power().max(0.0)).collect();
        // Divided by the largest before summing: finite powers whose sum
        // overflows (two lights of 1e308) must not all get probability 0.
        // An infinite power (validation refuses it) leaves the table empty.
        let largest = powers.iter().fold(0.0_f64, |m, &p| m.max(p));
        if !(largest > 0.0 && largest.is_finite()) {
            return LightTable {
                cdf: Vec::new(),
                pmf: vec![0.0; lights.len()],
            };
        }
        let scaled: Vec<f64> = powers.iter().map(|p| p / largest).collect();
        let total: f64 = scaled.iter().sum();
        let pmf: Vec<f64> = scaled.iter().map(|p| p / total).collect();
        let mut acc = 0.0;
        let mut cdf: Vec<f64> = pmf
            .iter()
            .map(|p| {
                acc += p;
                acc
            })
            .collect();
        if let Some(last) = cdf.last_mut() {
            *last = 1.0;
        }
        LightTable { cdf, pmf }
    }

    /// Index of the light chosen by `u` in `[0, 1)`, if any light emits.
    #[inline]
    pub fn choose(&self, u: f64) -> Option<usize> {
        if self.cdf.is_empty() {
            return None;
        }
        let i = self.cdf.partition_point(|&c| c <= u);
        let i = i.min(self.cdf.len() - 1);
        // Skip zero-power entries that share a cdf value.
        (self.pmf[i] > 0.0).then_some(i)
    }

    #[inline]
    pub fn pmf(&self, light: usize) -> f64 {
        self.pmf.get(light).copied().unwrap_or(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(intensity: f64) -> Light {
        Light::Point {
            position: DVec3::ZERO,
            intensity: DVec3::splat(intensity),
        }
    }

    #[test]
    fn powers_whose_sum_overflows_keep_their_shares() {
        // Each power is 4 pi 1e307, finite; their sum is not.
        let table = LightTable::new(&[point(1e307), point(1e307), point(0.0)]);
        assert_eq!((table.pmf(0), table.pmf(1), table.pmf(2)), (0.5, 0.5, 0.0));
        assert_eq!(table.choose(0.25), Some(0));
        assert_eq!(table.choose(0.75), Some(1));
    }

    #[test]
    fn shares_follow_power() {
        let table = LightTable::new(&[point(1.0), point(3.0)]);
        assert!((table.pmf(0) - 0.25).abs() < 1e-15);
        assert!((table.pmf(1) - 0.75).abs() < 1e-15);
        assert_eq!(LightTable::new(&[point(0.0)]).choose(0.5), None);
    }
}
