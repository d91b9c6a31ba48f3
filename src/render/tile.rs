//! Scheduling of samples over a tile (placeholder until the tracer lands).
use std::ops::Range;

use crate::render::{Rect, RenderSettings, TileBuffer};
use crate::scene::Scene;

/// Renders samples `samples` of every pixel in `rect`. The result depends only
/// on the scene, the settings, the rectangle and the sample range.
pub fn render_tile(
    _scene: &Scene,
    _settings: &RenderSettings,
    rect: Rect,
    samples: Range<u32>,
) -> TileBuffer {
    let mut t = TileBuffer::new(rect);
    for p in &mut t.pixels {
        for _ in samples.clone() {
            p.add_sample([0.5, 0.5, 0.5]);
        }
    }
    t
}
