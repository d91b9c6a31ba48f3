//! Analytic and statistical checks of the tracer (issue 2).
//!
//! Each test builds a tiny scene and checks an answer known in closed form,
//! or compares estimators with bounds computed from the samples.

use glam::DVec3;
use portalfarm::render::integrator::Context;
use portalfarm::render::{Film, Limits};
use portalfarm::render::{
    IntegratorKind, PortalLight, RenderSettings, SettingsOverrides, render_frame, render_sample,
};
use portalfarm::scene::{Scene, parse};

fn scene(text: &str) -> Scene {
    let desc = parse::parse_str(text, None).unwrap_or_else(|e| panic!("test scene: {e}"));
    Scene::build(&desc).unwrap_or_else(|e| panic!("test scene: {e}"))
}

fn settings(
    w: u32,
    h: u32,
    spp: u32,
    integrator: IntegratorKind,
    pl: PortalLight,
) -> RenderSettings {
    SettingsOverrides {
        width: Some(w),
        height: Some(h),
        spp: Some(spp),
        integrator: Some(integrator),
        portal_light: Some(pl),
        ..Default::default()
    }
    .resolve(&Default::default(), &Limits::default())
    .expect("valid settings")
}

fn mean_rgb(film: &Film) -> Vec<DVec3> {
    film.pixels
        .iter()
        .map(|p| DVec3::from_array(p.mean().expect("every pixel sampled").map(f64::from)))
        .collect()
}

/// The frame's mean radiance (per channel) of `sc` rendered with `s`.
fn frame_mean(sc: &Scene, s: &RenderSettings) -> DVec3 {
    let px = mean_rgb(&render_frame(sc, s, &|_| {}).0);
    px.iter().sum::<DVec3>() / px.len() as f64
}

/// A diffuse sphere of albedo `a` in a uniform background `L` returns
/// exactly `a L`: one bounce, then every path escapes. With a pair of
/// portals beside it the environment seen through them is still uniform,
/// so the answer must not change for any estimator.
#[test]
fn furnace_diffuse_sphere_returns_albedo_times_background() {
    let base = "camera 0 0 5  0 0 0  0 1 0  10\nbackground 0.7 0.7 0.7\nmaterial m diffuse 0.5 0.5 0.5\nsphere 0 0 0 1 m\n";
    let with_portals =
        format!("{base}portal a 3 0 0  0 1.5707963 0  1 b\nportal b -3 2 -4  1.0 0.6 0.3 0.4 a\n");
    for text in [base.to_string(), with_portals] {
        let sc = scene(&text);
        for integrator in [IntegratorKind::Path, IntegratorKind::Reference] {
            for pl in PortalLight::ALL {
                let s = settings(9, 9, 8, integrator, pl);
                let (film, stats) = render_frame(&sc, &s, &|_| {});
                assert!(stats.non_finite.count == 0);
                // The centre pixel sees only the sphere (fov 10 deg at 5).
                let c = mean_rgb(&film)[4 * 9 + 4];
                for ch in c.to_array() {
                    assert!((ch - 0.35).abs() < 1e-6, "{integrator:?}/{pl:?}: {c}");
                }
            }
        }
    }
}

/// A diffuse floor of albedo `a` under an emissive plane of radiance `L`
/// (the plane fills its upper hemisphere) returns exactly `a L`, as the
/// furnace does: the plane is not in the light table, so BSDF sampling is
/// the only technique that finds it and its hits keep their whole weight.
#[test]
fn furnace_floor_under_an_emissive_plane_returns_albedo_times_radiance() {
    let sc = scene(
        "camera 0 1 0  0 0 0  0 0 -1  40\nbackground 0 0 0\n\
         material m diffuse 0.5 0.5 0.5\nmaterial glow emissive 0.7 0.7 0.7\n\
         plane 0 0 0  0 1 0  m\nplane 0 2 0  0 -1 0  glow\n",
    );
    for integrator in [IntegratorKind::Path, IntegratorKind::Reference] {
        for pl in PortalLight::ALL {
            let mut s = settings(6, 4, 4, integrator, pl);
            s.max_depth = 1;
            let (film, _) = render_frame(&sc, &s, &|_| {});
            for c in mean_rgb(&film) {
                for ch in c.to_array() {
                    assert!((ch - 0.35).abs() < 1e-6, "{integrator:?}/{pl:?}: {c}");
                }
            }
        }
    }
}

/// White furnace with interreflection: an open white box (albedo 1) in a
/// uniform background returns the background, whatever its shape, so the
/// frame's mean over independent replicates must be 1 within the bound
/// their spread gives (Student's t at 1e-3). Paths bounce in the box many
/// times, so Russian roulette (from the fourth bounce) decides most of
/// them: it must divide what survives by its chance exactly.
#[test]
fn white_furnace_open_box_returns_the_background_through_roulette() {
    const REPS: u64 = 16;
    let sc = scene(
        "camera 0 4 3  0 0 0  0 1 0  40\nbackground 1 1 1\nmaterial w diffuse 1 1 1\n\
         quad -1 0 -1  2 0 0  0 0 2  w\nquad -1 0 -1  0 2 0  2 0 0  w\n\
         quad -1 0 1  2 0 0  0 2 0  w\nquad -1 0 -1  0 0 2  0 2 0  w\n\
         quad 1 0 -1  0 2 0  0 0 2  w\n",
    );
    for integrator in [IntegratorKind::Path, IntegratorKind::Reference] {
        let means: Vec<f64> = (0..REPS)
            .map(|r| {
                let mut s = settings(8, 6, 8, integrator, PortalLight::None);
                s.max_depth = 1000;
                s.seed = 7 + r;
                frame_mean(&sc, &s).x
            })
            .collect();
        let k = REPS as f64;
        let m = means.iter().sum::<f64>() / k;
        let se = (means.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (k - 1.0) / k).sqrt();
        let bound = t_critical(k - 1.0, 1e-3) * se;
        assert!(se > 0.0, "{integrator:?}: roulette decided no path");
        assert!((m - 1.0).abs() <= bound, "{integrator:?}: {m} +- {se}");
    }
}

