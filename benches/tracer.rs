//! Criterion micro-benchmarks of the tracer: ray-sphere, ray-portal, BVH
//! traversal over a triangle mesh, and one 64x64 tile of each paper scene.
//!
//! `cargo bench --bench tracer` runs them; `cargo bench --no-run` only
//! checks that they compile. They are not part of `cargo test`.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use glam::DVec3;
use portalfarm::geometry::Ray;
use portalfarm::geometry::bvh::Bvh;
use portalfarm::geometry::portal::Portal;
use portalfarm::geometry::shapes::{Aabb, Sphere, Triangle};
use portalfarm::render::{Limits, Rect, SettingsOverrides, render_tile};
use portalfarm::scene::{Scene, parse};

/// A small deterministic generator (xorshift64*), so every run traces the
/// same rays.
struct Rng(u64);

impl Rng {
    fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn unit(&mut self) -> DVec3 {
        loop {
            let v = DVec3::new(
                2.0 * self.next_f64() - 1.0,
                2.0 * self.next_f64() - 1.0,
                2.0 * self.next_f64() - 1.0,
            );
            let l = v.length_squared();
            if l > 1e-6 && l <= 1.0 {
                return v / l.sqrt();
            }
        }
    }
}

/// Rays from points on a sphere of radius `r` around the origin towards
/// jittered points near the origin: most of them hit what sits there.
fn rays(n: usize, r: f64, jitter: f64) -> Vec<Ray> {
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    (0..n)
        .map(|_| {
            let o = rng.unit() * r;
            let target = rng.unit() * jitter;
            Ray::new(o, (target - o).normalize())
        })
        .collect()
}

/// A UV sphere of `2 * rings * segments` triangles.
fn sphere_mesh(rings: usize, segments: usize) -> Vec<Triangle> {
    let p = |i: usize, j: usize| {
        let th = std::f64::consts::PI * i as f64 / rings as f64;
        let ph = std::f64::consts::TAU * j as f64 / segments as f64;
        DVec3::new(th.sin() * ph.cos(), th.cos(), th.sin() * ph.sin())
    };
    let mut tris = Vec::new();
    for i in 0..rings {
        for j in 0..segments {
            let (a, b, c, d) = (p(i, j), p(i + 1, j), p(i + 1, j + 1), p(i, j + 1));
            tris.extend(Triangle::new(a, b, c));
            tris.extend(Triangle::new(a, c, d));
        }
    }
    tris
}

fn bench_sphere(c: &mut Criterion) {
    let sphere = Sphere {
        center: DVec3::ZERO,
        radius: 1.0,
    };
    let rays = rays(1024, 10.0, 1.5);
    let mut g = c.benchmark_group("ray-sphere");
    g.throughput(Throughput::Elements(rays.len() as u64));
    g.bench_function("1024 rays", |b| {
        b.iter(|| {
            let mut hits = 0u32;
            for r in &rays {
                hits += u32::from(black_box(&sphere).intersect(r, f64::INFINITY).is_some());
            }
            hits
        })
    });
    g.finish();
}

fn bench_portal(c: &mut Criterion) {
    // Two portals as in scenes/basic.obj: both face +z, rho differs by pi.
    let p = Portal::new(DVec3::new(0.0, 1.6, -3.0), 0.0, 0.0, 0.0, 1.4, 1);
    let q = Portal::new(
        DVec3::new(0.0, 3.9, -1.5),
        0.0,
        0.0,
        std::f64::consts::PI,
        0.9,
        0,
    );
    let rays: Vec<Ray> = rays(1024, 1.5, 0.0)
        .into_iter()
        .map(|r| {
            // From in front of P (z > -3) towards its disc.
            let o = p.center + DVec3::new(r.o.x, r.o.y, r.o.z.abs() + 0.5);
            let target = p.center + DVec3::new(r.d.x, r.d.y, 0.0) * 1.2;
            Ray::new(o, (target - o).normalize())
        })
        .collect();
    let mut g = c.benchmark_group("ray-portal");
    g.throughput(Throughput::Elements(rays.len() as u64));
    g.bench_function("intersect 1024 rays", |b| {
        b.iter(|| {
            let mut hits = 0u32;
            for r in &rays {
                hits += u32::from(black_box(&p).intersect(r, f64::INFINITY).is_some());
            }
            hits
        })
    });
    g.bench_function("intersect+teleport 1024 rays", |b| {
        b.iter(|| {
            let mut acc = DVec3::ZERO;
            for r in &rays {
                if let Some(h) = black_box(&p).intersect(r, f64::INFINITY) {
                    acc += p.teleport(&q, r, &h).d;
                }
            }
            acc
        })
    });
    g.finish();
}

