//! Command-line front ends of the farm roles: `serve` (coordinator plus
//! in-process worker), `coordinator`, `worker` and `submit`; and `health`,
//! the probe for container health checks.

use std::error::Error;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};

use crate::farm::client::{Client, ClientError};
use crate::farm::coordinator::{self, CoordinatorConfig, SchedConfig, TlsFiles};
use crate::farm::protocol::{Job, SubmitJob};
use crate::farm::store::Durability;
use crate::farm::worker::{self, WorkerConfig};
use crate::render::Limits;
use crate::render::output::ImageFormat;
use crate::render::output::max_encoded_len;

type CliResult = Result<(), Box<dyn Error>>;

/// `--addr`: IP:port as it is; host:port resolved now, its first IPv4
/// address first (`localhost` is 127.0.0.1, which the banner and the
/// workers of `serve` reach). Resolving at start keeps the loopback rule
/// about one address.
fn listen_addr(s: &str) -> Result<SocketAddr, String> {
    if let Ok(a) = s.parse() {
        return Ok(a);
    }
    use std::net::ToSocketAddrs;
    let all: Vec<SocketAddr> = s
        .to_socket_addrs()
        .map_err(|e| format!("not IP:port or host:port ({e})"))?
        .collect();
    all.iter()
        .find(|a| a.is_ipv4())
        .or(all.first())
        .copied()
        .ok_or_else(|| format!("`{s}` resolves to no address"))
}

/// `--threads` / `--workers` as given, or all cores for none or 0 (as for
/// `render`).
fn threads_or_cores(n: Option<usize>) -> usize {
    match n {
        Some(n) if n > 0 => n,
        _ => std::thread::available_parallelism().map_or(1, |n| n.get()),
    }
}

/// Options of the coordinator, shared by `serve` and `coordinator`.
#[derive(Debug, Clone, clap::Args)]
pub struct CoordinatorOpts {
    /// Address to listen on: IP:port, or host:port (`localhost:8080`),
    /// resolved once at start. A non-loopback address requires both tokens.
    #[arg(long, env = "PORTALFARM_ADDR", default_value = "127.0.0.1:8080", value_parser = listen_addr)]
    pub addr: SocketAddr,
    /// Folder of the SQLite database (created if missing).
    #[arg(long, env = "PORTALFARM_DATA", default_value = "./portalfarm-data")]
    pub data: PathBuf,
    /// Bearer token clients and operators must send (`/v1/jobs...`,
    /// `/v1/scenes`, `/v1/workers`, `/metrics`; the dashboard asks for it).
    #[arg(long, env = "PORTALFARM_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// Bearer token workers must send (`/v1/worker/...`); must differ from --token.
    #[arg(long, env = "PORTALFARM_WORKER_TOKEN", hide_env_values = true)]
    pub worker_token: Option<String>,
    /// Most pixels (width x height) a job may ask for.
    #[arg(long, default_value_t = Limits::default().max_pixels, value_parser = at_least::<u64>(1))]
    pub max_pixels: u64,
    /// Most samples per pixel a job may ask for.
    #[arg(long, default_value_t = Limits::default().max_spp,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub max_spp: u32,
    /// Longest scene text accepted, in bytes.
    #[arg(long, default_value_t = 16 << 20, value_parser = at_least::<usize>(1))]
    pub max_scene_bytes: usize,
    /// Most work units (tiles x passes) one job may split into (at most
    /// 2^32 - 1: units are numbered in 32 bits).
    #[arg(long, default_value_t = 1 << 20, value_parser = within(1, u64::from(u32::MAX)))]
    pub max_units: u64,
    /// Most work units of all unfinished jobs together (each holds about
    /// 60 bytes from its submission on); a job past it is a 503
    /// `queue_full` until jobs end.
    #[arg(long, default_value_t = 4 << 20, value_parser = within(1, u64::MAX))]
    pub max_open_units: u64,
    /// Most unfinished jobs (each holds a kilobyte or two, however few its
    /// units); a job past it is a 503 `queue_full` until jobs end.
    #[arg(long, default_value_t = 100_000, value_parser = within(1, u64::MAX))]
    pub max_open_jobs: u64,
    /// Most bytes of scene (canonical JSON) the unfinished jobs hold in
    /// memory, each scene once; a job of a new scene past it is a 503
    /// `queue_full`, one whose scene alone is larger a 413.
    #[arg(long, default_value_t = 1 << 30, value_parser = within(1, u64::MAX))]
    pub max_open_scene_bytes: u64,
    /// Lease duration in milliseconds: a lost worker costs at most this
    /// (100 ms to a day).
    #[arg(long, default_value_t = 30_000, value_parser = within(100, 86_400_000))]
    pub lease_ms: u64,
    /// Failures of one unit (reported, or its lease ran out) that fail its
    /// job: a unit that keeps killing workers must not loop forever.
    #[arg(long, default_value_t = SchedConfig::default().max_unit_failures,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub max_unit_failures: u32,
    /// Failures of one worker on one job that keep it off that job.
    #[arg(long, default_value_t = SchedConfig::default().max_worker_failures,
          value_parser = clap::value_parser!(u32).range(1..))]
    pub max_worker_failures: u32,
    /// Seconds a worker's failure on a job counts towards
    /// --max-worker-failures (1 s to a week).
    #[arg(long, default_value_t = SchedConfig::default().worker_failure_window.as_secs(),
          value_parser = within(1, 604_800))]
    pub worker_failure_window_secs: u64,
    /// Most pixels the films of running jobs hold together (64 bytes a
    /// pixel); a job starts when its film fits beside them, or when no job
    /// holds one. Default: twice --max-pixels.
    #[arg(long, value_parser = at_least::<u64>(1))]
    pub max_film_pixels: Option<u64>,
    /// How long a worker's lease request waits for work, in milliseconds
    /// (10 ms to 10 minutes).
    #[arg(long, default_value_t = 20_000, value_parser = within(10, crate::farm::protocol::MAX_POLL_WAIT_MS))]
    pub poll_wait_ms: u64,
    /// Longest wait for a request's headers, and for the next request on an
    /// idle kept-alive connection, in milliseconds; then the connection closes.
    #[arg(long, default_value_t = 10_000, value_parser = within(10, 86_400_000))]
    pub header_timeout_ms: u64,
    /// Longest time to receive one request body, in milliseconds, plus a
    /// second per MiB the body declares; then 408. Also how long a client
    /// may leave an answer unread (plus a second per MiB it takes
    /// meanwhile); then the connection closes.
    #[arg(long, default_value_t = 60_000, value_parser = within(10, 86_400_000))]
    pub body_timeout_ms: u64,
    /// Longest life of one job event stream, in seconds; the client
    /// reconnects and starts from a full `state` event.
    #[arg(long, default_value_t = 600, value_parser = within(1, 86_400))]
    pub events_max_secs: u64,
    /// Serve HTTPS with this certificate chain (PEM, leaf first); needs
    /// --tls-key.
    #[arg(long, env = "PORTALFARM_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, env = "PORTALFARM_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// What an acknowledged result survives: `process` (a killed
    /// coordinator; no fsync per commit) or `power` (a power loss or kernel
    /// crash too; an fsync per group commit).
    #[arg(long, env = "PORTALFARM_DURABILITY", value_enum, default_value_t = Durability::Process)]
    pub durability: Durability,
    /// A running job's stored results fold into one partial film once they
    /// pass this many bytes (or its film's 64 bytes a pixel, if more): the
    /// most disk its results take beyond that film.
    #[arg(long, default_value_t = coordinator::DEFAULT_FOLD_BYTES)]
    pub fold_bytes: u64,
    /// Forget ended jobs (completed, failed, canceled) this many seconds
    /// after their end: their rows, films and unshared scenes leave the
    /// store, `GET` answers 404, and their Idempotency-Keys are free again.
    /// Default: keep every job.
    #[arg(long, env = "PORTALFARM_KEEP_FINISHED_SECS", value_parser = within(1, 100 * 365 * 86_400))]
    pub keep_finished_secs: Option<u64>,
}

