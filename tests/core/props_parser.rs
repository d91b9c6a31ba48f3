//! Hostile input to the scene parsers (issue 6), bounded so it runs in
//! `cargo test`: random and mutated scene files never panic, never allocate
//! without bound (a huge count is rejected by the limits, on its line), and
//! always end in a model that validates and builds, or in an error that
//! names its line when the fault is on a line. The unbounded version is the
//! cargo-fuzz target in `fuzz/`.
//!
//! The number of inputs tried is printed (`--nocapture`).

use std::cell::Cell;
use std::path::Path;

use portalfarm::scene::Scene;
use portalfarm::scene::parse::{self, SceneError};
use portalfarm::scene::validate::{Limits, validate_with};
use proptest::prelude::*;
use proptest::test_runner::{Config, TestCaseError, TestRunner};

/// Every scene file shipped in the repository: the seeds for mutation.
fn seeds() -> Vec<String> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut out = Vec::new();
    for dir in ["scenes", "scenes/hard"] {
        let Ok(rd) = std::fs::read_dir(root.join(dir)) else {
            continue;
        };
        let mut paths: Vec<_> = rd
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "obj"))
            .collect();
        paths.sort();
        for p in paths {
            if let Ok(t) = std::fs::read_to_string(&p) {
                out.push(t);
            }
        }
    }
    assert!(out.len() >= 8, "scene seeds missing");
    out
}

/// Tokens that have broken parsers before: huge and tiny numbers,
/// non-finite spellings, overflowing integers, names, junk.
const HOSTILE: &[&str] = &[
    "nan",
    "NaN",
    "inf",
    "-inf",
    "infinity",
    "1e308",
    "1e309",
    "-1e308",
    "5e-324",
    "0",
    "-0",
    "-1",
    "1",
    "4000000000",
    "4294967296",
    "18446744073709551616",
    "100000",
    "16385",
    "99999999999999999999999999",
    "0x10",
    "1,5",
    "",
    "#",
    "/",
    "//",
    "1/2/3",
    "-2147483649",
    "é",
    "\u{0}",
    "\u{feff}",
    "ｖ",
    "../etc/passwd",
    "/dev/zero",
    "a_very_long_name_aaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaaa",
];

const KEYWORDS: &[&str] = &[
    "camera",
    "resolution",
    "samples",
    "background",
    "material",
    "sphere",
    "plane",
    "quad",
    "disc",
    "pointlight",
    "portal",
    "v",
    "vt",
    "vn",
    "f",
    "o",
    "g",
    "s",
    "usemtl",
    "mtllib",
    "l",
    "p",
    "newmtl",
    "diffuse",
    "mirror",
    "glossy",
    "emissive",
];

fn token() -> impl Strategy<Value = String> {
    prop_oneof![
        3 => prop::sample::select(HOSTILE).prop_map(str::to_owned),
        3 => (-1e6..1e6f64).prop_map(|x| format!("{x}")),
        2 => (-20i64..20).prop_map(|x| x.to_string()),
        2 => prop::sample::select(KEYWORDS).prop_map(str::to_owned),
        1 => "[a-z]{1,8}",
        1 => any::<String>().prop_map(|s| s.chars().take(12).collect()),
    ]
}

fn random_line() -> impl Strategy<Value = String> {
    (
        prop::sample::select(KEYWORDS),
        prop::collection::vec(token(), 0..14),
    )
        .prop_map(|(k, toks)| format!("{k} {}", toks.join(" ")))
}

#[derive(Debug, Clone)]
enum Mutation {
    Delete(usize),
    Duplicate(usize),
    Swap(usize, usize),
    ReplaceToken(usize, usize, String),
    Insert(usize, String),
    Truncate(usize),
    FlipByte(usize, u8),
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let ix = any::<usize>();
    prop_oneof![
        1 => ix.prop_map(Mutation::Delete),
        1 => ix.prop_map(Mutation::Duplicate),
        1 => (ix, ix).prop_map(|(a, b)| Mutation::Swap(a, b)),
        4 => (ix, ix, token()).prop_map(|(a, b, t)| Mutation::ReplaceToken(a, b, t)),
        3 => (ix, random_line()).prop_map(|(a, l)| Mutation::Insert(a, l)),
        1 => ix.prop_map(Mutation::Truncate),
        1 => (ix, any::<u8>()).prop_map(|(a, b)| Mutation::FlipByte(a, b)),
    ]
}

