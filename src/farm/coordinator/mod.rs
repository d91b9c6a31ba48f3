//! The coordinator: owns jobs, hands out leases, assembles results, serves
//! the REST API. [`run`] serves on a bound listener until `shutdown`
//! resolves, so tests bind port 0 and the CLI binds the configured address.

pub mod api;
pub mod dashboard;
pub mod error;
pub mod fold;
pub mod key_locks;
pub mod lease_id;
pub mod openapi;
pub mod rate;
pub mod scheduler;
pub mod send_deadline;

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tokio::sync::watch;

pub use error::ApiError;
pub use scheduler::SchedConfig;

use crate::farm::protocol::{self, JobState};
use crate::farm::store::{Durability, Op, Store, StoreError};
use crate::render::output::{crop, film_from_bytes, film_to_bytes};
use crate::render::{Film, Limits, Rect, RenderSettings};
use scheduler::{EndSummary, Finished, JobEntry, Layout, NewJob, Scheduler};

#[derive(Debug, Clone)]
pub struct CoordinatorConfig {
    pub data_dir: PathBuf,
    /// Bearer token for the client API (`/v1/jobs...`); `None` = open.
    pub client_token: Option<String>,
    /// Bearer token for the worker API (`/v1/worker/...`); `None` = open.
    pub worker_token: Option<String>,
    pub limits: Limits,
    /// Longest scene text accepted, in bytes.
    pub max_scene_bytes: usize,
    /// Most work units one job may split into.
    pub max_units: u64,
    /// Most work units of all unfinished jobs together: each holds about
    /// 60 bytes of scheduler state from its submission on (a queued job of
    /// a million units is about 57 MB), so queued jobs need a bound too.
    pub max_open_units: u64,
    /// Most unfinished jobs: each holds its entry (a kilobyte or two),
    /// however few units it has.
    pub max_open_jobs: u64,
    /// Most bytes of scene (canonical JSON) the unfinished jobs hold, each
    /// scene once: one-unit jobs of distinct large scenes held them all in
    /// memory, outside any other bound.
    pub max_open_scene_bytes: u64,
    pub sched: SchedConfig,
    /// How long a lease request waits for work before answering 204.
    pub poll_wait: Duration,
    /// Longest wait for a request's headers (from its first byte, or from
    /// the end of the previous request on a kept-alive connection); then
    /// the connection is closed (slowloris).
    pub header_timeout: Duration,
    /// Longest time to read one request body, from the end of its headers,
    /// plus a second per [`MIN_BODY_RATE`](crate::farm::protocol::MIN_BODY_RATE)
    /// bytes the body declares; then 408. A total, not an idle timeout, so
    /// dripping bytes does not extend it. Also the base of the deadline for
    /// sending ([`send_deadline`]).
    pub body_timeout: Duration,
    /// Longest life of one event stream; then it ends and the client
    /// reconnects, starting again from a full `state` event. Bounds what an
    /// abandoned stream holds and lets a stream of a job that never ends
    /// finish.
    pub events_max: Duration,
    /// Serve HTTPS with this certificate chain and private key (PEM files);
    /// `None` = plain HTTP.
    pub tls: Option<TlsFiles>,
    /// What an acknowledged result survives: a killed process (default) or
    /// a power loss too.
    pub durability: Durability,
    /// A running job's stored results fold into its partial film once they
    /// pass this many bytes, or its film's 64 bytes a pixel if more, or a
    /// quarter of the volume's room if less ([`fold::fold_threshold`]): the
    /// most its unit rows take on disk.
    pub fold_bytes: u64,
    /// How long an ended job (completed, failed or canceled) is kept after
    /// its end; then it is forgotten, with its film and, once no job names
    /// it, its scene: `GET` answers 404, and its Idempotency-Key may name a
    /// new job. `None` keeps every job.
    pub keep_finished: Option<Duration>,
}

/// [`CoordinatorConfig::fold_bytes`] by default (256 MiB).
pub const DEFAULT_FOLD_BYTES: u64 = 256 << 20;

/// A certificate chain (leaf first) and its private key, PEM files.
#[derive(Debug, Clone)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

impl CoordinatorConfig {
    /// A worker not heard from for this long is shown as offline: an idle
    /// one calls at least once per long poll, a busy one once per lease.
    pub fn offline_after(&self) -> Duration {
        self.poll_wait + self.sched.lease
    }

