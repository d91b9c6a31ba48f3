//! Scene validation shared by every front end.
//!
//! [`validate`] checks a [`SceneDesc`] however it was produced (the
//! `.obj`-extended parser, JSON, the HTTP API): finite numbers, positive radii,
//! non-degenerate normals, edges and camera frames, known material names,
//! unique names, portal links (present, not to itself, mutual), and the size
//! [`Limits`]. Each [`ValidationError`] names the [`Item`] at fault (kind, index
//! and name), so a front end can map it back to where it came from: the OBJ
//! parser keeps a line number per item and reports that line.
//!
//! Decisions the format leaves open, fixed here:
//! - Portal links must be **mutual**: if `a` links to `b` then `b` links to
//!   `a`. The teleport transform `T_{P->Q}` is inverted by `T_{Q->P}`
//!   (DESIGN.md 1), so a one-way link has no consistent way back.
//! - Colours that reflect (diffuse albedo, mirror and glossy tints) must lie in
//!   `[0, 1]` per channel (energy conservation). Radiances and intensities must
//!   be finite and `>= 0`, and so must each emitter's power (the weight the
//!   light table gives it: radiance x area x pi, or intensity x 4 pi, in
//!   luminance) and each channel's (what its light samples carry), which is
//!   checked on the shape, mesh triangle or point light.
//! - Degenerate (zero-area) mesh triangles are allowed; they are never hit.
//! - Coordinates, lengths, radii, quad areas and the eye-target distance lie
//!   within `1e-150..1e150` ([`MAX_MAGNITUDE`]; coordinates may be 0), where
//!   the build's and tracer's squares of them stay finite and non-zero.

use std::collections::HashMap;
use std::fmt;

use glam::DVec3;

use crate::geometry::shapes::{Disc, Quad, Sphere, Triangle};
use crate::render::light::Light;
use crate::scene::model::{
    CameraDesc, MaterialKind, MeshDesc, Point, PortalDesc, Rgb, SceneDesc, ShapeDesc,
};

/// Size limits, enforced by [`validate_with`] and by the parsers while they
/// read (a parser stops as soon as a count passes its limit, so memory stays
/// bounded by these numbers and by `max_scene_bytes`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Limits {
    /// Largest scene text (OBJ or JSON) in bytes. Default 256 MiB.
    pub max_scene_bytes: usize,
    /// Largest `.mtl` file in bytes. Default 16 MiB.
    pub max_mtl_bytes: usize,
    /// Most `mtllib` files per scene. Default 64.
    pub max_mtl_files: usize,
    /// Most mesh vertex positions in the whole scene (OBJ `v` lines, and the
    /// positions of all [`MeshDesc`]s together). Default 4 000 000.
    pub max_vertices: usize,
    /// Most mesh triangles in the whole scene, after triangulation.
    /// Default 2 000 000.
    pub max_triangles: usize,
    /// Most meshes (OBJ objects or groups with faces). Default 100 000.
    pub max_meshes: usize,
    /// Most analytic shapes (spheres, planes, quads, discs). Default 100 000.
    pub max_primitives: usize,
    /// Most point lights. Default 10 000.
    pub max_point_lights: usize,
    /// Most portals. Default 64.
    pub max_portals: usize,
    /// Most materials (scene `material` lines plus `.mtl` materials).
    /// Default 10 000.
    pub max_materials: usize,
    /// Longest material, portal or mesh name in bytes. Default 256.
    pub max_name_bytes: usize,
    /// Largest image width and height in pixels. Default 16 384.
    pub max_image_side: u32,
    /// Most pixels (`width * height`). Default 67 108 864 (8192 x 8192).
    pub max_pixels: u64,
    /// Most samples per pixel. Default 65 536, the render settings' own
    /// default limit (`render::Limits::max_spp`), so a scene's `samples`
    /// that passes here is never refused later without its line.
    pub max_samples: u32,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_scene_bytes: 256 << 20,
            max_mtl_bytes: 16 << 20,
            max_mtl_files: 64,
            max_vertices: 4_000_000,
            max_triangles: 2_000_000,
            max_meshes: 100_000,
            max_primitives: 100_000,
            max_point_lights: 10_000,
            max_portals: 64,
            max_materials: 10_000,
            max_name_bytes: 256,
            max_image_side: crate::render::MAX_IMAGE_SIDE,
            max_pixels: 1 << 26,
            max_samples: 1 << 16,
        }
    }
}

/// The part of a scene description a [`ValidationError`] is about.
///
/// Indices are positions in the corresponding `Vec` of [`SceneDesc`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Item {
    /// The scene as a whole (not used by the checks here; kept for front
    /// ends that report whole-scene problems).
    Scene,
    Camera,
    /// `defaults.width` / `defaults.height`.
    Resolution,
    /// `defaults.samples`.
    Samples,
    Background,
    /// A material's definition: its name.
    Material {
        index: usize,
        name: String,
    },
    /// A material's colour or roughness (in an `.mtl`, a line of its own).
    MaterialValue {
        index: usize,
        name: String,
    },
    /// `kind` is `sphere`, `plane`, `quad` or `disc`.
    Shape {
        index: usize,
        kind: &'static str,
    },
    Mesh {
        index: usize,
        name: String,
    },
    /// A position of a mesh.
    MeshVertex {
        mesh: usize,
        vertex: usize,
    },
    /// The vertex indices of a mesh triangle.
    MeshTriangle {
        mesh: usize,
        triangle: usize,
    },
    /// A mesh's material name `material`, which `triangle` is the first
    /// to use (where an `.obj` scene's error is reported).
    MeshMaterial {
        mesh: usize,
        material: usize,
        triangle: usize,
    },
    /// A mesh triangle's material index.
    MeshMaterialOf {
        mesh: usize,
        triangle: usize,
    },
    PointLight {
        index: usize,
    },
    Portal {
        index: usize,
        name: String,
    },
}

impl Item {
    /// The item's place in the JSON form, e.g. `portals[1]`.
    pub fn json_path(&self) -> String {
        match self {
            Item::Scene => "scene".to_owned(),
            Item::Camera => "camera".to_owned(),
            Item::Resolution => "defaults".to_owned(),
            Item::Samples => "defaults.samples".to_owned(),
            Item::Background => "background".to_owned(),
            Item::Material { index, .. } | Item::MaterialValue { index, .. } => {
                format!("materials[{index}]")
            }
            Item::Shape { index, .. } => format!("shapes[{index}]"),
            Item::Mesh { index, .. } => format!("meshes[{index}]"),
            Item::MeshVertex { mesh, vertex } => format!("meshes[{mesh}].positions[{vertex}]"),
            Item::MeshTriangle { mesh, triangle } => {
                format!("meshes[{mesh}].triangles[{triangle}]")
            }
            Item::MeshMaterial { mesh, material, .. } => {
                format!("meshes[{mesh}].materials[{material}]")
            }
            Item::MeshMaterialOf { mesh, triangle } => {
                format!("meshes[{mesh}].material_of[{triangle}]")
            }
            Item::PointLight { index } => format!("point_lights[{index}]"),
            Item::Portal { index, .. } => format!("portals[{index}]"),
        }
    }
}

