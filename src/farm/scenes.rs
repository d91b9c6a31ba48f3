//! The scenes shipped in `scenes/`, embedded at compile time so the
//! dashboard can offer them (`GET /v1/scenes`) wherever the binary runs.

/// `(name, text)` of every bundled scene, by name.
pub const BUNDLED: &[(&str, &str)] = &[
    ("aerial", include_str!("../../scenes/aerial.obj")),
    ("basic", include_str!("../../scenes/basic.obj")),
    ("hallway", include_str!("../../scenes/hallway.obj")),
    ("light", include_str!("../../scenes/light.obj")),
    (
        "light-blocked",
        include_str!("../../scenes/light-blocked.obj"),
    ),
    ("point-light", include_str!("../../scenes/point-light.obj")),
    ("spheres", include_str!("../../scenes/spheres.obj")),
    ("spiral", include_str!("../../scenes/spiral.obj")),
];

/// A scene's one-line description: its first comment line.
pub fn description(text: &str) -> String {
    text.lines()
        .map(str::trim)
        .find_map(|l| l.strip_prefix('#'))
        .map(|l| l.trim().to_string())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    #[test]
    fn every_bundled_scene_parses() {
        for (name, text) in super::BUNDLED {
            let r = crate::farm::scene_io::parse_scene(text);
            assert!(r.is_ok(), "{name}: {r:?}");
        }
    }
}