/// A point light seen only through a portal lights a diffuse floor with the
/// irradiance of its virtual image: `E = I s^2 cos / D^2` with `s = r_P/r_Q`
/// (here 2), `D` the distance to the image.
///
/// Layout: floor `y = 0` (albedo 0.6); portal P at (0, 3, 0) facing down,
/// radius 1; its link Q at (10, -5, 0) facing down, radius 0.5; the light 1
/// below Q. The floor hides the light from every floor point directly. The
/// light's image through the pair sits at (0, 5, 0) (1 below Q, doubled,
/// mirrored through P's disc by the back-to-back join).
#[test]
fn point_light_through_portal_gives_virtual_image_irradiance() {
    let i = 10.0;
    let albedo = 0.6;
    for &(x, z) in &[(0.0, 0.0), (1.0, 0.5), (-0.7, -0.9)] {
        let text = format!(
            "camera {x} 1 {z}  {x} 0 {z}  0 0 -1  0.01\nbackground 0 0 0\nmaterial floor diffuse {albedo} {albedo} {albedo}\n\
             plane 0 0 0 0 1 0 floor\npointlight 10 -6 0 {i} {i} {i}\n\
             portal p 0 3 0  -1.5707963267949 1.5707963267949 0 1 q\nportal q 10 -5 0  -1.5707963267949 1.5707963267949 0.4 0.5 p\n"
        );
        let sc = scene(&text);
        let zv = DVec3::new(0.0, 5.0, 0.0);
        let xp = DVec3::new(x, 0.0, z);
        let d2 = (zv - xp).length_squared();
        let cos = (zv - xp).normalize().y;
        let expected = albedo / std::f64::consts::PI * i * 4.0 * cos / d2;
        for integrator in [IntegratorKind::Whitted, IntegratorKind::Path] {
            for pl in [PortalLight::Image, PortalLight::Mis] {
                let s = settings(1, 1, 4, integrator, pl);
                let (film, _) = render_frame(&sc, &s, &|_| {});
                let got = mean_rgb(&film)[0].x;
                assert!(
                    (got - expected).abs() < 1e-6 * expected,
                    "{integrator:?}/{pl:?} at ({x},{z}): {got} vs {expected}"
                );
            }
            // The paper's stochastic method cannot see a point light.
            let s = settings(1, 1, 4, integrator, PortalLight::Stochastic);
            let (film, _) = render_frame(&sc, &s, &|_| {});
            assert_eq!(mean_rgb(&film)[0].x, 0.0);
        }
    }
}

/// A portal set into the floor wins over the coplanar floor everywhere
/// inside its disc (no speckle), here and 1e5 from the origin.
#[test]
fn coplanar_floor_portal_shows_no_speckle() {
    for off in [0.0, 1e5] {
        let text = format!(
            "camera {off} 4 {off}  {off} 0 {off}  0 0 -1  40\nbackground 1 1 1\nmaterial floor diffuse 0.5 0.5 0.5\n\
             plane {off} 0 {off}  0 1 0 floor\n\
             portal in {off} 0 {off}  1.5707963267949 1.5707963267949 0 1 out\n\
             portal out {o2} 5 {off}  1.5707963267949 1.5707963267949 0 1 in\n",
            o2 = off + 20.0
        );
        let sc = scene(&text);
        // Whitted, no lights: the floor is black, the portal shows the sky.
        let s = settings(48, 48, 4, IntegratorKind::Whitted, PortalLight::None);
        let (film, _) = render_frame(&sc, &s, &|_| {});
        let px = mean_rgb(&film);
        let half = (20.0f64).to_radians().tan() * 4.0; // half the visible floor
        let (mut inside, mut outside) = (0, 0);
        for y in 0..48 {
            for x in 0..48 {
                // Floor position of the pixel centre (camera looks down -y, up -z).
                let u = ((x as f64 + 0.5) / 24.0 - 1.0) * half;
                let v = ((y as f64 + 0.5) / 24.0 - 1.0) * half;
                let r = (u * u + v * v).sqrt();
                let val = px[y * 48 + x].x;
                if r < 0.9 {
                    inside += 1;
                    assert_eq!(
                        val, 1.0,
                        "speckle inside the disc at {x},{y} (offset {off})"
                    );
                } else if r > 1.1 {
                    outside += 1;
                    assert_eq!(
                        val, 0.0,
                        "portal outside the disc at {x},{y} (offset {off})"
                    );
                }
            }
        }
        assert!(inside > 100 && outside > 100);
    }
}