/// A number option of at least `min`.
fn at_least<T>(min: u64) -> clap::builder::RangedU64ValueParser<T>
where
    T: TryFrom<u64> + Clone + Send + Sync + 'static,
    <T as TryFrom<u64>>::Error: std::fmt::Display + Send + Sync + 'static,
{
    clap::builder::RangedU64ValueParser::<T>::new().range(min..)
}

/// A number option in `min..=max`.
fn within(min: u64, max: u64) -> clap::builder::RangedU64ValueParser<u64> {
    clap::builder::RangedU64ValueParser::<u64>::new().range(min..=max)
}

impl CoordinatorOpts {
    fn config(&self) -> CoordinatorConfig {
        let mut c = CoordinatorConfig::new(&self.data);
        c.client_token = self.token.clone();
        c.worker_token = self.worker_token.clone();
        c.limits.max_pixels = self.max_pixels;
        c.limits.max_spp = self.max_spp;
        c.max_scene_bytes = self.max_scene_bytes;
        c.max_units = self.max_units;
        c.max_open_units = self.max_open_units;
        c.max_open_jobs = self.max_open_jobs;
        c.max_open_scene_bytes = self.max_open_scene_bytes;
        // (Each option's range is checked by its parser: 0 ms was raised
        // to a floor without a word.)
        c.sched.lease = Duration::from_millis(self.lease_ms);
        c.sched.max_unit_failures = self.max_unit_failures;
        c.sched.max_worker_failures = self.max_worker_failures;
        c.sched.worker_failure_window = Duration::from_secs(self.worker_failure_window_secs);
        c.sched.max_film_pixels = self
            .max_film_pixels
            .unwrap_or_else(|| self.max_pixels.saturating_mul(2));
        c.poll_wait = Duration::from_millis(self.poll_wait_ms);
        c.header_timeout = Duration::from_millis(self.header_timeout_ms);
        c.body_timeout = Duration::from_millis(self.body_timeout_ms);
        c.events_max = Duration::from_secs(self.events_max_secs);
        c.durability = self.durability;
        c.fold_bytes = self.fold_bytes;
        c.keep_finished = self.keep_finished_secs.map(Duration::from_secs);
        c.tls = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(TlsFiles {
                cert: cert.clone(),
                key: key.clone(),
            }),
            _ => None,
        };
        c
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorOpts,
    /// Units the in-process worker renders at once, like `worker
    /// --threads` (default, or 0: all cores; at most 256).
    #[arg(long, visible_alias = "threads", value_parser = super::threads_parser())]
    pub workers: Option<usize>,
}

