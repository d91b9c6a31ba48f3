//! Light gathered at a rough surface point: direct light and the portal
//! estimators of DESIGN.md section 2.
//!
//! Every estimator returns radiance reflected towards `wo` (the BSDF and
//! cosine are applied) and counts the rays it traces. Only emitters are
//! gathered here; the background is found by BSDF sampling alone.

use std::f64::consts::PI;

use glam::DVec3;

use super::mis::{self, Segment, Technique, Vertex};
use super::{Context, SampleStats};
use crate::geometry::Ray;
use crate::geometry::ray::{spawn, spawn_to};
use crate::geometry::shapes::concentric_disc;
use crate::render::light::span_to_plane;
use crate::render::material::Material;
use crate::render::sampler::SampleSource;
use crate::render::settings::PortalLight;
use crate::scene::build::HitKind;

/// Dimensions each bounce's portal estimators may read: at most 2 per
/// disc point (64 portals x 1024 points), 3 per listed chain and `mis`'s
/// choice whether to sample the discs, under
/// the default limits (a test holds them to it).
const PORTAL_DIMS_PER_BOUNCE: u32 = 1 << 18;

/// Dimension where the portal estimators of bounce `b` start reading
/// numbers: far past the Sobol dimensions, so their variable count never
/// shifts the stratified dimensions of later bounces, and far enough from
/// the next bounce's that no two vertices of a path share a number.
pub(crate) const fn portal_dims(bounce: u32) -> u32 {
    (1 << 20) + bounce * PORTAL_DIMS_PER_BOUNCE
}

/// What a light-seeking ray found.
#[derive(Debug, Clone, Copy)]
pub struct EmitterHit {
    pub emission: DVec3,
    pub light: Option<u32>,
    pub seg: Segment,
    /// Cosine at the emitter between its front normal and the way back.
    pub cos_z: f64,
}

/// Follows `ray` through up to `budget` portals until it meets a surface;
/// returns what it found if that is the front of an emitter.
pub fn trace_light(
    ctx: &Context,
    mut ray: Ray,
    budget: u32,
    stats: &mut SampleStats,
) -> Option<EmitterHit> {
    let scene = ctx.scene;
    let mut seg = Segment::new();
    loop {
        stats.rays += 1;
        let hit = scene.intersect(&ray, f64::INFINITY)?;
        match hit.kind {
            HitKind::Portal { index, hit: ph } => {
                if seg.len >= budget as usize {
                    return None;
                }
                let p = &scene.portals[index as usize];
                let q = &scene.portals[p.link];
                if !seg.cross(index, hit.t, -ray.d.dot(p.n), p.radius, q.radius) {
                    return None;
                }
                ray = p.teleport(q, &ray, &ph);
            }
            HitKind::Surface { .. } => {
                seg.travel(hit.t);
                let Some(Material::Emissive { radiance }) = scene.material_of(&hit.kind) else {
                    return None;
                };
                let cos_z = -ray.d.dot(hit.n);
                return (cos_z > 0.0).then_some(EmitterHit {
                    emission: *radiance,
                    light: scene.light_of(&hit.kind),
                    seg,
                    cos_z,
                });
            }
        }
    }
}

/// All light gathered at `v` for one sample: direct light, then portal
/// light by the render's estimator.
pub fn gather(
    ctx: &Context,
    v: &Vertex,
    bounce: u32,
    sampler: &mut impl SampleSource,
    stats: &mut SampleStats,
) -> DVec3 {
    let mut l = DVec3::ZERO;
    if !ctx.scene.lights.is_empty() {
        l += connect(ctx, v, &[], sampler, stats);
    }
    if v.budget == 0 || ctx.scene.portals.is_empty() {
        return l;
    }
    let next = sampler.dimension();
    sampler.set_dimension(portal_dims(bounce));
    l += match ctx.tech.portal_light {
        PortalLight::None => DVec3::ZERO,
        PortalLight::Naive => naive(ctx, v, sampler, stats),
        PortalLight::Center => center(ctx, v, stats),
        PortalLight::Stochastic => disc_samples(ctx, v, sampler, stats),
        PortalLight::Image => image(ctx, v, sampler, stats),
        PortalLight::Mis => {
            // Read before either technique, so the choice never depends
            // on how many numbers `image` took.
            let sample_discs = sampler.next_1d() < mis::DISC_SHARE;
            let mut l = image(ctx, v, sampler, stats);
            if sample_discs {
                l += disc_samples(ctx, v, sampler, stats) / mis::DISC_SHARE;
            }
            l
        }
    };
    sampler.set_dimension(next);
    l
}

