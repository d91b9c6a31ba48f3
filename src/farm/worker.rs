//! A worker: pulls work units from a coordinator, renders them, sends the
//! exact binary results back.
//!
//! Each of its `threads` slots runs the same loop: long-poll a lease, get
//! the job's built scene from the cache (fetched by content hash and built
//! once), render the unit on a blocking thread while heartbeating the
//! lease, then send the result, retrying while the coordinator is away. On
//! shutdown every slot gives its lease back at once; a killed worker costs
//! at most the lease time.

use std::collections::{HashMap, VecDeque};
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use reqwest::StatusCode;
use tokio::sync::{OnceCell, watch};
use tracing::Instrument;

use crate::farm::protocol::{
    FailureReport, HeartbeatReply, Lease, LeaseRequest, RESULT_MEDIA_TYPE, RegisterWorker,
    Registered, ResultReply,
};
use crate::farm::scene_io;
use crate::render::render_tile;
use crate::scene::{Scene, SceneDesc};

/// Built scenes kept per worker.
const SCENE_CACHE: usize = 8;

#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Base URL of the coordinator, e.g. `http://127.0.0.1:8080`.
    pub coordinator: String,
    /// Bearer token of the worker API.
    pub token: Option<String>,
    /// Units rendered at once.
    pub threads: usize,
    pub name: String,
}

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error("the coordinator rejected this worker's token")]
    Unauthorized,
    #[error("http client: {0}")]
    Http(#[from] reqwest::Error),
}

type SceneCell = Arc<OnceCell<Result<Arc<Scene>, String>>>;

struct Inner {
    cfg: WorkerConfig,
    http: reqwest::Client,
    reg: Registered,
    scenes: Mutex<(HashMap<String, SceneCell>, VecDeque<String>)>,
    stop: watch::Receiver<bool>,
}

/// Why a slot stopped working on a unit.
enum Abandon {
    Shutdown,
    Cancelled,
}

fn url(base: &str, path: &str) -> String {
    format!("{}{path}", base.trim_end_matches('/'))
}

fn authed(rb: reqwest::RequestBuilder, token: &Option<String>) -> reqwest::RequestBuilder {
    match token {
        Some(t) => rb.bearer_auth(t),
        None => rb,
    }
}

async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|v| *v).await;
}

/// Sleeps, unless shutdown comes first (then returns `true`).
async fn nap(stop: &mut watch::Receiver<bool>, d: Duration) -> bool {
    tokio::select! {
        _ = tokio::time::sleep(d) => *stop.borrow(),
        _ = stopped(stop) => true,
    }
}

/// Runs a worker until `shutdown` resolves (or its token is refused).
pub async fn run(
    cfg: WorkerConfig,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), WorkerError> {
    let (stop_tx, mut stop) = watch::channel(false);
    tokio::spawn(async move {
        shutdown.await;
        let _ = stop_tx.send(true);
    });
    let http = reqwest::Client::builder()
        .connect_timeout(Duration::from_secs(5))
        .build()?;
    let threads = cfg.threads.max(1);
    // Register, waiting for the coordinator to come up.
    let mut backoff = Duration::from_millis(100);
    let reg = loop {
        let req = authed(
            http.post(url(&cfg.coordinator, "/v1/worker/register")),
            &cfg.token,
        )
        .timeout(Duration::from_secs(10))
        .json(&RegisterWorker {
            name: cfg.name.clone(),
            slots: threads as u32,
        });
        match req.send().await {
            Ok(r) if r.status() == StatusCode::UNAUTHORIZED => {
                return Err(WorkerError::Unauthorized);
            }
            Ok(r) if r.status().is_success() => match r.json::<Registered>().await {
                Ok(reg) => break reg,
                Err(e) => tracing::warn!(error = %e, "bad registration answer"),
            },
            Ok(r) => tracing::warn!(status = %r.status(), "registration refused; retrying"),
            Err(e) => tracing::debug!(error = %e, "coordinator not reachable; retrying"),
        }
        if nap(&mut stop, backoff).await {
            return Ok(());
        }
        backoff = (backoff * 2).min(Duration::from_secs(2));
    };
    tracing::info!(worker = %reg.worker_id, threads, "worker registered");
    let inner = Arc::new(Inner {
        cfg,
        http,
        reg,
        scenes: Mutex::new((HashMap::new(), VecDeque::new())),
        stop,
    });
    let mut slots = Vec::new();
    for slot in 0..threads {
        slots.push(tokio::spawn(slot_loop(inner.clone(), slot)));
    }
    let mut result = Ok(());
    for s in slots {
        if let Ok(Err(e)) = s.await {
            result = Err(e);
        }
    }
    tracing::info!("worker stopped");
    result
}