impl fmt::Display for Item {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Item::Scene => write!(f, "scene"),
            Item::Camera => write!(f, "camera"),
            Item::Resolution => write!(f, "resolution"),
            Item::Samples => write!(f, "samples"),
            Item::Background => write!(f, "background"),
            Item::Material { index, name } | Item::MaterialValue { index, name } => {
                write!(f, "material #{index} `{name}`")
            }
            Item::Shape { index, kind } => write!(f, "{kind} (shape #{index})"),
            Item::Mesh { index, name } => write!(f, "mesh #{index} `{name}`"),
            Item::MeshVertex { mesh, vertex } => write!(f, "mesh #{mesh} vertex #{vertex}"),
            Item::MeshTriangle { mesh, triangle } => {
                write!(f, "mesh #{mesh} triangle #{triangle}")
            }
            Item::MeshMaterial { mesh, triangle, .. } | Item::MeshMaterialOf { mesh, triangle } => {
                write!(f, "mesh #{mesh} triangle #{triangle} material")
            }
            Item::PointLight { index } => write!(f, "point light #{index}"),
            Item::Portal { index, name } => write!(f, "portal #{index} `{name}`"),
        }
    }
}

/// One problem in a scene description.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ValidationError {
    /// What is wrong.
    pub item: Item,
    /// What is wrong with it, in words, without the item's name.
    pub message: String,
    /// Another item involved, e.g. the first definition of a duplicate name or
    /// the portal a link points to.
    pub related: Option<Item>,
}

impl fmt::Display for ValidationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.item, self.message)?;
        if let Some(related) = &self.related {
            write!(f, " (see {related})")?;
        }
        Ok(())
    }
}

impl std::error::Error for ValidationError {}

/// Checks `desc` with the default [`Limits`]; returns the first problem.
pub fn validate(desc: &SceneDesc) -> Result<(), ValidationError> {
    validate_with(desc, &Limits::default())
}

