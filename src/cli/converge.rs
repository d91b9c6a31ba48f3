//! `portalfarm converge`: speed against error, per portal-lighting method.
//!
//! For each method and a ladder of sample counts (1, 2, 4, ... while the
//! method's time budget lasts) the scene is rendered and timed, and the RMSE
//! and relative MSE of its linear radiance against a reference image are
//! measured (DESIGN.md section 5).
//!
//! The reference is rendered once, by default with the `path` integrator and
//! `mis` portal lighting (the most efficient unbiased combination; the
//! BSDF-only `reference` integrator cannot see point lights at all) at a
//! high sample count, as two independent halves with different seeds. Their
//! mean is the reference; half the RMSE between them estimates the
//! reference's own RMSE. Both halves are cached under the output folder in
//! files named by the reference's settings and a hash of the scene as
//! parsed (its canonical JSON, material libraries included) and those
//! settings, so later runs reuse them. The metadata name the renderer
//! that made them (`render::version`); a later run by another renderer says
//! so, since a fix of an estimator's bias would make the cache wrong.
//!
//! Outputs: `convergence.csv` (scene, method, spp, seconds, rmse, relmse),
//! `convergence.png` (RMSE against wall time, log-log, one line per method),
//! `errors.png` (where each method's error is, at its last rung) and
//! `convergence.md` (the tables printed on standard output).

use std::error::Error;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::render::{
    Film, IntegratorKind, Limits, PortalLight, RenderSettings, SettingsOverrides, render_frame,
};
use crate::scene::model::SceneDefaults;
use crate::scene::{Scene, SceneDesc};

/// Denominator offset of the relative MSE: `(x - r)^2 / (r^2 + EPS)`.
pub const RELMSE_EPS: f64 = 1e-2;

#[derive(Debug, clap::Args)]
pub struct ConvergeArgs {
    /// Scene file (.obj-extended or .json).
    pub scene: PathBuf,
    /// Comma-separated methods: portal-light methods (none, naive, center,
    /// stochastic, image, mis) with the `path` integrator, or `reference`
    /// (alias `bsdf-only`, plotted as `bsdf-only`) for the BSDF-only
    /// integrator. `METHOD:N` sets that method's points per portal per
    /// shading point (e.g. `stochastic:16`, the paper's "multiple rays").
    #[arg(
        long,
        value_delimiter = ',',
        value_parser = parse_method,
        default_value = "none,naive,center,stochastic,image,mis"
    )]
    pub methods: Vec<Method>,
    /// Wall-time budget per method, in seconds, for its whole spp ladder.
    #[arg(long, default_value_t = 20.0)]
    pub budget: f64,
    /// Output folder (CSV, plot, table, cached reference).
    #[arg(long, default_value = "converge-out")]
    pub out: PathBuf,
    /// Image width (default: the scene's, else the renderer's).
    #[arg(long, value_parser = super::image_side())]
    pub width: Option<u32>,
    /// Image height (default: the scene's, else the renderer's).
    #[arg(long, value_parser = super::image_side())]
    pub height: Option<u32>,
    /// Samples per pixel of the reference (in two halves of different seeds).
    #[arg(long, default_value_t = 4096)]
    pub ref_spp: u32,
    /// Integrator of the reference.
    #[arg(long, value_enum, default_value = "path")]
    pub ref_integrator: IntegratorKind,
    /// Portal-light method of the reference (unbiased: none, stochastic, image, mis).
    #[arg(long, value_enum, default_value = "mis")]
    pub ref_portal_light: PortalLight,
    /// Surface bounces (default: the renderer's).
    #[arg(long)]
    pub max_depth: Option<u32>,
    /// Points sampled per portal per shading point.
    #[arg(long)]
    pub portal_samples: Option<u32>,
    /// Seed of the measured renders (the reference uses two others).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Largest spp of the ladder.
    #[arg(long, default_value_t = 65536, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_spp: u32,
    /// Worker threads (default, or 0: all cores; at most 256).
    #[arg(long, value_parser = super::threads_parser())]
    pub threads: Option<usize>,
    /// Run even if the films and images seem not to fit in the memory that
    /// is free (checked before the reference renders).
    #[arg(long)]
    pub no_memory_check: bool,
}

/// One line of the plot: an integrator and a portal-light method.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Method {
    pub label: String,
    pub integrator: IntegratorKind,
    pub portal_light: PortalLight,
    /// Points per portal per shading point, if not `--portal-samples`.
    pub portal_samples: Option<u32>,
}

/// Whether renders of `integrator` with `portal_light` draw points on the
/// portal discs, so that their count per portal changes them: the
/// BSDF-only integrator ignores the portal-light method.
fn draws_portal_points(integrator: IntegratorKind, portal_light: PortalLight) -> bool {
    integrator != IntegratorKind::Reference && portal_light.draws_disc_points()
}

impl Method {
    /// `naive` and `center` are biased by design (DESIGN.md section 2).
    pub fn biased(&self) -> bool {
        self.integrator != IntegratorKind::Reference
            && matches!(self.portal_light, PortalLight::Naive | PortalLight::Center)
    }
}

fn parse_method(s: &str) -> Result<Method, String> {
    let s = s.trim();
    let (name, portal_samples) = match s.split_once(':') {
        None => (s, None),
        Some((name, n)) => match n.trim().parse::<u32>() {
            Ok(n) if n > 0 => (name.trim(), Some(n)),
            _ => {
                return Err(format!(
                    "method `{s}`: the count after `:` must be a positive integer"
                ));
            }
        },
    };
    let mut m = if name == "reference" || name == "bsdf-only" {
        Method {
            label: "bsdf-only".into(),
            integrator: IntegratorKind::Reference,
            portal_light: PortalLight::None,
            portal_samples: None,
        }
    } else {
        PortalLight::ALL
            .into_iter()
            .find(|m| m.name() == name)
            .map(|m| Method {
                label: m.name().into(),
                integrator: IntegratorKind::Path,
                portal_light: m,
                portal_samples: None,
            })
            .ok_or_else(|| {
                format!(
                    "unknown method `{name}` (none, naive, center, stochastic, image, mis, reference; optionally `:N` points per portal)"
                )
            })?
    };
    if let Some(n) = portal_samples {
        // `image:16` would draw a second curve of the same renders.
        if !draws_portal_points(m.integrator, m.portal_light) {
            return Err(format!(
                "method `{s}`: {} draws no points on the portals, so `:N` would change nothing \
                 (only naive, stochastic and mis take a count)",
                m.label
            ));
        }
        m.label = format!("{}:{n}", m.label);
        m.portal_samples = Some(n);
    }
    Ok(m)
}

/// Linear RGB, row-major from the top row, three floats per pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<f32>,
}

impl Image {
    pub fn from_film(film: &Film) -> Image {
        let rgb = film
            .pixels
            .iter()
            .flat_map(|p| p.mean().unwrap_or([0.0; 3]))
            .collect();
        Image {
            width: film.width,
            height: film.height,
            rgb,
        }
    }

    /// Per-value mean of two images of the same size.
    pub fn average(a: &Image, b: &Image) -> Image {
        Image {
            width: a.width,
            height: a.height,
            rgb: a
                .rgb
                .iter()
                .zip(&b.rgb)
                .map(|(x, y)| 0.5 * (x + y))
                .collect(),
        }
    }