#[derive(Debug, Clone, clap::Args)]
pub struct CoordinatorArgs {
    #[command(flatten)]
    pub coordinator: CoordinatorOpts,
}

#[derive(Debug, Clone, clap::Args)]
pub struct WorkerArgs {
    /// Base URL of the coordinator.
    #[arg(long, env = "PORTALFARM_COORDINATOR")]
    pub coordinator: String,
    /// Units rendered at once (default, or 0: all cores; at most 256).
    #[arg(long, value_parser = super::threads_parser())]
    pub threads: Option<usize>,
    /// A name for this worker in the coordinator's logs and worker list
    /// (default: `<hostname>-<pid>`, unique per container or machine).
    #[arg(long, env = "PORTALFARM_WORKER_NAME")]
    pub name: Option<String>,
    /// Bearer token of the worker API.
    #[arg(long, env = "PORTALFARM_WORKER_TOKEN", hide_env_values = true)]
    pub worker_token: Option<String>,
    /// With an https:// coordinator: trust only the CA certificates in this
    /// PEM file (default: the system's roots).
    #[arg(long, env = "PORTALFARM_CA_CERT")]
    pub ca_cert: Option<PathBuf>,
}

#[derive(Debug, Clone, clap::Args)]
pub struct SubmitArgs {
    /// The scene file.
    pub scene: PathBuf,
    /// Base URL of the coordinator.
    #[arg(
        long,
        env = "PORTALFARM_SERVER",
        default_value = "http://127.0.0.1:8080"
    )]
    pub server: String,
    /// Follow the job with a progress bar until it ends.
    #[arg(long)]
    pub wait: bool,
    /// Write the finished image here (format by extension: png, pfm, exr);
    /// implies --wait.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// A label for the job.
    #[arg(long)]
    pub name: Option<String>,
    /// Higher priority jobs are rendered first.
    #[arg(long, default_value_t = 0, allow_hyphen_values = true)]
    pub priority: i32,
    /// Makes a retried submission return the job the first one created
    /// (default: a fresh key for this command, so that its own retries of
    /// a lost answer never make a second job).
    #[arg(long)]
    pub idempotency_key: Option<String>,
    /// Bearer token of the client API.
    #[arg(long, env = "PORTALFARM_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// With an https:// server: trust only the CA certificates in this PEM
    /// file (default: the system's roots).
    #[arg(long, env = "PORTALFARM_CA_CERT")]
    pub ca_cert: Option<PathBuf>,
    #[command(flatten)]
    pub render: super::RenderOpts,
}

fn runtime() -> Result<tokio::runtime::Runtime, Box<dyn Error>> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

fn init_tracing() {
    super::init_tracing();
}

/// SIGTERM and Ctrl-C, heard from the moment this is made (within the
/// runtime), each one once.
struct StopSignals {
    /// SIGTERM and SIGINT; `None` if they could not be had (then Ctrl-C).
    #[cfg(unix)]
    unix: Option<(tokio::signal::unix::Signal, tokio::signal::unix::Signal)>,
}