/// Two portals facing each other: every path ends at the portal-depth limit
/// (the hall is black beyond it), finite everywhere, for every estimator.
#[test]
fn infinite_hallway_terminates_and_stays_finite() {
    let text = "camera 0 1 3  0 1 -2  0 1 0  60\nbackground 0.2 0.3 0.5\nmaterial w diffuse 0.8 0.8 0.8\nmaterial l emissive 5 5 5\n\
                plane 0 0 0 0 1 0 w\nquad -1 3 -1  2 0 0  0 0 2  l\n\
                portal a 0 1 -4  0 0 0 1.5 b\nportal b 0 1 4  0 3.14159265358979 0 1.5 a\n";
    let sc = scene(text);
    for pl in PortalLight::ALL {
        for integrator in [IntegratorKind::Whitted, IntegratorKind::Path] {
            let mut s = settings(16, 12, 2, integrator, pl);
            s.max_portal_depth = 12;
            let (film, stats) = render_frame(&sc, &s, &|_| {});
            assert!(stats.non_finite.count == 0, "{pl:?}");
            assert!(mean_rgb(&film).iter().all(|c| c.is_finite()));
        }
    }
}

/// Every ray traced is counted once: a camera ray that meets nothing is
/// one ray, and one that crosses a portal pair into empty space two (the
/// ray to the portal and its continuation), for every integrator.
#[test]
fn every_ray_traced_is_counted_once() {
    let camera = "camera 0 0 0  0 0 -1  0 1 0  40\nbackground 0.5 0.5 0.5\n";
    let empty = scene(&format!(
        "{camera}material w diffuse 0.5 0.5 0.5\nsphere 0 0 5 1 w\n"
    ));
    let window = scene(&format!(
        "{camera}portal p  0 0 -1  0 0 0  1000 q\n\
         portal q  0 0 -5000  0 3.14159265358979 0  1000 p\n"
    ));
    for integrator in [
        IntegratorKind::Whitted,
        IntegratorKind::Path,
        IntegratorKind::Reference,
    ] {
        let s = settings(8, 6, 3, integrator, PortalLight::Mis);
        let camera_rays = 8 * 6 * 3;
        assert_eq!(
            render_frame(&empty, &s, &|_| {}).1.rays,
            camera_rays,
            "{integrator:?}"
        );
        assert_eq!(
            render_frame(&window, &s, &|_| {}).1.rays,
            2 * camera_rays,
            "{integrator:?}"
        );
    }
}

/// A surface is shaded on the side it is seen from: a diffuse quad lit by
/// a point light on the camera's side gives the same image whichever way
/// its normal faces (its two edge orders), for both integrators that
/// sample lights and every estimator, and is not black.
#[test]
fn a_quad_seen_from_its_back_is_shaded_like_its_front() {
    let quad = |edges: &str| {
        scene(&format!(
            "camera 0 0 4  0 0 0  0 1 0  40\nbackground 0 0 0\n\
             material w diffuse 0.5 0.5 0.5\npointlight 0.5 0.5 2  3 3 3\n\
             quad -1 -1 0  {edges}  w\n"
        ))
    };
    let (front, back) = (quad("2 0 0  0 2 0"), quad("0 2 0  2 0 0"));
    for integrator in [IntegratorKind::Whitted, IntegratorKind::Path] {
        for pl in PortalLight::ALL {
            let s = settings(8, 6, 4, integrator, pl);
            let (f, b) = (frame_mean(&front, &s).x, frame_mean(&back, &s).x);
            assert!(f > 0.0, "{integrator:?}/{pl:?}: black");
            assert!(
                (f - b).abs() <= 1e-9 * f,
                "{integrator:?}/{pl:?}: front {f}, back {b}"
            );
        }
    }
}

/// The portal budget (`max_portal_depth`) is the whole path's: the camera
/// sees a floor only through one portal pair, and the floor is lit only
/// through a second. With a budget of one traversal the camera's crossing
/// spends it, so no estimator may light the floor through the second pair
/// (the image is exactly black); with two, every estimator lights it.
#[test]
fn the_portal_budget_is_spent_by_the_camera_path_too() {
    let sc = scene(
        "camera 0 0 5  0 0 0  0 1 0  40
         background 0 0 0
         material w diffuse 0.8 0.8 0.8
         material light emissive 20 20 20
         portal view  0 0 0  0 0 0  100 room
         portal room  0 0 -1000  3.14159265358979 3.14159265358979 0  100 view
         quad -20 -3 -1100  40 0 0  0 0 99  w
         portal sky  0 5 -1010  -1.5707963267948966 1.5707963267948966 0  5 lamp
         portal lamp  5003 0 0  3.14159265358979 1.5707963267948966 0  5 sky
         quad 5000 -5 -5  0 10 0  0 0 10  light",
    );
    for pl in PortalLight::ALL {
        let mut s = settings(16, 12, 4, IntegratorKind::Path, pl);
        s.max_portal_depth = 1;
        let lit = frame_mean(&sc, &s).element_sum();
        assert_eq!(lit, 0.0, "{pl:?}: lit past the budget");
        s.max_portal_depth = 2;
        let lit = frame_mean(&sc, &s).element_sum();
        assert!(lit > 0.0, "{pl:?}: black within the budget");
    }
}

