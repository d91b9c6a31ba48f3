//! Fuzz target: the `.obj`-extended and JSON scene parsers.
//!
//! Contract (issue 6): any input ends in a model that validates and builds,
//! or in an error; an error is on a line of the input unless it is about the
//! whole scene (missing camera, too large). Panics, aborts, timeouts and
//! out-of-memory are all findings.
//!
//! Run (stable toolchain; `RUSTC_BOOTSTRAP=1` lets it take cargo-fuzz's
//! nightly flags): `cd fuzz && RUSTC_BOOTSTRAP=1 cargo fuzz run parse_scene
//! corpus/parse_scene seeds/parse_scene ../scenes ../scenes/hard --
//! -max_len=65536 -rss_limit_mb=2048` (`seeds/parse_scene` holds the scenes
//! as JSON, for the JSON front end).
#![no_main]

use libfuzzer_sys::fuzz_target;
use portalfarm::scene::Scene;
use portalfarm::scene::parse;
use portalfarm::scene::validate::{Limits, validate_with};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    // Tight limits so the fuzzer explores the caps, not the allocator.
    let limits = Limits {
        max_vertices: 10_000,
        max_triangles: 10_000,
        max_primitives: 1_000,
        ..Limits::default()
    };
    let lines = text.lines().count() as u32;
    let outcome = if text.trim_start().starts_with('{') {
        parse::parse_json_with_limits(text, &limits)
    } else {
        parse::parse_str_with_limits(text, None, &limits)
    };
    match outcome {
        Ok(desc) => {
            if let Err(e) = validate_with(&desc, &limits) {
                panic!("parsed but does not validate: {e}");
            }
            if desc.portals.len() <= 8 && desc.shapes.len() + desc.meshes.len() <= 200 {
                if let Err(e) = Scene::build(&desc) {
                    panic!("valid model does not build: {e}");
                }
            }
        }
        Err(e) => {
            if let Some(l) = e.line {
                assert!(l >= 1 && l <= lines.max(1), "line {l} of {lines}: {e}");
            }
        }
    }
});
