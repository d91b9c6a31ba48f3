//! Integration tests of the `.obj`-extended scene format and its JSON form:
//! every required error with its message and line, the shipped scenes, `.mtl`
//! libraries, limits, and a bounded fuzz that nothing panics.

use std::path::{Path, PathBuf};

use portalfarm::scene::model::{MaterialKind, SceneDesc, ShapeDesc};
use portalfarm::scene::parse::{
    SceneError, load_file, parse_json, parse_json_with_limits, parse_str, parse_str_with_limits,
};
use portalfarm::scene::validate::Limits;
use proptest::prelude::*;

/// A valid scene; line numbers below refer to it (1-based).
const BASE: &str = "\
camera 0 2 8  0 1 0  0 1 0  45
resolution 320 240
samples 16
background 0.3 0.45 0.8
material white diffuse 0.8 0.8 0.8
material chrome mirror 0.9 0.9 0.9
plane 0 0 0  0 1 0  white
sphere 0 1 0  1 chrome
portal a  0 1 -3  0 0 0  1 b
portal b  0 3 -3  0 0 3.14159  1 a
";

fn ok(text: &str) -> SceneDesc {
    match parse_str(text, None) {
        Ok(d) => d,
        Err(e) => panic!("expected Ok, got error: {e}"),
    }
}

fn err(text: &str) -> SceneError {
    match parse_str(text, None) {
        Ok(_) => panic!("expected an error for:\n{text}"),
        Err(e) => e,
    }
}

/// Asserts the error is on `line` and its message contains `needle`.
#[track_caller]
fn assert_err(text: &str, line: u32, needle: &str) -> SceneError {
    let e = err(text);
    assert_eq!(e.line, Some(line), "wrong line in `{e}`");
    assert!(
        e.message.contains(needle),
        "message `{}` lacks `{needle}`",
        e.message
    );
    e
}

/// BASE with line `n` (1-based) replaced.
fn replace_line(n: usize, with: &str) -> String {
    BASE.lines()
        .enumerate()
        .map(|(i, l)| if i + 1 == n { with } else { l })
        .collect::<Vec<_>>()
        .join("\n")
}

fn scenes_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes")
}

#[test]
fn base_scene_is_valid() {
    let d = ok(BASE);
    assert_eq!(d.defaults.width, Some(320));
    assert_eq!(d.defaults.samples, Some(16));
    assert_eq!(d.portals.len(), 2);
    assert_eq!(d.shapes.len(), 2);
}

#[test]
fn unknown_keyword() {
    let e = assert_err(&format!("{BASE}cube 1 2 3\n"), 11, "unknown keyword `cube`");
    assert_eq!(e.keyword.as_deref(), Some("cube"));
    assert_eq!(e.to_string(), "line 11: cube: unknown keyword `cube`");
}

#[test]
fn obj_lines_and_points_are_refused() {
    assert_err(
        &format!("{BASE}v 0 0 0\nv 1 0 0\nl 1 2\n"),
        13,
        "not supported",
    );
}

#[test]
fn unknown_material_on_a_shape() {
    let e = assert_err(
        &format!("{BASE}sphere 2 1 0 0.5 gold\n"),
        11,
        "unknown material `gold`",
    );
    assert_eq!(e.keyword.as_deref(), Some("sphere"));
}

#[test]
fn unknown_material_on_faces_points_to_usemtl() {
    let text = format!("{BASE}v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl gold\nf 1 2 3\n");
    let e = assert_err(&text, 14, "unknown material `gold`");
    assert_eq!(e.keyword.as_deref(), Some("usemtl"));
}

#[test]
fn materials_may_be_used_before_definition() {
    let text = "\
sphere 0 1 0 1 late
camera 0 2 8  0 1 0  0 1 0  45
v 0 0 0
v 1 0 0
v 0 1 0
usemtl late
f 1 2 3
material late glossy 0.5 0.5 0.5 0.3
";
    let d = ok(text);
    assert_eq!(d.meshes.len(), 1);
    assert_eq!(d.meshes[0].materials, vec!["late".to_owned()]);
}