    pub fn mean(&self) -> f64 {
        self.rgb.iter().map(|&v| f64::from(v)).sum::<f64>() / self.rgb.len().max(1) as f64
    }

    /// Little-endian PFM, rows bottom to top (what `render -o x.pfm` writes).
    pub fn to_pfm(&self) -> Vec<u8> {
        let mut out = format!("PF\n{} {}\n-1.0\n", self.width, self.height).into_bytes();
        let row = self.width as usize * 3;
        for y in (0..self.height as usize).rev() {
            for v in &self.rgb[y * row..(y + 1) * row] {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        out
    }

    /// Reads a colour PFM (either byte order).
    pub fn from_pfm(bytes: &[u8]) -> Result<Image, String> {
        let mut fields = Vec::new();
        let mut pos = 0;
        while fields.len() < 4 {
            while pos < bytes.len() && bytes[pos].is_ascii_whitespace() {
                pos += 1;
            }
            let start = pos;
            while pos < bytes.len() && !bytes[pos].is_ascii_whitespace() {
                pos += 1;
            }
            if start == pos {
                return Err("PFM header is truncated".into());
            }
            fields.push(String::from_utf8_lossy(&bytes[start..pos]).into_owned());
        }
        pos += 1; // the single whitespace byte after the scale
        if fields[0] != "PF" {
            return Err(format!("not a colour PFM (magic `{}`)", fields[0]));
        }
        let num = |s: &str| s.parse::<u32>().map_err(|e| format!("PFM size `{s}`: {e}"));
        let (width, height) = (num(&fields[1])?, num(&fields[2])?);
        let scale: f64 = fields[3]
            .parse()
            .map_err(|e| format!("PFM scale `{}`: {e}", fields[3]))?;
        // Checked: a damaged header's size must not wrap to a small one
        // that passes the length check.
        let n = (width as usize)
            .checked_mul(height as usize)
            .and_then(|p| p.checked_mul(3))
            .filter(|n| n.checked_mul(4).is_some())
            .ok_or_else(|| format!("PFM size {width}x{height} is too large"))?;
        let data = bytes.get(pos..).unwrap_or_default();
        if data.len() != n * 4 {
            return Err(format!(
                "PFM has {} data bytes, expected {}",
                data.len(),
                n * 4
            ));
        }
        let floats: Vec<f32> = data
            .chunks_exact(4)
            .map(|c| {
                let b = [c[0], c[1], c[2], c[3]];
                if scale < 0.0 {
                    f32::from_le_bytes(b)
                } else {
                    f32::from_be_bytes(b)
                }
            })
            .collect();
        let row = width as usize * 3;
        let mut rgb = Vec::with_capacity(n);
        for y in (0..height as usize).rev() {
            rgb.extend_from_slice(&floats[y * row..(y + 1) * row]);
        }
        Ok(Image { width, height, rgb })
    }
}

/// Error of `img` against `reference`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Error2 {
    pub rmse: f64,
    pub relmse: f64,
}

/// RMSE and relative MSE over all pixels and channels.
pub fn error(img: &Image, reference: &Image) -> Error2 {
    let n = img.rgb.len().min(reference.rgb.len()).max(1) as f64;
    let (mut se, mut rel) = (0.0, 0.0);
    for (&x, &r) in img.rgb.iter().zip(&reference.rgb) {
        let d = f64::from(x) - f64::from(r);
        se += d * d;
        rel += d * d / (f64::from(r) * f64::from(r) + RELMSE_EPS);
    }
    Error2 {
        rmse: (se / n).sqrt(),
        relmse: rel / n,
    }
}

/// One measured render.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub method: String,
    pub spp: u32,
    pub seconds: f64,
    pub rmse: f64,
    pub relmse: f64,
}

/// The reference and what is known of its own error.
#[derive(Debug, Clone)]
pub struct Reference {
    pub image: Image,
    pub description: String,
    /// Estimated RMSE of the reference itself: RMSE(a, b) / 2.
    pub rmse: f64,
    /// Estimated relative MSE of the reference: relMSE(a, b) / 4.
    pub relmse: f64,
    pub seconds: f64,
    /// The renderer id that made it (`None`: a cached one without its
    /// metadata), so a table measured against another tracer's
    /// reference says so.
    pub renderer: Option<String>,
    pub cached: bool,
}

struct Renderer<'a> {
    scene: &'a Scene,
    desc: &'a SceneDesc,
    pool: rayon::ThreadPool,
    base: SettingsOverrides,
}

impl Renderer<'_> {
    fn settings(
        &self,
        integrator: IntegratorKind,
        portal_light: PortalLight,
        portal_samples: Option<u32>,
        spp: u32,
        seed: u64,
    ) -> Result<RenderSettings, Box<dyn Error>> {
        let o = overrides_for(
            &self.base,
            integrator,
            portal_light,
            portal_samples,
            spp,
            seed,
        );
        Ok(o.resolve(&self.desc.defaults, &Limits::default())?)
    }

    /// Renders and times one image (tracing only: the scene is built once),
    /// with its count of non-finite and of clipped samples.
    fn render(&self, settings: &RenderSettings) -> (Image, f64, [u64; 2]) {
        let start = Instant::now();
        let (film, stats) = self
            .pool
            .install(|| render_frame(self.scene, settings, &|_| {}));
        let secs = start.elapsed().as_secs_f64();
        let unusual = [stats.non_finite.count, stats.clipped];
        (Image::from_film(&film), secs, unusual)
    }
}

/// `base` with one render's method, sample count and seed.
fn overrides_for(
    base: &SettingsOverrides,
    integrator: IntegratorKind,
    portal_light: PortalLight,
    portal_samples: Option<u32>,
    spp: u32,
    seed: u64,
) -> SettingsOverrides {
    SettingsOverrides {
        spp: Some(spp),
        seed: Some(seed),
        integrator: Some(integrator),
        portal_light: Some(portal_light),
        portal_samples: portal_samples.or(base.portal_samples),
        ..base.clone()
    }
}

/// Checks every method's settings and the top of the spp ladder against the
/// render limits, so that `mis:99999` is refused before the reference (which
/// may take minutes) is rendered, not at that method's first rung. Only the
/// spp changes along a ladder.
fn check_ladders(
    methods: &[Method],
    base: &SettingsOverrides,
    defaults: &SceneDefaults,
    max_spp: u32,
    seed: u64,
) -> Result<(), String> {
    let limits = Limits::default();
    if max_spp > limits.max_spp {
        return Err(format!(
            "--max-spp {max_spp}: above the limit of {}",
            limits.max_spp
        ));
    }
    // The options every method shares first: a bad --max-depth was blamed
    // on the first method.
    let shared = SettingsOverrides {
        spp: Some(1),
        seed: Some(seed),
        ..base.clone()
    };
    shared
        .resolve(defaults, &limits)
        .map_err(|e| e.to_string())?;
    // Each method's label, and what decides its renders.
    type Renders = (IntegratorKind, PortalLight, Option<u32>);
    let mut renders: Vec<(&str, Renders)> = Vec::new();
    for m in methods {
        let settings = overrides_for(
            base,
            m.integrator,
            m.portal_light,
            m.portal_samples,
            1,
            seed,
        )
        .resolve(defaults, &limits)
        .map_err(|e| format!("--methods `{}`: {e}", m.label))?;
        // What decides the renders: `stochastic` and `stochastic:1` are
        // one curve, drawn twice.
        let samples =
            draws_portal_points(m.integrator, m.portal_light).then_some(settings.portal_samples);
        let key = (m.integrator, m.portal_light, samples);
        if let Some((other, _)) = renders.iter().find(|(_, k)| *k == key) {
            return Err(format!(
                "--methods: `{other}` and `{}` are the same renders",
                m.label
            ));
        }
        renders.push((&m.label, key));
    }
    Ok(())
}

