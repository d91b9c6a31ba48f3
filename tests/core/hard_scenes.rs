//! Hard cases for the portal tracer (issue 6, DESIGN.md section 1 numerics).
//!
//! Each scene in `scenes/hard/` is rendered at a tiny size with every
//! portal-lighting method under both `whitted` and `path`; every render must
//! have no non-finite sample and show the property its scene file describes.
//! Each test prints how many renders (hard cases) it ran.

use std::f64::consts::PI;
use std::path::Path;

use glam::{DMat3, DVec3};
use portalfarm::render::film::FIXED_ONE;
use portalfarm::render::integrator::{Context, SampleStats, radiance};
use portalfarm::render::sampler::Sampler;
use portalfarm::render::{
    IntegratorKind, Limits, PortalLight, RenderSettings, SettingsOverrides, render_frame,
};
use portalfarm::scene::model::{SceneDesc, ShapeDesc};
use portalfarm::scene::{Scene, parse};

const INTEGRATORS: [IntegratorKind; 2] = [IntegratorKind::Whitted, IntegratorKind::Path];
/// Exactness of the film: sums are fixed point with 2^32 steps per unit.
const FIXED: f64 = 1e-9;

fn load(name: &str) -> SceneDesc {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("scenes/hard")
        .join(name);
    parse::load_file(&path).unwrap_or_else(|e| panic!("{name}: {e}"))
}

fn build(desc: &SceneDesc) -> Scene {
    Scene::build(desc).unwrap_or_else(|e| panic!("build: {e}"))
}

fn settings(size: (u32, u32), spp: u32, i: IntegratorKind, pl: PortalLight) -> RenderSettings {
    SettingsOverrides {
        width: Some(size.0),
        height: Some(size.1),
        spp: Some(spp),
        integrator: Some(i),
        portal_light: Some(pl),
        ..Default::default()
    }
    .resolve(&Default::default(), &Limits::default())
    .expect("valid settings")
}

/// Renders and returns per-pixel mean radiance; no sample may be non-finite.
fn render(scene: &Scene, s: &RenderSettings, what: &str) -> Vec<DVec3> {
    let (film, stats) = render_frame(scene, s, &|_| {});
    assert!(
        stats.non_finite.count == 0,
        "{what} {:?}/{:?}: non-finite samples {:?}",
        s.integrator,
        s.portal_light,
        &stats.non_finite.first[..stats.non_finite.first.len().min(5)]
    );
    film.pixels
        .iter()
        .map(|p| DVec3::from_array(p.mean().expect("pixel sampled").map(f64::from)))
        .collect()
}

/// [`render`]'s pixel means in f64, from the film's sums: the f32 of an
/// image rounds a difference of 1e-12 into one of an ulp of f32 (6e-8 of
/// the value), the same sign in every seed when the difference is.
fn render_f64(scene: &Scene, s: &RenderSettings, what: &str) -> Vec<DVec3> {
    let (film, stats) = render_frame(scene, s, &|_| {});
    assert_eq!(stats.non_finite.count, 0, "{what}: non-finite samples");
    film.pixels
        .iter()
        .map(|p| {
            let n = f64::from(p.count.max(1));
            DVec3::from_array(p.sum.map(|v| v as f64 / FIXED_ONE / n))
        })
        .collect()
}

/// Every (integrator, portal-lighting method) pair.
fn methods() -> impl Iterator<Item = (IntegratorKind, PortalLight)> {
    INTEGRATORS
        .into_iter()
        .flat_map(|i| PortalLight::ALL.into_iter().map(move |pl| (i, pl)))
}

/// Distance from the axis, in the plane through the target, of pixel
/// `(x, y)`'s centre for a square image of a camera looking straight at it
/// from `dist` with vertical field of view `fov_deg`, and the width of a
/// pixel there.
fn radius_of_pixel(x: u32, y: u32, n: u32, fov_deg: f64, dist: f64) -> (f64, f64) {
    let half = (fov_deg.to_radians() / 2.0).tan() * dist;
    let h = f64::from(n) / 2.0;
    let u = ((f64::from(x) + 0.5) / h - 1.0) * half;
    let v = ((f64::from(y) + 0.5) / h - 1.0) * half;
    ((u * u + v * v).sqrt(), 2.0 * half / f64::from(n))
}