    pub fn new(data_dir: impl Into<PathBuf>) -> CoordinatorConfig {
        CoordinatorConfig {
            data_dir: data_dir.into(),
            client_token: None,
            worker_token: None,
            limits: Limits::default(),
            max_scene_bytes: 16 << 20,
            max_units: 1 << 20,
            max_open_units: 4 << 20,
            max_open_jobs: 100_000,
            max_open_scene_bytes: 1 << 30,
            sched: SchedConfig::default(),
            poll_wait: Duration::from_secs(20),
            header_timeout: Duration::from_secs(10),
            body_timeout: Duration::from_secs(60),
            events_max: Duration::from_secs(600),
            tls: None,
            durability: Durability::Process,
            fold_bytes: DEFAULT_FOLD_BYTES,
            keep_finished: None,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("store: {0}")]
    Store(#[from] StoreError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Config(String),
}

/// Shared state of the running coordinator.
#[derive(Debug)]
pub struct Shared {
    pub cfg: CoordinatorConfig,
    sched: Mutex<Scheduler>,
    /// Jobs that ended in memory but whose final write failed, with when
    /// to try again and the back-off: the reaper retries them (encoding a
    /// film is not free, so not every tick), and so does a repeated cancel.
    unpersisted: Mutex<HashMap<String, (Finished, Instant, Duration)>>,
    /// Writes in flight ([`Shared::writing`]), and a wake-up when one
    /// ends: shutdown waits for them before it closes the store.
    persisting: std::sync::atomic::AtomicUsize,
    persisted: tokio::sync::Notify,
    pub store: Store,
    pub shutdown: watch::Receiver<bool>,
    pub metrics: Arc<crate::farm::metrics::Metrics>,
    /// Idempotency keys with a submission in flight.
    pub submitting: Arc<key_locks::KeyLocks>,
    /// Held while a job's accumulation film is made: the results that start
    /// a job arrive together, and each made a whole frame of its own (32
    /// results on a 2048x2048 job peaked at 6.7 GB for one 268 MB film).
    pub making_film: tokio::sync::Mutex<()>,
    /// Pixels that image requests may hold at once (`--max-pixels`, at
    /// least one band): each copies or decodes a film and encodes it, so N
    /// fetches of a large frame would hold N frames. An image response
    /// holds its permit until its bytes are sent or dropped. (Shared, so the
    /// bytes can carry the permit.)
    pub image_pixels: Arc<tokio::sync::Semaphore>,
    /// Pixels of decoded results held at once ([`RESULT_PIXELS`]): a batch
    /// decodes every tile it carries before any is merged (64 bytes a
    /// pixel; a 64 MiB batch of dark tiles is 16 M pixels, 1 GiB), and so
    /// would every upload at once.
    pub result_pixels: Arc<tokio::sync::Semaphore>,
    /// KiB of result bodies being read and held at once
    /// ([`RESULT_BODY_KIB`]): every upload read its body whole before any
    /// budget (12 uploads of 64 MiB at once peaked near 1 GB).
    pub result_body_kib: Arc<tokio::sync::Semaphore>,
    /// Bytes of job submissions being read, parsed and built at once
    /// ([`scene_budget`]), each from before its body is read: parsing holds
    /// about 15 times its text (a 16 MiB JSON scene peaked near 250 MB), and
    /// so would every submission at once.
    /// (Shared, so a parse the client hung up on keeps its permit to the end.)
    pub scene_bytes: Arc<tokio::sync::Semaphore>,
    /// A fold of stored results is running ([`fold::fold_if_due`]).
    pub folding: std::sync::atomic::AtomicBool,
    /// The reaper's round of [`Shared::retry_unpersisted`] is running.
    pub retrying: std::sync::atomic::AtomicBool,
    /// Jobs forgotten in memory whose removal from the store failed, for
    /// the next round of [`Shared::forget_old`].
    unforgotten: Mutex<Vec<String>>,
    /// A round of [`Shared::forget_old`] is running.
    pub forgetting: std::sync::atomic::AtomicBool,
}

/// Jobs [`Shared::forget_old`] removes per transaction (and per hold of
/// the scheduler lock).
pub const FORGET_BATCH: usize = 256;

/// Stored film bytes [`Shared::forget_old`] removes per transaction, past
/// its first job: the store's one writer walks every page of a deleted
/// film, 0.9 to 2 ms a MiB on this project's 2-core machine, so 32 MiB
/// holds results' commits back some 30 to 60 ms (256 films of 4 MiB held
/// them a second or two).
pub const FORGET_BATCH_BYTES: u64 = 32 << 20;

/// How often the reaper looks for jobs to forget, at most: a job is kept
/// at most this much longer than asked.
const FORGET_EVERY: Duration = Duration::from_secs(10);

/// Permits of [`Shared::result_pixels`]: the largest tile a unit may have
/// (4096x4096), 1 GiB decoded.
pub const RESULT_PIXELS: u32 = 1 << 24;

/// Permits of [`Shared::result_body_kib`]: four batches of the largest
/// size (64 MiB) at once, or many smaller uploads.
pub const RESULT_BODY_KIB: u32 = 256 << 10;

/// Permits of [`Shared::scene_bytes`]: two scenes of the largest size
/// (`--max-scene-bytes`) at once, or many small ones.
pub fn scene_budget(cfg: &CoordinatorConfig) -> u32 {
    // (At least one: an empty scene, under a limit of 0, still waits for none.)
    u32::try_from(cfg.max_scene_bytes.saturating_mul(2))
        .unwrap_or(u32::MAX)
        .max(1)
}

pub type AppState = Arc<Shared>;

/// A write in flight ([`Shared::writing`]); counted down on drop.
pub(crate) struct Writing(AppState);

impl Drop for Writing {
    fn drop(&mut self) {
        self.0
            .persisting
            .fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
        self.0.persisted.notify_waiters();
    }
}

/// Pixels of a live film copied per hold of the scheduler lock (1 MiB).
pub const BAND_PIXELS: u32 = 16 * 1024;

/// Permits of [`Shared::image_pixels`]: the largest frame a job may have.
pub fn image_budget(cfg: &CoordinatorConfig) -> usize {
    cfg.limits
        .max_pixels
        .clamp(u64::from(BAND_PIXELS), u64::from(u32::MAX)) as usize
}

/// Permits of [`Shared::image_pixels`] for work on `pixels` pixels: at
/// most the whole budget, so the largest frame waits for all of it rather
/// than for ever.
pub fn image_share(cfg: &CoordinatorConfig, pixels: u64) -> u32 {
    pixels.min(image_budget(cfg) as u64) as u32
}

/// What an image request holds of [`Shared::image_pixels`]: a share for
/// `pixels` pixels ([`image_share`]); none for work of at most
/// [`BAND_PIXELS`].
#[derive(Debug, Default)]
pub struct ImageMemory {
    permit: Option<tokio::sync::OwnedSemaphorePermit>,
    pixels: u64,
}

/// Copies `band` of `from` (frame coordinates) into `out`, which holds
/// `rect` of the frame; `band` lies inside both.
fn copy_rect(from: &Film, band: Rect, rect: Rect, out: &mut Film) {
    let (fw, ow) = (from.width as usize, out.width as usize);
    let (x0, x1) = (band.x0 as usize, band.x1 as usize);
    for y in band.y0..band.y1 {
        let src = y as usize * fw;
        let dst = (y - rect.y0) as usize * ow + (band.x0 - rect.x0) as usize;
        out.pixels[dst..dst + (x1 - x0)].copy_from_slice(&from.pixels[src + x0..src + x1]);
    }
}

impl Shared {
    /// The scheduler lock. A panic while holding it cannot leave torn state
    /// worth refusing service over (every mutation is a few field writes),
    /// so a poisoned lock is taken over.
    pub fn sched(&self) -> MutexGuard<'_, Scheduler> {
        self.sched.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Makes a finished job durable, then lets go of its in-memory film.
    /// Runs in a task of its own, so a caller that goes away (a client
    /// that hung up on its DELETE) cannot leave a job ended in memory and
    /// not on disk, to come back after a restart; a failed write is kept
    /// for [`Shared::retry_unpersisted`].
    pub async fn persist_finished(self: &Arc<Self>, f: Finished) -> Result<(), StoreError> {
        self.spawn_persist(f)
            .await
            .map_err(|e| StoreError::Write(format!("storing a finished job: {e}")))?
    }

    /// Makes every job of `finished` durable, as [`Shared::persist_finished`]
    /// does; all their writes start before any is awaited, so a caller that
    /// goes away after the first leaves none of the others unwritten and
    /// unrecorded. Failures are logged and kept for the retry.
    pub async fn persist_all(self: &Arc<Self>, finished: Vec<Finished>) {
        let writes: Vec<_> = finished
            .into_iter()
            .map(|f| self.spawn_persist(f))
            .collect();
        for w in writes {
            let _ = w.await;
        }
    }

    /// Counts a write in flight that shutdown must wait for before it
    /// closes the store (a job's end, or results being stored and merged,
    /// which may end jobs), until the guard is dropped, however its task
    /// ends.
    pub(crate) fn writing(self: &Arc<Self>) -> Writing {
        self.persisting
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Writing(self.clone())
    }

    /// Starts the write of a job's end, at once (before the caller's next
    /// await): the task that [`Shared::persist_finished`] awaits.
    fn spawn_persist(
        self: &Arc<Self>,
        f: Finished,
    ) -> tokio::task::JoinHandle<Result<(), StoreError>> {
        let me = self.clone();
        let writing = self.writing();
        tokio::spawn(async move {
            let _writing = writing;
            let id = f.id.clone();
            let r = me.write_finished(f.clone()).await;
            let mut pending = me.unpersisted.lock().unwrap_or_else(|p| p.into_inner());
            match &r {
                Ok(()) => {
                    pending.remove(&id);
                    // The store takes writes again (a full disk freed, say):
                    // the others' back-off is over, so the reaper's next
                    // round writes them. Each holds its film in memory and
                    // in the film budget until then, and a back-off grown
                    // to 60 s kept new jobs from starting that long.
                    let now = Instant::now();
                    for p in pending.values_mut() {
                        p.1 = p.1.min(now);
                    }
                }
                Err(e) => {
                    let wait = pending.get(&id).map_or(Duration::from_secs(1), |p| {
                        (p.2 * 2).min(Duration::from_secs(60))
                    });
                    tracing::error!(job = %id, error = %e, retry_in = ?wait, "could not store a finished job");
                    pending.insert(id, (f, Instant::now() + wait, wait));
                }
            }
            r
        })
    }

    /// Returns once job `id`'s end is in the store, if it has ended: a
    /// write still running (started by an earlier request, whose client may
    /// have given up on it) is waited for, and one that failed is made
    /// again. A job that has not ended, or is forgotten, returns at once;
    /// so does one whose end no write is making (none is in flight at all),
    /// rather than wait for nothing.
    pub async fn end_durable(self: &Arc<Self>, id: &str) -> Result<(), StoreError> {
        loop {
            // Enabled before the checks, so a write that ends between them
            // and the await still wakes it.
            let woken = self.persisted.notified();
            tokio::pin!(woken);
            woken.as_mut().enable();
            let stored = self
                .sched()
                .jobs
                .get(id)
                .is_none_or(|j| !j.state.is_terminal() || j.end_stored);
            if stored {
                return Ok(());
            }
            if let Some(f) = self.unpersisted(id) {
                return self.persist_finished(f).await;
            }
            if self.persisting.load(std::sync::atomic::Ordering::SeqCst) == 0 {
                return Ok(());
            }
            woken.await;
        }
    }

    /// The unpersisted end of job `id`, if its write failed before.
    pub fn unpersisted(&self, id: &str) -> Option<Finished> {
        let pending = self.unpersisted.lock().unwrap_or_else(|p| p.into_inner());
        pending.get(id).map(|p| p.0.clone())
    }

    /// At shutdown: waits (up to `limit`) for the job-end writes in flight,
    /// then tries once more every one that failed, whatever its back-off.
    async fn drain_persists(self: &Arc<Self>, limit: Duration) {
        let deadline = tokio::time::Instant::now() + limit;
        let wait_idle = || async {
            loop {
                let woken = self.persisted.notified();
                tokio::pin!(woken);
                woken.as_mut().enable();
                if self.persisting.load(std::sync::atomic::Ordering::SeqCst) == 0 {
                    return true;
                }
                if tokio::time::timeout_at(deadline, woken).await.is_err() {
                    return false;
                }
            }
        };
        if wait_idle().await {
            self.retry_unpersisted_at(Instant::now() + Duration::from_secs(3600))
                .await;
        }
        let left = self
            .unpersisted
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .len();
        if left > 0 {
            tracing::error!(
                jobs = left,
                "job ends not stored at shutdown: after a restart those jobs are as last stored"
            );
        }
    }

    /// Writes again the job ends whose write failed and whose back-off
    /// has passed.
    pub async fn retry_unpersisted(self: &Arc<Self>) {
        self.retry_unpersisted_at(Instant::now()).await;
    }

    async fn retry_unpersisted_at(self: &Arc<Self>, now: Instant) {
        let pending: Vec<Finished> = {
            let p = self.unpersisted.lock().unwrap_or_else(|p| p.into_inner());
            p.values()
                .filter(|p| p.1 <= now)
                .map(|p| p.0.clone())
                .collect()
        };
        for f in pending {
            let _ = self.persist_finished(f).await;
        }
    }

    /// Forgets the ended jobs past [`CoordinatorConfig::keep_finished`]:
    /// from memory first, so that nothing serves a job whose film is about
    /// to go, then from the store, [`FORGET_BATCH`] at a time and at most
    /// [`FORGET_BATCH_BYTES`] of films past the first. A failed removal is
    /// tried again by the next round, that batch alone before any other
    /// (so rounds that fail while the store refuses do not pile up into one
    /// transaction past both bounds); until then the job's row also keeps
    /// its Idempotency-Key taken: a new job with it is a 503.
    pub async fn forget_old(&self) {
        let Some(keep) = self.cfg.keep_finished else {
            return;
        };
        let cutoff = scheduler::now_ms().saturating_sub(keep.as_millis() as u64);
        loop {
            let retry =
                std::mem::take(&mut *self.unforgotten.lock().unwrap_or_else(|p| p.into_inner()));
            // Queued under the lock that forgets them: a submission that
            // then finds a forgotten job's key free queues its job after
            // this, so the key's old row is gone when the new one commits.
            let (ids, more, write) = {
                let mut s = self.sched();
                let (ids, more) = if retry.is_empty() {
                    s.forget_ended_before(cutoff, FORGET_BATCH, FORGET_BATCH_BYTES)
                } else {
                    (retry, true)
                };
                if ids.is_empty() {
                    return;
                }
                let write = self.store.queue(vec![Op::Forget { ids: ids.clone() }]);
                (ids, more, write)
            };
            let n = ids.len() as u64;
            if let Err(e) = write.await {
                tracing::error!(jobs = n, error = %e, "could not remove forgotten jobs from the store; trying again later");
                self.unforgotten
                    .lock()
                    .unwrap_or_else(|p| p.into_inner())
                    .extend(ids);
                return;
            }
            crate::farm::metrics::inc(&self.metrics.jobs_forgotten, n);
            tracing::info!(
                jobs = n,
                keep_secs = keep.as_secs(),
                "forgot jobs ended longer ago than they are kept"
            );
            if !more {
                return;
            }
        }
    }

    async fn write_finished(&self, f: Finished) -> Result<(), StoreError> {
        // The encoding (about 20 bytes a pixel, gigabytes at the largest
        // frame) lives until it is written: it waits for, and holds, image
        // memory as an image request's does, so many jobs ending at once
        // (a cancel of all, a restore) stay within the budget too.
        let _memory;
        let bytes = match f.film.clone() {
            Some(film) => {
                let pixels = u64::from(film.width) * u64::from(film.height);
                _memory = self
                    .image_pixels
                    .acquire_many(image_share(&self.cfg, pixels))
                    .await
                    .map_err(|_| StoreError::Closed)?;
                Some(
                    tokio::task::spawn_blocking(move || film_to_bytes(&film))
                        .await
                        .map_err(|e| StoreError::Write(e.to_string()))?,
                )
            }
            None => None,
        };
        let summary =
            serde_json::to_string(&f.end_summary).map_err(|e| StoreError::Write(e.to_string()))?;
        let film_bytes = bytes.as_ref().map_or(0, |b| b.len() as u64);
        self.store
            .write(vec![Op::Finish {
                id: f.id.clone(),
                state: f.state.name().to_string(),
                finished_ms: f.finished_ms,
                error: f.error.clone(),
                end_summary_json: summary,
                film: bytes,
            }])
            .await?;
        self.sched().end_stored(&f.id, film_bytes);
        Ok(())
    }

    /// Makes `held` cover work on `pixels` pixels, waiting for the memory.
    /// A smaller share is let go first: requests each holding part of the
    /// budget while they wait for the rest could wait for ever.
    pub async fn hold_image_memory(
        &self,
        held: &mut ImageMemory,
        pixels: u64,
    ) -> Result<(), ApiError> {
        if pixels <= u64::from(BAND_PIXELS) || pixels <= held.pixels {
            return Ok(());
        }
        *held = ImageMemory::default();
        let permit = self
            .image_pixels
            .clone()
            .acquire_many_owned(image_share(&self.cfg, pixels))
            .await
            .map_err(|e| ApiError::Unavailable(e.to_string()))?;
        *held = ImageMemory {
            permit: Some(permit),
            pixels,
        };
        Ok(())
    }

    /// Lets go of what `held` holds past work on `pixels` pixels: a stored
    /// frame, decoded whole, once cut to a small rectangle (a slow client
    /// reading that rectangle held the whole frame's share until its send
    /// deadline).
    pub fn shrink_image_memory(&self, held: &mut ImageMemory, pixels: u64) {
        let keep = if pixels <= u64::from(BAND_PIXELS) {
            0
        } else {
            image_share(&self.cfg, pixels) as usize
        };
        if let Some(p) = held.permit.as_mut() {
            drop(p.split(p.num_permits().saturating_sub(keep)));
            held.pixels = held.pixels.min(pixels);
        }
    }

    /// Copies `rect` of job `id`'s live film into `out` band by band, taking
    /// the scheduler lock for one band at a time (about [`BAND_PIXELS`]
    /// pixels, a fraction of a millisecond) and pausing between bands, so a
    /// copy of the biggest frame (seconds) never holds the lock that every
    /// request and merge needs.
    /// Units merged during the copy show in the bands copied after them: each
    /// pixel is some moment's sum, as in any image of a running job. If the
    /// job ends midway, the rest comes from its final film (a superset of
    /// what was merged before); `false` if that is gone too (written to the
    /// store), and the caller starts over from the store.
    fn copy_live_film(&self, id: &str, rect: Rect, out: &mut Film) -> bool {
        let rows = (BAND_PIXELS / rect.width().max(1)).max(1);
        let mut y = rect.y0;
        while y < rect.y1 {
            let band = Rect::new(rect.x0, y, rect.x1, (y + rows).min(rect.y1));
            let s = self.sched();
            let Some(j) = s.jobs.get(id) else {
                return false;
            };
            if let Some(f) = j.run.as_ref().and_then(|r| r.film.as_ref()) {
                copy_rect(f, band, rect, out);
                drop(s);
                y = band.y1;
                if y < rect.y1 {
                    // std's mutex is not fair: relocked at once, the copier
                    // wins it again before a woken waiter runs (a copy of
                    // 512 MB kept others waiting 135-265 ms in a test of
                    // this loop; yield_now did not help). A sleep of any
                    // length lets them in: worst wait 0.56-0.84 ms, the
                    // copy 5-15 % slower.
                    std::thread::sleep(Duration::from_micros(1));
                }
                continue;
            }
            let Some(f) = j.final_film.clone() else {
                return false;
            };
            drop(s);
            copy_rect(&f, Rect::new(rect.x0, y, rect.x1, rect.y1), rect, out);
            return true;
        }
        true
    }

    /// The film of a job, or only the part inside `rect`: a live job's is
    /// copied outside the scheduler lock (`Shared::copy_live_film`), so a
    /// small rectangle costs little and a whole frame stalls nobody. `Err`
    /// for a rectangle outside the frame.
    ///
    /// `memory` is what the caller holds for the rectangle; a film found
    /// only in the store is decoded whole to be cut, so it is first grown
    /// to the whole frame. (Sized beforehand, a request that found the film
    /// in memory and waited while the job's end was written decoded the
    /// whole stored frame under a rectangle's share.)
    pub async fn film_region(
        self: &Arc<Self>,
        id: &str,
        rect: Option<Rect>,
        memory: &mut ImageMemory,
    ) -> Result<Option<Arc<Film>>, ApiError> {
        let outside = || {
            ApiError::BadRequest(
                "the rectangle must be non-empty (x0 < x1, y0 < y1) and lie inside the image"
                    .into(),
            )
        };
        let cut = |f: &Film| -> Result<Option<Arc<Film>>, ApiError> {
            match rect {
                None => Ok(Some(Arc::new(f.clone()))),
                Some(r) => crop(f, r).map(|c| Some(Arc::new(c))).ok_or_else(outside),
            }
        };
        let (w, h, live, has_film) = {
            let s = self.sched();
            let Some(j) = s.jobs.get(id) else {
                return Ok(None);
            };
            if let Some(f) = &j.final_film {
                let f = f.clone();
                drop(s);
                return match rect {
                    None => Ok(Some(f)),
                    Some(_) => cut(&f),
                };
            }
            let run = j.run.as_ref();
            (
                j.settings.width,
                j.settings.height,
                run.is_some(),
                run.is_some_and(|r| r.film.is_some()),
            )
        };
        // Refuse a bad rectangle before reading the stored film.
        if let Some(r) = rect
            && !r.in_frame(w, h)
        {
            return Err(outside());
        }
        let whole = rect.unwrap_or(Rect::new(0, 0, w, h));
        if has_film {
            let copied = if whole.area() <= BAND_PIXELS as usize {
                // One band (a dashboard's tile): not worth a thread hop.
                let mut out = Film::new(whole.width(), whole.height());
                self.copy_live_film(id, whole, &mut out).then_some(out)
            } else {
                let me = self.clone();
                let id2 = id.to_string();
                tokio::task::spawn_blocking(move || {
                    let mut out = Film::new(whole.width(), whole.height());
                    me.copy_live_film(&id2, whole, &mut out).then_some(out)
                })
                .await
                .map_err(|e| ApiError::Unavailable(e.to_string()))?
            };
            return match copied {
                Some(f) => Ok(Some(Arc::new(f))),
                // Ended and written meanwhile: from the store.
                None => Box::pin(self.film_region(id, rect, memory)).await,
            };
        }
        // A live job before its first unit has no film and none stored:
        // empty, and only as big as asked for.
        if live {
            return Ok(Some(Arc::new(Film::new(whole.width(), whole.height()))));
        }
        // A read of up to gigabytes, and its decoding: off the runtime's
        // threads, and within the image budget.
        self.hold_image_memory(memory, u64::from(w) * u64::from(h))
            .await?;
        let me = self.clone();
        let id2 = id.to_string();
        let film = tokio::task::spawn_blocking(move || {
            match me.store.film(&id2).map_err(|e| e.to_string())? {
                Some(b) => film_from_bytes(&b, w, h).map(Some),
                // Forgotten meanwhile (`Shared::forget_old`): gone.
                None if !me.sched().jobs.contains_key(&id2) => Ok(None),
                // A job that ended before any unit: an empty film.
                None => Ok(Some(Film::new(w, h))),
            }
        })
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))?
        .map_err(ApiError::Unavailable)?;
        let Some(film) = film else {
            return Ok(None);
        };
        match rect {
            None => Ok(Some(Arc::new(film))),
            Some(_) => cut(&film),
        }
    }
}