impl StopSignals {
    fn new() -> StopSignals {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{SignalKind, signal};
            let term = signal(SignalKind::terminate());
            let int = signal(SignalKind::interrupt());
            StopSignals {
                unix: term.and_then(|t| Ok((t, int?))).ok(),
            }
        }
        #[cfg(not(unix))]
        StopSignals {}
    }

    /// The next signal.
    async fn next(&mut self) {
        #[cfg(unix)]
        if let Some((term, int)) = &mut self.unix {
            tokio::select! {
                _ = term.recv() => {}
                _ = int.recv() => {}
            }
            return;
        }
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Resolves on SIGTERM or Ctrl-C.
async fn terminate() {
    StopSignals::new().next().await;
}

/// Resolves on the first SIGTERM or Ctrl-C; a second one while the worker
/// stops ends the process at once, with status 1. Stopping takes seconds at
/// most (the last results' upload, the leases given back), but against a
/// coordinator that hangs an operator must not need SIGKILL: tokio keeps a
/// signal's handler once installed, so every later signal was swallowed.
/// Called within the runtime, so that the second signal is heard from now.
fn stop_then_exit() -> impl std::future::Future<Output = ()> + Send + 'static {
    let mut signals = StopSignals::new();
    let (first_tx, first_rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(async move {
        signals.next().await;
        let _ = first_tx.send(());
        signals.next().await;
        tracing::warn!(
            "second stop signal: exiting now (leases not given back lapse within the \
             coordinator's --lease-ms, each counted as a failure)"
        );
        std::process::exit(1);
    });
    async move {
        let _ = first_rx.await;
    }
}

/// The listening socket, or an error that names the address.
async fn bind(addr: SocketAddr) -> Result<tokio::net::TcpListener, String> {
    tokio::net::TcpListener::bind(addr)
        .await
        .map_err(|e| format!("cannot listen on {addr}: {e}"))
}

/// What `serve` prints once it serves: where the dashboard and API are,
/// and two commands that submit a scene to it.
fn banner(addr: SocketAddr, token: bool, tls_cert: Option<&Path>) -> String {
    // Under TLS the commands trust the certificate, and name `localhost`
    // (which the certificate `serve` is given names, README "TLS") where
    // that reaches the listener.
    let (url, curl_ca, submit_ca) = match tls_cert {
        Some(cert) => (
            if addr.ip().is_unspecified() || addr.ip() == std::net::Ipv4Addr::LOCALHOST {
                format!("https://localhost:{}", addr.port())
            } else {
                format!("https://{addr}")
            },
            format!(" --cacert {}", cert.display()),
            format!(" --ca-cert {}", cert.display()),
        ),
        None => (format!("http://{addr}"), String::new(), String::new()),
    };
    let auth = if token {
        " -H \"authorization: Bearer $PORTALFARM_TOKEN\""
    } else {
        ""
    };
    format!(
        "portalfarm dashboard: {url}/\n\
         portalfarm API: {url}/v1/jobs  (OpenAPI document: {url}/v1/openapi.yaml)\n\
         metrics: {url}/metrics (Prometheus text; needs the client token when one is set)\n\
         submit the bundled hallway scene:\n  \
         jq -Rs '{{scene: ., settings: {{width: 320, height: 240, spp: 16}}}}' scenes/hallway.obj \
         | curl -sS -X POST{auth}{curl_ca} -H 'content-type: application/json' --data-binary @- {url}/v1/jobs\n  \
         (or: portalfarm submit scenes/hallway.obj --server {url}{submit_ca} --wait -o hallway.png)"
    )
}

/// How often `submit --wait` asks again while the server's queue is full.
const QUEUE_FULL_RETRY: std::time::Duration = std::time::Duration::from_secs(3);

/// How long `serve`'s shutdown waits for its workers to deliver what they
/// hold before the coordinator stops anyway (one result upload's retry and
/// the releases fit well within it on loopback).
const SERVE_WORKERS_STOP: std::time::Duration = std::time::Duration::from_secs(20);

pub fn run_serve(args: ServeArgs) -> CliResult {
    init_tracing();
    let rt = runtime()?;
    let r = rt.block_on(async move {
        let listener = bind(args.coordinator.addr).await?;
        let addr = listener.local_addr()?;
        let cfg = args.coordinator.config();
        // Refused here, or the workers would refuse it at every try while
        // the coordinator took jobs nobody rendered.
        if let Some(t) = &cfg.tls {
            crate::farm::tls::check_trusted_as(&t.cert, "localhost").map_err(|e| match e {
                e @ crate::farm::tls::TlsError::Untrusted { .. } => format!(
                    "{e}\nserve's own workers trust the certificate file itself and ask for \
                     `localhost`: give serve a self-signed certificate naming localhost that \
                     is not a CA (openssl req -x509 ... -addext basicConstraints=critical,CA:FALSE), \
                     or the chain up to its CA; or run `coordinator` and `worker --ca-cert`"
                ),
                // The file itself unusable: its own error says what to mend.
                e => e.to_string(),
            })?;
        }
        let tls_cert = cfg.tls.as_ref().map(|t| t.cert.clone());
        let token = cfg.client_token.is_some();
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let local = if addr.ip().is_unspecified() {
            SocketAddr::new(std::net::Ipv4Addr::LOCALHOST.into(), addr.port())
        } else {
            addr
        };
        // With TLS the in-process workers trust the server's own
        // certificate, right for a self-signed one naming `localhost`, and
        // ask for that name at the address served (a listener on one
        // interface does not answer on loopback).
        let wcfg = WorkerConfig {
            coordinator: match &cfg.tls {
                Some(_) => format!("https://localhost:{}", local.port()),
                None => format!("http://{local}"),
            },
            token: cfg.worker_token.clone(),
            threads: threads_or_cores(args.workers),
            name: "serve".into(),
            ca_cert: cfg.tls.as_ref().map(|t| t.cert.clone()),
            connect_to: cfg.tls.as_ref().map(|_| local.ip()),
        };
        let (wstop_tx, mut wstop) = tokio::sync::watch::channel(false);
        let (workers_done, stopped) = tokio::sync::oneshot::channel::<()>();
        // `true` when they ended well; dropped unsent by a panic.
        let (workers_ended, ended) = tokio::sync::oneshot::channel::<bool>();
        let workers = tokio::spawn(async move {
            let r = worker::run(wcfg, async move {
                let _ = wstop.wait_for(|v| *v).await;
            })
            .await;
            let _ = workers_done.send(());
            if let Err(e) = &r {
                tracing::error!("the in-process worker stopped: {e}; stopping the coordinator");
            }
            let _ = workers_ended.send(r.is_ok());
            r
        });
        let cstop = stop_rx;
        tokio::spawn(async move {
            terminate().await;
            // The workers first, while the coordinator still serves: the
            // results they hold land, and the leases of the units they
            // were rendering go back (stopped together, the results found
            // the listener gone and were rendered again after a restart).
            let _ = wstop_tx.send(true);
            // A second signal does not wait.
            tokio::select! {
                _ = tokio::time::timeout(SERVE_WORKERS_STOP, stopped) => {}
                _ = terminate() => {}
            }
            let _ = stop_tx.send(true);
        });
        let served =
            coordinator::run_notify(listener, until_stop_or_failed(cstop, ended), cfg, || {
                say!("{}", banner(addr, token, tls_cert.as_deref()))
            })
            .await;
        let worker_result = if workers.is_finished() {
            Some(workers.await)
        } else {
            workers.abort();
            None
        };
        served?;
        // The workers' error is the reason `serve` stopped (or, after a
        // stop, what went wrong in it): the exit status says so.
        match worker_result {
            Some(Ok(Err(e))) => return Err(e.into()),
            Some(Err(e)) => return Err(format!("the in-process worker panicked: {e}").into()),
            _ => {}
        }
        Ok(())
    });
    // The store is closed and the workers' leases given back: what may
    // still run is a scene build no unit waits for, which dropping the
    // runtime would wait out (as `run_worker` says).
    rt.shutdown_background();
    r
}

/// `serve`'s coordinator runs until a stop is asked for, or until its
/// in-process workers fail (`ended` says `false`, or is dropped unsent by
/// a panic): without them nothing renders, and serving on would keep every
/// job queued for ever with no error anywhere.
async fn until_stop_or_failed(
    mut stop: tokio::sync::watch::Receiver<bool>,
    ended: tokio::sync::oneshot::Receiver<bool>,
) {
    let well = tokio::select! {
        _ = stop.wait_for(|v| *v) => return,
        well = ended => well,
    };
    if well == Ok(true) {
        // Ended well (only after a stop): wait for that stop.
        let _ = stop.wait_for(|v| *v).await;
    }
}

pub fn run_coordinator(args: CoordinatorArgs) -> CliResult {
    init_tracing();
    let rt = runtime()?;
    rt.block_on(async move {
        let listener = bind(args.coordinator.addr).await?;
        let addr = listener.local_addr()?;
        let cfg = args.coordinator.config();
        let scheme = if cfg.tls.is_some() { "https" } else { "http" };
        // Tests and scripts read the bound address (port 0 picks one), once
        // the coordinator serves.
        coordinator::run_notify(listener, terminate(), cfg, || {
            say!("portalfarm coordinator listening on {scheme}://{addr}");
        })
        .await?;
        Ok(())
    })
}

/// `<hostname>-<pid>`: the pid alone repeats across containers (every
/// Compose replica is pid 1), the hostname alone across processes.
fn default_worker_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "worker".into());
    format!("{host}-{}", std::process::id())
}