/// Checks `desc` against `limits`; returns the first problem.
pub fn validate_with(desc: &SceneDesc, limits: &Limits) -> Result<(), ValidationError> {
    match validate_all(desc, limits).into_iter().next() {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Most problems [`validate_all`] reports.
pub const MAX_REPORTED: usize = 100;

/// Checks `desc` against `limits` and returns every problem found (at most
/// [`MAX_REPORTED`]; at most one per mesh), in the order camera, defaults,
/// background, materials, shapes, meshes, point lights, portals.
pub fn validate_all(desc: &SceneDesc, limits: &Limits) -> Vec<ValidationError> {
    let mut errors = Vec::new();
    validate_each(desc, limits, &mut |e| {
        if errors.len() < MAX_REPORTED {
            errors.push(e);
        }
    });
    errors
}

/// Checks `desc` against `limits` and hands every problem found to `found`
/// (at most one per mesh), in [`validate_all`]'s order, with no cap: for a
/// caller that keeps the one it ranks first (the parser keeps the earliest
/// line, which the first hundred in this order need not hold).
pub fn validate_each(desc: &SceneDesc, limits: &Limits, found: &mut dyn FnMut(ValidationError)) {
    let mut v = Checker { found, limits };
    v.camera(&desc.camera);
    v.defaults(desc);
    if let Err(m) = radiance_rgb(&desc.background, "background radiance") {
        v.push(Item::Background, m);
    }
    let materials = v.materials(desc);
    v.shapes(desc, &materials);
    v.meshes(desc, &materials);
    v.point_lights(desc);
    v.portals(desc);
    v.brightness(desc);
}

struct Checker<'a> {
    found: &'a mut dyn FnMut(ValidationError),
    limits: &'a Limits,
}

/// Relative tolerance below which two directions count as parallel
/// (`|a x b| <= PARALLEL_EPS * |a| |b|`, the sine of the angle between them).
pub const PARALLEL_EPS: f64 = 1e-9;

/// The smallest glossy roughness a scene may ask for.
pub const MIN_ROUGHNESS: f64 = 1e-6;

fn finite3(p: &Point) -> bool {
    p.iter().all(|x| x.is_finite())
}

fn sub(a: &Point, b: &Point) -> Point {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: &Point, b: &Point) -> Point {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn length(a: &Point) -> f64 {
    // hypot-style scaling so that huge finite vectors do not overflow to inf.
    let m = a.iter().fold(0.0_f64, |m, x| m.max(x.abs()));
    if m == 0.0 || !m.is_finite() {
        return m;
    }
    let s = [a[0] / m, a[1] / m, a[2] / m];
    m * (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt()
}

/// `true` when `a` and `b` (both non-zero) are parallel or anti-parallel.
fn parallel(a: &Point, b: &Point) -> bool {
    let (la, lb) = (length(a), length(b));
    let ua = [a[0] / la, a[1] / la, a[2] / la];
    let ub = [b[0] / lb, b[1] / lb, b[2] / lb];
    length(&cross(&ua, &ub)) <= PARALLEL_EPS
}

/// Largest coordinate, length, radius or area a scene may hold, and (its
/// inverse) the smallest non-zero length, radius or area. The build and
/// the tracer square such numbers unscaled (a sphere's radius, a quad's
/// `|e1 x e2|`, the camera's `target - eye`, a ray origin's offset from a
/// sphere's centre): within these bounds the squares stay normal `f64`s,
/// so what validates also builds and is seen.
pub const MAX_MAGNITUDE: f64 = 1e150;
/// See [`MAX_MAGNITUDE`].
pub const MIN_MAGNITUDE: f64 = 1e-150;
/// The largest focus distance: above the farthest an eye and a target
/// within [`MAX_MAGNITUDE`] can be apart, which a scene without a focus
/// distance focuses at.
pub const MAX_FOCUS_DISTANCE: f64 = 4e150;

fn finite_check(p: &Point, what: &str) -> Result<(), String> {
    if finite3(p) {
        Ok(())
    } else {
        Err(format!("{what} has a non-finite coordinate {p:?}"))
    }
}

/// A position: finite, each coordinate within [`MAX_MAGNITUDE`].
fn point_check(p: &Point, what: &str) -> Result<(), String> {
    finite_check(p, what)?;
    match p.iter().find(|x| x.abs() > MAX_MAGNITUDE) {
        Some(x) => Err(format!(
            "{what} has a coordinate {x:e}, outside -1e150..1e150"
        )),
        None => Ok(()),
    }
}

fn direction_check(d: &Point, what: &str) -> Result<(), String> {
    finite_check(d, what)?;
    let l = length(d);
    if l == 0.0 {
        return Err(format!("{what} has zero length"));
    }
    // Products of two such vectors (cross products, normalisation) must
    // neither overflow nor underflow in f64.
    if !(MIN_MAGNITUDE..=MAX_MAGNITUDE).contains(&l) {
        return Err(format!("{what} has length {l:e}, outside 1e-150..1e150"));
    }
    Ok(())
}

fn radius_check(r: f64) -> Result<(), String> {
    if !r.is_finite() {
        Err(format!("radius must be finite, found {r}"))
    } else if r <= 0.0 {
        Err(format!("radius must be > 0, found {r}"))
    } else if !(MIN_MAGNITUDE..=MAX_MAGNITUDE).contains(&r) {
        // r^2 (hits, areas) would over- or underflow: a sphere of radius
        // 1e200 is never hit.
        Err(format!("radius {r:e} is outside 1e-150..1e150"))
    } else {
        Ok(())
    }
}

fn non_negative_rgb(c: &Rgb, what: &str) -> Result<(), String> {
    if !finite3(c) {
        return Err(format!("{what} has a non-finite channel {c:?}"));
    }
    if c.iter().any(|x| *x < 0.0) {
        return Err(format!("{what} must be >= 0 per channel, found {c:?}"));
    }
    Ok(())
}

/// Largest radiance per channel of an emitter or the background: one
/// sample that sees it carries that value, and the film sums samples in
/// fixed point ([`crate::render::film::FIXED_ONE`] per unit, up to 2^31
/// per sample), so brighter ones would be clipped in every sample that sees
/// them. It bounds what is seen directly; a sample of direct light very
/// close to a small emitter or a point light can still pass 2^31: it is
/// clipped, counted and reported (`clipped` in tiles, jobs and `render`).
pub const MAX_RADIANCE: f64 = 1e9;

/// The least the brightest light source of a scene may be (its largest
/// channel), if it has one: the background or an emissive material (a
/// scene with a point light is not judged: its radiance depends on the
/// distances, which the scene's units set). The film sums samples in steps of 2^-32 of
/// radiance ([`crate::render::film::FIXED_ONE`]), each rounded to the
/// nearest, so a step must be small against the scene's light: at this
/// floor it is 2^-20 of the brightest source. Dimmer scenes rendered with
/// rounding that does not average out (one lit only by 1e-10 rendered
/// black, one by 1e-9 7 % dark).
pub const MIN_BRIGHTEST: f64 = 1.0 / 4096.0;

/// [`non_negative_rgb`] and at most [`MAX_RADIANCE`] per channel.
fn radiance_rgb(c: &Rgb, what: &str) -> Result<(), String> {
    non_negative_rgb(c, what)?;
    if c.iter().any(|x| *x > MAX_RADIANCE) {
        return Err(format!(
            "{what} {c:?} is above {MAX_RADIANCE:e} per channel, which the film cannot sum exactly (samples are clipped at 2^31): scale the lights down (radiance is linear)"
        ));
    }
    Ok(())
}

fn unit_rgb(c: &Rgb, what: &str) -> Result<(), String> {
    non_negative_rgb(c, what)?;
    if c.iter().any(|x| *x > 1.0) {
        return Err(format!(
            "{what} must be in [0, 1] per channel (energy conservation), found {c:?}"
        ));
    }
    Ok(())
}

/// Checks a material or portal name: non-empty, at most `max` bytes, no
/// whitespace, control characters or `#` (so it can be written in a scene
/// file).
pub(super) fn name_check(name: &str, max: usize) -> Result<(), String> {
    name_len_check(name, max)?;
    if name
        .chars()
        .any(|c| c.is_whitespace() || c.is_control() || c == '#')
    {
        return Err(format!(
            "name `{}` contains whitespace, a control character or `#`",
            name.escape_debug()
        ));
    }
    Ok(())
}

/// The checks every name shares: not empty, at most `max` bytes.
fn name_len_check(name: &str, max: usize) -> Result<(), String> {
    if name.is_empty() {
        return Err("name is empty".to_owned());
    }
    if name.len() > max {
        return Err(format!("name is longer than {max} bytes"));
    }
    Ok(())
}

/// Characters the scene reader refuses inside a line, as line breaks other
/// than `\n` (and `\r\n`, whose `\r` never reaches a line).
pub(crate) fn breaks_line(c: char) -> bool {
    matches!(
        c,
        '\r' | '\u{0b}' | '\u{0c}' | '\u{85}' | '\u{2028}' | '\u{2029}'
    )
}

/// Checks a mesh name, which the writer puts on an `o NAME` line: non-empty,
/// at most `max` bytes, no control characters and no other line break (a
/// newline would start a new scene line, and the reader refuses U+2028 and
/// U+2029), no `#` and no whitespace at either end (both would be lost on
/// reading). Inner spaces are allowed: `o` names run to the end of the
/// line, as in OBJ files (`o my box`).
fn mesh_name_check(name: &str, max: usize) -> Result<(), String> {
    name_len_check(name, max)?;
    if name
        .chars()
        .any(|c| c.is_control() || breaks_line(c) || c == '#')
    {
        return Err(format!(
            "name `{}` contains a control character, a line break or `#`",
            name.escape_debug()
        ));
    }
    if name.trim() != name {
        return Err(format!(
            "name `{}` starts or ends with whitespace",
            name.escape_debug()
        ));
    }
    Ok(())
}

impl Checker<'_> {
    fn push(&mut self, item: Item, message: String) {
        self.push_related(item, message, None);
    }

    fn push_related(&mut self, item: Item, message: String, related: Option<Item>) {
        (self.found)(ValidationError {
            item,
            message,
            related,
        });
    }

    fn camera(&mut self, c: &CameraDesc) {
        if let Err(m) = camera_check(c) {
            self.push(Item::Camera, m);
        }
    }

    fn defaults(&mut self, desc: &SceneDesc) {
        let d = &desc.defaults;
        let side = self.limits.max_image_side;
        for (what, v) in [("width", d.width), ("height", d.height)] {
            match v {
                Some(0) => self.push(Item::Resolution, format!("{what} must be at least 1")),
                Some(v) if v > side => self.push(
                    Item::Resolution,
                    format!("{what} {v} is above the limit of {side} pixels"),
                ),
                _ => {}
            }
        }
        // One alone would pair with the renderer's default of the other, a
        // silent change of aspect (and the `.obj` `resolution` line cannot
        // say it).
        if d.width.is_some() != d.height.is_some() {
            self.push(
                Item::Resolution,
                "width and height are given together or not at all".to_owned(),
            );
        }
        if let (Some(w), Some(h)) = (d.width, d.height) {
            let pixels = u64::from(w) * u64::from(h);
            if w <= side && h <= side && pixels > self.limits.max_pixels {
                self.push(
                    Item::Resolution,
                    format!(
                        "{w} x {h} = {pixels} pixels is above the limit of {}",
                        self.limits.max_pixels
                    ),
                );
            }
        }
        match d.samples {
            Some(0) => self.push(Item::Samples, "samples must be at least 1".to_owned()),
            Some(s) if s > self.limits.max_samples => self.push(
                Item::Samples,
                format!(
                    "{s} samples per pixel is above the limit of {}",
                    self.limits.max_samples
                ),
            ),
            _ => {}
        }
    }

    /// Checks materials; returns the map from name to index (first wins).
    fn materials<'d>(&mut self, desc: &'d SceneDesc) -> HashMap<&'d str, usize> {
        let mut names: HashMap<&str, usize> = HashMap::new();
        let max = self.limits.max_materials;
        if let Some(m) = desc.materials.get(max) {
            self.push(
                Item::Material {
                    index: max,
                    name: m.name.clone(),
                },
                format!("more than {max} materials (the limit)"),
            );
        }
        for (index, m) in desc.materials.iter().enumerate() {
            let item = || Item::Material {
                index,
                name: m.name.clone(),
            };
            if let Err(msg) = name_check(&m.name, self.limits.max_name_bytes) {
                self.push(item(), msg);
            }
            if let Some(&first) = names.get(m.name.as_str()) {
                self.push_related(
                    item(),
                    format!("duplicate material name `{}`", m.name),
                    Some(Item::Material {
                        index: first,
                        name: m.name.clone(),
                    }),
                );
            } else {
                names.insert(&m.name, index);
            }
            let r = match &m.kind {
                MaterialKind::Diffuse { albedo } => unit_rgb(albedo, "diffuse albedo"),
                MaterialKind::Mirror { tint } => unit_rgb(tint, "mirror tint"),
                MaterialKind::Glossy { tint, roughness } => {
                    unit_rgb(tint, "glossy tint").and_then(|()| {
                        // Below the minimum the lobe's exponent (2 / r^2)
                        // and its density overflow f64 on the way (at about
                        // 1e-77 and 1e-154): a mirror is that material.
                        if roughness.is_finite()
                            && (MIN_ROUGHNESS..=1.0).contains(roughness)
                        {
                            Ok(())
                        } else {
                            Err(format!(
                                "roughness must be in [{MIN_ROUGHNESS:e}, 1] (for a sharper reflection use `mirror`), found {roughness}"
                            ))
                        }
                    })
                }
                MaterialKind::Emissive { radiance } => radiance_rgb(radiance, "emitted radiance"),
            };
            if let Err(msg) = r {
                self.push(
                    Item::MaterialValue {
                        index,
                        name: m.name.clone(),
                    },
                    msg,
                );
            }
        }
        names
    }

    fn shapes(&mut self, desc: &SceneDesc, materials: &HashMap<&str, usize>) {
        if desc.shapes.len() > self.limits.max_primitives {
            self.push(
                Item::Shape {
                    index: self.limits.max_primitives,
                    kind: shape_kind(&desc.shapes[self.limits.max_primitives]),
                },
                format!(
                    "more than {} shapes (the limit)",
                    self.limits.max_primitives
                ),
            );
        }
        for (index, s) in desc.shapes.iter().enumerate() {
            let item = Item::Shape {
                index,
                kind: shape_kind(s),
            };
            let material = shape_material(s);
            if let Err(m) = shape_check(s) {
                self.push(item.clone(), m);
            } else if let Some(radiance) = emission(desc, materials, material)
                && let Some(area) = shape_area(s)
                && let Err(m) = area_power_check(&radiance, area)
            {
                self.push(item.clone(), m);
            }
            if !materials.contains_key(material) {
                self.push(item, format!("unknown material `{material}`"));
            }
        }
    }

    fn meshes(&mut self, desc: &SceneDesc, materials: &HashMap<&str, usize>) {
        let max = self.limits.max_meshes;
        if let Some(m) = desc.meshes.get(max) {
            self.push(
                Item::Mesh {
                    index: max,
                    name: m.name.clone(),
                },
                format!("more than {max} meshes (the limit)"),
            );
        }
        let mut vertices = 0usize;
        let mut triangles = 0usize;
        for (index, mesh) in desc.meshes.iter().enumerate() {
            vertices = vertices.saturating_add(mesh.positions.len());
            triangles = triangles.saturating_add(mesh.triangles.len());
            if vertices > self.limits.max_vertices {
                self.push(
                    Item::Mesh {
                        index,
                        name: mesh.name.clone(),
                    },
                    format!(
                        "the scene's meshes hold more than {} vertex positions in all (the limit): \
                         each object or group keeps its own copy of the positions its faces use",
                        self.limits.max_vertices
                    ),
                );
                return;
            }
            if triangles > self.limits.max_triangles {
                self.push(
                    Item::Mesh {
                        index,
                        name: mesh.name.clone(),
                    },
                    format!(
                        "the scene's meshes have more than {} triangles (the limit)",
                        self.limits.max_triangles
                    ),
                );
                return;
            }
            if let Err((item, m)) = mesh_check(index, mesh, desc, materials, self.limits) {
                self.push(item, m);
            }
        }
    }

    fn point_lights(&mut self, desc: &SceneDesc) {
        let max = self.limits.max_point_lights;
        if desc.point_lights.len() > max {
            self.push(
                Item::PointLight { index: max },
                format!("more than {max} point lights (the limit)"),
            );
        }
        for (index, l) in desc.point_lights.iter().enumerate() {
            let r = point_check(&l.position, "position")
                .and_then(|()| non_negative_rgb(&l.intensity, "intensity"))
                .and_then(|()| point_power_check(&l.intensity));
            if let Err(m) = r {
                self.push(Item::PointLight { index }, m);
            }
        }
    }

    /// A scene whose brightest source is below [`MIN_BRIGHTEST`] (a black
    /// one, with none at all, renders exactly).
    fn brightness(&mut self, desc: &SceneDesc) {
        let top = |c: &Rgb| c.iter().fold(0.0_f64, |m, &x| m.max(x));
        let mut brightest = (top(&desc.background), Item::Background);
        let mut see = |v: f64, item: Item| {
            if v > brightest.0 {
                brightest = (v, item);
            }
        };
        // Only what some shape or mesh uses glows: an unused bright
        // material let a too-dim scene pass.
        let used: std::collections::HashSet<&str> = desc
            .shapes
            .iter()
            .map(shape_material)
            .chain(
                desc.meshes
                    .iter()
                    .flat_map(|m| m.materials.iter().map(String::as_str)),
            )
            .collect();
        for (index, m) in desc.materials.iter().enumerate() {
            if let MaterialKind::Emissive { radiance } = &m.kind
                && used.contains(m.name.as_str())
            {
                let item = Item::MaterialValue {
                    index,
                    name: m.name.clone(),
                };
                see(top(radiance), item);
            }
        }
        // A point light's radiance is its intensity over the square of a
        // distance, which a scene's units set: no floor can judge it.
        let point_lit = desc.point_lights.iter().any(|l| top(&l.intensity) > 0.0);
        let (v, item) = brightest;
        if !point_lit && v > 0.0 && v < MIN_BRIGHTEST {
            let what = match &item {
                Item::MaterialValue { name, .. } => format!("emissive material `{name}`"),
                _ => "the background".to_owned(),
            };
            self.push(
                item,
                format!(
                    "{what} is the scene's brightest light at {v:e}, below {MIN_BRIGHTEST:e}: the film \
                     sums samples in steps of 2^-32 (2.3e-10) of radiance, too coarse for a scene \
                     this dim (one lit by 1e-10 renders black): scale the lights and background up \
                     (radiance is linear)"
                ),
            );
        }
    }

    fn portals(&mut self, desc: &SceneDesc) {
        let max = self.limits.max_portals;
        if let Some(p) = desc.portals.get(max) {
            self.push(
                Item::Portal {
                    index: max,
                    name: p.name.clone(),
                },
                format!("more than {max} portals (the limit)"),
            );
        }
        let mut names: HashMap<&str, usize> = HashMap::new();
        for (index, p) in desc.portals.iter().enumerate() {
            let item = || Item::Portal {
                index,
                name: p.name.clone(),
            };
            if let Err(m) = name_check(&p.name, self.limits.max_name_bytes) {
                self.push(item(), m);
            }
            if let Some(&first) = names.get(p.name.as_str()) {
                self.push_related(
                    item(),
                    format!("duplicate portal name `{}`", p.name),
                    Some(Item::Portal {
                        index: first,
                        name: p.name.clone(),
                    }),
                );
            } else {
                names.insert(&p.name, index);
            }
            if let Err(m) = portal_check(p) {
                self.push(item(), m);
            }
        }
        for (index, p) in desc.portals.iter().enumerate() {
            let item = || Item::Portal {
                index,
                name: p.name.clone(),
            };
            if p.link == p.name {
                self.push(item(), format!("linked to itself (`{}`)", p.name));
                continue;
            }
            let Some(&other) = names.get(p.link.as_str()) else {
                self.push(item(), format!("linked to missing portal `{}`", p.link));
                continue;
            };
            let q = &desc.portals[other];
            // When `q`'s own link is broken, that is the error to report.
            let q_link_ok = q.link != q.name && names.contains_key(q.link.as_str());
            if q_link_ok && q.link != p.name {
                self.push_related(
                    item(),
                    format!(
                        "linked to portal `{}`, which links to `{}` instead; links must be mutual",
                        q.name, q.link
                    ),
                    Some(Item::Portal {
                        index: other,
                        name: q.name.clone(),
                    }),
                );
            }
        }
    }
}

