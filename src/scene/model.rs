//! The scene description: what a scene file says, before anything is built.
//!
//! This is the form that travels: the `.obj`-extended parser produces it, JSON
//! (serde) reads and writes it, and the HTTP API carries it. It holds plain
//! numbers only; [`crate::scene::build`] turns it into a traceable scene.
//!
//! Units and spaces: all positions are world space, lengths in scene units,
//! angles of portals in radians (as in the paper), the camera's field of view
//! in degrees. Colours are linear RGB.

use serde::{Deserialize, Serialize};

use super::bounded;

/// Linear RGB triple as written in scene files.
pub type Rgb = [f64; 3];
/// A point or direction in world space.
pub type Point = [f64; 3];

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, expecting = "a scene object")]
pub struct SceneDesc {
    pub camera: CameraDesc,
    /// Defaults the scene proposes; render options override them.
    #[serde(default)]
    pub defaults: SceneDefaults,
    /// Radiance of every ray that escapes the scene.
    #[serde(default)]
    pub background: Rgb,
    #[serde(default, deserialize_with = "bounded::materials")]
    pub materials: Vec<MaterialDesc>,
    #[serde(default, deserialize_with = "bounded::shapes")]
    pub shapes: Vec<ShapeDesc>,
    #[serde(default, deserialize_with = "bounded::meshes")]
    pub meshes: Vec<MeshDesc>,
    #[serde(default, deserialize_with = "bounded::point_lights")]
    pub point_lights: Vec<PointLightDesc>,
    #[serde(default, deserialize_with = "bounded::portals")]
    pub portals: Vec<PortalDesc>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, expecting = "a camera object")]
pub struct CameraDesc {
    pub eye: Point,
    pub target: Point,
    pub up: Point,
    /// Vertical field of view in degrees, in (0, 180).
    pub vfov_deg: f64,
    /// Lens diameter in scene units; 0 is a pinhole.
    #[serde(default)]
    pub aperture: f64,
    /// Distance from the eye to the plane in focus; used when `aperture > 0`.
    #[serde(default)]
    pub focus_distance: Option<f64>,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, expecting = "a defaults object")]
pub struct SceneDefaults {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub height: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<u32>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, expecting = "a material object")]
pub struct MaterialDesc {
    pub name: String,
    pub kind: MaterialKind,
}

/// Written tagged by `type`; read as one flat object, then by its type
/// (see the end of this file).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase", try_from = "RawKind")]
pub enum MaterialKind {
    /// Lambertian reflection with this albedo (each channel in [0, 1]).
    Diffuse { albedo: Rgb },
    /// Perfect specular reflection, tinted.
    Mirror { tint: Rgb },
    /// Glossy reflection around the mirror direction; roughness in (0, 1].
    Glossy { tint: Rgb, roughness: f64 },
    /// Emits this radiance from its front side; reflects nothing.
    Emissive { radiance: Rgb },
}

/// An analytic shape. `material` names a [`MaterialDesc`]. Written tagged
/// by `type`; read as one flat object, then by its type (see the end of
/// this file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "lowercase", try_from = "RawShape")]
pub enum ShapeDesc {
    Sphere {
        center: Point,
        radius: f64,
        material: String,
    },
    /// Infinite plane through `point`; front side is `normal`.
    Plane {
        point: Point,
        normal: Point,
        material: String,
    },
    /// Parallelogram `origin + a*edge1 + b*edge2`, `a, b` in [0, 1];
    /// front side is `edge1 x edge2`.
    Quad {
        origin: Point,
        edge1: Point,
        edge2: Point,
        material: String,
    },
    /// Disc; front side is `normal`.
    Disc {
        center: Point,
        normal: Point,
        radius: f64,
        material: String,
    },
}

/// A triangle mesh, already resolved from OBJ (`v`/`f`, or an external file).
///
/// Its triangles name their materials through a palette, each name once:
/// a name per triangle made a 4 MB scene of one 256-byte name and two
/// million triangles 534 MB of JSON, held with its job and sent to every
/// worker. The JSON form of earlier versions, `materials` with one name per
/// triangle and no `material_of`, still reads (stored jobs, saved files).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "MeshWire")]
pub struct MeshDesc {
    pub name: String,
    pub positions: Vec<Point>,
    /// Vertex indices, three per triangle, into `positions`.
    pub triangles: Vec<[u32; 3]>,
    /// The names of the materials its triangles use.
    pub materials: Vec<String>,
    /// Each triangle's material, an index into `materials` (one per
    /// triangle; validation checks both).
    pub material_of: Vec<u32>,
}

/// [`MeshDesc`] as JSON has it, in either form.
#[derive(Deserialize)]
#[serde(deny_unknown_fields, expecting = "a mesh object")]
struct MeshWire {
    name: String,
    #[serde(deserialize_with = "bounded::vertices")]
    positions: Vec<Point>,
    #[serde(deserialize_with = "bounded::triangles")]
    triangles: Vec<[u32; 3]>,
    #[serde(deserialize_with = "bounded::triangle_materials")]
    materials: Vec<String>,
    #[serde(default, deserialize_with = "bounded::material_of")]
    material_of: Option<Vec<u32>>,
}