/// The scene rotated by `angle` about the z axis and then moved by `off`.
/// Portals: `Rz(a) Rz(theta) Ry(phi) Rz(rho) = Rz(a + theta) ...`.
fn transform(desc: &SceneDesc, angle: f64, off: DVec3) -> SceneDesc {
    let r = DMat3::from_rotation_z(angle);
    let pt = |p: [f64; 3]| (r * DVec3::from_array(p) + off).to_array();
    let v = |p: [f64; 3]| (r * DVec3::from_array(p)).to_array();
    let mut d = desc.clone();
    d.camera.eye = pt(d.camera.eye);
    d.camera.target = pt(d.camera.target);
    d.camera.up = v(d.camera.up);
    for s in &mut d.shapes {
        match s {
            ShapeDesc::Sphere { center, .. } => *center = pt(*center),
            ShapeDesc::Plane { point, normal, .. } => {
                *point = pt(*point);
                *normal = v(*normal);
            }
            ShapeDesc::Quad {
                origin,
                edge1,
                edge2,
                ..
            } => {
                *origin = pt(*origin);
                *edge1 = v(*edge1);
                *edge2 = v(*edge2);
            }
            ShapeDesc::Disc { center, normal, .. } => {
                *center = pt(*center);
                *normal = v(*normal);
            }
        }
    }
    for m in &mut d.meshes {
        for p in &mut m.positions {
            *p = pt(*p);
        }
    }
    for l in &mut d.point_lights {
        l.position = pt(l.position);
    }
    for p in &mut d.portals {
        p.center = pt(p.center);
        p.theta += angle;
    }
    d
}

fn report(case: &str, renders: usize, detail: &str) {
    eprintln!("hard_scenes: {case}: {renders} renders ok; {detail}");
}

/// Grazing views: the eye a hair off the portal's plane, from both sides
/// and exactly in it. Only the sky (0.5) and an emitter (2) can be seen, so
/// every pixel lies in [0.5, 2]; a darker pixel is a lost or stuck ray.
#[test]
fn grazing_views_of_a_portal() {
    let base = load("grazing.obj");
    let mut renders = 0;
    let mut through = 0;
    for elev in [1e-2, 1e-5, 1e-9, 1e-14, 0.0, -1e-9, -1e-2] {
        let mut desc = base.clone();
        desc.camera.eye = [-5.0, 0.0, 5.0 * elev];
        let scene = build(&desc);
        for (i, pl) in methods() {
            let px = render(&scene, &settings((16, 16), 4, i, pl), "grazing");
            renders += 1;
            for (k, c) in px.iter().enumerate() {
                for ch in c.to_array() {
                    assert!(
                        (0.5 - FIXED..=2.0 + FIXED).contains(&ch),
                        "grazing elev {elev:e} {i:?}/{pl:?}: pixel {k} = {c}"
                    );
                }
                if c.x > 0.5 + FIXED {
                    through += 1;
                }
            }
        }
    }
    assert!(through > 0, "the emitter was never seen through the portal");
    report(
        "grazing",
        renders,
        &format!("{through} pixels saw the emitter through the portal"),
    );
}