/// Checks a camera: finite numbers, `eye != target`, a non-zero up vector not
/// parallel to the view direction, `vfov_deg` in (0, 180), `aperture >= 0`,
/// and a focus distance `> 0` when given.
fn camera_check(c: &CameraDesc) -> Result<(), String> {
    point_check(&c.eye, "eye")?;
    point_check(&c.target, "target")?;
    direction_check(&c.up, "up vector")?;
    let view = sub(&c.target, &c.eye);
    let scale = length(&c.eye).max(length(&c.target));
    let dist = length(&view);
    if dist == 0.0 {
        return Err("eye and target are the same point".to_owned());
    }
    // Closer than that, rounding (an ulp of `scale`, 2^-52 of it) turns
    // the view direction by more than about 2^-12 rad.
    if dist <= 1e-12 * scale {
        return Err(format!(
            "eye and target are {dist:e} apart, too close for coordinates of {scale:e}: \
             they must be more than 1e-12 of that apart"
        ));
    }
    // The build normalises `target - eye` through its squared length.
    if dist < MIN_MAGNITUDE {
        return Err(format!(
            "eye and target are {dist:e} apart, less than 1e-150"
        ));
    }
    if parallel(&view, &c.up) {
        return Err("up vector is parallel to the view direction (target - eye)".to_owned());
    }
    if !(c.vfov_deg.is_finite() && c.vfov_deg > 0.0 && c.vfov_deg < 180.0) {
        return Err(format!(
            "vertical field of view must be in (0, 180) degrees, found {}",
            c.vfov_deg
        ));
    }
    if !(c.aperture.is_finite() && c.aperture >= 0.0) {
        return Err(format!(
            "aperture must be finite and >= 0, found {}",
            c.aperture
        ));
    }
    if c.aperture > MAX_MAGNITUDE {
        return Err(format!("aperture {:e} is above 1e150", c.aperture));
    }
    if let Some(f) = c.focus_distance
        && !(f.is_finite() && f > 0.0)
    {
        return Err(format!("focus distance must be finite and > 0, found {f}"));
    }
    // As far as the eye and target can be apart (2 sqrt(3) 1e150): a scene
    // without a focus distance focuses at the target, and `convert` writes
    // that distance out.
    if let Some(f) = c.focus_distance
        && f > MAX_FOCUS_DISTANCE
    {
        return Err(format!("focus distance {f:e} is above 4e150"));
    }
    // The frame as the build computes it, for what passes the checks above
    // and still cannot make one (a field of view of 5e-324 degrees, whose
    // tangent underflows to 0): refused here, with its line, not by the
    // build without one.
    let v = |p: [f64; 3]| DVec3::from_array(p);
    let frame = crate::render::camera::Camera::new(
        v(c.eye),
        v(c.target),
        v(c.up),
        c.vfov_deg,
        c.aperture,
        c.focus_distance,
    );
    match frame {
        Some(_) => Ok(()),
        None => Err(format!(
            "no camera frame can be made of it (field of view {} degrees, up vector {:?}): \
             too small to compute with",
            c.vfov_deg, c.up
        )),
    }
}

