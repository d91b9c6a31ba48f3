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
    let r = if text.trim_start().starts_with('{') {
        parse::parse_json(text)
    } else {
        parse::parse_str(text, None)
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
