//! The `portalfarm` command line. `main.rs` only calls [`main`].
//!
//! - `render`: a local render with a progress bar and a one-line summary,
//!   refused first if it would not fit in memory ([`memory`]).
//! - `convert`: scene files between the `.obj`-extended format and JSON.
//! - `converge`: error against wall time per portal-light method ([`converge`]).
//! - `serve`, `coordinator`, `worker`, `submit`: the farm roles ([`farm`]).
//! - `health`: a health probe, GET a URL and exit 0 on 200 ([`farm`]).
//!
//! Output goes through `say!` and `tell!`, never `println!`/`eprintln!`
//! (clippy's `disallowed_macros`, on here): those panic when the reader
//! is gone.
#![warn(clippy::disallowed_macros)]

/// `println!` that never panics: a reader gone (`| head`) is no error of
/// ours, so a broken pipe is ignored (the render or the job is done all
/// the same), and any other failure to write is warned of on stderr.
macro_rules! say {
    ($($arg:tt)*) => {
        $crate::cli::say_line(format_args!($($arg)*))
    };
}

/// `eprintln!` that never panics: standard error closed (`2>&1 | head`)
/// loses the message, not the run.
macro_rules! tell {
    ($($arg:tt)*) => {
        $crate::cli::tell_line(format_args!($($arg)*))
    };
}

pub mod converge;
pub mod farm;
pub mod memory;

use std::error::Error;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use clap::{CommandFactory, FromArgMatches, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use crate::render::integrator::Context;
use crate::render::output::{self, ImageFormat};
use crate::render::{
    IntegratorKind, Limits, PortalLight, SettingsOverrides, render_frame, render_sample,
};
use crate::scene::{Scene, parse};

pub(crate) fn say_line(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let written = writeln!(std::io::stdout().lock(), "{args}");
    if let Err(e) = written
        && e.kind() != std::io::ErrorKind::BrokenPipe
    {
        tell_line(format_args!("warning: writing to standard output: {e}"));
    }
}

pub(crate) fn tell_line(args: std::fmt::Arguments<'_>) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "{args}");
}

/// Render settings on the command line (`render`, `submit`);
/// unset ones take the scene's defaults.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RenderOpts {
    /// Image width in pixels (default: the scene's `resolution`, else 320).
    #[arg(long, value_parser = image_side())]
    pub width: Option<u32>,
    /// Image height in pixels (default: the scene's `resolution`, else 240).
    #[arg(long, value_parser = image_side())]
    pub height: Option<u32>,
    /// Samples per pixel (default: the scene's `samples`, else 16).
    #[arg(long)]
    pub spp: Option<u32>,
    /// Seed of every sample's random numbers (same seed, same image;
    /// default 0).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Tile edge in pixels (default 32).
    #[arg(long)]
    pub tile: Option<u32>,
    /// Samples per pixel in one work unit on a farm, where the first pass
    /// is a quick full preview (default: spp/8 within 1 to 64, raised until
    /// a unit holds 65,536 pixel samples, at most spp). `render` only
    /// checks it: a local render takes each tile's samples at once. Like
    /// `--tile`, it never changes the image.
    #[arg(long)]
    pub samples_per_pass: Option<u32>,
    /// Light transport (default: path).
    #[arg(long, value_enum)]
    pub integrator: Option<IntegratorKind>,
    /// How light through portals is estimated (default: mis; see README).
    #[arg(long, value_enum)]
    pub portal_light: Option<PortalLight>,
    /// Points sampled per portal per shading point (stochastic, naive, mis;
    /// default 1).
    #[arg(long)]
    pub portal_samples: Option<u32>,
    /// Surface bounces along a path (default 8).
    #[arg(long)]
    pub max_depth: Option<u32>,
    /// Portal traversals along a path, counted apart from bounces
    /// (default 8).
    #[arg(long)]
    pub max_portal_depth: Option<u32>,
}

impl RenderOpts {
    pub fn overrides(&self) -> SettingsOverrides {
        SettingsOverrides {
            width: self.width,
            height: self.height,
            spp: self.spp,
            seed: self.seed,
            tile: self.tile,
            samples_per_pass: self.samples_per_pass,
            integrator: self.integrator,
            portal_light: self.portal_light,
            portal_samples: self.portal_samples,
            max_depth: self.max_depth,
            max_portal_depth: self.max_portal_depth,
        }
    }
}

