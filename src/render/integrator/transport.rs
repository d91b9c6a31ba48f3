//! One sample of light transport: the path loop.
//!
//! `whitted`, `path` and `reference` share this loop; [`super::Techniques`]
//! says what each does at a vertex. Portals are crossed as part of the path
//! (radiance is unchanged through them) and counted against their own
//! budget, separate from surface bounces; a portal met at the end of that
//! budget is black.

use glam::DVec3;

use super::mis::{self, Segment, Technique, Vertex};
use super::portal_light::gather;
use super::{Context, SampleStats};
use crate::geometry::Ray;
use crate::geometry::ray::spawn;
use crate::render::material::Material;
use crate::render::sampler::SampleSource;
use crate::scene::build::HitKind;

/// Sobol dimensions used by the camera (pixel jitter, lens).
pub const CAMERA_DIMS: u32 = 4;
/// Sobol dimensions each bounce reads: direct light (3), BSDF (2), roulette
/// (1), padded to two sets of four so the sets line up with `sample_4d`.
pub const BOUNCE_DIMS: u32 = 8;

/// The last rough vertex, kept to weight an emitter the BSDF sample hits.
#[derive(Debug, Clone, Copy)]
struct Previous<'m> {
    vertex: Vertex<'m>,
    /// The direction sampled there, in the vertex's space: the BSDF's pdf
    /// is of this direction, not of the ray's after portals turned it.
    wi: DVec3,
}

/// Radiance arriving along the camera ray `ray` for one sample.
pub fn radiance(
    ctx: &Context,
    mut ray: Ray,
    sampler: &mut impl SampleSource,
    stats: &mut SampleStats,
) -> DVec3 {
    let scene = ctx.scene;
    let s = ctx.settings;
    let mut l = DVec3::ZERO;
    let mut beta = DVec3::ONE;
    let mut bounces = 0u32;
    let mut portal_depth = 0u32;
    // None at the camera and after a mirror: every technique but the BSDF's
    // is impossible there, so emitters found count fully.
    let mut prev: Option<Previous> = None;
    let mut seg = Segment::new();
    loop {
        stats.rays += 1;
        let Some(hit) = scene.intersect(&ray, f64::INFINITY) else {
            l += beta * scene.background;
            break;
        };
        if let HitKind::Portal { index, hit: ph } = hit.kind {
            if portal_depth >= s.max_portal_depth {
                break;
            }
            portal_depth += 1;
            let p = &scene.portals[index as usize];
            let q = &scene.portals[p.link];
            seg.cross(index, hit.t, -ray.d.dot(p.n), p.radius, q.radius);
            ray = p.teleport(q, &ray, &ph);
            continue;
        }
        seg.travel(hit.t);
        let Some(material) = scene.material_of(&hit.kind) else {
            break;
        };
        let wo = -ray.d;
        if let Material::Emissive { radiance } = material {
            let cos_z = wo.dot(hit.n);
            if cos_z > 0.0 {
                let w = match &prev {
                    None => 1.0,
                    Some(pv) => mis::weight(
                        ctx,
                        &pv.vertex,
                        &seg,
                        scene.light_of(&hit.kind),
                        cos_z,
                        pv.wi,
                        Technique::Bsdf,
                    ),
                };
                l += beta * *radiance * w;
            }
            break;
        }
        if bounces >= s.max_depth {
            break;
        }
        let n = if hit.n.dot(wo) < 0.0 { -hit.n } else { hit.n };
        let continues = ctx.tech.diffuse_bounces || !matches!(material, Material::Diffuse { .. });
        let vertex = Vertex {
            p: hit.p,
            n,
            wo,
            material,
            budget: s.max_portal_depth - portal_depth,
            bsdf_continues: continues && !material.is_delta(),
        };
        sampler.set_dimension(CAMERA_DIMS + bounces * BOUNCE_DIMS);
        if ctx.tech.light_sampling && material.wants_light_sampling() {
            l += beta * gather(ctx, &vertex, bounces, sampler, stats);
        }
        bounces += 1;
        if !continues {
            break;
        }
        sampler.set_dimension(CAMERA_DIMS + (bounces - 1) * BOUNCE_DIMS + 3);
        let Some(bs) = material.sample(n, wo, sampler.next_2d()) else {
            break;
        };
        beta *= bs.weight;
        let u_rr = sampler.next_1d();
        if ctx.tech.roulette && bounces > 3 {
            let q = beta.max_element().min(0.95);
            if q <= 0.0 || u_rr >= q {
                break;
            }
            beta /= q;
        }
        if beta == DVec3::ZERO {
            break;
        }
        prev = (ctx.tech.light_sampling && !bs.delta).then_some(Previous { vertex, wi: bs.wi });
        seg.reset();
        ray = spawn(hit.p, hit.n, bs.wi);
    }
    l
}