/// Warns of a render's `[non-finite, clipped]` samples, which its error
/// against the reference would include without a word.
fn warn_unusual([non_finite, clipped]: [u64; 2], what: &str) {
    if non_finite > 0 {
        tell!("warning: {what}: {non_finite} non-finite samples (counted as zero)");
    }
    if clipped > 0 {
        tell!("warning: {what}: {clipped} samples clipped at radiance 2^31 in some channel");
    }
}

pub fn run(args: ConvergeArgs) -> Result<(), Box<dyn Error>> {
    if !(args.budget.is_finite() && args.budget > 0.0) {
        return Err(format!(
            "--budget {}: must be a positive number of seconds",
            args.budget
        )
        .into());
    }
    let most = 2 * Limits::default().max_spp;
    if !(2..=most).contains(&args.ref_spp) || !args.ref_spp.is_multiple_of(2) {
        return Err(format!(
            "--ref-spp {}: must be an even number in 2..={most} (two halves)",
            args.ref_spp
        )
        .into());
    }
    if args.methods.is_empty() {
        return Err("--methods: name at least one method".into());
    }
    // One curve per label: a method named twice ran two ladders into one.
    for (i, m) in args.methods.iter().enumerate() {
        if args.methods[..i].iter().any(|o| o.label == m.label) {
            return Err(format!("--methods: `{}` is named twice", m.label).into());
        }
    }
    if matches!(
        args.ref_portal_light,
        PortalLight::Naive | PortalLight::Center
    ) && args.ref_integrator != IntegratorKind::Reference
    {
        return Err("--ref-portal-light: naive and center are biased; pick an unbiased one".into());
    }
    // Whitted has no diffuse interreflection: every error would be
    // measured against a biased image.
    if args.ref_integrator == IntegratorKind::Whitted {
        return Err("--ref-integrator: whitted is biased (no diffuse interreflection); use path or reference".into());
    }
    let (desc, scene) = super::load_scene(&args.scene)?;
    // BSDF sampling never meets a point light: such a reference lacks its
    // light, and every method would be measured against the wrong image.
    if args.ref_integrator == IntegratorKind::Reference && !desc.point_lights.is_empty() {
        return Err(format!(
            "--ref-integrator reference: {} has point lights, which BSDF sampling never \
             finds; use path (with --ref-portal-light mis)",
            args.scene.display()
        )
        .into());
    }
    let base = SettingsOverrides {
        width: args.width,
        height: args.height,
        max_depth: args.max_depth,
        portal_samples: args.portal_samples,
        ..SettingsOverrides::default()
    };
    check_ladders(
        &args.methods,
        &base,
        &desc.defaults,
        args.max_spp,
        args.seed,
    )?;
    // The scene as parsed, not its file's bytes: a material library it
    // names changes the image too (an edited .mtl reused a stale reference).
    let scene_json = crate::farm::scene_io::canonical_json(&desc);
    let scene_name = args
        .scene
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "scene".into());
    if args.out.exists() && !args.out.is_dir() {
        return Err(format!("--out {}: not a folder", args.out.display()).into());
    }
    std::fs::create_dir_all(&args.out).map_err(|e| format!("{}: {e}", args.out.display()))?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()?;
    let r = Renderer {
        scene: &scene,
        desc: &desc,
        pool,
        base,
    };
    // `naive`'s irradiance at each portal is computed at its first use, on
    // one thread while the others wait: a setup, not a sample's cost, kept
    // out of its first rung's time (with many portals and lights, the whole
    // of it).
    if args
        .methods
        .iter()
        .any(|m| m.integrator != IntegratorKind::Reference && m.portal_light == PortalLight::Naive)
    {
        scene.portal_irradiance(0);
    }

    if !args.no_memory_check {
        let s = r.settings(
            args.ref_integrator,
            args.ref_portal_light,
            None,
            2,
            args.seed,
        )?;
        let pixels = u64::from(s.width) * u64::from(s.height);
        let in_flight =
            super::memory::tiles_in_flight(s.width, s.height, s.tile, r.pool.current_num_threads());
        super::memory::check(
            super::memory::converge_peak(pixels, in_flight, args.methods.len() as u64),
            super::memory::free(),
            &format!(
                "a convergence study of {} methods at {}x{}",
                args.methods.len(),
                s.width,
                s.height
            ),
        )?;
    }
    let reference = reference(&r, &args, &scene_name, &scene_json)?;
    tell!(
        "reference: {} ({}; {}); its estimated RMSE {:.3e}, relMSE {:.3e}",
        reference.description,
        if reference.cached {
            "cached"
        } else {
            "rendered"
        },
        rendered_in(reference.seconds),
        reference.rmse,
        reference.relmse
    );

    let mut points = Vec::new();
    let mut last_images = Vec::new();
    for m in &args.methods {
        let mut spent = 0.0;
        let mut spp = 1u32;
        loop {
            let s = r.settings(
                m.integrator,
                m.portal_light,
                m.portal_samples,
                spp,
                args.seed,
            )?;
            let (img, secs, unusual) = r.render(&s);
            warn_unusual(unusual, &format!("{} at {spp} spp", m.label));
            spent += secs;
            let e = error(&img, &reference.image);
            tell!(
                "{:>10} {:>6} spp {:>8.3} s  rmse {:.4e}  relmse {:.4e}",
                m.label,
                spp,
                secs,
                e.rmse,
                e.relmse
            );
            points.push(Point {
                method: m.label.clone(),
                spp,
                seconds: secs,
                rmse: e.rmse,
                relmse: e.relmse,
            });
            // The next rung takes about twice as long as this one.
            if spent + 2.0 * secs > args.budget || spp >= args.max_spp {
                last_images.push((m.label.clone(), img));
                break;
            }
            spp = spp.saturating_mul(2).min(args.max_spp);
        }
    }

    let mut csv = String::from("scene,method,spp,seconds,rmse,relmse\n");
    let scene_field = csv_field(&scene_name);
    for p in &points {
        let _ = writeln!(
            csv,
            "{scene_field},{},{},{:.6},{:.6e},{:.6e}",
            p.method, p.spp, p.seconds, p.rmse, p.relmse
        );
    }
    write_file(&args.out.join("convergence.csv"), csv.as_bytes())?;

    let mut table = table(&scene_name, &args, &reference, &points);
    table.push_str(&error_share_table(&last_images, &reference.image));
    say!("{}", table.strip_suffix('\n').unwrap_or(&table));
    write_file(&args.out.join("convergence.md"), table.as_bytes())?;

    let png = args.out.join("convergence.png");
    plot(&png, &scene_name, &args.methods, &points, reference.rmse)?;
    let maps = args.out.join("errors.png");
    error_maps(&last_images, &reference.image)
        .save(&maps)
        .map_err(|e| format!("{}: {e}", maps.display()))?;
    tell!(
        "wrote {}, {}, {} and {}",
        args.out.join("convergence.csv").display(),
        args.out.join("convergence.md").display(),
        png.display(),
        maps.display()
    );
    Ok(())
}