#[derive(Debug, Parser)]
#[command(
    name = "portalfarm",
    version,
    about = "Ray tracing scenes with viewing portals, locally or on a render farm"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Render a scene locally.
    Render(RenderArgs),
    /// Convert a scene between the .obj-extended format and JSON (by extension).
    Convert(ConvertArgs),
    /// Error against wall time for each portal-lighting method.
    Converge(converge::ConvergeArgs),
    /// Coordinator plus one in-process worker, in one process.
    Serve(farm::ServeArgs),
    /// The coordinator alone (REST API, scheduler, store).
    Coordinator(farm::CoordinatorArgs),
    /// A worker that renders units leased from a coordinator.
    ///
    /// SIGTERM or Ctrl-C stops it: it sends the results it holds (for a few
    /// seconds at most) and gives its leases back. A second signal while it
    /// stops exits at once (status 1); leases not given back then lapse
    /// within the coordinator's --lease-ms.
    Worker(farm::WorkerArgs),
    /// Submit a scene to a coordinator, optionally wait and save the image.
    Submit(farm::SubmitArgs),
    /// Health probe: GET a URL (http or https), exit 0 when it answers 200.
    Health(farm::HealthArgs),
}

#[derive(Debug, clap::Args)]
struct RenderArgs {
    /// Scene file (.obj-extended or .json).
    scene: PathBuf,
    /// Output image: .png (8-bit sRGB), .pfm or .exr (linear float).
    /// Default: the scene's path with .png (`scenes/x.obj` -> `scenes/x.png`).
    #[arg(short, long)]
    output: Option<PathBuf>,
    #[command(flatten)]
    opts: RenderOpts,
    /// Worker threads (default, or 0: all cores; at most 256). Never
    /// changes the image.
    #[arg(long, value_parser = threads_parser())]
    threads: Option<usize>,
    /// Trace one sample `x,y,s` and print its radiance instead of rendering.
    /// No image is written, so `-o` with it is an error.
    #[arg(long, value_parser = parse_debug_pixel, conflicts_with = "output")]
    debug_pixel: Option<(u32, u32, u32)>,
    /// No progress bar.
    #[arg(long, short)]
    quiet: bool,
    /// Render even if the film and image seem not to fit in the memory
    /// that is free (checked before the render starts).
    #[arg(long)]
    no_memory_check: bool,
}

#[derive(Debug, clap::Args)]
struct ConvertArgs {
    /// Input scene (.obj-extended or .json).
    input: PathBuf,
    /// Output scene (.json or .obj).
    #[arg(short, long)]
    output: PathBuf,
}

/// `desc` in the format `output`'s extension names, in any case (as
/// `load_file` reads `.JSON`); an error for a text too large to be read
/// back as a scene (a file no command could open).
fn converted(desc: &crate::scene::SceneDesc, output: &Path) -> Result<String, Box<dyn Error>> {
    let ext = output.extension().and_then(|e| e.to_str()).unwrap_or("");
    let text = if ext.eq_ignore_ascii_case("json") {
        crate::scene::write::to_json(desc)?
    } else if ext.eq_ignore_ascii_case("obj") {
        crate::scene::write::to_obj(desc).map_err(|e| format!("{}: {e}", output.display()))?
    } else {
        return Err(format!("{}: write .json or .obj", output.display()).into());
    };
    let max = crate::scene::validate::Limits::default().max_scene_bytes;
    if text.len() > max {
        return Err(format!(
            "{}: the scene would be {} bytes, above the {max} a scene file may have \
             (it could not be read back); nothing written",
            output.display(),
            text.len()
        )
        .into());
    }
    Ok(text)
}

/// Most `--threads` of `render` and `converge`, as many as a farm worker
/// renders on; without a bound `--threads 100000` spends its time creating
/// threads.
pub const MAX_THREADS: u64 = 256;

/// `--width`/`--height`: what a scene's `resolution` may be, refused here
/// rather than after the scene is read (or, for `submit`, by the coordinator).
pub(crate) fn image_side() -> clap::builder::RangedU64ValueParser<u32> {
    clap::builder::RangedU64ValueParser::<u32>::new()
        .range(1..=u64::from(crate::render::MAX_IMAGE_SIDE))
}

/// `--threads`: 0 (all cores) to [`MAX_THREADS`].
pub(crate) fn threads_parser() -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::<usize>::new().range(0..=MAX_THREADS)
}