/// The `image` estimator over every followed chain the path's budget allows.
fn image(
    ctx: &Context,
    v: &Vertex,
    sampler: &mut impl SampleSource,
    stats: &mut SampleStats,
) -> DVec3 {
    let scene = ctx.scene;
    let mut l = DVec3::ZERO;
    for &(start, len) in &scene.chains.list {
        let chain = &scene.chains.portals[start as usize..start as usize + len as usize];
        if chain.len() > v.budget as usize || !scene.portals[chain[0] as usize].in_front(v.p) {
            continue;
        }
        l += connect(ctx, v, chain, sampler, stats);
    }
    l
}

/// Light sampling through portal chain `chain` (entry portals; empty for
/// direct light): choose a light and a point `z` on it, map `z` back to its
/// virtual image `z_v` through the chain, and check that the straight path
/// `x -> z_v` really crosses each portal of the chain in turn and reaches
/// `z` unoccluded.
fn connect(
    ctx: &Context,
    v: &Vertex,
    chain: &[u16],
    sampler: &mut impl SampleSource,
    stats: &mut SampleStats,
) -> DVec3 {
    let scene = ctx.scene;
    let u_light = sampler.next_1d();
    let u_point = sampler.next_2d();
    let Some(li) = scene.light_table.choose(u_light) else {
        return DVec3::ZERO;
    };
    let Some(lp) = scene.sample_light(li, u_point) else {
        return DVec3::ZERO;
    };
    let pmf = scene.light_table.pmf(li);
    // Virtual image: T_{Q->P} applied from the last portal back to the first.
    let mut zv = lp.p;
    let mut scale = 1.0;
    for &pi in chain.iter().rev() {
        let p = &scene.portals[pi as usize];
        let q = &scene.portals[p.link];
        zv = q.map_point(p, zv);
        scale *= p.radius / q.radius;
    }
    let to = zv - v.p;
    let dist = to.length();
    if !(dist > 0.0 && dist.is_finite()) {
        return DVec3::ZERO;
    }
    let wi = to / dist;
    let cos_x = wi.dot(v.n);
    if cos_x <= 0.0 {
        return DVec3::ZERO;
    }
    let f = v.material.eval(v.n, v.wo, wi);
    if f == DVec3::ZERO {
        return DVec3::ZERO;
    }
    let mut seg = Segment::new();
    let (mut ray, mut remaining) = spawn_to(v.p, v.n, zv);
    for &pi in chain {
        stats.rays += 1;
        let Some(hit) = scene.intersect(&ray, remaining) else {
            return DVec3::ZERO;
        };
        let HitKind::Portal { index, hit: ph } = hit.kind else {
            return DVec3::ZERO;
        };
        if index != u32::from(pi) {
            return DVec3::ZERO;
        }
        let p = &scene.portals[pi as usize];
        let q = &scene.portals[p.link];
        seg.cross(index, hit.t, -ray.d.dot(p.n), p.radius, q.radius);
        remaining = (remaining - hit.t) * (q.radius / p.radius);
        ray = p.teleport(q, &ray, &ph);
    }
    stats.rays += 1;
    if scene.occluded_to_light(&ray, &lp) {
        return DVec3::ZERO;
    }
    if lp.pdf_area == 0.0 {
        // Point light: its virtual image has intensity I s^2.
        return f * lp.emission * (cos_x * scale * scale / (dist * dist * pmf));
    }
    let cos_z = -ray.d.dot(lp.n);
    if cos_z <= 0.0 {
        return DVec3::ZERO;
    }
    seg.virtual_len = dist;
    seg.scale = scale;
    let w = mis::weight(ctx, v, &seg, Some(li as u32), cos_z, wi, Technique::Light);
    f * lp.emission * (w * cos_x * cos_z * scale * scale / (dist * dist * pmf * lp.pdf_area))
}