/// Rebuilds the scheduler from the store after a (re)start. Returns the
/// jobs that end on restoring (complete, or their scene lost), whose end
/// is still to be written.
fn restore(store: &Store, sched: &mut Scheduler) -> Result<Vec<Finished>, StoreError> {
    let (names, in_flight) = restore_workers(store, sched)?;
    let mut finished = Vec::new();
    for (k, id) in store.skipped_keys()? {
        sched.idempotency.insert(k, id);
    }
    for lj in store.load()? {
        let row = lj.row;
        // Its number stays taken, skipped or not: the next submission would
        // meet it in the store's unique index.
        sched.next_seq = sched.next_seq.max(row.seq.saturating_add(1));
        let Ok(settings) = serde_json::from_str::<RenderSettings>(&row.settings_json) else {
            tracing::error!(job = %row.id, "stored settings unreadable; job skipped");
            // Its key stays taken too, and says why (the store's unique
            // index refused every retry with it as a 503).
            if let Some(k) = row.idempotency_key {
                sched.idempotency.insert(k, row.id);
            }
            continue;
        };
        let state = JobState::from_name(&row.state).unwrap_or(JobState::Failed);
        let scene_json = lj.scene_json.unwrap_or_default();
        let new = NewJob {
            id: row.id.clone(),
            seq: row.seq,
            name: row.name,
            priority: row.priority,
            scene_hash: row.scene_hash,
            scene_json,
            settings,
            created_ms: row.created_ms,
            idempotency_key: row.idempotency_key,
            request_hash: row.request_hash,
        };
        let mut job = if state.is_terminal() {
            JobEntry::without_units(new)
        } else {
            JobEntry::new(new)
        };
        job.started_ms = row.started_ms;
        if state.is_terminal() {
            let end = StoredEnd {
                state,
                finished_ms: row.finished_ms,
                error: row.error,
                summary: row.end_summary_json,
                film_bytes: lj.film_bytes,
            };
            restore_ended(&mut job, end);
            sched.add_job(job);
            continue;
        }
        finished.extend(restore_open(store, sched, job, &names, in_flight)?);
    }
    Ok(finished)
}

