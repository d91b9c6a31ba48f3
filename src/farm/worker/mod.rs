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
//! many units as slots (at most 256), queued on a pool of `threads` render
//! threads: a thread that finishes a unit takes the next queued one at once
//! instead of idling for the result's round trip, and without a hand-over
//! through the async runtime (a wake-up per unit that cost milliseconds
//! with every core busy). On shutdown finished results are uploaded for up
//! to 8 s (`STOP_UPLOAD`), then the leases of every unit not delivered
//! (results, units rendering or queued) are given back at once; a killed
//! worker costs at most the lease time.
//!
//! # Layout
//! - this module: configuration, registration and the loop ([`run`]) that
//!   polls for units, starts them and sends their results;
//! - `lease`: the long poll and the lease request;
//! - `unit`: one unit's render, heartbeats, release and failure report;
//! - `upload`: results waiting to be delivered, batched and retried;
//! - `scenes`: the cache of built scenes, fetched by content hash;
//! - `http`: URLs, tokens and size-limited reads shared by the requests.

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
    LeaseBatchRequest, Lenient, MAX_BATCH, MAX_BATCH_BYTES, MAX_POLL_WAIT_MS,
    REASON_ENDED_BY_WORKER, REASON_RE_LEASED, RESULT_BATCH_MEDIA_TYPE, RegisterWorker, Registered,
    encode_result_batch, encode_result_batch_len, framed_item_len, time_for_body,
};
use crate::farm::scene_io;
use crate::render::{Limits, TileBuffer, render_tile_until};
use crate::scene::Scene;

mod http;
mod lease;
mod scenes;
mod unit;
mod upload;

use http::{MAX_SHORT_REPLY, authed, jittered, read_json, refusal_detail, retry_after, url};
use lease::{Poll, Polled, answer};
use scenes::{MAX_SCENE_FETCHES, SCENE_CACHE, SceneCache, SceneError};
use unit::{release_all, work};
use upload::{
    BatchSize, Done, Refusals, SendError, drop_given_up, give_up_refused, give_up_slow,
    send_results,
};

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
    /// Dial this address whatever the coordinator URL's host resolves to
    /// (the URL's port is kept). `serve` with TLS on one interface: its
    /// workers ask for `https://localhost:PORT`, the name its certificate
    /// holds, but `localhost` is not where it listens.
    pub connect_to: Option<std::net::IpAddr>,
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
    /// The worker token cannot be sent (see
    /// [`crate::farm::protocol::token_problem`]).
    #[error("--worker-token (PORTALFARM_WORKER_TOKEN): {0}")]
    BadToken(&'static str),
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
    /// When the worker was told to stop: releases and failure reports end
    /// [`STOP_UPLOAD`] + [`STOP_RELEASE`] after it ([`Inner::bounded`]).
    stopped_at: Arc<std::sync::OnceLock<tokio::time::Instant>>,
    /// One thread per slot; units queue on it in the order they came.
    render: rayon::ThreadPool,
    /// Leases held (units rendering, results waiting) whose last heartbeat
    /// went unheard ([`unit::Hearing`]). While any is, the worker asks for
    /// no units: one may have lapsed, its unit open again, and the first
    /// request to reach a coordinator back from an outage was granted it,
    /// a second render of a unit this worker had done, before the held
    /// lease's heartbeat resumed it.
    unheard: watch::Sender<usize>,
}

impl Inner {
    /// `usual`, the timeout of a release or failure report, cut to what is
    /// left of the stop's time for them once the worker is stopping (at
    /// least a millisecond: past it a request fails at once).
    pub(super) fn bounded(&self, usual: Duration) -> Duration {
        self.bounded_past(usual, Duration::ZERO)
    }