/// Directions towards points `y` of a portal's disc, with the BSDF and
/// cosine at `x` and the cosine at the portal; `None` if `y` cannot
/// contribute.
#[inline]
fn towards(v: &Vertex, y: DVec3, portal_n: DVec3) -> Option<(DVec3, f64, DVec3, f64, f64)> {
    let to = y - v.p;
    let d2 = to.length_squared();
    let wi = to / d2.sqrt();
    let cos_x = wi.dot(v.n);
    let cos_p = -wi.dot(portal_n);
    if cos_x <= 0.0 || cos_p <= 0.0 || !d2.is_finite() {
        return None;
    }
    let f = v.material.eval(v.n, v.wo, wi);
    (f != DVec3::ZERO).then_some((wi, cos_x, f, cos_p, d2))
}

/// Paper method 3 (`stochastic`): `N` uniform points on each portal's
/// disc, each ray teleported and traced; in `mis` mode the same samples,
/// weighted against BSDF and light sampling.
fn disc_samples(
    ctx: &Context,
    v: &Vertex,
    sampler: &mut impl SampleSource,
    stats: &mut SampleStats,
) -> DVec3 {
    let scene = ctx.scene;
    let n = ctx.settings.portal_samples;
    let mis = ctx.tech.portal_light == PortalLight::Mis;
    let mut l = DVec3::ZERO;
    for (pi, portal) in scene.portals.iter().enumerate() {
        if !portal.in_front(v.p) {
            continue;
        }
        for _ in 0..n {
            let (a, b) = concentric_disc(sampler.next_2d());
            let Some((wi, cos_x, f, cos_p, d2)) = towards(v, portal.point(a, b), portal.n) else {
                continue;
            };
            let Some(eh) = trace_light(ctx, spawn(v.p, v.n, wi), v.budget, stats) else {
                continue;
            };
            if eh.seg.len == 0 || usize::from(eh.seg.chain[0]) != pi {
                continue;
            }
            let w = if mis {
                mis::weight(
                    ctx,
                    v,
                    &eh.seg,
                    eh.light,
                    eh.cos_z,
                    wi,
                    Technique::PortalDisc,
                )
            } else {
                1.0
            };
            l += f * eh.emission * (w * cos_x * cos_p * portal.area() / (d2 * f64::from(n)));
        }
    }
    l
}

/// Paper method 2 (`center`): one ray to each portal's centre, traced
/// through; what it finds stands for the whole disc.
fn center(ctx: &Context, v: &Vertex, stats: &mut SampleStats) -> DVec3 {
    let scene = ctx.scene;
    let mut l = DVec3::ZERO;
    for (pi, portal) in scene.portals.iter().enumerate() {
        if !portal.in_front(v.p) {
            continue;
        }
        let Some((wi, cos_x, f, cos_p, d2)) = towards(v, portal.center, portal.n) else {
            continue;
        };
        let Some(eh) = trace_light(ctx, spawn(v.p, v.n, wi), v.budget, stats) else {
            continue;
        };
        if eh.seg.len == 0 || usize::from(eh.seg.chain[0]) != pi {
            continue;
        }
        l += f * eh.emission * (cos_x * cos_p * portal.area() / d2);
    }
    l
}