/// `--debug-pixel` replays exactly the samples the tile loop computed:
/// every pixel's sum of `render_sample` over its sample indices is the
/// film's (with one sample only, a replay that ignored the index passed).
#[test]
fn one_sample_replays_exactly() {
    let sc = scene(
        "camera 0 1 5  0 0 0  0 1 0  40\nbackground 0.5 0.5 0.5\nmaterial m diffuse 0.5 0.5 0.5\nmaterial l emissive 4 4 4\nplane 0 0 0 0 1 0 m\nsphere 0 1 0 0.5 l\n",
    );
    let spp = 4;
    let s = settings(4, 4, spp, IntegratorKind::Path, PortalLight::Mis);
    let (film, _) = render_frame(&sc, &s, &|_| {});
    let ctx = Context::new(&sc, &s);
    let mut distinct = 0;
    for y in 0..4 {
        for x in 0..4 {
            let mut p = portalfarm::render::film::PixelSum::default();
            let first = render_sample(&ctx, x, y, 0).0;
            for i in 0..spp {
                let (l, _) = render_sample(&ctx, x, y, i);
                distinct += usize::from(i > 0 && l != first);
                p.add_sample(l.to_array());
            }
            assert_eq!(film.pixels[(y * 4 + x) as usize], p, "pixel ({x}, {y})");
        }
    }
    assert!(
        distinct > 0,
        "every sample of every pixel alike: no index was tested"
    );
}

/// Per-block means of `reps` independent renders (different seeds), and
/// their standard errors, estimated from the replicates themselves.
fn block_stats(sc: &Scene, base: &RenderSettings, reps: u64, block: u32) -> Vec<(f64, f64)> {
    let (bw, bh) = (base.width / block, base.height / block);
    let mut per_rep: Vec<Vec<f64>> = Vec::new();
    for r in 0..reps {
        let s = RenderSettings {
            seed: base.seed + r,
            ..base.clone()
        };
        let (film, stats) = render_frame(sc, &s, &|_| {});
        assert!(stats.non_finite.count == 0);
        let px = mean_rgb(&film);
        let mut blocks = vec![0.0; (bw * bh) as usize];
        for y in 0..base.height {
            for x in 0..base.width {
                let b = ((y / block).min(bh - 1) * bw + (x / block).min(bw - 1)) as usize;
                let c = px[(y * base.width + x) as usize];
                blocks[b] += (c.x + c.y + c.z) / 3.0 / f64::from(block * block);
            }
        }
        per_rep.push(blocks);
    }
    let k = reps as f64;
    (0..per_rep[0].len())
        .map(|b| {
            let m = per_rep.iter().map(|r| r[b]).sum::<f64>() / k;
            let var = per_rep.iter().map(|r| (r[b] - m).powi(2)).sum::<f64>() / (k - 1.0);
            (m, (var / k).sqrt())
        })
        .collect()
}

use crate::stats_support::t_critical;

#[test]
fn t_critical_matches_tables() {
    assert!((t_critical(10.0, 0.05) - 2.228).abs() < 1e-3);
    assert!((t_critical(30.0, 0.01) - 2.750).abs() < 1e-3);
    assert!((t_critical(1e6, 0.05) - 1.960).abs() < 1e-3);
}

/// Per block: Welch's t statistic of the difference of two renders, and the
/// ratio of |t| to the critical value at per-comparison level `alpha`
/// (above 1: significant).
fn welch(a: &[(f64, f64)], b: &[(f64, f64)], n: f64, alpha: f64) -> Vec<f64> {
    a.iter()
        .zip(b)
        .map(|(x, y)| {
            let (va, vb) = (x.1 * x.1, y.1 * y.1);
            if va + vb == 0.0 {
                return if x.0 == y.0 { 0.0 } else { f64::INFINITY };
            }
            let t = (x.0 - y.0).abs() / (va + vb).sqrt();
            let df = (va + vb).powi(2) / (va * va / (n - 1.0) + vb * vb / (n - 1.0));
            t / t_critical(df, alpha)
        })
        .collect()
}

/// The largest of [`welch`]'s ratios between block statistics `e` and the
/// reference's `r` (`reps` replicates each), and a line naming its block.
fn worst_block(e: &[(f64, f64)], r: &[(f64, f64)], reps: u64, alpha: f64) -> (f64, String) {
    let (b, worst) = welch(e, r, reps as f64, alpha)
        .into_iter()
        .enumerate()
        .fold((0, 0.0), |m, v| if v.1 > m.1 { v } else { m });
    let what = format!(
        "max |t|/t_crit = {worst:5.2} (block {b}: {:.4} +- {:.4} vs reference {:.4} +- {:.4})",
        e[b].0, e[b].1, r[b].0, r[b].1
    );
    (worst, what)
}