    /// [`Inner::bounded`], for a request whose time ends `past` after the
    /// releases' (the goodbye's [`STOP_LEAVE`]).
    pub(super) fn bounded_past(&self, usual: Duration, past: Duration) -> Duration {
        match self.stopped_at.get() {
            None => usual,
            Some(&at) => (at + STOP_UPLOAD + STOP_RELEASE + past)
                .saturating_duration_since(tokio::time::Instant::now())
                .min(usual)
                .max(Duration::from_millis(1)),
        }
    }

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

    /// Stops using what `drop` turns off under the registration `seen` (a
    /// newer one says anew): the coordinator refused a request that had it
    /// (`wait_ms`, `stopping=true`), a coordinator rolled back on the same
    /// data folder, which knows this worker's id, so no new registration
    /// comes to say it.
    fn downgrade(&self, seen: &Arc<Registered>, drop: impl FnOnce(&mut Registered)) {
        let mut r = self.reg.write().unwrap_or_else(|p| p.into_inner());
        if Arc::ptr_eq(&r, seen) {
            let mut reg = (**seen).clone();
            drop(&mut reg);
            *r = Arc::new(reg);
        }
    }

    fn set_reg(&self, reg: Registered) {
        match self.reg.write() {
            Ok(mut r) => *r = Arc::new(reg),
            Err(poisoned) => *poisoned.into_inner() = Arc::new(reg),
        }
    }
}

