//! The built, traceable scene and its intersection queries.
//!
//! [`Scene::build`] turns a valid [`SceneDesc`] into flat arrays: analytic
//! primitives and triangles (behind a BVH only when there are many), infinite
//! planes, portals, materials and lights, plus tables computed once per scene
//! (light choice, the portal chains the `image` estimator follows, the
//! irradiance at each portal centre for `naive`). Building is deterministic:
//! every worker that builds the same description traces the same scene.

use std::collections::HashMap;
use std::ops::ControlFlow;
use std::sync::OnceLock;

use glam::DVec3;

use crate::geometry::bvh::Bvh;
use crate::geometry::portal::PortalHit;
use crate::geometry::ray::{offset_origin, spawn_to};
use crate::geometry::shapes::{Aabb, Disc, Plane, Quad, Sphere, Triangle};
use crate::geometry::{Portal, Ray};
use crate::render::camera::Camera;
use crate::render::light::{GRAZING, Light, LightPoint, LightTable};
use crate::render::material::Material;
use crate::scene::model::{MaterialKind, PointLightDesc, SceneDefaults, SceneDesc, ShapeDesc};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BuildError {
    #[error("unknown material `{0}`")]
    UnknownMaterial(String),
    #[error("portal `{0}` is linked to `{1}`, which does not exist")]
    UnknownLink(String, String),
    #[error("portal `{0}` is linked to itself")]
    SelfLink(String),
    #[error(
        "the camera is degenerate (eye on target, up parallel to the view, or a bad field of view)"
    )]
    Camera,
    #[error("{0} has a non-finite or non-positive size")]
    Degenerate(String),
}

/// A finite primitive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Prim {
    Sphere(Sphere),
    Quad(Quad),
    Disc(Disc),
    Triangle(Triangle),
}