/// `--name`, or `<hostname>-<pid>`. Empty is unset
/// (`PORTALFARM_WORKER_NAME=` from a template with no value): such a
/// worker was listed with no name at all.
fn worker_name(given: Option<String>) -> String {
    given
        .filter(|n| !n.is_empty())
        .unwrap_or_else(default_worker_name)
}

pub fn run_worker(args: WorkerArgs) -> CliResult {
    init_tracing();
    let rt = runtime()?;
    let cfg = WorkerConfig {
        coordinator: args.coordinator,
        token: args.worker_token,
        threads: threads_or_cores(args.threads),
        name: worker_name(args.name),
        ca_cert: args.ca_cert,
        connect_to: None,
    };
    let r = rt.block_on(async { worker::run(cfg, stop_then_exit()).await });
    // Leases are given back and the goodbye said: what may still run is a
    // scene build no unit waits for, which dropping the runtime would wait
    // out (with the second-signal exit already gone).
    rt.shutdown_background();
    r?;
    Ok(())
}

/// The scene as sent: the file's own text, or its JSON form when the file
/// needs others (`mtllib`), which the server cannot read; `true` when
/// sent as JSON converted here.
fn scene_text(path: &std::path::Path) -> Result<(String, bool), Box<dyn Error>> {
    let desc = crate::scene::parse::load_file(path)?;
    let text = std::fs::read_to_string(path)?;
    let is_json = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    if is_json || crate::scene::parse::parse_str(&text, None).is_ok() {
        return Ok((text, false));
    }
    Ok((serde_json::to_string(&desc)?, true))
}

/// The server's refusal of the scene said as a local parse error is, with
/// the file's name: `scenes/x.obj:4: samples: ...` (a server's limit, say:
/// its `--max-spp`); for a scene sent as JSON, whose errors name JSON
/// paths, it says so. Any other error is passed on.
fn scene_refusal(path: &std::path::Path, converted: bool, e: ClientError) -> Box<dyn Error> {
    let ClientError::Api { status, body } = &e else {
        return e.into();
    };
    if body.error != "invalid_scene" {
        return e.into();
    }
    let told = format!("(server said {status} {})", body.error);
    // A line of the JSON sent (one line, serde's) is no line of the file.
    let shown = match body.line.filter(|_| !converted) {
        Some(l) => format!(
            "{}:{l}: {} {told}",
            path.display(),
            crate::farm::client::detail_past_line(body).unwrap_or(&body.detail)
        ),
        None if converted => format!(
            "{}: {} {told}; the scene was sent as JSON (it has material \
             libraries), so the error names JSON's paths: `portalfarm convert` shows that form",
            path.display(),
            body.detail
        ),
        None => format!("{}: {} {told}", path.display(), body.detail),
    };
    shown.into()
}

