//! Materials and their BSDFs.
//!
//! Directions are world space, unit, and point away from the surface: `wo`
//! towards the viewer, `wi` towards the light. `n` is the surface's unit
//! geometric normal turned to `wo`'s side (there are no shading normals). Values are per-channel linear RGB; pdfs are per unit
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

/// `c^e` of a Phong lobe (`c` in `[0, 1]`, `e >= 0`) as `2^(e log2 c)`,
/// from the pure-Rust libm like every transcendental of a sample. Its
/// relative error is about `|e log2 c|` ulps (below 1e-12 wherever the lobe
/// is not negligible), and it takes half the time of `libm::pow`, whose
/// last-ulp accuracy a lobe does not need (30 against 68 ns a call here;
/// glibc's `pow` takes 21 but rounds otherwise on CPUs without FMA).
#[inline]
fn lobe_pow(c: f64, e: f64) -> f64 {
    if e == 0.0 {
        // 0^0 = 1 (and 0 * log2 0 would be NaN).
        return 1.0;
    }
    libm::exp2(e * libm::log2(c))
}

/// Builds an orthonormal frame around `a` and returns `x s + y t + z a`.
#[inline]
fn around(a: DVec3, x: f64, y: f64, z: f64) -> DVec3 {
    let (s, t) = a.any_orthonormal_pair();
    s * x + t * y + a * z
}

