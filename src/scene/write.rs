//! Writes a [`SceneDesc`] back as `.obj`-extended text or as JSON, so
//! `convert` goes both ways. Numbers are printed with Rust's shortest
//! round-trip form, so parsing the text gives back the same description
//! for one read from `.obj` text (mesh positions too: tobj reads `v` lines
//! in `f64`), and the same image for any: a JSON mesh comes back with its
//! vertices in the order its faces first use them, unused ones and meshes
//! of no triangles dropped (how tobj reads a mesh), and a thin lens with
//! its default focus written out. What OBJ cannot say at all (a width
//! without a height) is an error, never a silently different scene.

use std::fmt::Write;

use super::model::{MaterialKind, SceneDesc, ShapeDesc};

/// A number in its shortest round-trip form, with an exponent where the
/// plain one is long: `Display` never uses one, so 1e-300 took 300 digits.
struct N(f64);

impl std::fmt::Display for N {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a != 0.0 && !(1e-5..1e16).contains(&a) {
            write!(f, "{:e}", self.0)
        } else {
            write!(f, "{}", self.0)
        }
    }
}

fn v(p: [f64; 3]) -> String {
    format!("{} {} {}", N(p[0]), N(p[1]), N(p[2]))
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
        N(c.vfov_deg)
    );
    if c.aperture != 0.0 || c.focus_distance.is_some() {
        let focus = c.focus_distance.unwrap_or_else(|| {
            let e = glam::DVec3::from_array(c.eye);
            (glam::DVec3::from_array(c.target) - e).length()
        });
        let _ = write!(s, " {} {}", N(c.aperture), N(focus));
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
                writeln!(s, "material {} glossy {} {}", m.name, v(tint), N(roughness))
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
            } => writeln!(s, "sphere {} {} {material}", v(*center), N(*radius)),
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
                writeln!(
                    s,
                    "disc {} {} {} {material}",
                    v(*center),
                    v(*normal),
                    N(*radius)
                )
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
            N(p.theta),
            N(p.phi),
            N(p.rho),
            N(p.radius),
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
            if let Some(mat) = m.material_name(k)
                && current != Some(mat)
            {
                let _ = writeln!(s, "usemtl {mat}");
                current = Some(mat);
            }
            let i = |x: u32| u64::from(x) + base;
            let _ = writeln!(s, "f {} {} {}", i(t[0]), i(t[1]), i(t[2]));
        }
        base += m.positions.len() as u64;
    }
    Ok(s)
}

/// The JSON text of `d`: serde's pretty form, but with arrays of numbers on
/// one line (`[0.5, 1.0, 2.0]`). Pretty printing put every coordinate and
/// index on a line of its own, about 95 bytes a mesh vertex, so a 65 MB
/// `.obj` became 379 MB of JSON, over the size a scene may be read at.
pub fn to_json(d: &SceneDesc) -> Result<String, serde_json::Error> {
    Ok(numbers_inline(&serde_json::to_string_pretty(d)?))
}

/// `pretty` (serde_json's pretty output) with every array whose elements
/// are all numbers joined onto its opening line. In that output a line
/// that ends in `[` opens an array (a string's `[` would be followed by its
/// closing quote), each element of an array of scalars is a line of its
/// own, and the array closes on a line starting with `]`.
fn numbers_inline(pretty: &str) -> String {
    let is_number = |l: &str| {
        let l = l.trim_start();
        let l = l.strip_suffix(',').unwrap_or(l);
        l.parse::<f64>().is_ok() && l.bytes().all(|b| b"+-.0123456789eE".contains(&b))
    };
    let lines: Vec<&str> = pretty.lines().collect();
    let mut out = String::with_capacity(pretty.len());
    let mut i = 0;
    while let Some(&line) = lines.get(i) {
        out.push_str(line);
        i += 1;
        if line.ends_with('[') {
            let end = lines[i..]
                .iter()
                .position(|l| !is_number(l))
                .map_or(lines.len(), |n| i + n);
            if end > i
                && lines
                    .get(end)
                    .is_some_and(|l| l.trim_start().starts_with(']'))
            {
                for (k, l) in lines[i..end].iter().enumerate() {
                    if k > 0 {
                        out.push(' ');
                    }
                    out.push_str(l.trim_start());
                }
                out.push_str(lines[end].trim_start());
                i = end + 1;
            }
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_short_and_exact() {
        for (x, s) in [
            (0.5, "0.5"),
            (1.0, "1"),
            (-0.0, "-0"),
            (123456.25, "123456.25"),
            (1e-300, "1e-300"),
            (-1.234e20, "-1.234e20"),
            (1e-5, "0.00001"),
            (9.5e-6, "9.5e-6"),
        ] {
            assert_eq!(N(x).to_string(), s);
            assert_eq!(s.parse::<f64>().map(f64::to_bits), Ok(x.to_bits()), "{s}");
        }
    }

    #[test]
    fn number_arrays_go_on_one_line_and_nothing_else_changes() {
        let pretty = "{\n  \"a\": [\n    1.0,\n    -2e-300\n  ],\n  \"b\": [\n    [\n      0,\n      1\n    ],\n    [\n      2,\n      3\n    ]\n  ],\n  \"s\": [\n    \"x [\",\n    \"1\"\n  ],\n  \"e\": []\n}";
        let want = "{\n  \"a\": [1.0, -2e-300],\n  \"b\": [\n    [0, 1],\n    [2, 3]\n  ],\n  \"s\": [\n    \"x [\",\n    \"1\"\n  ],\n  \"e\": []\n}\n";
        assert_eq!(numbers_inline(pretty), want);
        let a: serde_json::Value = serde_json::from_str(pretty).expect("pretty");
        let b: serde_json::Value = serde_json::from_str(want).expect("inline");
        assert_eq!(a, b);
    }
}