pub fn run_submit(args: SubmitArgs) -> CliResult {
    let format = match &args.output {
        Some(p) => Some(ImageFormat::from_path(p).ok_or_else(|| {
            format!(
                "{}: unknown image format; use .png, .pfm or .exr",
                p.display()
            )
        })?),
        None => None,
    };
    // Checked before the job is rendered, not after.
    if let Some(out) = args.output.as_deref() {
        super::check_not_input(out, &args.scene)?;
        super::check_output_writable(out)?;
    }
    let (scene, converted) = scene_text(&args.scene)?;
    let rt = runtime()?;
    rt.block_on(async move {
        let client =
            Client::with_ca_cert(&args.server, args.token.clone(), args.ca_cert.as_deref())?;
        let submission = SubmitJob {
            scene,
            settings: args.render.overrides(),
            name: Some(args.name.clone().unwrap_or_else(|| {
                args.scene
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default()
            })),
            priority: args.priority,
        };
        let waits = args.wait || format.is_some();
        // A key of its own when none is given: a submission whose answer
        // is lost is asked again under it, and finds the job it made.
        let key = args.idempotency_key.clone().or_else(fresh_idempotency_key);
        let mut told = false;
        let job = loop {
            let submitted = match &key {
                Some(k) => client.submit_keyed(&submission, k).await,
                None => client.submit(&submission, None).await,
            };
            match submitted {
                // A queue full of unfinished jobs makes no job (so asking
                // again is safe, key or not): a submission that waits for
                // its image waits for room as well.
                Err(ClientError::Api { status: 503, body })
                    if waits && body.error == "queue_full" =>
                {
                    if !told {
                        tell!(
                            "the server's queue is full ({}); asking again every {} s \
                             (Ctrl-C to stop)",
                            body.detail,
                            QUEUE_FULL_RETRY.as_secs()
                        );
                        told = true;
                    }
                    tokio::time::sleep(QUEUE_FULL_RETRY).await;
                }
                r => break r.map_err(|e| scene_refusal(&args.scene, converted, e))?,
            }
        };
        tell!("job {} {}", job.id, job.state.name());
        if !args.wait && format.is_none() {
            say!("{}", job.id);
            return Ok(());
        }
        let bar = progress_bar(&job);
        let done = client.wait(&job.id, |j| update_bar(&bar, j)).await;
        bar.finish_and_clear();
        let done = done?;
        tell!(
            "job {} completed in {:.1} s",
            done.id,
            done.timings.render_seconds.unwrap_or(0.0)
        );
        let first = done.non_finite.iter().map(|n| [n.x, n.y, n.sample]);
        super::warn_samples(first, done.non_finite_count, done.clipped_count);
        if let (Some(path), Some(format)) = (&args.output, format) {
            let max_len = max_encoded_len(done.settings.width, done.settings.height);
            let bytes = client.image(&done.id, format, max_len).await?;
            super::write_output(path, &bytes)?;
            tell!("wrote {}", path.display());
        }
        say!("{}", done.id);
        Ok(())
    })
}

/// `submit-` and 128 random bits; `None` where the system has no random
/// numbers (the submission is then sent once, unkeyed, as before).
fn fresh_idempotency_key() -> Option<String> {
    let (a, b) = (getrandom::u64().ok()?, getrandom::u64().ok()?);
    Some(format!("submit-{a:016x}{b:016x}"))
}