/// On the paper's light scenes, the unbiased estimators agree with the
/// BSDF-only reference within bounds computed from the replicates (Welch's
/// t per image block, Bonferroni-corrected to a family-wise false-alarm
/// rate of 1e-3), and `naive` and `center` show their bias: some block
/// differs significantly at the same level.
#[test]
fn estimators_agree_with_bsdf_only_reference_on_light_scenes() {
    // Replicates with many samples each, so that the rare bright paths
    // (caustics through the mirror spheres) land in most replicates and the
    // variance estimated across replicates is not an underestimate.
    const REPS: u64 = 32;
    const BLOCKS: usize = 12;
    // 2 scenes x 6 methods x 12 blocks comparisons.
    let alpha = 1e-3 / (2.0 * 6.0 * BLOCKS as f64);
    let mut report = Vec::new();
    for file in ["scenes/light.obj", "scenes/light-blocked.obj"] {
        let desc = parse::load_file(std::path::Path::new(file)).expect("scene");
        let sc = Scene::build(&desc).expect("build");
        let mut reference = settings(16, 12, 128, IntegratorKind::Reference, PortalLight::None);
        reference.max_depth = 3;
        reference.seed = 1 << 40;
        let r = block_stats(&sc, &reference, REPS, 4);
        assert_eq!(r.len(), BLOCKS);
        for pl in PortalLight::ALL {
            let mut s = settings(16, 12, 32, IntegratorKind::Path, pl);
            s.max_depth = 3;
            let e = block_stats(&sc, &s, REPS, 4);
            let (worst, what) = worst_block(&e, &r, REPS, alpha);
            let line = format!("{file} {:>10}: {what}", pl.name());
            println!("{line}");
            report.push((pl, worst, line));
        }
    }
    for (pl, worst, line) in &report {
        match pl {
            PortalLight::Naive | PortalLight::Center => {
                // Biased by design: on at least one of the two scenes.
                let any = report
                    .iter()
                    .filter(|(p, _, _)| p == pl)
                    .any(|(_, w, _)| *w > 1.0);
                assert!(any, "{pl:?} shows no bias: {line}");
            }
            _ => assert!(
                *worst <= 1.0,
                "unbiased estimator disagrees with the reference: {line}"
            ),
        }
    }
}

/// The unbiased estimators (`none`, `stochastic`, `image`, `mis`) agree
/// with the BSDF-only reference on `text`, direct light only (depth 1),
/// per 4x4 block within Welch bounds from 24 replicates (family-wise
/// false-alarm rate 1e-3).
fn assert_unbiased_on(text: &str) {
    const REPS: u64 = 24;
    let sc = scene(text);
    let unbiased = [
        PortalLight::None,
        PortalLight::Stochastic,
        PortalLight::Image,
        PortalLight::Mis,
    ];
    let mut reference = settings(16, 12, 64, IntegratorKind::Reference, PortalLight::None);
    reference.max_depth = 1;
    reference.seed = 1 << 40;
    let r = block_stats(&sc, &reference, REPS, 4);
    // The control: the portals shape this image (without them some block
    // of the reference moves by more than 6 standard errors), so agreeing
    // here is agreeing on the light through them, not on a black frame.
    let bare: Vec<&str> = text
        .lines()
        .filter(|l| !l.trim_start().starts_with("portal"))
        .collect();
    let without = block_stats(&scene(&bare.join("\n")), &reference, REPS, 4);
    let moved = r
        .iter()
        .zip(&without)
        .map(|(&(m1, e1), &(m2, e2))| (m1 - m2).abs() / e1.hypot(e2).max(f64::MIN_POSITIVE))
        .fold(0.0, f64::max);
    assert!(
        moved > 6.0,
        "the portals barely change the image: {moved:.1} standard errors"
    );
    let alpha = 1e-3 / (unbiased.len() * r.len()) as f64;
    for pl in unbiased {
        let mut s = settings(16, 12, 32, IntegratorKind::Path, pl);
        s.max_depth = 1;
        let e = block_stats(&sc, &s, REPS, 4);
        let (worst, what) = worst_block(&e, &r, REPS, alpha);
        assert!(worst <= 1.0, "{}: {what}", pl.name());
    }
}

/// Light through a portal pair that turns directions (the exit faces down,
/// the entry faces +z), onto a glossy floor. `mis` once weighted its BSDF
/// hits with the BSDF's density of the direction after the turn, not of
/// the one sampled at the floor, and came out 25 % dark here (6.6 % on a
/// diffuse floor).
#[test]
fn estimators_agree_with_bsdf_only_reference_through_a_turning_portal_pair() {
    assert_unbiased_on(
        "camera 0 3 8  0 0.5 1  0 1 0  50
         background 0 0 0
         material white glossy 0.8 0.8 0.8 0.5
         material light emissive 1 1 1
         plane 0 0 0  0 1 0  white
         portal P  0 2 0   0 0 0  2 Q
         portal Q  1000 10 0  -1.5707963267948966 1.5707963267948966 0  2 P
         quad 900 5 -100  0 0 200  200 0 0  light",
    );
}

/// A light in front of one portal of a pair only: the chain into the
/// other (the exit it faces) is the only one the image estimator follows,
/// so BSDF hits through it are the image estimator's and the reverse chain
/// is not listed. Both orders of the pair, so the followed chain is
/// portal 0 once and portal 1 once: a weight that looked up the wrong
/// chain counted the light twice in one of them. The light is small and
/// close to its portal, so the image estimator is precise enough for the
/// doubling to show (with a light far larger than the window its noise
/// hid it).
#[test]
fn estimators_agree_with_bsdf_only_reference_through_a_pair_lit_on_one_side() {
    let p = "portal P  0 2 0   0 0 0  2 Q";
    let q = "portal Q  1000 10 0  -1.5707963267948966 1.5707963267948966 0  2 P";
    for (first, second) in [(p, q), (q, p)] {
        assert_unbiased_on(&format!(
            "camera 0 3 8  0 0.5 1  0 1 0  50
             background 0 0 0
             material white diffuse 0.8 0.8 0.8
             material light emissive 1 1 1
             plane 0 0 0  0 1 0  white
             {first}
             {second}
             quad 997 7 -5  0 0 4  6 0 0  light"
        ));
    }
}

