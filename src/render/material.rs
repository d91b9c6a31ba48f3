//! Materials and their BSDFs.
//!
//! Directions are world space, unit, and point away from the surface: `wo`
//! towards the viewer, `wi` towards the light. `n` is the unit shading normal
//! turned to `wo`'s side. Values are per-channel linear RGB; pdfs are per unit
//! solid angle. All materials only reflect.

use std::f64::consts::{FRAC_1_PI, PI};

use glam::DVec3;

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    Diffuse {
        albedo: DVec3,
    },
    Mirror {
        tint: DVec3,
    },
    /// Normalised modified-Phong lobe about the mirror direction, after
    /// Cook et al.'s distributed glossy reflection; `exponent >= 0`.
    Glossy {
        tint: DVec3,
        exponent: f64,
    },
    Emissive {
        radiance: DVec3,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BsdfSample {
    pub wi: DVec3,
    /// `f cos / pdf` (for a delta lobe: the tint).
    pub weight: DVec3,
    /// Solid-angle pdf; meaningless when `delta`.
    pub pdf: f64,
    pub delta: bool,
}

#[inline]
pub fn reflect(wo: DVec3, n: DVec3) -> DVec3 {
    2.0 * wo.dot(n) * n - wo
}

/// Builds an orthonormal frame around `a` and returns `x s + y t + z a`.
#[inline]
fn around(a: DVec3, x: f64, y: f64, z: f64) -> DVec3 {
    let (s, t) = a.any_orthonormal_pair();
    s * x + t * y + a * z
}

impl Material {
    /// Phong exponent for a roughness in (0, 1]: rough 1 is a broad lobe.
    pub fn glossy_exponent(roughness: f64) -> f64 {
        (2.0 / (roughness * roughness) - 2.0).max(0.0)
    }

    #[inline]
    pub fn is_delta(&self) -> bool {
        matches!(self, Material::Mirror { .. })
    }

    #[inline]
    pub fn is_emissive(&self) -> bool {
        matches!(self, Material::Emissive { .. })
    }

    /// Whether a light-sampling estimate at this surface makes sense.
    #[inline]
    pub fn wants_light_sampling(&self) -> bool {
        matches!(self, Material::Diffuse { .. } | Material::Glossy { .. })
    }

    /// The BSDF value `f(wo, wi)` (zero for delta lobes).
    #[inline]
    pub fn eval(&self, n: DVec3, wo: DVec3, wi: DVec3) -> DVec3 {
        let cos_i = wi.dot(n);
        if cos_i <= 0.0 {
            return DVec3::ZERO;
        }
        match *self {
            Material::Diffuse { albedo } => albedo * FRAC_1_PI,
            Material::Glossy { tint, exponent } => {
                let c = reflect(wo, n).dot(wi);
                if c <= 0.0 {
                    DVec3::ZERO
                } else {
                    tint * ((exponent + 2.0) / (2.0 * PI) * c.powf(exponent))
                }
            }
            Material::Mirror { .. } | Material::Emissive { .. } => DVec3::ZERO,
        }
    }

    /// Solid-angle pdf of [`Material::sample`] choosing `wi`.
    #[inline]
    pub fn pdf(&self, n: DVec3, wo: DVec3, wi: DVec3) -> f64 {
        let cos_i = wi.dot(n);
        if cos_i <= 0.0 {
            return 0.0;
        }
        match *self {
            Material::Diffuse { .. } => cos_i * FRAC_1_PI,
            Material::Glossy { exponent, .. } => {
                let c = reflect(wo, n).dot(wi);
                if c <= 0.0 {
                    0.0
                } else {
                    (exponent + 1.0) / (2.0 * PI) * c.powf(exponent)
                }
            }
            Material::Mirror { .. } | Material::Emissive { .. } => 0.0,
        }
    }

    /// Samples an incident direction. `None` when the path ends here.
    #[inline]
    pub fn sample(&self, n: DVec3, wo: DVec3, u: [f64; 2]) -> Option<BsdfSample> {
        match *self {
            Material::Diffuse { albedo } => {
                // Cosine-weighted hemisphere (Malley's method).
                let r = u[0].sqrt();
                let phi = 2.0 * PI * u[1];
                let z = (1.0 - u[0]).max(0.0).sqrt();
                let wi = around(n, r * phi.cos(), r * phi.sin(), z);
                let pdf = wi.dot(n) * FRAC_1_PI;
                (pdf > 0.0).then_some(BsdfSample {
                    wi,
                    weight: albedo,
                    pdf,
                    delta: false,
                })
            }
            Material::Mirror { tint } => Some(BsdfSample {
                wi: reflect(wo, n),
                weight: tint,
                pdf: 1.0,
                delta: true,
            }),
            Material::Glossy { tint, exponent } => {
                let r = reflect(wo, n);
                let cos_a = u[0].powf(1.0 / (exponent + 1.0));
                let sin_a = (1.0 - cos_a * cos_a).max(0.0).sqrt();
                let phi = 2.0 * PI * u[1];
                let wi = around(r, sin_a * phi.cos(), sin_a * phi.sin(), cos_a);
                let cos_i = wi.dot(n);
                if cos_i <= 0.0 {
                    return None;
                }
                let pdf = (exponent + 1.0) / (2.0 * PI) * cos_a.powf(exponent);
                if pdf <= 0.0 {
                    return None;
                }
                // f cos / pdf = tint (e + 2) / (e + 1) cos_i
                let weight = tint * ((exponent + 2.0) / (exponent + 1.0) * cos_i);
                Some(BsdfSample {
                    wi,
                    weight,
                    pdf,
                    delta: false,
                })
            }
            Material::Emissive { .. } => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampled_weight_matches_eval_over_pdf() {
        let n = DVec3::new(0.0, 1.0, 0.0);
        let wo = DVec3::new(0.3, 0.8, 0.1).normalize();
        for m in [
            Material::Diffuse {
                albedo: DVec3::splat(0.7),
            },
            Material::Glossy {
                tint: DVec3::splat(0.9),
                exponent: 20.0,
            },
        ] {
            for i in 0..64 {
                let u = [(i as f64 + 0.5) / 64.0, ((i * 37 % 64) as f64 + 0.5) / 64.0];
                if let Some(s) = m.sample(n, wo, u) {
                    let f = m.eval(n, wo, s.wi);
                    let pdf = m.pdf(n, wo, s.wi);
                    assert!((pdf - s.pdf).abs() < 1e-9 * pdf.max(1.0));
                    let w = f * s.wi.dot(n) / pdf;
                    assert!((w - s.weight).length() < 1e-9, "{w} vs {}", s.weight);
                }
            }
        }
    }
}