fn apply(text: &str, muts: &[Mutation]) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_owned).collect();
    for m in muts {
        let n = lines.len().max(1);
        match m {
            Mutation::Delete(i) if !lines.is_empty() => {
                lines.remove(i % n);
            }
            Mutation::Duplicate(i) if !lines.is_empty() => {
                let l = lines[i % n].clone();
                lines.insert(i % n, l);
            }
            Mutation::Swap(a, b) if !lines.is_empty() => lines.swap(a % n, b % n),
            Mutation::ReplaceToken(i, j, t) if !lines.is_empty() => {
                let mut toks: Vec<String> =
                    lines[i % n].split_whitespace().map(str::to_owned).collect();
                if toks.is_empty() {
                    toks.push(t.clone());
                } else {
                    let k = j % toks.len();
                    toks[k] = t.clone();
                }
                lines[i % n] = toks.join(" ");
            }
            Mutation::Insert(i, l) => lines.insert(i % (lines.len() + 1), l.clone()),
            Mutation::Truncate(i) => {
                let s = lines.join("\n");
                let mut cut = i % (s.len() + 1);
                while !s.is_char_boundary(cut) {
                    cut -= 1;
                }
                lines = s[..cut].lines().map(str::to_owned).collect();
            }
            Mutation::FlipByte(i, b) => {
                let mut bytes = lines.join("\n").into_bytes();
                if !bytes.is_empty() {
                    let k = i % bytes.len();
                    bytes[k] = *b;
                }
                let s = String::from_utf8_lossy(&bytes).into_owned();
                lines = s.lines().map(str::to_owned).collect();
            }
            _ => {}
        }
    }
    lines.join("\n")
}

/// Errors that are about the scene as a whole, not a line (FORMAT.md:
/// "Only 'missing camera' and 'file too large' have no line").
fn whole_scene_error(e: &SceneError) -> bool {
    e.message.contains("camera") || e.message.contains("bytes")
}

/// The contract for any text: a model that validates and builds, or an
/// error with a line (inside the text) unless it is about the whole scene.
fn check_outcome(text: &str) -> Result<bool, TestCaseError> {
    let lines = text.lines().count() as u32;
    match parse::parse_str(text, None) {
        Ok(desc) => {
            let limits = Limits::default();
            if let Err(e) = validate_with(&desc, &limits) {
                return Err(TestCaseError::fail(format!(
                    "parsed but does not validate: {e}\n{text}"
                )));
            }
            if let (Some(w), Some(h)) = (desc.defaults.width, desc.defaults.height) {
                prop_assert!(u64::from(w) * u64::from(h) <= limits.max_pixels);
            }
            if let Some(s) = desc.defaults.samples {
                prop_assert!(s <= limits.max_samples);
            }
            if let Err(e) = Scene::build(&desc) {
                // Validation must catch whatever `Scene::build` refuses
                // (such as a vector whose length over- or underflows, see
                // `extreme_vectors_are_rejected_on_their_line`): build's
                // errors carry no line.
                return Err(TestCaseError::fail(format!(
                    "parsed and validated but does not build: {e}\n{text}"
                )));
            }
            Ok(true)
        }
        Err(e) => {
            prop_assert!(!e.message.is_empty());
            match e.line {
                Some(l) => prop_assert!(
                    l >= 1 && l <= lines.max(1),
                    "error line {l} outside the text ({lines} lines): {e}"
                ),
                None => prop_assert!(
                    whole_scene_error(&e),
                    "error without a line: {e}\n--- text ---\n{text}"
                ),
            }
            Ok(false)
        }
    }
}

/// Whether JSON scene `text` parsed; one that parsed must validate and
/// build (JSON errors name a path, not a line).
fn json_outcome(text: &str) -> Result<bool, TestCaseError> {
    let Ok(desc) = parse::parse_json(text) else {
        return Ok(false);
    };
    prop_assert!(validate_with(&desc, &Limits::default()).is_ok());
    if let Err(e) = Scene::build(&desc) {
        return Err(TestCaseError::fail(format!(
            "JSON model validates but does not build: {e}\n{text}"
        )));
    }
    Ok(true)
}