/// Paper method 1 (`naive`): each portal is a diffuse area light of
/// radiance `E_Q / pi`, shadow-tested like one.
fn naive(
    ctx: &Context,
    v: &Vertex,
    sampler: &mut impl SampleSource,
    stats: &mut SampleStats,
) -> DVec3 {
    let scene = ctx.scene;
    let n = ctx.settings.portal_samples;
    let mut l = DVec3::ZERO;
    for portal in &scene.portals {
        let radiance = scene.portal_irradiance(portal.link) / PI;
        if radiance == DVec3::ZERO || !portal.in_front(v.p) {
            continue;
        }
        for _ in 0..n {
            let (a, b) = concentric_disc(sampler.next_2d());
            let y = portal.point(a, b);
            let Some((_, cos_x, f, cos_p, d2)) = towards(v, y, portal.n) else {
                continue;
            };
            stats.rays += 1;
            // Surfaces and other portals are tested up to the flush gap
            // before the disc, as a shadow ray to a light is: a cover just
            // in front of the portal blocks it (stopping 1e-9 of the
            // length short, one 1e-6 in front of a portal 1000 away did
            // not), the portal itself never does.
            let (ray, _) = spawn_to(v.p, v.n, y);
            let Some((stop, _)) = span_to_plane(&ray, y, portal.n, scene.flush_gap(ray.o)) else {
                continue;
            };
            if scene.occluded(&ray, stop) {
                continue;
            }
            l += f * radiance * (cos_x * cos_p * portal.area() / (d2 * f64::from(n)));
        }
    }
    l
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::sampler::Sampler;
    use crate::render::settings::{Limits, SettingsOverrides};
    use crate::test_stats::{mean_and_error, z_two_sided};

    /// Portal `p` (radius 1/2) two units above the origin faces down at
    /// it. Its link `q`, five units under the floor and ten aside, faces
    /// down too, two units above a 2.4x2.4 light of radiance 2 facing up:
    /// every line from near the origin through `p`'s disc lands on the
    /// light's virtual image (a disc of radius 1 of it), and points near
    /// the origin are behind `q` and see the light below their horizon. A
    /// second, smaller light below the origin is seen through no portal
    /// and lights no point near the origin, but shares the light choice.
    const UNDER_A_PORTAL: &str = "\
camera 0 0.5 -3  0 0.5 0  0 1 0  40
material light emissive 2 2 2
quad 8.8 -7 -1.2  0 0 2.4  2.4 0 0  light
quad -0.5 -10 -0.5  0 0 1  1 0 0  light
portal p  0 2 0  -1.5707963267949 1.5707963267949 0  0.5 q
portal q  10 -5 0  -1.5707963267949 1.5707963267949 0  0.5 p
";

    const ALBEDO: f64 = 0.5;
    const L: f64 = 2.0;
    const R: f64 = 0.5;
    const H: f64 = 2.0;
    /// Disc points per portal per estimate.
    const PORTAL_SAMPLES: u32 = 3;

    /// What [`estimates`] found.
    struct Estimates {
        /// One estimate per sample (the three channels are equal).
        l: Vec<f64>,
        /// The rays the estimates traced.
        rays: u64,
        /// The scene's `E_Q` at `q`'s centre.
        e_q: f64,
    }

    /// The light gathered with `pl` for samples `0..samples` at a diffuse
    /// point `x` of [`UNDER_A_PORTAL`] facing `n`.
    fn estimates(pl: PortalLight, x: DVec3, n: DVec3, samples: u32) -> Estimates {
        estimates_in(UNDER_A_PORTAL, pl, x, n, samples)
    }

    /// [`estimates`] in the scene of `text`; `e_q` is 0 without a portal
    /// past `x = 5`.
    fn estimates_in(text: &str, pl: PortalLight, x: DVec3, n: DVec3, samples: u32) -> Estimates {
        let scene = crate::scene::build::test_scene(text);
        let settings = SettingsOverrides {
            portal_light: Some(pl),
            portal_samples: Some(PORTAL_SAMPLES),
            ..SettingsOverrides::default()
        }
        .resolve(&scene.defaults, &Limits::default())
        .expect("settings");
        let ctx = Context::new(&scene, &settings);
        let material = Material::Diffuse {
            albedo: DVec3::splat(ALBEDO),
        };
        let v = Vertex {
            p: x,
            n,
            wo: n,
            material: &material,
            budget: 8,
            // BSDF sampling is not a technique here, so light arriving
            // through `p` is weighted between light and disc sampling
            // alone and the estimate has the whole of it.
            bsdf_continues: false,
        };
        let mut stats = SampleStats::default();
        let l = (0..samples)
            .map(|s| {
                let mut sampler = Sampler::new(settings.seed, 0, 0, s);
                let l = gather(&ctx, &v, 0, &mut sampler, &mut stats);
                assert!(l.x == l.y && l.y == l.z, "{pl:?}: {l}");
                l.x
            })
            .collect();
        let q = scene.portals.iter().position(|p| p.center.x > 5.0);
        Estimates {
            l,
            rays: stats.rays,
            e_q: q.map_or(0.0, |q| scene.portal_irradiance(q).x),
        }
    }

    /// A point light on the shading point itself (set on a floor, the
    /// floor's point under it) adds nothing, not a NaN.
    #[test]
    fn a_point_light_on_the_shading_point_adds_nothing() {
        let text = "camera 0 1 3  0 0 0  0 1 0  40\npointlight 0 0 0  1 1 1\n";
        let got = estimates_in(text, PortalLight::Mis, DVec3::ZERO, DVec3::Y, 4);
        assert_eq!(got.l, [0.0; 4]);
    }

    /// A unit normal tilted from +y by `a` radians towards -x.
    fn tilted(a: f64) -> DVec3 {
        DVec3::new(-libm::sin(a), libm::cos(a), 0.0)
    }

    /// `center` is one ray to the disc's centre (and its continuation from
    /// `q`): the disc's area at the cosines and distance of that ray, with
    /// no variance.
    #[test]
    fn center_gives_the_discs_area_seen_at_its_centre() {
        let (x, n) = (DVec3::new(0.5, 0.0, -0.25), tilted(0.3));
        let got = estimates(PortalLight::Center, x, n, 1);
        assert_eq!(got.rays, 2);
        let got = got.l;
        let to = DVec3::new(0.0, H, 0.0) - x;
        let w = to.normalize();
        let (cos_x, cos_p) = (w.dot(n), w.y);
        let want = ALBEDO / PI * L * cos_x * cos_p * PI * R * R / to.length_squared();
        assert!(
            (got[0] - want).abs() <= 1e-12 * want,
            "center {} vs {want}",
            got[0]
        );
    }

    /// On the disc's axis, at a point whose normal is tilted by `a`, the
    /// disc subtends a projected solid angle of `cos a pi r^2 / (h^2 +
    /// r^2)` (the tilt's sideways part cancels over the round cone). The
    /// unbiased estimators must average `f L` times that, and `naive` `f
    /// E_Q / pi` times it (the disc as a diffuse light), within bounds from
    /// their samples.
    #[test]
    fn disc_estimators_give_the_closed_form_on_the_axis() {
        let a = 0.4;
        let f = ALBEDO / PI;
        let disc = libm::cos(a) * PI * R * R / (H * H + R * R);
        // A false alarm of 1e-3 over the four estimators (Bonferroni);
        // 16 384 samples of a bounded integrand each.
        let alpha = 1e-3 / 4.0;
        let samples = 16_384;
        let e_q = estimates(PortalLight::Naive, DVec3::ZERO, tilted(a), 1).e_q;
        assert!(e_q > 0.0);
        for (pl, want) in [
            (PortalLight::Stochastic, f * L * disc),
            (PortalLight::Image, f * L * disc),
            (PortalLight::Mis, f * L * disc),
            (PortalLight::Naive, f * (e_q / PI) * disc),
        ] {
            let got = estimates(pl, DVec3::ZERO, tilted(a), samples);
            // Rays: a disc point's to `p` and its continuation from `q`; a
            // shadow ray to `p`'s disc; a light point's line to `p` and on
            // from `q` if it crosses `p`, else only the first. (Direct
            // light traces none: the light is behind the point.)
            let hits = got.l.iter().filter(|&&l| l > 0.0).count() as u64;
            let rays = u64::from(samples);
            match pl {
                PortalLight::Stochastic => {
                    assert_eq!(got.rays, 2 * u64::from(PORTAL_SAMPLES) * rays);
                }
                PortalLight::Naive => assert_eq!(got.rays, u64::from(PORTAL_SAMPLES) * rays),
                PortalLight::Image => assert_eq!(got.rays, rays + hits),
                _ => {}
            }
            assert_mean(pl, &got.l, want, alpha);
        }
    }

    /// The mean of `x` differs from `want` by less than its standard error
    /// times the two-sided normal quantile of `alpha` (the samples are
    /// many and bounded), and that error is small enough (5 %) for the
    /// bound to mean something.
    fn assert_mean(pl: PortalLight, x: &[f64], want: f64, alpha: f64) {
        let z = z_two_sided(alpha);
        let (mean, se) = mean_and_error(x);
        assert!(se > 0.0 && se < 0.05 * want, "{pl:?}: {se} of {want}");
        assert!(
            (mean - want).abs() <= z * se,
            "{pl:?}: mean {mean} +- {se}, closed form {want}"
        );
    }

    /// The point of [`UNDER_A_PORTAL`] under `p` (radius 1/4), now linked
    /// to `q` (radius 1, scale 1/4) twelve units above `p2` (radius 2), so
    /// that `p2` looks like a disc of radius 1/2 three units past `p`, and
    /// is narrower: `q2` (radius 2) lies two units above a 6x6 light. Through
    /// the chain `p, p2` the light is seen in `p2`'s virtual disc, the same
    /// closed form with its radius and distance, `rho = 1/2` and `D = 5`.
    /// (A light sample's search for `p2` past `q` is measured in `q`'s
    /// space: 12.8 units, of 3.2 virtual ones.)
    #[test]
    fn disc_estimators_give_the_closed_form_through_a_chain_of_two() {
        let text = "\
camera 0 0.5 -3  0 0.5 0  0 1 0  40
material light emissive 2 2 2
quad 17 -7 -3  0 0 6  6 0 0  light
portal p   0 2 0    -1.5707963267949 1.5707963267949 0  0.25 q
portal q   10 -5 0  -1.5707963267949 1.5707963267949 0  1 p
portal p2  10 -17 0  1.5707963267949 1.5707963267949 0  2 q2
portal q2  20 -5 0  -1.5707963267949 1.5707963267949 0  2 p2
";
        let a = 0.4;
        let (rho, d) = (0.5, 5.0);
        let want = ALBEDO / PI * L * libm::cos(a) * PI * rho * rho / (d * d + rho * rho);
        // A false alarm of 1e-3 over the three estimators (Bonferroni).
        let alpha = 1e-3 / 3.0;
        for pl in [
            PortalLight::Stochastic,
            PortalLight::Image,
            PortalLight::Mis,
        ] {
            let got = estimates_in(text, pl, DVec3::ZERO, tilted(a), 16_384);
            assert_mean(pl, &got.l, want, alpha);
        }
    }

    /// Off the axis, through an oblique pair that magnifies: `p` (radius
    /// `r`) faces down `h` above the origin and the point lies `a` aside
    /// with its normal up, so `p`'s disc subtends the view factor of a
    /// parallel disc seen off its axis, `F = (1 - (a^2 + h^2 - r^2) /
    /// sqrt((a^2 + h^2 + r^2)^2 - 4 a^2 r^2)) / 2`, a projected solid angle
    /// of `pi F`. `q` (radius `r / 3`) is turned every way (no angle of its
    /// frame zero or a right angle), under the floor, with a small light
    /// facing it just in front of it that every line through `p` meets:
    /// what the pair passes is radiance, so the estimators must average
    /// `f L pi F` whatever the frames and the scale.
    #[test]
    fn disc_estimators_give_the_closed_form_off_the_axis_of_an_oblique_magnifying_pair() {
        let (a, h, r): (f64, f64, f64) = (0.6, 1.0, 0.3);
        let (theta, phi, rho) = (0.7, 2.1, 0.4);
        let (b, t, n) = crate::geometry::portal::frame(theta, phi, rho);
        let q = DVec3::new(20.0, -5.0, -3.0);
        // Lines through `p` leave `q` at most 42 degrees off its normal
        // (`atan((a + r) / h)`), so 0.05 in front of `q` they lie within
        // `r / 3 + 0.05 tan 42` = 0.145 of its centre: a light of half
        // side 0.3 takes them all and stays below the floor.
        let side = 0.3;
        let corner = q + 0.05 * n - side * (b + t);
        let (e1, e2) = (2.0 * side * t, 2.0 * side * b);
        let v = |v: DVec3| format!("{:?} {:?} {:?}", v.x, v.y, v.z);
        let text = format!(
            "camera 0 0.5 -3  0 0.5 0  0 1 0  40\n\
             material light emissive 2 2 2\n\
             quad {}  {}  {}  light\n\
             portal p  0 {h:?} 0  -1.5707963267949 1.5707963267949 0  {r:?} q\n\
             portal q  {}  {theta:?} {phi:?} {rho:?}  {:?} p\n",
            v(corner),
            v(e1),
            v(e2),
            v(q),
            r / 3.0,
        );
        // (`t x b = -n`: the light faces `q`.)
        assert!((e1.cross(e2).normalize() + n).length() < 1e-12);
        let (a2, h2, r2) = (a * a, h * h, r * r);
        let view = 0.5 * (1.0 - (a2 + h2 - r2) / ((a2 + h2 + r2).powi(2) - 4.0 * a2 * r2).sqrt());
        let want = ALBEDO / PI * L * PI * view;
        // A false alarm of 1e-3 over the three estimators (Bonferroni).
        let alpha = 1e-3 / 3.0;
        let x = DVec3::new(a, 0.0, 0.0);
        for pl in [
            PortalLight::Stochastic,
            PortalLight::Image,
            PortalLight::Mis,
        ] {
            let got = estimates_in(&text, pl, x, DVec3::Y, 16_384);
            assert_mean(pl, &got.l, want, alpha);
        }
    }

    /// A point light one unit in front of `q` (radius 1/4, so `p`, radius
    /// 1/2, doubles it) has its virtual image `2 + 2 x 1` units above the
    /// point, of intensity `I s^2`: `E = I s^2 cos a / D^2` through
    /// `image` and `mis`. A second light, below the point's horizon and
    /// seen through no portal, halves each light's choice, which the
    /// estimates must undo.
    #[test]
    fn a_point_light_through_a_pair_gives_its_virtual_images_irradiance() {
        let text = "\
camera 0 0.5 -3  0 0.5 0  0 1 0  40
pointlight 10 -6 0  3 3 3
pointlight 0 -10 0  3 3 3
portal p  0 2 0   -1.5707963267949 1.5707963267949 0  0.5 q
portal q  10 -5 0  -1.5707963267949 1.5707963267949 0  0.25 p
";
        let (a, i, s, d) = (0.4, 3.0, 2.0, 4.0);
        let want = ALBEDO / PI * i * s * s * libm::cos(a) / (d * d);
        // A false alarm of 1e-3 over the two estimators (Bonferroni).
        let alpha = 1e-3 / 2.0;
        for pl in [PortalLight::Image, PortalLight::Mis] {
            let got = estimates_in(text, pl, DVec3::ZERO, tilted(a), 4096);
            assert_mean(pl, &got.l, want, alpha);
        }
    }

    /// With a light between the point and `p`, covering all of `p`, the
    /// portal estimators add nothing: what their rays find is that light,
    /// which direct light sampling counts already. Each sample equals the
    /// one without portal light (the direct light reads the same numbers;
    /// it is 0 where it chose another light).
    #[test]
    fn a_portal_behind_a_light_adds_nothing_through_it() {
        let text = format!("{UNDER_A_PORTAL}quad -0.5 1 -0.5  1 0 0  0 0 1  light\n");
        let (x, n) = (DVec3::ZERO, tilted(0.4));
        let direct = estimates_in(&text, PortalLight::None, x, n, 64).l;
        assert!(direct.iter().any(|&l| l > 0.0));
        for pl in PortalLight::ALL {
            assert_eq!(estimates_in(&text, pl, x, n, 64).l, direct, "{pl:?}");
        }
    }

    /// The most a bounce can read fits its share, and the last bounce's
    /// share fits a `u32` dimension.
    #[test]
    fn bounces_never_share_portal_dimensions() {
        let render = crate::render::Limits::default();
        let scene = crate::scene::validate::Limits::default();
        let most = 2 * scene.max_portals as u64 * u64::from(render.max_portal_samples)
            + 3 * crate::scene::build::MAX_CHAINS as u64
            + 1;
        assert!(most <= u64::from(PORTAL_DIMS_PER_BOUNCE), "{most}");
        let last = u64::from(portal_dims(render.max_depth)) + u64::from(PORTAL_DIMS_PER_BOUNCE);
        assert!(last <= u64::from(u32::MAX));
    }
}