fn progress_bar(job: &Job) -> ProgressBar {
    let bar = ProgressBar::new(job.progress.samples_total);
    let style = ProgressStyle::with_template(
        "{spinner} [{elapsed_precise}] {wide_bar} {percent:>3}% samples {human_pos}/{human_len} {msg}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    bar.set_style(style);
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

fn update_bar(bar: &ProgressBar, j: &Job) {
    bar.set_length(j.progress.samples_total);
    bar.set_position(j.progress.samples_done);
    let eta = j
        .progress
        .eta_seconds
        .map(|s| format!(" ETA {}s", s.ceil() as u64))
        .unwrap_or_default();
    bar.set_message(format!(
        "| units {}/{} | {}{eta}",
        j.progress.units_done,
        j.progress.units_total,
        j.state.name()
    ));
}

#[cfg(test)]
mod tests {
    /// An empty `--name` (or `PORTALFARM_WORKER_NAME`) takes the default.
    #[test]
    fn an_empty_worker_name_is_the_default() {
        let default = super::worker_name(None);
        assert!(
            default.ends_with(&format!("-{}", std::process::id())),
            "{default}"
        );
        assert_eq!(super::worker_name(Some(String::new())), default);
        assert_eq!(super::worker_name(Some("w1".into())), "w1");
    }

    /// `--addr` takes a host name as well as an IP (`localhost:8080` was
    /// refused as "invalid socket address syntax"), and says what it wants
    /// otherwise.
    #[test]
    fn listen_addresses_may_name_a_host() {
        let a = super::listen_addr("localhost:8080").expect("localhost");
        assert_eq!(a, "127.0.0.1:8080".parse().expect("addr"));
        assert_eq!(
            super::listen_addr("[::1]:9").expect("v6"),
            "[::1]:9".parse().expect("addr")
        );
        for bad in ["localhost", "8080", "localhost:notaport"] {
            let e = super::listen_addr(bad).expect_err(bad);
            assert!(
                e.contains("host:port") || e.contains("resolves"),
                "{bad}: {e}"
            );
        }
    }

    /// `worker --threads 0` and `serve --workers 0` mean all cores, as
    /// `render --threads 0` does (they were refused).
    #[test]
    fn zero_threads_means_all_cores() {
        let all = std::thread::available_parallelism().map_or(1, |n| n.get());
        assert_eq!(super::threads_or_cores(Some(0)), all);
        assert_eq!(super::threads_or_cores(None), all);
        assert_eq!(super::threads_or_cores(Some(3)), 3);
        let parsed = <super::WorkerArgs as clap::Args>::augment_args(clap::Command::new("w"))
            .try_get_matches_from(["w", "--coordinator", "http://x", "--threads", "0"]);
        assert!(parsed.is_ok(), "{parsed:?}");
    }

    /// The commands `serve` prints work as printed: under TLS they name
    /// `localhost` where that reaches the listener (the name its
    /// certificate holds) and trust the certificate.
    #[test]
    fn the_banner_commands_fit_the_listener() {
        let cert = std::path::Path::new("/etc/farm/cert.pem");
        let b = super::banner("0.0.0.0:8443".parse().expect("addr"), true, Some(cert));
        assert!(
            b.contains("--server https://localhost:8443 --ca-cert /etc/farm/cert.pem"),
            "{b}"
        );
        assert!(b.contains("--cacert /etc/farm/cert.pem"), "{b}");
        assert!(b.contains("Bearer $PORTALFARM_TOKEN"), "{b}");
        assert!(!b.contains("0.0.0.0"), "{b}");
        let b = super::banner("127.0.0.1:8443".parse().expect("addr"), false, Some(cert));
        assert!(b.contains("https://localhost:8443/v1/jobs"), "{b}");
        let b = super::banner("192.0.2.7:8443".parse().expect("addr"), false, Some(cert));
        assert!(
            b.contains("--server https://192.0.2.7:8443 --ca-cert"),
            "{b}"
        );
        let b = super::banner("127.0.0.1:8080".parse().expect("addr"), false, None);
        assert!(b.contains("--server http://127.0.0.1:8080 --wait"), "{b}");
        assert!(
            !b.contains("-cacert") && !b.contains("--ca-cert") && !b.contains("Bearer"),
            "{b}"
        );
    }

    /// `health` refuses a user or password in its URL, as `--coordinator`
    /// and `--server` do, and does not echo the password (a refused
    /// connection's error printed the URL as typed).
    #[test]
    fn health_urls_carry_no_credentials() {
        let closed = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        let port = closed.local_addr().expect("addr").port();
        drop(closed);
        for url in [
            format!("http://u:s3cret@127.0.0.1:{port}/healthz"),
            format!("http://u@127.0.0.1:{port}/healthz"),
        ] {
            let args = super::HealthArgs {
                url: url.clone(),
                ca_cert: None,
                insecure_loopback: false,
                timeout: 1.0,
            };
            let e = super::run_health(args).expect_err(&url).to_string();
            assert!(e.contains("no user or password"), "{url}: {e}");
            assert!(!e.contains("s3cret") && !e.contains("u@"), "{url}: {e}");
        }
    }

    #[test]
    fn image_write_errors_name_the_path() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("missing").join("a.png");
        let e = crate::cli::write_output(&path, b"png").expect_err("no such folder");
        assert!(e.starts_with(&format!("{}: ", path.display())), "{e}");
    }

    /// The image replaces what was at the path whole, by a rename, and
    /// leaves nothing beside it; a write that fails leaves nothing either.
    #[test]
    fn images_are_written_beside_and_renamed() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a.png");
        std::fs::write(&path, b"old").expect("old image");
        crate::cli::write_output(&path, b"new").expect("write");
        assert_eq!(std::fs::read(&path).expect("read"), b"new");
        let names: Vec<_> = std::fs::read_dir(dir.path())
            .expect("dir")
            .map(|e| e.expect("entry").file_name())
            .collect();
        assert_eq!(names, ["a.png"], "nothing left beside it");
        // A folder where the image should go: the rename fails, the part
        // file goes.
        let folder = dir.path().join("b.png");
        std::fs::create_dir(&folder).expect("folder");
        std::fs::write(folder.join("x"), b"x").expect("file in it");
        crate::cli::write_output(&folder, b"new").expect_err("a folder is in the way");
        assert_eq!(std::fs::read_dir(dir.path()).expect("dir").count(), 2);
    }

    /// An image path that is a symlink is written through, not replaced.
    #[cfg(unix)]
    #[test]
    fn an_image_path_that_is_a_link_is_written_through() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a.png");
        std::fs::write(&path, b"old").expect("old image");
        let link = dir.path().join("c.png");
        std::os::unix::fs::symlink(&path, &link).expect("symlink");
        crate::cli::write_output(&link, b"through").expect("write");
        let kind = link.symlink_metadata().expect("link").file_type();
        assert!(kind.is_symlink(), "the link was replaced");
        assert_eq!(std::fs::read(&path).expect("read"), b"through");
    }

    /// An output path that is a named pipe is written into, not replaced
    /// by a file (its reader got nothing, and the command said it wrote).
    #[cfg(unix)]
    #[test]
    fn an_output_path_that_is_a_pipe_is_written_into() {
        use std::os::unix::fs::FileTypeExt;
        let dir = tempfile::tempdir().expect("tempdir");
        let fifo = dir.path().join("out.png");
        let made = std::process::Command::new("mkfifo").arg(&fifo).status();
        assert!(made.is_ok_and(|s| s.success()), "mkfifo");
        let reader = {
            let fifo = fifo.clone();
            std::thread::spawn(move || std::fs::read(&fifo).expect("read the pipe"))
        };
        crate::cli::write_output(&fifo, b"through the pipe").expect("write");
        // Before the join: a reader still waiting on a replaced pipe never
        // returns.
        let kind = fifo.symlink_metadata().expect("pipe").file_type();
        assert!(kind.is_fifo(), "the pipe was replaced");
        assert_eq!(reader.join().expect("reader"), b"through the pipe");
    }

    /// The coordinator of `serve` stops when its workers fail, not only on
    /// a signal, and does not when they end well.
    #[test]
    fn serve_stops_when_its_workers_fail() {
        let rt = super::runtime().expect("runtime");
        rt.block_on(async {
            let wait = std::time::Duration::from_secs(5);
            for (how, said) in [("a failure", Some(false)), ("a panic", None)] {
                let (_stop_tx, stop) = tokio::sync::watch::channel(false);
                let (ended_tx, ended) = tokio::sync::oneshot::channel();
                match said {
                    Some(v) => drop(ended_tx.send(v)),
                    None => drop(ended_tx),
                }
                let run = tokio::time::timeout(wait, super::until_stop_or_failed(stop, ended));
                assert!(run.await.is_ok(), "{how} stops it");
            }

            let (stop_tx, stop) = tokio::sync::watch::channel(false);
            let (ended_tx, ended) = tokio::sync::oneshot::channel();
            let _ = ended_tx.send(true);
            let run = super::until_stop_or_failed(stop, ended);
            tokio::pin!(run);
            let early = tokio::time::timeout(std::time::Duration::from_millis(50), &mut run);
            assert!(early.await.is_err(), "workers that ended well stop nothing");
            let _ = stop_tx.send(true);
            assert!(tokio::time::timeout(wait, run).await.is_ok(), "a stop does");
        });
    }

    #[test]
    fn default_worker_name_is_host_and_pid() {
        let name = super::default_worker_name();
        let pid = format!("-{}", std::process::id());
        assert!(name.ends_with(&pid), "{name}");
        assert!(name.len() > pid.len(), "{name}: no host part");
    }
}