/// Rays at the rim: inside the disc exactly 1, outside exactly 0, rim pixels
/// in [0, 1]; and single rays aimed at exact rim points give 0 or 1.
#[test]
fn rays_aimed_exactly_at_the_rim() {
    let desc = load("rim.obj");
    let scene = build(&desc);
    let n = 32;
    let mut renders = 0;
    let mut rim_rays = 0;
    let mut rim_through = 0;
    for (i, pl) in methods() {
        let s = settings((n, n), 4, i, pl);
        let px = render(&scene, &s, "rim");
        renders += 1;
        for y in 0..n {
            for x in 0..n {
                let (r, w) = radius_of_pixel(x, y, n, 40.0, 4.0);
                let c = px[(y * n + x) as usize];
                for ch in c.to_array() {
                    assert!((-FIXED..=1.0 + FIXED).contains(&ch), "rim: {x},{y} = {c}");
                }
                if r < 1.0 - 1.5 * w {
                    assert_eq!(c, DVec3::ONE, "rim {i:?}/{pl:?}: speckle inside at {x},{y}");
                } else if r > 1.0 + 1.5 * w {
                    assert_eq!(c, DVec3::ZERO, "rim {i:?}/{pl:?}: light outside at {x},{y}");
                }
            }
        }
        // Rays from the eye through exact rim points (as exact as f64 is),
        // including the four where u^2 + v^2 = 1 holds exactly.
        let ctx = Context::new(&scene, &s);
        let p = &scene.portals[0];
        let eye = DVec3::new(0.0, 0.0, 4.0);
        for k in 0..720 {
            let a = f64::from(k) * PI / 360.0;
            let (u, v) = match k % 180 {
                0 => (a.cos().round(), a.sin().round()),
                _ => (a.cos(), a.sin()),
            };
            let target = p.point(u, v);
            let ray = portalfarm::geometry::Ray::new(eye, (target - eye).normalize());
            let mut sampler = Sampler::new(1, 0, 0, k);
            let mut st = SampleStats::default();
            let l = radiance(&ctx, ray, &mut sampler, &mut st);
            rim_rays += 1;
            assert!(
                l == DVec3::ZERO || l == DVec3::ONE,
                "rim ray at ({u}, {v}) {i:?}/{pl:?}: {l}"
            );
            if l == DVec3::ONE {
                rim_through += 1;
            }
        }
    }
    report(
        "rim",
        renders,
        &format!("{rim_rays} exact-rim rays, {rim_through} went through"),
    );
}

/// A portal set into the floor: every pixel well inside the disc shows the
/// emitter on the far side (exactly 3), here and 1e5 from the origin.
#[test]
fn portal_set_into_the_floor() {
    let base = load("floor.obj");
    let n = 32;
    let mut renders = 0;
    let mut inside = 0;
    for off in [DVec3::ZERO, DVec3::splat(1e5)] {
        let scene = build(&transform(&base, 0.0, off));
        for (i, pl) in methods() {
            let px = render(&scene, &settings((n, n), 4, i, pl), "floor");
            renders += 1;
            for y in 0..n {
                for x in 0..n {
                    let (r, w) = radius_of_pixel(x, y, n, 40.0, 4.0);
                    if r < 1.0 - 1.5 * w {
                        inside += 1;
                        let c = px[(y * n + x) as usize];
                        assert!(
                            (c - DVec3::splat(3.0)).abs().max_element() <= FIXED,
                            "floor speckle at {x},{y} (offset {off}) {i:?}/{pl:?}: {c}"
                        );
                    }
                }
            }
        }
    }
    report(
        "floor",
        renders,
        &format!("{inside} pixels inside the disc, all showing the far side"),
    );
}

/// Two portals facing each other 1e-6 apart: inside the discs every path
/// ends at the portal-depth limit (exactly black); nothing leaks through the
/// gap. Also 1e5 from the origin and at the largest allowed depth.
#[test]
fn facing_portals_a_hair_apart() {
    let base = load("facing.obj");
    let n = 24;
    let mut renders = 0;
    for off in [DVec3::ZERO, DVec3::splat(1e5)] {
        let scene = build(&transform(&base, 0.0, off));
        for (i, pl) in methods() {
            for depth in [8, 32] {
                if depth == 32 && pl != PortalLight::Mis {
                    continue;
                }
                let mut s = settings((n, n), 2, i, pl);
                s.max_portal_depth = depth;
                let px = render(&scene, &s, "facing");
                renders += 1;
                for y in 0..n {
                    for x in 0..n {
                        let (r, w) = radius_of_pixel(x, y, n, 40.0, 5.0);
                        if r < 1.0 - 1.5 * w {
                            let c = px[(y * n + x) as usize];
                            assert_eq!(
                                c,
                                DVec3::ZERO,
                                "leak through the gap at {x},{y} (offset {off}) {i:?}/{pl:?}"
                            );
                        }
                    }
                }
            }
        }
    }
    report(
        "facing",
        renders,
        "every disc pixel ended at the depth limit",
    );
}