/// The registration with its poll wait at most [`MAX_POLL_WAIT_MS`], as
/// any coordinator of ours sends it: the poll's timeout follows it, so a
/// peer's `u64::MAX` left a poll that a silent connection held for good,
/// and the worker never asked for work again.
fn bounded(mut reg: Registered) -> Registered {
    if reg.poll_wait_ms > MAX_POLL_WAIT_MS {
        tracing::warn!(
            poll_wait_ms = reg.poll_wait_ms,
            "the coordinator's poll wait is past {MAX_POLL_WAIT_MS} ms; waiting at most that"
        );
        reg.poll_wait_ms = MAX_POLL_WAIT_MS;
    }
    reg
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
    if let Some(why) = cfg
        .token
        .as_deref()
        .and_then(crate::farm::protocol::token_problem)
    {
        return Err(WorkerError::BadToken(why));
    }
    let (stop_tx, mut stop) = watch::channel(false);
    let halt = Arc::new(AtomicBool::new(false));
    let halting = halt.clone();
    let stopped_at = Arc::new(std::sync::OnceLock::new());
    let stopping_at = stopped_at.clone();
    tokio::spawn(async move {
        shutdown.await;
        let _ = stopping_at.set(tokio::time::Instant::now());
        halting.store(true, Ordering::Relaxed);
        let _ = stop_tx.send(true);
    });
    let mut http = crate::farm::tls::client_builder(cfg.ca_cert.as_deref())?
        .connect_timeout(Duration::from_secs(5));
    if let (Some(ip), Ok(url)) = (cfg.connect_to, reqwest::Url::parse(&cfg.coordinator))
        && let Some(host) = url.host_str()
    {
        // (reqwest takes the port from the URL, not from this address.)
        http = http.resolve(host, std::net::SocketAddr::new(ip, 0));
    }
    let http = http.build()?;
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
        stopped_at,
        render: rayon::ThreadPoolBuilder::new()
            .num_threads(threads.clamp(1, MAX_BATCH as usize))
            .thread_name(|i| format!("render-{i}"))
            .build()?,
        unheard: watch::Sender::new(0),
    });
    let result = pump(inner.clone()).await;
    if result.is_ok() {
        // Its leases given back: the coordinator lists it offline now, not
        // as idle for a long poll and a lease (phantom capacity after
        // every scale-down), and requeues what a dropped poll was granted.
        unit::leave(&inner).await;
    }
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
        // A refusal's `Retry-After` (a proxy's 429, a 503): followed.
        let mut asked = Duration::ZERO;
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
                    Ok(reg) => return Ok(Some(bounded(reg))),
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
            Ok(r) => {
                let status = r.status();
                asked = retry_after(&r).unwrap_or_default();
                let detail = refusal_detail(r).await;
                // Every 2 s for as long as the coordinator is busy: said
                // once per 30 s, as an unreachable one is.
                if warned.is_none_or(|t| t.elapsed() >= Duration::from_secs(30)) {
                    warned = Some(std::time::Instant::now());
                    tracing::warn!(
                        %status,
                        detail,
                        "registration refused; retrying (this repeats every 30 s)"
                    );
                } else {
                    tracing::debug!(%status, detail, "registration refused; retrying");
                }
            }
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
        if nap(stop, jittered(backoff.max(asked))).await {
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
        StatusCode::BAD_REQUEST
            | StatusCode::FORBIDDEN
            | StatusCode::CONFLICT
            | StatusCode::UNPROCESSABLE_ENTITY
    )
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
    let mut refusals = Refusals::default();
    // Before the next poll: paces registering again, so a coordinator that
    // forgets every id at once (two behind one address) is not hammered.
    let mut poll_delay = Duration::ZERO;
    loop {
        while let Some(r) = units.try_join_next() {
            pending.extend(r.ok().flatten());
        }
        // Refusals count for the results that met them, and probe for
        // them: those gone (delivered, dropped, given up) leave neither to
        // a later one.
        if pending.is_empty() {
            refusals = Refusals::default();
            batch.probe = false;
        }
        // A poll running at the stop is kept while results or units keep
        // the worker (it sends no request after the stop), and the units
        // its answer brings start only to be given back at once. Dropped
        // at the stop, a grant on its way waited for the goodbye, up to
        // STOP_UPLOAD + STOP_RELEASE later, and lapsed first under leases
        // shorter than that. The worker's return drops it: a grant then
        // is requeued by the goodbye.
        let stopping = *stop.borrow();
        if stopping && poll.as_ref().is_some_and(|p| p.task.is_finished()) {
            let a = answer(&mut poll).await;
            take_answer(&w, a, &mut units, &mut stop, &mut poll_delay).await?;
        }
        // Render threads with nothing to do: a long poll asks for that many
        // units, also while other units run or results wait to go, so a job
        // submitted now (or the units a reply could not give) reach them
        // without waiting for the last running unit or an upload to end.
        // Only for idle threads, idle worker or not: a unit won here beyond
        // them queues behind the running ones, where an idle worker could
        // have started it at once (asking for twice its slots, the first
        // idle worker served took a small job whole, and rendered it alone).
        // Units to queue come with the results' replies. Results waiting
        // to go count as held: a worker whose uploads kept failing (a
        // proxy refusing them, a coordinator that cannot store) leased
        // unit after unit, their heartbeats keeping them from everyone.
        let room = slots
            .saturating_sub(units.len())
            .min(held.saturating_sub(units.len() + pending.len()));
        if !stopping && poll.is_none() && room > 0 {
            poll = Some(Poll::start(&w, room, poll_delay));
        }
        if !pending.is_empty() {
            // What the poll does not ask for: units to queue, which the
            // coordinator grants only beyond what idle workers wait for
            // (less the results this upload leaves waiting).
            let asking = poll.as_ref().map_or(0, |p| p.asked);
            let room = if stopping {
                0
            } else {
                held.saturating_sub(units.len() + asking)
            };
            // A poll that answers meanwhile has its units started at once:
            // the upload may take long (retried, or a slow link), and their
            // leases run from the grant.
            let send = cut_at_stop(
                send_results(&w, &mut pending, room, &mut batch),
                w.stop.clone(),
                &w.stopped_at,
            );
            let sent = polling(&w, send, &mut poll, &mut units, &mut stop, &mut poll_delay).await?;
            let (sent, stopping) = match sent {
                Some(sent) => (sent, stopping),
                // Cut short by the stop: the held results' leases go back
                // now (below), without another try.
                None => (Err(SendError::Retry), true),
            };
            let retry_in = match &sent {
                Err(e) if stopping => stop_retry_in(e, backoff, upload_time_left(&w.stopped_at)),
                _ => None,
            };
            match sent {
                Ok(leases) => {
                    // Another result landed; one refused alone still waits,
                    // alone, and its refusals go on counting.
                    if pending.iter().any(|d| d.suspect) {
                        batch.probe = true;
                    } else {
                        refusals = Refusals::default();
                    }
                    backoff = Duration::from_millis(100);
                    for l in leases {
                        start_unit(&w, &mut units, l);
                    }
                }
                Err(SendError::Unauthorized) => return Err(WorkerError::Unauthorized),
                // At once, stopping or not: each try halves the batch, down
                // to one result, which is judged alone.
                Err(SendError::Smaller) => {}
                // Stopping, with time for another try before STOP_UPLOAD
                // is over: tried again soon. Given back at the first
                // failure, every held result went, those the failed batch
                // did not carry too, where the coordinator was often back
                // at once (a kept-alive connection it had just closed, a
                // restart beside its workers).
                Err(_) if retry_in.is_some() => {
                    // Those the coordinator called useless meanwhile go;
                    // a probe that failed goes to the back, as below.
                    drop_given_up(&mut pending);
                    if batch.probe && pending.len() > 1 {
                        pending.rotate_left(1);
                    }
                    let nap = tokio::time::sleep(retry_in.unwrap_or_default());
                    polling(&w, nap, &mut poll, &mut units, &mut stop, &mut poll_delay).await?;
                    backoff = (backoff * 2).min(STOP_RETRY_MAX);
                }
                // Stopping, and STOP_UPLOAD is over (or would be before
                // the next try): the coordinator is away or cannot store
                // them, so every held result's lease is given back, and
                // others redo the units now rather than a lease later,
                // with a failure counted for each.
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
                             are requeued when this worker's goodbye reaches the coordinator, \
                             else they lapse within the lease time, each counted as a failure"
                        );
                    }
                }
                // (Result uploads name leases, not the worker: only the
                // lease requests learn of an unknown id.)
                Err(
                    e @ (SendError::Retry
                    | SendError::Slow
                    | SendError::UnknownWorker
                    | SendError::NotStored { .. }),
                ) => {
                    // At least as long as the coordinator asked (a full
                    // disk: 5 s), not every 2 s.
                    let mut pause = backoff;
                    let slow = matches!(e, SendError::Slow);
                    if let SendError::NotStored {
                        status,
                        waits,
                        retry_after,
                    } = e
                    {
                        pause = pause.max(retry_after.unwrap_or_default());
                        batch.probe = true;
                        let heard = pending.iter().all(|d| d.alive.heard());
                        // (Emptied, `pending` resets the refusals above.)
                        if refusals.refused(status, waits, heard, w.reg().lease_ms) {
                            // Those refused alone; the others get their try.
                            let (refused, kept) = std::mem::take(&mut pending)
                                .into_iter()
                                .partition::<Vec<Done>, _>(|d| d.suspect);
                            pending = kept;
                            let given_up = give_up_refused(&w, &refused, status);
                            polling(
                                &w,
                                given_up,
                                &mut poll,
                                &mut units,
                                &mut stop,
                                &mut poll_delay,
                            )
                            .await?;
                        }
                    }
                    // A probe that failed goes to the back: the next tries
                    // another result. Always the first, one result the
                    // coordinator cannot take (a slow link for its size, a
                    // merge that fails on it alone) held back every other,
                    // and the worker, its results counted as held, leased
                    // nothing more.
                    if (batch.probe || slow) && pending.len() > 1 {
                        pending.rotate_left(1);
                    }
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
                    // A stop that comes meanwhile ends the nap: the tries
                    // after it go on until STOP_UPLOAD has passed since it
                    // (a failure report begun before the stop keeps its
                    // own 10 s).
                    let mut napping = stop.clone();
                    let nap = nap(&mut napping, jittered(pause));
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

/// How long releases and failure reports may go on past [`STOP_UPLOAD`]
/// once the worker is told to stop, all of them together: each had its own
/// timeout, so results that finished after the first release round began
/// another, and a worker stopped against a hung coordinator took 18-20 s
/// instead of 13.
const STOP_RELEASE: Duration = Duration::from_secs(5);

/// How long the goodbye ([`unit::leave`]) may take past [`STOP_RELEASE`]:
/// sent after the releases, it had what they left, a millisecond against a
/// slow coordinator, and the units granted to a poll still waiting when
/// the worker ends, which only the goodbye requeues, waited out a lease.
const STOP_LEAVE: Duration = Duration::from_secs(1);

/// `work`'s output, or `None` once the worker has been told to stop (or
/// was already) and [`STOP_UPLOAD`] has passed since `stopped_at` without
/// it: every upload after the stop shares that deadline, and one past it
/// is not started. (Counted from when the upload first saw the stop, a stop
/// during a round of failure reports moved it as late as the reports'
/// own 10 s, and the releases after it had 1 ms.)
async fn cut_at_stop<T>(
    work: impl Future<Output = T>,
    mut stop: watch::Receiver<bool>,
    stopped_at: &std::sync::OnceLock<tokio::time::Instant>,
) -> Option<T> {
    tokio::pin!(work);
    if stopped_at.get().is_none() {
        tokio::select! {
            r = &mut work => return Some(r),
            _ = stopped(&mut stop) => {}
        }
    }
    // (Set before the stop is sent: the fallback serves tests that only
    // send it.)
    let at = *stopped_at.get_or_init(tokio::time::Instant::now) + STOP_UPLOAD;
    if tokio::time::Instant::now() >= at {
        return None;
    }
    tokio::time::timeout_at(at, work).await.ok()
}

/// The longest pause between two tries of an upload after the stop.
const STOP_RETRY_MAX: Duration = Duration::from_secs(1);

/// When a stopping worker tries an upload that failed with `e` again: after
/// `backoff` (at most [`STOP_RETRY_MAX`]) or the `Retry-After` a 503 asks
/// for, if that comes before the `left` of [`STOP_UPLOAD`] is over; else
/// `None`, and the results' leases are given back now, not after a nap to
/// the deadline.
fn stop_retry_in(e: &SendError, backoff: Duration, left: Duration) -> Option<Duration> {
    let asked = match e {
        SendError::NotStored { retry_after, .. } => retry_after.unwrap_or_default(),
        _ => Duration::ZERO,
    };
    let pause = backoff.min(STOP_RETRY_MAX).max(asked);
    (pause < left).then_some(pause)
}

/// What is left of [`STOP_UPLOAD`] since `stopped_at` (all of it before
/// the stop).
fn upload_time_left(stopped_at: &std::sync::OnceLock<tokio::time::Instant>) -> Duration {
    stopped_at.get().map_or(STOP_UPLOAD, |at| {
        (*at + STOP_UPLOAD).saturating_duration_since(tokio::time::Instant::now())
    })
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
        Err(
            SendError::Retry | SendError::Slow | SendError::Smaller | SendError::NotStored { .. },
        ) => {}
    }
    Ok(())
}

/// Starts rendering a unit, or, once the worker is stopping, gives its
/// lease back without fetching its scene.
fn start_unit(w: &Arc<Inner>, units: &mut JoinSet<Option<Done>>, lease: Lease) {
    let span = tracing::info_span!("unit", job = %lease.job_id, unit = lease.unit, lease = %lease.lease_id);
    let w = w.clone();
    if *w.stop.borrow() {
        units.spawn(
            async move {
                unit::release(&w, &lease.lease_id).await;
                None
            }
            .instrument(span),
        );
        return;
    }
    units.spawn(async move { work(&w, lease).await }.instrument(span));
}

#[cfg(test)]
mod tests;
