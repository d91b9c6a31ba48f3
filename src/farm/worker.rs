//! A worker: pulls work units from a coordinator, renders them, sends the
//! exact binary results back.
//!
//! One loop talks to the coordinator for all `threads` slots: a long poll
//! asks for units (one request, one lease per unit) whenever a render
//! thread has nothing to do, also while other units run; each unit runs in
//! its own task (the job's built scene comes from a cache, fetched by content
//! hash and built once) while heartbeating its lease; finished results go
//! back together in one request whose answer carries the next leases,
//! retried while the coordinator is away. The worker holds up to twice as
//! many units as slots, queued on a pool of `threads` render threads: a
//! thread that finishes a unit takes the next queued one at once instead of
//! idling for the result's round trip, and without a hand-over through the
//! async runtime (a wake-up per unit that cost milliseconds with every core
//! busy). On shutdown every unit's lease is given back at once; a killed
//! worker costs at most the lease time.

use std::collections::{HashMap, VecDeque};
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use reqwest::StatusCode;
use tokio::sync::{oneshot, watch};
use tokio::task::JoinSet;
use tracing::Instrument;

use crate::farm::protocol::{
    BatchItemStatus, ErrorBody, FailureReport, HeartbeatReply, Lease, LeaseBatch,
    LeaseBatchRequest, MAX_BATCH, MAX_BATCH_BYTES, REASON_ENDED_BY_WORKER, REASON_RE_LEASED,
    RESULT_BATCH_MEDIA_TYPE, RegisterWorker, Registered, ResultBatchReply, encode_result_batch,
    encode_result_batch_len, time_for_body,
};
use crate::farm::scene_io;
use crate::render::{Limits, TileBuffer, render_tile_until};
use crate::scene::{Scene, SceneDesc};

/// Built scenes kept per worker.
const SCENE_CACHE: usize = 8;
/// Scene text (the canonical JSON fetched, in bytes) of the built scenes
/// kept per worker. The text is the measure of a built scene's memory (no
/// closer one is kept): its primitives and BVH take a few times the text
/// of their lines, so eight scenes near the 1 GiB a reply may have held
/// gigabytes. One scene over it alone is still kept, for its next units.
const SCENE_CACHE_BYTES: usize = 256 << 20;
/// Bytes of results sent in one request at most (well under the
/// coordinator's 64 MiB limit).
const BATCH_BYTES: usize = 16 << 20;
/// Result bytes a worker sends in one request: halved when an upload runs
/// out of time or is refused as too large, down to one result.
///
/// A refusal as too large (a proxy's body limit, which stays put) also
/// lowers the ceiling for good: growing back met it again, a refusal a
/// time. A timeout does not: it may be a slow link, or a coordinator whose
/// store stood still, so the size grows back (doubling, up to the ceiling)
/// after each upload whose rate would carry twice the size in half its
/// timeout. On a link that stays slow that never times out again; after a
/// stall it brings batches back, where every worker had been sending one
/// result per request for the rest of its life.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct BatchSize {
    bytes: usize,
    ceiling: usize,
}

impl BatchSize {
    const fn new() -> BatchSize {
        BatchSize {
            bytes: BATCH_BYTES,
            ceiling: BATCH_BYTES,
        }
    }
    /// A batch of `sent` bytes was refused as too large.
    fn too_large(&mut self, sent: usize) {
        self.bytes = (sent / 2).max(1);
        self.ceiling = self.bytes;
    }
    /// A batch of `sent` bytes ran out of time.
    fn timed_out(&mut self, sent: usize) {
        self.bytes = (sent / 2).max(1);
    }
    /// A batch of `sent` bytes was answered `took` after it was sent.
    fn delivered(&mut self, sent: usize, took: Duration) {
        if self.bytes >= self.ceiling || sent == 0 {
            return;
        }
        let twice = self.bytes.saturating_mul(2).min(self.ceiling);
        let projected = took.as_secs_f64() * twice as f64 / sent as f64;
        let limit = time_for_body(BATCH_UPLOAD_BASE, twice as u64).as_secs_f64();
        if projected < limit / 2.0 {
            self.bytes = twice;
        }
    }
}

/// Most bytes of a scene read from the coordinator (its canonical JSON):
/// far past any scene a worker could build and hold, short of a reply that
/// never ends.
const MAX_SCENE_REPLY: usize = 1 << 30;
/// Fetches of a scene in a row that may fail for a reason that is not the
/// scene's (the network, a busy coordinator, a proxy) before the units
/// waiting on it are reported failed: a scene this worker can never get
/// (too big for its link in the fetch's time, a proxy that always refuses
/// it) would otherwise have its units given back and leased to it again,
/// round after round, with no failure ever counted and the job stuck.
const MAX_SCENE_FETCHES: u32 = 5;
/// How long a scene reply may go without a byte (its whole transfer may
/// take as long as its size needs).
const SCENE_IDLE: Duration = Duration::from_secs(60);
/// Most bytes of a lease request's answer: 256 leases of well under a KiB
/// each, many times over.
const MAX_LEASE_REPLY: usize = 16 << 20;
/// Most bytes of a short answer (a registration, a heartbeat, an error):
/// a few hundred each.
const MAX_SHORT_REPLY: usize = 64 << 10;
/// Uploads of one result, alone, that may run out of time before it is
/// given up and reported failed. Each one waited the coordinator's whole
/// body deadline (a minute and more): a link that cannot carry the result
/// in that time will not on the ninth try, while the result's heartbeats,
/// which get through, would keep its lease (and the unit) from everyone
/// else for ever.
const MAX_SLOW_SENDS: u32 = 8;
/// A result batch's timeout before the time its bytes take (see
/// [`time_for_body`]): the coordinator's default body deadline.
const BATCH_UPLOAD_BASE: Duration = Duration::from_secs(60);
/// A single large result's: more, for a coordinator with a longer
/// `--body-timeout-ms` and for the work after the body (a decoding permit,
/// the durable write, a job's final film).
const UPLOAD_BASE: Duration = Duration::from_secs(300);