/// Per-pixel squared error, the mean over the three channels.
fn pixel_se(img: &Image, reference: &Image) -> Vec<f64> {
    img.rgb
        .chunks_exact(3)
        .zip(reference.rgb.chunks_exact(3))
        .map(|(a, r)| {
            a.iter()
                .zip(r)
                .map(|(&x, &y)| (f64::from(x) - f64::from(y)).powi(2))
                .sum::<f64>()
                / 3.0
        })
        .collect()
}

/// How a method's squared error is spread over the image, at its last rung.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorShare {
    /// Share of the squared error in the 1 % of pixels with the most error.
    pub worst_1pct: f64,
    /// Share in the brightest 1 % of the reference's pixels (typically an
    /// emitter the camera sees, whose edges are pixel-footprint noise that
    /// no light-sampling estimator touches).
    pub brightest_1pct: f64,
    /// RMSE over the other 99 % of pixels (divided by all pixels, so it
    /// adds to the brightest share's MSE).
    pub rmse_without_brightest: f64,
}

pub fn error_share(img: &Image, reference: &Image) -> ErrorShare {
    let se = pixel_se(img, reference);
    let n = se.len().max(1);
    let k = n.div_ceil(100);
    let total: f64 = se.iter().sum();
    let share = |part: f64| if total > 0.0 { part / total } else { 0.0 };
    let mut sorted = se.clone();
    sorted.sort_by(|a, b| b.total_cmp(a));
    let worst: f64 = sorted.iter().take(k).sum();
    let lum: Vec<f64> = reference
        .rgb
        .chunks_exact(3)
        .map(|c| c.iter().map(|&v| f64::from(v)).sum::<f64>())
        .collect();
    let mut by_lum: Vec<usize> = (0..lum.len().min(se.len())).collect();
    by_lum.sort_by(|&a, &b| lum[b].total_cmp(&lum[a]));
    let bright: f64 = by_lum.iter().take(k).map(|&i| se[i]).sum();
    ErrorShare {
        worst_1pct: share(worst),
        brightest_1pct: share(bright),
        rmse_without_brightest: ((total - bright).max(0.0) / n as f64).sqrt(),
    }
}

fn error_share_table(images: &[(String, Image)], reference: &Image) -> String {
    let mut s = String::from(
        "\nWhere the error is (each method's last rung; `errors.png` shows it, one row per method in this order: the image, then log10 of the per-pixel squared error from 1e-6, black, to 1, white):\n\n\
         | method | squared error in the worst 1 % of pixels | in the brightest 1 % of the reference | RMSE without the brightest 1 % |\n\
         |---|---:|---:|---:|\n",
    );
    for (label, img) in images {
        let e = error_share(img, reference);
        let _ = writeln!(
            s,
            "| {label} | {:.0} % | {:.0} % | {:.3e} |",
            100.0 * e.worst_1pct,
            100.0 * e.brightest_1pct,
            e.rmse_without_brightest
        );
    }
    s
}

/// One row per method: the image (tone-mapped `x / (1 + x)`, gamma 2.2)
/// and its per-pixel squared error on a log scale (1e-6 black to 1 white).
fn error_maps(images: &[(String, Image)], reference: &Image) -> image::RgbImage {
    let (w, h) = (reference.width, reference.height);
    let mut out = image::RgbImage::new(2 * w, h * images.len().max(1) as u32);
    let tone = |v: f32| {
        let v = f64::from(v.max(0.0));
        ((v / (1.0 + v)).powf(1.0 / 2.2) * 255.0).round() as u8
    };
    for (row, (_, img)) in images.iter().enumerate() {
        let se = pixel_se(img, reference);
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) as usize;
                let oy = row as u32 * h + y;
                if let Some(c) = img.rgb.get(3 * i..3 * i + 3) {
                    out.put_pixel(x, oy, image::Rgb([tone(c[0]), tone(c[1]), tone(c[2])]));
                }
                let e = se.get(i).copied().unwrap_or(0.0);
                let g = ((e.max(1e-12).log10() + 6.0) / 6.0).clamp(0.0, 1.0);
                let g = (g * 255.0).round() as u8;
                out.put_pixel(w + x, oy, image::Rgb([g, g, g]));
            }
        }
    }
    out
}

/// A CSV field: quoted (RFC 4180) when it holds a comma, a quote or a line
/// break, as a scene's file name may.
fn csv_field(text: &str) -> String {
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text.to_string()
    }
}

/// How long the reference took: unknown for one cached without its
/// `.json` (which said "rendered in NaN s").
fn rendered_in(seconds: f64) -> String {
    if seconds.is_finite() {
        format!("rendered in {seconds:.1} s")
    } else {
        "render time not recorded".to_string()
    }
}

fn write_file(path: &Path, bytes: &[u8]) -> Result<(), Box<dyn Error>> {
    Ok(super::write_output(path, bytes)?)
}