/// Portals of very different sizes (1e-3 and 1e3, both ways): the image
/// through the pair equals the image of the world mapped by `T_{Q->P}`.
/// Camera rays are the same in both, so pixels can differ only where a
/// sample lies within rounding (~1e-12 of the view) of a sphere's outline:
/// the expected number of such samples is far below one per frame; we allow
/// one pixel per frame, off by at most one sample.
#[test]
fn portals_of_very_different_sizes() {
    let n = 24;
    let spp = 4;
    let mut renders = 0;
    let mut differing = 0;
    for (portal, direct) in [
        ("sizes-small.obj", "sizes-small-direct.obj"),
        ("sizes-large.obj", "sizes-large-direct.obj"),
    ] {
        let a = build(&load(portal));
        let b = build(&load(direct));
        for (i, pl) in methods() {
            let s = settings((n, n), spp, i, pl);
            let pa = render(&a, &s, portal);
            let pb = render(&b, &s, direct);
            renders += 2;
            let mut bad = 0;
            for (k, (x, y)) in pa.iter().zip(&pb).enumerate() {
                let d = (*x - *y).abs().max_element();
                if d > FIXED {
                    bad += 1;
                    assert!(
                        d <= 2.0 / f64::from(spp) + FIXED,
                        "{portal} {i:?}/{pl:?}: pixel {k}: {x} vs {y}"
                    );
                }
                // The emitters must actually be in view (not all sky).
            }
            assert!(bad <= 1, "{portal} {i:?}/{pl:?}: {bad} pixels differ");
            differing += bad;
            let lit = pa.iter().filter(|c| c.x > 0.5).count();
            assert!(lit > 10 && lit < pa.len(), "{portal}: {lit} emitter pixels");
        }
    }
    report(
        "sizes",
        renders,
        &format!("{differing} pixels differed by one sample"),
    );
}

use crate::stats_support::t_critical;

#[test]
fn t_critical_matches_tables() {
    assert!((t_critical(10.0, 0.05) - 2.228).abs() < 2e-3);
    assert!((t_critical(6.0, 0.01) - 3.707).abs() < 2e-3);
}

/// Block means (luminance) of one render, `block` x `block` pixels.
fn blocks(px: &[DVec3], w: u32, h: u32, block: u32) -> Vec<f64> {
    let mut out = Vec::new();
    for by in (0..h).step_by(block as usize) {
        for bx in (0..w).step_by(block as usize) {
            let mut sum = 0.0;
            let mut k = 0.0;
            for y in by..(by + block).min(h) {
                for x in bx..(bx + block).min(w) {
                    sum += px[(y * w + x) as usize].dot(DVec3::splat(1.0 / 3.0));
                    k += 1.0;
                }
            }
            out.push(sum / k);
        }
    }
    out
}