/// An emissive plane is not in the light table, so through a portal only
/// disc sampling and BSDF sampling find it: `mis` then lights the floor by
/// its disc samples alone, taken at a random quarter of the vertices and
/// divided by that chance (without the division it came out dark here).
#[test]
fn estimators_agree_with_bsdf_only_reference_on_an_emissive_plane_through_a_portal() {
    assert_unbiased_on(
        "camera 0 3 8  0 0.5 1  0 1 0  50
         background 0 0 0
         material white diffuse 0.8 0.8 0.8
         material glow emissive 1 1 1
         plane 0 0 0  0 1 0  white
         plane 0 5 0  0 1 0  glow
         portal P  0 2 0   0 0 0  2 Q
         portal Q  1000 10 0  -1.5707963267948966 1.5707963267948966 0  2 P",
    );
}

/// A portal set into an emissive ceiling panel covers the panel behind it
/// (the portal wins over the coplanar surface): BSDF rays that reach the
/// disc are teleported to a black sky, and light sampling must not count
/// the panel under the disc either. It once did (shadow rays stopped short
/// of the coplanar portal): every light-sampling method 68 % bright.
#[test]
fn estimators_agree_with_bsdf_only_reference_under_a_portal_set_into_a_light() {
    assert_unbiased_on(
        "camera 0 1.5 6  0 1 0  0 1 0  60
         background 0 0 0
         material white diffuse 0.8 0.8 0.8
         material light emissive 2 2 2
         plane 0 0 0  0 1 0  white
         quad -2 3 -2  4 0 0  0 0 4  light
         portal hole  0 3 0  -1.5707963267948966 1.5707963267948966 0  1.5 far
         portal far   100 50 0  1.5707963267948966 1.5707963267948966 0  1.5 hole",
    );
}

/// No non-finite pixel anywhere: every bundled scene, every estimator, both
/// integrators.
#[test]
fn every_scene_and_estimator_stays_finite() {
    let mut renders = 0;
    for entry in std::fs::read_dir("scenes").expect("scenes/") {
        let path = entry.expect("entry").path();
        if path.extension().and_then(|e| e.to_str()) != Some("obj") {
            continue;
        }
        let desc = parse::load_file(&path).expect("scene parses");
        let sc = Scene::build(&desc).expect("scene builds");
        for integrator in [IntegratorKind::Whitted, IntegratorKind::Path] {
            for pl in PortalLight::ALL {
                let s = settings(12, 9, 2, integrator, pl);
                let (film, stats) = render_frame(&sc, &s, &|_| {});
                assert!(
                    stats.non_finite.count == 0,
                    "{}: {integrator:?}/{pl:?}: {:?}",
                    path.display(),
                    stats.non_finite
                );
                assert!(
                    mean_rgb(&film)
                        .iter()
                        .all(|c| c.is_finite() && c.min_element() >= 0.0)
                );
                renders += 1;
            }
        }
    }
    assert!(renders >= 8 * 12, "only {renders} renders");
}

/// An opaque black cover 5e-5 under a 400 x 400 light 1000 above a diffuse
/// floor hides the light from every floor point, so with one bounce the
/// image is black (a BSDF-only reference renders exactly 0). Shadow rays
/// once stopped 1e-7 of their length short of the light, 1e-4 here, and
/// next-event estimation saw the light through the cover: mean 0.029.
#[test]
fn nee_does_not_see_through_a_cover_in_front_of_a_light() {
    let text = "camera 0 2 8  0 0 0  0 1 0  50
         background 0 0 0
         material white diffuse 0.8 0.8 0.8
         material black diffuse 0 0 0
         material light emissive 1 1 1
         plane 0 0 0  0 1 0  white
         quad -200 1000 -200  400 0 0  0 0 400  light
         quad -210 999.99995 -210  420 0 0  0 0 420  black";
    let covered = scene(text);
    // The control: without the cover the floor is lit (a light never
    // sampled would pass the covered test too).
    let open = scene(text.rsplit_once('\n').map_or(text, |t| t.0));
    for integrator in [IntegratorKind::Whitted, IntegratorKind::Path] {
        let mut s = settings(32, 24, 64, integrator, PortalLight::Mis);
        s.max_depth = 1;
        let lit = |sc: &Scene| {
            let (film, stats) = render_frame(sc, &s, &|_| {});
            assert_eq!(stats.non_finite.count, 0);
            mean_rgb(&film)
                .iter()
                .filter(|c| c.max_element() != 0.0)
                .count()
        };
        let (shut, bare) = (lit(&covered), lit(&open));
        assert_eq!(
            shut, 0,
            "{integrator:?}: {shut} of 768 pixels lit through the cover"
        );
        assert!(
            bare > 384,
            "{integrator:?}: only {bare} of 768 pixels lit without the cover"
        );
    }
}