/// Restores the registered workers: those that left stay retired, the
/// others are remembered until they call in. Returns every worker's name
/// by id, and how many units the workers of before could hold (twice
/// their slots): as many of each job's lowest open units wait for their
/// heartbeats.
fn restore_workers(
    store: &Store,
    sched: &mut Scheduler,
) -> Result<(HashMap<String, String>, usize), StoreError> {
    let mut names = HashMap::new();
    let mut in_flight = 0usize;
    for w in store.load_workers()? {
        names.insert(w.id.clone(), w.name.clone());
        if w.left {
            // Gave back what it held before it left.
            sched.retire_worker(w.id);
        } else {
            in_flight = in_flight.saturating_add(2 * w.slots as usize);
            sched.remember_worker(w.id, w.name, w.slots);
        }
    }
    Ok((names, in_flight))
}

/// What an ended job's row keeps of its end.
struct StoredEnd {
    state: JobState,
    finished_ms: Option<u64>,
    error: Option<String>,
    /// [`EndSummary`] as JSON.
    summary: Option<String>,
    /// Bytes of its stored film.
    film_bytes: u64,
}

/// Makes `job` the ended job it was: no units, its end and film stored,
/// and its counts those of its end summary.
fn restore_ended(job: &mut JobEntry, end: StoredEnd) {
    job.state = end.state;
    job.finished_ms = end.finished_ms;
    job.error = end.error;
    job.end_stored = true;
    job.stored_film_bytes = end.film_bytes;
    job.run = None;
    if let Some(text) = end.summary.as_deref() {
        match serde_json::from_str::<EndSummary>(text) {
            Ok(summary) => job.restore_end_summary(summary),
            // The job stays, its counts zero: its state and film
            // are what matter.
            Err(e) => {
                tracing::error!(job = %job.id, error = %e, "stored end summary unreadable; the job's counts read as zero");
            }
        }
    }
}