/// The whole scene moved 1e5 from the origin, and also rotated, renders the
/// same as the original within the noise. Each of `R` seeds renders both,
/// so the two share their random numbers and differ only where rounding
/// sends a path another way: the test is on the per-seed differences of
/// each block (a paired t test, its variance measured from the seeds),
/// Bonferroni-corrected over every block, method and variant. An unpaired
/// test (Welch's, as if the renders were independent) has the noise of
/// both renders in its bound, and passed a 20 % bias (this one fails at
/// 0.01 %).
///
/// Beside the noise, a difference the same in every seed: the moved scene
/// computes its geometry from coordinates known to ulp(1e5) = 1.5e-11, so
/// deterministic parts (`naive`'s quadrature of the portal's irradiance,
/// a shading point's cosines) differ by rounding, found up to 6e-9 of a
/// block's value. `ROUNDING` allows 1e-6 of it, a hundred times more.
#[test]
fn scene_moved_far_and_rotated_matches_original() {
    const R: usize = 12;
    const ROUNDING: f64 = 1e-6;
    const ALPHA: f64 = 1e-3;
    let (w, h, spp, block) = (16u32, 12u32, 8u32, 4u32);
    let base = load("moved-base.obj");
    let variants = [
        (
            "moved 1e5",
            transform(&base, 0.0, DVec3::new(1e5, -1e5, 1e5)),
        ),
        (
            "rotated 0.7 and moved 1e5",
            transform(&base, 0.7, DVec3::new(-1e5, 1e5, 1e5)),
        ),
    ];
    let orig = build(&base);
    let moved: Vec<(&str, Scene)> = variants.iter().map(|(n, d)| (*n, build(d))).collect();
    let nb = (w.div_ceil(block) * h.div_ceil(block)) as usize;
    let tests = methods().count() * moved.len() * nb;
    let t = t_critical(R as f64 - 1.0, ALPHA / tests as f64);
    // Per seed, the block means of one render.
    let rep = |scene: &Scene, i, pl| -> Vec<Vec<f64>> {
        (0..R as u64)
            .map(|seed| {
                let mut s = settings((w, h), spp, i, pl);
                s.seed = 1000 + seed;
                blocks(&render_f64(scene, &s, "moved"), w, h, block)
            })
            .collect()
    };
    let mut renders = 0;
    let mut worst = 0.0f64;
    for (i, pl) in methods() {
        let o = rep(&orig, i, pl);
        renders += R;
        for (name, scene) in &moved {
            let m = rep(scene, i, pl);
            renders += R;
            for b in 0..nb {
                let d: Vec<f64> = m.iter().zip(&o).map(|(m, o)| m[b] - o[b]).collect();
                let mean = d.iter().sum::<f64>() / R as f64;
                let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (R as f64 - 1.0);
                let se = (var / R as f64).sqrt();
                let bound = t * se + FIXED + ROUNDING * o[0][b].abs().max(m[0][b].abs());
                worst = worst.max(mean.abs() / bound);
                assert!(
                    mean.abs() <= bound,
                    "{name} {i:?}/{pl:?}: block {b} (original {}): mean difference {mean:e} (bound {bound:e}: t {t:.1} se {se:e}; per seed {d:?})",
                    o[0][b]
                );
            }
        }
    }
    report(
        "moved/rotated",
        renders,
        &format!("worst block difference {worst:.2} of its bound (t {t:.1}, {tests} tests)"),
    );
}

/// A chain of 12 portal pairs: visible through to the end iff the portal
/// depth limit allows 12 traversals; otherwise black, never anything else.
#[test]
fn portal_chain_deeper_than_the_limit() {
    let scene = build(&load("chain.obj"));
    let mut renders = 0;
    for (i, pl) in methods() {
        for (depth, want) in [(8, 0.0), (11, 0.0), (12, 1.0), (32, 1.0)] {
            let mut s = settings((12, 12), 2, i, pl);
            s.max_portal_depth = depth;
            let px = render(&scene, &s, "chain");
            renders += 1;
            for (k, c) in px.iter().enumerate() {
                assert_eq!(
                    *c,
                    DVec3::splat(want),
                    "chain of 12 with limit {depth} {i:?}/{pl:?}: pixel {k}"
                );
            }
        }
    }
    report("chain", renders, "limits 8, 11 black; 12, 32 see the end");
}