fn runner(cases: u32) -> TestRunner {
    TestRunner::new(Config {
        cases,
        failure_persistence: None,
        max_shrink_iters: 2000,
        ..Config::default()
    })
}

#[test]
fn mutated_scene_files_end_in_a_model_or_a_located_error() {
    let seeds = seeds();
    let (tried, ok) = (Cell::new(0u64), Cell::new(0u64));
    let strategy = (0..seeds.len(), prop::collection::vec(mutation(), 1..6));
    runner(3000)
        .run(&strategy, |(k, muts)| {
            tried.set(tried.get() + 1);
            let text = apply(&seeds[k], &muts);
            if check_outcome(&text)? {
                ok.set(ok.get() + 1);
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
    eprintln!(
        "props_parser: {} mutated scene files from {} seeds: {} parsed to a model, {} rejected with a located error",
        tried.get(),
        seeds.len(),
        ok.get(),
        tried.get() - ok.get()
    );
    // The half that checks what parses must not go vacuous as mutations or
    // seeds change: about 14 % parse, so a twentieth is 14 standard
    // deviations below that share.
    assert!(
        ok.get() * 20 >= tried.get(),
        "only {} of {} mutated files parsed",
        ok.get(),
        tried.get()
    );
}

#[test]
fn random_scene_text_ends_in_a_model_or_a_located_error() {
    let tried = Cell::new(0u64);
    let strategy = (prop::collection::vec(random_line(), 0..30), any::<bool>());
    runner(3000)
        .run(&strategy, |(lines, with_camera)| {
            tried.set(tried.get() + 1);
            let mut text = lines.join("\n");
            if with_camera {
                text = format!("camera 0 1 5  0 0 0  0 1 0  40\n{text}");
            }
            check_outcome(&text)?;
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
    eprintln!("props_parser: {} random scene texts", tried.get());
}

#[test]
fn mutated_json_scenes_end_in_a_model_or_an_error() {
    let seeds: Vec<String> = seeds()
        .iter()
        .filter_map(|t| parse::parse_str(t, None).ok())
        .map(|d| serde_json::to_string(&d).expect("json"))
        .collect();
    let (tried, ok) = (Cell::new(0u64), Cell::new(0u64));
    let strategy = (
        0..seeds.len(),
        prop::collection::vec((any::<usize>(), any::<u8>(), token()), 1..4),
    );
    runner(1500)
        .run(&strategy, |(k, edits)| {
            tried.set(tried.get() + 1);
            let mut s = seeds[k].clone();
            for (at, byte, tok) in edits {
                let mut cut = at % (s.len() + 1);
                while !s.is_char_boundary(cut) {
                    cut -= 1;
                }
                if byte % 2 == 0 {
                    s.insert_str(cut, &tok);
                } else {
                    let mut end = (cut + usize::from(byte % 7)).min(s.len());
                    while !s.is_char_boundary(end) {
                        end += 1;
                    }
                    s.replace_range(cut..end, &tok);
                }
            }
            if json_outcome(&s)? {
                ok.set(ok.get() + 1);
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
    eprintln!(
        "props_parser: {} mutated JSON scenes, {} parsed to a model",
        tried.get(),
        ok.get()
    );
}

/// The `k`-th number (in document order, counted modulo their number) of
/// `v` replaced by `to`; `false` if `v` has none.
fn replace_number(v: &mut serde_json::Value, k: usize, to: &serde_json::Value) -> bool {
    fn count(v: &serde_json::Value) -> usize {
        match v {
            serde_json::Value::Number(_) => 1,
            serde_json::Value::Array(a) => a.iter().map(count).sum(),
            serde_json::Value::Object(o) => o.values().map(count).sum(),
            _ => 0,
        }
    }
    /// Replaces the `left`-th number from here; counts down past others.
    fn nth(v: &mut serde_json::Value, left: &mut usize, to: &serde_json::Value) -> bool {
        match v {
            serde_json::Value::Number(_) if *left == 0 => {
                *v = to.clone();
                true
            }
            serde_json::Value::Number(_) => {
                *left -= 1;
                false
            }
            serde_json::Value::Array(a) => a.iter_mut().any(|x| nth(x, left, to)),
            serde_json::Value::Object(o) => o.values_mut().any(|x| nth(x, left, to)),
            _ => false,
        }
    }
    let n = count(v);
    n > 0 && nth(v, &mut (k % n), to)
}

/// JSON scenes that stay JSON, each with a few of its numbers made
/// extreme (zero, negative, subnormal, past f64's squares or u32, a
/// fraction where a count goes): every one that parses validates and
/// builds. (Byte edits, above, leave 1 % of the scenes parseable.)
#[test]
fn json_scenes_with_extreme_numbers_end_in_a_model_or_an_error() {
    let seeds: Vec<serde_json::Value> = seeds()
        .iter()
        .filter_map(|t| parse::parse_str(t, None).ok())
        .map(|d| serde_json::to_value(&d).expect("json"))
        .collect();
    let extremes: Vec<serde_json::Value> = [
        "0",
        "-0.0",
        "-1",
        "0.5",
        "3",
        "1e-320",
        "1e-160",
        "1e160",
        "1e300",
        "-1e300",
        "1.7976931348623157e308",
        "4294967296",
        "65536",
        "1e20",
        "-2147483649",
    ]
    .iter()
    .map(|t| serde_json::from_str(t).expect("a number"))
    .collect();
    let (tried, ok) = (Cell::new(0u64), Cell::new(0u64));
    let strategy = (
        0..seeds.len(),
        prop::collection::vec((any::<usize>(), 0..extremes.len()), 1..3),
    );
    runner(1500)
        .run(&strategy, |(k, edits)| {
            tried.set(tried.get() + 1);
            let mut v = seeds[k].clone();
            for (at, x) in edits {
                prop_assert!(replace_number(&mut v, at, &extremes[x]));
            }
            if json_outcome(&v.to_string())? {
                ok.set(ok.get() + 1);
            }
            Ok(())
        })
        .unwrap_or_else(|e| panic!("{e}"));
    eprintln!(
        "props_parser: {} JSON scenes with extreme numbers, {} parsed to a model",
        tried.get(),
        ok.get()
    );
    // About half parse (the rest are refused): a quarter is far below
    // that share, and keeps the check from going vacuous.
    assert!(
        ok.get() * 4 >= tried.get(),
        "only {} of {} parsed",
        ok.get(),
        tried.get()
    );
}

/// Every count a scene can make large is capped, and the error is on the
/// offending line (so nothing of that size is ever allocated).
#[test]
fn huge_counts_are_rejected_on_their_line() {
    let camera = "camera 0 1 5  0 0 0  0 1 0  40\n";
    let cases = [
        "resolution 100000 100000",
        "resolution 16384 16384",
        "resolution 4294967296 1",
        "resolution 0 10",
        "samples 4000000000",
        "samples 1048577",
        "samples 0",
        "samples 18446744073709551616",
    ];
    for line in cases {
        let text = format!("{camera}{line}\n");
        let e = parse::parse_str(&text, None).expect_err(line);
        assert_eq!(e.line, Some(2), "`{line}`: {e}");
    }
    // Counted items stop at the first line past the limit.
    let limits = Limits {
        max_vertices: 100,
        max_triangles: 50,
        max_portals: 4,
        max_primitives: 10,
        max_point_lights: 3,
        max_materials: 5,
        ..Limits::default()
    };
    let head = "camera 0 1 5  0 0 0  0 1 0  40\nmaterial m diffuse 0.5 0.5 0.5\n";
    let rep = |line: &str, n: usize| -> String {
        let mut t = head.to_owned();
        for i in 0..n {
            t.push_str(&line.replace("{i}", &i.to_string()));
            t.push('\n');
        }
        t
    };
    let mut tris = head.to_owned();
    tris.push_str("v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl m\n");
    for _ in 0..60 {
        tris.push_str("f 1 2 3\n");
    }
    let many_corners = format!(
        "{head}{}usemtl m\nf {}\n",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\n",
        "1 2 3 ".repeat(30)
    );
    let counted = [
        ("vertices", rep("v {i} 0 0", 200)),
        ("triangles", tris),
        ("one face with many corners", many_corners),
        ("primitives", rep("sphere {i} 0 0 1 m", 20)),
        ("point lights", rep("pointlight {i} 1 1 1 1 1", 10)),
        ("materials", rep("material m{i} diffuse 0.5 0.5 0.5", 10)),
        // Linked in pairs (p0 with p1, ...), so only the count is wrong.
        (
            "portals",
            (0..10).fold(head.to_owned(), |t, i| {
                t + &format!("portal p{i} {i} 0 0 0 0 0 1 p{}\n", i ^ 1)
            }),
        ),
    ];
    // The first line past each limit: the head's 2 lines, then the 101st
    // vertex, the 51st triangle (after 3 vertices and `usemtl`), the face
    // of 88 triangles, the 11th sphere, the 4th point light, the 6th
    // material (the head has one) and the 5th portal.
    let first_past = [103, 57, 7, 13, 6, 7, 7];
    for ((what, text), want) in counted.into_iter().zip(first_past) {
        let e = parse::parse_str_with_limits(&text, None, &limits).expect_err(what);
        assert_eq!(e.line, Some(want), "{what}: {e}");
        assert!(e.message.contains("limit"), "{what}: {e}");
    }
    // The scene-text cap itself.
    let small = Limits {
        max_scene_bytes: 64,
        ..Limits::default()
    };
    let e = parse::parse_str_with_limits(&"#".repeat(65), None, &small).expect_err("too large");
    assert!(e.line.is_none() && whole_scene_error(&e), "{e}");
    eprintln!(
        "props_parser: {} huge-count lines and {} capped item kinds rejected on their line",
        cases.len(),
        counted_len()
    );
}

fn counted_len() -> usize {
    7
}

/// Minimal repros: finite vectors whose length over- or underflows in f64
/// pass the parser and `validate`, then `Scene::build` rejects them with no
/// line ("shape #1 has a non-finite or non-positive size", "the camera is
/// degenerate"). They should be errors on their line (or be built).
#[test]
fn extreme_vectors_are_rejected_on_their_line() {
    let head = "camera 0 1 5  0 0 0  0 1 0  40\nmaterial m diffuse 0.5 0.5 0.5\n";
    let mut bad = Vec::new();
    for line in [
        "plane 0 0 0  1e308 1 0 m",
        "plane 0 0 0  1e-320 0 0 m",
        "disc 0 0 0  1e308 1 0 1 m",
        "quad 0 0 0  1e200 0 0  0 1e200 0 m",
        "quad 0 0 0  1e-200 0 0  0 1e-200 0 m",
    ] {
        let text = format!("{head}{line}\n");
        match parse::parse_str(&text, None) {
            Err(e) if e.line == Some(3) => {}
            Err(e) => bad.push(format!("`{line}`: error not on line 3: {e}")),
            Ok(d) => {
                if let Err(e) = Scene::build(&d) {
                    bad.push(format!("`{line}`: parses, then build fails: {e}"));
                }
            }
        }
    }
    let text = "material m diffuse 0.5 0.5 0.5\ncamera 0 1 5  0 0 0  0 1e308 0  40\n";
    if let Ok(d) = parse::parse_str(text, None)
        && let Err(e) = Scene::build(&d)
    {
        bad.push(format!("camera up 1e308: parses, then build fails: {e}"));
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

/// Inputs the cargo-fuzz target `parse_scene` found (minimised with
/// `cargo fuzz tmin`), each checked against the same contract as the fuzz
/// target: a model that validates, or an error whose line is in the text.
const FUZZ_FOUND: &[(&str, &str)] = &[
    // serde_json puts an error at the end of a text ending in a newline on
    // the line after the last one.
    ("json error at the end, after a newline", "{\n"),
    (
        "json error at the end, after blank lines",
        "{\"camera\":\n\n\n",
    ),
];

#[test]
fn inputs_the_fuzzer_found_end_in_a_model_or_a_located_error() {
    for (what, text) in FUZZ_FOUND {
        let lines = text.lines().count().max(1);
        let outcome = if text.trim_start().starts_with('{') {
            parse::parse_json(text)
        } else {
            parse::parse_str(text, None)
        };
        match outcome {
            Ok(desc) => assert!(
                validate_with(&desc, &Limits::default()).is_ok(),
                "{what}: parsed but does not validate"
            ),
            Err(e) => {
                if let Some(l) = e.line {
                    assert!(
                        l >= 1 && l as usize <= lines,
                        "{what}: error line {l} outside the text ({lines} lines): {e}"
                    );
                }
            }
        }
    }
    eprintln!("props_parser: {} fuzzer-found inputs", FUZZ_FOUND.len());
}