/// Queues again `job`, which had not ended: its partial film and unit rows
/// are merged back, and it ends at once if they complete it (or if its
/// scene is lost). `names` and `in_flight` are [`restore_workers`]'.
fn restore_open(
    store: &Store,
    sched: &mut Scheduler,
    mut job: JobEntry,
    names: &HashMap<String, String>,
    in_flight: usize,
) -> Result<Option<Finished>, StoreError> {
    let id = job.id.clone();
    // A job that had started is running still: the workers of before may
    // be rendering its units (their heartbeats resume them), and its clock
    // (`started_ms`, `render_seconds`) runs on. Put back to queued until a
    // unit merged, it read as queued with its clock running.
    job.state = match job.started_ms {
        Some(_) => JobState::Running,
        None => JobState::Queued,
    };
    if job.run.as_ref().is_some_and(|r| r.scene_json.is_empty()) {
        tracing::error!(job = %id, "stored scene missing; job failed");
        sched.add_job(job);
        return Ok(sched.finish(&id, JobState::Failed, Some("scene lost".into())));
    }
    if let Some(p) = store.partial(&id)? {
        let units = job.units_total as usize;
        match fold::Partial::decode(&p, &job.settings, units) {
            Ok(p) => job.restore_partial(p, names),
            Err(e) => {
                tracing::error!(job = %id, error = %e, "stored partial film unreadable; its units will be rendered again");
            }
        }
    }
    let mut unfolded = 0u64;
    let restored = store.for_each_unit(&id, |unit, data, worker| {
        unfolded += data.len() as u64;
        match job.restore_unit(unit, data) {
            Ok(true) => {}
            Ok(false) => return,
            Err(e) => {
                tracing::error!(job = %id, unit, error = %e, "stored unit unreadable; re-rendering it");
                return;
            }
        }
        if let Some(w) = worker {
            job.credit(w, names.get(w));
        }
    })?;
    job.note_stored(unfolded);
    job.hold_back(in_flight);
    let complete = job.units_done >= job.units_total;
    tracing::info!(job = %id, restored, "job resumed");
    sched.add_job(job);
    Ok(if complete {
        sched.finish(&id, JobState::Completed, None)
    } else {
        None
    })
}

