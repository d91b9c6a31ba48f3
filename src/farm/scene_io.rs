//! The farm's view of scenes: parse submitted text, hash the description,
//! and build it for rendering. One place, so the coordinator and the worker
//! agree on the content hash byte for byte.

use crate::scene::{Scene, SceneDesc, parse};

/// A scene that does not parse or build, with the line at fault if known.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SceneProblem {
    pub message: String,
    pub line: Option<u32>,
}

/// Parses scene text in the `.obj`-extended format (a JSON description is
/// accepted too when the text is a JSON object). External files (`mtllib`)
/// are refused: a scene received over the network must be self-contained.
pub fn parse_scene(text: &str) -> Result<SceneDesc, SceneProblem> {
    parse_scene_with_limits(text, &crate::scene::validate::Limits::default())
}

/// [`parse_scene`] with explicit limits.
pub fn parse_scene_with_limits(
    text: &str,
    limits: &crate::scene::validate::Limits,
) -> Result<SceneDesc, SceneProblem> {
    // Both parsers skip a byte order mark, so it must not hide the JSON's
    // brace either.
    let r = if parse::strip_bom(text).trim_start().starts_with('{') {
        parse::parse_json_with_limits(text, limits)
    } else {
        parse::parse_str_with_limits(text, None, limits)
    };
    r.map_err(|e| SceneProblem {
        line: e.line,
        message: e.to_string(),
    })
}

/// Canonical bytes of a description: what the content hash covers and what
/// workers fetch.
pub fn canonical_json(desc: &SceneDesc) -> Vec<u8> {
    // Serializing plain data to a Vec cannot fail.
    serde_json::to_vec(desc).unwrap_or_default()
}

/// The description in canonical JSON fetched from a coordinator (at most
/// `max_bytes` of it), read as a submitted JSON scene is: its counts
/// bounded while it is read, then validated. The hash proves only that the
/// bytes are the ones the coordinator named. The byte limit is the
/// caller's: a text within the scene limit may have a longer canonical
/// JSON.
pub fn parse_canonical(bytes: &[u8], max_bytes: usize) -> Result<SceneDesc, SceneProblem> {
    let text = std::str::from_utf8(bytes).map_err(|e| SceneProblem {
        message: format!("scene is not UTF-8: {e}"),
        line: None,
    })?;
    let limits = crate::scene::validate::Limits {
        max_scene_bytes: max_bytes,
        ..Default::default()
    };
    parse::parse_json_with_limits(text, &limits).map_err(|e| SceneProblem {
        line: e.line,
        message: e.to_string(),
    })
}

/// blake3 hex of the description's canonical JSON.
pub fn scene_hash(desc: &SceneDesc) -> String {
    hash_bytes(&canonical_json(desc))
}

pub fn hash_bytes(bytes: &[u8]) -> String {
    blake3::hash(bytes).to_hex().to_string()
}

/// Builds a traceable scene.
pub fn build_scene(desc: &SceneDesc) -> Result<Scene, SceneProblem> {
    Scene::build(desc).map_err(|e| SceneProblem {
        message: e.to_string(),
        line: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same scene as `.obj` text and as JSON, with and without a byte
    /// order mark, parses to one description (a JSON file with a mark
    /// went to the `.obj` parser: "unknown keyword `{`").
    #[test]
    fn either_format_parses_with_a_byte_order_mark() {
        let text =
            "camera 0 1 5 0 1 0 0 1 0 45\nmaterial w diffuse 0.8 0.8 0.8\nsphere 0 1 0 1 w\n";
        let desc = parse_scene(text).expect("obj");
        let json = String::from_utf8(canonical_json(&desc)).expect("utf-8");
        for t in [
            format!("\u{feff}{text}"),
            json.clone(),
            format!("\u{feff}{json}"),
            format!("\u{feff} \n{json}"),
        ] {
            let d = parse_scene(&t);
            assert_eq!(d.as_ref().ok(), Some(&desc), "{t:?}: {d:?}");
        }
    }

    /// What a coordinator serves of every bundled scene reads back on a
    /// worker as the same description, so the two sides agree on them.
    #[test]
    fn every_bundled_scene_s_canonical_json_reads_back() {
        for (name, text) in crate::farm::scenes::BUNDLED {
            let desc = parse_scene(text).expect(name);
            let json = canonical_json(&desc);
            let back = parse_canonical(&json, json.len());
            assert_eq!(back.as_ref().ok(), Some(&desc), "{name}: {back:?}");
        }
    }

    /// A scene's canonical JSON is a small multiple of its text, whatever
    /// its material names: with a name per triangle, one 200-byte name on
    /// 20 000 triangles of a 40 kB fan made 4.3 MB (107 times the text),
    /// and a 4 MB one half a gigabyte held with its job.
    #[test]
    fn canonical_json_does_not_repeat_material_names_per_triangle() {
        let name = "m".repeat(200);
        let fan = " 2 3".repeat(10_000);
        let text = format!(
            "camera 0 0 5  0 0 0  0 1 0  40\nmaterial {name} diffuse 0.5 0.5 0.5\n\
             v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl {name}\nf 1{fan}\n"
        );
        let desc = parse_scene(&text).expect("scene");
        assert_eq!(desc.meshes[0].triangles.len(), 19_999);
        let json = canonical_json(&desc);
        assert!(
            json.len() <= 8 * text.len(),
            "{} bytes of JSON for {} of text",
            json.len(),
            text.len()
        );
        let back = parse_canonical(&json, json.len());
        assert_eq!(back.as_ref().ok(), Some(&desc), "{back:?}");
    }

    /// Canonical JSON that does not validate is refused, though it builds
    /// (the build takes a negative background radiance), and so is one
    /// past its byte limit.
    #[test]
    fn canonical_json_is_validated_and_bounded() {
        let mut desc = parse_scene(crate::farm::scenes::BUNDLED[0].1).expect("scene");
        let background = desc.background;
        desc.background = [-1.0, 0.0, 0.0];
        assert!(build_scene(&desc).is_ok());
        let json = canonical_json(&desc);
        let r = parse_canonical(&json, json.len());
        assert!(
            r.as_ref().is_err_and(|p| p.message.contains("background")),
            "{r:?}"
        );
        desc.background = background;
        let json = canonical_json(&desc);
        assert!(parse_canonical(&json, json.len()).is_ok());
        assert!(parse_canonical(&json, json.len() - 1).is_err());
        assert!(parse_canonical(b"{\xff}", 8).is_err());
    }
}