/// A light flush with a surface lights the scene as if the surface were
/// not there: a 2 x 2 quad light (radiance 1) set into a 10 x 10 ceiling in
/// the same tilted plane, and a point light (intensity 1) on such a
/// ceiling, each 1 above a parallel diffuse floor (albedo 0.5), at the
/// origin and 1e4 from it. A camera looks at the floor point under the
/// light's centre through a 0.01 degree field (every sample within 1e-4
/// of it). Radiance there: `rho E / pi`, with `E = 4 L A / sqrt(1 + A^2)
/// atan(A / sqrt(1 + A^2))`, `A = 1` (four corner rectangles' form factors)
/// for the quad and `E = I / h^2` for the point light. `whitted` samples
/// only the light at a diffuse floor, so nothing else can hide it. The
/// point light's estimate is exact; the quad's mean must lie within the
/// t bound of its per-pixel means for a false alarm of 1e-3 over its six
/// checks (two places, three integrators). Were shadow rays to stop at the
/// light (no gap), the light and the ceiling would shadow about half of
/// the samples, by the rounding of their tilted planes.
#[test]
fn a_light_flush_with_a_ceiling_lights_as_if_alone() {
    let n_down = DVec3::new(0.3, -1.0, 0.2).normalize();
    let u = n_down.cross(DVec3::Z).normalize();
    // u x w = n_down: quads built on (u, w) face down, towards the floor.
    let w = n_down.cross(u);
    let albedo = 0.5;
    let a = 1.0_f64 / 2.0_f64.sqrt();
    let quad_exact = albedo / std::f64::consts::PI * 4.0 * a * libm::atan(a);
    let point_exact = albedo / std::f64::consts::PI;
    let v = |p: DVec3| format!("{:?} {:?} {:?}", p.x, p.y, p.z);
    for off in [0.0, 1e4] {
        let c = DVec3::new(0.4, 3.0, -0.2) + DVec3::splat(off);
        let floor = c + n_down;
        let base = format!(
            "camera {}  {}  {}  0.01\nbackground 0 0 0\nmaterial white diffuse {albedo} {albedo} {albedo}\n\
             material light emissive 1 1 1\nplane {}  {}  white\nquad {}  {}  {}  white\n",
            v(floor - n_down * 0.5),
            v(floor),
            v(u),
            v(floor),
            v(-n_down),
            v(c - u * 5.0 - w * 5.0),
            v(u * 10.0),
            v(w * 10.0),
        );
        let quad = format!(
            "{base}quad {}  {}  {}  light\n",
            v(c - u - w),
            v(u * 2.0),
            v(w * 2.0)
        );
        let point = format!("{base}pointlight {}  1 1 1\n", v(c));
        // Every integrator: `path` weighs next-event and BSDF samples by
        // MIS, `reference` has BSDF samples alone, so both need the rays
        // that meet the light's plane to find the light, not the ceiling.
        for i in [
            IntegratorKind::Whitted,
            IntegratorKind::Path,
            IntegratorKind::Reference,
        ] {
            let mut s = settings(16, 16, 64, i, PortalLight::None);
            s.max_depth = 1;
            let px: Vec<f64> = mean_rgb(&render_frame(&scene(&quad), &s, &|_| {}).0)
                .iter()
                .map(|p| p.x)
                .collect();
            let k = px.len() as f64;
            let mean = px.iter().sum::<f64>() / k;
            let se = (px.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k - 1.0) / k).sqrt();
            assert!(
                (mean - quad_exact).abs() <= t_critical(k - 1.0, 1e-3 / 6.0) * se,
                "{i:?}, quad light at {off}: {mean} (standard error {se}) against {quad_exact}"
            );
        }
        // Seen straight on from the floor, the light is exactly its
        // radiance in every sample.
        let view = base.replacen(
            &format!(
                "camera {}  {}  {}  0.01",
                v(floor - n_down * 0.5),
                v(floor),
                v(u)
            ),
            &format!("camera {}  {}  {}  0.01", v(floor), v(c), v(u)),
            1,
        );
        assert_ne!(view, base);
        let view = format!(
            "{view}quad {}  {}  {}  light\n",
            v(c - u - w),
            v(u * 2.0),
            v(w * 2.0)
        );
        let mut s = settings(16, 16, 16, IntegratorKind::Path, PortalLight::None);
        let lit = mean_rgb(&render_frame(&scene(&view), &s, &|_| {}).0);
        let dark = lit.iter().filter(|p| p.x != 1.0).count();
        assert_eq!(dark, 0, "quad light at {off}: {dark} of 256 pixels not 1");
        s.max_depth = 1;
        s.integrator = IntegratorKind::Whitted;
        s.spp = 1;
        for p in mean_rgb(&render_frame(&scene(&point), &s, &|_| {}).0) {
            assert!(
                (p.x - point_exact).abs() <= 1e-6 * point_exact,
                "point light at {off}: {} against {point_exact}",
                p.x
            );
        }
    }
}