impl From<MeshWire> for MeshDesc {
    fn from(w: MeshWire) -> MeshDesc {
        let (materials, material_of) = match w.material_of {
            Some(of) => MeshDesc::normalized(w.materials, of),
            // One name per triangle: each its own entry, folded.
            None => {
                let of = (0..w.materials.len())
                    .map(|i| u32::try_from(i).unwrap_or(u32::MAX))
                    .collect();
                MeshDesc::normalized(w.materials, of)
            }
        };
        MeshDesc {
            name: w.name,
            positions: w.positions,
            triangles: w.triangles,
            materials,
            material_of,
        }
    }
}

impl MeshDesc {
    /// `names` and `of` with each name once, in order of first use by the
    /// triangles, none unused. So one mesh has one JSON form, and one hash
    /// (a palette listed in another order was another scene to every cache
    /// and bound), and a name no triangle uses cannot pass as a light the
    /// scene has. An index past `names` is left for validation to refuse.
    fn normalized(names: Vec<String>, of: Vec<u32>) -> (Vec<String>, Vec<u32>) {
        if of.iter().any(|&i| i as usize >= names.len()) {
            return (names, of);
        }
        let mut remap: Vec<Option<u32>> = vec![None; names.len()];
        let mut by_name: std::collections::HashMap<&str, u32> = std::collections::HashMap::new();
        let mut kept: Vec<String> = Vec::new();
        let mut new_of = Vec::with_capacity(of.len());
        for &i in &of {
            let i = i as usize;
            let index = match remap[i] {
                Some(index) => index,
                None => {
                    let name = names[i].as_str();
                    let index = *by_name.entry(name).or_insert_with(|| {
                        kept.push(name.to_owned());
                        // At most one name per triangle.
                        u32::try_from(kept.len() - 1).unwrap_or(u32::MAX)
                    });
                    remap[i] = Some(index);
                    index
                }
            };
            new_of.push(index);
        }
        (kept, new_of)
    }

    /// The material name of triangle `k`, if `k` and its index are in range.
    pub fn material_name(&self, k: usize) -> Option<&str> {
        let i = *self.material_of.get(k)?;
        self.materials.get(i as usize).map(String::as_str)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, expecting = "a point light object")]
pub struct PointLightDesc {
    pub position: Point,
    /// Radiant intensity per channel (W/sr).
    pub intensity: Rgb,
}

/// A portal disc, exactly the paper's six parameters (DESIGN.md section 1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, expecting = "a portal object")]
pub struct PortalDesc {
    pub name: String,
    pub center: Point,
    /// Rotation in the x-y plane, radians.
    pub theta: f64,
    /// Rotation in the x-z plane, radians (applied before `theta`).
    pub phi: f64,
    /// Turn of the baseline about the normal, radians.
    pub rho: f64,
    pub radius: f64,
    /// Name of the linked portal (not itself).
    pub link: String,
}

// Shapes and material kinds are read as one flat object each, then sorted
// by `type`: serde reads an internally tagged enum by buffering the whole
// object first (17 times the text of a field of junk, 1.3 GB for 80 MB,
// before the unknown field was refused). Flat, an unknown field fails
// where it is read; a field of another type is refused by name.

#[derive(Deserialize)]
#[serde(rename_all = "lowercase")]
enum ShapeType {
    Sphere,
    Plane,
    Quad,
    Disc,
}

/// Every field a shape of any type may have.
#[derive(Deserialize)]
#[serde(deny_unknown_fields, expecting = "a shape object with a `type`")]
struct RawShape {
    #[serde(rename = "type")]
    kind: ShapeType,
    #[serde(default, deserialize_with = "present")]
    center: Option<Point>,
    #[serde(default, deserialize_with = "present")]
    radius: Option<f64>,
    #[serde(default, deserialize_with = "present")]
    point: Option<Point>,
    #[serde(default, deserialize_with = "present")]
    normal: Option<Point>,
    #[serde(default, deserialize_with = "present")]
    origin: Option<Point>,
    #[serde(default, deserialize_with = "present")]
    edge1: Option<Point>,
    #[serde(default, deserialize_with = "present")]
    edge2: Option<Point>,
    #[serde(default, deserialize_with = "present")]
    material: Option<String>,
}

/// A field that is given: `null` is no value of it (read as absent, a
/// `"normal": null` on a sphere passed), only a missing key is `None`.
fn present<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: Deserialize<'de>,
{
    T::deserialize(d).map(Some)
}

/// The field `name`, present for a shape or kind of type `what`.
fn needed<T>(v: Option<T>, name: &str) -> Result<T, String> {
    v.ok_or_else(|| format!("missing field `{name}`"))
}