async fn slot_loop(w: Arc<Inner>, slot: usize) -> Result<(), WorkerError> {
    let mut stop = w.stop.clone();
    let mut backoff = Duration::from_millis(100);
    loop {
        if *stop.borrow() {
            return Ok(());
        }
        let req = authed(
            w.http.post(url(&w.cfg.coordinator, "/v1/worker/lease")),
            &w.cfg.token,
        )
        .timeout(Duration::from_millis(w.reg.poll_wait_ms) + Duration::from_secs(15))
        .json(&LeaseRequest {
            worker_id: w.reg.worker_id.clone(),
        });
        let resp = tokio::select! {
            r = req.send() => r,
            _ = stopped(&mut stop) => return Ok(()),
        };
        let lease = match resp {
            Ok(r) if r.status() == StatusCode::OK => match r.json::<Lease>().await {
                Ok(l) => l,
                Err(e) => {
                    tracing::warn!(error = %e, "unreadable lease");
                    continue;
                }
            },
            Ok(r) if r.status() == StatusCode::NO_CONTENT => {
                backoff = Duration::from_millis(100);
                continue;
            }
            Ok(r) if r.status() == StatusCode::UNAUTHORIZED => {
                return Err(WorkerError::Unauthorized);
            }
            other => {
                match other {
                    Ok(r) => tracing::warn!(status = %r.status(), "lease request refused"),
                    Err(e) => tracing::debug!(error = %e, "coordinator not reachable"),
                }
                if nap(&mut stop, backoff).await {
                    return Ok(());
                }
                backoff = (backoff * 2).min(Duration::from_secs(2));
                continue;
            }
        };
        backoff = Duration::from_millis(100);
        let span = tracing::info_span!("unit", slot, job = %lease.job_id, unit = lease.unit, lease = %lease.lease_id);
        work(&w, lease).instrument(span).await;
    }
}

/// Renders one leased unit and delivers it (or gives the lease back).
async fn work(w: &Arc<Inner>, lease: Lease) {
    let mut stop = w.stop.clone();
    let scene = tokio::select! {
        s = scene_for(w, &lease.scene_hash) => s,
        _ = stopped(&mut stop) => {
            release(w, &lease.lease_id).await;
            return;
        }
    };
    let scene = match scene {
        Ok(s) => s,
        Err(e) => {
            tracing::warn!(job = %lease.job_id, error = %e, "scene unusable");
            report_failure(w, &lease.lease_id, &format!("scene: {e}")).await;
            return;
        }
    };
    let (settings, rect) = (lease.settings.clone(), lease.rect);
    let samples = lease.samples.start..lease.samples.end;
    let pixel_samples = rect.area() as u64 * u64::from(samples.end - samples.start);
    tracing::info!(
        rect = %rect,
        samples = %format!("{}..{}", samples.start, samples.end),
        "rendering unit"
    );
    let t0 = std::time::Instant::now();
    let mut render =
        tokio::task::spawn_blocking(move || render_tile(&scene, &settings, rect, samples));
    let beat = Duration::from_millis(w.reg.heartbeat_ms.max(10));
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + beat, beat);
    let outcome = loop {
        tokio::select! {
            r = &mut render => break Ok(r),
            _ = tick.tick() => {
                if let Some(why) = heartbeat(w, &lease.lease_id).await {
                    tracing::info!(job = %lease.job_id, unit = lease.unit, %why, "unit dropped");
                    break Err(Abandon::Cancelled);
                }
            }
            _ = stopped(&mut stop) => break Err(Abandon::Shutdown),
        }
    };
    let tile = match outcome {
        Ok(Ok(tile)) => {
            let secs = t0.elapsed().as_secs_f64();
            tracing::info!(
                ms = (secs * 1000.0).round() as u64,
                samples_per_sec = (pixel_samples as f64 / secs.max(1e-9)).round() as u64,
                rays = tile.rays,
                "unit rendered"
            );
            tile
        }
        Ok(Err(join)) => {
            let msg = if join.is_panic() {
                "the renderer panicked".to_string()
            } else {
                join.to_string()
            };
            report_failure(w, &lease.lease_id, &msg).await;
            return;
        }
        Err(Abandon::Cancelled) => return,
        Err(Abandon::Shutdown) => {
            release(w, &lease.lease_id).await;
            return;
        }
    };
    let body = tile.encode();
    send_result(w, &lease, body).await;
}