fn parse_debug_pixel(s: &str) -> Result<(u32, u32, u32), String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [x, y, n] = parts.as_slice() else {
        return Err("expected x,y,s".into());
    };
    let num = |v: &str| v.parse::<u32>().map_err(|e| format!("`{v}`: {e}"));
    Ok((num(x)?, num(y)?, num(n)?))
}

pub fn main() -> ExitCode {
    // `--version` names the renderer too: processes of one farm must agree
    // on it (render::version).
    let matches = Cli::command()
        .version(crate::render::version::renderer_id())
        .get_matches();
    let cli = match Cli::from_arg_matches(&matches) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    init_tracing();
    let result = match cli.command {
        Command::Render(a) => render(a),
        Command::Convert(a) => convert(a),
        Command::Converge(a) => converge::run(a),
        Command::Serve(a) => farm::run_serve(a),
        Command::Coordinator(a) => farm::run_coordinator(a),
        Command::Worker(a) => farm::run_worker(a),
        Command::Submit(a) => farm::run_submit(a),
        Command::Health(a) => farm::run_health(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            tell!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Logs to stderr, level from `RUST_LOG` (default `info`, without the
/// certificate verifier's own ERROR line for an untrusted certificate,
/// which the error the command returns already says, with what to do); a
/// second call is a no-op.
pub(crate) fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| {
        tracing_subscriber::EnvFilter::new("info,rustls_platform_verifier=off")
    });
    use std::io::IsTerminal;
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not in log files.
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}

/// Loads and builds a scene file, errors carrying file and line.
pub fn load_scene(path: &Path) -> Result<(crate::scene::SceneDesc, Scene), Box<dyn Error>> {
    let desc = parse::load_file(path)?;
    let scene = Scene::build(&desc).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok((desc, scene))
}

fn render(args: RenderArgs) -> Result<(), Box<dyn Error>> {
    let (desc, scene) = load_scene(&args.scene)?;
    let settings = args
        .opts
        .overrides()
        .resolve(&desc.defaults, &Limits::default())?;
    if let Some((x, y, s)) = args.debug_pixel {
        if x >= settings.width || y >= settings.height || s >= settings.spp {
            return Err(format!(
                "--debug-pixel {x},{y},{s} is outside {}x{} at {} spp",
                settings.width, settings.height, settings.spp
            )
            .into());
        }
        let ctx = Context::new(&scene, &settings);
        let (l, stats) = render_sample(&ctx, x, y, s);
        // The bits and the renderer too: two hosts that print the same
        // renderer must print the same bits (DESIGN section 3).
        say!(
            "pixel ({x}, {y}) sample {s}: radiance {:.9} {:.9} {:.9}, {} rays\n\
             bits {:016x} {:016x} {:016x}, renderer {}",
            l.x,
            l.y,
            l.z,
            stats.rays,
            l.x.to_bits(),
            l.y.to_bits(),
            l.z.to_bits(),
            crate::render::version::renderer_id()
        );
        return Ok(());
    }
    let output = args
        .output
        .unwrap_or_else(|| args.scene.with_extension("png"));
    let format = ImageFormat::from_path(&output).ok_or_else(|| {
        format!(
            "{}: unknown image format (use .png, .pfm or .exr)",
            output.display()
        )
    })?;
    // Before the render: a long one must not be lost to a typo.
    check_not_input(&output, &args.scene)?;
    check_output_writable(&output)?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()?;
    // Nor to an allocation that fails (or the OOM killer) minutes in.
    if !args.no_memory_check {
        let pixels = u64::from(settings.width) * u64::from(settings.height);
        let in_flight = memory::tiles_in_flight(
            settings.width,
            settings.height,
            settings.tile,
            pool.current_num_threads(),
        );
        memory::check(
            memory::render_peak(pixels, in_flight, format),
            memory::free(),
            &format!(
                "rendering {}x{} to {}",
                settings.width,
                settings.height,
                format.name()
            ),
        )?;
    }
    let total = u64::from(settings.width) * u64::from(settings.height) * u64::from(settings.spp);
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {percent:>3}% {elapsed} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let start = Instant::now();
    let (film, stats) =
        pool.install(|| render_frame(&scene, &settings, &|done| bar.set_position(done)));
    let secs = start.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let bytes = output::encode(&film, format)?;
    write_output(&output, &bytes)?;
    let first = stats.non_finite.first.iter().map(|n| [n.x, n.y, n.sample]);
    warn_samples(first, stats.non_finite.count, stats.clipped);
    say!(
        "{}x{}, {} spp, {:.3} s, {:.1} M rays, {:.2} M rays/s -> {}",
        settings.width,
        settings.height,
        settings.spp,
        secs,
        stats.rays as f64 / 1e6,
        stats.rays as f64 / 1e6 / secs.max(1e-9),
        output.display()
    );
    Ok(())
}

/// Refuses an output that is the scene file itself: `render scene.png`
/// wrote its image over the scene (the default output is the scene's name
/// with `.png`), and `convert a.obj -o a.obj` rewrote it without its
/// comments.
pub(crate) fn check_not_input(output: &Path, input: &Path) -> Result<(), String> {
    if same_file(output, input) {
        return Err(format!(
            "{}: is the scene file itself; name another output with -o",
            output.display()
        ));
    }
    Ok(())
}

/// Whether two paths are one file: another spelling, a symbolic link, or
/// (on Unix) a hard link, which an image written in place (a read-only
/// folder's fallback) would write through.
fn same_file(a: &Path, b: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        match (std::fs::metadata(a), std::fs::metadata(b)) {
            (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
            _ => false,
        }
    }
    #[cfg(not(unix))]
    {
        match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
            (Ok(a), Ok(b)) => a == b,
            _ => false,
        }
    }
}

fn convert(args: ConvertArgs) -> Result<(), Box<dyn Error>> {
    check_not_input(&args.output, &args.input)?;
    let desc = parse::load_file(&args.input)?;
    let text = converted(&desc, &args.output)?;
    write_output(&args.output, text.as_bytes())?;
    Ok(())
}

/// Warns of an image's unusual samples, locally rendered or a farm job's:
/// the first few non-finite ones by `[x, y, sample]`, how many in all, and
/// how many were clipped.
pub(crate) fn warn_samples(first: impl Iterator<Item = [u32; 3]>, non_finite: u64, clipped: u64) {
    for [x, y, s] in first.take(5) {
        tell!("warning: non-finite sample at pixel ({x}, {y}) sample {s} (counted as zero)");
    }
    if non_finite > 5 {
        tell!("warning: {non_finite} non-finite samples in all");
    }
    if clipped > 0 {
        tell!(
            "warning: {clipped} samples clipped at radiance 2^31 in some channel (added at that \
             bound; the image is darker there than the scene)"
        );
    }
}

/// Writes an output (an image, a converted scene, a table), the path in
/// the error (a bare "No such file or directory" after a long render does
/// not say which file). Into a file beside it first, then renamed over it:
/// interrupted (Ctrl-C, a full disk), the write left a cut file at the
/// path, or cut the one that was there. Where that cannot
/// be done (a folder this user may not write to, a file bind-mounted into
/// a container), the path is written directly, as before, and so is
/// anything there that is not a regular file: a symlink's target (a rename
/// would replace the link), a named pipe or a device (a rename replaced a
/// pipe with a file, and its reader got nothing).
pub(crate) fn write_output(path: &Path, bytes: &[u8]) -> Result<(), String> {
    write_output_via(path, bytes, write_part)
}

/// How writing the file beside the output failed.
#[derive(Debug)]
enum PartError {
    /// It could not be made: the folder is not this user's to write to
    /// (or does not exist, which the direct write reports).
    Create(std::io::Error),
    /// Made, but its bytes or their sync failed: a full disk or an I/O
    /// error, which a direct write would meet too, after truncating the
    /// file that is there.
    Write(std::io::Error),
}

/// Writes and syncs the part file. Synced before the rename: after a power
/// loss the path holds the old file or the whole new one, never a new name
/// on empty blocks.
fn write_part(part: &Path, bytes: &[u8]) -> Result<(), PartError> {
    let mut f = std::fs::File::create(part).map_err(PartError::Create)?;
    std::io::Write::write_all(&mut f, bytes).map_err(PartError::Write)?;
    match f.sync_all() {
        // A file system that cannot sync (some FUSE and network ones): the
        // rename still replaces the file whole.
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::Unsupported | std::io::ErrorKind::InvalidInput
            ) =>
        {
            Ok(())
        }
        r => r.map_err(PartError::Write),
    }
}

