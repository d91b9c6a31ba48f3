//! Light sources the integrators sample directly.
//!
//! Area lights are emissive surfaces (quads, discs, spheres, triangles) that
//! emit from their front side; point lights have an intensity in W/sr.
//! Lights are chosen in proportion to their power, a fixed table built with
//! the scene, so the choice is a pure function of the sample's numbers.

use glam::DVec3;

use crate::geometry::Ray;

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
    /// How much less exact than a plane's the emitter's own hit distance is
    /// (at least 1): `|e1| |e2| / |e1 x e2|` for a triangle, whose
    /// Möller-Trumbore distance loses `1 / sin` of its angle at `a`; 1 for
    /// every other shape; for a point light `1 / GRAZING` if a surface is
    /// flush with it, else 1. Scales the flush gap of
    /// [`LightPoint::shadow_span`].
    pub rounding: f64,
}

/// Shallowest cosine a flush gap is divided by: along rays more grazing
/// than this, surfaces within `gap * 1024` along the ray count as flush.
pub const GRAZING: f64 = 1.0 / 1024.0;

impl LightPoint {
    /// Where a shadow ray `ray` (unit direction, from any origin: a shading
    /// point or a portal exit) meets this point's emitter, and where it must
    /// stop testing surfaces: `Some((t_surfaces, t_light))`, both in units of
    /// the ray's length; `None` if the emitter faces away from the ray.
    ///
    /// `t_light` is where the ray crosses the emitter's tangent plane at `p`
    /// (for a point light, its closest approach to `p`), computed from the
    /// ray itself: the spawn offset, the rounding of the direction and, after
    /// teleports, of every mapped leg only move the ray sideways off `p`, and
    /// this crossing is where the ray really meets the emitter, whatever the
    /// path's bookkeeping of its length says. `gap` is how far apart along
    /// their normal two surfaces may lie and still count as one plane
    /// (`Scene::flush_gap`, already times [`LightPoint::rounding`]).
    /// `t_surfaces = t_light - gap / cos`, `cos` the emitter's cosine
    /// (at least [`GRAZING`]). A point light, which has none, stops one
    /// `gap` short: its `rounding` is `1 / GRAZING` if a surface comes
    /// within the scene's widest gap of it, else 1 (`Scene::build`).
    ///
    /// Why that is enough: `p` lies off the emitter's surface by a few
    /// roundings of the coordinates it is made from, the emitter's own hit
    /// distance is off by a few roundings of `(c - o) . n` over `cos` (times
    /// `rounding`), and so is `t_light`: in all under about 50 ulps of
    /// `|o|∞ + |c|∞`, over `cos`, with every rounding at its worst, against a
    /// gap of 2^8 ulps of `|o|∞` plus the scene's largest coordinate. So the emitter never shadows its own
    /// point, and neither does a surface flush with it (a light set into a
    /// ceiling, a portal or panel coplanar with it), whose hit is off by as
    /// much; a surface farther than `gap` in front of the light along its
    /// normal is tested. Nothing depends on the length of the ray: the old
    /// relative stop, 1e-7 of it, let a cover 5e-5 under a light 1000 away
    /// pass light that no BSDF path could reach.
    #[inline]
    pub fn shadow_span(&self, ray: &Ray, gap: f64) -> Option<(f64, f64)> {
        if self.pdf_area == 0.0 {
            let t = (self.p - ray.o).dot(ray.d);
            return Some((t - gap, t));
        }
        span_to_plane(ray, self.p, self.n, gap)
    }
}

/// [`LightPoint::shadow_span`] for a point `p` of a flat emitter, or of any
/// disc or plane a shadow ray aims at (a portal, for `naive`), whose normal
/// `n` faces the ray: `(t_surfaces, t_plane)`, where `ray` crosses the
/// plane through `p` and where it must stop testing surfaces, `gap` (world
/// units, along `n`) before that; `None` if the plane faces away.
#[inline]
pub fn span_to_plane(ray: &Ray, p: DVec3, n: DVec3, gap: f64) -> Option<(f64, f64)> {
    let dn = ray.d.dot(n);
    // A NaN direction must not reach the division either.
    if dn >= 0.0 || dn.is_nan() {
        return None;
    }
    let t = (p - ray.o).dot(n) / dn;
    Some((t - gap / (-dn).max(GRAZING), t))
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

    /// The span's contract at its edges: a plane that faces away from the
    /// ray, or is met edge-on, or a NaN direction, has no span (its callers
    /// count that as a shadow).
    #[test]
    fn no_span_to_a_plane_facing_away_or_edge_on() {
        let ray = Ray::new(DVec3::ZERO, DVec3::Y);
        let p = DVec3::new(0.0, 2.0, 0.0);
        assert_eq!(span_to_plane(&ray, p, -DVec3::Y, 0.5), Some((1.5, 2.0)));
        assert_eq!(span_to_plane(&ray, p, DVec3::Y, 0.5), None);
        assert_eq!(span_to_plane(&ray, p, DVec3::X, 0.5), None);
        let nan = Ray::new(DVec3::ZERO, DVec3::new(f64::NAN, 1.0, 0.0));
        assert_eq!(span_to_plane(&nan, p, -DVec3::Y, 0.5), None);
    }
}
