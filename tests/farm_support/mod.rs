//! Helpers shared by the farm tests: an in-process coordinator on
//! 127.0.0.1:0, a small scene, a local reference render, the worker
//! protocol spoken by hand (register, lease, result), and coordinator and
//! worker processes of the real binary.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use portalfarm::farm::coordinator::{self, CoordinatorConfig};
use portalfarm::farm::protocol::{Job, Lease, Registered, WorkerList};
use portalfarm::render::output::{ImageFormat, encode};
use portalfarm::render::{Film, RenderSettings, SettingsOverrides, render_frame, render_tile};
use portalfarm::scene::Scene;
use tokio::sync::oneshot;

pub const SCENE: &str = include_str!("../farm_scene.obj");

pub struct Server {
    pub addr: SocketAddr,
    pub url: String,
    pub dir: tempfile::TempDir,
    stop: Option<oneshot::Sender<()>>,
    handle: Option<tokio::task::JoinHandle<()>>,
}

/// Failure limits out of reach, for tests that send bad results on
/// purpose and must not have their job failed or their worker kept off it.
pub fn lenient_failures(c: &mut CoordinatorConfig) {
    c.sched.max_unit_failures = 10;
    c.sched.max_worker_failures = 10;
}

impl Server {
    pub async fn start(tweak: impl FnOnce(&mut CoordinatorConfig)) -> Server {
        let dir = tempfile::tempdir().expect("tempdir");
        Self::start_in(dir, tweak).await
    }

    pub async fn start_in(
        dir: tempfile::TempDir,
        tweak: impl FnOnce(&mut CoordinatorConfig),
    ) -> Server {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        Self::start_on(listener, dir, tweak)
    }

    /// On the address a stopped server had, so workers that know only its
    /// URL find the restarted one.
    pub async fn start_at(
        addr: SocketAddr,
        dir: tempfile::TempDir,
        tweak: impl FnOnce(&mut CoordinatorConfig),
    ) -> Server {
        let listener = tokio::net::TcpListener::bind(addr).await.expect("rebind");
        Self::start_on(listener, dir, tweak)
    }

    fn start_on(
        listener: tokio::net::TcpListener,
        dir: tempfile::TempDir,
        tweak: impl FnOnce(&mut CoordinatorConfig),
    ) -> Server {
        let mut cfg = CoordinatorConfig::new(dir.path());
        cfg.poll_wait = Duration::from_millis(300);
        tweak(&mut cfg);
        let addr = listener.local_addr().expect("addr");
        let (tx, rx) = oneshot::channel::<()>();
        let handle = tokio::spawn(async move {
            let r = coordinator::run(
                listener,
                async move {
                    let _ = rx.await;
                },
                cfg,
            )
            .await;
            if let Err(e) = r {
                panic!("coordinator failed: {e}");
            }
        });
        Server {
            addr,
            url: format!("http://{addr}"),
            dir,
            stop: Some(tx),
            handle: Some(handle),
        }
    }

    /// Graceful stop; hands back the data folder for a restart.
    pub async fn stop(mut self) -> tempfile::TempDir {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        if let Some(h) = self.handle.take() {
            h.await.expect("coordinator task");
        }
        self.dir
    }
}

pub fn http() -> reqwest::Client {
    portalfarm::farm::tls::client_builder(None)
        .expect("http client")
        .timeout(Duration::from_secs(30))
        .build()
        .expect("client")
}

/// The resolved settings and local film of `SCENE` with `o`.
pub fn local_render(text: &str, o: &SettingsOverrides) -> (RenderSettings, Film) {
    let desc = portalfarm::scene::parse::parse_str(text, None).expect("scene parses");
    let settings = o
        .resolve(&desc.defaults, &portalfarm::render::Limits::default())
        .expect("settings");
    let scene = Scene::build(&desc).expect("scene builds");
    let (film, _) = render_frame(&scene, &settings, &|_| {});
    (settings, film)
}

pub fn pfm(film: &Film) -> Vec<u8> {
    encode(film, ImageFormat::Pfm).expect("pfm")
}

pub fn small() -> SettingsOverrides {
    SettingsOverrides {
        width: Some(24),
        height: Some(16),
        spp: Some(4),
        tile: Some(8),
        samples_per_pass: Some(2),
        ..Default::default()
    }
}

/// Starts `n` in-process workers (one thread each, named `{prefix}-{k}`)
/// against `url`; they stop when `stop` changes.
pub fn spawn_workers(
    url: &str,
    n: usize,
    prefix: &str,
    stop: &tokio::sync::watch::Receiver<bool>,
) -> Vec<tokio::task::JoinHandle<Result<(), portalfarm::farm::worker::WorkerError>>> {
    (0..n)
        .map(|k| {
            let cfg = portalfarm::farm::worker::WorkerConfig {
                coordinator: url.to_string(),
                token: None,
                threads: 1,
                name: format!("{prefix}-{k}"),
                ca_cert: None,
                connect_to: None,
            };
            let mut rx = stop.clone();
            tokio::spawn(portalfarm::farm::worker::run(cfg, async move {
                let _ = rx.changed().await;
            }))
        })
        .collect()
}

pub const BIN: &str = env!("CARGO_BIN_EXE_portalfarm");