/// [`write_output`] with the part file written by `write` (tests inject a
/// full disk).
fn write_output_via(
    path: &Path,
    bytes: &[u8],
    write: impl FnOnce(&Path, &[u8]) -> Result<(), PartError>,
) -> Result<(), String> {
    let named = |e: std::io::Error| format!("{}: {e}", path.display());
    let in_place = path
        .symlink_metadata()
        .is_ok_and(|m| !m.file_type().is_file());
    // Room for the new bytes where the old file is, though not beside it:
    // writing over it frees its blocks first (no new inode either).
    let fits_over_old = path
        .metadata()
        .is_ok_and(|m| m.is_file() && m.len() >= bytes.len() as u64);
    if let Some(part) = part_path(path).filter(|_| !in_place) {
        match write(&part, bytes) {
            Ok(()) => match std::fs::rename(&part, path) {
                Ok(()) => return Ok(()),
                // A bind-mounted file, a folder in the way: written
                // directly (or refused there, with the path).
                Err(_) => {
                    let _ = std::fs::remove_file(&part);
                }
            },
            Err(PartError::Create(e)) if no_space(&e) && !fits_over_old => {
                return Err(named(e));
            }
            Err(PartError::Create(_)) => {}
            Err(PartError::Write(e)) if no_space(&e) && fits_over_old => {
                let _ = std::fs::remove_file(&part);
            }
            // Not the direct write: it would empty the file there first
            // and fail the same way, losing the image it held.
            Err(PartError::Write(e)) => {
                let _ = std::fs::remove_file(&part);
                return Err(named(e));
            }
        }
    }
    std::fs::write(path, bytes).map_err(named)
}