/// Heartbeats a lease; `Some(reason)` when the worker should stop.
async fn heartbeat(w: &Inner, lease_id: &str) -> Option<String> {
    let path = format!("/v1/worker/leases/{lease_id}/heartbeat");
    let r = authed(w.http.post(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(Duration::from_secs(10))
        .send()
        .await;
    match r {
        Ok(r) if r.status().is_success() => match r.json::<HeartbeatReply>().await {
            Ok(h) if h.cancel => Some(h.reason.unwrap_or_else(|| "canceled".into())),
            _ => None,
        },
        Ok(r) if r.status() == StatusCode::NOT_FOUND => Some("lease unknown".into()),
        // Coordinator away: keep rendering; the result may still land.
        _ => None,
    }
}

async fn send_result(w: &Inner, lease: &Lease, body: Vec<u8>) {
    let path = format!("/v1/worker/leases/{}/result", lease.lease_id);
    let mut backoff = Duration::from_millis(100);
    // Retry while the coordinator is away (a restart); give up after a few
    // lease times, when the unit has surely been handed to someone else.
    let give_up = tokio::time::Instant::now()
        + Duration::from_millis(lease.lease_ms.saturating_mul(4))
        + Duration::from_secs(30);
    let mut stop = w.stop.clone();
    loop {
        let r = authed(w.http.put(url(&w.cfg.coordinator, &path)), &w.cfg.token)
            .timeout(Duration::from_secs(60))
            .header(reqwest::header::CONTENT_TYPE, RESULT_MEDIA_TYPE)
            .body(body.clone())
            .send()
            .await;
        match r {
            Ok(r) if r.status().is_success() => {
                if let Ok(rep) = r.json::<ResultReply>().await {
                    tracing::debug!(lease = %lease.lease_id, status = ?rep.status, "result delivered");
                }
                return;
            }
            Ok(r) if r.status().is_client_error() => {
                tracing::warn!(lease = %lease.lease_id, status = %r.status(), "result refused");
                return;
            }
            Ok(r) => tracing::debug!(status = %r.status(), "result not stored yet; retrying"),
            Err(e) => tracing::debug!(error = %e, "coordinator not reachable; retrying"),
        }
        if tokio::time::Instant::now() > give_up || nap(&mut stop, backoff).await {
            return;
        }
        backoff = (backoff * 2).min(Duration::from_secs(2));
    }
}

async fn release(w: &Inner, lease_id: &str) {
    let path = format!("/v1/worker/leases/{lease_id}");
    let _ = authed(w.http.delete(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(Duration::from_secs(5))
        .send()
        .await;
    tracing::info!(lease = %lease_id, "lease released");
}

async fn report_failure(w: &Inner, lease_id: &str, error: &str) {
    let path = format!("/v1/worker/leases/{lease_id}/failure");
    let _ = authed(w.http.post(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(Duration::from_secs(10))
        .json(&FailureReport {
            error: error.to_string(),
        })
        .send()
        .await;
}

/// The built scene for `hash`, fetched and built at most once at a time.
async fn scene_for(w: &Inner, hash: &str) -> Result<Arc<Scene>, String> {
    let cell = {
        let mut guard = w.scenes.lock().unwrap_or_else(|p| p.into_inner());
        let (map, order) = &mut *guard;
        if let Some(c) = map.get(hash) {
            c.clone()
        } else {
            let c: SceneCell = Arc::new(OnceCell::new());
            map.insert(hash.to_string(), c.clone());
            order.push_back(hash.to_string());
            while order.len() > SCENE_CACHE {
                if let Some(old) = order.pop_front() {
                    map.remove(&old);
                }
            }
            c
        }
    };
    let r = cell
        .get_or_init(|| fetch_and_build(w, hash.to_string()))
        .await
        .clone();
    if r.is_err() {
        // Don't cache a failure that may be transient.
        let mut guard = w.scenes.lock().unwrap_or_else(|p| p.into_inner());
        guard.0.remove(hash);
    }
    r
}

async fn fetch_and_build(w: &Inner, hash: String) -> Result<Arc<Scene>, String> {
    let path = format!("/v1/worker/scenes/{hash}");
    let r = authed(w.http.get(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(Duration::from_secs(60))
        .send()
        .await
        .map_err(|e| e.to_string())?;
    if !r.status().is_success() {
        return Err(format!("fetching scene: HTTP {}", r.status()));
    }
    let bytes = r.bytes().await.map_err(|e| e.to_string())?;
    tokio::task::spawn_blocking(move || {
        if scene_io::hash_bytes(&bytes) != hash {
            return Err("scene bytes do not match their hash".to_string());
        }
        let desc: SceneDesc = serde_json::from_slice(&bytes).map_err(|e| e.to_string())?;
        let scene = scene_io::build_scene(&desc).map_err(|p| p.message)?;
        Ok(Arc::new(scene))
    })
    .await
    .map_err(|e| e.to_string())?
}