#[derive(Debug, Clone)]
pub struct WorkerConfig {
    /// Base URL of the coordinator, e.g. `http://127.0.0.1:8080`.
    pub coordinator: String,
    /// Bearer token of the worker API.
    pub token: Option<String>,
    /// Units rendered at once.
    pub threads: usize,
    pub name: String,
    /// With an `https://` coordinator: trust only the CA certificates in
    /// this PEM file (else the system's roots).
    pub ca_cert: Option<std::path::PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum WorkerError {
    #[error(
        "the coordinator rejected this worker's token (--worker-token or \
         PORTALFARM_WORKER_TOKEN: the coordinator's --worker-token)"
    )]
    Unauthorized,
    #[error("--coordinator: {0}")]
    BadUrl(String),
    /// The coordinator answered the registration with a client error (a
    /// different renderer, a request it cannot read): asking again cannot
    /// change its mind.
    #[error("the coordinator refused to register this worker ({status}): {detail}")]
    Refused { status: u16, detail: String },
    #[error("http client: {0}")]
    Http(#[from] reqwest::Error),
    #[error("render threads: {0}")]
    Threads(#[from] rayon::ThreadPoolBuildError),
    #[error("{0}")]
    Tls(#[from] crate::farm::tls::TlsError),
}

/// Why a scene could not be had: `transient` when fetching it failed (the
/// network, the coordinator busy), which says nothing about the job.
#[derive(Debug, Clone)]
struct SceneError {
    transient: bool,
    message: String,
}

impl std::fmt::Display for SceneError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

/// A scene being fetched and built (`None`), or the outcome.
type SceneCell = watch::Receiver<Option<Result<Arc<Scene>, SceneError>>>;

/// Built scenes (and fetches in flight) by content hash. The least recently
/// used goes first once more than [`SCENE_CACHE`] are held or their text
/// passes [`SCENE_CACHE_BYTES`]: by insertion order, a long job's scene, used
/// by nearly every unit, was evicted by a few small jobs' and fetched and
/// built again.
#[derive(Default)]
struct SceneCache {
    /// Each scene's cell, and its text's length in bytes (0 until built).
    map: HashMap<String, (SceneCell, usize)>,
    /// The hashes of `map`, least recently used first.
    order: VecDeque<String>,
    /// The sum of `map`'s lengths.
    bytes: usize,
}

impl SceneCache {
    /// The cell of `hash`, which becomes the most recently used.
    fn get(&mut self, hash: &str) -> Option<SceneCell> {
        let cell = self.map.get(hash)?.0.clone();
        self.order.retain(|h| h != hash);
        self.order.push_back(hash.to_string());
        Some(cell)
    }

    /// Adds `hash` (not held), the most recently used.
    fn insert(&mut self, hash: &str, cell: SceneCell) {
        if let Some((_, old)) = self.map.insert(hash.to_string(), (cell, 0)) {
            self.bytes = self.bytes.saturating_sub(old);
            self.order.retain(|h| h != hash);
        }
        self.order.push_back(hash.to_string());
        self.evict(hash);
    }

    /// Records the text length of `hash`'s built scene, if `cell` is still
    /// its entry (it may have been evicted and fetched anew meanwhile).
    fn built(&mut self, hash: &str, cell: &SceneCell, len: usize) {
        if let Some(e) = self.map.get_mut(hash)
            && e.0.same_channel(cell)
        {
            self.bytes = self.bytes.saturating_sub(e.1).saturating_add(len);
            e.1 = len;
        }
        self.evict(hash);
    }

    /// Drops `hash` if `cell` is still its entry: its fetch failed, which
    /// may be transient.
    fn forget(&mut self, hash: &str, cell: &SceneCell) {
        if self.map.get(hash).is_some_and(|e| e.0.same_channel(cell)) {
            self.remove(hash);
        }
    }

    fn remove(&mut self, hash: &str) {
        if let Some((_, len)) = self.map.remove(hash) {
            self.bytes = self.bytes.saturating_sub(len);
        }
        self.order.retain(|h| h != hash);
    }

    /// Evicts the least recently used scenes, never `keep` (the one just
    /// added or built), until both limits hold or only `keep` is left.
    fn evict(&mut self, keep: &str) {
        while self.order.len() > SCENE_CACHE || self.bytes > SCENE_CACHE_BYTES {
            let Some(old) = self.order.iter().find(|h| *h != keep).cloned() else {
                break;
            };
            self.remove(&old);
        }
    }
}

struct Inner {
    cfg: WorkerConfig,
    http: reqwest::Client,
    /// Replaced when the coordinator no longer knows this worker's id.
    reg: std::sync::RwLock<Arc<Registered>>,
    scenes: Mutex<SceneCache>,
    /// Fetches in a row that failed, per scene hash (see
    /// [`MAX_SCENE_FETCHES`]); a scene leaves it when fetched.
    scene_failures: Mutex<HashMap<String, u32>>,
    stop: watch::Receiver<bool>,
    /// Set with `stop`, for the render threads: a unit still queued when the
    /// worker is told to stop is skipped (its lease given back), even before
    /// its own task has heard of the stop.
    halt: Arc<AtomicBool>,
    /// One thread per slot; units queue on it in the order they came.
    render: rayon::ThreadPool,
}

impl Inner {
    /// Fetches of scene `hash` that failed in a row.
    fn failed_fetches(&self, hash: &str) -> u32 {
        let map = self
            .scene_failures
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        map.get(hash).copied().unwrap_or(0)
    }

    /// Counts a fetch of scene `hash`: the [`MAX_SCENE_FETCHES`]th
    /// transient failure in a row is a lasting one, so that the units
    /// waiting on it fail with its reason.
    fn note_scene_fetch(
        &self,
        hash: &str,
        r: Result<Arc<Scene>, SceneError>,
    ) -> Result<Arc<Scene>, SceneError> {
        let mut map = self
            .scene_failures
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        let e = match r {
            Ok(scene) => {
                map.remove(hash);
                return Ok(scene);
            }
            Err(e) if e.transient => e,
            Err(e) => return Err(e),
        };
        // Bounded whatever hashes a coordinator names.
        if map.len() >= 4 * SCENE_CACHE && !map.contains_key(hash) {
            map.clear();
        }
        let n = map.entry(hash.to_string()).or_insert(0);
        *n = n.saturating_add(1);
        if *n < MAX_SCENE_FETCHES {
            return Err(e);
        }
        Err(SceneError {
            transient: false,
            message: format!("{e} ({n} fetches in a row failed)"),
        })
    }

    /// The current registration (its worker id and timings).
    fn reg(&self) -> Arc<Registered> {
        match self.reg.read() {
            Ok(r) => r.clone(),
            Err(poisoned) => poisoned.into_inner().clone(),
        }
    }

    fn set_reg(&self, reg: Registered) {
        match self.reg.write() {
            Ok(mut r) => *r = Arc::new(reg),
            Err(poisoned) => *poisoned.into_inner() = Arc::new(reg),
        }
    }
}

/// Sets its flag when dropped.
struct SetOnDrop(Arc<AtomicBool>);

impl Drop for SetOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Why a slot stopped working on a unit.
enum Abandon {
    Shutdown,
    Cancelled,
}

fn url(base: &str, path: &str) -> String {
    format!("{}{path}", base.trim_end_matches('/'))
}

/// A path segment from the coordinator (a lease id, a scene hash), escaped:
/// its own ids are `[0-9a-z_]`, which pass unchanged, but a `/`, `?`, `#` or
/// `..` from a broken or hostile peer must not make another URL.
fn seg(id: &str) -> percent_encoding::PercentEncode<'_> {
    const SEGMENT: &percent_encoding::AsciiSet =
        &percent_encoding::NON_ALPHANUMERIC.remove(b'_').remove(b'-');
    percent_encoding::utf8_percent_encode(id, SEGMENT)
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
    crate::farm::client::server_url(&cfg.coordinator).map_err(WorkerError::BadUrl)?;
    let (stop_tx, mut stop) = watch::channel(false);
    let halt = Arc::new(AtomicBool::new(false));
    let halting = halt.clone();
    tokio::spawn(async move {
        shutdown.await;
        halting.store(true, Ordering::Relaxed);
        let _ = stop_tx.send(true);
    });
    let http = crate::farm::tls::client_builder(cfg.ca_cert.as_deref())?
        .connect_timeout(Duration::from_secs(5))
        .build()?;
    let threads = cfg.threads.max(1);
    let Some(reg) = register(&http, &cfg, &mut stop).await? else {
        return Ok(());
    };
    tracing::info!(worker = %reg.worker_id, threads, "worker registered");
    let inner = Arc::new(Inner {
        cfg,
        http,
        reg: std::sync::RwLock::new(Arc::new(reg)),
        scenes: Mutex::new(SceneCache::default()),
        scene_failures: Mutex::new(HashMap::new()),
        stop,
        halt,
        render: rayon::ThreadPoolBuilder::new()
            .num_threads(threads.clamp(1, MAX_BATCH as usize))
            .thread_name(|i| format!("render-{i}"))
            .build()?,
    });
    let result = pump(inner).await;
    tracing::info!("worker stopped");
    result
}

/// Registers with the coordinator, waiting for it to come up; `None` if
/// shutdown came first.
async fn register(
    http: &reqwest::Client,
    cfg: &WorkerConfig,
    stop: &mut watch::Receiver<bool>,
) -> Result<Option<Registered>, WorkerError> {
    let mut backoff = Duration::from_millis(100);
    // Said at once, then every 30 s: a wrong --coordinator looks exactly
    // like a coordinator that is not up yet (one line in either case).
    let mut warned: Option<std::time::Instant> = None;
    loop {
        let req = authed(
            http.post(url(&cfg.coordinator, "/v1/worker/register")),
            &cfg.token,
        )
        .timeout(Duration::from_secs(10))
        .json(&RegisterWorker {
            name: cfg.name.clone(),
            // As many as the pump takes units for.
            slots: cfg.threads.clamp(1, MAX_BATCH as usize) as u32,
            renderer: crate::render::version::renderer_id().to_string(),
        });
        // A coordinator that accepts and never answers held a stop for the
        // request's whole timeout.
        let sent = tokio::select! {
            r = req.send() => r,
            _ = stopped(stop) => return Ok(None),
        };
        match sent {
            Ok(r) if r.status() == StatusCode::UNAUTHORIZED => {
                return Err(WorkerError::Unauthorized);
            }
            Ok(r) if final_refusal(r.status()) => {
                let status = r.status().as_u16();
                let detail = match read_json::<ErrorBody>(r, MAX_SHORT_REPLY).await {
                    Ok(b) => b.detail,
                    Err(e) => format!("(unreadable answer: {e})"),
                };
                return Err(WorkerError::Refused { status, detail });
            }
            Ok(r) if r.status().is_success() => {
                match read_json::<Registered>(r, MAX_SHORT_REPLY).await {
                    Ok(reg) => return Ok(Some(reg)),
                    Err(e) => tracing::warn!(error = %e, "bad registration answer"),
                }
            }
            // The coordinator's own 404 (a proxy's is retried below): the
            // URL has a path it does not serve, and always will.
            Ok(r) if r.status() == StatusCode::NOT_FOUND => {
                match read_json::<ErrorBody>(r, MAX_SHORT_REPLY).await {
                    Ok(b) if b.error == "not_found" => {
                        return Err(WorkerError::Refused {
                            status: 404,
                            detail: format!(
                                "{} (--coordinator is the server's base URL, without a path)",
                                b.detail
                            ),
                        });
                    }
                    _ => tracing::warn!("registration answered 404; retrying"),
                }
            }
            Ok(r) => tracing::warn!(status = %r.status(), "registration refused; retrying"),
            Err(e) if warned.is_none_or(|t| t.elapsed() >= Duration::from_secs(30)) => {
                warned = Some(std::time::Instant::now());
                let text = crate::farm::client::causes(&e);
                // A certificate or a protocol mismatch is not a coordinator
                // that is down: said as what it is, with its fix. Still
                // retried: a coordinator mid-deploy may change certificates.
                match crate::farm::client::fix_hint(&text) {
                    Some(hint) => tracing::warn!(
                        coordinator = %cfg.coordinator,
                        error = %text,
                        "cannot speak to the coordinator, a TLS or protocol mismatch{hint}; \
                         retrying (this repeats every 30 s)"
                    ),
                    None => tracing::warn!(
                        coordinator = %cfg.coordinator,
                        error = %text,
                        "coordinator not reachable; retrying (this repeats every 30 s)"
                    ),
                }
            }
            Err(e) => tracing::debug!(error = %e, "coordinator not reachable; retrying"),
        }
        if nap(stop, backoff).await {
            return Ok(None);
        }
        backoff = (backoff * 2).min(Duration::from_secs(2));
    }
}

/// Registration answers that say the request itself is wrong for this
/// coordinator. Anything else (5xx, 404 from a proxy while the coordinator
/// starts, 429) may pass, so registration is retried.
fn final_refusal(status: StatusCode) -> bool {
    matches!(
        status,
        StatusCode::BAD_REQUEST | StatusCode::CONFLICT | StatusCode::UNPROCESSABLE_ENTITY
    )
}

/// A rendered unit waiting to be delivered.
struct Done {
    lease: Lease,
    body: Vec<u8>,
    alive: KeepAlive,
    /// Uploads of this result, sent alone, that ran out of time (see
    /// [`MAX_SLOW_SENDS`]).
    slow: u32,
}

/// Heartbeats a finished unit's lease while its result waits: queued
/// behind other uploads, retried while the coordinator cannot store it, or
/// on a slow link. Left to lapse, the lease would count a failure against
/// the unit and this worker for work that is done, and hand it to someone
/// else to render again. Ends when dropped (the result delivered or given
/// up) or when the coordinator says the result is of no more use.
struct KeepAlive {
    task: tokio::task::JoinHandle<()>,
    /// When to give the result up, and why.
    give_up: Arc<Mutex<GiveUp>>,
}

/// When a waiting result is given up: now once the coordinator said it has
/// no use for it, else four leases and 30 s after the last heartbeat,
/// which moves it on whether extended or unheard. A coordinator away
/// (restarting, or cut off) gave the unit to nobody, and takes the result
/// once back (an expired lease whose unit is open is accepted, a unit done
/// meanwhile acknowledged): counting unheard beats, an outage of 2.5
/// minutes dropped every finished result the worker held.
struct GiveUp {
    at: tokio::time::Instant,
    /// The coordinator's reason, once it said the result is of no use.
    why: Option<String>,
}

impl Drop for KeepAlive {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Whether a result whose lease a heartbeat stopped for `why` (the
/// scheduler's reasons) is still worth delivering: the coordinator takes a
/// result for a unit that is still open, whoever holds it now (DESIGN
/// section 4), and the unit is done sooner than by the other worker's
/// render. A complete unit, a job gone or ended, or a lease the
/// coordinator does not know, make it useless.
fn still_useful(why: &str) -> bool {
    why == REASON_RE_LEASED || why == REASON_ENDED_BY_WORKER
}

impl KeepAlive {
    fn start(w: &Arc<Inner>, lease: &Lease, mut pace: Pace) -> KeepAlive {
        let grace = |lease_ms: u64| {
            Duration::from_millis(lease_ms.saturating_mul(4)) + Duration::from_secs(30)
        };
        let give_up = Arc::new(Mutex::new(GiveUp {
            at: tokio::time::Instant::now() + grace(lease.lease_ms),
            why: None,
        }));
        let (w, lease_id, until) = (w.clone(), lease.lease_id.clone(), give_up.clone());
        let set =
            move |at, why| *until.lock().unwrap_or_else(|p| p.into_inner()) = GiveUp { at, why };
        let task = tokio::spawn(async move {
            loop {
                pace.tick.tick().await;
                let beat = pace.beat(&w, &lease_id).await;
                let next = tokio::time::Instant::now() + grace(pace.lease_ms);
                match beat {
                    // Beating on: a later answer says when it is of no use
                    // (the other worker's result landed), and one resumes
                    // the lease if its unit is let go meanwhile.
                    Beat::Stop(why) if still_useful(&why) => {
                        tracing::debug!(lease = %lease_id, %why, "result kept: still of use");
                        set(next, None);
                    }
                    Beat::Stop(why) => return set(tokio::time::Instant::now(), Some(why)),
                    // (`beat` has followed a new lease time already.)
                    Beat::Extended(_) | Beat::Unheard => set(next, None),
                }
            }
        });
        KeepAlive { task, give_up }
    }

    /// When to give the result up, and why (`None`: no heartbeat came back
    /// in time).
    fn give_up(&self) -> (tokio::time::Instant, Option<String>) {
        let g = self.give_up.lock().unwrap_or_else(|p| p.into_inner());
        (g.at, g.why.clone())
    }
}

/// Why a result batch was not delivered.
enum SendError {
    Unauthorized,
    /// The coordinator does not know this worker's id: register again.
    UnknownWorker,
    /// The coordinator is away or not durable yet: send again later.
    Retry,
    /// The upload ran out of time (the coordinator's 408, or no answer
    /// within the request's timeout): send again, fewer bytes at once.
    Slow,
    /// The batch was refused as too large: send fewer at once, now.
    Smaller,
}

/// What a lease request came back with: units, `None` when none came up
/// within the long poll, or an error.
type Polled = Result<Option<Vec<Lease>>, SendError>;

/// The long poll for more units, running while a render thread has nothing
/// to do. A task of its own: a unit that ends while it waits must not
/// cancel it, since a poll dropped mid-answer loses units the coordinator
/// already granted (they wait out a lease before anyone else gets them).
/// Dropped, it is aborted (the worker is stopping).
struct Poll {
    /// Units it asks for; the results' replies ask for the rest.
    asked: usize,
    task: tokio::task::JoinHandle<Polled>,
}

impl Drop for Poll {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Poll {
    /// Asks for `asked` units after `delay`, retrying (with backoff) while
    /// the coordinator is away; ends with units, with `None` when none came
    /// up within the long poll, or with an error retrying cannot mend.
    fn start(w: &Arc<Inner>, asked: usize, delay: Duration) -> Poll {
        let w = w.clone();
        let task = tokio::spawn(async move {
            tokio::time::sleep(delay).await;
            let mut backoff = Duration::from_millis(100);
            loop {
                match lease_batch(&w, asked).await {
                    Err(SendError::Retry) => {
                        tokio::time::sleep(backoff).await;
                        backoff = (backoff * 2).min(Duration::from_secs(2));
                    }
                    other => return other,
                }
            }
        });
        Poll { asked, task }
    }
}

/// The running poll's answer, once it has one (never, when none runs);
/// the poll is then gone. Cancel-safe: dropped before the answer, the poll
/// runs on.
async fn answer(poll: &mut Option<Poll>) -> Polled {
    let Some(p) = poll.as_mut() else {
        return std::future::pending().await;
    };
    let r = (&mut p.task).await;
    *poll = None;
    // A poll task ends only by its answer: it is aborted only when dropped.
    r.unwrap_or(Err(SendError::Retry))
}

/// The worker's one conversation with the coordinator, for all its slots.
async fn pump(w: Arc<Inner>) -> Result<(), WorkerError> {
    let slots = w.cfg.threads.clamp(1, MAX_BATCH as usize);
    // Units held at once: every slot busy plus one waiting per slot.
    let held = (2 * slots).min(MAX_BATCH as usize);
    let mut stop = w.stop.clone();
    let mut units: JoinSet<Option<Done>> = JoinSet::new();
    let mut pending: Vec<Done> = Vec::new();
    let mut poll: Option<Poll> = None;
    let mut backoff = Duration::from_millis(100);
    let mut batch = BatchSize::new();
    // Before the next poll: paces registering again, so a coordinator that
    // forgets every id at once (two behind one address) is not hammered.
    let mut poll_delay = Duration::ZERO;
    // When uploads end once stopping (see [`cut_at_stop`]).
    let mut stop_deadline: Option<tokio::time::Instant> = None;
    loop {
        while let Some(r) = units.try_join_next() {
            pending.extend(r.ok().flatten());
        }
        let stopping = *stop.borrow();
        if stopping && poll.as_ref().is_some_and(|p| p.task.is_finished()) {
            // Its units start only to be given back at once: released, not
            // left to lapse against this worker.
            let a = answer(&mut poll).await;
            take_answer(&w, a, &mut units, &mut stop, &mut poll_delay).await?;
        }
        if stopping {
            // Aborted as it is dropped: units granted on the way lapse with
            // their leases.
            poll = None;
        }
        // Render threads with nothing to do: a long poll asks for that many
        // units, also while other units run or results wait to go, so a job
        // submitted now (or the units a reply could not give) reach them
        // without waiting for the last running unit or an upload to end.
        // Only for idle threads, idle worker or not: a unit won here beyond
        // them queues behind the running ones, where an idle worker could
        // have started it at once (asking for twice its slots, the first
        // idle worker served took a small job whole, and rendered it alone).
        // Units to queue come with the results' replies.
        let room = slots.saturating_sub(units.len());
        if !stopping && poll.is_none() && room > 0 {
            poll = Some(Poll::start(&w, room, poll_delay));
        }
        if !pending.is_empty() {
            // What the poll does not ask for: units to queue, which the
            // coordinator grants only beyond what idle workers wait for.
            let asking = poll.as_ref().map_or(0, |p| p.asked);
            let want = if stopping {
                0
            } else {
                held.saturating_sub(units.len() + asking)
            };
            // A poll that answers meanwhile has its units started at once:
            // the upload may take long (retried, or a slow link), and their
            // leases run from the grant.
            let send = cut_at_stop(
                send_results(&w, &mut pending, want, &mut batch),
                w.stop.clone(),
                &mut stop_deadline,
            );
            let sent = polling(&w, send, &mut poll, &mut units, &mut stop, &mut poll_delay).await?;
            let (sent, stopping) = match sent {
                Some(sent) => (sent, stopping),
                // Cut short by the stop: the held results' leases go back
                // now (below), without another try.
                None => (Err(SendError::Retry), true),
            };
            match sent {
                Ok(leases) => {
                    backoff = Duration::from_millis(100);
                    for l in leases {
                        start_unit(&w, &mut units, l);
                    }
                }
                Err(SendError::Unauthorized) => return Err(WorkerError::Unauthorized),
                // At once, stopping or not: each try halves the batch, down
                // to one result, which is judged alone.
                Err(SendError::Smaller) => {}
                // Stopping, and the last try (of the first batch) failed
                // too: the coordinator is away or cannot store them, so
                // every held result's lease is given back, and others redo
                // the units now rather than a lease later, with a failure
                // counted for each.
                Err(_) if stopping => {
                    let undelivered = std::mem::take(&mut pending);
                    let leases = undelivered.iter().map(|d| d.lease.lease_id.as_str());
                    let given_back = polling(
                        &w,
                        release_all(&w, leases),
                        &mut poll,
                        &mut units,
                        &mut stop,
                        &mut poll_delay,
                    )
                    .await?;
                    let results = undelivered.len();
                    if given_back == results {
                        tracing::warn!(
                            results,
                            "results not delivered before stopping; leases given back"
                        );
                    } else {
                        tracing::warn!(
                            results,
                            given_back,
                            "results not delivered before stopping; the leases not given back \
                             lapse within the lease time, each counted as a failure"
                        );
                    }
                }
                // (Result uploads name leases, not the worker: only the
                // lease requests learn of an unknown id.)
                Err(SendError::Retry | SendError::Slow | SendError::UnknownWorker) => {
                    drop_given_up(&mut pending);
                    let too_slow = give_up_slow(&w, &mut pending);
                    polling(
                        &w,
                        too_slow,
                        &mut poll,
                        &mut units,
                        &mut stop,
                        &mut poll_delay,
                    )
                    .await?;
                    // A stop that comes meanwhile gets one more try above.
                    let mut napping = stop.clone();
                    let nap = nap(&mut napping, backoff);
                    polling(&w, nap, &mut poll, &mut units, &mut stop, &mut poll_delay).await?;
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
            }
            continue;
        }
        if stopping && units.is_empty() {
            return Ok(());
        }
        tokio::select! {
            Some(r) = units.join_next(), if !units.is_empty() => pending.extend(r.ok().flatten()),
            a = answer(&mut poll) => {
                take_answer(&w, a, &mut units, &mut stop, &mut poll_delay).await?;
            }
            _ = stopped(&mut stop), if !stopping => {}
        }
    }
}

/// How long uploads may go on once the worker is told to stop (the one in
/// flight, then the last tries, every batch together): it went on for its
/// own timeout, a minute and more on a slow link or against a stalled
/// coordinator, then tried once more, past any orchestrator's patience
/// (Kubernetes kills after 30 s), and the results were lost with their
/// leases left to lapse. Per batch, a worker holding several batches'
/// worth (large tiles, many threads) took as many times this.
const STOP_UPLOAD: Duration = Duration::from_secs(8);

/// `work`'s output, or `None` once the worker has been told to stop (or
/// was already) and `deadline` passed without it. The first call that sees
/// the stop sets `deadline`, [`STOP_UPLOAD`] from then; later calls keep
/// it, and past it do not start `work` at all.
async fn cut_at_stop<T>(
    work: impl Future<Output = T>,
    mut stop: watch::Receiver<bool>,
    deadline: &mut Option<tokio::time::Instant>,
) -> Option<T> {
    tokio::pin!(work);
    if deadline.is_none() {
        tokio::select! {
            r = &mut work => return Some(r),
            _ = stopped(&mut stop) => {}
        }
    }
    let at = *deadline.get_or_insert_with(|| tokio::time::Instant::now() + STOP_UPLOAD);
    if tokio::time::Instant::now() >= at {
        return None;
    }
    tokio::time::timeout_at(at, work).await.ok()
}

/// Drives `work` to its end, acting on the answer of a poll that comes
/// meanwhile.
async fn polling<T>(
    w: &Arc<Inner>,
    work: impl Future<Output = T>,
    poll: &mut Option<Poll>,
    units: &mut JoinSet<Option<Done>>,
    stop: &mut watch::Receiver<bool>,
    poll_delay: &mut Duration,
) -> Result<T, WorkerError> {
    tokio::pin!(work);
    loop {
        tokio::select! {
            r = &mut work => return Ok(r),
            a = answer(poll) => take_answer(w, a, units, stop, poll_delay).await?,
        }
    }
}

/// Acts on a poll's answer: starts the units it brought, or registers
/// again when the coordinator does not know this worker.
async fn take_answer(
    w: &Arc<Inner>,
    answer: Polled,
    units: &mut JoinSet<Option<Done>>,
    stop: &mut watch::Receiver<bool>,
    poll_delay: &mut Duration,
) -> Result<(), WorkerError> {
    match answer {
        Ok(leases) => {
            *poll_delay = Duration::ZERO;
            for l in leases.into_iter().flatten() {
                start_unit(w, units, l);
            }
        }
        Err(SendError::Unauthorized) => return Err(WorkerError::Unauthorized),
        Err(SendError::UnknownWorker) => {
            // Units held meanwhile carry on: their heartbeats and results
            // name their leases, and the new id as their sender. A
            // coordinator of another renderer refuses this one.
            tracing::warn!("the coordinator does not know this worker; registering again");
            if let Some(reg) = register(&w.http, &w.cfg, stop).await? {
                tracing::info!(worker = %reg.worker_id, "worker registered");
                w.set_reg(reg);
            }
            *poll_delay =
                (*poll_delay * 2).clamp(Duration::from_millis(100), Duration::from_secs(2));
        }
        // The poll task retries these itself.
        Err(SendError::Retry | SendError::Slow | SendError::Smaller) => {}
    }
    Ok(())
}

fn start_unit(w: &Arc<Inner>, units: &mut JoinSet<Option<Done>>, lease: Lease) {
    let span = tracing::info_span!("unit", job = %lease.job_id, unit = lease.unit, lease = %lease.lease_id);
    let w = w.clone();
    units.spawn(async move { work(&w, lease).await }.instrument(span));
}

/// `Ok(None)` when no work came up within the long poll.
async fn lease_batch(w: &Inner, max: usize) -> Result<Option<Vec<Lease>>, SendError> {
    let reg = w.reg();
    let r = authed(
        w.http.post(url(&w.cfg.coordinator, "/v1/worker/leases")),
        &w.cfg.token,
    )
    .timeout(Duration::from_millis(reg.poll_wait_ms) + Duration::from_secs(15))
    .json(&LeaseBatchRequest {
        worker_id: reg.worker_id.clone(),
        max: max as u32,
    })
    .send()
    .await;
    match r {
        Ok(r) if r.status() == StatusCode::OK => {
            match read_json::<LeaseBatch>(r, MAX_LEASE_REPLY).await {
                Ok(b) => Ok(Some(b.leases)),
                Err(e) => {
                    tracing::warn!(error = %e, "unreadable leases");
                    Err(SendError::Retry)
                }
            }
        }
        Ok(r) if r.status() == StatusCode::NO_CONTENT => Ok(None),
        Ok(r) if r.status() == StatusCode::UNAUTHORIZED => Err(SendError::Unauthorized),
        Ok(r) if r.status() == StatusCode::NOT_FOUND => {
            if answers(r, "unknown_worker").await {
                Err(SendError::UnknownWorker)
            } else {
                tracing::warn!("lease request answered 404; retrying");
                Err(SendError::Retry)
            }
        }
        Ok(r) => {
            tracing::warn!(status = %r.status(), "lease request refused");
            Err(SendError::Retry)
        }
        Err(e) => {
            tracing::debug!(error = %e, "coordinator not reachable");
            Err(SendError::Retry)
        }
    }
}

/// Gives back the leases of results that were not delivered, all at once;
/// how many the coordinator took.
async fn release_all(w: &Inner, leases: impl Iterator<Item = &str>) -> usize {
    let taken = futures::future::join_all(leases.map(|id| release(w, id))).await;
    taken.into_iter().filter(|&t| t).count()
}

/// Reports the leases of `dropped` results failed with `error`, all at
/// once: a failure counted now, with its reason, where a lease left to
/// lapse counts one later as "worker lost".
async fn report_all(w: &Inner, dropped: &[Done], error: &str) {
    let reports = dropped
        .iter()
        .map(|d| report_failure(w, &d.lease.lease_id, error));
    futures::future::join_all(reports).await;
}

/// Drops the results of `pending` whose give-up time has passed (see
/// [`GiveUp`]), each with a warning: a finished render thrown away without
/// a word left the operator nothing to go on. Not reported failed: the
/// coordinator said the result is of no use (its unit complete, its job
/// over), or stopped answering its heartbeats long ago.
fn drop_given_up(pending: &mut Vec<Done>) {
    let now = tokio::time::Instant::now();
    pending.retain(|d| {
        let (at, why) = d.alive.give_up();
        if at > now {
            return true;
        }
        let why = why.unwrap_or_else(|| "no heartbeat came back for four leases and 30 s".into());
        tracing::warn!(
            lease = %d.lease.lease_id,
            job = %d.lease.job_id,
            unit = d.lease.unit,
            reason = %why,
            "result dropped"
        );
        false
    });
}

/// Drops, and reports failed, the results of `pending` that ran out of
/// time [`MAX_SLOW_SENDS`] times.
async fn give_up_slow(w: &Inner, pending: &mut Vec<Done>) {
    let (slow, keep): (Vec<Done>, Vec<Done>) = std::mem::take(pending)
        .into_iter()
        .partition(|d| d.slow >= MAX_SLOW_SENDS);
    *pending = keep;
    let reports = slow.iter().map(|d| {
        let error = format!(
            "result not delivered: its upload of {} bytes ran out of time {} times \
             (a link too slow for the coordinator's --body-timeout-ms?)",
            d.body.len(),
            d.slow
        );
        tracing::warn!(lease = %d.lease.lease_id, %error, "result given up");
        async move { report_failure(w, &d.lease.lease_id, &error).await }
    });
    futures::future::join_all(reports).await;
}

/// Sends the first results of `pending` (up to the batch limits and
/// `batch`'s size) in one request that also leases up to `want` units;
/// removes what the coordinator answered for, or refused outright.
async fn send_results(
    w: &Inner,
    pending: &mut Vec<Done>,
    want: usize,
    batch: &mut BatchSize,
) -> Result<Vec<Lease>, SendError> {
    if let Some(first) = pending.first()
        && too_big_for_a_batch(&first.lease.lease_id, first.body.len())
    {
        return send_one_result(w, pending).await.map(|()| Vec::new());
    }
    let mut n = 0;
    let mut bytes = 0;
    while n < pending.len() && n < MAX_BATCH as usize {
        let len = pending[n].body.len() + pending[n].lease.lease_id.len() + 6;
        if n > 0 && bytes + len > batch.bytes {
            break;
        }
        bytes += len;
        n += 1;
    }
    let body = encode_result_batch(
        pending[..n]
            .iter()
            .map(|d| (d.lease.lease_id.as_str(), d.body.as_slice())),
    );
    let path = format!("/v1/worker/results?{}&lease={want}", sender(w));
    let sent_at = tokio::time::Instant::now();
    let r = authed(w.http.post(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(time_for_body(BATCH_UPLOAD_BASE, body.len() as u64))
        .header(reqwest::header::CONTENT_TYPE, RESULT_BATCH_MEDIA_TYPE)
        .body(body)
        .send()
        .await;
    let r = match r {
        Ok(r) if r.status().is_success() => r,
        other => {
            let refusal = match refused(other).await {
                // Too large together (a proxy's body limit, say) says
                // nothing of each: fewer at once, down to one, which is
                // judged alone.
                Ok(r) if r.status == StatusCode::PAYLOAD_TOO_LARGE && n > 1 => {
                    tracing::debug!(results = n, "result batch too large; sending fewer");
                    batch.too_large(bytes);
                    return Err(SendError::Smaller);
                }
                Ok(refusal) => refusal,
                Err(SendError::Slow) => {
                    // Fewer bytes next time, down to one result, which
                    // counts its own timeouts.
                    batch.timed_out(bytes);
                    if n == 1 {
                        pending[0].slow += 1;
                    }
                    return Err(SendError::Slow);
                }
                Err(e) => return Err(e),
            };
            tracing::warn!(%refusal, results = n, "result batch refused");
            let dropped: Vec<Done> = pending.drain(..n).collect();
            report_all(w, &dropped, &format!("result refused: {refusal}")).await;
            return Ok(Vec::new());
        }
    };
    let reply = read_json::<ResultBatchReply>(r, MAX_LEASE_REPLY)
        .await
        .map_err(|e| {
            // Cut on the way back: the results are durable or not; a
            // resend is judged afresh (a duplicate at worst).
            tracing::debug!(error = %e, "result answer lost; resending");
            SendError::Retry
        })?;
    for item in &reply.results {
        match item.status {
            BatchItemStatus::Rejected | BatchItemStatus::UnknownLease => tracing::warn!(
                lease = %item.lease_id,
                status = ?item.status,
                error = item.error.as_deref().unwrap_or(""),
                "result refused"
            ),
            st => tracing::debug!(lease = %item.lease_id, status = ?st, "result delivered"),
        }
    }
    pending.drain(..n);
    batch.delivered(bytes, sent_at.elapsed());
    Ok(reply.leases)
}

/// Results refused for good: the answer's status and what its body said.
struct Refusal {
    status: StatusCode,
    detail: Option<String>,
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "HTTP {}", self.status)?;
        match &self.detail {
            Some(d) => write!(f, ": {d}"),
            None => Ok(()),
        }
    }
}

/// A result upload's answer that is not a success: the refusal when the
/// results were refused for good (the caller drops them and reports their
/// leases failed), else the error that has the caller try again (or stop:
/// unauthorized).
///
/// For good means the results themselves were judged: malformed, too
/// large (by the coordinator, or by a proxy's body limit, which every
/// retry meets again), not a result, or of a lease it has never heard of.
/// A body that did not arrive in time (408, or no answer within the
/// request's timeout), a proxy's 429 and a 404 that is not about the lease
/// say nothing about the results, so they are sent again: the
/// coordinator's 408 keeps the lease for exactly that.
async fn refused(r: Result<reqwest::Response, reqwest::Error>) -> Result<Refusal, SendError> {
    let r = match r {
        Ok(r) => r,
        // (A connect timeout is a coordinator away, not a slow upload.)
        Err(e) if e.is_timeout() && !e.is_connect() => {
            tracing::debug!(error = %e, "result upload timed out; retrying");
            return Err(SendError::Slow);
        }
        Err(e) => {
            tracing::debug!(error = %e, "coordinator not reachable; retrying");
            return Err(SendError::Retry);
        }
    };
    let status = r.status();
    match status {
        StatusCode::UNAUTHORIZED => return Err(SendError::Unauthorized),
        StatusCode::REQUEST_TIMEOUT => return Err(SendError::Slow),
        s if s == StatusCode::TOO_MANY_REQUESTS || !s.is_client_error() => {
            tracing::debug!(%status, "results not stored yet; retrying");
            return Err(SendError::Retry);
        }
        _ => {}
    }
    let body = read_json::<ErrorBody>(r, MAX_SHORT_REPLY).await.ok();
    if status == StatusCode::NOT_FOUND && body.as_ref().is_none_or(|b| b.error != "unknown_lease") {
        tracing::debug!(%status, "results not stored yet; retrying");
        return Err(SendError::Retry);
    }
    Ok(Refusal {
        status,
        detail: body.map(|b| b.detail),
    })
}

/// Whether a result with this lease id and body length would not fit a
/// batch body alone (the coordinator refuses batches over
/// [`MAX_BATCH_BYTES`]; a unit's result can be bigger).
fn too_big_for_a_batch(lease_id: &str, body_len: usize) -> bool {
    encode_result_batch_len(lease_id.len(), body_len) > MAX_BATCH_BYTES
}

/// Sends the first result of `pending` alone, by `PUT
/// /v1/worker/leases/{id}/result`, whose limit is the unit's own largest
/// encoding: for a result bigger than a batch may be (a 4096-pixel tile).
async fn send_one_result(w: &Inner, pending: &mut Vec<Done>) -> Result<(), SendError> {
    let Some(first) = pending.first() else {
        return Ok(());
    };
    let path = format!(
        "/v1/worker/leases/{}/result?{}",
        seg(&first.lease.lease_id),
        sender(w)
    );
    let r = authed(w.http.put(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(time_for_body(UPLOAD_BASE, first.body.len() as u64))
        .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
        .body(first.body.clone())
        .send()
        .await;
    match r {
        Ok(r) if r.status().is_success() => {
            tracing::debug!(lease = %first.lease.lease_id, "large result delivered");
        }
        other => match refused(other).await {
            Ok(refusal) => {
                tracing::warn!(lease = %first.lease.lease_id, %refusal, "result refused");
                let error = format!("result refused: {refusal}");
                report_all(w, std::slice::from_ref(first), &error).await;
            }
            Err(SendError::Slow) => {
                if let Some(first) = pending.first_mut() {
                    first.slow += 1;
                }
                return Err(SendError::Slow);
            }
            Err(e) => return Err(e),
        },
    }
    pending.remove(0);
    Ok(())
}

/// The heartbeats of one lease: every third of the lease, or the
/// registration's interval if shorter. The lease's own duration rules, and
/// each heartbeat's answer says it again: a coordinator restarted with a
/// shorter `--lease-ms` knows this worker's id, so no new registration
/// brings a new interval.
struct Pace {
    every: Duration,
    tick: tokio::time::Interval,
    /// The lease's duration, as the coordinator last said.
    lease_ms: u64,
}

impl Pace {
    fn new(w: &Inner, lease_ms: u64) -> Pace {
        let every = Pace::interval(w, lease_ms);
        Pace {
            every,
            tick: ticker(every),
            lease_ms,
        }
    }

    fn interval(w: &Inner, lease_ms: u64) -> Duration {
        Duration::from_millis(w.reg().heartbeat_ms.min(lease_ms / 3).max(10))
    }

    /// Sends one heartbeat and follows the lease time it answers.
    async fn beat(&mut self, w: &Inner, lease_id: &str) -> Beat {
        let beat = heartbeat(w, lease_id).await;
        if let Beat::Extended(Some(lease_ms)) = beat {
            if Pace::interval(w, lease_ms) != self.every {
                *self = Pace::new(w, lease_ms);
            }
            self.lease_ms = lease_ms;
        }
        beat
    }
}

/// Ticks every `every`, the first one `every` from now. A tick missed (a
/// heartbeat that hung for a while) is taken once, late, and the next one
/// comes `every` after it: with the default, every tick missed came at once
/// when the coordinator answered again, a burst of (stall / `every`)
/// heartbeats per lease at the very moment it was recovering (it renews
/// every lease after a stall anyway, so one heartbeat is enough).
fn ticker(every: Duration) -> tokio::time::Interval {
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick
}

/// Renders one leased unit; `None` if it ended without a result (failed,
/// cancelled, or given back at shutdown).
async fn work(w: &Arc<Inner>, lease: Lease) -> Option<Done> {
    if let Some(why) = lease_problem(&lease) {
        tracing::warn!(job = %lease.job_id, %why, "lease not renderable");
        report_failure(w, &lease.lease_id, &format!("lease not renderable: {why}")).await;
        return None;
    }
    let mut stop = w.stop.clone();
    let mut pace = Pace::new(w, lease.lease_ms);
    // Beating while the scene is fetched and built: that may take longer
    // than a lease (a large scene, a slow link), and every unit waiting on
    // it would expire and count a failure against this worker.
    let scene = {
        let fetch = scene_for(w, &lease.scene_hash);
        tokio::pin!(fetch);
        loop {
            // The stop before the tick, and raced against the heartbeat: a
            // coordinator that accepts and never answers held each beat for
            // its whole timeout, and a tick always came due meanwhile, so
            // the stop went unheard for as long as it hung.
            let beat = tokio::select! {
                biased;
                s = &mut fetch => break s,
                _ = stopped(&mut stop) => None,
                _ = pace.tick.tick() => tokio::select! {
                    biased;
                    s = &mut fetch => break s,
                    _ = stopped(&mut stop) => None,
                    b = pace.beat(w, &lease.lease_id) => Some(b),
                },
            };
            match beat {
                None => {
                    release(w, &lease.lease_id).await;
                    return None;
                }
                Some(Beat::Stop(why)) => {
                    tracing::info!(job = %lease.job_id, unit = lease.unit, %why, "unit dropped");
                    return None;
                }
                Some(Beat::Extended(_) | Beat::Unheard) => {}
            }
        }
    };
    let scene = match scene {
        Ok(s) => s,
        // Every unit waiting on the fetch gets the same error: counted as
        // failures, one network blip would fail all of them at once.
        Err(e) if e.transient => {
            tracing::warn!(job = %lease.job_id, error = %e, "scene not fetched; unit given back");
            release(w, &lease.lease_id).await;
            return None;
        }
        Err(e) => {
            tracing::warn!(job = %lease.job_id, error = %e, "scene unusable");
            report_failure(w, &lease.lease_id, &format!("scene: {e}")).await;
            return None;
        }
    };
    let pixel_samples =
        lease.rect.area() as u64 * u64::from(lease.samples.end - lease.samples.start);
    // Queued on the render threads now; set when this task ends, however it
    // ends (a result, a cancel, shutdown, or the task dropped with the
    // worker), so a unit still queued then is skipped and one rendering
    // stops at its next pixel.
    let abandoned = Arc::new(AtomicBool::new(false));
    let _skip_if_queued = SetOnDrop(abandoned.clone());
    let mut done_rx = queue_render(w, scene, &lease, abandoned.clone());
    let outcome = loop {
        // A finished render wins over a stop that came at the same time; the
        // stop over a tick, and over a heartbeat in flight (as above).
        tokio::select! {
            biased;
            r = &mut done_rx => break Ok(r),
            _ = stopped(&mut stop) => break Err(Abandon::Shutdown),
            _ = pace.tick.tick() => {
                let beat = tokio::select! {
                    biased;
                    r = &mut done_rx => break Ok(r),
                    _ = stopped(&mut stop) => break Err(Abandon::Shutdown),
                    b = pace.beat(w, &lease.lease_id) => b,
                };
                if let Beat::Stop(why) = beat {
                    tracing::info!(job = %lease.job_id, unit = lease.unit, %why, "unit dropped");
                    break Err(Abandon::Cancelled);
                }
            }
        }
    };
    let body = match outcome {
        Ok(Ok((Ok((body, rays)), took))) => {
            let secs = took.as_secs_f64();
            tracing::info!(
                ms = (secs * 1000.0).round() as u64,
                samples_per_sec = (pixel_samples as f64 / secs.max(1e-9)).round() as u64,
                rays,
                "unit rendered"
            );
            body
        }
        Ok(Ok((Err(_panic), _))) => {
            report_failure(w, &lease.lease_id, "the renderer panicked").await;
            return None;
        }
        // The render thread dropped the unit without a word: skipped as the
        // worker stops, or the pool going away.
        Ok(Err(_)) => {
            release(w, &lease.lease_id).await;
            return None;
        }
        Err(Abandon::Cancelled) => return None,
        Err(Abandon::Shutdown) => {
            // Stopped before the release's round trip: the render thread
            // takes the next unit (or stops) now, not seconds later.
            abandoned.store(true, Ordering::Relaxed);
            release(w, &lease.lease_id).await;
            return None;
        }
    };
    Some(Done {
        body,
        alive: KeepAlive::start(w, &lease, pace),
        lease,
        slow: 0,
    })
}

/// A render thread's answer: the tile's encoded result and its rays (or the
/// renderer's panic), and how long it took.
type Rendered = (std::thread::Result<(Vec<u8>, u64)>, Duration);

/// A finished tile's result bytes, encoded on the render thread that made
/// it: on the async runtime, a large tile's encoding (tens to hundreds of
/// milliseconds) held up heartbeats, the pump and other units.
fn encode_tile(tile: &TileBuffer) -> Vec<u8> {
    debug_assert!(
        tokio::runtime::Handle::try_current().is_err(),
        "a tile is encoded on a render thread, not on the async runtime"
    );
    tile.encode()
}

/// Queues `lease`'s unit on the render threads. The answer comes once it is
/// rendered; the sender is dropped unsent when the unit is skipped (it was
/// `abandoned`, or the worker halted, before it started), or given up at a
/// pixel once `abandoned`.
fn queue_render(
    w: &Inner,
    scene: Arc<Scene>,
    lease: &Lease,
    abandoned: Arc<AtomicBool>,
) -> oneshot::Receiver<Rendered> {
    let (settings, rect) = (lease.settings.clone(), lease.rect);
    let samples = lease.samples.start..lease.samples.end;
    let (done_tx, done_rx) = oneshot::channel();
    let halt = w.halt.clone();
    let span = tracing::Span::current();
    w.render.spawn(move || {
        if abandoned.load(Ordering::Relaxed) || halt.load(Ordering::Relaxed) {
            return;
        }
        let _enter = span.enter();
        tracing::info!(
            rect = %rect,
            samples = %format!("{}..{}", samples.start, samples.end),
            "rendering unit"
        );
        let t0 = std::time::Instant::now();
        // A panic must not take a pool thread (rayon aborts on one).
        let tile = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            render_tile_until(&scene, &settings, rect, samples, &abandoned)
                .map(|tile| (encode_tile(&tile), tile.rays))
        }));
        let tile = match tile {
            Ok(Some(tile)) => Ok(tile),
            // Given up: nobody waits for it any more.
            Ok(None) => return,
            Err(panic) => Err(panic),
        };
        let _ = done_tx.send((tile, t0.elapsed()));
    });
    done_rx
}

/// What a heartbeat came back with.
enum Beat {
    /// Stop working on the unit, and why.
    Stop(String),
    /// Extended; by this lease duration, when the coordinator says.
    Extended(Option<u64>),
    /// No usable answer (the coordinator away): keep rendering, the result
    /// may still land.
    Unheard,
}

/// The `worker_id=` query naming this worker (its id is the
/// coordinator's to choose, so it is escaped).
fn sender(w: &Inner) -> String {
    form_urlencoded::Serializer::new(String::new())
        .append_pair("worker_id", &w.reg().worker_id)
        .finish()
}

async fn heartbeat(w: &Inner, lease_id: &str) -> Beat {
    // Says who renders a lease from before a coordinator restart.
    let path = format!(
        "/v1/worker/leases/{}/heartbeat?{}",
        seg(lease_id),
        sender(w)
    );
    let r = authed(w.http.post(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(Duration::from_secs(10))
        .send()
        .await;
    match r {
        Ok(r) if r.status().is_success() => {
            match read_json::<HeartbeatReply>(r, MAX_SHORT_REPLY).await {
                Ok(h) if h.cancel => Beat::Stop(h.reason.unwrap_or_else(|| "canceled".into())),
                Ok(h) => Beat::Extended(h.lease_ms),
                Err(_) => Beat::Unheard,
            }
        }
        // The coordinator's own word, not a proxy's 404 (which says
        // nothing about the lease: stopping on it would let the lease lapse).
        Ok(r) if r.status() == StatusCode::NOT_FOUND => {
            if answers(r, "unknown_lease").await {
                Beat::Stop("lease unknown".into())
            } else {
                Beat::Unheard
            }
        }
        _ => Beat::Unheard,
    }
}

/// Gives a lease back; whether the coordinator took it (or had no such
/// lease, so nothing is left to lapse). Not taken, the lease lapses within
/// its lease time and counts as a failure of the unit and of this worker.
async fn release(w: &Inner, lease_id: &str) -> bool {
    let path = format!("/v1/worker/leases/{}", seg(lease_id));
    let r = authed(w.http.delete(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(Duration::from_secs(5))
        .send()
        .await;
    match taken(r).await {
        Ok(()) => {
            tracing::info!(lease = %lease_id, "lease released");
            true
        }
        Err(why) => {
            tracing::warn!(
                lease = %lease_id,
                error = %why,
                "lease not given back: it lapses within the lease time and counts as a failure"
            );
            false
        }
    }
}

/// Reports a lease's unit failed with `error`; whether the coordinator
/// took the report (as [`release`]).
async fn report_failure(w: &Inner, lease_id: &str, error: &str) -> bool {
    let path = format!("/v1/worker/leases/{}/failure", seg(lease_id));
    let r = authed(w.http.post(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(Duration::from_secs(10))
        .json(&FailureReport {
            error: error.to_string(),
        })
        .send()
        .await;
    match taken(r).await {
        Ok(()) => true,
        Err(why) => {
            tracing::warn!(
                lease = %lease_id,
                error = %why,
                "failure not reported: the lease lapses within the lease time and counts \
                 as a failure without its reason"
            );
            false
        }
    }
}

/// Whether a release or a failure report was taken: a success, or the
/// coordinator's own word that it has no such lease; else why not.
async fn taken(r: Result<reqwest::Response, reqwest::Error>) -> Result<(), String> {
    match r {
        Ok(r) if r.status().is_success() => Ok(()),
        Ok(r) if r.status() == StatusCode::NOT_FOUND => {
            if answers(r, "unknown_lease").await {
                Ok(())
            } else {
                Err(format!("HTTP {}", StatusCode::NOT_FOUND))
            }
        }
        Ok(r) => Err(format!("HTTP {}", r.status())),
        Err(e) => Err(crate::farm::client::http_message(&e)),
    }
}

/// The built scene for `hash`, fetched and built at most once at a time.
/// The fetch is a task of its own: the units that wait on it may be
/// dropped (cancelled, given back) while others of the same scene are yet
/// to come, and they would start it again.
async fn scene_for(w: &Arc<Inner>, hash: &str) -> Result<Arc<Scene>, SceneError> {
    let mut cell = {
        let mut cache = w.scenes.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(c) = cache.get(hash) {
            c
        } else {
            let (tx, rx) = watch::channel(None);
            cache.insert(hash, rx.clone());
            let (w, hash, mine) = (w.clone(), hash.to_string(), rx.clone());
            tokio::spawn(async move {
                // Not past the worker's end: it holds the worker's threads.
                let mut stop = w.stop.clone();
                let failed = w.failed_fetches(&hash);
                let fetch = async {
                    // After failures, a pause: the units are given back,
                    // and come straight back to this worker.
                    if failed > 0 {
                        let pause = Duration::from_millis(100 << failed.min(7));
                        tokio::time::sleep(pause).await;
                    }
                    fetch_and_build(&w, hash.clone()).await
                };
                let mut len = 0;
                let r = tokio::select! {
                    r = fetch => {
                        let r = r.map(|(scene, n)| {
                            len = n;
                            scene
                        });
                        w.note_scene_fetch(&hash, r)
                    }
                    _ = stopped(&mut stop) => Err(SceneError {
                        transient: true,
                        message: "the worker is stopping".into(),
                    }),
                };
                {
                    let mut cache = w.scenes.lock().unwrap_or_else(|p| p.into_inner());
                    match &r {
                        Ok(_) => cache.built(&hash, &mine, len),
                        // Not cached: the failure may be transient.
                        Err(_) => cache.forget(&hash, &mine),
                    }
                }
                tx.send_replace(Some(r));
            });
            rx
        }
    };
    match cell.wait_for(Option::is_some).await {
        Ok(r) => r.clone().unwrap_or_else(|| Err(fetch_lost())),
        Err(_) => Err(fetch_lost()),
    }
}

/// The fetch task ended without an answer (it panicked, or the runtime is
/// shutting down).
fn fetch_lost() -> SceneError {
    SceneError {
        transient: true,
        message: "the scene fetch ended without an answer".into(),
    }
}

/// Fetches the scene, retrying quick transient failures (a refused or
/// reset connection, a 5xx) three times over about 1.5 s, then builds it
/// (errors there are the scene's own); the built scene and its text's
/// length in bytes. A timeout is not retried: one 60 s
/// attempt is already two default leases, and a coordinator that slow is
/// better served by the units going back (the leases waiting on the fetch
/// are kept alive by their heartbeats meanwhile).
async fn fetch_and_build(w: &Inner, hash: String) -> Result<(Arc<Scene>, usize), SceneError> {
    let transient = |message: String| SceneError {
        transient: true,
        message,
    };
    let lasting = |message: String| SceneError {
        transient: false,
        message,
    };
    let path = format!("/v1/worker/scenes/{}", seg(&hash));
    let mut delay = Duration::from_millis(100);
    let mut attempt = 0;
    let bytes = loop {
        attempt += 1;
        // The answer's head within a minute, then its bytes at any pace
        // that does not stall for one: a big scene on a slow link takes
        // what its size takes.
        let req = authed(w.http.get(url(&w.cfg.coordinator, &path)), &w.cfg.token).send();
        let r = match tokio::time::timeout(SCENE_IDLE, req).await {
            Ok(r) => r,
            Err(_) => {
                let e = ReadError::Idle(SCENE_IDLE);
                return Err(transient(format!("fetching scene: {e}")));
            }
        };
        let err = match r {
            Ok(r) if r.status().is_success() => {
                match read_limited(r, MAX_SCENE_REPLY, SCENE_IDLE).await {
                    Ok(b) => break b,
                    Err(e @ ReadError::TooLong(_)) => {
                        return Err(lasting(format!("fetching scene: {e}")));
                    }
                    Err(e @ ReadError::Idle(_)) => {
                        return Err(transient(format!("fetching scene: {e}")));
                    }
                    Err(ReadError::Http(e)) => transient(format!(
                        "fetching scene: {}",
                        crate::farm::client::http_message(&e)
                    )),
                }
            }
            // Only the coordinator's own word that it has no such scene
            // is the job's problem: a proxy's 404 while it restarts, a 408,
            // a 429 or a 5xx say nothing about the scene.
            Ok(r) => {
                let status = r.status();
                if status == StatusCode::NOT_FOUND
                    && tokio::time::timeout(SCENE_IDLE, answers(r, "not_found"))
                        .await
                        .unwrap_or(false)
                {
                    return Err(lasting(
                        "fetching scene: the coordinator has no such scene".into(),
                    ));
                }
                transient(format!("fetching scene: HTTP {status}"))
            }
            // With the fix for a certificate or protocol mismatch, as at
            // registration: the coordinator may have changed its certificate.
            Err(e) => transient(format!(
                "fetching scene: {}",
                crate::farm::client::http_message(&e)
            )),
        };
        if attempt >= 4 {
            return Err(err);
        }
        tracing::debug!(error = %err, attempt, "scene fetch failed; retrying");
        tokio::time::sleep(delay).await;
        delay *= 2;
    };
    tokio::task::spawn_blocking(move || {
        if scene_io::hash_bytes(&bytes) != hash {
            return Err("scene bytes do not match their hash".to_string());
        }
        let desc: SceneDesc = serde_json::from_slice(&bytes).map_err(|e| e.to_string())?;
        let scene = scene_io::build_scene(&desc).map_err(|p| p.message)?;
        Ok((Arc::new(scene), bytes.len()))
    })
    .await
    .map_err(|e| lasting(e.to_string()))?
    .map_err(lasting)
}

/// Why a reply's body was not read.
#[derive(Debug, thiserror::Error)]
enum ReadError {
    #[error("the reply is longer than {0} bytes")]
    TooLong(usize),
    #[error("no byte of the reply for {0:?}")]
    Idle(Duration),
    #[error(transparent)]
    Http(#[from] reqwest::Error),
}

/// A reply's body of at most `limit` bytes (a declared length over it is
/// refused before any of it is read), each part of it within `idle` of
/// the one before.
async fn read_limited(
    mut r: reqwest::Response,
    limit: usize,
    idle: Duration,
) -> Result<Vec<u8>, ReadError> {
    if r.content_length().is_some_and(|n| n > limit as u64) {
        return Err(ReadError::TooLong(limit));
    }
    let mut body = Vec::new();
    while let Some(chunk) = tokio::time::timeout(idle, r.chunk())
        .await
        .map_err(|_| ReadError::Idle(idle))??
    {
        if body.len() + chunk.len() > limit {
            return Err(ReadError::TooLong(limit));
        }
        body.extend_from_slice(&chunk);
    }
    Ok(body)
}

/// A JSON reply of at most `limit` bytes.
async fn read_json<T: serde::de::DeserializeOwned>(
    r: reqwest::Response,
    limit: usize,
) -> Result<T, String> {
    // (Bounded by the request's own timeout, or the caller's.)
    let body = read_limited(r, limit, Duration::MAX)
        .await
        .map_err(|e| e.to_string())?;
    serde_json::from_slice(&body).map_err(|e| e.to_string())
}

/// Whether an error answer is the coordinator's, with this `code` (a
/// proxy's 404 has another body, or none).
async fn answers(r: reqwest::Response, code: &str) -> bool {
    matches!(read_json::<ErrorBody>(r, MAX_SHORT_REPLY).await, Ok(b) if b.error == code)
}

/// Why this worker cannot render a lease, if it cannot: its settings past
/// the renderer's limits (any frame size and spp: those limits are the
/// coordinator's), its rectangle not within one tile of the frame, or its
/// samples not a range of the pixel's. A coordinator's bug or a forged
/// reply must not have the worker allocate a tile of terabytes (a failed
/// allocation aborts the process) or draw samples the sampler does not
/// have.
fn lease_problem(l: &Lease) -> Option<String> {
    // Frame size and spp are the coordinator's to limit (--max-pixels,
    // --max-spp); the rest is fixed by the renderer.
    let limits = Limits {
        max_pixels: u64::MAX,
        max_image_side: u32::MAX,
        max_spp: u32::MAX,
        ..Limits::default()
    };
    if let Err(e) = l.settings.validate(&limits) {
        return Some(format!("settings: {e}"));
    }
    let (s, r) = (&l.settings, l.rect);
    if !r.in_frame(s.width, s.height) {
        return Some(format!(
            "rectangle {r} not within the {}x{} frame",
            s.width, s.height
        ));
    }
    if r.width() > s.tile || r.height() > s.tile {
        return Some(format!("rectangle {r} larger than a {} tile", s.tile));
    }
    if l.samples.start >= l.samples.end || l.samples.end > s.spp {
        return Some(format!(
            "samples {}..{} not within 0..{}",
            l.samples.start, l.samples.end, s.spp
        ));
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::farm::protocol::SampleRange;
    use crate::render::{Rect, SettingsOverrides};
    use axum::routing::{delete, get, post};
    use axum::{Json, Router};

    /// Serves `router` on 127.0.0.1 for the rest of the test; its base URL.
    async fn serve(router: Router) -> String {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        tokio::spawn(async move {
            let _ = axum::serve(listener, router).await;
        });
        format!("http://{addr}")
    }

    /// A tiny scene's canonical bytes and hash; each `r` (the sphere's
    /// radius) is another scene.
    fn scene(r: u32) -> (Vec<u8>, String) {
        let text = format!(
            "camera 0 1 5 0 1 0 0 1 0 45\nmaterial w diffuse 0.8 0.8 0.8\nsphere 0 1 0 {r} w\n"
        );
        let desc = scene_io::parse_scene(&text).expect("scene");
        let bytes = scene_io::canonical_json(&desc);
        let hash = scene_io::hash_bytes(&bytes);
        (bytes, hash)
    }

    /// A `side`x`side` frame in one tile at `spp`, leased whole as `id`.
    fn unit(id: &str, scene_hash: &str, side: u32, spp: u32, lease_ms: u64) -> Lease {
        let o = SettingsOverrides {
            width: Some(side),
            height: Some(side),
            tile: Some(side),
            spp: Some(spp),
            ..Default::default()
        };
        let limits = Limits {
            max_spp: u32::MAX,
            ..Limits::default()
        };
        Lease {
            lease_id: id.into(),
            job_id: "j".into(),
            scene_hash: scene_hash.into(),
            settings: o.resolve(&Default::default(), &limits).expect("settings"),
            unit: 0,
            rect: Rect::new(0, 0, side, side),
            samples: SampleRange { start: 0, end: spp },
            deadline_ms: 0,
            lease_ms,
        }
    }

    /// A stub's `POST /v1/worker/leases`: grants `leases` once, then holds
    /// every later poll open, as a coordinator with no more work does.
    fn grant_once(leases: Vec<Lease>) -> axum::routing::MethodRouter {
        let granted = Arc::new(AtomicBool::new(false));
        post(move || {
            let (granted, leases) = (granted.clone(), leases.clone());
            async move {
                if granted.swap(true, Ordering::Relaxed) {
                    std::future::pending::<()>().await;
                }
                Json(LeaseBatch { leases })
            }
        })
    }

    fn registered(lease_ms: u64) -> Registered {
        Registered {
            worker_id: "w_test".into(),
            lease_ms,
            heartbeat_ms: lease_ms / 3,
            poll_wait_ms: 1000,
        }
    }

    /// A worker's state for `coordinator`, registered, with `threads`
    /// render threads; the sender stops it.
    fn inner(coordinator: &str, threads: usize) -> (Arc<Inner>, watch::Sender<bool>) {
        let (stop_tx, stop) = watch::channel(false);
        let inner = Inner {
            cfg: WorkerConfig {
                coordinator: coordinator.into(),
                token: None,
                threads,
                name: "test".into(),
                ca_cert: None,
            },
            http: crate::farm::tls::client_builder(None)
                .expect("client")
                .connect_timeout(Duration::from_secs(5))
                .build()
                .expect("client"),
            reg: std::sync::RwLock::new(Arc::new(registered(30_000))),
            scenes: Mutex::new(SceneCache::default()),
            scene_failures: Mutex::new(HashMap::new()),
            stop,
            halt: Arc::new(AtomicBool::new(false)),
            render: rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool"),
        };
        (Arc::new(inner), stop_tx)
    }

    /// Log lines written while the guard lives, on this thread (a
    /// current-thread runtime keeps a test's requests on it).
    #[derive(Clone, Default)]
    struct Captured(Arc<Mutex<Vec<u8>>>);

    impl std::io::Write for Captured {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().expect("lock").extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for Captured {
        type Writer = Captured;
        fn make_writer(&'a self) -> Captured {
            self.clone()
        }
    }

    impl Captured {
        fn start() -> (Captured, tracing::subscriber::DefaultGuard) {
            let c = Captured::default();
            let sub = tracing_subscriber::fmt()
                .with_writer(c.clone())
                .with_ansi(false)
                .with_max_level(tracing::Level::INFO)
                .finish();
            (c.clone(), tracing::subscriber::set_default(sub))
        }
        /// What was logged so far, and forgets it.
        fn take(&self) -> String {
            let bytes = std::mem::take(&mut *self.0.lock().expect("lock"));
            String::from_utf8_lossy(&bytes).into_owned()
        }
    }

    /// A release or failure report that did not reach the coordinator is
    /// said to lapse, not logged as given back (it was, whatever the
    /// answer); the coordinator's 204, and its 404 for a lease it does not
    /// have, are taken.
    #[tokio::test]
    async fn a_release_that_failed_is_not_logged_as_given_back() {
        let (log, _guard) = Captured::start();
        // A port nobody listens on.
        let closed = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
            format!("http://{}", l.local_addr().expect("addr"))
        };
        let unknown = || async {
            let body = ErrorBody {
                error: "unknown_lease".into(),
                detail: "no lease l".into(),
                line: None,
            };
            (StatusCode::NOT_FOUND, Json(body))
        };
        let router = Router::new()
            .route(
                "/ok/v1/worker/leases/{id}",
                delete(|| async { StatusCode::NO_CONTENT }),
            )
            .route(
                "/ok/v1/worker/leases/{id}/failure",
                post(|| async { StatusCode::NO_CONTENT }),
            )
            .route("/gone/v1/worker/leases/{id}", delete(unknown))
            .route("/gone/v1/worker/leases/{id}/failure", post(unknown))
            .route(
                "/busy/v1/worker/leases/{id}",
                delete(|| async { StatusCode::SERVICE_UNAVAILABLE }),
            )
            .route(
                "/busy/v1/worker/leases/{id}/failure",
                post(|| async { StatusCode::SERVICE_UNAVAILABLE }),
            );
        let stub = serve(router).await;
        for (base, ok) in [
            (closed, false),
            (format!("{stub}/busy"), false),
            (format!("{stub}/ok"), true),
            (format!("{stub}/gone"), true),
        ] {
            let (w, _stop) = inner(&base, 1);
            assert_eq!(release(&w, "l_1").await, ok, "{base}");
            let said = log.take();
            assert_eq!(said.contains("lease released"), ok, "{base}: {said}");
            assert_eq!(
                said.contains("lapses within the lease time"),
                !ok,
                "{base}: {said}"
            );
            assert_eq!(report_failure(&w, "l_1", "boom").await, ok, "{base}");
            let said = log.take();
            assert_eq!(said.contains("failure not reported"), !ok, "{base}: {said}");
        }
    }

    /// Once stopped, every upload shares one deadline, [`STOP_UPLOAD`] after
    /// the stop was first seen (each batch had its own: three that hung took
    /// three times as long), and one past it is not started.
    #[tokio::test(start_paused = true)]
    async fn uploads_after_a_stop_share_one_deadline() {
        let (stop_tx, stop) = watch::channel(false);
        let mut deadline = None;
        let t0 = tokio::time::Instant::now();
        let before = async { tokio::time::sleep(Duration::from_secs(1)).await };
        assert_eq!(
            cut_at_stop(before, stop.clone(), &mut deadline).await,
            Some(())
        );
        assert_eq!(deadline, None, "no stop yet");
        let _ = stop_tx.send(true);
        let started = Arc::new(AtomicBool::new(false));
        for _ in 0..3 {
            let hung = async {
                started.store(true, Ordering::Relaxed);
                std::future::pending::<()>().await
            };
            assert_eq!(cut_at_stop(hung, stop.clone(), &mut deadline).await, None);
        }
        assert_eq!(t0.elapsed(), Duration::from_secs(1) + STOP_UPLOAD);
        started.store(false, Ordering::Relaxed);
        let late = async { started.store(true, Ordering::Relaxed) };
        assert_eq!(cut_at_stop(late, stop.clone(), &mut deadline).await, None);
        assert!(
            !started.load(Ordering::Relaxed),
            "not started past the deadline"
        );
    }

    /// A TLS listener on 127.0.0.1 with a self-signed certificate (which no
    /// client trusts), for the rest of the test; its address.
    async fn untrusted_tls() -> std::net::SocketAddr {
        let dir = tempfile::tempdir().expect("tempdir");
        let ck = rcgen::generate_simple_self_signed(vec!["127.0.0.1".into()]).expect("cert");
        let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
        std::fs::write(&cert, ck.cert.pem()).expect("write cert");
        std::fs::write(&key, ck.signing_key.serialize_pem()).expect("write key");
        let acceptor = crate::farm::tls::acceptor(&cert, &key).expect("acceptor");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let tls = listener.local_addr().expect("addr");
        tokio::spawn(async move {
            while let Ok((sock, _)) = listener.accept().await {
                let acceptor = acceptor.clone();
                tokio::spawn(async move {
                    let _ = acceptor.accept(sock).await;
                });
            }
        });
        tls
    }

    /// A scene fetch that meets a certificate the worker does not trust, or
    /// the other protocol, says so with the fix, as registration does (it
    /// said only "error sending request").
    #[tokio::test]
    async fn scene_fetch_errors_say_what_to_fix() {
        let tls = untrusted_tls().await;
        for (coordinator, fix) in [
            (format!("https://{tls}"), "--ca-cert"),
            (format!("http://{tls}"), "https:// URL"),
        ] {
            let (w, _stop) = inner(&coordinator, 1);
            let Err(e) = fetch_and_build(&w, scene(1).1).await else {
                panic!("{coordinator}: fetched");
            };
            assert!(e.transient, "{coordinator}: {e}");
            assert!(e.message.contains(fix), "{coordinator}: {e}");
        }
    }

    /// A coordinator whose certificate the worker does not trust, or that
    /// speaks the other protocol, is said to be that, with the fix
    /// (--ca-cert, an https:// or an http:// URL), not "not reachable" as
    /// if it were down; registration goes on trying all the same.
    #[tokio::test]
    async fn registration_errors_say_what_to_fix() {
        let (log, _guard) = Captured::start();
        let tls = untrusted_tls().await;
        let plain = serve(Router::new()).await;
        let plain = plain.replace("http://", "https://");
        for (coordinator, fix) in [
            (format!("https://{tls}"), "--ca-cert"),
            (format!("http://{tls}"), "https:// URL"),
            (plain, "http:// URL"),
        ] {
            let cfg = WorkerConfig {
                coordinator: coordinator.clone(),
                token: None,
                threads: 1,
                name: "test".into(),
                ca_cert: None,
            };
            let http = crate::farm::tls::client_builder(None)
                .expect("client")
                .build()
                .expect("client");
            let (_stop_tx, mut stop) = watch::channel(false);
            let tried =
                tokio::time::timeout(Duration::from_millis(500), register(&http, &cfg, &mut stop));
            assert!(tried.await.is_err(), "{coordinator}: still trying");
            let said = log.take();
            assert!(said.contains(fix), "{coordinator}: {said}");
            assert!(!said.contains("not reachable"), "{coordinator}: {said}");
        }
    }

    /// A scene used again is kept over scenes used since: eight other
    /// scenes after it, then one more, evicted it (by insertion order) and
    /// it was fetched and built again.
    #[tokio::test]
    async fn the_scene_cache_evicts_the_least_recently_used() {
        let scenes: HashMap<String, Vec<u8>> = (1..=10)
            .map(|r| {
                let (bytes, hash) = scene(r);
                (hash, bytes)
            })
            .collect();
        let hashes: Vec<String> = (1..=10).map(|r| scene(r).1).collect();
        let fetches = Arc::new(Mutex::new(HashMap::<String, u32>::new()));
        let counted = fetches.clone();
        let router = Router::new().route(
            "/v1/worker/scenes/{hash}",
            get(
                move |axum::extract::Path(hash): axum::extract::Path<String>| async move {
                    *counted
                        .lock()
                        .expect("lock")
                        .entry(hash.clone())
                        .or_default() += 1;
                    scenes.get(&hash).cloned().unwrap_or_default()
                },
            ),
        );
        let (w, _stop) = inner(&serve(router).await, 1);
        let a = &hashes[0];
        for h in &hashes[..SCENE_CACHE] {
            scene_for(&w, h).await.expect("scene");
        }
        scene_for(&w, a).await.expect("hit");
        scene_for(&w, &hashes[SCENE_CACHE]).await.expect("one more");
        scene_for(&w, a).await.expect("still a hit");
        let fetched_a = fetches.lock().expect("lock").get(a).copied();
        assert_eq!(fetched_a, Some(1), "fetched once");
        // The least recently used went instead.
        scene_for(&w, &hashes[1]).await.expect("scene");
        assert_eq!(w.scenes.lock().expect("lock").map.len(), SCENE_CACHE);
    }

    /// Scenes whose text passes [`SCENE_CACHE_BYTES`] together are evicted,
    /// least recently used first, except the one just built, which stays
    /// even alone over the budget.
    #[test]
    fn the_scene_cache_keeps_to_a_byte_budget() {
        let mut c = SceneCache::default();
        let cell = || watch::channel(None).1;
        let half = SCENE_CACHE_BYTES / 2;
        for h in ["a", "b"] {
            let rx = cell();
            c.insert(h, rx.clone());
            c.built(h, &rx, half);
        }
        assert_eq!((c.map.len(), c.bytes), (2, 2 * half));
        let rx = cell();
        c.insert("c", rx.clone());
        assert!(c.get("a").is_some(), "in flight, c takes no bytes yet");
        c.built("c", &rx, half);
        let mut held: Vec<&String> = c.map.keys().collect();
        held.sort();
        assert_eq!(held, ["a", "c"], "b was the least recently used");
        let rx = cell();
        c.insert("huge", rx.clone());
        c.built("huge", &rx, 3 * SCENE_CACHE_BYTES);
        assert_eq!(c.map.keys().collect::<Vec<_>>(), ["huge"]);
        assert_eq!(c.bytes, 3 * SCENE_CACHE_BYTES);
        // A stale cell (evicted, fetched anew) changes nothing.
        c.built("huge", &cell(), 1);
        c.forget("huge", &cell());
        assert_eq!(c.bytes, 3 * SCENE_CACHE_BYTES);
        c.forget("huge", &rx);
        assert_eq!((c.map.len(), c.order.len(), c.bytes), (0, 0, 0));
    }

    /// A unit's result is encoded on the render thread (`encode_tile`
    /// asserts it), and is the tile's encoding.
    #[tokio::test]
    async fn a_result_is_encoded_on_the_render_thread() {
        let (bytes, hash) = scene(1);
        let router = Router::new().route(
            "/v1/worker/scenes/{hash}",
            get(move || async move { bytes }),
        );
        let (w, _stop) = inner(&serve(router).await, 1);
        let l = unit("l", &hash, 8, 2, 30_000);
        let done = work(&w, l.clone()).await.expect("rendered");
        let tile = TileBuffer::decode(&done.body, l.rect).expect("decodes");
        let scene = scene_for(&w, &hash).await.expect("scene");
        let again = crate::render::render_tile(&scene, &l.settings, l.rect, 0..2);
        assert_eq!(tile.encode(), again.encode());
    }

    /// A heartbeat that hung for ten periods is followed by one more, a
    /// period later, not by the ten ticks it missed at once.
    #[tokio::test(start_paused = true)]
    async fn missed_heartbeat_ticks_do_not_burst() {
        use futures::FutureExt;
        let mut tick = ticker(Duration::from_millis(100));
        tokio::time::advance(Duration::from_secs(1)).await;
        let mut ready = 0;
        while ready < 20 && tick.tick().now_or_never().is_some() {
            ready += 1;
        }
        assert_eq!(ready, 1, "ticks ready at once after a 1 s stall");
        tokio::time::advance(Duration::from_millis(99)).await;
        assert!(tick.tick().now_or_never().is_none());
        tokio::time::advance(Duration::from_millis(1)).await;
        assert!(tick.tick().now_or_never().is_some(), "a period after");
    }

    /// A coordinator that takes heartbeats and never answers them must not
    /// hold a stop: the worker gives both its leases back at once and ends
    /// (it went on heartbeating, each beat waiting out its timeout, for as
    /// long as the coordinator hung, and no result was sent).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_stop_is_heard_while_heartbeats_hang() {
        let (bytes, hash) = scene(1);
        // Rendering takes seconds, a pixel milliseconds.
        let leases = vec![unit("l_0", &hash, 64, 1 << 14, 300), {
            let mut l = unit("l_1", &hash, 64, 1 << 14, 300);
            l.unit = 1;
            l
        }];
        let released = Arc::new(Mutex::new(Vec::<String>::new()));
        let results = Arc::new(AtomicBool::new(false));
        let (beat_tx, mut beat_rx) = watch::channel(false);
        let router = Router::new()
            .route(
                "/v1/worker/register",
                post(|| async { Json(registered(300)) }),
            )
            .route("/v1/worker/leases", grant_once(leases))
            .route(
                "/v1/worker/scenes/{hash}",
                get(move || async move { bytes }),
            )
            .route(
                "/v1/worker/leases/{id}/heartbeat",
                post(move || async move {
                    let _ = beat_tx.send(true);
                    std::future::pending::<()>().await
                }),
            )
            .route(
                "/v1/worker/leases/{id}",
                delete({
                    let released = released.clone();
                    move |axum::extract::Path(id): axum::extract::Path<String>| async move {
                        released.lock().expect("lock").push(id);
                        StatusCode::NO_CONTENT
                    }
                }),
            )
            .route(
                "/v1/worker/results",
                post({
                    let results = results.clone();
                    move || async move {
                        results.store(true, Ordering::Relaxed);
                        StatusCode::SERVICE_UNAVAILABLE
                    }
                }),
            );
        let url = serve(router).await;
        let stopped_at = Arc::new(Mutex::new(None));
        let at = stopped_at.clone();
        let shutdown = async move {
            let _ = beat_rx.wait_for(|b| *b).await;
            tokio::time::sleep(Duration::from_millis(200)).await;
            *at.lock().expect("lock") = Some(tokio::time::Instant::now());
        };
        let cfg = WorkerConfig {
            coordinator: url,
            token: None,
            threads: 1,
            name: "test".into(),
            ca_cert: None,
        };
        let ran = tokio::time::timeout(Duration::from_secs(10), run(cfg, shutdown)).await;
        let ended = tokio::time::Instant::now();
        ran.expect("the worker ends while heartbeats hang")
            .expect("worker ok");
        let stopped_at = stopped_at.lock().expect("lock").expect("stopped");
        assert!(
            ended - stopped_at < Duration::from_secs(2),
            "{:?} after the stop",
            ended - stopped_at
        );
        let mut released = released.lock().expect("lock").clone();
        released.sort();
        assert_eq!(released, ["l_0", "l_1"], "both leases given back");
        assert!(!results.load(Ordering::Relaxed), "nothing was rendered");
    }

    /// A unit still queued on the render threads when the worker is told to
    /// stop is skipped, even if its task has not heard of the stop yet (it
    /// started rendering after the stop).
    #[tokio::test]
    async fn a_queued_unit_is_skipped_after_a_stop() {
        let (bytes, _) = scene(1);
        let desc: SceneDesc = serde_json::from_slice(&bytes).expect("desc");
        let scene = Arc::new(scene_io::build_scene(&desc).expect("scene"));
        let (w, _stop) = inner("http://127.0.0.1:9", 1);
        // The one render thread busy until the stop.
        let (busy_tx, busy_rx) = std::sync::mpsc::channel::<()>();
        w.render.spawn(move || {
            let _ = busy_rx.recv();
        });
        let l = unit("l", "h", 4, 1, 1000);
        let abandoned = Arc::new(AtomicBool::new(false));
        let done = queue_render(&w, scene, &l, abandoned);
        w.halt.store(true, Ordering::Relaxed);
        drop(busy_tx);
        let r = tokio::time::timeout(Duration::from_secs(10), done)
            .await
            .expect("in time");
        assert!(r.is_err(), "the unit was skipped, not rendered");
    }

    /// A worker against a stub whose first heartbeat of the finished
    /// result (the first upload is held until then) stops the lease with
    /// `reason`, whose first upload is a 503 and whose later ones are
    /// accepted: the uploads it saw, and the worker's log, once `done` says
    /// the worker is through (or after 5 s).
    async fn result_after_a_stop(
        reason: &'static str,
        done: fn(usize, &str) -> bool,
    ) -> (usize, String) {
        use axum::response::IntoResponse;
        use std::sync::atomic::AtomicUsize;
        let (log, _guard) = Captured::start();
        let (bytes, hash) = scene(1);
        let lease = unit("l_0", &hash, 8, 2, 300);
        let uploads = Arc::new(AtomicUsize::new(0));
        let (stopped_tx, stopped_rx) = watch::channel(false);
        let stopped_tx = Arc::new(stopped_tx);
        let router = Router::new()
            .route(
                "/v1/worker/register",
                post(|| async { Json(registered(300)) }),
            )
            .route("/v1/worker/leases", grant_once(vec![lease]))
            .route(
                "/v1/worker/scenes/{hash}",
                get(move || async move { bytes }),
            )
            .route(
                "/v1/worker/leases/{id}/heartbeat",
                post({
                    let uploads = uploads.clone();
                    let stopped_tx = stopped_tx.clone();
                    move || async move {
                        let stop = uploads.load(Ordering::Relaxed) > 0 && !*stopped_tx.borrow();
                        if stop {
                            stopped_tx.send_replace(true);
                        }
                        Json(HeartbeatReply {
                            deadline_ms: 0,
                            cancel: stop,
                            reason: stop.then(|| reason.to_string()),
                            lease_ms: (!stop).then_some(300),
                        })
                    }
                }),
            )
            .route(
                "/v1/worker/results",
                post({
                    let uploads = uploads.clone();
                    move || async move {
                        if uploads.fetch_add(1, Ordering::Relaxed) == 0 {
                            let mut rx = stopped_rx.clone();
                            let _ = rx.wait_for(|s| *s).await;
                            // The heartbeat's answer is in before this one.
                            tokio::time::sleep(Duration::from_millis(100)).await;
                            return StatusCode::SERVICE_UNAVAILABLE.into_response();
                        }
                        Json(ResultBatchReply {
                            results: vec![crate::farm::protocol::BatchItemReply {
                                lease_id: "l_0".into(),
                                status: BatchItemStatus::Accepted,
                                error: None,
                            }],
                            leases: Vec::new(),
                        })
                        .into_response()
                    }
                }),
            );
        let cfg = WorkerConfig {
            coordinator: serve(router).await,
            token: None,
            threads: 1,
            name: "test".into(),
            ca_cert: None,
        };
        let (shutdown_tx, shutdown_rx) = oneshot::channel::<()>();
        let worker = tokio::spawn(run(cfg, async move {
            let _ = shutdown_rx.await;
        }));
        let t0 = tokio::time::Instant::now();
        let mut said = String::new();
        while t0.elapsed() < Duration::from_secs(5) {
            said.push_str(&log.take());
            if done(uploads.load(Ordering::Relaxed), &said) {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let _ = shutdown_tx.send(());
        let ran = tokio::time::timeout(Duration::from_secs(10), worker).await;
        ran.expect("the worker stops")
            .expect("join")
            .expect("worker ok");
        said.push_str(&log.take());
        (uploads.load(Ordering::Relaxed), said)
    }

    /// A heartbeat that says the unit was leased to another worker leaves
    /// the finished result useful (the coordinator takes a result for a
    /// unit that is still open): after a failed upload it is sent again,
    /// where it was dropped without a word.
    #[tokio::test]
    async fn a_result_of_a_re_leased_unit_is_sent_again() {
        let (uploads, said) = result_after_a_stop("unit re-leased", |n, _| n >= 2).await;
        assert_eq!(uploads, 2, "uploaded again: {said}");
        assert!(!said.contains("result dropped"), "{said}");
    }

    /// A result the coordinator has no use for (its unit complete) is
    /// dropped after a failed upload, with a warning naming its lease and
    /// why.
    #[tokio::test]
    async fn a_useless_result_is_dropped_with_a_warning() {
        let (uploads, said) = result_after_a_stop("unit already complete", |_, said| {
            said.contains("result dropped")
        })
        .await;
        assert_eq!(uploads, 1, "not sent again: {said}");
        let line = said
            .lines()
            .find(|l| l.contains("result dropped"))
            .unwrap_or_else(|| panic!("no warning: {said}"));
        assert!(line.contains("WARN"), "{line}");
        assert!(
            line.contains("l_0") && line.contains("unit already complete"),
            "{line}"
        );
    }

    /// A 64x32 frame of 16-pixel tiles at 8 spp, leased as `rect` and
    /// samples `start..end`.
    fn lease(rect: Rect, start: u32, end: u32) -> Lease {
        let o = SettingsOverrides {
            width: Some(64),
            height: Some(32),
            tile: Some(16),
            spp: Some(8),
            ..Default::default()
        };
        Lease {
            lease_id: "l".into(),
            job_id: "j".into(),
            scene_hash: "h".into(),
            settings: o
                .resolve(&Default::default(), &Limits::default())
                .expect("settings"),
            unit: 0,
            rect,
            samples: SampleRange { start, end },
            deadline_ms: 0,
            lease_ms: 1000,
        }
    }

    #[test]
    fn only_a_tile_of_the_frame_and_a_range_of_its_samples_is_rendered() {
        let ok = [
            lease(Rect::new(0, 0, 16, 16), 0, 8),
            lease(Rect::new(48, 16, 64, 32), 7, 8),
            lease(Rect::new(60, 30, 61, 31), 0, 1),
        ];
        for l in &ok {
            assert_eq!(lease_problem(l), None, "{}", l.rect);
        }
        let bad = [
            // A tile of terabytes, once allocated.
            lease(Rect::new(0, 0, 1 << 20, 1 << 20), 0, 8),
            lease(Rect::new(0, 0, 32, 16), 0, 8),
            lease(Rect::new(56, 0, 72, 16), 0, 8),
            lease(Rect::new(16, 0, 16, 16), 0, 8),
            lease(Rect::new(16, 16, 0, 0), 0, 8),
            lease(Rect::new(0, 0, 16, 16), 4, 4),
            lease(Rect::new(0, 0, 16, 16), 0, 9),
        ];
        for l in &bad {
            assert!(lease_problem(l).is_some(), "{} {:?}", l.rect, l.samples);
        }
        let mut deep = lease(Rect::new(0, 0, 16, 16), 0, 8);
        deep.settings.max_depth = u32::MAX;
        assert!(lease_problem(&deep).is_some_and(|p| p.contains("max_depth")));
        // Any frame size: that limit is the coordinator's.
        let mut wide = lease(Rect::new(0, 0, 16, 16), 0, 8);
        wide.settings.width = 1 << 20;
        wide.settings.height = 1 << 20;
        assert_eq!(lease_problem(&wide), None);
    }

    /// Timeouts halve a batch and it grows back once uploads are quick
    /// again (it stayed at one result for the worker's life after a store
    /// stall); a refusal as too large lowers the ceiling for good; growth
    /// never asks for more than the observed rate carries in half a
    /// timeout, so a link that stays slow is not timed out again.
    #[test]
    fn batches_shrink_on_timeouts_and_grow_back_at_a_good_rate() {
        let mut b = BatchSize::new();
        for _ in 0..30 {
            b.timed_out(b.bytes);
        }
        assert_eq!(b.bytes, 1, "down to one result");
        assert_eq!(b.ceiling, BATCH_BYTES);
        // Quick answers: back to the ceiling, doubling.
        let mut steps = 0;
        while b.bytes < BATCH_BYTES {
            let before = b.bytes;
            b.delivered(before, Duration::from_millis(20));
            assert_eq!(b.bytes, (2 * before).min(BATCH_BYTES));
            steps += 1;
        }
        assert_eq!(steps, 24);
        b.delivered(b.bytes, Duration::from_millis(20));
        assert_eq!(b.bytes, BATCH_BYTES, "never past the ceiling");
        // A link that carried 1 MiB in 40 s: twice that would take 80 s,
        // more than half of its timeout (60 s plus the size at the minimum
        // rate): no growth.
        let mut slow = BatchSize {
            bytes: 1 << 20,
            ceiling: BATCH_BYTES,
        };
        slow.delivered(1 << 20, Duration::from_secs(40));
        assert_eq!(slow.bytes, 1 << 20);
        // Too large: the ceiling comes down with it, and stays.
        b.too_large(8 << 20);
        assert_eq!((b.bytes, b.ceiling), (4 << 20, 4 << 20));
        b.delivered(4 << 20, Duration::from_millis(20));
        assert_eq!(b.bytes, 4 << 20);
        b.timed_out(4 << 20);
        b.delivered(2 << 20, Duration::from_millis(20));
        assert_eq!(b.bytes, 4 << 20);
    }

    #[test]
    fn path_segments_from_the_coordinator_are_escaped() {
        let ours = "l_3_0123456789abcdef_j-1";
        assert_eq!(seg(ours).to_string(), ours, "the farm's own ids pass");
        assert_eq!(seg("../jobs?x#y").to_string(), "%2E%2E%2Fjobs%3Fx%23y");
        assert_eq!(seg("é").to_string(), "%C3%A9");
    }

    /// Answers one request on `listener` with `head`, then `chunks` of
    /// 64 KiB until the client hangs up or they run out.
    async fn answer(listener: tokio::net::TcpListener, head: &'static str, chunks: usize) {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let Ok((mut sock, _)) = listener.accept().await else {
            return;
        };
        let mut req = [0u8; 4096];
        let _ = sock.read(&mut req).await;
        if sock.write_all(head.as_bytes()).await.is_err() {
            return;
        }
        let chunk = format!("{:x}\r\n{}\r\n", 64 << 10, "x".repeat(64 << 10));
        for _ in 0..chunks {
            if sock.write_all(chunk.as_bytes()).await.is_err() {
                return;
            }
        }
        let _ = sock.write_all(b"0\r\n\r\n").await;
    }

    async fn fetch(head: &'static str, chunks: usize, limit: usize) -> Result<Vec<u8>, ReadError> {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        let server = tokio::spawn(answer(listener, head, chunks));
        let http = crate::farm::tls::client_builder(None)
            .expect("client")
            .build()
            .expect("client");
        let r = http
            .get(format!("http://{addr}/"))
            .send()
            .await
            .expect("answer");
        let out = read_limited(r, limit, std::time::Duration::from_secs(60)).await;
        server.abort();
        out
    }

    /// A reply longer than its limit is refused: at once when its length is
    /// declared, after the limit when it is not (a body without end).
    #[tokio::test]
    async fn replies_are_read_up_to_their_limit() {
        const CHUNKED: &str = "HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n";
        let declared = "HTTP/1.1 200 OK\r\ncontent-length: 1000000000\r\n\r\n";
        let r = fetch(declared, 0, 1 << 20).await;
        assert!(matches!(r, Err(ReadError::TooLong(_))), "{r:?}");
        // Endless, as far as the reader can tell: 64 MiB offered.
        let r = fetch(CHUNKED, 1024, 1 << 20).await;
        assert!(matches!(r, Err(ReadError::TooLong(_))), "{r:?}");
        let r = fetch(CHUNKED, 16, 1 << 20).await.expect("at the limit");
        assert_eq!(r.len(), 1 << 20);
    }
}