/// Lights behind the linked portal: their virtual images lie in front of the
/// entry portal, one behind every floor point that looks at it. No light can
/// come through: every pixel is exactly 0. Control: with the lights moved in
/// front of the linked portal the floor is lit by every method but
/// `whitted`/`none` (which has no way to reach them).
#[test]
fn light_whose_virtual_image_lies_behind_the_viewer() {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/hard/light-behind.obj"),
    )
    .expect("read");
    let behind = build(&parse::parse_str(&text, None).expect("parse"));
    let control_text = text
        .replace("pointlight 50 4 0", "pointlight 50 2 0")
        .replace("pointlight 50 7 0", "pointlight 50 1 0")
        .replace(
            "quad 49.5 4.5 -0.5  1 0 0  0 0 1  light",
            "quad 49.5 1.5 -0.5  0 0 1  1 0 0  light",
        );
    assert_ne!(control_text, text);
    let control = build(&parse::parse_str(&control_text, None).expect("parse"));
    let mut renders = 0;
    for (i, pl) in methods() {
        let s = settings((16, 16), 4, i, pl);
        let px = render(&behind, &s, "light-behind");
        renders += 1;
        for (k, c) in px.iter().enumerate() {
            assert_eq!(
                *c,
                DVec3::ZERO,
                "light behind q leaks {i:?}/{pl:?}: pixel {k}"
            );
        }
        let px = render(&control, &s, "light-front");
        renders += 1;
        let total: f64 = px.iter().map(|c| c.x).sum();
        if i == IntegratorKind::Whitted && pl == PortalLight::None {
            assert_eq!(total, 0.0);
        } else {
            assert!(total > 0.0, "control not lit {i:?}/{pl:?}");
        }
    }
    report("light-behind", renders, "no leak; control lit");
}

/// A mesh with degenerate triangles renders exactly like the same mesh with
/// the zero-area triangles removed (they are never hit).
#[test]
fn mesh_with_degenerate_triangles() {
    let desc = load("degenerate.obj");
    let mut clean = desc.clone();
    let mut removed = 0;
    for m in &mut clean.meshes {
        let pos = m.positions.clone();
        let keep: Vec<bool> = m
            .triangles
            .iter()
            .map(|t| {
                let [a, b, c] = t.map(|k| DVec3::from_array(pos[k as usize]));
                (b - a).cross(c - a) != DVec3::ZERO
            })
            .collect();
        removed += keep.iter().filter(|k| !**k).count();
        let mut it = keep.iter();
        m.triangles.retain(|_| *it.next().unwrap_or(&true));
        let mut it = keep.iter();
        m.materials.retain(|_| *it.next().unwrap_or(&true));
    }
    assert_eq!(removed, 4, "the scene's four zero-area triangles");
    let a = build(&desc);
    let b = build(&clean);
    let mut renders = 0;
    for (i, pl) in methods() {
        let s = settings((20, 15), 4, i, pl);
        let pa = render(&a, &s, "degenerate");
        let pb = render(&b, &s, "degenerate-clean");
        renders += 2;
        assert_eq!(
            pa, pb,
            "degenerate triangles changed the image {i:?}/{pl:?}"
        );
    }
    report(
        "degenerate",
        renders,
        &format!("{removed} zero-area triangles changed nothing"),
    );
}

/// Renders each case at 32x32, 1 spp and depth 1 with every integrator and
/// method, and asserts that every pixel is lit: a scene whose one light
/// nothing can hide gets light from each pixel's one direct-light sample.
/// Returns the renders and the pixels checked.
fn every_pixel_lit(cases: &[(&str, &SceneDesc)]) -> (usize, usize) {
    let (mut renders, mut pixels) = (0, 0);
    for &(what, desc) in cases {
        let scene = build(desc);
        for (i, pl) in methods() {
            let mut s = settings((32, 32), 1, i, pl);
            s.max_depth = 1;
            let px = render(&scene, &s, what);
            renders += 1;
            let dark: Vec<usize> = (0..px.len())
                .filter(|&k| px[k].max_element() <= 0.0)
                .collect();
            assert!(
                dark.is_empty(),
                "{what} {i:?}/{pl:?}: {} of {} pixels unlit, first {:?}",
                dark.len(),
                px.len(),
                &dark[..dark.len().min(5)]
            );
            pixels += px.len();
        }
    }
    (renders, pixels)
}