/// An error naming the first of `fields` (name, present) that is given
/// though a `what` has no such field.
fn none_of(what: &str, fields: &[(&str, bool)]) -> Result<(), String> {
    match fields.iter().find(|(_, given)| *given) {
        Some((name, _)) => Err(format!("unknown field `{name}` for a {what}")),
        None => Ok(()),
    }
}

impl TryFrom<RawShape> for ShapeDesc {
    type Error = String;
    fn try_from(r: RawShape) -> Result<ShapeDesc, String> {
        let material = needed(r.material, "material")?;
        let (center, radius, point, normal) = (
            r.center.is_some(),
            r.radius.is_some(),
            r.point.is_some(),
            r.normal.is_some(),
        );
        let (origin, edge1, edge2) = (r.origin.is_some(), r.edge1.is_some(), r.edge2.is_some());
        Ok(match r.kind {
            ShapeType::Sphere => {
                none_of(
                    "sphere",
                    &[
                        ("point", point),
                        ("normal", normal),
                        ("origin", origin),
                        ("edge1", edge1),
                        ("edge2", edge2),
                    ],
                )?;
                ShapeDesc::Sphere {
                    center: needed(r.center, "center")?,
                    radius: needed(r.radius, "radius")?,
                    material,
                }
            }
            ShapeType::Plane => {
                none_of(
                    "plane",
                    &[
                        ("center", center),
                        ("radius", radius),
                        ("origin", origin),
                        ("edge1", edge1),
                        ("edge2", edge2),
                    ],
                )?;
                ShapeDesc::Plane {
                    point: needed(r.point, "point")?,
                    normal: needed(r.normal, "normal")?,
                    material,
                }
            }
            ShapeType::Quad => {
                none_of(
                    "quad",
                    &[
                        ("center", center),
                        ("radius", radius),
                        ("point", point),
                        ("normal", normal),
                    ],
                )?;
                ShapeDesc::Quad {
                    origin: needed(r.origin, "origin")?,
                    edge1: needed(r.edge1, "edge1")?,
                    edge2: needed(r.edge2, "edge2")?,
                    material,
                }
            }
            ShapeType::Disc => {
                none_of(
                    "disc",
                    &[
                        ("point", point),
                        ("origin", origin),
                        ("edge1", edge1),
                        ("edge2", edge2),
                    ],
                )?;
                ShapeDesc::Disc {
                    center: needed(r.center, "center")?,
                    normal: needed(r.normal, "normal")?,
                    radius: needed(r.radius, "radius")?,
                    material,
                }
            }
        })
    }
}

#[derive(Deserialize)]
#[serde(rename_all = "lowercase")]
enum KindType {
    Diffuse,
    Mirror,
    Glossy,
    Emissive,
}

/// Every field a material kind of any type may have.
#[derive(Deserialize)]
#[serde(
    deny_unknown_fields,
    expecting = "a material kind object with a `type`"
)]
struct RawKind {
    #[serde(rename = "type")]
    kind: KindType,
    #[serde(default, deserialize_with = "present")]
    albedo: Option<Rgb>,
    #[serde(default, deserialize_with = "present")]
    tint: Option<Rgb>,
    #[serde(default, deserialize_with = "present")]
    roughness: Option<f64>,
    #[serde(default, deserialize_with = "present")]
    radiance: Option<Rgb>,
}

impl TryFrom<RawKind> for MaterialKind {
    type Error = String;
    fn try_from(r: RawKind) -> Result<MaterialKind, String> {
        let (albedo, tint, roughness, radiance) = (
            r.albedo.is_some(),
            r.tint.is_some(),
            r.roughness.is_some(),
            r.radiance.is_some(),
        );
        Ok(match r.kind {
            KindType::Diffuse => {
                none_of(
                    "diffuse material",
                    &[
                        ("tint", tint),
                        ("roughness", roughness),
                        ("radiance", radiance),
                    ],
                )?;
                MaterialKind::Diffuse {
                    albedo: needed(r.albedo, "albedo")?,
                }
            }
            KindType::Mirror => {
                none_of(
                    "mirror material",
                    &[
                        ("albedo", albedo),
                        ("roughness", roughness),
                        ("radiance", radiance),
                    ],
                )?;
                MaterialKind::Mirror {
                    tint: needed(r.tint, "tint")?,
                }
            }
            KindType::Glossy => {
                none_of(
                    "glossy material",
                    &[("albedo", albedo), ("radiance", radiance)],
                )?;
                MaterialKind::Glossy {
                    tint: needed(r.tint, "tint")?,
                    roughness: needed(r.roughness, "roughness")?,
                }
            }
            KindType::Emissive => {
                none_of(
                    "emissive material",
                    &[("albedo", albedo), ("tint", tint), ("roughness", roughness)],
                )?;
                MaterialKind::Emissive {
                    radiance: needed(r.radiance, "radiance")?,
                }
            }
        })
    }
}