impl Prim {
    #[inline]
    pub fn intersect(&self, ray: &Ray, t_max: f64) -> Option<f64> {
        match self {
            Prim::Sphere(s) => s.intersect(ray, t_max),
            Prim::Quad(q) => q.intersect(ray, t_max),
            Prim::Disc(d) => d.intersect(ray, t_max),
            Prim::Triangle(t) => t.intersect(ray, t_max),
        }
    }
    /// `p`, computed as `o + t d` for a hit, moved back onto the surface.
    /// That point's rounding error grows with the ray's length, as
    /// `eps (|o| + t)`, which the spawn offset (ulps of the point's own
    /// coordinates) does not cover: a floor at y = 0.04 seen from 3000 away shadowed
    /// itself in 9 % of its pixels. Projected, the error is that of the
    /// surface's own coordinates.
    #[inline]
    pub fn on_surface(&self, p: DVec3) -> DVec3 {
        match self {
            Prim::Sphere(s) => {
                let r = p - s.center;
                let len = r.length();
                if len > 0.0 {
                    s.center + r * (s.radius / len)
                } else {
                    p
                }
            }
            Prim::Quad(q) => p - q.normal * (p - q.origin).dot(q.normal),
            Prim::Disc(d) => p - d.normal * (p - d.center).dot(d.normal),
            Prim::Triangle(t) => p - t.normal * (p - t.a).dot(t.normal),
        }
    }
    /// Unit geometric normal at `p`, pointing to the front side.
    #[inline]
    pub fn normal(&self, p: DVec3) -> DVec3 {
        match self {
            Prim::Sphere(s) => s.normal_at(p),
            Prim::Quad(q) => q.normal,
            Prim::Disc(d) => d.normal,
            Prim::Triangle(t) => t.normal,
        }
    }
    /// Whether some point of the primitive may lie within `gap` of `p`
    /// (world units): its box grown by `gap` holds `p`, and so does the
    /// shell of a sphere or the slab of a flat one. A near miss may say
    /// yes; a primitive that does come that close never says no.
    fn may_come_within(&self, p: DVec3, gap: f64) -> bool {
        let b = self.bounds();
        let in_box = (b.min - gap).cmple(p).all() && p.cmple(b.max + gap).all();
        in_box
            && match self {
                Prim::Sphere(s) => ((p - s.center).length() - s.radius).abs() <= gap,
                _ => self
                    .flat_extent()
                    .is_some_and(|(n, pts)| pts.iter().any(|&c| (p - c).dot(n).abs() <= gap)),
            }
    }
    /// A flat primitive's front normal and the points that span it
    /// (corners; a disc's centre and four rim points); `None` for a sphere.
    fn flat_extent(&self) -> Option<(DVec3, Vec<DVec3>)> {
        match self {
            Prim::Sphere(_) => None,
            Prim::Quad(q) => Some((
                q.normal,
                vec![
                    q.origin,
                    q.origin + q.e1,
                    q.origin + q.e2,
                    q.origin + q.e1 + q.e2,
                ],
            )),
            Prim::Disc(d) => Some((
                d.normal,
                vec![
                    d.center,
                    d.center + d.s * d.radius,
                    d.center - d.s * d.radius,
                    d.center + d.t * d.radius,
                    d.center - d.t * d.radius,
                ],
            )),
            Prim::Triangle(t) => Some((t.normal, vec![t.a, t.b, t.c])),
        }
    }
    /// Moves a flat primitive by `v` (its shape unchanged).
    fn translate(&mut self, v: DVec3) {
        match self {
            Prim::Sphere(s) => s.center += v,
            Prim::Quad(q) => q.origin += v,
            Prim::Disc(d) => d.center += v,
            Prim::Triangle(t) => {
                t.a += v;
                t.b += v;
                t.c += v;
            }
        }
    }
    pub fn bounds(&self) -> Aabb {
        match self {
            Prim::Sphere(s) => s.bounds(),
            Prim::Quad(q) => q.bounds(),
            Prim::Disc(d) => d.bounds(),
            Prim::Triangle(t) => t.bounds(),
        }
    }
    pub fn area(&self) -> f64 {
        match self {
            Prim::Sphere(s) => s.area(),
            Prim::Quad(q) => q.area(),
            Prim::Disc(d) => d.area(),
            Prim::Triangle(t) => t.area(),
        }
    }
    /// Uniform point on the surface and its front normal.
    #[inline]
    pub fn sample(&self, u: [f64; 2]) -> (DVec3, DVec3) {
        match self {
            Prim::Sphere(s) => s.sample(u),
            Prim::Quad(q) => (q.sample(u), q.normal),
            Prim::Disc(d) => (d.sample(u), d.normal),
            Prim::Triangle(t) => (t.sample(u), t.normal),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    pub prim: Prim,
    pub material: u32,
    /// Index into [`Scene::lights`] when this surface is an area light.
    pub light: Option<u32>,
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HitKind {
    /// A surface (index into `surfaces`, or `planes` when `plane`).
    Surface {
        index: u32,
        plane: bool,
    },
    Portal {
        index: u32,
        hit: PortalHit,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub p: DVec3,
    /// Unit geometric normal, pointing to the front side of the surface.
    pub n: DVec3,
    pub kind: HitKind,
}

/// Portal chains the `image` estimator follows: sequences of entry portals
/// `P1..Pk` where each next entry can be seen from the previous exit.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Chains {
    /// `next[q]`: entry portals a ray leaving portal `q` can reach.
    pub next: Vec<Vec<u16>>,
    /// Chains enumerated up to this many portals (all of them up to there).
    pub max_len: usize,
    /// Every chain of length `1..=max_len`, shortest first, as index ranges
    /// into `portals`.
    pub list: Vec<(u32, u16)>,
    pub portals: Vec<u16>,
    /// `lit_exit[q]`: some light lies in front of portal `q`, so a chain
    /// leaving by it can reach one (kept for [`Scene::chain_followed`],
    /// which otherwise walked every light at every `mis` weight).
    pub lit_exit: Vec<bool>,
}

/// Most chains the image estimator enumerates per shading point.
pub const MAX_CHAINS: usize = 256;

#[derive(Debug)]
pub struct Scene {
    pub camera: Camera,
    pub background: DVec3,
    pub defaults: SceneDefaults,
    pub materials: Vec<Material>,
    pub surfaces: Vec<Surface>,
    /// Infinite planes with their material.
    pub planes: Vec<(Plane, u32)>,
    /// Built only when there are enough finite primitives to pay for it.
    bvh: Option<Bvh>,
    /// Without a BVH: the finite primitives by type, so each type's test
    /// is inlined in its own tight loop instead of dispatched per primitive.
    flat: Flat,
    pub portals: Vec<Portal>,
    pub lights: Vec<Light>,
    pub light_table: LightTable,
    /// Per light: `1 / area` and the area density with the light choice,
    /// `pmf / area` (0 for point lights), divided once here instead of at
    /// every light sample; and its [`LightPoint::rounding`].
    light_densities: Vec<(f64, f64, f64)>,
    /// Largest magnitude of any coordinate the geometry is given in (finite
    /// primitives' and portals' bounds, planes' feet from the origin), world units: what
    /// the rounding of every hit distance scales with, beside the ray's
    /// origin (see [`Scene::flush_gap`]).
    coord_scale: f64,
    pub chains: Chains,
    /// `E_Q` per portal: direct irradiance at the portal's centre from the
    /// lights in front of it (for the `naive` estimator), computed at the
    /// first call of [`Scene::portal_irradiance`]: it costs shadow rays per
    /// portal and light, which a scene rendered another way (and every
    /// scene the coordinator only checks) never pays.
    portal_irradiance: OnceLock<Vec<DVec3>>,
}

/// The finite primitives of a small scene grouped by type, each with its
/// index into `surfaces` (ascending within a type).
#[derive(Debug, Default)]
struct Flat {
    /// Bounds of them all, padded far past any rounding of a hit point, so
    /// a ray that misses it (most rays to the sky) skips every test.
    bounds: Aabb,
    spheres: Vec<(Sphere, u32)>,
    quads: Vec<(Quad, u32)>,
    discs: Vec<(Disc, u32)>,
    triangles: Vec<(Triangle, u32)>,
}

impl Flat {
    fn new(surfaces: &[Surface]) -> Flat {
        let mut f = Flat::default();
        for (i, s) in surfaces.iter().enumerate() {
            f.bounds = f.bounds.union(s.prim.bounds());
            let i = i as u32;
            match s.prim {
                Prim::Sphere(p) => f.spheres.push((p, i)),
                Prim::Quad(p) => f.quads.push((p, i)),
                Prim::Disc(p) => f.discs.push((p, i)),
                Prim::Triangle(p) => f.triangles.push((p, i)),
            }
        }
        if !surfaces.is_empty() {
            let b = f.bounds;
            let pad = DVec3::splat(
                1e-6 * (b.max - b.min)
                    .max(b.min.abs().max(b.max.abs()))
                    .max_element()
                    + 1e-9,
            );
            f.bounds = Aabb {
                min: b.min - pad,
                max: b.max + pad,
            };
        }
        f
    }

    /// Whether the ray may meet a primitive before `t_max`. Conservative: a
    /// direction with a zero, subnormal or NaN component (its inverse may be
    /// infinite, where the slab test can make NaN) always may. Testing `d`
    /// rather than the inverse keeps the test off the division's latency,
    /// and every component at least `MIN_POSITIVE` has a finite inverse.
    #[inline(always)]
    fn may_hit(&self, ray: &Ray, t_max: f64) -> bool {
        let normal = ray.d.abs().cmpge(DVec3::splat(f64::MIN_POSITIVE)).all();
        !normal || self.bounds.hit(ray.o, DVec3::ONE / ray.d, t_max)
    }

    /// Index of the nearest hit nearer than `*best_t`, which it lowers to
    /// that hit's distance. Equal distances go to the lower index, which is
    /// what one loop over all surfaces in index order with `t < best_t`
    /// picks.
    #[inline(always)]
    fn nearest(&self, ray: &Ray, best_t: &mut f64) -> Option<u32> {
        let mut best: Option<u32> = None;
        if !self.may_hit(ray, *best_t) {
            return None;
        }
        macro_rules! scan {
            ($list:expr) => {
                for &(ref prim, i) in $list {
                    let limit = match best {
                        Some(b) if i < b => best_t.next_up(),
                        _ => *best_t,
                    };
                    if let Some(t) = prim.intersect(ray, limit) {
                        *best_t = t;
                        best = Some(i);
                    }
                }
            };
        }
        scan!(&self.spheres);
        scan!(&self.quads);
        scan!(&self.discs);
        scan!(&self.triangles);
        best
    }

    #[inline(always)]
    fn any(&self, ray: &Ray, t_max: f64) -> bool {
        // No box test: shadow rays end at lights, which are in the box.
        let hits = |t: Option<f64>| t.is_some();
        self.spheres
            .iter()
            .any(|(p, _)| hits(p.intersect(ray, t_max)))
            || self
                .quads
                .iter()
                .any(|(p, _)| hits(p.intersect(ray, t_max)))
            || self
                .discs
                .iter()
                .any(|(p, _)| hits(p.intersect(ray, t_max)))
            || self
                .triangles
                .iter()
                .any(|(p, _)| hits(p.intersect(ray, t_max)))
    }
}

/// Below this many finite primitives a linear loop beats a BVH.
const BVH_THRESHOLD: usize = 12;

/// Two surfaces closer than this, along their normal, per unit of the
/// largest coordinate involved, are one plane (2^8 ulps, 5.7e-14): a portal
/// then wins over the surface it is set into, and a light over a surface
/// it is flush with. See [`Scene::flush_gap`].
const FLUSH: f64 = 256.0 * f64::EPSILON;

/// Surfaces near a light that [`lift_flush_lights`] looks at, at most
/// (their boxes meet the light's), and of those, the ones in its plane it
/// takes a lift from. Each light looked at every surface it met: hours for
/// a 16 MB scene of lights stacked on surfaces (10 000 of each, in one
/// place: 4.7 s). Surfaces across the light's plane (walls meeting a
/// ceiling light's edge) cost a look, not a lift: a cap on all of them left
/// a light flush with its ceiling unlifted behind 64 wall triangles. Real
/// scenes come nowhere near either: a light in a finely meshed ceiling
/// meets its neighbouring triangles, which lie in one plane, so the first
/// of them give its lift.
const FLUSH_LOOKS: usize = 4096;
const FLUSH_LIFTS: usize = 64;

/// Light-plane pairs past which [`lift_flush_lights`] tests each light
/// against the first [`FLUSH_LOOKS`] planes only (planes are infinite, so
/// every light meets every plane).
const FLUSH_PLANE_PAIRS: usize = 100_000_000;

/// Lifts each flat area light that lies in the plane of a surface that is
/// not a light (a light set into a ceiling, or a floor) to half a flush gap
/// in front of that surface; returns how many moved, and how many lights
/// met more surfaces than it looks at ([`FLUSH_LOOKS`], [`FLUSH_LIFTS`],
/// [`FLUSH_PLANE_PAIRS`]). Shadow rays already
/// take such a light over the surface (they stop testing surfaces a gap
/// short of it), but BSDF rays met the light or the surface by the rounding
/// of their planes: the light's direct view speckled, and in MIS the BSDF
/// technique's share of its light was lost where the surface won (`path`
/// 15 % dark under a tilted one). Half a gap (128 ulps of the coordinates)
/// is 3 times the planes' worst rounding ([`Scene::flush_gap`]), so every
/// ray from in front now meets the light first, and a portal set into the
/// light still wins over it. `gap` is the widest flush gap of the scene's
/// rays (origins out to the camera or the geometry); a light counts as in a
/// surface's plane when all its points lie within it.
fn lift_flush_lights(
    surfaces: &mut [Surface],
    planes: &[(Plane, u32)],
    gap: f64,
) -> (usize, usize) {
    // How far to move the light (points `pts`, normal `n`) so that it lies
    // half a gap in front of the plane through `p` with normal `m`, if it
    // lies in that plane (`None` if not).
    let lift = |pts: &[DVec3], n: DVec3, p: DVec3, m: DVec3| {
        let along = n.dot(m);
        if along.abs() < 0.5 || !pts.iter().all(|&x| (x - p).dot(m).abs() <= gap) {
            return None;
        }
        let nearest = pts
            .iter()
            .map(|&x| (x - p).dot(m) / along)
            .fold(f64::INFINITY, f64::min);
        Some((0.5 * gap - nearest).max(0.0))
    };
    // The flat surfaces that are not lights, found by region: testing each
    // against every light took quadratic time (13.5 s for 80 000 emissive
    // triangles). Each with its box, normal and a point of its plane.
    let flat_light = |s: &Surface| s.light.is_some() && !matches!(s.prim, Prim::Sphere(_));
    let lights = surfaces.iter().filter(|s| flat_light(s)).count();
    if lights == 0 {
        return (0, 0);
    }
    let others: Vec<(Aabb, DVec3, DVec3)> = surfaces
        .iter()
        .filter(|s| s.light.is_none())
        .filter_map(|s| {
            let (m, q) = s.prim.flat_extent()?;
            Some((s.prim.bounds(), m, q[0]))
        })
        .collect();
    let index = Bvh::build(&others.iter().map(|o| o.0).collect::<Vec<_>>());
    let plane_looks = if lights.saturating_mul(planes.len()) <= FLUSH_PLANE_PAIRS {
        planes.len()
    } else {
        FLUSH_LOOKS.min(planes.len())
    };
    let mut shifts = Vec::new();
    let mut crowded = 0;
    for (i, s) in surfaces.iter().enumerate() {
        if s.light.is_none() {
            continue;
        }
        let Some((n, pts)) = s.prim.flat_extent() else {
            continue;
        };
        let b = s.prim.bounds();
        let mut shift = planes[..plane_looks]
            .iter()
            .filter_map(|(pl, _)| lift(&pts, n, pl.point, pl.normal))
            .fold(0.0, f64::max);
        let (mut looks, mut lifts) = (FLUSH_LOOKS, FLUSH_LIFTS);
        let near = Aabb {
            min: b.min - gap,
            max: b.max + gap,
        };
        let mut cut_short = plane_looks < planes.len();
        index.overlapping(near, |j| {
            let (bounds, m, q) = others[j as usize];
            if !near.overlaps(&bounds) {
                return ControlFlow::Continue(());
            }
            if looks == 0 || lifts == 0 {
                cut_short = true;
                return ControlFlow::Break(());
            }
            looks -= 1;
            if let Some(by) = lift(&pts, n, q, m) {
                lifts -= 1;
                shift = shift.max(by);
            }
            ControlFlow::Continue(())
        });
        crowded += usize::from(cut_short);
        if shift > 0.0 {
            shifts.push((i, n * shift));
        }
    }
    for &(i, by) in &shifts {
        surfaces[i].prim.translate(by);
    }
    (shifts.len(), crowded)
}

fn v3(p: [f64; 3]) -> DVec3 {
    DVec3::from_array(p)
}

/// The scene's materials, and each name's index (the first of a name wins).
fn build_materials(desc: &SceneDesc) -> (Vec<Material>, HashMap<&str, u32>) {
    let materials = desc
        .materials
        .iter()
        .map(|m| match m.kind {
            MaterialKind::Diffuse { albedo } => Material::Diffuse { albedo: v3(albedo) },
            MaterialKind::Mirror { tint } => Material::Mirror { tint: v3(tint) },
            MaterialKind::Glossy { tint, roughness } => Material::Glossy {
                tint: v3(tint),
                exponent: Material::glossy_exponent(roughness),
            },
            MaterialKind::Emissive { radiance } => Material::Emissive {
                radiance: v3(radiance),
            },
        })
        .collect();
    // Looked up per triangle: a linear search made 2M triangles of the
    // last of 10 000 materials a minute's build.
    let mut by_name: HashMap<&str, u32> = HashMap::with_capacity(desc.materials.len());
    for (i, m) in desc.materials.iter().enumerate() {
        by_name.entry(m.name.as_str()).or_insert(i as u32);
    }
    (materials, by_name)
}

/// Finite primitives and infinite planes with their material indices.
type Prims = (Vec<(Prim, u32)>, Vec<(Plane, u32)>);

/// The shapes and mesh triangles as primitives, shapes first, in file
/// order (a primitive's index is its surface index); degenerate
/// triangles are dropped, any other degenerate shape is an error.
fn build_prims(
    desc: &SceneDesc,
    find_material: impl Fn(&str) -> Result<u32, BuildError>,
) -> Result<Prims, BuildError> {
    let mut surfaces = Vec::new();
    let mut planes = Vec::new();
    for (i, s) in desc.shapes.iter().enumerate() {
        let bad = || BuildError::Degenerate(format!("shape #{}", i + 1));
        match s {
            ShapeDesc::Sphere {
                center,
                radius,
                material,
            } => {
                if !(*radius > 0.0 && radius.is_finite()) {
                    return Err(bad());
                }
                surfaces.push((
                    Prim::Sphere(Sphere {
                        center: v3(*center),
                        radius: *radius,
                    }),
                    find_material(material)?,
                ));
            }
            ShapeDesc::Plane {
                point,
                normal,
                material,
            } => {
                let n = v3(*normal).try_normalize().ok_or_else(bad)?;
                planes.push((
                    Plane {
                        // The plane's foot from the origin, not the point as
                        // given: a point far along the plane would grow
                        // `coord_scale`, and with it the flush gap (a floor
                        // given at x = 1e11 stopped shadow rays metres short
                        // of a point light), and the rounding of every hit.
                        point: n * v3(*point).dot(n),
                        normal: n,
                    },
                    find_material(material)?,
                ));
            }
            ShapeDesc::Quad {
                origin,
                edge1,
                edge2,
                material,
            } => {
                let (e1, e2) = (v3(*edge1), v3(*edge2));
                let a = e1.cross(e2).length();
                if !(a > 0.0 && a.is_finite()) {
                    return Err(bad());
                }
                surfaces.push((
                    Prim::Quad(Quad::new(v3(*origin), e1, e2)),
                    find_material(material)?,
                ));
            }
            ShapeDesc::Disc {
                center,
                normal,
                radius,
                material,
            } => {
                let n = v3(*normal).try_normalize().ok_or_else(bad)?;
                if !(*radius > 0.0 && radius.is_finite()) {
                    return Err(bad());
                }
                surfaces.push((
                    Prim::Disc(Disc::new(v3(*center), n, *radius)),
                    find_material(material)?,
                ));
            }
        }
    }
    for mesh in &desc.meshes {
        let mats: Vec<u32> = mesh
            .materials
            .iter()
            .map(|m| find_material(m))
            .collect::<Result<_, _>>()?;
        for (k, tri) in mesh.triangles.iter().enumerate() {
            let get = |i: u32| mesh.positions.get(i as usize).map(|p| v3(*p));
            let (Some(a), Some(b), Some(c)) = (get(tri[0]), get(tri[1]), get(tri[2])) else {
                return Err(BuildError::Degenerate(format!(
                    "mesh `{}` face #{}",
                    mesh.name,
                    k + 1
                )));
            };
            // Degenerate triangles cover no area: drop them.
            if let Some(t) = Triangle::new(a, b, c) {
                let m = mesh
                    .material_of
                    .get(k)
                    .and_then(|&i| mats.get(i as usize))
                    .copied()
                    .ok_or_else(|| {
                        BuildError::UnknownMaterial(format!(
                            "#{} of mesh `{}` face #{}",
                            mesh.material_of.get(k).copied().unwrap_or(0),
                            mesh.name,
                            k + 1
                        ))
                    })?;
                surfaces.push((Prim::Triangle(t), m));
            }
        }
    }
    Ok((surfaces, planes))
}

/// Surfaces from primitives, with an area light for each that glows, then
/// the point lights after them.
fn build_lights(
    prims: Vec<(Prim, u32)>,
    materials: &[Material],
    point_lights: &[PointLightDesc],
) -> (Vec<Surface>, Vec<Light>) {
    let mut lights = Vec::new();
    let surfaces = prims
        .into_iter()
        .enumerate()
        .map(|(i, (prim, material))| {
            let light = match materials.get(material as usize) {
                Some(Material::Emissive { radiance }) if radiance.max_element() > 0.0 => {
                    lights.push(Light::Area {
                        surface: i as u32,
                        radiance: *radiance,
                        area: prim.area(),
                    });
                    Some(lights.len() as u32 - 1)
                }
                _ => None,
            };
            Surface {
                prim,
                material,
                light,
            }
        })
        .collect();
    for pl in point_lights {
        lights.push(Light::Point {
            position: v3(pl.position),
            intensity: v3(pl.intensity),
        });
    }
    (surfaces, lights)
}

/// Per light: `1 / area`, its choice probability over its area, and the
/// rounding bound of a point sampled on it (`Scene::light_densities`).
///
/// A point light has no surface whose cosine would say how far before it a
/// flush surface is met, so one that something comes within `gap` of (set
/// into a ceiling, on a portal) takes the widest band, `1 / GRAZING` gaps
/// along the shadow ray. Any other is at least `gap` from every surface,
/// so a hit farther than a gap before it is really in front of it, and its
/// band is one gap: the widest one let a cover 11 units under a point light
/// pass its light in a scene placed at 1e11, where a gap is 0.011.
fn light_densities(
    lights: &[Light],
    surfaces: &[Surface],
    planes: &[(Plane, u32)],
    portals: &[Portal],
    table: &LightTable,
    gap: f64,
) -> Vec<(f64, f64, f64)> {
    let points = lights.iter().filter(|l| l.is_delta()).count();
    let pairs = points.saturating_mul(surfaces.len() + planes.len() + portals.len());
    let too_many = pairs > 100_000_000;
    lights
        .iter()
        .enumerate()
        .map(|(i, l)| match *l {
            Light::Area { area, surface, .. } => {
                let rounding = match surfaces[surface as usize].prim {
                    Prim::Triangle(t) => {
                        let (e1, e2) = (t.e1(), t.e2());
                        let k = e1.length() * e2.length() / e1.cross(e2).length();
                        if k.is_finite() { k.max(1.0) } else { 1.0 }
                    }
                    _ => 1.0,
                };
                (1.0 / area, table.pmf(i) / area, rounding)
            }
            Light::Point { position, .. } => {
                // Past 1e8 pairs (10 000 point lights beside a large mesh)
                // every point light takes the widest band, as all did
                // before: the test of every surface per light is quadratic.
                let flush = too_many
                    || surfaces
                        .iter()
                        .any(|s| s.prim.may_come_within(position, gap))
                    || planes
                        .iter()
                        .any(|(pl, _)| (position - pl.point).dot(pl.normal).abs() <= gap)
                    || portals.iter().any(|q| {
                        (position - q.center).length() <= q.radius + gap
                            && (position - q.center).dot(q.n).abs() <= gap
                    });
                (0.0, 0.0, if flush { 1.0 / GRAZING } else { 1.0 })
            }
        })
        .collect()
}

/// The portals, each with its link's index; a missing or self link, or a
/// non-finite or non-positive number, is an error.
fn build_portals(desc: &SceneDesc) -> Result<Vec<Portal>, BuildError> {
    let mut portals = Vec::with_capacity(desc.portals.len());
    for p in &desc.portals {
        let link = desc
            .portals
            .iter()
            .position(|q| q.name == p.link)
            .ok_or_else(|| BuildError::UnknownLink(p.name.clone(), p.link.clone()))?;
        if desc.portals[link].name == p.name {
            return Err(BuildError::SelfLink(p.name.clone()));
        }
        let numbers = [
            p.center[0],
            p.center[1],
            p.center[2],
            p.theta,
            p.phi,
            p.rho,
            p.radius,
        ];
        if !numbers.iter().all(|v| v.is_finite()) || p.radius <= 0.0 {
            return Err(BuildError::Degenerate(format!("portal `{}`", p.name)));
        }
        portals.push(Portal::new(
            v3(p.center),
            p.theta,
            p.phi,
            p.rho,
            p.radius,
            link,
        ));
    }
    Ok(portals)
}

impl Scene {
    pub fn build(desc: &SceneDesc) -> Result<Scene, BuildError> {
        let c = &desc.camera;
        let camera = Camera::new(
            v3(c.eye),
            v3(c.target),
            v3(c.up),
            c.vfov_deg,
            c.aperture,
            c.focus_distance,
        )
        .ok_or(BuildError::Camera)?;
        let (materials, by_name) = build_materials(desc);
        let (prims, planes) = build_prims(desc, |name| {
            by_name
                .get(name)
                .copied()
                .ok_or_else(|| BuildError::UnknownMaterial(name.to_string()))
        })?;
        let (mut surfaces, lights) = build_lights(prims, &materials, &desc.point_lights);
        let portals = build_portals(desc)?;

        let coord_scale = surfaces
            .iter()
            .map(|s| s.prim.bounds())
            .chain(portals.iter().map(Portal::bounds))
            .map(|b| b.min.abs().max(b.max.abs()).max_element())
            .chain(planes.iter().map(|(pl, _)| pl.point.abs().max_element()))
            .fold(0.0_f64, f64::max);
        // Rays start at the camera or on the geometry.
        let reach = v3(c.eye).abs().max_element().max(coord_scale);
        let widest_gap = FLUSH * (reach + coord_scale);
        let (_, crowded) = lift_flush_lights(&mut surfaces, &planes, widest_gap);
        if crowded > 0 {
            tracing::warn!(
                "{crowded} area lights each meet more surfaces than the build looks at \
                 ({FLUSH_LOOKS} near it, {FLUSH_LIFTS} in its plane); each is lifted \
                 off the surfaces it lies flush with among those only"
            );
        }
        let light_table = LightTable::new(&lights);
        let light_densities = light_densities(
            &lights,
            &surfaces,
            &planes,
            &portals,
            &light_table,
            widest_gap,
        );

        let bvh = (surfaces.len() > BVH_THRESHOLD).then(|| {
            let bounds: Vec<Aabb> = surfaces.iter().map(|s| s.prim.bounds()).collect();
            Bvh::build(&bounds)
        });
        let flat = if bvh.is_none() {
            Flat::new(&surfaces)
        } else {
            Flat::default()
        };

        let mut scene = Scene {
            camera,
            background: v3(desc.background),
            defaults: desc.defaults.clone(),
            materials,
            surfaces,
            planes,
            bvh,
            flat,
            portals,
            lights,
            light_densities,
            coord_scale,
            light_table,
            chains: Chains::default(),
            portal_irradiance: OnceLock::new(),
        };
        scene.chains = scene.build_chains();
        Ok(scene)
    }

    #[inline]
    pub fn material_of(&self, kind: &HitKind) -> Option<&Material> {
        match *kind {
            HitKind::Surface {
                index,
                plane: false,
            } => self
                .materials
                .get(self.surfaces[index as usize].material as usize),
            HitKind::Surface { index, plane: true } => {
                self.materials.get(self.planes[index as usize].1 as usize)
            }
            HitKind::Portal { .. } => None,
        }
    }

    /// The area light a surface hit belongs to, if any.
    #[inline]
    pub fn light_of(&self, kind: &HitKind) -> Option<u32> {
        match *kind {
            HitKind::Surface {
                index,
                plane: false,
            } => self.surfaces[index as usize].light,
            _ => None,
        }
    }

    /// Nearest surface hit within `t_max` (portals ignored).
    #[inline]
    fn nearest_surface(&self, ray: &Ray, t_max: f64) -> (f64, Option<HitKind>) {
        let mut best_t = t_max;
        let mut best = None;
        for (i, (pl, _)) in self.planes.iter().enumerate() {
            if let Some(t) = pl.intersect(ray, best_t)
                && !self.starts_on(pl, ray, t)
            {
                best_t = t;
                best = Some(HitKind::Surface {
                    index: i as u32,
                    plane: true,
                });
            }
        }
        match &self.bvh {
            Some(bvh) => {
                bvh.traverse(ray.o, ray.d, best_t, |p, t| {
                    if let Some(th) = self.surfaces[p as usize].prim.intersect(ray, t) {
                        best = Some(HitKind::Surface {
                            index: p,
                            plane: false,
                        });
                        Some(th)
                    } else {
                        Some(t)
                    }
                });
                if let Some(HitKind::Surface {
                    index,
                    plane: false,
                }) = best
                {
                    // Recover the exact distance of the winning primitive.
                    if let Some(t) = self.surfaces[index as usize].prim.intersect(ray, t_max) {
                        best_t = t;
                    }
                }
            }
            None => {
                if let Some(index) = self.flat.nearest(ray, &mut best_t) {
                    best = Some(HitKind::Surface {
                        index,
                        plane: false,
                    });
                }
            }
        }
        (best_t, best)
    }

    /// How far apart along their normal (world units) two surfaces met by
    /// a ray from `o` may lie and still be one plane: 2^8 ulps (`FLUSH`)
    /// of `|o|∞` plus the scene's largest coordinate.
    ///
    /// Why that is enough: a plane's hit distance `((c - o) . n) / (d . n)`
    /// is off, to first order, by at most about 10 ulps of `|c|∞ + |o|∞`
    /// over the cosine (a subtraction and a three-term dot product, each
    /// rounding once per operation, and a division), and the plane's own
    /// representation (its normal normalised or from `sincos`, a few ulps
    /// per component, times `|p - c|`) adds about as much. Two surfaces
    /// through the same points, both given in coordinates within
    /// `coord_scale`, thus differ along the ray by under about 40 ulps of
    /// `|o|∞ + coord_scale` over the cosine, even with every rounding at its
    /// worst: 2^8 leaves 6 times that (and a triangle's Möller-Trumbore
    /// distance, which loses `1 / sin` of its angle at `a`, up to that
    /// factor); the hard cases and the flush tests pass even with 2^3. The
    /// gap depends on where the coordinates are, not on how far the ray
    /// went: a band of 1e-9 of the distance let a portal 5e-6 behind a wall
    /// show through it from 1e4 away. Its price: surfaces within it count
    /// as one plane, 5.7e-10 apart at coordinates of 1e4.
    #[inline]
    pub fn flush_gap(&self, o: DVec3) -> f64 {
        FLUSH * (o.abs().max_element() + self.coord_scale)
    }

    /// Nearest hit: surfaces, and portals from the front. A portal wins over
    /// a surface it is coplanar with (set into a floor), deterministically:
    /// over one behind which it lies within [`Scene::flush_gap`] along the
    /// portal's normal (that over [`GRAZING`] along rays more grazing).
    #[inline]
    pub fn intersect(&self, ray: &Ray, t_max: f64) -> Option<Hit> {
        let (t_s, surf) = self.nearest_surface(ray, t_max);
        let mut best: Option<Hit> = None;
        if !self.portals.is_empty() {
            let (mut limit, gap) = if surf.is_some() {
                let gap = self.flush_gap(ray.o);
                (t_s + gap / GRAZING, gap)
            } else {
                (t_max, 0.0)
            };
            for (i, portal) in self.portals.iter().enumerate() {
                if let Some(h) = portal.intersect(ray, limit) {
                    // Past the surface: only within the gap along the
                    // portal's normal (a dot product on portal hits only).
                    if h.t > t_s && (h.t - t_s) * -ray.d.dot(portal.n) > gap {
                        continue;
                    }
                    limit = h.t;
                    best = Some(Hit {
                        t: h.t,
                        p: portal.point(h.u, h.v),
                        n: portal.n,
                        kind: HitKind::Portal {
                            index: i as u32,
                            hit: h,
                        },
                    });
                }
            }
        }
        if best.is_some() {
            return best;
        }
        let kind = surf?;
        let p = ray.at(t_s);
        let (p, n) = match kind {
            HitKind::Surface { index, plane: true } => {
                let pl = &self.planes[index as usize].0;
                (p - pl.normal * (p - pl.point).dot(pl.normal), pl.normal)
            }
            HitKind::Surface { index, .. } => {
                let prim = &self.surfaces[index as usize].prim;
                let p = prim.on_surface(p);
                (p, prim.normal(p))
            }
            HitKind::Portal { .. } => (p, DVec3::ZERO),
        };
        Some(Hit { t: t_s, p, n, kind })
    }

    /// Whether anything, a surface or a portal's front, lies on the ray
    /// before `t_max`. A straight segment that crosses a portal is not a
    /// path (the ray would have been teleported), so portals occlude.
    #[inline]
    pub fn occluded(&self, ray: &Ray, t_max: f64) -> bool {
        self.occluded_split(ray, t_max, t_max)
    }

    /// Whether a shadow ray `ray` (from a shading point, or the last leg
    /// from a portal exit) to light point `lp` is blocked, or the emitter
    /// faces away from it. Surfaces occlude up to
    /// [`LightPoint::shadow_span`]'s stop, so neither the light nor a
    /// surface flush with it does; portal fronts up to the light and as far
    /// past it, as in [`Scene::intersect`]: a portal set into an emitter
    /// covers it (the portal wins over the coplanar surface), so light
    /// sampling never finds emitter area that no path can reach.
    #[inline]
    pub fn occluded_to_light(&self, ray: &Ray, lp: &LightPoint) -> bool {
        let gap = self.flush_gap(ray.o) * lp.rounding;
        let Some((t_surfaces, t_light)) = lp.shadow_span(ray, gap) else {
            return true;
        };
        self.occluded_split(ray, t_surfaces, 2.0 * t_light - t_surfaces)
    }

    /// Whether `ray`, which meets plane `pl` at `t`, starts on it: within
    /// the flush gap of its origin, along the normal. Such a ray left that
    /// plane (or a surface flush with it), and its hit is the rounding of
    /// the plane's own points: a point far from the origin is known to
    /// about `ε Σ |p_i n_i|` along the normal, with terms up to `|p|`, which
    /// for a normal close to an axis passes the spawn offset (at 1e10, a
    /// plane tilted by 4e-5 met 9 % of its own bounces again).
    #[inline]
    fn starts_on(&self, pl: &Plane, ray: &Ray, t: f64) -> bool {
        t * ray.d.dot(pl.normal).abs() <= self.flush_gap(ray.o)
    }

    #[inline]
    fn occluded_split(&self, ray: &Ray, t_max: f64, t_portals: f64) -> bool {
        if self.planes.iter().any(|(pl, _)| {
            pl.intersect(ray, t_max)
                .is_some_and(|t| !self.starts_on(pl, ray, t))
        }) {
            return true;
        }
        if self
            .portals
            .iter()
            .any(|p| p.intersect(ray, t_portals).is_some())
        {
            return true;
        }
        match &self.bvh {
            Some(bvh) => {
                let mut hit = false;
                bvh.traverse(ray.o, ray.d, t_max, |p, t| {
                    if self.surfaces[p as usize].prim.intersect(ray, t).is_some() {
                        hit = true;
                        None
                    } else {
                        Some(t)
                    }
                });
                hit
            }
            None => self.flat.any(ray, t_max),
        }
    }

    /// Chooses a point on light `light` with `u` in `[0, 1)^2`.
    #[inline]
    pub fn sample_light(&self, light: usize, u: [f64; 2]) -> Option<LightPoint> {
        match *self.lights.get(light)? {
            Light::Area {
                surface, radiance, ..
            } => {
                let (p, n) = self.surfaces[surface as usize].prim.sample(u);
                Some(LightPoint {
                    p,
                    n,
                    emission: radiance,
                    pdf_area: self.light_densities[light].0,
                    rounding: self.light_densities[light].2,
                })
            }
            Light::Point {
                position,
                intensity,
            } => Some(LightPoint {
                p: position,
                n: DVec3::ZERO,
                emission: intensity,
                pdf_area: 0.0,
                rounding: self.light_densities[light].2,
            }),
        }
    }

    /// Area density of choosing a point on area light `light` (light choice
    /// included).
    #[inline]
    pub fn light_pdf_area(&self, light: u32) -> f64 {
        self.light_densities
            .get(light as usize)
            .map_or(0.0, |&(_, pdf, _)| pdf)
    }

    /// Whether some point of the light may lie in front of portal `q`.
    fn light_in_front_of(&self, light: &Light, q: &Portal) -> bool {
        match *light {
            Light::Point { position, .. } => q.in_front(position),
            Light::Area { surface, .. } => {
                let b = self.surfaces[surface as usize].prim.bounds();
                (0..8).any(|i| {
                    let c = DVec3::new(
                        if i & 1 == 0 { b.min.x } else { b.max.x },
                        if i & 2 == 0 { b.min.y } else { b.max.y },
                        if i & 4 == 0 { b.min.z } else { b.max.z },
                    );
                    q.in_front(c)
                })
            }
        }
    }

    fn build_chains(&self) -> Chains {
        let n = self.portals.len();
        // Disc `a` reaches in front of the plane of `b`.
        let reaches = |a: &Portal, b: &Portal| {
            let s = (1.0 - a.n.dot(b.n).powi(2)).max(0.0).sqrt();
            (a.center - b.center).dot(b.n) + a.radius * s > 0.0
        };
        let next: Vec<Vec<u16>> = (0..n)
            .map(|q| {
                let pq = &self.portals[q];
                (0..n)
                    .filter(|&p| {
                        p != q && reaches(&self.portals[p], pq) && reaches(pq, &self.portals[p])
                    })
                    .map(|p| p as u16)
                    .collect()
            })
            .collect();
        let lit_exit: Vec<bool> = (0..n)
            .map(|q| {
                self.lights
                    .iter()
                    .any(|l| self.light_in_front_of(l, &self.portals[q]))
            })
            .collect();
        // Breadth-first: all chains of length k before any of length k + 1,
        // stopping at the last length that keeps the total under MAX_CHAINS.
        let mut frontier: Vec<Vec<u16>> = (0..n as u16).map(|p| vec![p]).collect();
        let mut chains = Chains {
            next: next.clone(),
            lit_exit: lit_exit.clone(),
            ..Chains::default()
        };
        let limit = crate::render::Limits::default().max_portal_depth as usize;
        let mut all: Vec<Vec<u16>> = Vec::new();
        let mut len = 1;
        while !frontier.is_empty() && len <= limit {
            let useful: Vec<&Vec<u16>> = frontier
                .iter()
                .filter(|c| {
                    c.last()
                        .is_some_and(|&p| lit_exit[self.portals[p as usize].link])
                })
                .collect();
            if all.len() + useful.len() > MAX_CHAINS {
                break;
            }
            all.extend(useful.into_iter().cloned());
            chains.max_len = len;
            let mut grown = Vec::new();
            let mut cut = false;
            for c in &frontier {
                let Some(&last) = c.last() else { continue };
                for &p in &next[self.portals[last as usize].link] {
                    let mut g = c.clone();
                    g.push(p);
                    grown.push(g);
                }
                if grown.len() > 4 * MAX_CHAINS {
                    cut = true;
                    break;
                }
            }
            if cut {
                // The next length's chains were not all grown: listing some
                // of them would leave `chain_followed` (which checks only
                // length and adjacency) accepting chains that are not
                // sampled, so stop at this length.
                break;
            }
            frontier = grown;
            len += 1;
        }
        for c in all {
            chains
                .list
                .push((chains.portals.len() as u32, c.len() as u16));
            chains.portals.extend(c);
        }
        chains
    }

    /// Whether `chain` (entry portals) is one the image estimator follows.
    pub fn chain_followed(&self, chain: &[u16]) -> bool {
        if chain.is_empty() || chain.len() > self.chains.max_len {
            return false;
        }
        let Some(&last) = chain.last() else {
            return false;
        };
        let lit = self
            .portals
            .get(last as usize)
            .and_then(|p| self.chains.lit_exit.get(p.link))
            .copied()
            .unwrap_or(false);
        lit && chain.windows(2).all(|w| {
            let exit = self.portals[w[0] as usize].link;
            self.chains.next[exit].contains(&w[1])
        })
    }

    /// `E_Q` of portal `q` (zero for an index out of range): the direct
    /// irradiance at its centre, computed for every portal at the first
    /// call (by one thread; the others wait for it).
    pub fn portal_irradiance(&self, q: usize) -> DVec3 {
        self.portal_irradiance
            .get_or_init(|| {
                (0..self.portals.len())
                    .map(|q| self.irradiance_at_portal(q))
                    .collect()
            })
            .get(q)
            .copied()
            .unwrap_or(DVec3::ZERO)
    }

    /// Direct irradiance at portal `q`'s centre from lights in front of it,
    /// by a fixed quadrature (deterministic, so every worker agrees): a
    /// 24x24 grid on each light while that stays within
    /// [`IRRADIANCE_RAYS`] shadow rays, else that many points chosen over
    /// all lights in proportion to power (a 34 KB file of 4000 emissive
    /// triangles and 64 portals took 12 s of grids).
    fn irradiance_at_portal(&self, q: usize) -> DVec3 {
        const STRATA: usize = 24;
        if self.lights.len() * STRATA * STRATA > IRRADIANCE_RAYS {
            return self.sampled_irradiance_at_portal(q);
        }
        let (portal, n) = (&self.portals[q], (STRATA * STRATA) as f64);
        let mut e = DVec3::ZERO;
        for (light, l) in self.lights.iter().enumerate() {
            if l.is_delta() {
                e += self.irradiance_from(portal, light, [0.5; 2], 1.0);
                continue;
            }
            for i in 0..STRATA {
                for j in 0..STRATA {
                    let u = [
                        (i as f64 + 0.5) / STRATA as f64,
                        (j as f64 + 0.5) / STRATA as f64,
                    ];
                    e += self.irradiance_from(portal, light, u, n);
                }
            }
        }
        e
    }

    /// [`Scene::irradiance_at_portal`] for many lights, at a cost of about
    /// [`IRRADIANCE_RAYS`] shadow rays: only the lights in front of the
    /// portal count; each point light is one exact ray, and each area light
    /// gets at least one point and the rest of its share of their power
    /// (the golden-ratio (R2) sequence on it), weighted by the points it
    /// got, so no light is dropped or counted twice by the rounding of its
    /// share. Past [`IRRADIANCE_RAYS`] lights in front, the points are
    /// spread over the power table instead (the light of point `k` chosen
    /// by `(k + 1/2) / K`), a coarser rule at a fixed cost.
    fn sampled_irradiance_at_portal(&self, q: usize) -> DVec3 {
        const A1: f64 = 0.754_877_666_246_692_8;
        const A2: f64 = 0.569_840_290_998_053_3;
        let portal = &self.portals[q];
        let fract = |v: f64| v - v.floor();
        let r2 = |k: usize| [fract(0.5 + A1 * k as f64), fract(0.5 + A2 * k as f64)];
        let front: Vec<usize> = (0..self.lights.len())
            .filter(|&i| self.light_table.pmf(i) > 0.0)
            .filter(|&i| self.light_in_front_of(&self.lights[i], portal))
            .collect();
        if front.len() > IRRADIANCE_RAYS {
            let k_all = IRRADIANCE_RAYS as f64;
            return (0..IRRADIANCE_RAYS)
                .filter_map(|k| {
                    let i = self.light_table.choose((k as f64 + 0.5) / k_all)?;
                    let density = self.light_table.pmf(i) * k_all;
                    Some(self.irradiance_from(portal, i, r2(k), density))
                })
                .sum();
        }
        let share: f64 = front.iter().map(|&i| self.light_table.pmf(i)).sum();
        let mut e = DVec3::ZERO;
        for &i in &front {
            let n = if self.lights[i].is_delta() {
                1
            } else {
                let of_budget = IRRADIANCE_RAYS as f64 * self.light_table.pmf(i) / share;
                (of_budget as usize).clamp(1, IRRADIANCE_RAYS)
            };
            for k in 0..n {
                e += self.irradiance_from(portal, i, r2(k), n as f64);
            }
        }
        e
    }

    /// One quadrature point of `E_Q` at `portal`'s centre: the irradiance
    /// from the point `u` picks on `light`, shadow-tested, over its area
    /// density and `density` (the points given to the light, or the light's
    /// choice); a point light is its own point, its cosine 1.
    fn irradiance_from(&self, portal: &Portal, light: usize, u: [f64; 2], density: f64) -> DVec3 {
        let Some(lp) = self.sample_light(light, u) else {
            return DVec3::ZERO;
        };
        let x = offset_origin(portal.center, portal.n);
        let to = lp.p - x;
        let d2 = to.length_squared();
        let w = to / d2.sqrt();
        let cos_x = w.dot(portal.n);
        let cos_z = if lp.pdf_area > 0.0 { -w.dot(lp.n) } else { 1.0 };
        if !(cos_x > 0.0 && cos_z > 0.0 && density > 0.0) {
            return DVec3::ZERO;
        }
        let (ray, _) = spawn_to(x, portal.n, lp.p);
        if self.occluded_to_light(&ray, &lp) {
            return DVec3::ZERO;
        }
        let area_density = if lp.pdf_area > 0.0 { lp.pdf_area } else { 1.0 };
        lp.emission * (cos_x * cos_z / (d2 * area_density * density))
    }
}

/// Shadow rays per portal that the `naive` estimator's `E_Q` may cost.
pub const IRRADIANCE_RAYS: usize = 16_384;

/// The scene of scene-file text `text`, for the tests below and the
/// renderer's.
#[cfg(test)]
pub(crate) fn test_scene(text: &str) -> Scene {
    let desc = crate::scene::parse::parse_str(text, None).expect("scene");
    Scene::build(&desc).expect("build")
}

#[cfg(test)]
mod flat_tests {
    use super::*;
    use crate::render::sampler::mix64;

    /// The per-type loops pick what one loop over every surface in index
    /// order picks, ties included (duplicated primitives tie exactly), and
    /// the bounding box never turns a hit away.
    #[test]
    fn per_type_loops_match_one_loop_in_index_order() {
        let v = DVec3::new;
        let quad = Prim::Quad(Quad::new(
            v(-1.0, 0.5, -1.0),
            v(2.0, 0.0, 0.0),
            v(0.0, 0.0, 2.0),
        ));
        let tri = Triangle::new(v(-1.0, 0.5, -1.0), v(1.0, 0.5, -1.0), v(-1.0, 0.5, 1.0));
        let prims = [
            Prim::Sphere(Sphere {
                center: v(0.3, 0.2, 0.0),
                radius: 0.7,
            }),
            quad,
            Prim::Disc(Disc::new(v(0.0, 0.5, 0.0), v(0.0, 1.0, 0.0), 1.0)),
            Prim::Triangle(tri.expect("triangle")),
            quad,
            Prim::Sphere(Sphere {
                center: v(0.3, 0.2, 0.0),
                radius: 0.7,
            }),
        ];
        let surfaces: Vec<Surface> = prims
            .iter()
            .map(|&prim| Surface {
                prim,
                material: 0,
                light: None,
            })
            .collect();
        let flat = Flat::new(&surfaces);
        let mut z = 11u64;
        let mut unit = || {
            z = mix64(z);
            crate::render::sampler::unit(z) * 2.0 - 1.0
        };
        let (mut hits, mut ties) = (0, 0);
        for _ in 0..20_000 {
            let o = v(unit() * 3.0, unit() * 3.0, unit() * 3.0);
            let d = v(unit(), unit(), unit()).normalize();
            let ray = Ray::new(o, d);
            let t_max = if unit() > 0.0 { f64::INFINITY } else { 2.0 };
            let mut want = (t_max, None);
            for (i, s) in surfaces.iter().enumerate() {
                if let Some(t) = s.prim.intersect(&ray, want.0) {
                    want = (t, Some(i as u32));
                }
            }
            let mut got_t = t_max;
            let got = flat.nearest(&ray, &mut got_t);
            assert_eq!((got_t, got), want, "ray {ray:?}");
            assert_eq!(flat.any(&ray, t_max), want.1.is_some());
            if let Some(i) = got {
                hits += 1;
                // The duplicate of the winner hits at the same distance.
                ties += usize::from(matches!(i, 0 | 1));
            }
        }
        assert!(hits > 400 && ties > 300, "{hits} hits, {ties} ties");
    }
}

#[cfg(test)]
mod chain_tests {
    use super::*;

    /// 16 pairs of tilted portals facing each other (every exit sees many
    /// entries, so chains multiply past what is enumerated) and a pair
    /// whose exit faces a light.
    fn many_portals() -> Scene {
        let mut text = String::from(
            "camera 0 5 30  0 5 0  0 1 0  50\n\
             material light emissive 10 10 10\n\
             quad -5 -1000 0  10 0 0  0 0 10  light\n",
        );
        for i in 0..16 {
            let x = 4 * i;
            text += &format!(
                "portal A{i} {x} 5 0  1.5707963267948966 0.2 0  1 B{i}\n\
                 portal B{i} {x} 5 10  1.5707963267948966 2.941592653589793 0  1 A{i}\n"
            );
        }
        text += "portal C -20 5 5  0 1.5707963267948966 0  1 D\n\
                 portal D 0 -10 5  -1.5707963267948966 1.5707963267948966 0  1 C\n";
        test_scene(&text)
    }

    /// Every chain `chain_followed` accepts is one the image estimator
    /// enumerates (else its light is weighted for a technique that never
    /// samples it). The enumeration once stopped growing chains part-way
    /// through a length and still counted that length as complete.
    #[test]
    fn followed_chains_are_exactly_the_listed_ones() {
        let s = many_portals();
        let c = &s.chains;
        let listed: std::collections::HashSet<&[u16]> = c
            .list
            .iter()
            .map(|&(start, len)| &c.portals[start as usize..start as usize + len as usize])
            .collect();
        assert!(c.max_len >= 1 && !listed.is_empty());
        let mut frontier: Vec<Vec<u16>> = (0..s.portals.len() as u16).map(|p| vec![p]).collect();
        let mut followed = 0;
        for len in 1..=c.max_len + 1 {
            for ch in &frontier {
                if s.chain_followed(ch) {
                    assert!(len <= c.max_len, "{ch:?} is longer than max_len");
                    assert!(
                        listed.contains(ch.as_slice()),
                        "{ch:?} followed, not listed"
                    );
                    followed += 1;
                }
            }
            frontier = frontier
                .iter()
                .flat_map(|ch| {
                    let exit = s.portals[ch[ch.len() - 1] as usize].link;
                    c.next[exit].iter().map(move |&p| {
                        let mut g = ch.clone();
                        g.push(p);
                        g
                    })
                })
                .collect();
        }
        assert_eq!(followed, listed.len());
    }
}

#[cfg(test)]
mod irradiance_tests {
    use super::*;

    /// Irradiance at the centre of a portal facing up, 1 below the centre of
    /// a 2x2 emitter of radiance 1 facing down, made of `n x n` quads:
    /// `E = 4 L A / sqrt(1 + A^2) atan(A / sqrt(1 + A^2))` with `A = 1`
    /// (four corner rectangles' form factors, times pi L).
    fn under_a_square_light(n: usize) -> Scene {
        let mut text = String::from(
            "camera 0 5 30  0 0 0  0 1 0  50\n\
             material light emissive 1 1 1\n\
             portal A 0 0 0  1.5707963267948966 1.5707963267948966 0  1 B\n\
             portal B 20 0 0  1.5707963267948966 1.5707963267948966 0  1 A\n",
        );
        let side = 2.0 / n as f64;
        for i in 0..n {
            for j in 0..n {
                let (x, z) = (-1.0 + side * i as f64, -1.0 + side * j as f64);
                text += &format!("quad {x} 1 {z}  {side} 0 0  0 0 {side}  light\n");
            }
        }
        test_scene(&text)
    }

    fn exact() -> f64 {
        let a = 1.0_f64;
        let s = (1.0 + a * a).sqrt();
        4.0 * a / s * libm::atan(a / s)
    }

    /// Both quadratures: the grid on each of few lights, and the fixed
    /// number of power-sampled points over many (36 quads here, past the
    /// grid's budget), which keeps the cost of `E_Q` independent of the
    /// number of emitters.
    #[test]
    fn portal_irradiance_matches_the_form_factor_of_a_square() {
        let e = exact();
        // 1: a grid on one light; 6: points shared out per light; 130:
        // more lights than points, spread over the power table.
        for n in [1, 6, 130] {
            let scene = under_a_square_light(n);
            assert_eq!(
                scene.lights.len() * 576 > IRRADIANCE_RAYS,
                n > 1,
                "which quadrature"
            );
            let got = scene.portal_irradiance(0);
            // Deterministic rules on a smooth integrand; here the error is
            // 4.6e-4 of E for the grid, 1.8e-5 and 3e-6 for the points.
            for c in got.to_array() {
                assert!((c - e).abs() < 1e-3 * e, "{n}x{n} quads: {got} against {e}");
            }
            assert_eq!(scene.portal_irradiance(2), DVec3::ZERO, "no such portal");
        }
    }
}

#[cfg(test)]
mod far_hit_tests {
    use super::*;
    use crate::geometry::ray::spawn;
    use crate::render::sampler::mix64;

    /// The next uniform number of the stream `k`.
    fn uniform(k: &mut u64) -> f64 {
        *k = mix64(*k);
        crate::render::sampler::unit(*k)
    }

    /// A random direction to the side of `hit`'s normal that `ray` came
    /// from, and the ray spawned along it.
    fn bounce(hit: &Hit, ray: &Ray, key: &mut u64) -> (DVec3, Ray) {
        let n = hit.n * hit.n.dot(-ray.d).signum();
        let (s, t) = n.any_orthonormal_pair();
        let (a, b) = (uniform(key) * 2.0 - 1.0, uniform(key) * 2.0 - 1.0);
        let d = (n * (0.05 + uniform(key)) + s * a + t * b).normalize();
        (d, spawn(hit.p, n, d))
    }

    /// Shoots 4000 rays made by `aim` at `scene`, bounces each hit off its
    /// surface, and checks that the bounce meets nothing, nor is shadowed
    /// (the scenes hold one surface); how many rays hit.
    fn bounces_meet_nothing(
        scene: &Scene,
        key: &mut u64,
        what: &str,
        mut aim: impl FnMut(&mut u64) -> Ray,
    ) -> usize {
        let mut hits = 0;
        for _ in 0..4000 {
            let ray = aim(key);
            let Some(hit) = scene.intersect(&ray, f64::INFINITY) else {
                continue;
            };
            hits += 1;
            let (d, out) = bounce(&hit, &ray, key);
            let again = scene.intersect(&out, f64::INFINITY);
            assert!(
                again.is_none(),
                "{what}: {hit:?} met again by {d:?}: {again:?}"
            );
            assert!(
                !scene.occluded(&out, 1e3),
                "{what}: {hit:?} shadowed by itself"
            );
        }
        hits
    }

    /// A ray leaving a convex or flat surface to the side of its normal
    /// never meets that surface again. From 3000 away, a hit point where
    /// `o + t d` rounds it lies up to ~1e-12 off the surface, more than the
    /// spawn offset near small coordinates, and such rays met their own
    /// surface; moved back onto it (`Prim::on_surface`), none does.
    #[test]
    fn rays_leaving_a_far_hit_never_meet_its_surface() {
        let shapes = [
            "sphere 0.3 0.04 0.1  0.5 w",
            "quad -0.5 0.04 0.5  1 0 0.01  0 0.02 -1 w",
            "disc 0.02 0.04 -0.03  0.1 1 0.2  0.7 w",
        ];
        let u = uniform;
        let mut key = 7u64;
        for shape in shapes {
            let text = format!(
                "camera 0 1 5  0 0 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\n{shape}\n"
            );
            let scene = test_scene(&text);
            let hits = bounces_meet_nothing(&scene, &mut key, shape, |k| {
                // From a point ~3000 away towards a point near the shape.
                let eye = DVec3::new(u(k) - 0.5, 0.8, u(k) - 0.2).normalize() * 3000.0;
                let aim = DVec3::new(u(k) - 0.5, 0.04, u(k) - 0.5) * 0.6;
                Ray::new(eye, (aim - eye).normalize())
            });
            assert!(hits > 1000, "{shape}: {hits} hits");
        }
    }

    /// The same for flat primitives far larger than where they are hit:
    /// corners 1e4 away from hit points within 2 of the origin. A hit's
    /// distance is rounded to ulps of the corners' offsets from the ray
    /// (~1e-12 here), not of the hit point's coordinates (the spawn offset
    /// at 0.04 is 1e-13), and up to 39 % of the bounces (a tilted triangle)
    /// met their own surface again, lit from below.
    #[test]
    fn rays_leaving_a_large_flat_primitive_never_meet_it_again() {
        let (s, c) = (libm::sin(0.3), libm::cos(0.3));
        let (h, y) = (1e4, 0.04);
        let shapes = [
            // Corners (-h, -h), (3h, -h), (-h, 3h) in the plane's own
            // coordinates, so the hits lie well inside.
            format!(
                "v {} {y} {}\nv {} {y} {}\nv {} {y} {}\nf 1 2 3",
                -h,
                -h,
                3.0 * h,
                -h,
                -h,
                3.0 * h
            ),
            // The same, tilted by 0.3 rad about x.
            format!(
                "v {} {} {}\nv {} {} {}\nv {} {} {}\nf 1 2 3",
                -h,
                y - h * s,
                h * c,
                3.0 * h,
                y - h * s,
                h * c,
                -h,
                y + 3.0 * h * s,
                -3.0 * h * c
            ),
            format!(
                "quad {} {} {}  0 {} {}  {} 0 0 w",
                -h,
                y + h * s,
                -h * c,
                -2.0 * h * s,
                2.0 * h * c,
                2.0 * h
            ),
            // Its centre 1e4 away along the plane, which is tilted about
            // both x and z (about x only, the large offset meets a zero
            // normal component and the distance is exact).
            format!(
                "disc 0 {} {}  {} {c} {s}  {} w",
                y + h * s,
                -h * c,
                0.2 * c,
                1.5 * h
            ),
        ];
        let u = uniform;
        let mut key = 13u64;
        for shape in &shapes {
            let text = format!(
                "camera 0 1 5  0 0 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\nusemtl w\n{shape}\n"
            );
            let scene = test_scene(&text);
            let hits = bounces_meet_nothing(&scene, &mut key, shape, |k| {
                let eye = DVec3::new(u(k) - 0.5, 5.0, u(k) + 3.0);
                let aim = DVec3::new(u(k) - 0.5, 0.0, u(k) - 0.5) * 4.0;
                Ray::new(eye, (aim - eye).normalize())
            });
            assert!(hits > 3000, "{shape}: {hits} hits");
        }
    }

    /// The same for a slightly tilted infinite plane far from the origin,
    /// seen from 3 above it: its foot from the origin is 8e5 away, so a
    /// hit point projected onto it is off it by ~ulp(8e5) = 1.2e-10, ten
    /// times the spawn offset along a normal this close to an axis, and 9 %
    /// of the bounces met the plane again (and its shadow rays shadowed).
    #[test]
    fn rays_leaving_a_far_tilted_plane_never_meet_it_again() {
        let u = uniform;
        let mut key = 11u64;
        for (x, z, n) in [(1e10, 1e10, "4e-5 1 4e-5"), (3e9, -7e8, "1e-4 1 2e-5")] {
            let text = format!(
                "camera {x} 3 {z}  {x} 0 {}  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\n\
                 plane {x} 0.01 {z}  {n}  w\n",
                z - 1.0
            );
            let scene = test_scene(&text);
            let eye = DVec3::new(x, 3.0, z);
            let hits = bounces_meet_nothing(&scene, &mut key, &format!("plane {n} at {x}"), |k| {
                let aim = DVec3::new(x + u(k) - 0.5, 0.0, z + u(k) - 0.5);
                Ray::new(eye, (aim - eye).normalize())
            });
            assert!(hits > 3000, "{hits} hits");
        }
    }

    /// A hit's normal is unit length wherever the sphere is. Far from the
    /// origin the projected hit point is known to ulps of its coordinates
    /// (2^-9 at 1e13), so `(p - c) / r` for a sphere of radius 1 there was
    /// up to 7e-4 short of unit length, which scaled every cosine and BSDF
    /// that used it.
    #[test]
    fn sphere_normals_are_unit_far_from_the_origin() {
        let u = uniform;
        let mut key = 5u64;
        for x in [0.0, 1e9, 1e13] {
            let text = format!(
                "camera 0 1 5  0 0 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\n\
                 sphere {x} 0 0  1 w\n"
            );
            let scene = test_scene(&text);
            let eye = DVec3::new(x, 0.0, 5.0);
            let mut worst = 0.0f64;
            for _ in 0..2000 {
                let aim = DVec3::new(x + 1.6 * u(&mut key) - 0.8, 1.6 * u(&mut key) - 0.8, 0.0);
                let ray = Ray::new(eye, (aim - eye).normalize());
                if let Some(hit) = scene.intersect(&ray, f64::INFINITY) {
                    worst = worst.max((hit.n.length() - 1.0).abs());
                }
            }
            assert!(worst < 1e-14, "sphere at {x}: |n| off unit by {worst:e}");
        }
    }
}

#[cfg(test)]
mod flush_tests {
    use super::*;

    const AREA: &str = "quad -1 6 -1  2 0 0  0 0 2  light";
    const POINT: &str = "pointlight 0 6 0  1 1 1";

    /// A surface parallel to the ceiling light `light` (area or point, at
    /// (0, 6, 0), facing down) and `h` under it, and whether it shadows the
    /// light's centre from `o`; with the flush gap at `o`. The cover is a
    /// light itself (a dim one), so that the build does not lift the light
    /// over it ([`lift_flush_lights`]): these tests are of the shadow ray's
    /// own rule, which is what portals and curved surfaces get.
    fn covered(light: &str, o: DVec3, h: f64) -> (bool, f64) {
        let text = format!(
            "camera 0 1 5  0 0 0  0 1 0  40\nmaterial w emissive 1e-9 1e-9 1e-9\n\
             material light emissive 1 1 1\n{light}\n\
             quad -2 {} -2  4 0 0  0 0 4  w\n",
            6.0 - h
        );
        let scene = test_scene(&text);
        // Area lights come first, point lights after them.
        let k = if light.starts_with("pointlight") {
            scene.lights.len() - 1
        } else {
            0
        };
        let lp = scene.sample_light(k, [0.5, 0.5]).expect("light point");
        assert_eq!(lp.p, DVec3::new(0.0, 6.0, 0.0));
        let ray = Ray::new(o, (lp.p - o).normalize());
        (scene.occluded_to_light(&ray, &lp), scene.flush_gap(o))
    }

    /// A surface within the flush gap of an area light along the light's
    /// normal is one plane with it and does not shadow it; one farther in
    /// front does. Along a grazing shadow ray (cosine 0.01) the same gap
    /// spans 100 times as much of the ray: a stop that did not divide the
    /// gap by the cosine would let the flush cover shadow the light.
    #[test]
    fn a_cover_shadows_a_light_only_beyond_the_flush_gap_at_any_angle() {
        for o in [DVec3::new(0.0, 0.0, 0.0), DVec3::new(-100.0, 5.0, 0.0)] {
            // The gap without a cover: the cover's coordinates (at most 6)
            // leave the scene's largest coordinate as it is.
            let (_, gap) = covered(AREA, o, 1.0);
            let (flush, gap_flush) = covered(AREA, o, 0.5 * gap);
            let (apart, gap_apart) = covered(AREA, o, 2.0 * gap);
            assert_eq!((gap_flush, gap_apart), (gap, gap), "from {o}");
            assert!(
                !flush,
                "a cover {:e} under the light shadows it from {o}",
                0.5 * gap
            );
            assert!(
                apart,
                "a cover {:e} under the light lets light pass from {o}",
                2.0 * gap
            );
        }
    }

    /// A light on a ceiling laid many times over (one quad, copied) is
    /// lifted off it after testing [`FLUSH_LIFTS`] of the copies, and
    /// counted as crowded; under fewer copies, after testing them all. Each
    /// light was tested against every surface it met: hours for a scene of
    /// a million lights stacked on a million surfaces. Surfaces across its
    /// plane cost no lift: 200 upright slivers standing on the light (walls
    /// meeting it, in a room) left it unlifted when every surface counted.
    #[test]
    fn a_light_on_a_ceiling_laid_many_times_over_is_lifted_after_a_bounded_search() {
        let gap = FLUSH * (6.0 + 6.0);
        let ceiling = |copies: usize| "quad -2 6 -2  4 0 0  0 0 4  w\n".repeat(copies);
        let slivers: String = (0..200)
            .map(|k| {
                let x = -0.99 + 0.0099 * f64::from(k);
                format!("v {x} 6 -0.5\nv {x} 6.5 -0.5\nv {x} 6 0.5\n")
            })
            .chain(std::iter::once("usemtl w\n".to_string()))
            .chain((0..200).map(|k| format!("f {} {} {}\n", 3 * k + 1, 3 * k + 2, 3 * k + 3)))
            .collect();
        for (shapes, crowded) in [
            (ceiling(10), 0),
            (ceiling(FLUSH_LIFTS), 0),
            (ceiling(FLUSH_LIFTS + 1), 1),
            (format!("{slivers}{}", ceiling(1)), 0),
        ] {
            let copies = shapes.lines().count();
            let text = format!(
                "camera 0 1 5  0 0 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\n\
                 material light emissive 1 1 1\nquad -1 6 -1  2 0 0  0 0 2  light\n{shapes}"
            );
            let desc = crate::scene::parse::parse_str(&text, None).expect("scene");
            let (materials, by_name) = build_materials(&desc);
            let (prims, planes) = build_prims(&desc, |name| Ok(by_name[name])).expect("primitives");
            let (mut surfaces, _) = build_lights(prims, &materials, &desc.point_lights);
            assert_eq!(
                lift_flush_lights(&mut surfaces, &planes, gap),
                (1, crowded),
                "{copies} lines of shapes"
            );
            let light = surfaces.iter().find(|s| s.light.is_some()).expect("light");
            let Prim::Quad(q) = light.prim else {
                panic!("a quad light");
            };
            assert!(
                (q.origin.y - (6.0 - 0.5 * gap)).abs() <= 4.0 * f64::EPSILON * 6.0,
                "{copies} copies: light at y = {}",
                q.origin.y
            );
        }
    }

    /// A quad light in the plane of a ceiling, or recessed behind it within
    /// the flush gap, is lifted half a gap in front of it, where every ray
    /// from below meets the light first; one a gap and a half behind it is
    /// left where it is, shadowed by the ceiling.
    #[test]
    fn a_light_in_a_ceilings_plane_is_lifted_in_front_of_it() {
        // Coordinates out to 6, and the camera within them: the widest gap.
        let gap = FLUSH * (6.0 + 6.0);
        let shapes = |y: f64| {
            [
                format!("quad -1 {y} -1  2 0 0  0 0 2  light\n"),
                // The same square as two mesh triangles, facing down.
                format!(
                    "v -1 {y} -1\nv 1 {y} -1\nv 1 {y} 1\nv -1 {y} 1\nusemtl light\n\
                     f 1 2 3\nf 1 3 4\n"
                ),
            ]
        };
        for (recess, lifted) in [(0.0, true), (0.5 * gap, true), (1.5 * gap, false)] {
            for light in shapes(6.0 + recess) {
                let text = format!(
                    "camera 0 1 5  0 0 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\n\
                 material light emissive 1 1 1\n{light}\
                 quad -2 6 -2  4 0 0  0 0 4  w\n"
                );
                let scene = test_scene(&text);
                let y = scene.sample_light(0, [0.5, 0.5]).expect("light point").p.y;
                let want = if lifted {
                    6.0 - 0.5 * gap
                } else {
                    6.0 + recess
                };
                assert!(
                    (y - want).abs() <= 4.0 * f64::EPSILON * 6.0,
                    "recessed {recess:e}: light at y = {y}, want {want}"
                );
                for x in [-0.9, -0.3, 0.0, 0.5, 0.99] {
                    let o = DVec3::new(x * 0.5, 0.0, 0.3);
                    let aim = DVec3::new(x, 6.0, -0.7 * x);
                    let hit = scene
                        .intersect(&Ray::new(o, (aim - o).normalize()), f64::INFINITY)
                        .expect("the ceiling or the light");
                    assert_eq!(
                        scene.light_of(&hit.kind).is_some(),
                        lifted,
                        "{light}recessed {recess:e}, towards {aim}"
                    );
                }
                // Every corner moved, not one: the light stays flat.
                for u in [[0.02, 0.5], [0.98, 0.03], [0.5, 0.97]] {
                    let p = scene.sample_light(0, u).expect("light point").p;
                    assert!((p.y - y).abs() <= 4.0 * f64::EPSILON * 6.0, "{light}{p}");
                }
            }
        }
    }

    /// A point light has no surface to take a cosine from. One that a
    /// surface comes within the scene's widest flush gap of (here, at
    /// coordinates up to 6, `FLUSH * 12`) takes the widest band, `1 /
    /// GRAZING` gaps along the shadow ray, so a ceiling it is set into does
    /// not shadow it even from a grazing ray; one a cover passes farther
    /// from is shadowed by it from a gap on (the widest band let a cover
    /// 4 gaps under the light, and 1024, pass light).
    #[test]
    fn a_cover_shadows_a_point_light_beyond_the_flush_gap() {
        let o = DVec3::ZERO;
        let (_, gap) = covered(POINT, o, 1.0);
        let widest = 2.0 * gap;
        assert!(!covered(POINT, o, 0.25 * widest).0, "a flush cover shadows");
        let grazing =
            DVec3::new(-(1.0f64 - 1e-4).sqrt(), 0.0, 0.0) * 100.0 + DVec3::new(0.0, 5.0, 0.0);
        assert!(
            !covered(POINT, grazing, 0.25 * widest).0,
            "a flush cover shadows along a grazing ray"
        );
        for h in [2.0 * widest, 0.5 * gap / GRAZING, 2.0 * gap / GRAZING, 1e-3] {
            assert!(
                covered(POINT, o, h).0,
                "a cover {h:e} under the light lets light pass"
            );
        }
        assert!(
            !covered(POINT, o, -1e-3).0,
            "a ceiling 1e-3 over the light shadows it"
        );
    }

    /// A point light set into an infinite plane, or into a portal a ray
    /// would cross just past it, is flush with it: from a grazing ray the
    /// plane (met 25 gaps before the light, with the light 1/4 gap behind
    /// it) does not shadow it, and the portal (1/4 gap past it) covers it.
    #[test]
    fn a_point_light_in_a_plane_or_on_a_portal_takes_the_widest_band() {
        let grazing = DVec3::new(-100.0, 6.0 - 1.0, 0.0);
        let run = |cover: &str| {
            let scene = test_scene(&format!(
                "camera 0 1 5  0 0 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\n\
                 pointlight 0 6 0  1 1 1\n{cover}\n"
            ));
            let lp = scene.sample_light(0, [0.5, 0.5]).expect("light point");
            let widest = 2.0 * scene.flush_gap(DVec3::ZERO);
            (scene, lp, widest)
        };
        let (_, _, widest) = run("sphere 0 0 0 6 w");
        let h = 0.25 * widest;
        let (scene, lp, _) = run(&format!("plane 0 {} 0  0 -1 0  w", 6.0 - h));
        let ray = Ray::new(grazing, (lp.p - grazing).normalize());
        assert!(!scene.occluded_to_light(&ray, &lp), "the plane shadows");
        let (scene, lp, _) = run(&format!(
            "portal a  0 {} 0  -1.5707963267949 1.5707963267949 0  3  b\nportal b  0 -20 0  0 0 0  1  a",
            6.0 + h
        ));
        assert!(scene.portals[0].n.y < -0.99, "{}", scene.portals[0].n);
        let ray = Ray::new(grazing, (lp.p - grazing).normalize());
        assert!(
            scene.occluded_to_light(&ray, &lp),
            "the portal does not cover it"
        );
    }

    /// The same far from the origin: a scene at 1e11, where a flush gap is
    /// 0.011 and the widest band 11.7. A cover 2 under a point light 5
    /// over the floor shadows it (it did not: the floor under it was lit).
    #[test]
    fn a_cover_shadows_a_point_light_in_a_scene_far_from_the_origin() {
        let x = 1e11;
        let text = format!(
            "camera {x} 2 10  {x} 0 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\n\
             plane {x} 0 0  0 1 0  w\npointlight {x} 5 0  1 1 1\n\
             quad {} 3 -2  4 0 0  0 0 4  w\n",
            x - 2.0
        );
        let scene = test_scene(&text);
        let lp = scene.sample_light(0, [0.5, 0.5]).expect("light point");
        assert_eq!(lp.p, DVec3::new(x, 5.0, 0.0));
        for o in [DVec3::new(x, 0.0, 0.0), DVec3::new(x + 1.0, 0.0, 0.5)] {
            let ray = Ray::new(o, (lp.p - o).normalize());
            assert!(
                scene.occluded_to_light(&ray, &lp),
                "lit under the cover at {o}"
            );
        }
        // Beside the cover the floor is lit.
        let o = DVec3::new(x + 6.0, 0.0, 0.0);
        let ray = Ray::new(o, (lp.p - o).normalize());
        assert!(!scene.occluded_to_light(&ray, &lp), "dark beside the cover");
    }

    /// A wall facing +z at z = 0 with a portal (also facing +z) set `h`
    /// behind it, and whether the ray from `o` to the wall's origin meets
    /// the portal; with the flush gap at `o`.
    fn portal_wins(o: DVec3, h: f64) -> (bool, f64) {
        let text = format!(
            "camera 0 0 5  0 0 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\n\
             quad -2 -2 0  4 0 0  0 4 0  w\n\
             portal a  0 0 {}  0 0 0  1  b\nportal b  10 0 0  0 0 0  1  a\n",
            -h
        );
        let scene = test_scene(&text);
        let ray = Ray::new(o, (-o).normalize());
        let hit = scene.intersect(&ray, f64::INFINITY).expect("a hit");
        (
            matches!(hit.kind, HitKind::Portal { index: 0, .. }),
            scene.flush_gap(o),
        )
    }

    /// A portal set into a wall within the flush gap behind it, along its
    /// normal, wins over the wall; one at twice the gap does not. Along a
    /// ray of cosine 0.01 the gap spans 100 times as much of the ray: a
    /// search that stopped one gap past the wall, or a test that measured
    /// the gap along the ray, would let the wall hide the flush portal.
    #[test]
    fn a_portal_wins_over_a_wall_only_within_the_flush_gap_at_any_angle() {
        let grazing = DVec3::new(-(1.0f64 - 1e-4).sqrt(), 0.0, 0.01) * 100.0;
        for o in [DVec3::new(0.0, 0.0, 5.0), grazing] {
            let (_, gap) = portal_wins(o, 0.0);
            let (flush, gap_flush) = portal_wins(o, 0.5 * gap);
            let (apart, gap_apart) = portal_wins(o, 2.0 * gap);
            assert_eq!((gap_flush, gap_apart), (gap, gap), "from {o}");
            assert!(
                flush,
                "the wall hides a portal {:e} behind it from {o}",
                0.5 * gap
            );
            assert!(
                !apart,
                "a portal {:e} behind the wall shows from {o}",
                2.0 * gap
            );
        }
    }
}