fn bench_bvh(c: &mut Criterion) {
    let tris = sphere_mesh(100, 100);
    let bounds: Vec<Aabb> = tris.iter().map(Triangle::bounds).collect();
    let bvh = Bvh::build(&bounds);
    let rays = rays(1024, 10.0, 1.5);
    let mut g = c.benchmark_group("bvh");
    g.bench_function(format!("build {} triangles", tris.len()), |b| {
        b.iter(|| Bvh::build(black_box(&bounds)))
    });
    g.throughput(Throughput::Elements(rays.len() as u64));
    g.bench_function(format!("closest hit, {} triangles", tris.len()), |b| {
        b.iter(|| {
            let mut sum = 0.0;
            for r in &rays {
                let t = bvh.traverse(r.o, r.d, f64::INFINITY, |i, t_max| {
                    Some(tris[i as usize].intersect(r, t_max).unwrap_or(t_max))
                });
                if t.is_finite() {
                    sum += t;
                }
            }
            sum
        })
    });
    g.bench_function(format!("any hit, {} triangles", tris.len()), |b| {
        b.iter(|| {
            let mut hits = 0u32;
            for r in &rays {
                let mut hit = false;
                bvh.traverse(r.o, r.d, f64::INFINITY, |i, t_max| {
                    if tris[i as usize].intersect(r, t_max).is_some() {
                        hit = true;
                        None
                    } else {
                        Some(t_max)
                    }
                });
                hits += u32::from(hit);
            }
            hits
        })
    });
    g.finish();
}

/// One 64x64 tile at the centre of each paper scene, 4 samples per pixel,
/// with the default settings (path integrator, mis).
fn bench_tiles(c: &mut Criterion) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
    let mut g = c.benchmark_group("tile 64x64 4spp");
    g.sample_size(10);
    g.throughput(Throughput::Elements(64 * 64 * 4));
    for name in [
        "basic",
        "hallway",
        "spiral",
        "aerial",
        "light",
        "light-blocked",
        "point-light",
        "spheres",
    ] {
        let path = dir.join(format!("{name}.obj"));
        let scene = parse::load_file(&path)
            .map_err(|e| e.to_string())
            .and_then(|d| {
                let s = Scene::build(&d).map_err(|e| e.to_string())?;
                let settings = SettingsOverrides {
                    width: Some(320),
                    height: Some(240),
                    spp: Some(4),
                    ..SettingsOverrides::default()
                }
                .resolve(&d.defaults, &Limits::default())
                .map_err(|e| e.to_string())?;
                Ok((s, settings))
            });
        let (scene, settings) = match scene {
            Ok(v) => v,
            Err(e) => {
                eprintln!("skipping {}: {e}", path.display());
                continue;
            }
        };
        let rect = Rect::new(128, 88, 192, 152);
        g.bench_function(name, |b| {
            b.iter(|| render_tile(&scene, &settings, rect, 0..4))
        });
    }
    g.finish();
}

criterion_group!(benches, bench_sphere, bench_portal, bench_bvh, bench_tiles);
criterion_main!(benches);