/// Surfaces seen from far away: every pixel of `far-view.obj` (a floor at
/// y = 0.04, 3000 from the camera, under one area light that nothing can
/// hide) gets light from its single sample of direct light, for every
/// method; and so it does with the floor at 0.7, and with the scene moved
/// 1e5 along x and the camera 50 000 away.
#[test]
fn surfaces_seen_from_far_away_do_not_shadow_themselves() {
    let near = load("far-view.obj");
    let mut far = near.clone();
    far.camera.eye = [1e5, 30_000.04, 40_000.0];
    far.camera.target[0] = 1e5;
    far.camera.vfov_deg = 0.018;
    for s in &mut far.shapes {
        match s {
            ShapeDesc::Plane { point: c, .. }
            | ShapeDesc::Sphere { center: c, .. }
            | ShapeDesc::Quad { origin: c, .. } => c[0] += 1e5,
            ShapeDesc::Disc { center: c, .. } => c[0] += 1e5,
        }
    }
    let mut high = near.clone();
    high.camera.eye[1] += 0.66;
    high.camera.target[1] = 0.7;
    if let Some(ShapeDesc::Plane { point, .. }) = high.shapes.first_mut() {
        point[1] = 0.7;
    }
    let (renders, pixels) = every_pixel_lit(&[
        ("3000 away", &near),
        ("3000 away, floor at 0.7", &high),
        ("50 000 away, moved 1e5", &far),
    ]);
    report(
        "far-view",
        renders,
        &format!("{pixels} floor pixels seen from 3000 and 50 000 away, none unlit"),
    );
}

/// A ground sphere of radius 1e4 seen 42-67 units away (and one of 1e5,
/// 70-190 away):
/// every pixel of `planet.obj` gets light from its one sample of direct
/// light, for every method. A point on such a sphere is known only to
/// about ulp(1e4), and spawned rays found the sphere again at t near
/// 1e-12: 295 of 1024 pixels shadowed themselves.
#[test]
fn a_planet_sized_ground_does_not_shadow_itself() {
    let planet = load("planet.obj");
    let mut larger = planet.clone();
    // Its horizon is farther: the view too (70-190 away).
    larger.camera.target = [0.0, -0.11, -110.0];
    for s in &mut larger.shapes {
        if let ShapeDesc::Sphere { center, radius, .. } = s {
            (center[1], *radius) = (-1e5, 1e5);
        }
    }
    let (renders, pixels) = every_pixel_lit(&[("radius 1e4", &planet), ("radius 1e5", &larger)]);
    report(
        "planet",
        renders,
        &format!("{pixels} pixels of ground spheres of radius 1e4 and 1e5, none unlit"),
    );
}

/// `desc` with its camera's eye and target and its spheres' centres moved
/// by `at`.
fn moved(desc: &SceneDesc, at: impl Fn([f64; 3]) -> [f64; 3]) -> SceneDesc {
    let mut d = desc.clone();
    d.camera.eye = at(d.camera.eye);
    d.camera.target = at(d.camera.target);
    for s in &mut d.shapes {
        if let ShapeDesc::Sphere { center, .. } = s {
            *center = at(*center);
        }
    }
    d
}

/// A small sphere far from the origin is seen (`far-sphere.obj`): the skin
/// that keeps a large sphere from shadowing itself was 2^-40 of `|centre| +
/// radius`, 9 units for a sphere of radius 1 at 1e13, so a camera 4 units
/// away saw through it. Now it is at most 2^-20 of the radius (such a
/// sphere's points have coordinates as large as its centre's, whose spawn
/// offset covers them).
#[test]
fn a_small_sphere_far_from_the_origin_is_seen() {
    let far = load("far-sphere.obj");
    let nearer = moved(&far, |p| [p[0] * 1e-4, p[1], p[2]]);
    let (renders, pixels) = every_pixel_lit(&[("at 1e13", &far), ("at 1e9", &nearer)]);
    report(
        "far sphere",
        renders,
        &format!("{pixels} pixels of a sphere of radius 1 at 1e13 and 1e9, none unlit"),
    );
}