/// `sphere`, `plane`, `quad` or `disc`: the OBJ keyword of a shape.
fn shape_kind(s: &ShapeDesc) -> &'static str {
    match s {
        ShapeDesc::Sphere { .. } => "sphere",
        ShapeDesc::Plane { .. } => "plane",
        ShapeDesc::Quad { .. } => "quad",
        ShapeDesc::Disc { .. } => "disc",
    }
}

fn shape_material(s: &ShapeDesc) -> &str {
    match s {
        ShapeDesc::Sphere { material, .. }
        | ShapeDesc::Plane { material, .. }
        | ShapeDesc::Quad { material, .. }
        | ShapeDesc::Disc { material, .. } => material,
    }
}

/// Checks a shape's geometry (not its material name).
fn shape_check(s: &ShapeDesc) -> Result<(), String> {
    match s {
        ShapeDesc::Sphere { center, radius, .. } => {
            point_check(center, "centre")?;
            radius_check(*radius)
        }
        ShapeDesc::Plane { point, normal, .. } => {
            point_check(point, "point")?;
            direction_check(normal, "normal")
        }
        ShapeDesc::Quad {
            origin,
            edge1,
            edge2,
            ..
        } => {
            point_check(origin, "origin")?;
            direction_check(edge1, "edge1")?;
            direction_check(edge2, "edge2")?;
            if parallel(edge1, edge2) {
                return Err("edge1 and edge2 are parallel (the quad has no area)".to_owned());
            }
            // The build squares it (`|e1 x e2|^2`): edges of 1e100 gave an
            // infinite size there.
            let area = length(&cross(edge1, edge2));
            if !(MIN_MAGNITUDE..=MAX_MAGNITUDE).contains(&area) {
                return Err(format!(
                    "area |edge1 x edge2| = {area:e} is outside 1e-150..1e150"
                ));
            }
            Ok(())
        }
        ShapeDesc::Disc {
            center,
            normal,
            radius,
            ..
        } => {
            point_check(center, "centre")?;
            direction_check(normal, "normal")?;
            radius_check(*radius)
        }
    }
}