fn tokens_ok(cfg: &CoordinatorConfig, addr: SocketAddr) -> Result<(), ServeError> {
    for (token, flag) in [
        (&cfg.client_token, "--token (PORTALFARM_TOKEN)"),
        (
            &cfg.worker_token,
            "--worker-token (PORTALFARM_WORKER_TOKEN)",
        ),
    ] {
        if let Some(why) = token.as_deref().and_then(protocol::token_problem) {
            return Err(ServeError::Config(format!("{flag}: {why}")));
        }
        // The examples' values (docker/.env.example, the Kubernetes
        // Secret's) pass every other check, and a copy used unedited put
        // a farm on 0.0.0.0 behind tokens anyone can read.
        if token
            .as_deref()
            .is_some_and(|t| t.to_ascii_lowercase().starts_with("replace-me"))
        {
            return Err(ServeError::Config(format!(
                "{flag}: this is the example's placeholder; set a secret of your own \
                 (say `openssl rand -hex 32`)"
            )));
        }
    }
    if cfg.client_token.is_some() && cfg.client_token == cfg.worker_token {
        return Err(ServeError::Config(
            "the client token and the worker token must differ".into(),
        ));
    }
    // One token alone would leave the other API open to every local user
    // (a loopback coordinator is shared by all of a machine's users): the
    // worker API serves every submitted scene and takes results.
    match (&cfg.client_token, &cfg.worker_token) {
        (Some(_), None) => Err(ServeError::Config(
            "--token (or PORTALFARM_TOKEN) without --worker-token (PORTALFARM_WORKER_TOKEN) would leave the worker API (scenes, results) open: give both"
                .into(),
        )),
        (None, Some(_)) => Err(ServeError::Config(
            "--worker-token (or PORTALFARM_WORKER_TOKEN) without --token (PORTALFARM_TOKEN) would leave the client API (jobs, images) open: give both"
                .into(),
        )),
        (None, None) if !addr.ip().is_loopback() => Err(ServeError::Config(format!(
            "refusing to listen on non-loopback address {addr} without both --token and --worker-token"
        ))),
        _ => Ok(()),
    }
}

/// Serves the coordinator on `listener` until `shutdown` resolves, then
/// finishes in-flight requests, ends long polls and event streams, and
/// flushes the store.
pub async fn run(
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    cfg: CoordinatorConfig,
) -> Result<(), ServeError> {
    run_notify(listener, shutdown, cfg, || {}).await
}

/// [`run`], calling `ready` once the coordinator serves: after the checks
/// of its configuration, the store's opening and the jobs' restoring, any
/// of which may refuse to start (so a "listening" banner printed by
/// `ready` is never followed by a refusal).
pub async fn run_notify(
    listener: tokio::net::TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    cfg: CoordinatorConfig,
    ready: impl FnOnce(),
) -> Result<(), ServeError> {
    let addr = listener.local_addr()?;
    tokens_ok(&cfg, addr)?;
    let tls = match &cfg.tls {
        Some(f) => Some(
            crate::farm::tls::acceptor(&f.cert, &f.key)
                .map_err(|e| ServeError::Config(e.to_string()))?,
        ),
        None => None,
    };
    let (shared, stop_tx, finished) = open_state(cfg).await?;
    // Jobs found ended while restoring. A failed write (a full disk, often
    // why the end was not written before) is logged and retried by the
    // reaper; it does not keep the coordinator from serving.
    for f in finished {
        let _ = shared.persist_finished(f).await;
    }
    shared.sched().serving_started(std::time::Instant::now());
    let reaper = tokio::spawn(reap_loop(shared.clone()));
    let app = api::router(shared.clone());
    tracing::info!(%addr, tls = tls.is_some(), durability = ?shared.cfg.durability, "coordinator listening");
    ready();
    let stop = tokio::spawn(async move {
        shutdown.await;
        tracing::info!("coordinator shutting down");
        let _ = stop_tx.send(true);
    });
    serve(listener, app, &shared, tls).await;
    stop.abort();
    reaper.abort();
    shared.drain_persists(Duration::from_secs(30)).await;
    let s2 = shared.clone();
    let _ = tokio::task::spawn_blocking(move || s2.store.close()).await;
    Ok(())
}

/// The coordinator's state: its store opened and its jobs restored. Also
/// the sender of its shutdown flag, and the jobs found ended on restoring,
/// whose end is still to be written.
async fn open_state(
    cfg: CoordinatorConfig,
) -> Result<(AppState, watch::Sender<bool>, Vec<Finished>), ServeError> {
    let dir = cfg.data_dir.clone();
    let durability = cfg.durability;
    let store = tokio::task::spawn_blocking(move || {
        Store::open(
            &dir,
            crate::render::version::renderer_id(),
            &Layout::fingerprint(),
            durability,
        )
    })
    .await
    .map_err(|e| ServeError::Config(e.to_string()))??;
    let mut sched = Scheduler::new(cfg.sched, store.lease_key());
    let finished = restore(&store, &mut sched)?;
    let (stop_tx, stop_rx) = watch::channel(false);
    let metrics = sched.metrics.clone();
    let image_pixels = Arc::new(tokio::sync::Semaphore::new(image_budget(&cfg)));
    let scene_bytes = Arc::new(tokio::sync::Semaphore::new(scene_budget(&cfg) as usize));
    let shared = Arc::new(Shared {
        metrics,
        cfg,
        sched: Mutex::new(sched),
        unpersisted: Mutex::new(HashMap::new()),
        submitting: Arc::default(),
        making_film: tokio::sync::Mutex::new(()),
        image_pixels,
        result_pixels: Arc::new(tokio::sync::Semaphore::new(RESULT_PIXELS as usize)),
        result_body_kib: Arc::new(tokio::sync::Semaphore::new(RESULT_BODY_KIB as usize)),
        scene_bytes,
        folding: std::sync::atomic::AtomicBool::new(false),
        retrying: std::sync::atomic::AtomicBool::new(false),
        unforgotten: Mutex::new(Vec::new()),
        forgetting: std::sync::atomic::AtomicBool::new(false),
        persisting: std::sync::atomic::AtomicUsize::new(0),
        persisted: tokio::sync::Notify::new(),
        store,
        shutdown: stop_rx,
    });
    Ok((shared, stop_tx, finished))
}