/// A small sphere light far from the origin lights the floor under it as
/// it does at the origin (`far-sphere-light.obj`): a point sampled on it
/// is known to about an ulp of its coordinates (2e-3 at 1e13), far more
/// than the relative slack shadow rays once had, and the light shadowed
/// its own samples about half the time. Per pixel, the difference of the two
/// renders (the same random numbers) must average zero within the t bound
/// of its own standard error for a false alarm of 1e-3 over the
/// integrators, plus a billionth of the level (renders that agree to their
/// rounding have no spread to bound them).
#[test]
fn a_far_sphere_light_does_not_shadow_itself() {
    let far = load("far-sphere-light.obj");
    let mut near = moved(&far, |p| [p[0] - 1e13, p[1], p[2]]);
    for s in &mut near.shapes {
        if let ShapeDesc::Quad {
            origin,
            edge1,
            edge2,
            ..
        } = s
        {
            (*origin, *edge1, *edge2) = ([-1e6, 0.0, -1e6], [2e6, 0.0, 0.0], [0.0, 0.0, 2e6]);
        }
    }
    let (far, near) = (build(&far), build(&near));
    let mut renders = 0;
    for i in INTEGRATORS {
        let mut s = settings((24, 24), 16, i, PortalLight::None);
        s.max_depth = 1;
        let (a, b) = (render(&far, &s, "far"), render(&near, &s, "near"));
        renders += 2;
        let d: Vec<f64> = a.iter().zip(&b).map(|(a, b)| a.x - b.x).collect();
        let n = d.len() as f64;
        let mean = d.iter().sum::<f64>() / n;
        let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let se = (var / n).sqrt();
        let level = b.iter().map(|p| p.x).sum::<f64>() / n;
        assert!(
            level > 0.1,
            "{i:?}: the floor is lit at the origin ({level})"
        );
        assert!(
            mean.abs() <= t_critical(n - 1.0, 1e-3 / INTEGRATORS.len() as f64) * se + 1e-9 * level,
            "{i:?}: far minus near {mean:.4} (standard error {se:.4}), near {level:.4}"
        );
    }
    report(
        "far sphere light",
        renders,
        "a sphere light at 1e13 lights its floor as one at the origin does",
    );
}

/// A plane is the same plane whatever point on it the file names: the
/// floor of `point-light.obj` given at `1e11 0 -3e10` instead of the origin
/// renders the same bytes, for every method. The point once set the scene's
/// coordinate scale, and with it a flush gap of 5.7e-3: shadow rays to the
/// point light stopped testing surfaces 5.8 units short of it, and the box
/// around the light let it shine straight onto the floor.
#[test]
fn a_plane_named_by_a_far_point_is_the_same_plane() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/point-light.obj");
    let near = parse::load_file(&path).unwrap_or_else(|e| panic!("point-light.obj: {e}"));
    let mut far = near.clone();
    let mut floors = 0;
    for s in &mut far.shapes {
        if let ShapeDesc::Plane { point, .. } = s {
            assert_eq!(*point, [0.0; 3], "the floor passes through the origin");
            *point = [1e11, 0.0, -3e10];
            floors += 1;
        }
    }
    assert_eq!(floors, 1);
    let (near, far) = (build(&near), build(&far));
    let mut renders = 0;
    for (i, pl) in methods() {
        let s = settings((16, 12), 2, i, pl);
        let (a, b) = (render(&near, &s, "origin"), render(&far, &s, "far point"));
        renders += 2;
        let differ = a.iter().zip(&b).filter(|(a, b)| a != b).count();
        assert_eq!(
            differ,
            0,
            "{i:?}/{pl:?}: {differ} of {} pixels differ",
            a.len()
        );
    }
    report(
        "far plane point",
        renders,
        "a floor named by a point 1e11 away renders as one named at the origin",
    );
}

/// The count of hard cases, for the record.
#[test]
fn count_of_hard_cases() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/hard");
    let files = std::fs::read_dir(&dir)
        .expect("scenes/hard")
        .filter(|e| {
            e.as_ref()
                .is_ok_and(|e| e.path().extension().is_some_and(|x| x == "obj"))
        })
        .count();
    eprintln!(
        "hard_scenes: 14 hard cases (grazing, rim, floor, facing, sizes, moved/rotated, chain, light-behind, degenerate, far-view, planet, far sphere, far sphere light, far plane point) in {files} scene files, each with {} integrator x method pairs",
        INTEGRATORS.len() * PortalLight::ALL.len()
    );
    assert_eq!(files, 16);
}