/// `(sin 2 pi u, cos 2 pi u)` for `u` in `[0, 1)`, within a few ulps and
/// without a libm call: `4u` splits exactly into a quadrant and a
/// remainder in `[-1/2, 1/2]`, whose angle (at most pi/4) takes Taylor
/// series to the 15th and 16th powers (the next terms are below 1e-16).
/// Several times cheaper than `libm::sincos` on the hottest sampling path.
#[inline]
pub fn sin_cos_2pi(u: f64) -> (f64, f64) {
    let v = 4.0 * u;
    // Truncation is the floor here (v + 0.5 > 0), and needs no libm call.
    let q = (v + 0.5) as i64;
    let x = (v - q as f64) * std::f64::consts::FRAC_PI_2;
    let x2 = x * x;
    let s = x
        * (1.0
            + x2 * (-1.0 / 6.0
                + x2 * (1.0 / 120.0
                    + x2 * (-1.0 / 5040.0
                        + x2 * (1.0 / 362_880.0
                            + x2 * (-1.0 / 39_916_800.0
                                + x2 * (1.0 / 6_227_020_800.0
                                    + x2 * (-1.0 / 1_307_674_368_000.0))))))));
    let c = 1.0
        + x2 * (-0.5
            + x2 * (1.0 / 24.0
                + x2 * (-1.0 / 720.0
                    + x2 * (1.0 / 40_320.0
                        + x2 * (-1.0 / 3_628_800.0
                            + x2 * (1.0 / 479_001_600.0
                                + x2 * (-1.0 / 87_178_291_200.0
                                    + x2 * (1.0 / 20_922_789_888_000.0))))))));
    // Quadrant q & 3 is (s, c), (c, -s), (-s, -c), (-c, s): a swap on odd
    // quadrants, then sign flips. Selected without a branch (a jump table on
    // a random quadrant is mispredicted three times in four); flipping the
    // sign bit is exactly negation.
    let odd = (q as u64 & 1).wrapping_neg();
    let (s, c) = (s.to_bits(), c.to_bits());
    let (a, b) = ((s & !odd) | (c & odd), (c & !odd) | (s & odd));
    let flip = |x: u64, neg: i64| f64::from_bits(x ^ ((neg as u64 & 1) << 63));
    (flip(a, q >> 1), flip(b, (q + 1) >> 1))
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
                    tint * ((exponent + 2.0) / (2.0 * PI) * lobe_pow(c, exponent))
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
                    (exponent + 1.0) / (2.0 * PI) * lobe_pow(c, exponent)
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
                let (sin_phi, cos_phi) = sin_cos_2pi(u[1]);
                let z = (1.0 - u[0]).max(0.0).sqrt();
                let wi = around(n, r * cos_phi, r * sin_phi, z);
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
                let cos_a = lobe_pow(u[0], 1.0 / (exponent + 1.0));
                if cos_a <= 0.0 {
                    return None;
                }
                let sin_a = (1.0 - cos_a * cos_a).max(0.0).sqrt();
                let (sin_phi, cos_phi) = sin_cos_2pi(u[1]);
                let wi = around(r, sin_a * cos_phi, sin_a * sin_phi, cos_a);
                let cos_i = wi.dot(n);
                if cos_i <= 0.0 {
                    return None;
                }
                // cos_a^e = u / cos_a, since cos_a^(e + 1) = u: no second power.
                let pdf = (exponent + 1.0) / (2.0 * PI) * (u[0] / cos_a);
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
    fn sin_cos_2pi_matches_libm() {
        let mut worst = 0f64;
        for i in 0..=100_000u32 {
            // A spread over [0, 1) and the quadrant edges, both sides.
            let base = f64::from(i) / 100_000.0;
            for u in [base, base.next_up(), base.next_down().max(0.0)] {
                if u >= 1.0 {
                    continue;
                }
                let (s, c) = sin_cos_2pi(u);
                let (ws, wc) = libm::sincos(2.0 * PI * u);
                worst = worst.max((s - ws).abs()).max((c - wc).abs());
                assert!((s * s + c * c - 1.0).abs() < 1e-15, "u {u}");
            }
        }
        // libm's own argument 2 pi u is rounded (about 1e-16 at 2 pi).
        assert!(worst < 2e-15, "worst {worst:e}");
    }

    #[test]
    fn lobe_pow_is_pow_within_its_error_bound() {
        assert_eq!(lobe_pow(0.0, 0.0), 1.0);
        assert_eq!(lobe_pow(0.0, 3.5), 0.0);
        assert_eq!(lobe_pow(1.0, 1e4), 1.0);
        assert_eq!(lobe_pow(0.3, 1.0), 0.3);
        for i in 1..=2000u32 {
            let c = f64::from(i) / 2000.0;
            for e in [0.0, 1e-3, 0.5, 1.0 / 3.0, 2.0, 20.22, 100.0, 1998.0, 1e4] {
                let want = libm::pow(c, e);
                let got = lobe_pow(c, e);
                // The rounding of e log2 c (|y| ulps of 2^y, times ln 2),
                // plus a few ulps for log2 and exp2 themselves.
                let y = e * libm::log2(c);
                let bound = (y.abs() * std::f64::consts::LN_2 + 4.0) * f64::EPSILON;
                assert!(
                    (got - want).abs() <= bound * want,
                    "{c}^{e}: {got} vs {want}"
                );
            }
        }
    }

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

    /// `integral of h(w) dw` over the hemisphere about `n = +y`, by the
    /// midpoint rule in `(cos theta, phi)` (equal solid angles), with a
    /// bound on its error: the change from the rule on a grid half as fine.
    /// The rule's error falls fourfold when the grid is halved (it is `d^2
    /// / 24` times the change of the integrand's slope along `cos theta`;
    /// along `phi` the integrands are periodic, where it converges faster),
    /// so the change is about three times the fine rule's error. (Callers
    /// add 1e-12 for the rounding of a sum of 1.6 million terms.)
    fn hemisphere(h: impl Fn(DVec3) -> f64) -> (f64, f64) {
        let rule = |mus: usize, phis: usize| {
            let mut sum = 0.0;
            for i in 0..mus {
                let mu = (i as f64 + 0.5) / mus as f64;
                let sin = (1.0 - mu * mu).sqrt();
                for j in 0..phis {
                    let phi = 2.0 * PI * (j as f64 + 0.5) / phis as f64;
                    let (sp, cp) = libm::sincos(phi);
                    sum += h(DVec3::new(sin * cp, mu, sin * sp));
                }
            }
            sum * 2.0 * PI / (mus * phis) as f64
        };
        let fine = rule(4000, 400);
        (fine, (fine - rule(2000, 200)).abs())
    }

    /// At normal incidence each lobe's pdf integrates to 1 over the
    /// hemisphere and its `f cos` to its albedo or tint: both normalised
    /// Phong lobes (`(e + 1) / 2 pi` for the pdf, `(e + 2) / 2 pi` for `f`)
    /// and the Lambertian one.
    #[test]
    fn lobes_are_normalised_at_normal_incidence() {
        let n = DVec3::Y;
        for m in [
            Material::Diffuse {
                albedo: DVec3::splat(0.7),
            },
            Material::Glossy {
                tint: DVec3::splat(0.9),
                exponent: 0.0,
            },
            Material::Glossy {
                tint: DVec3::splat(0.9),
                exponent: 20.0,
            },
        ] {
            let want = match m {
                Material::Diffuse { albedo } => albedo.x,
                Material::Glossy { tint, .. } => tint.x,
                _ => unreachable!("only rough lobes here"),
            };
            let (pdf, pdf_err) = hemisphere(|wi| m.pdf(n, n, wi));
            let (energy, energy_err) = hemisphere(|wi| m.eval(n, n, wi).x * wi.y);
            assert!(
                pdf_err < 1e-5 && energy_err < 1e-5,
                "{m:?}: the grid is too coarse"
            );
            assert!(
                (pdf - 1.0).abs() <= pdf_err + 1e-12,
                "{m:?}: pdf integrates to {pdf} +- {pdf_err}"
            );
            assert!(
                (energy - want).abs() <= energy_err + 1e-12,
                "{m:?}: f cos integrates to {energy} +- {energy_err}"
            );
        }
    }

    /// [`Material::sample`]'s directions follow [`Material::pdf`]: for a
    /// few functions of the direction (its three components and its cosine
    /// squared), their mean over sampled directions is their integral
    /// against the pdf, and the share of samples that end the path (a
    /// glossy lobe's directions below the horizon) is the pdf's mass below
    /// it. The bound is the mean's standard error times the normal quantile
    /// of a 1e-3 false-alarm rate over all the checks (Bonferroni), plus
    /// the quadrature's error bound. The
    /// pdf is checked against `eval` and the weights by
    /// `sampled_weight_matches_eval_over_pdf`; this checks that the sampler
    /// draws from it.
    #[test]
    fn sampled_directions_follow_the_pdf() {
        use crate::render::sampler::{mix64, unit};
        use crate::test_stats::{mean_and_error, z_two_sided};
        const SAMPLES: u64 = 200_000;
        let n = DVec3::Y;
        let cases = [
            (
                Material::Diffuse {
                    albedo: DVec3::splat(0.7),
                },
                DVec3::new(0.3, 0.8, 0.1).normalize(),
            ),
            (
                Material::Glossy {
                    tint: DVec3::splat(0.9),
                    exponent: 20.0,
                },
                DVec3::new(0.3, 0.8, 0.1).normalize(),
            ),
            // A broad lobe at a grazing view: a third of it lies below
            // the horizon.
            (
                Material::Glossy {
                    tint: DVec3::splat(0.9),
                    exponent: 2.0,
                },
                DVec3::new(0.9, 0.25, -0.2).normalize(),
            ),
        ];
        let moments: [fn(DVec3) -> f64; 4] = [|w| w.x, |w| w.y, |w| w.z, |w| w.y * w.y];
        let z = z_two_sided(1e-3 / (cases.len() * (moments.len() + 1)) as f64);
        for (m, wo) in cases {
            let drawn: Vec<Option<DVec3>> = (0..SAMPLES)
                .map(|k| {
                    let u = [unit(mix64(2 * k)), unit(mix64(2 * k + 1))];
                    m.sample(n, wo, u).map(|s| s.wi)
                })
                .collect();
            let (mass, err) = hemisphere(|wi| m.pdf(n, wo, wi));
            let ended: Vec<f64> = drawn
                .iter()
                .map(|w| f64::from(u8::from(w.is_none())))
                .collect();
            let (share, se) = mean_and_error(&ended);
            assert!(
                (share - (1.0 - mass)).abs() <= z * se + err + 1e-12,
                "{m:?}: {share} +- {se} of samples end, the pdf leaves {} +- {err}",
                1.0 - mass
            );
            for (k, g) in moments.iter().enumerate() {
                let x: Vec<f64> = drawn.iter().map(|w| w.map_or(0.0, g)).collect();
                let (mean, se) = mean_and_error(&x);
                let (want, err) = hemisphere(|wi| m.pdf(n, wo, wi) * g(wi));
                assert!(
                    se > 0.0 && se < 0.01 && err < 0.1 * se,
                    "{m:?}, moment {k}: {se}"
                );
                assert!(
                    (mean - want).abs() <= z * se + err + 1e-12,
                    "{m:?}, moment {k}: {mean} +- {se} against {want} +- {err}"
                );
            }
        }
    }

    /// A scene's roughness `r` names the Phong exponent `2 / r^2 - 2`
    /// (Walter et al.'s match of a Phong lobe to a Beckmann one of
    /// roughness `r`): `r = 1` is the flat lobe, and rougher is no
    /// flatter.
    #[test]
    fn roughness_names_its_phong_exponent() {
        for (r, e) in [(1.0, 0.0), (0.5, 6.0), (0.1, 198.0), (1.5, 0.0)] {
            let got = Material::glossy_exponent(r);
            assert!(
                (got - e).abs() <= 1e-12 * e,
                "roughness {r}: {got}, not {e}"
            );
        }
    }

    /// Only a mirror is a delta lobe, and only the rough lobes take light
    /// samples (a mirror's pdf is a delta, an emitter reflects nothing).
    #[test]
    fn which_lobes_are_deltas_and_take_light_samples() {
        let c = DVec3::splat(0.5);
        let cases = [
            (Material::Diffuse { albedo: c }, false, true),
            (Material::Mirror { tint: c }, true, false),
            (
                Material::Glossy {
                    tint: c,
                    exponent: 3.0,
                },
                false,
                true,
            ),
            (Material::Emissive { radiance: c }, false, false),
        ];
        for (m, delta, light) in cases {
            assert_eq!(
                (m.is_delta(), m.wants_light_sampling()),
                (delta, light),
                "{m:?}"
            );
        }
    }
}