/// Checks a portal's numbers (not its name or link).
fn portal_check(p: &PortalDesc) -> Result<(), String> {
    point_check(&p.center, "centre")?;
    for (what, a) in [("theta", p.theta), ("phi", p.phi), ("rho", p.rho)] {
        if !a.is_finite() {
            return Err(format!("{what} must be finite, found {a}"));
        }
    }
    radius_check(p.radius)?;
    // A ray leaving a portal starts a little off the disc
    // (`geometry::ray::offset_origin`), and what lies nearer than that is
    // skipped: a portal not far larger than that offset shows nothing
    // behind it (a radius of 1e-12 at the origin, or 1e-3 at 1e8, rendered
    // empty).
    let offset = exit_offset(&p.center, p.radius);
    if p.radius < PORTAL_OFFSETS * offset {
        return Err(format!(
            "radius {:e} is too small for a portal here: rays leave it {offset:.1e} off the disc, \
             so it needs a radius of at least {:.1e}; scale the scene up, or move it nearer the origin",
            p.radius,
            PORTAL_OFFSETS * offset
        ));
    }
    Ok(())
}

/// How many exit offsets a portal's radius must span at least.
const PORTAL_OFFSETS: f64 = 64.0;

/// The largest distance [`crate::geometry::ray::offset_origin`] moves a
/// point of a disc of radius `r` about `c` (what it moves a coordinate of
/// the largest magnitude the disc reaches, or near zero its fixed step).
fn exit_offset(c: &[f64; 3], r: f64) -> f64 {
    c.iter()
        .map(|&x| crate::geometry::ray::offset_of(x.abs() + r))
        .fold(0.0, f64::max)
}

fn mesh_check(
    index: usize,
    mesh: &MeshDesc,
    desc: &SceneDesc,
    materials: &HashMap<&str, usize>,
    limits: &Limits,
) -> Result<(), (Item, String)> {
    let whole = || Item::Mesh {
        index,
        name: mesh.name.clone(),
    };
    if let Err(m) = mesh_name_check(&mesh.name, limits.max_name_bytes) {
        return Err((whole(), m));
    }
    if mesh.material_of.len() != mesh.triangles.len() {
        return Err((
            whole(),
            format!(
                "{} material indices for {} triangles (need one per triangle)",
                mesh.material_of.len(),
                mesh.triangles.len()
            ),
        ));
    }
    let used = mesh.materials.len();
    if let Some((triangle, i)) = mesh
        .material_of
        .iter()
        .enumerate()
        .find(|(_, i)| usize::try_from(**i).map_or(true, |i| i >= used))
    {
        return Err((
            Item::MeshMaterialOf {
                mesh: index,
                triangle,
            },
            format!("material index {i} is out of range ({used} material names)"),
        ));
    }
    for (vertex, p) in mesh.positions.iter().enumerate() {
        if let Err(m) = point_check(p, "position") {
            return Err((
                Item::MeshVertex {
                    mesh: index,
                    vertex,
                },
                m,
            ));
        }
    }
    let n = mesh.positions.len();
    for (triangle, t) in mesh.triangles.iter().enumerate() {
        if let Some(i) = t
            .iter()
            .find(|i| usize::try_from(**i).map_or(true, |i| i >= n))
        {
            return Err((
                Item::MeshTriangle {
                    mesh: index,
                    triangle,
                },
                format!("vertex index {i} is out of range ({n} positions)"),
            ));
        }
        // Zero area: dropped by the build, as meshes often hold such
        // triangles. Any other size must be one the tracer can square and
        // cube (its normal's length, Möller-Trumbore's `e2 . (s x e1)`): a
        // triangle of edges 1e77 was silently dropped, an emitter with it.
        let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
        let size = length(&cross(&sub(&b, &a), &sub(&c, &a)));
        if size > 0.0 && !(MIN_MAGNITUDE..=MAX_MAGNITUDE).contains(&size) {
            return Err((
                Item::MeshTriangle {
                    mesh: index,
                    triangle,
                },
                format!("the triangle's |e1 x e2| = {size:e} is outside 1e-150..1e150"),
            ));
        }
    }
    for (material, m) in mesh.materials.iter().enumerate() {
        if !materials.contains_key(m.as_str()) {
            let first = mesh
                .material_of
                .iter()
                .position(|&i| i as usize == material)
                .unwrap_or(0);
            return Err((
                Item::MeshMaterial {
                    mesh: index,
                    material,
                    triangle: first,
                },
                format!("unknown material `{m}` (first used by triangle {first})"),
            ));
        }
    }
    let emissions: Vec<Option<Rgb>> = mesh
        .materials
        .iter()
        .map(|m| emission(desc, materials, m))
        .collect();
    for (triangle, (t, &m)) in mesh.triangles.iter().zip(&mesh.material_of).enumerate() {
        let Some(radiance) = emissions.get(m as usize).copied().flatten() else {
            continue;
        };
        let get = |i: u32| {
            mesh.positions
                .get(i as usize)
                .map(|p| DVec3::from_array(*p))
        };
        let (Some(a), Some(b), Some(c)) = (get(t[0]), get(t[1]), get(t[2])) else {
            continue;
        };
        // The build drops a degenerate triangle: it is no light.
        if let Some(tri) = Triangle::new(a, b, c) {
            area_power_check(&radiance, tri.area()).map_err(|msg| {
                (
                    Item::MeshTriangle {
                        mesh: index,
                        triangle,
                    },
                    msg,
                )
            })?;
        }
    }
    Ok(())
}

/// The radiance of material `name` when it is an emitter with finite
/// channels (a non-finite one is reported on the material already).
fn emission(desc: &SceneDesc, materials: &HashMap<&str, usize>, name: &str) -> Option<Rgb> {
    match desc.materials.get(*materials.get(name)?)?.kind {
        MaterialKind::Emissive { radiance } if finite3(&radiance) => Some(radiance),
        _ => None,
    }
}

/// The area the build gives a finite shape, from the same code (planes:
/// none, they are never lights).
fn shape_area(s: &ShapeDesc) -> Option<f64> {
    let v = DVec3::from_array;
    match s {
        ShapeDesc::Sphere { center, radius, .. } => Some(
            Sphere {
                center: v(*center),
                radius: *radius,
            }
            .area(),
        ),
        ShapeDesc::Quad {
            origin,
            edge1,
            edge2,
            ..
        } => Some(Quad::new(v(*origin), v(*edge1), v(*edge2)).area()),
        ShapeDesc::Disc {
            center,
            normal,
            radius,
            ..
        } => Some(Disc::new(v(*center), v(*normal).try_normalize()?, *radius).area()),
        ShapeDesc::Plane { .. } => None,
    }
}