/// Accepts HTTP/1.1 connections until the shutdown flag is set, then lets
/// every open connection finish its request in flight (long polls and
/// event streams end on the same flag) and returns once all have closed.
/// hyper directly rather than `axum::serve`, for the header timeout. With
/// `tls`, each connection's handshake runs in its own task (bounded by the
/// header timeout), so a slow one holds up no other.
async fn serve(
    listener: tokio::net::TcpListener,
    app: axum::Router,
    shared: &AppState,
    tls: Option<tokio_rustls::TlsAcceptor>,
) {
    use hyper_util::rt::TokioTimer;

    let mut http = hyper::server::conn::http1::Builder::new();
    // The header timer also runs while a kept-alive connection waits for
    // its next request, so it doubles as the idle timeout.
    http.timer(TokioTimer::new())
        .header_read_timeout(shared.cfg.header_timeout);
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut stopping = shared.shutdown.clone();
    let mut conns = tokio::task::JoinSet::new();
    let send = shared.cfg.body_timeout;
    loop {
        while conns.try_join_next().is_some() {}
        let accepted = tokio::select! {
            r = listener.accept() => r,
            _ = stopping.wait_for(|v| *v) => break,
        };
        let (tcp, peer) = match accepted {
            Ok(c) => c,
            Err(e) => {
                // Out of file descriptors and the like: wait instead of
                // spinning; the listener itself stays good.
                tracing::warn!(error = %e, "accept failed");
                tokio::time::sleep(Duration::from_millis(50)).await;
                continue;
            }
        };
        let _ = tcp.set_nodelay(true);
        let (http, app, watcher) = (http.clone(), app.clone(), graceful.watcher());
        let Some(tls) = tls.clone() else {
            conns.spawn(serve_connection(http, tcp, app, watcher, peer, send));
            continue;
        };
        let handshake = shared.cfg.header_timeout;
        conns.spawn(async move {
            match tokio::time::timeout(handshake, tls.accept(tcp)).await {
                Ok(Ok(stream)) => serve_connection(http, stream, app, watcher, peer, send).await,
                Ok(Err(e)) => tracing::debug!(%peer, error = %e, "TLS handshake failed"),
                Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
            }
        });
    }
    drop(listener);
    // A peer still sending a request gets as long as it would for its
    // headers; one stalled mid-body must not hold the shutdown for the whole
    // body timeout. Dropped connections cancel their handlers; the store
    // still flushes what was written.
    let grace = shared.cfg.header_timeout;
    if tokio::time::timeout(grace, graceful.shutdown())
        .await
        .is_err()
    {
        tracing::warn!(
            ?grace,
            "connections still open after the grace period; closing them"
        );
    }
    conns.shutdown().await;
}

/// Serves one connection (plain or TLS) until it closes, or until the peer
/// leaves its output unread past the `send` deadline ([`send_deadline`]).
async fn serve_connection<IO>(
    http: hyper::server::conn::http1::Builder,
    io: IO,
    app: axum::Router,
    watcher: hyper_util::server::graceful::Watcher,
    peer: SocketAddr,
    send: Duration,
) where
    IO: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static,
{
    use hyper_util::rt::TokioIo;
    use hyper_util::service::TowerToHyperService;
    let io = TokioIo::new(send_deadline::SendDeadline::new(io, send));
    let conn = http.serve_connection(io, TowerToHyperService::new(app));
    // Timeouts and resets are the peer's doing; nothing to answer.
    if let Err(e) = watcher.watch(conn).await {
        tracing::debug!(%peer, error = %e, "connection ended with an error");
    }
}

async fn reap_loop(shared: AppState) {
    let lease = shared.cfg.sched.lease;
    let tick = (lease / 4).clamp(Duration::from_millis(20), Duration::from_secs(1));
    let mut iv = tokio::time::interval(tick);
    iv.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last = Instant::now();
    // At the first tick: jobs restored past their keeping go at once. Then
    // four times a keeping (a short one is for tests), every tick at most.
    let mut next_forget = last;
    let forget_every = shared
        .cfg
        .keep_finished
        .map_or(FORGET_EVERY, |k| (k / 4).clamp(tick, FORGET_EVERY));
    loop {
        iv.tick().await;
        let now = Instant::now();
        // A tick a quarter lease late: the whole process stood still, so
        // the workers' heartbeats went unheard meanwhile.
        let stalled = now.saturating_duration_since(last) > tick + lease / 4;
        last = now;
        let finished = {
            let mut sched = shared.sched();
            if stalled {
                tracing::warn!(
                    "the coordinator stood still for longer than a quarter lease: every lease renewed, nobody blamed"
                );
                sched.renew_all_leases(now);
            }
            sched.reap(now)
        };
        // Writes are not awaited here: each copies and encodes a film and
        // waits for the one store writer, and no lease may expire meanwhile
        // (the wait also read as the whole process standing still, which
        // renewed every lease, the dead workers' too). A failed write is
        // logged and kept for the retry.
        for f in finished {
            drop(shared.spawn_persist(f));
        }
        // One round of each at a time: a slow store must not pile them up.
        spawn_round(
            &shared,
            |s| &s.retrying,
            |s| async move {
                s.retry_unpersisted().await;
            },
        );
        if shared.cfg.keep_finished.is_some() && now >= next_forget {
            next_forget = now + forget_every;
            spawn_round(
                &shared,
                |s| &s.forgetting,
                |s| async move {
                    s.forget_old().await;
                },
            );
        }
    }
}

