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
use crate::render::sampler::{PixelSampler, SampleSource};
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
    trace_sample(ctx, &mut pixel.sample(s), x, y)
}

/// One sample of pixel `(x, y)` with its numbers drawn from `sampler`:
/// the camera ray, then the integrator.
#[inline]
fn trace_sample(
    ctx: &Context,
    sampler: &mut impl SampleSource,
    x: u32,
    y: u32,
) -> (DVec3, SampleStats) {
    let mut stats = SampleStats::default();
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
    let l = integrator::radiance(ctx, ray, sampler, &mut stats);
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

/// [`render_tile`], given up (`None`) once `stop` is set, at the next pixel
/// or within 256 samples of one: a farm worker's unit whose job was
/// canceled, or whose lease was lost, stops costing CPU at once instead of
/// after the whole unit (or a pixel of 2^32 samples, which `--max-spp`
/// allows).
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
                if (s - samples.start) % STOP_CHECK_SAMPLES == STOP_CHECK_SAMPLES - 1
                    && stop.load(Ordering::Relaxed)
                {
                    return None;
                }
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

/// How many samples of one pixel go between two looks at a stop flag
/// ([`render_tile_until`]): a look is a load, a sample a traced path.
const STOP_CHECK_SAMPLES: u32 = 256;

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
/// memory.) Non-finite samples are listed in frame order, whatever order
/// the tiles finish in.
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

#[cfg(test)]
mod dimension_tests {
    //! Which dimensions a sample reads: the layout that keeps the numbers
    //! of its camera, bounces and portal estimators independent, and puts
    //! the camera's and the first bounce's on the stratified Sobol ones.
    //! No image shows a layout where two bounces share numbers (each
    //! bounce's numbers stay uniform, so renders and farms agree), so it is
    //! pinned here by recording the reads.

    use std::collections::HashSet;

    use super::*;
    use crate::render::integrator::portal_light::portal_dims;
    use crate::render::sampler::{SOBOL_DIMS, Sampler};
    use crate::render::settings::{Limits, PortalLight, SettingsOverrides};

    /// A [`Sampler`] that lists the dimensions read from it, in order.
    struct Recording {
        inner: Sampler,
        reads: Vec<u32>,
    }

    impl SampleSource for Recording {
        fn set_dimension(&mut self, dim: u32) {
            self.inner.set_dimension(dim);
        }

        fn dimension(&self) -> u32 {
            self.inner.dimension()
        }

        fn next_1d(&mut self) -> f64 {
            self.reads.push(self.inner.dimension());
            self.inner.next_1d()
        }
    }

    /// Where the portal estimators' dimensions begin.
    const PORTAL_BASE: u32 = portal_dims(0);

    // The first bounce's six numbers, dimensions 4 to 9, are Sobol's.
    const _: () = assert!(SOBOL_DIMS >= 10);

    /// A closed diffuse room lit by a ceiling quad, with a portal pair in
    /// it, seen through a lens: every pixel sees the floor first, and paths
    /// bounce until roulette or the depth limit ends them.
    const ROOM: &str = "\
camera 0 1 2.5  0 0 0  0 1 0  30  0.05 2.7
material white diffuse 0.7 0.7 0.7
material light emissive 4 4 4
plane 0 0 0  0 1 0  white
quad -2 3 -2  4 0 0  0 0 4  white
quad -2 0 -2  0 3 0  0 0 4  white
quad 2 0 -2  0 3 0  0 0 4  white
quad -2 0 -2  4 0 0  0 3 0  white
quad -2 0 3  4 0 0  0 3 0  white
quad -0.5 2.99 -0.5  1 0 0  0 0 1  light
portal a  -1.5 1.5 -1  1.5707963267949 0 0  0.4 b
portal b  1.5 1.5 -1  1.5707963267949 3.14159265358979 0  0.4 a
";

    /// The dimensions each sample of an 8x8 frame reads, for every
    /// portal-lighting method.
    fn recorded_reads() -> Vec<(PortalLight, Vec<u32>)> {
        let scene = crate::scene::build::test_scene(ROOM);
        let mut out = Vec::new();
        for pl in PortalLight::ALL {
            let settings = SettingsOverrides {
                width: Some(8),
                height: Some(8),
                portal_light: Some(pl),
                portal_samples: Some(2),
                ..SettingsOverrides::default()
            }
            .resolve(&scene.defaults, &Limits::default())
            .expect("settings");
            let ctx = Context::new(&scene, &settings);
            for (x, y) in (0..8).flat_map(|y| (0..8).map(move |x| (x, y))) {
                for s in 0..8 {
                    let mut rec = Recording {
                        inner: Sampler::new(settings.seed, x, y, s),
                        reads: Vec::new(),
                    };
                    trace_sample(&ctx, &mut rec, x, y);
                    out.push((pl, rec.reads));
                }
            }
        }
        out
    }

    #[test]
    fn a_sample_reads_each_dimension_once_in_its_bounces_order() {
        let mut bounces_seen = 0;
        let mut portal_reads = 0;
        for (pl, reads) in recorded_reads() {
            // The camera: pixel jitter, then the lens.
            assert_eq!(reads[..4], [0, 1, 2, 3], "{pl:?}: {reads:?}");
            // Every diffuse vertex reads direct light (3), then its BSDF
            // sample (2) and roulette (1), from its own eight dimensions;
            // and the first bounce's are Sobol's, where strata pay.
            let path: Vec<u32> = reads[4..]
                .iter()
                .copied()
                .filter(|&d| d < PORTAL_BASE)
                .collect();
            assert_eq!(path[..6], [4, 5, 6, 7, 8, 9], "{pl:?}: {reads:?}");
            assert!(
                path.windows(2).all(|w| w[0] < w[1]),
                "{pl:?}: the path reads out of order or twice: {path:?}"
            );
            for &d in &path {
                assert!((d - 4) % 8 < 6, "{pl:?}: {d} is padding: {path:?}");
            }
            bounces_seen = bounces_seen.max(path.last().map_or(0, |d| (d - 4) / 8 + 1));
            // The portal estimators' numbers: never one read twice, and
            // each bounce's run of them in order.
            let mut seen = HashSet::new();
            for &d in reads.iter().filter(|&&d| d >= PORTAL_BASE) {
                assert!(
                    seen.insert(d),
                    "{pl:?}: portal dimension {d} read twice: {reads:?}"
                );
            }
            portal_reads += seen.len();
            for run in reads.split(|&d| d < PORTAL_BASE) {
                assert!(run.windows(2).all(|w| w[0] < w[1]), "{pl:?}: {run:?}");
            }
        }
        // The assertions saw long paths and portal estimators at work.
        assert!(bounces_seen >= 5, "{bounces_seen}");
        assert!(portal_reads > 0);
    }
}

#[cfg(test)]
mod stop_tests {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::{Arc, mpsc};
    use std::time::Duration;

    use super::*;
    use crate::render::settings::{Limits, SettingsOverrides};

    /// A stop is seen within a pixel: a 1x1 tile of 2^32 - 1 samples (days
    /// of work) set to stop once it began ends at once, where the look at
    /// each pixel's start saw it only after the pixel.
    #[test]
    fn a_stop_ends_a_pixel_of_many_samples() {
        let scene = Arc::new(crate::scene::build::test_scene(
            "camera 0 1 5  0 1 0  0 1 0  40\nmaterial w diffuse 0.5 0.5 0.5\nplane 0 0 0  0 1 0  w\n",
        ));
        let settings = SettingsOverrides {
            width: Some(1),
            height: Some(1),
            ..SettingsOverrides::default()
        }
        .resolve(&scene.defaults, &Limits::default())
        .expect("settings");
        let stop = Arc::new(AtomicBool::new(false));
        let (started_tx, started) = mpsc::channel();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn({
            let stop = stop.clone();
            move || {
                let rect = Rect::new(0, 0, 1, 1);
                let _ = started_tx.send(());
                // (From 7: the count is the pixel's, not the sample index.)
                let tile = render_tile_until(&scene, &settings, rect, 7..u32::MAX, &stop);
                let _ = tx.send(tile.is_none());
            }
        });
        // Set once the pixel has begun, past the look at its start.
        started.recv().expect("render thread started");
        std::thread::sleep(Duration::from_millis(50));
        stop.store(true, Ordering::Relaxed);
        // A left-over render thread of a failed run ends with the process.
        let stopped = rx.recv_timeout(Duration::from_secs(60));
        assert_eq!(stopped, Ok(true), "the render went on past the stop");
    }
}