#[derive(Debug, Clone, clap::Args)]
pub struct HealthArgs {
    /// The URL to GET (http:// or https://); healthy when it answers 200.
    #[arg(default_value = "http://127.0.0.1:8080/healthz")]
    pub url: String,
    /// With an https:// URL: trust only the CA certificates in this PEM
    /// file (default: the system's roots).
    #[arg(long, env = "PORTALFARM_CA_CERT")]
    pub ca_cert: Option<PathBuf>,
    /// Accept any certificate, for a loopback URL only: a process probed
    /// from its own container is checked for liveness, not identity, and
    /// its certificate need not name 127.0.0.1.
    #[arg(long)]
    pub insecure_loopback: bool,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 4.0)]
    pub timeout: f64,
}

/// Whether `url`'s host is this machine's loopback (`localhost`,
/// 127.0.0.0/8, `::1`).
fn is_loopback(url: &reqwest::Url) -> bool {
    let Some(host) = url.host_str() else {
        return false;
    };
    let bare = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || bare
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// `portalfarm health`: the image's HTTPS probe (the bash probe speaks
/// plain HTTP only). Exit status 0 when `url` answers 200, 1 with the
/// reason on stderr otherwise.
pub fn run_health(args: HealthArgs) -> CliResult {
    let url = reqwest::Url::parse(&args.url).map_err(|e| format!("{}: {e}", args.url))?;
    // Refused before anything echoes the URL as typed: the health
    // endpoints take no credentials, and errors would print the password.
    if let Some(shown) = crate::farm::client::with_credentials(&url) {
        return Err(format!(
            "{shown:?}: no user or password in the URL (the health endpoints need none)"
        )
        .into());
    }
    if !matches!(url.scheme(), "http" | "https") {
        return Err(format!("{}: only http:// and https:// URLs", args.url).into());
    }
    if args.insecure_loopback && !is_loopback(&url) {
        return Err(format!(
            "{}: --insecure-loopback is for loopback URLs only (localhost, 127.0.0.1, [::1])",
            args.url
        )
        .into());
    }
    if !(args.timeout.is_finite() && args.timeout > 0.0 && args.timeout <= 3600.0) {
        return Err(format!("--timeout {}: must be in (0, 3600] seconds", args.timeout).into());
    }
    let client = crate::farm::tls::client_builder(args.ca_cert.as_deref())?
        .danger_accept_invalid_certs(args.insecure_loopback)
        .timeout(Duration::from_secs_f64(args.timeout))
        .build()
        .map_err(|e| crate::farm::client::causes(&e))?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let status = rt
        .block_on(async move { client.get(url).send().await })
        .map_err(|e| format!("{}: {}", args.url, crate::farm::client::causes(&e)))?
        .status();
    if status != reqwest::StatusCode::OK {
        return Err(format!("{} answered {status}", args.url).into());
    }
    Ok(())
}
