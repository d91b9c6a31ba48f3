//! Scheduling: the tile loop and the local frame renderer.
//!
//! The tile loop calls the integrator once per pixel sample and adds the
//! result to the tile's buffer; it never decides anything about the image
//! itself, so any tile can be replayed anywhere (DESIGN.md section 3).

use std::ops::Range;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use glam::DVec3;
use rayon::prelude::*;

use crate::render::film::{Added, NonFinite, NonFiniteSamples};
use crate::render::integrator::{self, Context, SampleStats};
use crate::render::sampler::PixelSampler;
use crate::render::{Film, Rect, RenderSettings, TileBuffer};
use crate::scene::Scene;

/// One sample of one pixel: radiance and the rays it traced. Exactly what
/// the tile loop computes for `(x, y, s)`, for `--debug-pixel`.
pub fn render_sample(ctx: &Context, x: u32, y: u32, s: u32) -> (DVec3, SampleStats) {
    render_pixel_sample(ctx, &PixelSampler::new(ctx.settings.seed, x, y), x, y, s)
}

/// [`render_sample`] with the pixel's sampler state made once per pixel.
#[inline]
fn render_pixel_sample(
    ctx: &Context,
    pixel: &PixelSampler,
    x: u32,
    y: u32,
    s: u32,
) -> (DVec3, SampleStats) {
    let mut stats = SampleStats::default();
    let mut sampler = pixel.sample(s);
    let [jx, jy] = sampler.next_2d();
    // A pinhole never reads the lens dimensions (and the path sets its own
    // dimension before it reads any).
    let lens = if ctx.scene.camera.lens_radius <= 0.0 {
        [0.0; 2]
    } else {
        sampler.next_2d()
    };
    let ray = ctx.scene.camera.ray(
        f64::from(x) + jx,
        f64::from(y) + jy,
        ctx.settings.width,
        ctx.settings.height,
        lens,
    );
    let l = integrator::radiance(ctx, ray, &mut sampler, &mut stats);
    (l, stats)
}

/// Renders samples `samples` of every pixel in `rect`. The result depends
/// only on the scene, the settings, the rectangle and the sample range.
pub fn render_tile(
    scene: &Scene,
    settings: &RenderSettings,
    rect: Rect,
    samples: Range<u32>,
) -> TileBuffer {
    let never = AtomicBool::new(false);
    let tile = render_tile_until(scene, settings, rect, samples, &never);
    tile.unwrap_or_else(|| TileBuffer::new(rect))
}

/// [`render_tile`], given up (`None`) at the next pixel once `stop` is set:
/// a farm worker's unit whose job was canceled, or whose lease was lost,
/// stops costing CPU within one pixel's samples instead of the whole unit's.
pub fn render_tile_until(
    scene: &Scene,
    settings: &RenderSettings,
    rect: Rect,
    samples: Range<u32>,
    stop: &AtomicBool,
) -> Option<TileBuffer> {
    let ctx = Context::new(scene, settings);
    let mut tile = TileBuffer::new(rect);
    let mut rays = 0;
    let mut clipped = 0;
    let mut i = 0;
    for y in rect.y0..rect.y1 {
        for x in rect.x0..rect.x1 {
            if stop.load(Ordering::Relaxed) {
                return None;
            }
            let pixel = &mut tile.pixels[i];
            i += 1;
            let pixel_sampler = PixelSampler::new(settings.seed, x, y);
            for s in samples.clone() {
                let (l, st) = render_pixel_sample(&ctx, &pixel_sampler, x, y, s);
                rays += st.rays;
                match pixel.add_sample(l.to_array()) {
                    Added::Exact => {}
                    Added::Clipped => clipped += 1,
                    Added::NonFinite => tile.non_finite.note(NonFinite { x, y, sample: s }),
                }
            }
        }
    }
    tile.rays = rays;
    tile.clipped = clipped;
    Some(tile)
}

/// What a local render did.
#[derive(Debug, Clone, Default)]
pub struct FrameStats {
    pub rays: u64,
    pub non_finite: NonFiniteSamples,
    /// Samples with a channel saturated at the film's fixed-point range.
    pub clipped: u64,
}

/// Renders the whole frame locally: tiles in parallel on the current rayon
/// pool, each tile's samples `0..spp` at once (how a farm splits them into
/// passes makes no difference to the bytes, by construction).
/// `progress` receives the number of pixel samples finished so far.
///
/// Each tile goes into the film as it finishes: pixel sums are exact
/// integers, so the order of merging changes no byte, as on a farm. (The
/// tile buffers were all held until the last one finished, a second film's
/// memory.) Non-finite samples are listed in tile order, whatever order the
/// tiles finish in.
pub fn render_frame(
    scene: &Scene,
    settings: &RenderSettings,
    progress: &(dyn Fn(u64) + Sync),
) -> (Film, FrameStats) {
    let done = AtomicU64::new(0);
    let tiles = Rect::tiles(settings.width, settings.height, settings.tile);
    let film = Mutex::new(Film::new(settings.width, settings.height));
    let per_tile: Vec<(u64, u64, NonFiniteSamples)> = tiles
        .par_iter()
        .map(|&rect| {
            let t = render_tile(scene, settings, rect, 0..settings.spp);
            let n = done.fetch_add(
                rect.area() as u64 * u64::from(settings.spp),
                Ordering::Relaxed,
            );
            progress(n + rect.area() as u64 * u64::from(settings.spp));
            film.lock().unwrap_or_else(|p| p.into_inner()).merge(&t);
            (t.rays, t.clipped, t.non_finite)
        })
        .collect();
    let mut stats = FrameStats::default();
    for (rays, clipped, non_finite) in &per_tile {
        stats.rays += rays;
        stats.clipped += clipped;
        stats.non_finite.extend(non_finite);
    }
    (film.into_inner().unwrap_or_else(|p| p.into_inner()), stats)
}
