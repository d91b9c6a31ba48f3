//! Writes a [`SceneDesc`] back as `.obj`-extended text, so `convert` goes
//! both ways. Numbers are printed with Rust's shortest round-trip form, so
//! parsing the text gives back the same description (mesh positions too:
//! tobj reads `v` lines in `f64`). What OBJ cannot say at all (a width
//! without a height) is an error, never a silently different scene.

use std::fmt::Write;

use super::model::{MaterialKind, SceneDesc, ShapeDesc};

fn v(p: [f64; 3]) -> String {
    format!("{} {} {}", p[0], p[1], p[2])
}

/// The `.obj` text of `d`, or why OBJ cannot hold it.
pub fn to_obj(d: &SceneDesc) -> Result<String, String> {
    match (d.defaults.width, d.defaults.height) {
        (Some(_), None) | (None, Some(_)) => {
            return Err(
                "the scene sets only one of width and height; OBJ's `resolution W H` needs both"
                    .into(),
            );
        }
        _ => {}
    }
    let mut s = String::new();
    let c = &d.camera;
    let _ = write!(
        s,
        "camera {}  {}  {}  {}",
        v(c.eye),
        v(c.target),
        v(c.up),
        c.vfov_deg
    );
    if c.aperture != 0.0 || c.focus_distance.is_some() {
        let focus = c.focus_distance.unwrap_or_else(|| {
            let e = glam::DVec3::from_array(c.eye);
            (glam::DVec3::from_array(c.target) - e).length()
        });
        let _ = write!(s, " {} {focus}", c.aperture);
    }
    s.push('\n');
    if let (Some(w), Some(h)) = (d.defaults.width, d.defaults.height) {
        let _ = writeln!(s, "resolution {w} {h}");
    }
    if let Some(n) = d.defaults.samples {
        let _ = writeln!(s, "samples {n}");
    }
    let _ = writeln!(s, "background {}", v(d.background));
    for m in &d.materials {
        let _ = match m.kind {
            MaterialKind::Diffuse { albedo } => {
                writeln!(s, "material {} diffuse {}", m.name, v(albedo))
            }
            MaterialKind::Mirror { tint } => writeln!(s, "material {} mirror {}", m.name, v(tint)),
            MaterialKind::Glossy { tint, roughness } => {
                writeln!(s, "material {} glossy {} {roughness}", m.name, v(tint))
            }
            MaterialKind::Emissive { radiance } => {
                writeln!(s, "material {} emissive {}", m.name, v(radiance))
            }
        };
    }
    for sh in &d.shapes {
        let _ = match sh {
            ShapeDesc::Sphere {
                center,
                radius,
                material,
            } => writeln!(s, "sphere {} {radius} {material}", v(*center)),
            ShapeDesc::Plane {
                point,
                normal,
                material,
            } => writeln!(s, "plane {} {} {material}", v(*point), v(*normal)),
            ShapeDesc::Quad {
                origin,
                edge1,
                edge2,
                material,
            } => {
                writeln!(
                    s,
                    "quad {} {} {} {material}",
                    v(*origin),
                    v(*edge1),
                    v(*edge2)
                )
            }
            ShapeDesc::Disc {
                center,
                normal,
                radius,
                material,
            } => {
                writeln!(s, "disc {} {} {radius} {material}", v(*center), v(*normal))
            }
        };
    }
    for l in &d.point_lights {
        let _ = writeln!(s, "pointlight {} {}", v(l.position), v(l.intensity));
    }
    for p in &d.portals {
        let _ = writeln!(
            s,
            "portal {} {} {} {} {} {} {}",
            p.name,
            v(p.center),
            p.theta,
            p.phi,
            p.rho,
            p.radius,
            p.link
        );
    }
    // Meshes: OBJ vertex indices are global and 1-based.
    let mut base = 1u64;
    for m in &d.meshes {
        let _ = writeln!(s, "o {}", m.name);
        for p in &m.positions {
            let _ = writeln!(s, "v {}", v(*p));
        }
        let mut current: Option<&str> = None;
        for (k, t) in m.triangles.iter().enumerate() {
            if let Some(mat) = m.materials.get(k)
                && current != Some(mat.as_str())
            {
                let _ = writeln!(s, "usemtl {mat}");
                current = Some(mat.as_str());
            }
            let i = |x: u32| u64::from(x) + base;
            let _ = writeln!(s, "f {} {} {}", i(t[0]), i(t[1]), i(t[2]));
        }
        base += m.positions.len() as u64;
    }
    Ok(s)
}