/// Renders the reference as two halves (or loads them from the cache).
fn reference(
    r: &Renderer,
    args: &ConvergeArgs,
    scene_name: &str,
    scene_json: &[u8],
) -> Result<Reference, Box<dyn Error>> {
    let half = args.ref_spp / 2;
    let seed_a = args.seed.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let seed_b = args.seed.wrapping_add(0x632b_e59b_d9b4_e019);
    let sa = r.settings(
        args.ref_integrator,
        args.ref_portal_light,
        None,
        half,
        seed_a,
    )?;
    let sb = r.settings(
        args.ref_integrator,
        args.ref_portal_light,
        None,
        half,
        seed_b,
    )?;
    // The cache key leaves out how the work is split (tile, pass length):
    // it never changes a byte of the image (DESIGN.md section 3), so a new
    // default split must not orphan a reference that took minutes.
    // Nor the portal-light method under the BSDF-only integrator, which
    // ignores it: each `--ref-portal-light` rendered the same image again.
    // Nor the points per portal where no method draws any.
    let bsdf_only = |s: &RenderSettings| s.integrator == IntegratorKind::Reference;
    let key = |s: &RenderSettings| RenderSettings {
        tile: 0,
        samples_per_pass: 0,
        portal_light: if bsdf_only(s) {
            PortalLight::None
        } else {
            s.portal_light
        },
        portal_samples: if draws_portal_points(s.integrator, s.portal_light) {
            s.portal_samples
        } else {
            0
        },
        ..s.clone()
    };
    let mut h = blake3::Hasher::new();
    h.update(scene_json);
    h.update(serde_json::to_string(&key(&sa))?.as_bytes());
    h.update(serde_json::to_string(&key(&sb))?.as_bytes());
    let hash = h.finalize().to_hex();
    let method = if sa.integrator == IntegratorKind::Reference {
        "bsdf".to_string()
    } else {
        sa.portal_light.name().to_string()
    };
    let stem = format!(
        "reference-{scene_name}-{}x{}-{}-{method}-{}spp-d{}-{}",
        sa.width,
        sa.height,
        sa.integrator.name(),
        2 * half,
        sa.max_depth,
        &hash.as_str()[..16]
    );
    let description = format!(
        "{} integrator, portal light {method}, {} spp as two halves of {half} (seeds {seed_a:#x}, {seed_b:#x}), {}x{}, max depth {}",
        sa.integrator.name(),
        2 * half,
        sa.width,
        sa.height,
        sa.max_depth
    );
    let path_a = args.out.join(format!("{stem}.a.pfm"));
    let path_b = args.out.join(format!("{stem}.b.pfm"));
    let path_json = args.out.join(format!("{stem}.json"));
    let load = |p: &Path| -> Option<Image> {
        let img = Image::from_pfm(&std::fs::read(p).ok()?).ok()?;
        (img.width == sa.width && img.height == sa.height).then_some(img)
    };
    let (a, b, seconds, cached) = match (load(&path_a), load(&path_b)) {
        (Some(a), Some(b)) => {
            let meta = std::fs::read(&path_json)
                .ok()
                .and_then(|j| serde_json::from_slice::<serde_json::Value>(&j).ok())
                .unwrap_or_default();
            // Not part of the cache key: any comment edit in the tracer
            // changes the renderer id, and a reference takes minutes. A
            // change of the estimators' expectation (a bias fixed) does
            // make a cached reference wrong, hence the warning.
            let ours = crate::render::version::renderer_id();
            let theirs = meta["renderer"].as_str().map(str::to_string);
            if theirs.as_deref() != Some(ours) {
                tell!(
                    "note: the cached reference {} was rendered by {}, this is {ours}; \
                     if the tracer's expectation changed since, delete it to render it again",
                    path_a.display(),
                    theirs.as_deref().unwrap_or("an unrecorded renderer")
                );
            }
            (
                a,
                b,
                meta["seconds"].as_f64().unwrap_or(f64::NAN),
                Some(theirs),
            )
        }
        _ => {
            tell!(
                "rendering the reference: {description} -> {}",
                path_a.display()
            );
            let (a, ta, ua) = r.render(&sa);
            let (b, tb, ub) = r.render(&sb);
            warn_unusual([ua[0] + ub[0], ua[1] + ub[1]], "reference");
            write_file(&path_a, &a.to_pfm())?;
            write_file(&path_b, &b.to_pfm())?;
            (a, b, ta + tb, None)
        }
    };
    let e = error(&a, &b);
    let image = Image::average(&a, &b);
    let reference = Reference {
        description,
        rmse: e.rmse / 2.0,
        relmse: e.relmse / 4.0,
        seconds,
        renderer: match &cached {
            Some(theirs) => theirs.clone(),
            None => Some(crate::render::version::renderer_id().to_string()),
        },
        cached: cached.is_some(),
        image,
    };
    if reference.cached {
        // The metadata say how the cached halves were made; keep them.
        return Ok(reference);
    }
    let meta = serde_json::json!({
        "scene": args.scene.display().to_string(),
        "renderer": crate::render::version::renderer_id(),
        "description": reference.description,
        "settings_a": sa,
        "settings_b": sb,
        "seconds": seconds,
        "estimated_rmse": reference.rmse,
        "estimated_relmse": reference.relmse,
        "mean": reference.image.mean(),
    });
    write_file(&path_json, serde_json::to_string_pretty(&meta)?.as_bytes())?;
    Ok(reference)
}

/// `log(y)` at `log(x)` on the piecewise-linear log-log curve through
/// `pts` (sorted by x), or `None` outside it. A segment that reaches
/// `y = 0` (a black scene renders with no error) has no logarithm: it is
/// linear in `y` (the table printed NaN).
fn interp_loglog(pts: &[(f64, f64)], x: f64) -> Option<f64> {
    pts.windows(2).find_map(|w| {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        let (lo, hi) = (x0.min(x1), x0.max(x1));
        if x < lo || x > hi {
            return None;
        }
        if (x1 - x0).abs() == 0.0 {
            return Some(y0);
        }
        let f = (x.ln() - x0.ln()) / (x1.ln() - x0.ln());
        if y0 <= 0.0 || y1 <= 0.0 {
            return Some(y0 + f * (y1 - y0));
        }
        Some((y0.ln() + f * (y1.ln() - y0.ln())).exp())
    })
}

/// Which renderer made the reference, and whether it is this one: a
/// cached reference from a tracer whose expectation has since changed
/// makes every curve plateau at the difference.
fn made_by(theirs: Option<&str>, ours: &str) -> String {
    match theirs {
        Some(t) if t == ours => format!("rendered by this renderer, `{ours}`"),
        Some(t) => format!("rendered by `{t}`, not by this run's `{ours}`"),
        None => format!("rendered by an unrecorded renderer, not known to be this run's `{ours}`"),
    }
}

/// A method's error/time curve, in ladder order.
fn curve<'p>(points: &'p [Point], method: &str) -> Vec<&'p Point> {
    points.iter().filter(|p| p.method == method).collect()
}

/// What the Monte Carlo rate predicts at `scale` times the cost of a
/// point whose measured RMSE is `rmse`: the measured MSE is the method's
/// own, which falls as 1/cost, plus the reference's `floor`, which does
/// not. A point at or below the floor has no own error left to scale.
fn scaled_rmse(rmse: f64, floor: f64, scale: f64) -> f64 {
    let own = rmse * rmse - floor;
    if own <= 0.0 {
        return rmse;
    }
    (own / scale + floor).sqrt()
}

/// RMSE of a method at wall time `t`: interpolated on its curve, else
/// extrapolated with the Monte Carlo rate (flagged), the reference's own
/// MSE `floor` held out of the scaling.
fn rmse_at(c: &[&Point], t: f64, floor: f64) -> Option<(f64, bool)> {
    let pts: Vec<(f64, f64)> = c.iter().map(|p| (p.seconds, p.rmse)).collect();
    if let Some(v) = interp_loglog(&pts, t) {
        return Some((v, false));
    }
    let first = c.first()?;
    let last = c.last()?;
    let anchor = if t < first.seconds { first } else { last };
    Some((scaled_rmse(anchor.rmse, floor, t / anchor.seconds), true))
}