/// A full disk or quota: writing the path directly would fail too, after
/// truncating it.
fn no_space(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    )
}

/// The file beside `path` its bytes go to before the rename,
/// `.NAME.PID.part`; `None` for a path with no file name.
fn part_path(path: &Path) -> Option<PathBuf> {
    let name = path.file_name()?;
    let mut part = std::ffi::OsString::from(".");
    part.push(name);
    part.push(format!(".{}.part", std::process::id()));
    Some(path.with_file_name(part))
}

/// An error naming the path if the output cannot be written there: its
/// folder does not exist, the path is or names a folder (`x.png/`), or
/// neither a file beside it nor the path itself can be opened for writing.
/// Checked before rendering, so a render is not lost when its write fails
/// (`-o` a folder, or a read-only place, failed only once the render was
/// done).
pub(crate) fn check_output_writable(output: &Path) -> Result<(), String> {
    // `dir/x.png/` has the name `x.png`; not being a folder, and with a
    // part file creatable beside it, it passed the checks below, and only
    // the write after the render failed on it.
    let raw = output.as_os_str().as_encoded_bytes();
    if raw.ends_with(b"/") || raw.ends_with(b"/.") || output.file_name().is_none() {
        return Err(format!("{}: names a folder, not a file", output.display()));
    }
    let dir = output.parent().filter(|d| !d.as_os_str().is_empty());
    if let Some(dir) = dir
        && !dir.is_dir()
    {
        return Err(format!("{}: no such folder for the image", dir.display()));
    }
    if output.is_dir() {
        return Err(format!("{}: is a folder", output.display()));
    }
    // The part file `write_output` will write, made and removed.
    let beside = match part_path(output) {
        Some(part) => {
            let probe = || {
                std::fs::OpenOptions::new()
                    .write(true)
                    .create_new(true)
                    .open(&part)
                    .map(|_| ())
            };
            let made = match probe() {
                // Left by an earlier process of this pid, killed while it
                // wrote (in a container every run is pid 1), which
                // `write_output` would replace: refused as "File exists",
                // and removed, so only the first run after was refused.
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    std::fs::remove_file(&part).and_then(|()| probe())
                }
                other => other,
            };
            if made.is_ok() {
                let _ = std::fs::remove_file(&part);
            }
            made
        }
        None => Err(std::io::Error::other("no file name")),
    };
    // (A file bind-mounted into a read-only folder is still written in
    // place: opened to append, it is not changed.)
    let in_place = || {
        std::fs::OpenOptions::new()
            .append(true)
            .open(output)
            .map(|_| ())
    };
    match beside {
        Ok(()) => Ok(()),
        Err(_) if output.exists() && in_place().is_ok() => Ok(()),
        Err(e) => Err(format!("{}: cannot be written: {e}", output.display())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A part file of this pid left by a process killed while it wrote (in
    /// a container every run is pid 1) does not make a writable folder
    /// look unwritable, and is gone after the check.
    #[test]
    fn a_stale_part_file_does_not_refuse_the_output() {
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("x.png");
        let part = part_path(&out).expect("a part path");
        std::fs::write(&part, b"cut image").expect("stale part");
        assert_eq!(check_output_writable(&out), Ok(()));
        assert!(!part.exists());
        assert!(!out.exists());
    }

    /// A disk that fills while the image is written beside the old one:
    /// the old one stays whole, nothing is left beside it, and the error
    /// names the path (the direct write it fell back to emptied the old
    /// image and left a cut one).
    #[test]
    fn a_full_disk_keeps_the_image_that_was_there() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a.png");
        std::fs::write(&path, b"old image").expect("old image");
        let full = |part: &Path, bytes: &[u8]| {
            let _ = std::fs::write(part, &bytes[..bytes.len() / 2]);
            Err(PartError::Write(std::io::ErrorKind::StorageFull.into()))
        };
        let e = write_output_via(&path, b"the new image", full).expect_err("disk full");
        // (The old image is shorter: writing over it would not fit either.)
        assert!(e.starts_with(&format!("{}: ", path.display())), "{e}");
        assert_eq!(std::fs::read(&path).expect("read"), b"old image");
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 1);
        // No room for the part file's name either: refused the same way.
        let no_inode =
            |_: &Path, _: &[u8]| Err(PartError::Create(std::io::ErrorKind::StorageFull.into()));
        assert!(write_output_via(&path, b"a longer new image", no_inode).is_err());
        assert_eq!(std::fs::read(&path).expect("read"), b"old image");
        // Room for a copy only over the old one: written over it.
        assert_eq!(write_output_via(&path, b"new", full), Ok(()));
        assert_eq!(std::fs::read(&path).expect("read"), b"new");
        assert_eq!(write_output_via(&path, b"old", no_inode), Ok(()));
        assert_eq!(std::fs::read(&path).expect("read"), b"old");
        // A folder this user may not write to: the path itself is written.
        let denied = |_: &Path, _: &[u8]| {
            Err(PartError::Create(
                std::io::ErrorKind::PermissionDenied.into(),
            ))
        };
        assert_eq!(write_output_via(&path, b"denied", denied), Ok(()));
        assert_eq!(std::fs::read(&path).expect("read"), b"denied");
    }

    #[test]
    fn convert_output_extensions_match_in_any_case() {
        let desc = parse::parse_str(
            "camera 0 1 5  0 1 0  0 1 0  40\nmaterial w diffuse 0.8 0.8 0.8\nsphere 0 1 0 1 w\n",
            None,
        )
        .expect("scene");
        let json = converted(&desc, Path::new("x.JSON")).map_err(|e| e.to_string());
        assert!(json.as_ref().is_ok_and(|t| t.starts_with('{')), "{json:?}");
        let obj = converted(&desc, Path::new("x.Obj")).map_err(|e| e.to_string());
        assert!(
            obj.as_ref().is_ok_and(|t| t.starts_with("camera")),
            "{obj:?}"
        );
        assert!(converted(&desc, Path::new("x.png")).is_err());
        assert!(converted(&desc, Path::new("json")).is_err());
    }

    #[test]
    fn threads_are_bounded() {
        for command in ["render", "converge"] {
            let parse =
                |n: &str| Cli::try_parse_from(["portalfarm", command, "x.obj", "--threads", n]);
            assert!(parse("0").is_ok(), "{command}");
            assert!(parse("256").is_ok(), "{command}");
            let e = parse("100000").expect_err(command);
            assert!(e.to_string().contains("0..=256"), "{command}: {e}");
        }
    }

    /// `serve --workers` is the in-process worker's `worker --threads`, so
    /// it answers to that name too, with the same bound.
    #[test]
    fn serve_takes_threads_for_workers() {
        let workers = |args: &[&str]| match Cli::try_parse_from(args).map(|c| c.command) {
            Ok(Command::Serve(a)) => Ok(a.workers),
            Ok(other) => panic!("parsed as {other:?}"),
            Err(e) => Err(e.to_string()),
        };
        assert_eq!(
            workers(&["portalfarm", "serve", "--threads", "3"]),
            Ok(Some(3))
        );
        assert_eq!(
            workers(&["portalfarm", "serve", "--workers", "2"]),
            Ok(Some(2))
        );
        assert_eq!(workers(&["portalfarm", "serve"]), Ok(None));
        let e = workers(&["portalfarm", "serve", "--threads", "100000"]).expect_err("bound");
        assert!(e.contains("0..=256"), "{e}");
    }
}