/// A portal a resolvable 5e-6 behind a wall is hidden by it from any
/// distance, and one set into the wall (coplanar) wins over it from any
/// distance. The wall (z = 0, 2 x 2, albedo 0.5) is lit only by a glowing
/// sphere (radiance 2, radius 1, at (50, 0, 3), wholly above its
/// horizon), which gives it at most `rho L r^2 / D^2` with `D >= 49`:
/// under 4.2e-4. Through the portal every ray that stays within the
/// sphere's radius meets it: exactly 2. A band of 1e-9 of the hit distance for "coplanar"
/// let the glow through the wall seen from 1e4 away (mean 1.46).
#[test]
fn a_portal_behind_a_wall_is_hidden_from_afar() {
    let n = 24;
    for dist in [10.0_f64, 1e4] {
        // The same view of the wall from either distance.
        let fov = 0.01 * 1e4 / dist;
        let half = (fov.to_radians() / 2.0).tan() * dist;
        let inside = |x: u32, y: u32| {
            let px = 2.0 * half / f64::from(n);
            let c = |i: u32| (f64::from(i) + 0.5) * px - half;
            // Rays spread by r / dist per unit: past the exit they must
            // still meet the sphere (at most 4 beyond it) inside radius 1.
            (c(x).powi(2) + c(y).powi(2)).sqrt() * (1.0 + 4.0 / dist) < 1.0 - 1.5 * px
        };
        for (z, behind) in [(-5e-6, true), (0.0, false)] {
            let sc = scene(&format!(
                "camera 0 0 {dist}  0 0 0  0 1 0  {fov}
                 background 0 0 0
                 material grey diffuse 0.5 0.5 0.5
                 material glow emissive 2 2 2
                 quad -1 -1 0  2 0 0  0 2 0  grey
                 portal p  0 0 {z}  0 0 0  1  q
                 portal q  50 0 0  0 0 0  1  p
                 sphere 50 0 3  1 glow"
            ));
            for integrator in [IntegratorKind::Whitted, IntegratorKind::Path] {
                let s = settings(n, n, 4, integrator, PortalLight::Mis);
                let px = mean_rgb(&render_frame(&sc, &s, &|_| {}).0);
                for y in 0..n {
                    for x in 0..n {
                        let c = px[(y * n + x) as usize];
                        if behind {
                            assert!(
                                c.max_element() < 4.2e-4,
                                "{integrator:?} from {dist}: portal seen through the wall at {x},{y}: {c}"
                            );
                        } else if inside(x, y) {
                            assert!(
                                (c - DVec3::splat(2.0)).abs().max_element() <= 1e-9,
                                "{integrator:?} from {dist}: coplanar portal lost at {x},{y}: {c}"
                            );
                        }
                    }
                }
            }
        }
    }
}

/// `naive`'s shadow rays to a portal test every surface in front of its
/// disc, however close: a black cover 5e-7 under a portal 1000 above a
/// floor blocks the portal's light exactly as one 1e-2 under it does (the
/// images are the same to the bit), and without a cover the portal lights
/// the floor. Stopping 1e-9 of their length short, 1e-6 here, the rays
/// passed the close cover.
#[test]
fn naive_portal_light_does_not_pass_a_cover_in_front_of_the_portal() {
    let render = |cover: Option<f64>| {
        let cover = cover.map_or(String::new(), |gap| {
            format!("quad -60 {} -60  120 0 0  0 0 120  black\n", 1000.0 - gap)
        });
        let sc = scene(&format!(
            "camera 0 5 20  0 0 0  0 1 0  20
             background 0 0 0
             material white diffuse 0.8 0.8 0.8
             material black diffuse 0 0 0
             material light emissive 5 5 5
             plane 0 0 0  0 1 0  white
             portal down  0 1000 0     -1.5707963267949 1.5707963267949 0  50  up
             portal up    5000 10 0    1.5707963267949 1.5707963267949 0  1  down
             quad 4990 20 -10  20 0 0  0 0 20  light
             {cover}"
        ));
        let mut s = settings(16, 12, 4, IntegratorKind::Whitted, PortalLight::Naive);
        s.max_depth = 1;
        mean_rgb(&render_frame(&sc, &s, &|_| {}).0)
    };
    let open = render(None);
    let far = render(Some(1e-2));
    let close = render(Some(5e-7));
    let mean = |px: &[DVec3]| px.iter().map(|p| p.x).sum::<f64>() / px.len() as f64;
    assert!(
        mean(&open) > 1e3 * mean(&far).max(1e-12),
        "the portal lights the floor: {} against {} covered",
        mean(&open),
        mean(&far)
    );
    let differ = close.iter().zip(&far).filter(|(a, b)| a != b).count();
    assert_eq!(
        differ,
        0,
        "the close cover leaks: mean {} against {} (pixels differing)",
        mean(&close),
        mean(&far)
    );
}

/// A sample past radiance 2^31 in a channel saturates the film's fixed
/// point: it is counted as clipped, by the frame and by each tile. What
/// is seen directly is at most 1e9, but not direct light close to a point
/// light: 1e9 W/sr 0.15 above a white floor lights the floor within about
/// 0.2 of its foot past 2^31. Seen from 1 above at 2 degrees that is every
/// sample, at 60 degrees some; at 1e7 W/sr none.
#[test]
fn samples_past_the_fixed_point_range_are_counted_clipped() {
    let s = settings(8, 6, 3, IntegratorKind::Path, PortalLight::None);
    let lit = |fov: u32, intensity: &str| {
        scene(&format!(
            "camera 0 1 0  0 0 0  0 0 -1  {fov}\nmaterial w diffuse 0.8 0.8 0.8\n\
             plane 0 0 0  0 1 0  w\npointlight 0 0.15 0  {intensity} {intensity} {intensity}\n"
        ))
    };
    let (_, all) = render_frame(&lit(2, "1e9"), &s, &|_| {});
    assert_eq!(all.clipped, 8 * 6 * 3);
    assert_eq!(all.non_finite.count, 0);
    let (_, some) = render_frame(&lit(60, "1e9"), &s, &|_| {});
    assert!(
        some.clipped > 0 && some.clipped < 8 * 6 * 3,
        "{}",
        some.clipped
    );
    let tiles: u64 = portalfarm::render::Rect::tiles(8, 6, 4)
        .into_iter()
        .map(|r| portalfarm::render::render_tile(&lit(60, "1e9"), &s, r, 0..3).clipped)
        .sum();
    assert_eq!(tiles, some.clipped);
    let (_, none) = render_frame(&lit(60, "1e7"), &s, &|_| {});
    assert_eq!(none.clipped, 0);
}