/// Time a method needs to reach RMSE `target` for good: where its curve
/// crosses the target for the last time, from which on it stays at or
/// below it (the first crossing took a rung that dipped under the target
/// by chance, near the reference's noise, for a speed-up of 20x), else
/// extrapolated from its last rung with the Monte Carlo rate (flagged):
/// its own MSE, the measured one less the reference's `floor`, falls as
/// 1/time. `None` where no rate reaches: a target at or below the floor
/// (the rate cannot extrapolate through the reference's noise), or a curve
/// that has stopped falling ([`stopped_falling`]).
fn time_to(c: &[&Point], target: f64, floor: f64) -> Option<(f64, bool)> {
    let first = c.first()?;
    // Seconds at which the rate takes point `p` to the target.
    let rate = |p: &Point| {
        let (own, want) = (p.rmse * p.rmse - floor, target * target - floor);
        if own > 0.0 && want > 0.0 {
            Some(p.seconds * own / want)
        } else {
            None
        }
    };
    if target <= 0.0 {
        // No error at all: reached at once if this curve has none either,
        // else never (the rate cannot extrapolate to zero).
        return (first.rmse <= 0.0).then_some((first.seconds, false));
    }
    match c.iter().rposition(|p| p.rmse > target) {
        // At or below it from the first rung on.
        None if first.rmse == target => Some((first.seconds, false)),
        None => Some((rate(first).unwrap_or(first.seconds), true)),
        // On the (error, time) curve, between the last rung above and the
        // next.
        Some(k) if k + 1 < c.len() => {
            let w = [(c[k].rmse, c[k].seconds), (c[k + 1].rmse, c[k + 1].seconds)];
            interp_loglog(&w, target).map(|t| (t, false))
        }
        Some(_) if stopped_falling(c, floor) => None,
        Some(_) => rate(c.last()?).map(|t| (t, true)),
    }
}

/// Whether a curve's own MSE (less the reference's `floor`) has stopped
/// falling as 1/time over its last three rungs: own MSE times seconds, the
/// same all along for an unbiased method, grew by 1.6x or more at each of
/// the last two steps (a rung takes about twice its predecessor's time,
/// so a plateau doubles it). Such a curve (BSDF sampling on a point light,
/// a biased method) was extrapolated to targets it can never reach.
fn stopped_falling(c: &[&Point], floor: f64) -> bool {
    let cost = |p: &Point| (p.rmse * p.rmse - floor) * p.seconds;
    c.len() >= 3
        && c[c.len() - 3..]
            .windows(2)
            .all(|w| cost(w[1]) >= 1.6 * cost(w[0]) && cost(w[0]) > 0.0)
}

fn table(scene: &str, args: &ConvergeArgs, reference: &Reference, points: &[Point]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "### {scene}: error against time ({} s per method)\n",
        args.budget
    );
    let _ = writeln!(
        s,
        "Reference: {}; {}; its own estimated RMSE {:.3e} and relMSE {:.3e} (from the difference of its two halves), mean radiance {:.4}; {}.\n",
        reference.description,
        rendered_in(reference.seconds),
        reference.rmse,
        reference.relmse,
        reference.image.mean(),
        made_by(
            reference.renderer.as_deref(),
            crate::render::version::renderer_id()
        )
    );
    let stoch = curve(points, "stochastic");
    let stoch_last = stoch.last().copied();
    // Equal time: the longest single render every method reached.
    let t_eq = args
        .methods
        .iter()
        .filter_map(|m| curve(points, &m.label).last().map(|p| p.seconds))
        .fold(f64::INFINITY, f64::min);
    let floor = reference.rmse * reference.rmse;
    let stoch_eq = rmse_at(&stoch, t_eq, floor);
    // Stochastic's own time to its last error, which the other times are
    // put against (its last render's time put its own row below 1).
    let target = stoch_last.map_or(0.0, |p| p.rmse);
    let stoch_to = time_to(&stoch, target, floor);
    // Past half the target's MSE, the reference's own error decides which
    // rung crosses the target, not the method's.
    let noisy = floor >= 0.5 * target * target && target > 0.0;
    // Three significant digits: a budget of a second or less put 0.015 s
    // in the header as 0.02.
    let digits = (2.0 - t_eq.log10().floor()).clamp(2.0, 6.0) as usize;
    let _ = writeln!(
        s,
        "| method | spp reached | seconds | ms per spp | RMSE | relMSE | RMSE at {t_eq:.digits$} s (equal time) | RMSE / stochastic's at equal time | time to stochastic's RMSE{} | time vs stochastic |",
        stoch_last
            .map(|p| format!(" ({:.3e})", p.rmse))
            .unwrap_or_default()
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for m in &args.methods {
        let c = curve(points, &m.label);
        let Some(last) = c.last() else { continue };
        let eq = rmse_at(&c, t_eq, floor);
        let eq_s = eq
            .map(|(v, x)| format!("{}{v:.3e}", if x { "~" } else { "" }))
            .unwrap_or_else(|| "-".into());
        // Extrapolated if either side of it is.
        let ratio = match (eq, stoch_eq) {
            (Some((v, x)), Some((st, xs))) if st > 0.0 => {
                format!("{}{:.3}", if x || xs { "~" } else { "" }, v / st)
            }
            _ => "-".into(),
        };
        let (tt, tr) = match (stoch_last, time_to(&c, target, floor)) {
            _ if noisy => ("within the reference's noise".into(), "-".into()),
            (Some(sl), Some((_, true))) if m.biased() && last.rmse > sl.rmse => {
                ("not reached (biased)".into(), "-".into())
            }
            (Some(_), Some((t, extrapolated))) => {
                let mark = |x: bool| if x { "~" } else { "" };
                let ratio = match stoch_to {
                    Some((st, xs)) if st > 0.0 => {
                        format!("{}{:.3}", mark(extrapolated || xs), t / st)
                    }
                    _ => "-".into(),
                };
                (format!("{}{t:.3} s", mark(extrapolated)), ratio)
            }
            (Some(_), None) if target > 0.0 && stopped_falling(&c, floor) => {
                ("not reached (stopped falling)".into(), "-".into())
            }
            _ => ("-".into(), "-".into()),
        };
        let _ = writeln!(
            s,
            "| {}{} | {} | {:.3} | {:.1} | {:.3e} | {:.3e} | {eq_s} | {ratio} | {tt} | {tr} |",
            m.label,
            if m.biased() { " (biased)" } else { "" },
            last.spp,
            last.seconds,
            1e3 * last.seconds / f64::from(last.spp.max(1)),
            last.rmse,
            last.relmse
        );
    }
    let _ = writeln!(
        s,
        "\n`~`: extrapolated beyond the measured curve with the Monte Carlo rate: the measured MSE less the reference's own falls as 1/time. Errors include the reference's own (measured MSE = true MSE + about {floor:.3e}). A time to stochastic's RMSE is where a curve crosses it for the last time; \"stopped falling\": its own MSE times its time grew 1.6x or more at each of its last two rungs, so no rate reaches it."
    );
    if noisy {
        let _ = writeln!(
            s,
            "\nNo times to stochastic's RMSE: the reference's own MSE is at least half of it; render the reference with more samples (--ref-spp)."
        );
    }
    s
}

const COLORS: [(u8, u8, u8); 8] = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
];

fn register_font() -> Result<(), String> {
    static FONT: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    FONT.get_or_init(|| {
        plotters::style::register_font(
            "sans-serif",
            plotters::style::FontStyle::Normal,
            dejavu::sans::regular(),
        )
        .map_err(|_| "cannot load the bundled DejaVu Sans font".to_string())
    })
    .clone()
}