/// A child process killed when dropped (also when a test fails).
pub struct Proc(pub Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl Proc {
    pub fn sigkill(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }

    pub fn sigterm_and_wait(&mut self) {
        let pid = self.0.id().to_string();
        let st = Command::new("kill").args(["-TERM", &pid]).status();
        assert!(st.is_ok_and(|s| s.success()), "kill -TERM");
        let t0 = Instant::now();
        loop {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "process {pid} did not stop on SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

/// Where the coordinator on `data` logs: appended to, so one file holds
/// every restart.
pub fn coordinator_log(data: &Path) -> PathBuf {
    data.with_extension("log")
}

/// Starts a coordinator process (log level info, into
/// [`coordinator_log`]) with `extra` flags; returns it and its base URL once
/// it listens.
pub fn coordinator(data: &Path, addr: &str, lease_ms: u64, extra: &[&str]) -> (Proc, String) {
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(coordinator_log(data))
        .map(Stdio::from)
        .unwrap_or_else(|_| Stdio::null());
    let mut child = Command::new(BIN)
        .args(["coordinator", "--addr", addr, "--data"])
        .arg(data)
        .args(["--lease-ms", &lease_ms.to_string(), "--poll-wait-ms", "500"])
        .args(extra)
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(log)
        .spawn()
        .expect("spawn coordinator");
    let out = child.stdout.take().expect("stdout");
    let mut line = String::new();
    BufReader::new(out).read_line(&mut line).expect("banner");
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no URL in coordinator banner {line:?}"))
        .to_string();
    (Proc(child), url)
}

/// Starts a worker process (one render thread) against `url`; with `log`,
/// its stderr goes there with the worker's connection retries (debug).
pub fn worker(url: &str, name: &str, log: Option<&Path>) -> Proc {
    let stderr = log
        .and_then(|p| std::fs::File::create(p).ok())
        .map(Stdio::from)
        .unwrap_or_else(Stdio::null);
    Proc(
        Command::new(BIN)
            .args([
                "worker",
                "--coordinator",
                url,
                "--threads",
                "1",
                "--name",
                name,
            ])
            .env("RUST_LOG", "info,portalfarm::farm::worker=debug")
            .env("NO_COLOR", "1")
            .stdout(Stdio::null())
            .stderr(stderr)
            .spawn()
            .expect("spawn worker"),
    )
}

/// A job's image as PFM bytes (`GET /v1/jobs/{id}/image?format=pfm`).
pub async fn image_pfm(c: &reqwest::Client, url: &str, id: &str) -> Vec<u8> {
    c.get(format!("{url}/v1/jobs/{id}/image?format=pfm"))
        .send()
        .await
        .expect("send")
        .bytes()
        .await
        .expect("bytes")
        .to_vec()
}

/// Polls job `id` until it ends (60 s at most: a guard against a hang) and
/// returns it.
pub async fn wait_ended(c: &reqwest::Client, url: &str, id: &str) -> Job {
    for _ in 0..1200 {
        let j: Job = c
            .get(format!("{url}/v1/jobs/{id}"))
            .send()
            .await
            .expect("send")
            .json()
            .await
            .expect("job");
        if j.state.is_terminal() {
            return j;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("job {id} did not finish");
}

/// `GET /v1/workers` on an open (token-less) coordinator.
pub async fn workers(c: &reqwest::Client, url: &str) -> WorkerList {
    c.get(format!("{url}/v1/workers"))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("workers")
}

// ------------------------------------------------ the worker protocol by hand

pub async fn register(c: &reqwest::Client, url: &str) -> Registered {
    c.post(format!("{url}/v1/worker/register"))
        .json(&serde_json::json!({
            "name": "test",
            "slots": 1,
            "renderer": portalfarm::render::version::renderer_id(),
        }))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("registered")
}

/// One unit, or `None` when the long poll found no work.
pub async fn lease(c: &reqwest::Client, url: &str, worker: &str) -> Option<Lease> {
    let r = c
        .post(format!("{url}/v1/worker/lease"))
        .json(&serde_json::json!({"worker_id": worker}))
        .send()
        .await
        .expect("send");
    match r.status().as_u16() {
        200 => Some(r.json().await.expect("lease")),
        204 => None,
        s => panic!("lease answered {s}"),
    }
}

pub async fn put_result(
    c: &reqwest::Client,
    url: &str,
    lease_id: &str,
    body: Vec<u8>,
) -> reqwest::Response {
    c.put(format!("{url}/v1/worker/leases/{lease_id}/result"))
        .header("content-type", "application/octet-stream")
        .body(body)
        .send()
        .await
        .expect("send")
}

/// The exact result bytes a worker sends for `l`.
pub fn render_unit(scene: &Scene, l: &Lease) -> Vec<u8> {
    render_tile(scene, &l.settings, l.rect, l.samples.start..l.samples.end).encode()
}

/// The value of `series` (a whole series name, labels included) on the
/// coordinator's `/metrics`, if it is there.
pub async fn metric(c: &reqwest::Client, url: &str, series: &str) -> Option<u64> {
    let text = c
        .get(format!("{url}/metrics"))
        .send()
        .await
        .ok()?
        .text()
        .await
        .ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
}

/// Waits (up to 20 s) until the coordinator has expired `n` leases in all.
/// A sleep of a few lease times is not enough on a loaded machine: a
/// reaper tick late by a quarter lease takes the coordinator for stalled,
/// and it renews every lease instead of expiring them.
pub async fn wait_for_expiries(c: &reqwest::Client, url: &str, n: u64) {
    let t0 = Instant::now();
    while metric(c, url, "portalfarm_units_total{event=\"expired\"}").await < Some(n) {
        assert!(t0.elapsed() < Duration::from_secs(20), "no {n} expiries");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}