/// Runs `round` in a task of its own unless the previous round flagged by
/// `busy` is still running; the flag goes down however the round ends.
fn spawn_round<F, Fut>(
    shared: &AppState,
    busy: fn(&Shared) -> &std::sync::atomic::AtomicBool,
    round: F,
) where
    F: FnOnce(AppState) -> Fut,
    Fut: Future<Output = ()> + Send + 'static,
{
    use std::sync::atomic::Ordering::SeqCst;
    if busy(shared).swap(true, SeqCst) {
        return;
    }
    struct Lower(AppState, fn(&Shared) -> &std::sync::atomic::AtomicBool);
    impl Drop for Lower {
        fn drop(&mut self) {
            (self.1)(&self.0).store(false, SeqCst);
        }
    }
    let lower = Lower(shared.clone(), busy);
    let fut = round(shared.clone());
    tokio::spawn(async move {
        let _lower = lower;
        fut.await;
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A job end written ends the back-off of the ends whose writes failed
    /// before: the store takes writes again, and each of them holds its film
    /// in the film budget until written.
    #[tokio::test]
    async fn a_write_that_lands_ends_the_others_back_off() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (shared, _stop, _) = open_state(CoordinatorConfig::new(dir.path()))
            .await
            .expect("state");
        let end = |id: &str| Finished {
            id: id.into(),
            state: JobState::Canceled,
            finished_ms: 1,
            error: None,
            end_summary: EndSummary::default(),
            film: None,
        };
        let later = Instant::now() + Duration::from_secs(60);
        shared
            .unpersisted
            .lock()
            .expect("lock")
            .insert("a".into(), (end("a"), later, Duration::from_secs(60)));
        shared
            .store
            .write(vec![Op::Job(Box::new(crate::farm::store::tests::job_row(
                "b",
            )))])
            .await
            .expect("job row");
        shared
            .spawn_persist(end("b"))
            .await
            .expect("task")
            .expect("b written");
        let due = shared.unpersisted.lock().expect("lock")["a"].1;
        assert!(due <= Instant::now(), "a's retry is due at once");
    }

    /// A job end's encoding waits for image memory, as an image request
    /// does, and is written once the memory is free.
    #[tokio::test]
    async fn a_job_end_encodes_within_the_image_budget() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (shared, _stop, _) = open_state(CoordinatorConfig::new(dir.path()))
            .await
            .expect("state");
        let row = crate::farm::store::tests::job_row("j");
        shared
            .store
            .write(vec![Op::Job(Box::new(row))])
            .await
            .expect("job row");
        let budget = image_budget(&shared.cfg) as u32;
        let all = shared
            .image_pixels
            .acquire_many(budget)
            .await
            .expect("the whole budget");
        let write = shared.spawn_persist(Finished {
            id: "j".into(),
            state: JobState::Completed,
            finished_ms: 1,
            error: None,
            end_summary: EndSummary::default(),
            film: Some(Arc::new(Film::new(8, 8))),
        });
        // Unwritten while the budget is held (were it not waiting, 200 ms
        // is ample for an 8x8 film; a slow machine can only hide that).
        tokio::time::sleep(Duration::from_millis(200)).await;
        assert_eq!(shared.store.film("j").expect("read"), None);
        drop(all);
        write.await.expect("task").expect("written");
        assert!(shared.store.film("j").expect("read").is_some());
    }

    /// A rectangle of a job whose film is only in the store waits for the
    /// whole frame's image memory, however little its caller held: the
    /// stored film is decoded whole to be cut. (The share was sized before
    /// the wait, so a request that saw the film in memory, and waited while
    /// the job's end was written, decoded the whole frame under its
    /// rectangle's share, or under none.)
    #[tokio::test]
    async fn a_stored_films_rectangle_waits_for_the_whole_frames_memory() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut cfg = CoordinatorConfig::new(dir.path());
        cfg.limits.max_pixels = 256 * 256;
        {
            let store = Store::open(dir.path(), "test", "l1", cfg.durability).expect("store");
            let mut settings = crate::render::SettingsOverrides::default()
                .resolve(&Default::default(), &Default::default())
                .expect("settings");
            (settings.width, settings.height) = (256, 256);
            let mut row = crate::farm::store::tests::job_row("j");
            row.settings_json = serde_json::to_string(&settings).expect("settings json");
            store
                .write(vec![Op::Job(Box::new(row))])
                .await
                .expect("job row");
            let mut film = Film::new(256, 256);
            film.pixels[257].add_sample([1.0, 2.0, 3.0]);
            store
                .write(vec![crate::farm::store::tests::completed(
                    "j",
                    Some(crate::render::output::film_to_bytes(&film)),
                )])
                .await
                .expect("end");
        }
        let (shared, _stop, _) = open_state(cfg).await.expect("state");
        let budget = image_budget(&shared.cfg) as u32;
        let most = shared
            .image_pixels
            .acquire_many(budget - 200 * 100)
            .await
            .expect("all but a rectangle's share");
        let me = shared.clone();
        let read = tokio::spawn(async move {
            // A rectangle's share, as a caller that found the film in
            // memory took.
            let mut memory = ImageMemory::default();
            let rect = Rect::new(0, 0, 200, 100);
            me.hold_image_memory(&mut memory, rect.area() as u64)
                .await
                .expect("a rectangle's share");
            let film = me.film_region("j", Some(rect), &mut memory).await;
            // Cut, it holds the rectangle's share again.
            me.shrink_image_memory(&mut memory, rect.area() as u64);
            (film, memory)
        });
        // Unread while the frame's memory is held (the read and decoding
        // of a 256x256 film take milliseconds; a slow machine can only
        // hide that).
        tokio::time::sleep(Duration::from_millis(300)).await;
        assert!(
            !read.is_finished(),
            "decoded the whole frame without its memory"
        );
        drop(most);
        let (film, memory) = read.await.expect("task");
        let film = film.expect("read").expect("the job's film");
        assert_eq!(
            shared.image_pixels.available_permits(),
            budget as usize - 200 * 100
        );
        drop(memory);
        assert_eq!(shared.image_pixels.available_permits(), budget as usize);
        assert_eq!((film.width, film.height), (200, 100));
        assert_eq!(film.pixels[201].count, 1);
    }

    /// Ended jobs' summaries load as stored: a row of the first shape (no
    /// clipped or unit counts) with zeros for the rest, one of the shape
    /// written before `EndSummary` in full, and a row whose summary is not
    /// one (a key renamed, or not JSON) with its counts zero, not a panic
    /// nor half its fields.
    #[tokio::test]
    async fn ended_jobs_restore_their_stored_summary() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cfg = CoordinatorConfig::new(dir.path());
        let store = Store::open(dir.path(), "test", "l1", cfg.durability).expect("store");
        let settings = crate::render::SettingsOverrides::default()
            .resolve(&Default::default(), &Default::default())
            .expect("settings");
        let rows = [
            ("first", r#"{"count":3,"first":[{"x":1,"y":2,"sample":4}]}"#),
            (
                "full",
                r#"{"clipped":5,"count":3,"first":[],"samples_done":70,"units_done":7,"workers":[{"name":"a","units":7,"worker_id":"w1"}]}"#,
            ),
            ("renamed", r#"{"counts":3,"first":[],"units_done":7}"#),
            ("garbage", "not json"),
        ];
        for (seq, (id, summary)) in rows.into_iter().enumerate() {
            let mut row = crate::farm::store::tests::job_row(id);
            row.seq = seq as u64 + 1;
            row.settings_json = serde_json::to_string(&settings).expect("settings json");
            row.state = "completed".into();
            row.finished_ms = Some(1);
            row.end_summary_json = Some(summary.into());
            store
                .write(vec![Op::Job(Box::new(row))])
                .await
                .expect("job row");
        }
        let mut sched = Scheduler::new(cfg.sched, store.lease_key());
        restore(&store, &mut sched).expect("restore");
        let first = &sched.jobs["first"];
        assert_eq!(first.non_finite.count, 3);
        assert_eq!(
            first.non_finite.first,
            [crate::render::film::NonFinite {
                x: 1,
                y: 2,
                sample: 4
            }]
        );
        assert_eq!(
            (first.clipped, first.units_done, first.samples_done),
            (0, 0, 0)
        );
        assert!(first.rendered_by.is_empty());
        let full = &sched.jobs["full"];
        assert_eq!(full.end_summary().count, 3);
        assert_eq!(
            (full.clipped, full.units_done, full.samples_done),
            (5, 7, 70)
        );
        assert_eq!(full.rendered_by["w1"], ("a".to_string(), 7));
        // What is written now reads back the same.
        let text = serde_json::to_string(&full.end_summary()).expect("json");
        let back: EndSummary = serde_json::from_str(&text).expect("read back");
        assert_eq!(back, full.end_summary());
        for id in ["renamed", "garbage"] {
            let j = &sched.jobs[id];
            assert_eq!(j.state, JobState::Completed, "{id}");
            assert_eq!(j.end_summary(), EndSummary::default(), "{id}");
        }
    }
}