/// The light table weighs each light by [`Light::power`]; an infinite one
/// would leave no share for any other light. Each channel's power is
/// checked too: the luminance weighs each channel under 1 (blue 0.07), so
/// a channel could overflow where the weight did not, and its light
/// samples with it.
fn area_power_check(radiance: &Rgb, area: f64) -> Result<(), String> {
    let light = Light::Area {
        surface: 0,
        radiance: DVec3::from_array(*radiance),
        area,
    };
    let per_channel = radiance
        .iter()
        .all(|c| (c * area * std::f64::consts::PI).is_finite());
    if per_channel && light.power().is_finite() {
        Ok(())
    } else {
        Err(format!(
            "emitted power (radiance {radiance:?} over an area of {area:e}, times pi) is not finite: lower the radiance or the size"
        ))
    }
}

/// [`area_power_check`] for a point light.
fn point_power_check(intensity: &Rgb) -> Result<(), String> {
    let light = Light::Point {
        position: DVec3::ZERO,
        intensity: DVec3::from_array(*intensity),
    };
    let per_channel = intensity
        .iter()
        .all(|c| (c * 4.0 * std::f64::consts::PI).is_finite());
    if per_channel && light.power().is_finite() {
        Ok(())
    } else {
        Err(format!(
            "emitted power (intensity {intensity:?} times 4 pi) is not finite: lower the intensity"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::model::{MaterialDesc, PointLightDesc, SceneDefaults};

    fn scene() -> SceneDesc {
        SceneDesc {
            camera: CameraDesc {
                eye: [0.0, 1.0, 5.0],
                target: [0.0, 1.0, 0.0],
                up: [0.0, 1.0, 0.0],
                vfov_deg: 40.0,
                aperture: 0.0,
                focus_distance: None,
            },
            defaults: SceneDefaults::default(),
            background: [0.3, 0.45, 0.8],
            materials: vec![MaterialDesc {
                name: "white".into(),
                kind: MaterialKind::Diffuse {
                    albedo: [0.8, 0.8, 0.8],
                },
            }],
            shapes: vec![ShapeDesc::Sphere {
                center: [0.0; 3],
                radius: 1.0,
                material: "white".into(),
            }],
            meshes: vec![],
            point_lights: vec![],
            portals: vec![],
        }
    }

    fn portal(name: &str, link: &str) -> PortalDesc {
        PortalDesc {
            name: name.into(),
            center: [0.0; 3],
            theta: 0.0,
            phi: 0.0,
            rho: 0.0,
            radius: 1.0,
            link: link.into(),
        }
    }

    #[test]
    fn valid_scene_passes() {
        assert_eq!(validate(&scene()), Ok(()));
    }

    #[test]
    fn one_way_link_is_rejected_on_the_odd_portal() {
        let mut s = scene();
        s.portals = vec![portal("a", "b"), portal("b", "c"), portal("c", "b")];
        let errs = validate_all(&s, &Limits::default());
        assert_eq!(errs.len(), 1, "{errs:?}");
        assert_eq!(
            errs[0].item,
            Item::Portal {
                index: 0,
                name: "a".into()
            }
        );
        assert!(errs[0].message.contains("mutual"));
    }

    #[test]
    fn up_parallel_and_fov() {
        let mut s = scene();
        s.camera.up = [0.0, 0.0, -3.0];
        assert!(validate(&s).is_err_and(|e| e.message.contains("parallel")));
        let mut s = scene();
        s.camera.vfov_deg = 180.0;
        assert!(validate(&s).is_err_and(|e| e.item == Item::Camera));
    }

    #[test]
    fn huge_vectors_are_refused_before_they_overflow() {
        // The quad's area (1e600) is not representable: refused here, with
        // the item named, rather than failing later in the build.
        let mut s = scene();
        s.shapes = vec![ShapeDesc::Quad {
            origin: [0.0; 3],
            edge1: [1e300, 0.0, 0.0],
            edge2: [0.0, 1e300, 0.0],
            material: "white".into(),
        }];
        let e = validate(&s).expect_err("edge of length 1e300");
        assert!(
            e.message.contains("edge1 has length 1e300"),
            "{}",
            e.message
        );
    }

    /// A scene whose brightest source is below the film's floor is refused,
    /// naming that source (with its line, in a scene file); a dim emitter
    /// beside a bright light, and a black scene, are not.
    #[test]
    fn scenes_too_dim_for_the_film_are_refused_at_their_brightest_light() {
        let text = |bg: f64, lamp: f64, point: f64| {
            format!(
                "camera 0 1 5  0 1 0  0 1 0  40\nbackground {bg} {bg} {bg}\n\
                 material w diffuse 0.8 0.8 0.8\nmaterial lamp emissive {lamp} 0 0\n\
                 sphere 0 1 0 1 lamp\npointlight 0 4 0  {point} {point} {point}\n"
            )
        };
        let err = |t: String| {
            crate::scene::parse::parse_str(&t, None)
                .err()
                .map(|e| e.to_string())
        };
        let e = err(text(1e-9, 1e-6, 0.0)).unwrap_or_default();
        assert!(
            e.starts_with("line 4: ") && e.contains("brightest light at 1e-6"),
            "{e}"
        );
        let e = err(text(1e-9, 1e-10, 0.0)).unwrap_or_default();
        assert!(
            e.starts_with("line 2: ") && e.contains("brightest light at 1e-9"),
            "{e}"
        );
        // Any point light: its radiance is its intensity over a squared
        // distance in the scene's units (1e-4 lights a floor 0.01 away at 1).
        assert_eq!(err(text(1e-9, 1e-10, 1e-4)), None, "a point light");
        let e = err(text(1e-4, 0.0, 0.0)).unwrap_or_default();
        assert!(e.starts_with("line 2: ") && e.contains("below"), "{e}");
        assert_eq!(err(text(MIN_BRIGHTEST, 1e-9, 0.0)), None, "at the floor");
        assert_eq!(
            err(text(0.0, 1e-9, 1.0)),
            None,
            "a dim emitter beside a bright light"
        );
        assert_eq!(err(text(0.0, 0.0, 0.0)), None, "a black scene");
        // A bright material nothing uses lights nothing; an emissive plane,
        // seen, does reach the film.
        let unused = format!("{}material spare emissive 1 1 1\n", text(1e-5, 0.0, 0.0));
        let e = err(unused.clone()).unwrap_or_default();
        assert!(e.starts_with("line 2: ") && e.contains("below"), "{e}");
        let glow = format!("{unused}plane 0 -1 0  0 1 0  spare\n");
        assert_eq!(err(glow), None, "an emissive plane");
    }

    #[test]
    fn emitters_of_infinite_power_are_refused() {
        // 4 pi x 2e307 overflows: the light table would give every light 0.
        let mut s = scene();
        s.point_lights = vec![PointLightDesc {
            position: [0.0; 3],
            intensity: [1e308, 0.0, 0.0],
        }];
        let e = validate(&s).expect_err("point light of infinite power");
        assert_eq!(e.item, Item::PointLight { index: 0 });
        assert!(e.message.contains("power"), "{}", e.message);
        s.point_lights[0].intensity = [1e300, 0.0, 0.0];
        assert_eq!(validate(&s), Ok(()));
        // Blue weighs 0.07 in the luminance: finite there, not in blue.
        s.point_lights[0].intensity = [0.0, 0.0, 1.5e308];
        let e = validate(&s).expect_err("a channel of infinite power");
        assert_eq!(e.item, Item::PointLight { index: 0 });
        assert!(e.message.contains("power"), "{}", e.message);

        let mut s = scene();
        s.materials.push(MaterialDesc {
            name: "lamp".into(),
            kind: MaterialKind::Emissive {
                radiance: [MAX_RADIANCE; 3],
            },
        });
        s.shapes.push(ShapeDesc::Sphere {
            center: [0.0; 3],
            radius: 1e150,
            material: "lamp".into(),
        });
        let e = validate(&s).expect_err("sphere light of infinite power");
        assert_eq!(
            e.item,
            Item::Shape {
                index: 1,
                kind: "sphere"
            }
        );
        // Blue alone: 1e9 x 4 pi (1e149)^2 x pi = 3.9e308, past the
        // largest float; 2.9e307 in the luminance, where blue weighs 0.07.
        s.materials[1].kind = MaterialKind::Emissive {
            radiance: [0.0, 0.0, MAX_RADIANCE],
        };
        s.shapes[1] = ShapeDesc::Sphere {
            center: [0.0; 3],
            radius: 1e149,
            material: "lamp".into(),
        };
        let e = validate(&s).expect_err("a channel of infinite power");
        assert_eq!(
            e.item,
            Item::Shape {
                index: 1,
                kind: "sphere"
            }
        );
        assert!(e.message.contains("power"), "{}", e.message);
        s.materials[1].kind = MaterialKind::Emissive {
            radiance: [MAX_RADIANCE; 3],
        };
        s.shapes.pop();
        s.meshes = vec![MeshDesc {
            name: "m".into(),
            positions: vec![[0.0; 3], [1e75, 0.0, 0.0], [0.0, 1e75, 0.0]],
            triangles: vec![[0, 1, 2], [0, 2, 1]],
            materials: vec!["white".into(), "lamp".into()],
            material_of: vec![0, 1],
        }];
        // At most 1e9 of radiance, a triangle of the largest size allowed
        // (|e1 x e2| = 1e150; the tracer cubes its edges) has finite power.
        assert_eq!(validate(&s), Ok(()));
        // Radiance past what the film sums exactly is refused on its own.
        s.materials[1].kind = MaterialKind::Emissive {
            radiance: [0.0, 2.0 * MAX_RADIANCE, 0.0],
        };
        let e = validate(&s).expect_err("radiance above the film's range");
        assert!(e.message.contains("above 1e9"), "{}", e.message);
    }

    #[test]
    fn mesh_names_are_checked() {
        let mut s = scene();
        let mesh = |name: &str| MeshDesc {
            name: name.into(),
            positions: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            triangles: vec![[0, 1, 2]],
            materials: vec!["white".into()],
            material_of: vec![0],
        };
        // A newline would make the written `o NAME` line two scene lines.
        for bad in ["m\nsphere 0 1 3 0.5 white", "", "a#b", " m", "m\r", "m\t"] {
            s.meshes = vec![mesh(bad)];
            let e = validate(&s).expect_err(bad);
            assert_eq!(
                e.item,
                Item::Mesh {
                    index: 0,
                    name: bad.into()
                },
                "{bad:?}"
            );
        }
        s.meshes = vec![mesh("my box.001")];
        assert_eq!(validate(&s), Ok(()));
    }

    #[test]
    fn sizes_the_build_would_square_out_of_range_are_refused() {
        let quad = |edge1, edge2| ShapeDesc::Quad {
            origin: [0.0; 3],
            edge1,
            edge2,
            material: "white".into(),
        };
        let sphere = |center, radius| ShapeDesc::Sphere {
            center,
            radius,
            material: "white".into(),
        };
        let shape_item = |kind| Item::Shape { index: 0, kind };
        // Each edge passes on its own; |e1 x e2|^2 = 1e400 does not.
        for bad in [
            quad([1e100, 0.0, 0.0], [0.0, 0.0, 1e100]),
            quad([1e-100, 0.0, 0.0], [0.0, 0.0, 1e-100]),
            sphere([0.0; 3], 1e155),
            sphere([0.0; 3], 1e-155),
            sphere([1e200, 0.0, 0.0], 1.0),
        ] {
            let mut s = scene();
            s.shapes = vec![bad.clone()];
            let e = validate(&s).map_err(|e| e.item);
            assert_eq!(e, Err(shape_item(shape_kind(&bad))), "{bad:?}");
        }
        let mut s = scene();
        s.shapes = vec![
            quad([1e70, 0.0, 0.0], [0.0, 0.0, 1e70]),
            sphere([1e150, 0.0, 0.0], 1e150),
        ];
        assert_eq!(validate(&s), Ok(()));

        for (eye, target) in [
            ([0.0, 0.0, 1e200], [0.0; 3]),
            ([0.0, 0.0, 1e-200], [0.0; 3]),
        ] {
            let mut s = scene();
            s.camera.eye = eye;
            s.camera.target = target;
            assert_eq!(validate(&s).map_err(|e| e.item), Err(Item::Camera));
        }
        let mut s = scene();
        s.meshes = vec![MeshDesc {
            name: "m".into(),
            positions: vec![[0.0; 3], [1e151, 0.0, 0.0], [0.0, 1.0, 0.0]],
            triangles: vec![[0, 1, 2]],
            materials: vec!["white".into()],
            material_of: vec![0],
        }];
        assert_eq!(
            validate(&s).map_err(|e| e.item),
            Err(Item::MeshVertex { mesh: 0, vertex: 1 })
        );
    }

    #[test]
    fn mesh_errors_name_the_triangle() {
        let mut s = scene();
        s.meshes = vec![MeshDesc {
            name: "m".into(),
            positions: vec![[0.0; 3]; 3],
            triangles: vec![[0, 1, 2], [0, 1, 3]],
            materials: vec!["white".into()],
            material_of: vec![0, 0],
        }];
        let e = validate(&s).err();
        assert_eq!(
            e.map(|e| e.item),
            Some(Item::MeshTriangle {
                mesh: 0,
                triangle: 1
            })
        );
    }
}