#[test]
fn faces_need_a_material() {
    let text = format!("{BASE}v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
    assert_err(&text, 14, "face has no material");
}

#[test]
fn duplicate_material() {
    let e = assert_err(
        &format!("{BASE}material white diffuse 0.5 0.5 0.5\n"),
        11,
        "duplicate material name `white`",
    );
    assert!(e.message.contains("line 5"), "{e}");
}

#[test]
fn duplicate_portal() {
    let text = format!("{BASE}portal a 5 1 -3  0 0 0  1 b\n");
    let e = err(&text);
    // The duplicate is on line 11 (b's link to `a` is then ambiguous, but the
    // duplicate name is reported).
    assert_eq!(e.line, Some(11), "{e}");
    assert!(e.message.contains("duplicate portal name `a`"), "{e}");
    assert!(e.message.contains("line 9"), "{e}");
}

#[test]
fn portal_linked_to_itself() {
    let text = replace_line(9, "portal a  0 1 -3  0 0 0  1 a");
    let e = assert_err(&text, 9, "linked to itself");
    assert_eq!(e.keyword.as_deref(), Some("portal"));
}

#[test]
fn portal_linked_to_missing() {
    let text = replace_line(10, "portal b  0 3 -3  0 0 0  1 zz");
    let e = assert_err(&text, 10, "linked to missing portal `zz`");
    assert_eq!(
        e.to_string(),
        "line 10: portal: linked to missing portal `zz`"
    );
}

/// A portal whose radius is not far above the offset rays leave it with
/// showed nothing behind it: refused at its line, near the origin and far
/// from it alike; a small portal with room to spare is taken.
#[test]
fn portals_too_small_for_their_place_are_refused() {
    for (line, why) in [
        ("portal b  0 3 -3  0 0 3.14159  1e-12 a", "near the origin"),
        ("portal b  1e8 3 -3  0 0 3.14159  1e-3 a", "far from it"),
    ] {
        let e = assert_err(&replace_line(10, line), 10, "too small for a portal here");
        assert!(e.message.contains("at least"), "{why}: {e}");
    }
    ok(&replace_line(10, "portal b  0 3 -3  0 0 3.14159  1e-9 a"));
    ok(&replace_line(10, "portal b  1e8 3 -3  0 0 3.14159  1 a"));
}

#[test]
fn portal_links_must_be_mutual() {
    // a -> b, b -> c, c -> b: a is the odd one out.
    let text = format!(
        "{}\nportal c 0 5 -3  0 0 0  1 b\n",
        replace_line(10, "portal b  0 3 -3  0 0 0  1 c")
    );
    let e = assert_err(&text, 9, "links must be mutual");
    assert!(e.message.contains("`b`, which links to `c`"), "{e}");
    assert!(e.message.contains("line 10"), "{e}");
}

#[test]
fn glossy_roughness_must_be_in_range() {
    // 1e-160 once passed and made every glossy sample NaN (the lobe's
    // exponent 2 / r^2 overflows): a mirror is that material.
    for r in ["0", "1e-160", "1e-7", "1.5", "-0.5"] {
        assert_err(
            &replace_line(6, &format!("material chrome glossy 0.9 0.9 0.9 {r}")),
            6,
            "roughness must be in [1e-6, 1]",
        );
    }
    for r in ["1e-6", "0.3", "1"] {
        ok(&replace_line(
            6,
            &format!("material chrome glossy 0.9 0.9 0.9 {r}"),
        ));
    }
}

#[test]
fn radius_must_be_positive() {
    assert_err(
        &replace_line(8, "sphere 0 1 0  0 chrome"),
        8,
        "radius must be > 0",
    );
    assert_err(
        &replace_line(8, "sphere 0 1 0  -2 chrome"),
        8,
        "radius must be > 0",
    );
    assert_err(
        &replace_line(9, "portal a  0 1 -3  0 0 0  0 b"),
        9,
        "radius must be > 0",
    );
    assert_err(
        &format!("{BASE}disc 0 1 0  0 1 0  -1 white\n"),
        11,
        "radius must be > 0",
    );
}

#[test]
fn emitters_of_infinite_power_are_refused_on_their_line() {
    // The light table weighs lights by power; an infinite one once left
    // every light a probability of 0, and the scene rendered dark.
    assert_err(
        &format!("{BASE}pointlight 30 50 -40 1e308 0 0\n"),
        11,
        "emitted power",
    );
    assert_err(
        &format!("{BASE}material lamp emissive 1e9 1e9 1e9\nsphere 0 5 0 1e150 lamp\n"),
        12,
        "emitted power",
    );
    // Radiance itself is bounded by what the film sums exactly (a sample
    // of background 1e10 was stored as 2^31, silently).
    assert_err(
        &format!("{BASE}material lamp emissive 2e9 0 0\n"),
        11,
        "above 1e9",
    );
    ok(&format!("{BASE}pointlight 30 50 -40 1e300 0 0\n"));
}

/// What `.obj` text cannot say is refused, not dropped: a width alone (the
/// OBJ `resolution` line needs both; it was left out, and the render came
/// out 320 wide). Mesh positions it says exactly, in f64.
#[test]
fn to_obj_refuses_what_obj_cannot_say() {
    let mesh = "o m\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl white\nf 1 2 3\n";
    let d = ok(&format!("{BASE}{mesh}"));
    let mut one = d.clone();
    one.defaults.height = None;
    one.defaults.width = Some(100);
    let e = portalfarm::scene::write::to_obj(&one).expect_err("width alone");
    assert!(e.contains("width and height"), "{e}");
    for x in [1e100, -1e-46, 0.1, 100000.001] {
        let mut exact = d.clone();
        exact.meshes[0].positions[1][0] = x;
        let back = ok(&portalfarm::scene::write::to_obj(&exact).expect("obj"));
        assert_eq!(back.meshes[0].positions[1][0], x);
    }
}

/// JSON shapes and material kinds are read flat, then by `type`: an
/// unknown field, one of another type, a missing one and an unknown type
/// are refused by name, with a line. (Read as internally tagged enums they
/// were buffered whole first: 17 times the text of a field of junk.)
#[test]
fn json_shapes_and_kinds_refuse_fields_by_name() {
    let d = ok(BASE);
    let json = serde_json::to_string_pretty(&d).expect("json");
    assert_eq!(parse_json(&json).expect("round trip"), d);
    let sphere = r#""type": "sphere""#;
    let diffuse = r#""type": "diffuse""#;
    for (from, to, says) in [
        (
            sphere,
            r#""type": "sphere", "junk": [0, 0, 0]"#,
            "unknown field `junk`",
        ),
        (
            sphere,
            r#""type": "sphere", "normal": [0, 1, 0]"#,
            "unknown field `normal` for a sphere",
        ),
        (sphere, r#""type": "cube""#, "unknown variant `cube`"),
        (
            diffuse,
            r#""type": "glossy""#,
            "unknown field `albedo` for a glossy material",
        ),
        (
            diffuse,
            r#""type": "emissive", "albedo2": 1"#,
            "unknown field `albedo2`",
        ),
        (
            diffuse,
            r#""type": "mirror", "albedo": [1, 1, 1], "tint": [1, 1, 1]"#,
            "duplicate field `albedo`",
        ),
        // `null` is a value of the wrong type, not a field left out (a
        // `"normal": null` on a sphere passed).
        (
            sphere,
            r#""type": "sphere", "normal": null"#,
            "invalid type: null",
        ),
        (
            diffuse,
            r#""type": "glossy", "roughness": null, "tint": [1, 1, 1]"#,
            "invalid type: null",
        ),
    ] {
        assert_eq!(json.matches(from).count(), 1, "{from}");
        let bad = json.replace(from, to);
        let e = parse_json(&bad).expect_err(to);
        assert!(e.message.contains(says) && e.line.is_some(), "{to}: {e}");
    }
    // A field left out, and a type left out.
    for (text, says) in [
        (
            r#"{"type": "plane", "normal": [0, 1, 0], "material": "w"}"#,
            "missing field `point`",
        ),
        (
            r#"{"point": [0, 0, 0], "normal": [0, 1, 0], "material": "w"}"#,
            "missing field `type`",
        ),
        (
            r#"{"type": "disc", "center": [0, 0, 0], "normal": [0, 1, 0], "radius": 1}"#,
            "missing field `material`",
        ),
    ] {
        let e = serde_json::from_str::<ShapeDesc>(text).expect_err(text);
        assert!(e.to_string().contains(says), "{text}: {e}");
    }
}

/// A JSON scene with a width and no height (or the reverse) is refused at
/// `defaults`: it rendered at the width given and the renderer's default
/// height, and `convert` then refused it.
#[test]
fn json_defaults_give_width_and_height_together() {
    let d = ok(BASE);
    for (w, h) in [(Some(100), None), (None, Some(100))] {
        let mut one = d.clone();
        one.defaults.width = w;
        one.defaults.height = h;
        let json = serde_json::to_string(&one).expect("json");
        let e = parse_json(&json).expect_err("one side alone");
        assert!(
            e.message.contains("width and height") && e.to_string().contains("defaults"),
            "{e}"
        );
    }
}

/// A JSON thin-lens camera without a focus distance focuses at its target;
/// `convert` writes that distance, which must load again, however far the
/// target is (it was refused above 1e150, the largest coordinate, where
/// eye and target can be 3.5e150 apart).
#[test]
fn a_far_focus_written_by_convert_loads() {
    let mut d = ok(BASE);
    d.camera.eye = [1e150, 1.0, 1e150];
    d.camera.target = [-1e150, 1.0, -1e150];
    d.camera.aperture = 0.1;
    d.camera.focus_distance = None;
    let json = serde_json::to_string(&d).expect("json");
    let desc = parse_json(&json).expect("the JSON scene loads");
    let obj = portalfarm::scene::write::to_obj(&desc).expect("obj");
    let back = ok(&obj);
    let f = back.camera.focus_distance.expect("a written focus");
    assert!((f / (2e150 * 2f64.sqrt()) - 1.0).abs() < 1e-12, "{f:e}");
    assert_err(
        &replace_line(1, "camera 0 2 8  0 1 0  0 1 0  45 0.1 5e150"),
        1,
        "above 4e150",
    );
}

/// `convert` keeps a JSON scene's image, if not every detail of its
/// description: tobj numbers an OBJ mesh's vertices in the order its faces
/// first use them and drops the unused ones (and a mesh of no triangles),
/// and a thin lens's default focus is written out. A JSON scene with all
/// three renders the same bytes after JSON -> OBJ -> parse, and a second
/// round trip changes nothing more.
#[test]
fn converting_json_to_obj_keeps_the_image() {
    use portalfarm::render::{SettingsOverrides, render_frame};
    use portalfarm::scene::Scene;
    use portalfarm::scene::model::MeshDesc;
    use portalfarm::scene::write::to_obj;

    let mut d = ok(BASE);
    d.camera.aperture = 0.2;
    d.camera.focus_distance = None;
    d.meshes.push(MeshDesc {
        name: "m".into(),
        positions: vec![[9.0; 3], [-2.0, 0.5, 1.0], [2.0, 0.5, 1.0], [0.0, 3.0, 1.0]],
        triangles: vec![[3, 1, 2], [1, 3, 0]],
        materials: vec!["white".into(), "chrome".into()],
        material_of: vec![0, 1],
    });
    d.meshes.push(MeshDesc {
        name: "empty".into(),
        positions: vec![[0.0; 3]],
        triangles: vec![],
        materials: vec![],
        material_of: vec![],
    });
    let d = parse_json(&serde_json::to_string(&d).expect("json")).expect("a valid JSON scene");
    let back = ok(&to_obj(&d).expect("obj"));
    assert_eq!(
        ok(&to_obj(&back).expect("obj")),
        back,
        "a second trip changes nothing"
    );
    let settings = SettingsOverrides {
        width: Some(32),
        height: Some(24),
        spp: Some(2),
        ..Default::default()
    }
    .resolve(&d.defaults, &portalfarm::render::Limits::default())
    .expect("settings");
    let render = |d: &SceneDesc| {
        let scene = Scene::build(d).expect("builds");
        render_frame(&scene, &settings, &|_| {}).0.pixels
    };
    let (a, b) = (render(&d), render(&back));
    let differ = a.iter().zip(&b).filter(|(a, b)| a != b).count();
    assert_eq!(differ, 0, "{differ} of {} pixels differ", a.len());
    // The mesh is in the picture: without it the image changes.
    let mut bare = d.clone();
    bare.meshes.clear();
    assert_ne!(render(&bare), a);
}

/// A JSON scene's counts stop at their limits while it is read, not after
/// it is built: per-triangle material names (4 bytes of text, a `String`
/// each) made a 240 MB file hold 3.5 GB before validation refused them.
#[test]
fn json_counts_are_refused_while_reading() {
    let limits = Limits {
        max_triangles: 3,
        max_vertices: 4,
        max_portals: 2,
        ..Limits::default()
    };
    let camera = r#""camera":{"eye":[0,1,5],"target":[0,1,0],"up":[0,1,0],"vfov_deg":40}"#;
    let names = [r#""a""#; 4].join(",");
    let mesh = |positions: &str, triangles: &str, materials: &str| {
        format!(
            r#"{{{camera},"meshes":[{{"name":"m","positions":[{positions}],"triangles":[{triangles}],"materials":[{materials}]}}]}}"#
        )
    };
    let e = parse_json_with_limits(&mesh("", "", &names), &limits).expect_err("4 names");
    assert!(
        e.message
            .contains("more mesh material names than the limit of 3"),
        "{e}"
    );
    let e = parse_json_with_limits(&mesh(&["[0,0,0]"; 5].join(","), "", ""), &limits)
        .expect_err("5 vertices");
    assert!(
        e.message.contains("more mesh vertices than the limit of 4"),
        "{e}"
    );
    // Counted over the whole scene: two meshes of three triangles each.
    let tri = ["[0,1,2]"; 3].join(",");
    let one = format!(r#"{{"name":"m","positions":[],"triangles":[{tri}],"materials":[]}}"#);
    let two = format!(r#"{{{camera},"meshes":[{one},{one}]}}"#);
    let e = parse_json_with_limits(&two, &limits).expect_err("6 triangles");
    assert!(
        e.message
            .contains("more mesh triangles than the limit of 3"),
        "{e}"
    );
    // Exactly at the limit reads (and fails later, for its own reasons).
    let e = parse_json_with_limits(&mesh("", "", &[r#""a""#; 3].join(",")), &limits)
        .expect_err("3 names for 0 triangles");
    assert!(
        e.message.contains("3 material indices for 0 triangles"),
        "{e}"
    );
    // Outside a parse nothing is counted: a description is deserialized
    // whole (as the coordinator's stored scenes are).
    let d: SceneDesc = serde_json::from_str(&mesh("", "", &names)).expect("unbounded");
    // (In the earlier form, one name per triangle: a palette of one.)
    assert_eq!(d.meshes[0].materials, vec!["a".to_owned()]);
    assert_eq!(d.meshes[0].material_of, vec![0; 4]);
}

/// A mesh's triangles name their materials through its palette: an index
/// past it, a name no material has, and a count unlike the triangles' are
/// each refused at their JSON path.
#[test]
fn mesh_material_indices_are_checked() {
    let text = |materials: &str, of: &str| {
        format!(
            r#"{{"camera":{{"eye":[0,1,5],"target":[0,1,0],"up":[0,1,0],"vfov_deg":40}},
            "materials":[{{"name":"w","kind":{{"type":"diffuse","albedo":[0.5,0.5,0.5]}}}}],
            "meshes":[{{"name":"m","positions":[[0,0,0],[1,0,0],[0,1,0]],
            "triangles":[[0,1,2],[0,2,1]],"materials":[{materials}],"material_of":[{of}]}}]}}"#
        )
    };
    let d = parse_json(&text(r#""w""#, "0,0")).expect("valid");
    assert_eq!(d.meshes[0].material_name(1), Some("w"));
    // One mesh, one form: names once, in order of first use, none unused
    // (so the same scene hashes the same, and an unused light is no light).
    let d = parse_json(&text(r#""x","w","w""#, "2,1")).expect("valid");
    assert_eq!(d.meshes[0].materials, vec!["w".to_owned()]);
    assert_eq!(d.meshes[0].material_of, vec![0, 0]);
    for (materials, of, want) in [
        (
            r#""w""#,
            "0,1",
            "meshes[0].material_of[1]: material index 1 is out of range",
        ),
        (
            r#""w","x""#,
            "0,1",
            "meshes[0].materials[1]: unknown material `x`",
        ),
        (r#""w""#, "0", "1 material indices for 2 triangles"),
    ] {
        let e = parse_json(&text(materials, of)).expect_err(want);
        assert!(e.to_string().contains(want), "{e}");
    }
}

#[test]
fn mesh_names_cannot_add_scene_lines() {
    let mesh = "o my box\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl white\nf 1 2 3\n";
    let mut d = ok(&format!("{BASE}{mesh}"));
    assert_eq!(d.meshes[0].name, "my box");
    let obj = portalfarm::scene::write::to_obj(&d).expect("obj");
    assert_eq!(ok(&obj), d);
    // `convert` would write this as two lines, the second a sphere.
    d.meshes[0].name = "m\nsphere 0 1 3 0.5 white".into();
    let json = serde_json::to_string(&d).expect("json");
    let e = parse_json(&json).expect_err("a newline in a mesh name");
    assert_eq!(e.keyword.as_deref(), Some("meshes[0]"), "{e}");
    assert!(e.message.contains("control character"), "{e}");
    // Nor a break the reader refuses: `convert` wrote a file it could not
    // read back.
    for sep in ['\u{2028}', '\u{2029}'] {
        d.meshes[0].name = format!("a{sep}b");
        let json = serde_json::to_string(&d).expect("json");
        let e = parse_json(&json).expect_err("a line separator in a mesh name");
        assert_eq!(e.keyword.as_deref(), Some("meshes[0]"), "{e}");
        assert!(e.message.contains("line break"), "{e}");
    }
}

#[test]
fn numbers_must_be_finite_present_single_and_well_formed() {
    assert_err(
        &replace_line(8, "sphere 0 nan 0  1 chrome"),
        8,
        "not a finite number",
    );
    assert_err(
        &replace_line(8, "sphere 0 inf 0  1 chrome"),
        8,
        "not a finite number",
    );
    assert_err(
        &replace_line(9, "portal a  0 1 -3  0 -infinity 0  1 b"),
        9,
        "not a finite number",
    );
    assert_err(
        &replace_line(8, "sphere 0 1x 0  1 chrome"),
        8,
        "`1x` is not a number",
    );
    let e = assert_err(
        &replace_line(8, "sphere 0 1 0"),
        8,
        "missing RADIUS (argument 4)",
    );
    assert_eq!(e.keyword.as_deref(), Some("sphere"));
    assert_err(
        &replace_line(8, "sphere 0 1 0  1 chrome extra"),
        8,
        "unexpected extra argument `extra`",
    );
    assert_err(
        &replace_line(4, "background 0.3 0.45"),
        4,
        "missing background blue",
    );
    assert_err(&format!("{BASE}v 0 0 nan\n"), 11, "not a finite number");
    assert_err(&format!("{BASE}v 0 0 1e309\n"), 11, "not a finite number");
    assert_err(&format!("{BASE}v 0 0\n"), 11, "expected 3 numbers");
    assert_err(&format!("{BASE}vn 0 0 1 1\n"), 11, "expected 3 numbers");
    assert_err(&replace_line(2, "resolution 320.5 240"), 2, "whole number");
    assert_err(&replace_line(2, "resolution -3 240"), 2, "whole number");
}

#[test]
fn zero_normals_and_edges() {
    assert_err(
        &replace_line(7, "plane 0 0 0  0 0 0  white"),
        7,
        "normal has zero length",
    );
    assert_err(
        &format!("{BASE}disc 0 1 0  0 0 0  1 white\n"),
        11,
        "normal has zero length",
    );
    assert_err(
        &format!("{BASE}quad 0 0 0  0 0 0  1 0 0  white\n"),
        11,
        "edge1 has zero length",
    );
    assert_err(
        &format!("{BASE}quad 0 0 0  1 0 0  0 0 0  white\n"),
        11,
        "edge2 has zero length",
    );
    assert_err(
        &format!("{BASE}quad 0 0 0  1 0 0  -2 0 0  white\n"),
        11,
        "parallel",
    );
}

#[test]
fn camera_checks() {
    assert_err(
        &replace_line(1, "camera 0 2 8  0 1 0  0 -2 -16  45"),
        1,
        "up vector is parallel to the view direction",
    );
    assert_err(
        &replace_line(1, "camera 0 2 8  0 2 8  0 1 0  45"),
        1,
        "eye and target are the same point",
    );
    // 5 apart at 1e13 is too close to tell a direction, and says so.
    assert_err(
        &replace_line(1, "camera 1e13 1 5  1e13 0 0  0 1 0  60"),
        1,
        "too close for coordinates of 1e13",
    );
    assert_err(
        &replace_line(1, "camera 0 2 8  0 1 0  0 1 0  0"),
        1,
        "(0, 180)",
    );
    assert_err(
        &replace_line(1, "camera 0 2 8  0 1 0  0 1 0  180"),
        1,
        "(0, 180)",
    );
    assert_err(
        &replace_line(1, "camera 0 2 8  0 1 0  0 1 0  -5"),
        1,
        "(0, 180)",
    );
    assert_err(
        &replace_line(1, "camera 0 2 8  0 1 0  0 0 0  45"),
        1,
        "up vector has zero length",
    );
    assert_err(
        &replace_line(1, "camera 0 2 8  0 1 0  0 1 0  45 0.1"),
        1,
        "missing FOCUS_DISTANCE",
    );
    // In (0, 180), and still no frame: its tangent underflows to 0. It was
    // refused by the build, without a line.
    assert_err(
        &replace_line(1, "camera 0 2 8  0 1 0  0 1 0  5e-324"),
        1,
        "no camera frame",
    );
    ok(&replace_line(1, "camera 0 2 8  0 1 0  0 1 0  1e-300"));
    let d = ok(&replace_line(1, "camera 0 2 8  0 1 0  0 1 0  45 0.1 8"));
    assert_eq!(d.camera.aperture, 0.1);
    assert_eq!(d.camera.focus_distance, Some(8.0));
}

/// A mesh's error points at its own `f` line however many meshes come
/// before it and whichever later meshes are wrong too: the first triangle
/// of each mesh is found from sums made once per file.
#[test]
fn a_mesh_error_is_on_its_face_line_among_many_meshes() {
    let mut text = format!(
        "{BASE}v 0 0 0\nv 1e100 0 0\nv 0 1e100 0\nv 1 0 0\nv 0 1 0\nusemtl white\n\
         o good\nf 1 4 5\nf 1 4 5\no bad1\nf 1 4 5\nf 1 2 3\n"
    );
    for _ in 0..50 {
        text.push_str("o bad\nf 1 2 3\n");
    }
    assert_err(&text, 22, "outside 1e-150..1e150");
}

/// Numbers the build squares (a quad's `|e1 x e2|`, a sphere's radius, the
/// camera's `target - eye`) once passed validation and failed the build
/// without a line ("shape #2 has a non-finite or non-positive size", "the
/// camera is degenerate"), or made a sphere vanish.
#[test]
fn sizes_the_build_cannot_square_are_refused_on_their_line() {
    assert_err(
        &format!("{BASE}quad 0 0 0  1e100 0 0  0 0 1e100  white\n"),
        11,
        "area",
    );
    assert_err(
        &format!("{BASE}sphere 0 1 0  1e155 white\n"),
        11,
        "outside 1e-150..1e150",
    );
    assert_err(
        &replace_line(1, "camera 0 0 1e200  0 0 0  0 1 0  40"),
        1,
        "outside -1e150..1e150",
    );
    assert_err(
        &replace_line(1, "camera 0 0 1e-200  0 0 0  0 1 0  40"),
        1,
        "apart",
    );
    // A mesh triangle of edges 1e77 (or 1e-100) was dropped by the build
    // without a word (its normal's squared length overflowed), an emitter
    // with it; a zero-area one is still dropped.
    for e in ["1e77", "1e-100"] {
        let tri = format!("v -{e} 0 -{e}\nv {e} 0 -{e}\nv 0 0 {e}\nusemtl white\nf 3 2 1\n");
        assert_err(&format!("{BASE}{tri}"), 15, "outside 1e-150..1e150");
    }
    let surfaces = |text: &str| {
        portalfarm::scene::Scene::build(&ok(text))
            .expect("builds")
            .surfaces
            .len()
    };
    let base = surfaces(BASE);
    for e in ["1e74", "1e-70"] {
        let tri = format!("v -{e} 0 -{e}\nv {e} 0 -{e}\nv 0 0 {e}\nusemtl white\nf 3 2 1\n");
        assert_eq!(surfaces(&format!("{BASE}{tri}")), base + 1, "{e}");
    }
    ok(&format!(
        "{BASE}v 0 0 0\nv 1 0 0\nv 2 0 0\nusemtl white\nf 1 2 3\n"
    ));
    let mut d = ok(BASE);
    d.shapes.push(ShapeDesc::Sphere {
        center: [1e160, 0.0, 0.0],
        radius: 1.0,
        material: "white".into(),
    });
    let e = parse_json(&serde_json::to_string(&d).expect("json")).expect_err("far away");
    assert_eq!(e.keyword.as_deref(), Some("shapes[2]"), "{e}");
}

#[test]
fn missing_and_extra_cameras() {
    let no_camera: String = BASE.lines().skip(1).map(|l| format!("{l}\n")).collect();
    let e = err(&no_camera);
    assert_eq!(e.line, None);
    assert!(e.message.starts_with("missing camera"), "{e}");
    let e = assert_err(
        &format!("{BASE}camera 1 2 8  0 1 0  0 1 0  45\n"),
        11,
        "more than one camera",
    );
    assert!(e.message.contains("line 1"), "{e}");
}

#[test]
fn resolution_and_samples_bounds() {
    assert_err(
        &replace_line(2, "resolution 0 240"),
        2,
        "width must be at least 1",
    );
    assert_err(
        &replace_line(2, "resolution 320 0"),
        2,
        "height must be at least 1",
    );
    assert_err(
        &replace_line(2, "resolution 100000 240"),
        2,
        "above the limit",
    );
    assert_err(
        &replace_line(2, "resolution 16000 16000"),
        2,
        "pixels is above the limit",
    );
    assert_err(
        &replace_line(3, "samples 0"),
        3,
        "samples must be at least 1",
    );
    assert_err(&replace_line(3, "samples 4000000000"), 3, "above the limit");
    // One limit with the render settings': 100 000 passed here and was then
    // refused by `render` without a line.
    assert_err(&replace_line(3, "samples 100000"), 3, "above the limit");
    ok(&replace_line(3, "samples 65536"));
    assert_err(&replace_line(3, "samples 99999999999"), 3, "whole number");
    assert_err(
        &format!("{BASE}samples 4\n"),
        11,
        "duplicate `samples` (first at line 3)",
    );
}

#[test]
fn face_index_out_of_range() {
    let mesh = "v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl white\n";
    assert_err(
        &format!("{BASE}{mesh}f 1 2 4\n"),
        15,
        "vertex index 4 is out of range",
    );
    assert_err(
        &format!("{BASE}{mesh}f 1 2 -4\n"),
        15,
        "vertex index -4 is out of range",
    );
    assert_err(
        &format!("{BASE}{mesh}f 1 2 0\n"),
        15,
        "vertex index 0 is out of range",
    );
    assert_err(
        &format!("{BASE}{mesh}f 1/1 2 3\n"),
        15,
        "texture coordinate index 1",
    );
    assert_err(&format!("{BASE}{mesh}f 1 2\n"), 15, "at least 3 corners");
    assert_err(&format!("{BASE}{mesh}f 1 2 x\n"), 15, "not a whole number");
    // Valid relative and slashed indices.
    let d = ok(&format!("{BASE}{mesh}vn 0 0 1\nf -3//1 -2//1 -1//1\n"));
    assert_eq!(d.meshes[0].triangles.len(), 1);
}

#[test]
fn external_files_need_a_folder() {
    assert_err(
        &format!("{BASE}mtllib x.mtl\n"),
        11,
        "external files are not allowed here",
    );
    // Several names: no file is looked up, and the error does not say one was.
    let e = assert_err(
        &format!("{BASE}mtllib a.mtl b.mtl\n"),
        11,
        "external files are not allowed here",
    );
    assert!(!e.message.contains("no file is named"), "{e}");
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    if let Some(parent) = p.parent() {
        std::fs::create_dir_all(parent).expect("create dir");
    }
    std::fs::write(&p, text).expect("write test file");
    p
}

#[test]
fn mtllib_may_not_escape_the_scene_folder() {
    let tmp = tempfile::tempdir().expect("tempdir");
    write(tmp.path(), "outside.mtl", "newmtl o\nKd 1 1 1\n");
    let inner = tmp.path().join("scene");
    let scene = write(&inner, "s.obj", &format!("{BASE}mtllib ../outside.mtl\n"));
    let e = load_file(&scene).expect_err("escaping mtllib");
    assert_eq!(e.line, Some(11), "{e}");
    assert!(e.message.contains("escapes the scene folder"), "{e}");
    assert!(
        e.to_string()
            .starts_with(&format!("{}:11: mtllib: ", scene.display())),
        "{e}"
    );

    let scene = write(&inner, "abs.obj", &format!("{BASE}mtllib /etc/passwd\n"));
    let e = load_file(&scene).expect_err("absolute mtllib");
    assert_eq!(e.line, Some(11), "{e}");
    assert!(e.message.contains("absolute path"), "{e}");

    #[cfg(unix)]
    {
        std::os::unix::fs::symlink(tmp.path().join("outside.mtl"), inner.join("link.mtl"))
            .expect("symlink");
        let scene = write(&inner, "sym.obj", &format!("{BASE}mtllib link.mtl\n"));
        let e = load_file(&scene).expect_err("symlinked mtllib");
        assert_eq!(e.line, Some(11), "{e}");
        assert!(e.message.contains("escapes the scene folder"), "{e}");
    }
}

#[test]
fn mtllib_must_be_a_regular_file() {
    let tmp = tempfile::tempdir().expect("tempdir");
    std::fs::create_dir(tmp.path().join("dir.mtl")).expect("mkdir");
    let scene = write(tmp.path(), "d.obj", &format!("{BASE}mtllib dir.mtl\n"));
    let e = load_file(&scene).expect_err("a directory");
    assert_eq!(e.line, Some(11), "{e}");
    assert!(e.message.contains("not a regular file"), "{e}");
    // A FIFO made the parser wait for a writer for ever.
    let made = std::process::Command::new("mkfifo")
        .arg(tmp.path().join("fifo.mtl"))
        .status()
        .is_ok_and(|s| s.success());
    if made {
        let scene = write(tmp.path(), "f.obj", &format!("{BASE}mtllib fifo.mtl\n"));
        let e = load_file(&scene).expect_err("a FIFO");
        assert_eq!(e.line, Some(11), "{e}");
        assert!(e.message.contains("not a regular file"), "{e}");
    } else {
        eprintln!("mkfifo failed: the FIFO case is not tested");
    }
}

/// The kind of `d`'s material `name`.
#[track_caller]
fn material_kind(d: &SceneDesc, name: &str) -> MaterialKind {
    match d.materials.iter().find(|m| m.name == name) {
        Some(m) => m.kind,
        None => panic!("no material {name}"),
    }
}

#[test]
fn mtllib_materials_map_to_ours() {
    let tmp = tempfile::tempdir().expect("tempdir");
    write(
        tmp.path(),
        "mats/m.mtl",
        "# test\nnewmtl matte\nKd 0.2 0.4 0.6\nKs 0 0 0\n\nnewmtl shiny\nKd 0.1 0.1 0.1\nKs 0.9 0.8 0.7\n\nnewmtl lamp\nKe 5 5 5\n\n\
         # As Blender writes a plastic (a highlight) and a metal (a reflection).\n\
         newmtl plastic\nKd 0.8 0.1 0.1\nKs 0.5 0.5 0.5\nillum 2\n\n\
         newmtl metal\nKd 0.1 0.1 0.1\nKs 0.9 0.6 0.3\nillum 3\n",
    );
    let scene = write(
        tmp.path(),
        "s.obj",
        &format!(
            "{BASE}mtllib mats/m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nusemtl matte\nf 1 2 3\nusemtl lamp\nf 1 3 4\nusemtl shiny\nf 1 2 4\nusemtl chrome\nf 2 3 4\n"
        ),
    );
    let d = load_file(&scene).unwrap_or_else(|e| panic!("{e}"));
    let find = |n: &str| material_kind(&d, n);
    assert_eq!(
        find("matte"),
        MaterialKind::Diffuse {
            albedo: [0.2, 0.4, 0.6]
        }
    );
    assert!(matches!(find("shiny"), MaterialKind::Mirror { .. }));
    assert_eq!(find("lamp"), MaterialKind::Emissive { radiance: [5.0; 3] });
    assert_eq!(
        find("plastic"),
        MaterialKind::Diffuse {
            albedo: [0.8, 0.1, 0.1]
        }
    );
    assert_eq!(
        find("metal"),
        MaterialKind::Mirror {
            tint: [0.9, 0.6, 0.3]
        }
    );
    let mats: Vec<&str> = d
        .meshes
        .iter()
        .flat_map(|m| m.materials.iter().map(String::as_str))
        .collect();
    assert_eq!(mats, ["matte", "lamp", "shiny", "chrome"]);
}

#[test]
fn mtllib_may_name_several_files() {
    let tmp = tempfile::tempdir().expect("tempdir");
    write(tmp.path(), "a.mtl", "newmtl lamp\nKe 5 5 5\n");
    write(tmp.path(), "b.mtl", "newmtl grey\nKd 0.5 0.5 0.5\n");
    // A name with a space is taken whole when such a file exists.
    write(tmp.path(), "c d.mtl", "newmtl red\nKd 0.9 0.1 0.1\n");
    let scene = write(
        tmp.path(),
        "s.obj",
        &format!("{BASE}mtllib a.mtl  b.mtl\nmtllib c d.mtl\nsphere 0 5 0 1 lamp\n"),
    );
    let d = load_file(&scene).unwrap_or_else(|e| panic!("{e}"));
    for name in ["lamp", "grey", "red"] {
        assert!(d.materials.iter().any(|m| m.name == name), "{name}");
    }
    // Each name is checked like a lone one, on the `mtllib` line.
    let scene = write(
        tmp.path(),
        "t.obj",
        &format!("{BASE}mtllib a.mtl nowhere.mtl\n"),
    );
    let e = load_file(&scene).expect_err("missing second file");
    assert_eq!(e.line, Some(11), "{e}");
    assert!(e.message.contains("cannot open `nowhere.mtl`"), "{e}");
    assert!(
        e.message
            .contains("no file is named `a.mtl nowhere.mtl` either"),
        "{e}"
    );
    // A name repeated is looked up once (a million cost a million path
    // lookups); 256 spellings of one file pass, the 257th is refused.
    let repeated = format!("{BASE}{}", "mtllib a.mtl a.mtl\n".repeat(5000));
    let scene = write(tmp.path(), "r.obj", &repeated);
    assert!(load_file(&scene).is_ok(), "a name repeated");
    let spellings = |n: usize| -> String {
        (0..n)
            .map(|k| format!("mtllib {}a.mtl\n", "./".repeat(k)))
            .collect()
    };
    let scene = write(tmp.path(), "p.obj", &format!("{BASE}{}", spellings(256)));
    assert!(load_file(&scene).is_ok(), "256 spellings");
    let scene = write(tmp.path(), "q.obj", &format!("{BASE}{}", spellings(257)));
    let e = load_file(&scene).expect_err("257 spellings");
    assert_eq!(e.line, Some(10 + 257), "{e}");
    assert!(
        e.message.contains("more than 256 material library names"),
        "{e}"
    );
}

/// `.mtl` forms other readers take: a comment after a name (the name was
/// `red # the red one`), a colour of one value (MTL's `Kd r` is `Kd r r r`;
/// it was "missing green"), and one library named twice, in one `mtllib`
/// line, in two, or by another path (its materials were "defined twice").
#[test]
fn mtl_comments_one_value_colours_and_repeated_libraries_read() {
    let tmp = tempfile::tempdir().expect("tempdir");
    write(
        tmp.path(),
        "a.mtl",
        "newmtl red # the red one\nKd 0.9 0.1 0.1 # red\nnewmtl grey\nKd 0.5\n\
         newmtl lamp\nKe 4\n",
    );
    let scene = write(
        tmp.path(),
        "s.obj",
        &format!("{BASE}mtllib a.mtl a.mtl\nmtllib ./a.mtl\nmtllib a.mtl\n"),
    );
    let d = load_file(&scene).unwrap_or_else(|e| panic!("{e}"));
    let find = |n: &str| material_kind(&d, n);
    assert_eq!(
        find("red"),
        MaterialKind::Diffuse {
            albedo: [0.9, 0.1, 0.1]
        }
    );
    assert_eq!(find("grey"), MaterialKind::Diffuse { albedo: [0.5; 3] });
    assert_eq!(find("lamp"), MaterialKind::Emissive { radiance: [4.0; 3] });
    assert_eq!(
        d.materials.len(),
        5,
        "BASE's two and the library's three once"
    );
    // Two values are still an error, on their line.
    write(tmp.path(), "b.mtl", "newmtl two\nKd 0.5 0.5\n");
    let scene = write(tmp.path(), "t.obj", &format!("{BASE}mtllib b.mtl\n"));
    let e = load_file(&scene).expect_err("two values");
    assert_eq!(e.line, Some(2), "{e}");
    assert!(e.message.contains("missing blue"), "{e}");
    // A colour's errors still point at their line with a comment cut off.
    write(
        tmp.path(),
        "c.mtl",
        "newmtl hot # note\nKd 2 # too bright\n",
    );
    let scene = write(tmp.path(), "u.obj", &format!("{BASE}mtllib c.mtl\n"));
    let e = load_file(&scene).expect_err("albedo 2");
    assert_eq!(e.line, Some(2), "{e}");
    assert_eq!(e.keyword.as_deref(), Some("Kd"), "{e}");
}

#[test]
fn byte_order_marks_are_skipped() {
    // Editors on Windows may start a file with one; it was read as part of
    // the first keyword ("unknown keyword `\u{feff}camera`").
    let tmp = tempfile::tempdir().expect("tempdir");
    write(tmp.path(), "m.mtl", "\u{feff}newmtl lamp\nKe 5 5 5\n");
    let scene = write(
        tmp.path(),
        "s.obj",
        &format!("\u{feff}{BASE}mtllib m.mtl\nsphere 0 5 0 1 lamp\n"),
    );
    let d = load_file(&scene).unwrap_or_else(|e| panic!("{e}"));
    assert!(d.materials.iter().any(|m| m.name == "lamp"));
    let json = write(
        tmp.path(),
        "s.json",
        &format!("\u{feff}{}", serde_json::to_string(&d).expect("json")),
    );
    assert_eq!(load_file(&json).unwrap_or_else(|e| panic!("{e}")), d);
}

#[test]
fn line_endings_are_newlines_or_crlf() {
    // CRLF reads as LF, in scenes and .mtl files.
    let tmp = tempfile::tempdir().expect("tempdir");
    write(tmp.path(), "m.mtl", "newmtl lamp\r\nKe 5 5 5\r\n");
    let lf = format!("{BASE}mtllib m.mtl\nsphere 0 5 0 1 lamp\n");
    let crlf = write(tmp.path(), "s.obj", &lf.replace('\n', "\r\n"));
    let unix = write(tmp.path(), "u.obj", &lf);
    let d = load_file(&crlf).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(d, load_file(&unix).unwrap_or_else(|e| panic!("{e}")));

    // A lone CR (classic Mac line endings) was taken as whitespace, all in
    // one line, and everything after a first line's comment was lost.
    let mac = format!("# a scene\r{}", BASE.replace('\n', "\r"));
    let e = err(&mac);
    assert_eq!((e.line, e.keyword.as_deref()), (Some(1), None), "{e}");
    assert!(e.message.contains("carriage return"), "{e}");
    // Its line is the line it is on.
    let stray = replace_line(4, "background 0 0 0\r 1");
    assert_err(&stray, 4, "carriage return");
    write(tmp.path(), "mac.mtl", "newmtl lamp\nKe 5 5 5\rKd 1 1 1\n");
    let scene = write(tmp.path(), "t.obj", &format!("{BASE}mtllib mac.mtl\n"));
    let e = load_file(&scene).expect_err("lone CR in the .mtl");
    assert_eq!(e.line, Some(2), "{e}");
    assert_eq!(
        e.file.as_deref(),
        Some(tmp.path().join("mac.mtl").as_path())
    );
    assert!(e.message.contains("carriage return"), "{e}");
    // Other line breaks that do not end a line read as spaces too, and a
    // comment before one hid the sphere after it.
    for sep in ['\u{2028}', '\u{2029}', '\u{85}', '\u{0b}', '\u{0c}'] {
        let hidden = replace_line(4, &format!("# a note{sep}sphere 0 0 0 1 white"));
        assert_err(&hidden, 4, "line break other than a newline");
        let mtl = format!("newmtl lamp\nKe 5 5 5 # bright{sep}Kd 1 1 1\n");
        write(tmp.path(), "sep.mtl", &mtl);
        let scene = write(tmp.path(), "u.obj", &format!("{BASE}mtllib sep.mtl\n"));
        let e = load_file(&scene).expect_err("separator in the .mtl");
        assert_eq!(e.line, Some(2), "{e}");
    }
}

/// Lines that cost memory without adding to the scene are bounded by the
/// limits as they are read: a file of nothing but `usemtl` lines held 2 GB
/// for 255 MiB, and 16 MiB of `newmtl` lines 900 MB, before any limit
/// applied. What such lines mean is unchanged.
#[test]
fn usemtl_and_newmtl_lines_are_bounded_as_they_are_read() {
    let limits = Limits {
        max_materials: 50,
        ..Limits::default()
    };
    let parse = |text: &str| parse_str_with_limits(text, None, &limits);
    // One name over and over is one name.
    let same = format!("{BASE}{}", "usemtl white\n".repeat(10_000));
    parse(&same).unwrap_or_else(|e| panic!("{e}"));
    // More names than a scene may have materials: one of them is unknown.
    let many: String = (0..60).map(|i| format!("usemtl m{i}\n")).collect();
    let e = parse(&format!("{BASE}{many}")).expect_err("60 names");
    assert_eq!(e.line, Some(10 + 49 + 2), "{e}");
    assert!(e.message.contains("more material names"), "{e}");
    // A usemtl no face used still has its name checked, and a face's
    // material error still names its own usemtl line.
    let tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\n";
    let unused = format!("{BASE}{tri}usemtl nope\nusemtl white\nf 1 2 3\n");
    let e = parse(&unused).expect_err("unknown unused");
    assert_eq!(e.line, Some(14), "{e}");
    assert!(e.message.contains("unknown material `nope`"), "{e}");
    let used = format!("{BASE}{tri}usemtl white\nusemtl chrome\nusemtl nope\nf 1 2 3\n");
    let e = parse(&used).expect_err("unknown used");
    assert_eq!(e.line, Some(16), "{e}");
    // A .mtl with more materials than the scene may still have: refused at
    // the first one over, in the .mtl.
    let tmp = tempfile::tempdir().expect("tempdir");
    let mtl: String = (0..60)
        .map(|i| format!("newmtl m{i}\nKd 1 1 1\n"))
        .collect();
    let lib = write(tmp.path(), "many.mtl", &mtl);
    let scene = format!("{BASE}mtllib many.mtl\n");
    let e = parse_str_with_limits(&scene, Some(tmp.path()), &limits).expect_err("too many");
    // BASE has 2 materials: the 49th newmtl is the 51st material.
    assert_eq!(
        (e.line, e.file.as_deref()),
        (Some(2 * 48 + 1), Some(lib.as_path())),
        "{e}"
    );
    assert!(e.message.contains("above the limit of 50"), "{e}");
}

/// The error reported is the earliest line's, however many follow: the
/// validator kept its first hundred in its own order (shapes before
/// portals), so 101 bad spheres after a bad portal hid the portal's line.
/// A position out of range is reported at its `v` line, not at the first
/// face that uses it.
#[test]
fn the_earliest_error_is_reported_at_its_own_line() {
    let spheres = "sphere 0 0 0 -1 white\n".repeat(101);
    let portal = "portal p 0 0 -3 0 0 0 1 nowhere\n";
    let e = err(&format!("{BASE}{portal}{spheres}"));
    assert_eq!(e.line, Some(11), "{e}");
    assert!(e.message.contains("nowhere"), "{e}");
    let far = "v 0 0 0\nv 1e151 0 0\nv 0 1 0\nv 1 0 0\nusemtl white\nf 4 2 3\n";
    assert_err(&format!("{BASE}{far}"), 12, "coordinate 1e151");
    // Divided by its weight, as the reader divides it.
    let weighted = "v 1e100 0 0 1e-60\n";
    assert_err(&format!("{BASE}{weighted}"), 11, "coordinate 1e160");
    ok(&format!(
        "{BASE}v 1e151 0 0 10\nv 0 0 0\nv 0 1 0\nusemtl white\nf 1 2 3\n"
    ));
}

/// Meshes copy the positions their faces use, so three `v` lines used by
/// two objects are six positions: past the limit, the error says so (it
/// said "more than N vertices" of a file with far fewer `v` lines).
#[test]
fn positions_copied_by_each_mesh_count_and_the_error_says_so() {
    let limits = Limits {
        max_vertices: 5,
        ..Limits::default()
    };
    let tri = "v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl white\no a\nf 1 2 3\n";
    let d = parse_str_with_limits(&format!("{BASE}{tri}"), None, &limits)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(d.meshes[0].positions.len(), 3);
    let e = parse_str_with_limits(&format!("{BASE}{tri}o b\nf 1 2 3\n"), None, &limits)
        .expect_err("6 positions");
    assert_eq!(e.line, Some(17), "at `o b`: {e}");
    assert!(
        e.message.contains("more than 5 vertex positions in all")
            && e.message
                .contains("keeps its own copy of the positions its faces use"),
        "{e}"
    );
}

/// Texture coordinates and normals are unused: a face's corners give
/// their positions only, so a flat-shaded export (a normal per face) has
/// the vertices of its positions, not one per distinct v/vt/vn triple,
/// which passed the vertex limit with positions far under it.
#[test]
fn face_normals_and_texture_coordinates_add_no_vertices() {
    let limits = Limits {
        max_vertices: 4,
        ..Limits::default()
    };
    let quad = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 1\nvn 0 0 1\nvn 0 0 -1\n\
                usemtl white\nf 1/1/1 2/2/1 3//1\nf 1//2 3/1/2 4/2/2\nf 4 3/2 2\n";
    let d = parse_str_with_limits(&format!("{BASE}{quad}"), None, &limits)
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(d.meshes[0].positions.len(), 4);
    assert_eq!(d.meshes[0].triangles.len(), 3);
    // The same triangles as without the extra indices.
    let plain = quad
        .replace("1/1/1 2/2/1 3//1", "1 2 3")
        .replace("1//2 3/1/2 4/2/2", "1 3 4")
        .replace("3/2", "3");
    assert_eq!(d, ok(&format!("{BASE}{plain}")));
    // Their indices are still checked.
    assert_err(
        &format!("{BASE}v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl white\nf 1//1 2 3\n"),
        15,
        "normal index 1 is out of range",
    );
}

#[test]
fn mtl_errors_point_into_the_mtl_file() {
    let tmp = tempfile::tempdir().expect("tempdir");
    // tobj itself would panic on a short `Kd`.
    write(tmp.path(), "bad.mtl", "newmtl a\nKd 1 1\n");
    let scene = write(tmp.path(), "s.obj", &format!("{BASE}mtllib bad.mtl\n"));
    let e = load_file(&scene).expect_err("short Kd");
    assert_eq!(e.line, Some(2), "{e}");
    assert_eq!(
        e.file.as_deref(),
        Some(tmp.path().join("bad.mtl").as_path())
    );
    assert!(e.message.contains("missing blue"), "{e}");
    assert!(e.message.contains("line 11"), "{e}");

    // A bright Kd is a validation error, reported at its line in the .mtl
    // (it was reported at the `newmtl` line above it).
    write(
        tmp.path(),
        "bright.mtl",
        "newmtl a\nKd 1 1 1\n\nnewmtl b\nNs 10\nKd 2 2 2\n",
    );
    let scene = write(tmp.path(), "t.obj", &format!("{BASE}mtllib bright.mtl\n"));
    let e = load_file(&scene).expect_err("bright Kd");
    assert_eq!((e.line, e.keyword.as_deref()), (Some(6), Some("Kd")), "{e}");
    assert!(e.message.contains("[0, 1]"), "{e}");
    // The statement the kind came from: the last `Ke` of an emitter, the
    // `Ks` of a mirror; without one, the `newmtl` line.
    for (text, line, keyword) in [
        ("newmtl l\nKd 0.5 0.5 0.5\nKe 1 1 1\nKe -1 0 0\n", 4, "Ke"),
        ("newmtl m\nKs 2 1 1\nKd 0.5 0.5 0.5\n", 2, "Ks"),
    ] {
        write(tmp.path(), "value.mtl", text);
        let scene = write(tmp.path(), "v.obj", &format!("{BASE}mtllib value.mtl\n"));
        let e = load_file(&scene).expect_err(text);
        assert_eq!(
            (e.line, e.keyword.as_deref()),
            (Some(line), Some(keyword)),
            "{text}: {e}"
        );
    }

    // tobj ignores what comes before the first `newmtl`.
    write(
        tmp.path(),
        "early.mtl",
        "# colours\n\nKd 0.5 0.5 0.5\nnewmtl a\n",
    );
    let scene = write(tmp.path(), "w.obj", &format!("{BASE}mtllib early.mtl\n"));
    let e = load_file(&scene).expect_err("Kd before newmtl");
    assert_eq!((e.line, e.keyword.as_deref()), (Some(3), Some("Kd")), "{e}");
    assert!(e.message.contains("before the first `newmtl`"), "{e}");

    // A value past a statement's last is refused, as on a `material` line
    // (it was ignored).
    for (text, line, keyword) in [
        ("newmtl a\nKd 0.5 0.5 0.5 9\n", 2, "Kd"),
        ("newmtl a\nKd 0.5\nNs 10 20\n", 3, "Ns"),
        ("newmtl a\nillum 2 3\n", 2, "illum"),
    ] {
        write(tmp.path(), "extra.mtl", text);
        let scene = write(tmp.path(), "x.obj", &format!("{BASE}mtllib extra.mtl\n"));
        let e = load_file(&scene).expect_err(text);
        assert_eq!(
            (e.line, e.keyword.as_deref()),
            (Some(line), Some(keyword)),
            "{text}: {e}"
        );
        assert!(e.message.contains("unexpected extra argument"), "{e}");
    }

    // A material defined both in the scene and in the .mtl.
    write(tmp.path(), "dup.mtl", "newmtl white\nKd 1 1 1\n");
    let scene = write(tmp.path(), "u.obj", &format!("{BASE}mtllib dup.mtl\n"));
    let e = load_file(&scene).expect_err("duplicate");
    assert!(e.message.contains("duplicate material name `white`"), "{e}");
    assert!(e.message.contains("line 5"), "{e}");
}

#[test]
fn limits_are_enforced_while_parsing() {
    let limits = Limits {
        max_portals: 1,
        ..Limits::default()
    };
    let e = parse_str_with_limits(BASE, None, &limits).expect_err("two portals");
    assert_eq!(e.line, Some(10), "{e}");
    assert!(e.message.contains("more than 1 portals"), "{e}");

    let limits = Limits {
        max_triangles: 2,
        ..Limits::default()
    };
    let text =
        format!("{BASE}v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 2 0\nusemtl white\nf 1 2 3 4 5\n");
    let e = parse_str_with_limits(&text, None, &limits).expect_err("too many triangles");
    assert_eq!(e.line, Some(17), "{e}");

    let limits = Limits {
        max_meshes: 1,
        ..Limits::default()
    };
    let text =
        format!("{BASE}v 0 0 0\nv 1 0 0\nv 1 1 0\nusemtl white\no a\nf 1 2 3\no b\nf 1 2 3\n");
    let e = parse_str_with_limits(&text, None, &limits).expect_err("too many meshes");
    // At the `o` line that starts the mesh past the limit, and before tobj
    // has built any mesh.
    assert_eq!((e.line, e.keyword.as_deref()), (Some(17), Some("o")), "{e}");
    assert!(e.message.contains("more than 1 meshes"), "{e}");

    let limits = Limits {
        max_scene_bytes: 10,
        ..Limits::default()
    };
    let e = parse_str_with_limits(BASE, None, &limits).expect_err("too big");
    assert!(e.message.contains("above the limit"), "{e}");
}

#[test]
fn comments_and_blank_lines() {
    let text = format!(
        "# header\n\n{}  # trailing\n",
        BASE.replace('\n', "  # c\n")
    );
    let d = ok(&text);
    assert_eq!(d, ok(BASE));
}

#[test]
fn json_round_trip_and_errors() {
    let d = ok(BASE);
    let json = serde_json::to_string_pretty(&d).expect("serialize");
    assert_eq!(parse_json(&json).expect("round trip"), d);
    // Every float comes back to the bit: a farm's workers build the scene
    // from its JSON, a local render from the .obj. serde_json's default
    // parser was one ulp off for some numbers (these two, for one).
    let mut exact = d.clone();
    exact.camera.eye = [-242866.86951704838, 9.850868243521303, 0.1 + 0.2];
    let json = serde_json::to_string(&exact).expect("serialize");
    let back = parse_json(&json).expect("round trip");
    assert_eq!(
        back.camera.eye.map(f64::to_bits),
        exact.camera.eye.map(f64::to_bits)
    );
    let mut rng = 0x9e37_79b9_7f4a_7c15_u64;
    for _ in 0..2000 {
        rng = rng
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        // Finite, of any exponent within the scene's limits.
        let x = f64::from_bits(rng >> 1) * if rng & 1 == 0 { 1.0 } else { -1.0 };
        if !(x.is_finite() && x.abs() <= 1e150) {
            continue;
        }
        exact.camera.eye = [x, 2.0, 8.0];
        let json = serde_json::to_string(&exact).expect("serialize");
        let back = parse_json(&json).expect("round trip");
        assert_eq!(back.camera.eye[0].to_bits(), x.to_bits(), "{x:e}");
    }

    let e = parse_json("{\n  \"camera\": {\n    \"eye\": [0, 1]\n  }\n}").expect_err("bad json");
    assert_eq!(e.line, Some(3), "{e}");
    assert!(e.message.contains("column"), "{e}");
    // The line is the error's own field; the message does not repeat it.
    assert!(!e.message.contains("line"), "{e}");

    // Errors name what the scene should hold, not the renderer's Rust types
    // ("expected struct CameraDesc").
    for (text, expected) in [
        ("{\"camera\": null}", "a camera object"),
        ("[]", "a scene object"),
        ("{\"portals\": [3]}", "a portal object"),
    ] {
        let e = parse_json(text).expect_err("bad json");
        assert!(e.message.contains(expected), "{e}");
        assert!(!e.message.contains("Desc"), "{e}");
    }

    let mut bad = d.clone();
    bad.portals[1].link = "nope".into();
    let json = serde_json::to_string(&bad).expect("serialize");
    let e = parse_json(&json).expect_err("invalid");
    assert_eq!(e.keyword.as_deref(), Some("portals[1]"), "{e}");
    assert!(e.message.contains("linked to missing portal `nope`"), "{e}");

    let tmp = tempfile::tempdir().expect("tempdir");
    let p = write(
        tmp.path(),
        "s.JSON",
        &serde_json::to_string(&d).expect("json"),
    );
    assert_eq!(load_file(&p).expect("load json"), d);
}

#[test]
fn every_shipped_scene_loads() {
    let names = [
        "basic",
        "hallway",
        "spiral",
        "aerial",
        "light",
        "light-blocked",
        "spheres",
        "point-light",
    ];
    for name in names {
        let path = scenes_dir().join(format!("{name}.obj"));
        let d = load_file(&path).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(d.defaults.width, Some(320), "{name}");
        assert_eq!(d.defaults.height, Some(240), "{name}");
        assert_eq!(d.defaults.samples, Some(16), "{name}");
        // The subject: two mirror spheres, the smaller red, on a white plane.
        let spheres: Vec<(f64, &str)> = d
            .shapes
            .iter()
            .filter_map(|s| match s {
                ShapeDesc::Sphere {
                    radius, material, ..
                } => Some((*radius, material.as_str())),
                _ => None,
            })
            .collect();
        assert_eq!(spheres.len(), 2, "{name}");
        let small = spheres
            .iter()
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|s| s.1);
        let kind = |m: &str| d.materials.iter().find(|x| x.name == m).map(|x| x.kind);
        assert!(
            matches!(small.and_then(kind), Some(MaterialKind::Mirror { tint }) if tint[0] > tint[1]),
            "{name}: the smaller sphere must be a red-tinted mirror"
        );
        let expected_portals = if name == "spheres" { 0 } else { 2 };
        assert_eq!(d.portals.len(), expected_portals, "{name}");
        let text = std::fs::read_to_string(&path).expect("read");
        assert!(
            text.starts_with("# "),
            "{name}: first line explains the setup"
        );
    }
}

#[test]
fn shipped_portals_face_the_intended_way() {
    let normal = |d: &SceneDesc, n: &str| {
        let p = d.portals.iter().find(|p| p.name == n).expect("portal");
        [
            p.phi.sin() * p.theta.cos(),
            p.phi.sin() * p.theta.sin(),
            p.phi.cos(),
        ]
    };
    let near = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9);
    let load = |n: &str| load_file(&scenes_dir().join(n)).unwrap_or_else(|e| panic!("{e}"));
    let d = load("basic.obj");
    assert!(near(normal(&d, "back"), [0.0, 0.0, 1.0]));
    assert!(near(normal(&d, "top"), [0.0, 0.0, 1.0]));
    let d = load("hallway.obj");
    assert!(near(normal(&d, "near"), [0.0, 0.0, -1.0]));
    let d = load("aerial.obj");
    assert!(near(normal(&d, "down"), [0.0, -1.0, 0.0]));
    for scene in ["light.obj", "light-blocked.obj"] {
        let d = load(scene);
        assert!(near(normal(&d, "sky"), [0.0, 1.0, 0.0]));
        // The ground portal stands beside the spheres and faces them (and a
        // little towards the camera), so the light it passes lights them.
        let n = normal(&d, "ground");
        assert!(
            near(n, [-0.95, 0.0, 0.31]) || (n[0] < -0.9 && n[1].abs() < 1e-9),
            "{scene}: {n:?}"
        );
    }
}

#[test]
fn non_utf8_file_reports_its_line() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let p = tmp.path().join("bad.obj");
    let mut bytes = BASE.as_bytes().to_vec();
    bytes.extend_from_slice(b"sphere 0 0 0 1 \xff\n");
    std::fs::write(&p, bytes).expect("write");
    let e = load_file(&p).expect_err("not utf-8");
    assert_eq!(e.line, Some(11), "{e}");
}

/// Lines worth mutating into: valid, broken, and hostile ones.
fn line_strategy() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("v 0 0 0".to_owned()),
        Just("v 1 0 0 2".to_owned()),
        Just("vt 0 1".to_owned()),
        Just("vn 0 1 0".to_owned()),
        Just("usemtl white".to_owned()),
        Just("usemtl".to_owned()),
        Just("f 1 2 3".to_owned()),
        Just("f -1 -2 -3 -4".to_owned()),
        Just("f 1/1/1 2//1 3/1".to_owned()),
        Just("f 1/2/3/4 1 1".to_owned()),
        Just("o thing".to_owned()),
        Just("g".to_owned()),
        Just("mtllib x.mtl".to_owned()),
        Just("portal c 0 0 0 0 0 0 1 a".to_owned()),
        Just("camera 0 0 0 0 0 0 0 0 0 0".to_owned()),
        Just("quad 0 0 0 1 0 0 0 1 0 white".to_owned()),
        Just("material white emissive 1 1 1".to_owned()),
        "[a-z]{1,8}( [-0-9.eEnaif/]{1,6}){0,12}",
        "\\PC{0,40}",
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    /// Mutated scenes never panic; every error has a line, except the one
    /// whole-file error (no camera).
    #[test]
    fn mutated_scenes_never_panic(
        edits in proptest::collection::vec((0usize..16, 0u8..4, line_strategy()), 0..6)
    ) {
        let mut lines: Vec<String> = BASE.lines().map(str::to_owned).collect();
        for (at, op, new) in edits {
            let i = at % (lines.len() + 1);
            match op {
                0 => lines.insert(i, new),
                1 if i < lines.len() => { lines.remove(i); }
                2 if i < lines.len() => lines[i] = new,
                _ => {
                    // Damage one token of an existing line.
                    if let Some(l) = lines.get_mut(i) {
                        let mut toks: Vec<String> = l.split_whitespace().map(str::to_owned).collect();
                        if !toks.is_empty() {
                            let k = new.len() % toks.len();
                            toks[k] = new.split_whitespace().next().unwrap_or("").to_owned();
                        }
                        *l = toks.join(" ");
                    }
                }
            }
        }
        let text = lines.join("\n");
        match parse_str(&text, None) {
            Ok(_) => {}
            Err(e) => {
                let whole = e.message.starts_with("missing camera");
                prop_assert!(e.line.is_some() || whole, "no line in `{}` for:\n{}", e, text);
                let n = u32::try_from(lines.len()).unwrap_or(u32::MAX);
                prop_assert!(e.line.is_none_or(|l| l >= 1 && l <= n), "line out of file: {}", e);
            }
        }
    }

    /// Arbitrary text never panics either.
    #[test]
    fn arbitrary_text_never_panics(text in "\\PC{0,400}") {
        let _ = parse_str(&text, None);
        let _ = parse_json(&text);
    }
}

/// Mesh vertices keep every digit of f64, as the other shapes do: read in
/// f32 (tobj's default), a millimetre triangle 1e5 from the origin
/// collapsed to a line and rendered as nothing, with no error.
#[test]
fn mesh_vertices_far_from_the_origin_keep_their_digits() {
    let d = ok(&format!(
        "{BASE}v 100000.001 0 0\nv 100000.002 0 0\nv 100000.001 0.001 0\nusemtl white\nf 1 2 3\n"
    ));
    assert_eq!(
        d.meshes[0].positions,
        [
            [100000.001, 0.0, 0.0],
            [100000.002, 0.0, 0.0],
            [100000.001, 0.001, 0.0]
        ]
    );
}

/// Errors show at most a few dozen characters of each piece of input they
/// quote, and show control characters escaped: a 20-million-character
/// keyword was echoed whole, twice, and a NUL in a name printed raw.
#[test]
fn errors_quote_input_briefly_and_visibly() {
    let long = "x".repeat(20_000_000);
    let e = err(&format!("{BASE}{long} 1\n"));
    let shown = e.to_string();
    assert!(shown.len() < 400, "{} bytes shown", shown.len());
    assert!(shown.contains("20000000 characters"), "{shown}");
    assert_eq!(e.line, Some(11));
    // Backticks of the input's own are counted too.
    let ticks = "`".repeat(1_000_000);
    let e = err(&format!("{BASE}{ticks} 1\n"));
    assert!(
        e.to_string().len() < 4400,
        "{} bytes shown",
        e.to_string().len()
    );
    let e = err(&format!("{BASE}sphere 0 1 0  1 white\u{0}\n"));
    let shown = e.to_string();
    assert!(shown.contains("`white\\u{0}`"), "{shown}");
    assert!(!shown.contains('\u{0}'), "{shown}");
}

/// A face corner has at most three parts, and only `v//vn` leaves one
/// empty (`1/`, `1//` and `1/1/` were taken). One of four is refused, and so
/// is one of 100 000 slashes, quoted cut short; the parts of such a corner
/// were all collected before they were counted, 16 bytes a slash: 4.3 GB
/// for a 256 MiB scene sent over HTTP.
#[test]
fn a_face_corner_of_more_than_three_parts_is_refused() {
    let tri = format!("{BASE}v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\n");
    // Nor may a part be empty, but the texture coordinate of `v//vn`.
    for corner in [
        "1/1/1/1".to_string(),
        format!("1{}", "/".repeat(100_000)),
        "1/".into(),
        "1//".into(),
        "1/1/".into(),
    ] {
        let e = assert_err(&format!("{tri}f 1 2 {corner}\n"), 15, "corner 3 `1/");
        assert!(
            e.message.contains("expected v, v/vt, v//vn or v/vt/vn"),
            "{e}"
        );
        assert!(e.to_string().len() < 300, "{e}");
    }
}

/// A smoothing-group line is ignored but still read: one whole number or
/// `off` (`s foo bar` was taken without a word).
#[test]
fn a_smoothing_group_is_a_number_or_off() {
    for s in ["s 1", "s 0", "s off", "s 12  # a comment"] {
        ok(&format!("{BASE}{s}\n"));
    }
    assert_err(
        &format!("{BASE}s foo\n"),
        11,
        "expected `off` or a whole number",
    );
    assert_err(
        &format!("{BASE}s -1\n"),
        11,
        "expected `off` or a whole number",
    );
    assert_err(&format!("{BASE}s 1 2\n"), 11, "unexpected extra argument");
    assert_err(&format!("{BASE}s\n"), 11, "missing smoothing group");
}