/// RMSE against wall time, log-log, one line per method; the reference's
/// own estimated RMSE as a dashed line.
pub fn plot(
    path: &Path,
    scene: &str,
    methods: &[Method],
    points: &[Point],
    ref_rmse: f64,
) -> Result<(), Box<dyn Error>> {
    register_font()?;
    // Drawn into memory and encoded with our own `image`: plotters' file
    // encoder would build a second, older copy of the image crate.
    let mut rgb = vec![0u8; PLOT_SIZE.0 as usize * PLOT_SIZE.1 as usize * 3];
    let at = |e: &dyn std::fmt::Display| format!("{}: {e}", path.display());
    draw_plot(&mut rgb, scene, methods, points, ref_rmse).map_err(|e| at(&e))?;
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &rgb,
        PLOT_SIZE.0,
        PLOT_SIZE.1,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| at(&e))?;
    // (Its errors name the path already.)
    write_file(path, &png)
}

/// The plot's size in pixels.
const PLOT_SIZE: (u32, u32) = (900, 640);

/// Draws [`plot`]'s chart into `rgb`, [`PLOT_SIZE`] pixels of RGB8, row
/// by row from the top.
fn draw_plot(
    rgb: &mut [u8],
    scene: &str,
    methods: &[Method],
    points: &[Point],
    ref_rmse: f64,
) -> Result<(), Box<dyn Error>> {
    use plotters::prelude::*;
    let pos = |v: f64| v.is_finite() && v > 0.0;
    let xs: Vec<f64> = points
        .iter()
        .map(|p| p.seconds)
        .filter(|&v| pos(v))
        .collect();
    let mut ys: Vec<f64> = points.iter().map(|p| p.rmse).filter(|&v| pos(v)).collect();
    if pos(ref_rmse) {
        ys.push(ref_rmse);
    }
    let range = |v: &[f64]| {
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(0.0, f64::max);
        if lo.is_finite() && hi > 0.0 {
            (lo / 1.5, hi * 1.5)
        } else {
            (1e-3, 1.0)
        }
    };
    let (x0, x1) = range(&xs);
    let (y0, y1) = range(&ys);
    let root = BitMapBackend::with_buffer(rgb, PLOT_SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{scene}: RMSE against wall time"),
            ("sans-serif", 24),
        )
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(80)
        .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("wall time of one render (s)")
        .y_desc("RMSE of linear radiance")
        // Renders under a millisecond all read 0.000 in fixed point.
        .x_label_formatter(&|v| {
            if *v >= 0.01 {
                format!("{v:.3}")
            } else {
                format!("{v:.1e}")
            }
        })
        .y_label_formatter(&|v| format!("{v:.1e}"))
        .label_style(("sans-serif", 14))
        .draw()?;
    for (i, m) in methods.iter().enumerate() {
        let (r, g, b) = COLORS[i % COLORS.len()];
        let color = RGBColor(r, g, b);
        let data: Vec<(f64, f64)> = curve(points, &m.label)
            .iter()
            .filter(|p| pos(p.seconds) && pos(p.rmse))
            .map(|p| (p.seconds, p.rmse))
            .collect();
        let label = if m.biased() {
            format!("{} (biased)", m.label)
        } else {
            m.label.clone()
        };
        chart
            .draw_series(LineSeries::new(data, color.stroke_width(2)).point_size(3))?
            .label(label)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    if pos(ref_rmse) {
        chart
            .draw_series(DashedLineSeries::new(
                vec![(x0, ref_rmse), (x1, ref_rmse)],
                6,
                4,
                BLACK.stroke_width(1),
            ))?
            .label("reference's own RMSE")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::LowerLeft)
        .draw()?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pfm_round_trip() {
        let img = Image {
            width: 3,
            height: 2,
            rgb: (0..18).map(|i| i as f32 * 0.5).collect(),
        };
        assert_eq!(Image::from_pfm(&img.to_pfm()), Ok(img));
    }

    #[test]
    fn pfm_rejects_garbage() {
        assert!(Image::from_pfm(b"P6\n1 1\n255\n").is_err());
        assert!(Image::from_pfm(b"PF\n2 2\n-1.0\n\0\0").is_err());
        assert!(Image::from_pfm(b"PF\n").is_err());
        // A damaged cached reference: the size wrapped to 0 bytes, passed
        // the length check, and the allocation panicked.
        assert!(Image::from_pfm(b"PF\n2147483648 2147483648\n-1.0\n").is_err());
        assert!(Image::from_pfm(b"PF\n4294967295 4294967295\n-1.0\n").is_err());
    }

    #[test]
    fn error_of_identical_images_is_zero() {
        let a = Image {
            width: 1,
            height: 1,
            rgb: vec![1.0, 2.0, 3.0],
        };
        let e = error(&a, &a);
        assert_eq!((e.rmse, e.relmse), (0.0, 0.0));
        let b = Image {
            rgb: vec![2.0, 3.0, 4.0],
            ..a.clone()
        };
        assert!((error(&b, &a).rmse - 1.0).abs() < 1e-12);
    }

    #[test]
    fn error_share_finds_where_the_error_is() {
        // 10x20 pixels, pixels 0 and 1 bright in the reference (the
        // brightest 1 % is 2 pixels).
        let mut reference = Image {
            width: 10,
            height: 20,
            rgb: vec![0.5; 600],
        };
        reference.rgb[..6].fill(20.0);
        let mut img = reference.clone();
        img.rgb[..3].fill(18.0);
        let e = error_share(&img, &reference);
        assert_eq!((e.worst_1pct, e.brightest_1pct), (1.0, 1.0));
        assert_eq!(e.rmse_without_brightest, 0.0);
        // The same error on every pixel (exact in f32): each 1 % holds 1 %.
        let flat = Image {
            rgb: reference.rgb.iter().map(|v| v + 0.125).collect(),
            ..reference.clone()
        };
        let e = error_share(&flat, &reference);
        assert!((e.worst_1pct - 0.01).abs() < 1e-9, "{e:?}");
        assert!((e.brightest_1pct - 0.01).abs() < 1e-9, "{e:?}");
        assert!((e.rmse_without_brightest - (0.99f64 * 0.015625).sqrt()).abs() < 1e-12);
        let maps = error_maps(&[("a".into(), img), ("b".into(), flat)], &reference);
        assert_eq!(maps.dimensions(), (20, 40));
    }

    #[test]
    fn csv_fields_and_unknown_times_are_written_as_meant() {
        assert_eq!(csv_field("light-blocked"), "light-blocked");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(rendered_in(23.46), "rendered in 23.5 s");
        assert_eq!(rendered_in(f64::NAN), "render time not recorded");
    }

    #[test]
    fn methods_parse() {
        assert_eq!(
            parse_method("mis").map(|m| m.portal_light),
            Ok(PortalLight::Mis)
        );
        assert!(parse_method("reference").is_ok_and(|m| !m.biased()));
        assert!(parse_method("center").is_ok_and(|m| m.biased()));
        assert!(parse_method("bogus").is_err());
        let m = parse_method("stochastic:16");
        assert_eq!(
            m.as_ref().map(|m| (m.label.as_str(), m.portal_samples)),
            Ok(("stochastic:16", Some(16)))
        );
        assert!(parse_method("stochastic:0").is_err());
        assert!(parse_method("stochastic:x").is_err());
        for counted in ["naive:4", "stochastic:4", "mis:4"] {
            assert!(parse_method(counted).is_ok(), "{counted}");
        }
        for uncounted in [
            "none:4",
            "center:4",
            "image:4",
            "reference:4",
            "bsdf-only:4",
        ] {
            let e = parse_method(uncounted);
            assert!(
                e.as_ref()
                    .is_err_and(|e| e.contains("would change nothing")),
                "{uncounted}: {e:?}"
            );
        }
    }

    #[test]
    fn bad_methods_and_ladders_are_refused_before_any_render() {
        let base = SettingsOverrides::default();
        let defaults = SceneDefaults::default();
        let methods = |list: &[&str]| -> Vec<Method> {
            list.iter().filter_map(|m| parse_method(m).ok()).collect()
        };
        let all = methods(&["none", "mis", "stochastic:16", "reference"]);
        assert_eq!(all.len(), 4);
        assert_eq!(check_ladders(&all, &base, &defaults, 65536, 1), Ok(()));
        let bad = methods(&["mis", "mis:99999"]);
        let e = check_ladders(&bad, &base, &defaults, 64, 1);
        assert!(
            e.as_ref()
                .is_err_and(|e| e.contains("`mis:99999`") && e.contains("portal_samples")),
            "{e:?}"
        );
        let e = check_ladders(&all, &base, &defaults, 1 << 17, 1);
        assert!(e.as_ref().is_err_and(|e| e.contains("--max-spp")), "{e:?}");
        // One render under two names: one count per portal is the default.
        let twice = methods(&["none", "stochastic", "stochastic:1"]);
        let e = check_ladders(&twice, &base, &defaults, 64, 1);
        assert!(
            e.as_ref()
                .is_err_and(|e| e.contains("`stochastic` and `stochastic:1` are the same")),
            "{e:?}"
        );
        assert_eq!(
            check_ladders(
                &methods(&["stochastic", "stochastic:2"]),
                &base,
                &defaults,
                64,
                1
            ),
            Ok(())
        );
        // A shared option's error is not a method's.
        let deep = SettingsOverrides {
            max_depth: Some(65),
            ..SettingsOverrides::default()
        };
        let e = check_ladders(&all, &deep, &defaults, 64, 1);
        assert!(
            e.as_ref()
                .is_err_and(|e| e.contains("max_depth") && !e.contains("--methods")),
            "{e:?}"
        );
    }

    #[test]
    fn time_to_interpolates_and_extrapolates() {
        let mk = |spp, seconds: f64, rmse: f64| Point {
            method: "m".into(),
            spp,
            seconds,
            rmse,
            relmse: 0.0,
        };
        let pts = [mk(1, 1.0, 1.0), mk(4, 4.0, 0.5)];
        let c: Vec<&Point> = pts.iter().collect();
        let (t, x) = time_to(&c, 0.5, 0.0).unwrap_or((0.0, true));
        assert!(!x && (t - 4.0).abs() < 1e-9);
        let (t, x) = time_to(&c, 0.25, 0.0).unwrap_or((0.0, false));
        assert!(x && (t - 16.0).abs() < 1e-9);
        let (v, x) = rmse_at(&c, 2.0, 0.0).unwrap_or((0.0, true));
        assert!(!x && (v - 0.5f64.sqrt()).abs() < 1e-9);
        // A black scene: no error anywhere, and no NaN in the table.
        let black = [mk(1, 1.0, 0.0), mk(4, 4.0, 0.0)];
        let b: Vec<&Point> = black.iter().collect();
        assert_eq!(rmse_at(&b, 2.0, 0.0), Some((0.0, false)));
        assert_eq!(time_to(&b, 0.0, 0.0), Some((1.0, false)));
        assert_eq!(time_to(&c, 0.0, 0.0), None, "a noisy curve never reaches 0");
    }

    /// The time to a target is where the curve crosses it for the last
    /// time: a rung that dipped under it by chance (noise near the
    /// reference's) made the first crossing 3x too early. A curve that has
    /// stopped falling is not extrapolated; one falling at the Monte Carlo
    /// rate is.
    #[test]
    fn time_to_takes_the_last_crossing_and_no_plateau() {
        let mk = |seconds: f64, rmse: f64| Point {
            method: "m".into(),
            spp: 1,
            seconds,
            rmse,
            relmse: 0.0,
        };
        let noisy = [mk(1.0, 1.0), mk(2.0, 0.4), mk(4.0, 0.6), mk(8.0, 0.45)];
        let c: Vec<&Point> = noisy.iter().collect();
        let (t, x) = time_to(&c, 0.5, 0.0).unwrap_or((0.0, true));
        assert!(!x && t > 4.0 && t < 8.0, "{t}");
        let flat = [
            mk(1.0, 0.36),
            mk(2.0, 0.357),
            mk(4.0, 0.357),
            mk(8.0, 0.357),
        ];
        let c: Vec<&Point> = flat.iter().collect();
        assert!(stopped_falling(&c, 0.0));
        assert_eq!(time_to(&c, 0.17, 0.0), None);
        let falling = [mk(1.0, 1.0), mk(2.0, 0.5f64.sqrt()), mk(4.0, 0.5)];
        let c: Vec<&Point> = falling.iter().collect();
        assert!(!stopped_falling(&c, 0.0));
        let (t, x) = time_to(&c, 0.25, 0.0).unwrap_or((0.0, false));
        assert!(x && (t - 16.0).abs() < 1e-9, "{t}");
    }

    /// Measured MSE = own MSE (falling as 1/time) + the reference's; only
    /// the own part is scaled. Own MSE 1 at 1 s, 0.25 at 4 s, reference
    /// 0.09: own 0.0625 takes 16 s (scaling the measured 0.34 would say
    /// 8.9 s).
    #[test]
    fn extrapolation_holds_the_references_error_out() {
        let floor = 0.09;
        let mk = |spp, seconds: f64, own: f64| Point {
            method: "m".into(),
            spp,
            seconds,
            rmse: (own + floor).sqrt(),
            relmse: 0.0,
        };
        let pts = [mk(1, 1.0, 1.0), mk(4, 4.0, 0.25)];
        let c: Vec<&Point> = pts.iter().collect();
        let (t, x) = time_to(&c, (0.0625f64 + floor).sqrt(), floor).unwrap_or((0.0, false));
        assert!(x && (t - 16.0).abs() < 1e-9, "{t}");
        let (v, x) = rmse_at(&c, 16.0, floor).unwrap_or((0.0, false));
        assert!(x && (v - (0.0625f64 + floor).sqrt()).abs() < 1e-12, "{v}");
        // Backwards from the first rung: own MSE 4 at 0.25 s.
        let (v, x) = rmse_at(&c, 0.25, floor).unwrap_or((0.0, false));
        assert!(x && (v - (4.0f64 + floor).sqrt()).abs() < 1e-12, "{v}");
        // Below the reference's own error no rate reaches.
        assert_eq!(time_to(&c, 0.3, floor), None);
        assert_eq!(time_to(&c, 0.2, floor), None);
    }

    #[test]
    fn the_table_says_which_renderer_made_the_reference() {
        assert_eq!(made_by(Some("a"), "a"), "rendered by this renderer, `a`");
        assert!(made_by(Some("b"), "a").contains("not by this run's `a`"));
        assert!(made_by(None, "a").contains("unrecorded"));
    }
}
