//! The worker protocol: register, lease (one or a batch), fetch a scene,
//! heartbeat, send results (one or a batch), report a failure, release,
//! leave (a worker that stops).

use std::collections::HashSet;
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{RawQuery, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use tracing::Instrument;

use super::ApiResult;
use super::request::{
    Budget, PathId, json_body, json_sized, query_pairs, read_body_in_budget, require_media, shown,
    unknown_query,
};
use crate::farm::coordinator::error::ApiError;
use crate::farm::coordinator::scheduler::{
    Finished, MergeOutcome, ResultTarget, Scheduler, now_ms,
};
use crate::farm::coordinator::{AppState, RESULT_PIXELS, Shared, fold};
use crate::farm::protocol::{
    BatchItemReply, BatchItemStatus, FailureReport, Lease, LeaseBatch, LeaseBatchRequest,
    LeaseRequest, MAX_BATCH, MAX_BATCH_BYTES, RESULT_BATCH_MEDIA_TYPE, RegisterWorker, Registered,
    ResultBatchReply, ResultReply, ResultStatus, decode_result_batch,
};
use crate::farm::store::Op;
use crate::render::film::NON_FINITE_LISTED;
use crate::render::{Film, Rect, TileBuffer};

/// Room for one lease's JSON (about 450 bytes with a 64-character scene
/// hash; a guess only sizes the first allocation).
pub(super) const LEASE_JSON_BYTES: usize = 512;

/// Register a worker; the answer fixes the lease timings it must follow.
#[utoipa::path(post, path = "/v1/worker/register", tag = "worker",
    request_body = RegisterWorker,
    responses((status = 200, body = Registered),
              (status = 400, description = "Malformed body, a bad name, or slots outside 1..=4096",
               body = crate::farm::protocol::ErrorBody),
              (status = 409, description = "The worker's renderer differs from the coordinator's",
               body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn register(
    State(s): State<AppState>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<axum::Json<Registered>> {
    let req: RegisterWorker = json_body(&headers, body).await?;
    if let Some(why) = crate::farm::protocol::label_problem(&req.name, 200) {
        return Err(ApiError::BadRequest(why));
    }
    let max = crate::farm::protocol::MAX_SLOTS;
    if !(1..=max).contains(&req.slots) {
        return Err(ApiError::BadRequest(format!(
            "slots must be in 1..={max}, not {}",
            req.slots
        )));
    }
    let name = req.name;
    let ours = crate::render::version::renderer_id();
    if req.renderer != ours {
        let raw: String = req.renderer.chars().take(200).collect();
        let theirs = shown(&raw);
        // Workers from before renderer ids ask again every 2 s forever: one
        // line a minute, with how many were refused since the last.
        static REFUSED: std::sync::Mutex<(Option<Instant>, u64)> = std::sync::Mutex::new((None, 0));
        let mut r = REFUSED.lock().unwrap_or_else(|p| p.into_inner());
        r.1 += 1;
        if r.0.is_none_or(|t| t.elapsed() >= Duration::from_secs(60)) {
            tracing::warn!(?name, worker_renderer = ?raw, renderer = %ours,
                refused_since_last_line = r.1, "worker refused: another renderer");
            *r = (Some(Instant::now()), 0);
        }
        drop(r);
        return Err(ApiError::Conflict(format!(
            "this coordinator's renderer is `{ours}`, the worker's is `{theirs}`: \
             samples of different renderers do not add up to one image; \
             run the same portalfarm build on every process of a farm"
        )));
    }
    let slots = req.slots;
    let id = s.sched().register(name.clone(), slots);
    tracing::info!(worker = %id, ?name, slots, "worker registered");
    // Only its name and slots after a restart depend on this row, so a
    // failed write is logged, not refused: the worker can work without it.
    let row = Op::Worker {
        id: id.clone(),
        name,
        slots,
        registered_ms: now_ms(),
    };
    if let Err(e) = s.store.write(vec![row]).await {
        tracing::warn!(worker = %id, error = %e, "worker registration not stored");
    }
    let lease_ms = s.cfg.sched.lease.as_millis() as u64;
    Ok(axum::Json(Registered {
        worker_id: id,
        lease_ms,
        heartbeat_ms: (lease_ms / 3).max(1),
        poll_wait_ms: s.cfg.poll_wait.as_millis() as u64,
        takes_wait_ms: true,
        takes_stopping: true,
    }))
}

/// Lease one work unit. Long-polls up to the server's wait; 204 if no work
/// came up in that time.
#[utoipa::path(post, path = "/v1/worker/lease", tag = "worker",
    request_body = LeaseRequest,
    responses((status = 200, description = "A unit to render", body = Lease),
              (status = 204, description = "No work right now; ask again"),
              (status = 400, body = crate::farm::protocol::ErrorBody),
              (status = 404, description = "Unknown worker id (`unknown_worker`): register again",
               body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn lease(
    State(s): State<AppState>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let req: LeaseRequest = json_body(&headers, body).await?;
    check_worker_id(&req.worker_id)?;
    match lease_units(&s, &req.worker_id, 1, Some(s.cfg.poll_wait))
        .await?
        .pop()
    {
        Some(l) => Ok(axum::Json(l).into_response()),
        None => Ok(StatusCode::NO_CONTENT.into_response()),
    }
}

pub(super) fn check_worker_id(id: &str) -> ApiResult<()> {
    if id.is_empty() || id.len() > 100 {
        return Err(ApiError::BadRequest(
            "worker_id must be 1..=100 bytes".into(),
        ));
    }
    Ok(())
}

/// The optional `worker_id` of a worker's call on one lease, its only
/// query parameter.
pub(super) fn sender_query(q: &Option<String>) -> ApiResult<Option<String>> {
    let mut sender = None;
    for (k, v) in query_pairs(q)? {
        match k.as_str() {
            "worker_id" => {
                check_worker_id(&v)?;
                sender = Some(v);
            }
            _ => return Err(unknown_query(&k)),
        }
    }
    Ok(sender)
}

pub(super) fn check_batch_size(n: u32, what: &str) -> ApiResult<()> {
    if n > MAX_BATCH {
        return Err(ApiError::BadRequest(format!(
            "{what} must be at most {MAX_BATCH}, not {n}"
        )));
    }
    Ok(())
}

/// Makes `job_id`'s film, if it has none yet, outside the scheduler lock:
/// 64 bytes a pixel is seconds of work for the largest frames, which
/// would hold up every lease, heartbeat and result behind the lock.
/// One film is made at a time: a result that finds one in the making waits
/// for it instead of making its own. The making runs in a task of its own,
/// so a request that goes away (a worker's timeout) does not let the next
/// one start a second film while the first is still being made.
pub(super) async fn ensure_film(s: &AppState, job_id: &str) {
    if s.sched().film_needed(job_id).is_none() {
        return;
    }
    let (s, job_id) = (s.clone(), job_id.to_string());
    let making = tokio::spawn(async move {
        let _making = s.making_film.lock().await;
        let Some((w, h)) = s.sched().film_needed(&job_id) else {
            return;
        };
        if let Ok(film) = tokio::task::spawn_blocking(move || Film::new(w, h)).await {
            crate::farm::metrics::inc(&s.metrics.films_made, 1);
            s.sched().provide_film(&job_id, film);
        }
    });
    let _ = making.await;
}

/// Runs `f` on the scheduler, then persists the start times of the jobs it
/// started, off the request (best effort: a start time lost to a crash costs
/// a timing, and after the restart the job's units in flight are not held
/// back for their workers, so some may be rendered twice). Every call that
/// leases, resumes or merges a unit goes through here, since each can start
/// a queued job.
pub(super) fn sched_starting<T>(s: &AppState, f: impl FnOnce(&mut Scheduler) -> T) -> T {
    let (out, started) = {
        let mut sc = s.sched();
        let out = f(&mut sc);
        (out, sc.take_started())
    };
    if started.is_empty() {
        return out;
    }
    let s2 = s.clone();
    tokio::spawn(async move {
        let ops = started
            .into_iter()
            .map(|(id, started_ms)| Op::Started { id, started_ms })
            .collect();
        let _ = s2.store.write(ops).await;
    });
    out
}

/// A long poll's wait, as counted by [`Scheduler::park`]; uncounted when
/// dropped, also with a request that goes away mid-wait.
struct Parked<'a> {
    s: &'a AppState,
    n: u64,
}

impl Drop for Parked<'_> {
    fn drop(&mut self) {
        if self.n > 0 {
            self.s.sched().unpark(self.n);
        }
    }
}

/// Leases up to `max` units for `worker_id` ([`Scheduler::lease_for`]).
/// With `wait` (a long poll, for idle render threads), long-polls up to
/// that long for the first unit; empty if none came up. Without, the
/// units are to queue (a results reply's).
/// [`ApiError::UnknownWorker`] for an id this coordinator did not make.
pub(super) async fn lease_units(
    s: &AppState,
    worker_id: &str,
    max: u32,
    wait: Option<Duration>,
) -> ApiResult<Vec<Lease>> {
    if max == 0 {
        return Ok(Vec::new());
    }
    let asked = Instant::now();
    let deadline = tokio::time::Instant::now() + wait.unwrap_or_default();
    let wait = wait.is_some();
    let mut stop = s.shutdown.clone();
    let work = s.sched().work.clone();
    let mut parked = Parked { s, n: 0 };
    loop {
        let notified = work.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        let leases = sched_starting(s, |sc| {
            if !sc.knows_worker(worker_id) {
                return None;
            }
            // Woken: this poll's own share is no longer held for it.
            sc.unpark(std::mem::take(&mut parked.n));
            let leases = sc.lease_for(worker_id, max, wait, Instant::now());
            // A stopping worker's poll is answered at once: it waits for
            // nothing more.
            let stopping = sc.is_stopping(worker_id);
            if leases.is_empty() && wait && !stopping {
                parked.n = sc.park(worker_id, max);
            }
            Some((leases, stopping))
        })
        .ok_or_else(|| {
            ApiError::UnknownWorker(format!(
                "worker `{}` is not registered with this coordinator \
                 (another farm, or a data folder of another renderer): register again",
                shown(worker_id)
            ))
        })?;
        let (leases, stopping) = leases;
        if !leases.is_empty() || !wait || stopping {
            let waited = asked.elapsed();
            for l in &leases {
                // Lease requests only: a results reply's units never wait,
                // and their microseconds outnumbered the long polls' times.
                if wait {
                    s.metrics.lease_latency.observe(waited);
                }
                tracing::debug!(job = %l.job_id, unit = l.unit, worker = %worker_id, "unit leased");
            }
            return Ok(leases);
        }
        tokio::select! {
            _ = &mut notified => continue,
            _ = tokio::time::sleep_until(deadline) => break,
            _ = stop.wait_for(|v| *v) => break,
        }
    }
    Ok(Vec::new())
}

/// Lease up to `max` work units in one request, each with its own lease
/// (fencing token and deadline). Long-polls for the first up to the
/// server's wait, or the request's `wait_ms` if shorter; 204 if no work
/// came up in that time.
#[utoipa::path(post, path = "/v1/worker/leases", tag = "worker",
    request_body = LeaseBatchRequest,
    responses((status = 200, description = "1..=max units to render", body = LeaseBatch),
              (status = 204, description = "No work right now; ask again"),
              (status = 400, description = "Malformed body, or max outside 1..=256", body = crate::farm::protocol::ErrorBody),
              (status = 404, description = "Unknown worker id (`unknown_worker`): register again",
               body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn lease_batch(
    State(s): State<AppState>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let req: LeaseBatchRequest = json_body(&headers, body).await?;
    check_worker_id(&req.worker_id)?;
    if req.max == 0 {
        return Err(ApiError::BadRequest("max must be at least 1".into()));
    }
    check_batch_size(req.max, "max")?;
    let wait = match req.wait_ms {
        Some(ms) => s.cfg.poll_wait.min(Duration::from_millis(ms)),
        None => s.cfg.poll_wait,
    };
    let leases = lease_units(&s, &req.worker_id, req.max, Some(wait)).await?;
    if leases.is_empty() {
        return Ok(StatusCode::NO_CONTENT.into_response());
    }
    let hint = 16 + leases.len() * LEASE_JSON_BYTES;
    Ok(json_sized(&LeaseBatch { leases }, hint))
}

/// A scene's canonical JSON description, by content hash.
#[utoipa::path(get, path = "/v1/worker/scenes/{hash}", tag = "worker",
    params(("hash" = String, Path, description = "blake3 hex of the scene's canonical JSON")),
    responses((status = 400, response = super::request::BadQueryOrId),
              (status = 200, description = "The scene description (JSON); its blake3 is the hash", content_type = "application/json", body = Object),
              (status = 404, body = crate::farm::protocol::ErrorBody),
              (status = 503, description = "Its store could not give the scene; retry", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn get_scene(State(s): State<AppState>, PathId(hash): PathId) -> ApiResult<Response> {
    // Every answer shares the one copy the jobs hold: N workers fetching
    // a 16 MiB scene at once held N copies, one per answer.
    let live = s.sched().live_scene(&hash);
    let bytes = match live {
        Some(b) => bytes::Bytes::from_owner(SceneText(b)),
        // An ended job's (a late worker's fetch): off the runtime's threads.
        None => {
            let s2 = s.clone();
            let h = hash.clone();
            tokio::task::spawn_blocking(move || s2.store.scene(&h))
                .await
                .map_err(|e| ApiError::Unavailable(e.to_string()))?
                .map_err(|e| ApiError::Unavailable(e.to_string()))?
                .ok_or_else(|| ApiError::NotFound(format!("no scene {}", shown(&hash))))?
                .into()
        }
    };
    Ok(([(header::CONTENT_TYPE, "application/json")], bytes).into_response())
}

/// A scene's text as the jobs share it, for a response body.
struct SceneText(std::sync::Arc<Vec<u8>>);

impl AsRef<[u8]> for SceneText {
    fn as_ref(&self) -> &[u8] {
        &self.0
    }
}

/// Extend a lease. `cancel` says the lease is no longer the worker's alone;
/// its `reason` says whether to drop the unit or keep a finished result.
#[utoipa::path(post, path = "/v1/worker/leases/{id}/heartbeat", tag = "worker",
    params(("id" = String, Path, description = "Lease id"),
           ("worker_id" = Option<String>, Query, description = "The sender: named the renderer of a lease from before a coordinator restart, which this heartbeat takes back")),
    responses((status = 200, body = crate::farm::protocol::HeartbeatReply),
              (status = 400, description = "Unknown or repeated query parameter, or bad worker_id", body = crate::farm::protocol::ErrorBody),
              (status = 404, description = "Not a lease of this farm", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn heartbeat(
    State(s): State<AppState>,
    PathId(id): PathId,
    RawQuery(q): RawQuery,
) -> ApiResult<axum::Json<crate::farm::protocol::HeartbeatReply>> {
    let sender = sender_query(&q)?;
    sched_starting(&s, |sc| {
        sc.heartbeat(&id, sender.as_deref(), Instant::now())
    })
    .map(axum::Json)
    .ok_or_else(|| ApiError::UnknownLease(format!("no lease {}", shown(&id))))
}

/// Submit a unit's result: the binary `TileBuffer` encoding (little-endian:
/// magic `PFT4`, rect, ray count, the length of the non-finite list, the
/// count of all non-finite samples and the count of clipped samples, per
/// pixel the sample count and the fixed-point sums in their shortest form,
/// then the first 16 non-finite samples; `PFT1` to `PFT3` are still read, see
/// `render::film::TileEncoding`).
/// Answered only once the result is durable.
#[utoipa::path(put, path = "/v1/worker/leases/{id}/result", tag = "worker",
    params(("id" = String, Path, description = "Lease id"),
           ("worker_id" = Option<String>, Query, description = "The sender: credited with the unit when its lease is from before a coordinator restart")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "TileBuffer::encode bytes"),
    responses((status = 200, body = ResultReply),
              (status = 400, description = "Unknown or repeated query parameter, or bad worker_id", body = crate::farm::protocol::ErrorBody),
              (status = 404, description = "Not a lease of this farm", body = crate::farm::protocol::ErrorBody),
              (status = 413, description = "Body larger than the unit allows", body = crate::farm::protocol::ErrorBody),
              (status = 415, description = "Not application/octet-stream", body = crate::farm::protocol::ErrorBody),
              (status = 422, description = "Wrong rectangle, size or sample counts", body = crate::farm::protocol::ErrorBody),
              (status = 503, description = "Not durable yet; or `busy`: a body without Content-Length grew past 1 MiB while other uploads held the memory it needed; retry", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn submit_result(
    State(s): State<AppState>,
    PathId(id): PathId,
    RawQuery(q): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<axum::Json<ResultReply>> {
    let sender = sender_query(&q)?;
    // Before the lease: a body of another type is a malformed request
    // whatever its lease (as the document says, and as the batch route
    // answers).
    require_media(&headers, crate::farm::protocol::RESULT_MEDIA_TYPE)?;
    let (target, sender) = {
        let sc = s.sched();
        let sender = sender.filter(|w| sc.knows_worker(w));
        (sc.result_target(&id), sender)
    };
    let span = match &target {
        ResultTarget::Unknown => {
            return Err(ApiError::UnknownLease(format!("no lease {}", shown(&id))));
        }
        ResultTarget::Duplicate => return result_reply(ResultStatus::Duplicate),
        ResultTarget::Discarded => return result_reply(ResultStatus::Discarded),
        ResultTarget::Open { job_id, unit, .. } => {
            tracing::info_span!("unit", job = %job_id, unit = *unit, lease = %id)
        }
    };
    accept_result(s, id, body, target, sender)
        .instrument(span)
        .await
}

/// The single route's answer for a result that changed nothing, or was
/// merged.
fn result_reply(status: ResultStatus) -> ApiResult<axum::Json<ResultReply>> {
    Ok(axum::Json(ResultReply { status }))
}

/// Reads, judges, stores and merges the result for lease `id`, whose
/// target is open; `sender` is the known sender of the request.
async fn accept_result(
    s: AppState,
    id: String,
    body: Body,
    target: ResultTarget,
    sender: Option<String>,
) -> ApiResult<axum::Json<ResultReply>> {
    let ResultTarget::Open { rect, samples, .. } = &target else {
        return Err(ApiError::UnknownLease(format!("no lease {}", shown(&id))));
    };
    let (rect, limit) = (*rect, result_limit(*rect, samples));
    let (bytes, _body_memory) = match read_body_in_budget(body, limit, result_budget(&s)).await {
        Ok(read) => read,
        Err(e) => {
            // Only an oversized body is the worker's fault. A body cut by the
            // network says nothing about the unit: the lease stays, and the
            // worker's retry delivers it.
            if matches!(e, ApiError::TooLarge(_)) {
                let fin = s
                    .sched()
                    .bad_result(&id, "result body too large", Instant::now());
                if let Some(f) = fin {
                    let _ = s.persist_finished(f).await;
                }
            }
            return Err(e);
        }
    };
    let memory = result_permit(&s, rect.area() as u64).await?;
    let verdict = judge(&id, target, &bytes, sender.as_deref());
    let (rays, merge_as) = match &verdict {
        Verdict::Good {
            tile, worker_id, ..
        } => (Some(tile.rays), worker_id.clone()),
        _ => (None, None),
    };
    // `merge_from` is told the lease's worker (the sender for a lease that
    // names none), as this route always told it; the batch route tells it
    // its sender.
    let items = [(id.as_str(), &bytes[..])];
    let mut replies =
        store_and_merge(&s, &items, vec![verdict], merge_as.as_deref(), memory).await?;
    let Some(item) = replies.pop() else {
        return Err(ApiError::Unavailable("no reply for the result".into()));
    };
    if let Some(rays) = rays {
        tracing::debug!(rays, outcome = ?item.status, "unit result stored");
    }
    // Durable and merged (or rejected), which is what the reply says.
    match item.status {
        BatchItemStatus::Accepted => result_reply(ResultStatus::Accepted),
        BatchItemStatus::Duplicate => result_reply(ResultStatus::Duplicate),
        BatchItemStatus::Discarded => result_reply(ResultStatus::Discarded),
        BatchItemStatus::Rejected => Err(ApiError::BadResult(item.error.unwrap_or_default())),
        BatchItemStatus::UnknownLease => {
            Err(ApiError::UnknownLease(format!("no lease {}", shown(&id))))
        }
    }
}

/// What a result is worth, judged before anything changes: a batch's
/// failed commit (503) then leaves nothing applied, and the worker's retry
/// is judged afresh.
enum Verdict {
    /// Answered with this status as it is: no such lease, a duplicate, or
    /// discarded.
    Done(BatchItemStatus),
    /// Not the leased unit: its lease fails, for this reason.
    Bad(String),
    /// The leased unit, decoded: to store, then merge.
    Good {
        job_id: String,
        unit: u32,
        tile: Box<TileBuffer>,
        /// Its encoded length: what its unit row adds to the store.
        len: u64,
        /// Who rendered it, as its unit row says: the lease's worker, else
        /// the sender.
        worker_id: Option<String>,
    },
}

/// Judges `data`, the result sent for lease `lease_id`, by its `target`;
/// `sender` (a worker this farm knows) is credited when the lease names no
/// worker (one from before a restart).
fn judge(lease_id: &str, target: ResultTarget, data: &[u8], sender: Option<&str>) -> Verdict {
    let (job_id, unit, rect, samples, granted_to) = match target {
        ResultTarget::Unknown => return Verdict::Done(BatchItemStatus::UnknownLease),
        ResultTarget::Duplicate => return Verdict::Done(BatchItemStatus::Duplicate),
        ResultTarget::Discarded => return Verdict::Done(BatchItemStatus::Discarded),
        ResultTarget::Open {
            job_id,
            unit,
            rect,
            samples,
            worker_id,
        } => (job_id, unit, rect, samples, worker_id),
    };
    if data.len() > result_limit(rect, &samples) {
        return Verdict::Bad("result body too large".into());
    }
    match validate_result(data, rect, samples) {
        Err(why) => {
            tracing::warn!(lease = %lease_id, job = %job_id, unit, %why, "rejected result");
            Verdict::Bad(why)
        }
        Ok(tile) => Verdict::Good {
            job_id,
            unit,
            tile: Box::new(tile),
            len: data.len() as u64,
            // A lease from before a restart names nobody: the sender
            // rendered it.
            worker_id: granted_to.or_else(|| sender.map(str::to_string)),
        },
    }
}

/// Applies judged results, `verdicts[i]` for `items[i]` (lease id, body):
/// the good ones are made durable in one transaction, then merged, and the
/// bad ones' leases failed, under one lock; `sender` is the worker each
/// merge is from ([`Scheduler::merge_from`]). `memory`, the decoded tiles'
/// permit, is freed once they are merged, before the jobs that are due are
/// folded, and the jobs that ended are made durable. A failed write is a
/// 503 with nothing applied. Returns the replies, in order.
///
/// The work runs in a task of its own, awaited here: a worker that hangs
/// up drops the request's future, and results made durable but then not
/// merged (the future dropped in the write, or while the job's film was
/// made) kept their leases live, to be charged as failures and rendered
/// again when the worker gave up on them.
async fn store_and_merge(
    s: &AppState,
    items: &[(&str, &[u8])],
    verdicts: Vec<Verdict>,
    sender: Option<&str>,
    memory: tokio::sync::OwnedSemaphorePermit,
) -> ApiResult<Vec<BatchItemReply>> {
    let ids: Vec<String> = items.iter().map(|(id, _)| (*id).to_owned()).collect();
    let mut ops = Vec::new();
    // The jobs with a result to merge, each once.
    let mut jobs = std::collections::BTreeSet::new();
    for ((_, data), v) in items.iter().zip(&verdicts) {
        if let Verdict::Good {
            job_id,
            unit,
            worker_id,
            ..
        } = v
        {
            ops.push(Op::Unit {
                job_id: job_id.clone(),
                unit: *unit,
                data: data.to_vec(),
                worker_id: worker_id.clone(),
            });
            jobs.insert(job_id.clone());
        }
    }
    // Shutdown waits for it: it may end jobs, whose writes need the store.
    let writing = s.writing();
    let (s, sender) = (s.clone(), sender.map(str::to_owned));
    let work = async move {
        let _writing = writing;
        let (replies, finished) =
            merge_durably(&s, ids, ops, jobs, verdicts, sender.as_deref(), memory).await?;
        // The jobs that ended, durable before the reply says so (a failed
        // write is logged and retried), in this task too.
        s.persist_all(finished).await;
        Ok(replies)
    };
    // In the request's span, as its logs were before the task.
    tokio::spawn(work.in_current_span())
        .await
        .map_err(|e| ApiError::Unavailable(format!("merging results: {e}")))?
}

/// [`store_and_merge`]'s work: `ops` written, then each of `jobs` given
/// its film, then every verdict applied under one lock; the replies and
/// the jobs that ended.
async fn merge_durably(
    s: &AppState,
    ids: Vec<String>,
    ops: Vec<Op>,
    jobs: std::collections::BTreeSet<String>,
    verdicts: Vec<Verdict>,
    sender: Option<&str>,
    memory: tokio::sync::OwnedSemaphorePermit,
) -> ApiResult<(Vec<BatchItemReply>, Vec<Finished>)> {
    // Durable first, then merged.
    if !ops.is_empty()
        && let Err(e) = s.store.write(ops).await
    {
        if s.store.disk_full() {
            fold::fold_the_most_due(s);
        }
        return Err(ApiError::Unavailable(e.to_string()));
    }
    for job_id in &jobs {
        ensure_film(s, job_id).await;
    }
    let mut finished = Vec::new();
    // Per job, its unfolded bytes and pixels after the last merge.
    let mut stored = std::collections::HashMap::new();
    let replies: Vec<BatchItemReply> = sched_starting(s, |sc| {
        ids.iter()
            .zip(verdicts)
            .map(|(id, v)| {
                let (status, error) = match v {
                    Verdict::Done(st) => (st, None),
                    Verdict::Bad(why) => {
                        finished.extend(sc.bad_result(id, &why, Instant::now()));
                        (BatchItemStatus::Rejected, Some(why))
                    }
                    Verdict::Good {
                        job_id,
                        unit,
                        tile,
                        len,
                        ..
                    } => {
                        let st = match sc.merge_from(id, &job_id, unit, &tile, sender) {
                            MergeOutcome::Duplicate => BatchItemStatus::Duplicate,
                            MergeOutcome::Discarded => BatchItemStatus::Discarded,
                            MergeOutcome::Merged(fin) => {
                                if fin.is_some() {
                                    tracing::info!(job = %job_id, "job completed");
                                }
                                finished.extend(fin);
                                if let Some(due) = sc.note_stored(&job_id, len) {
                                    stored.insert(job_id, due);
                                }
                                BatchItemStatus::Accepted
                            }
                        };
                        (st, None)
                    }
                };
                BatchItemReply {
                    lease_id: id.to_string(),
                    status,
                    error,
                }
            })
            .collect()
    });
    // Merged: the decoded tiles are gone, and so is the need for their
    // memory while job ends are written (the largest a whole film) and the
    // next leases chosen.
    drop(memory);
    for (job_id, (unfolded, pixels)) in stored {
        fold::fold_if_due(s, &job_id, unfolded, pixels);
    }
    Ok((replies, finished))
}

/// Leave to decode results of `pixels` pixels: they wait while others'
/// decoded tiles would pass [`RESULT_PIXELS`] (a batch larger than that
/// waits for all of them).
async fn result_permit(s: &Shared, pixels: u64) -> ApiResult<tokio::sync::OwnedSemaphorePermit> {
    let want = pixels.min(u64::from(RESULT_PIXELS)) as u32;
    s.result_pixels
        .clone()
        .acquire_many_owned(want)
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))
}

/// Result bodies' memory ([`crate::farm::coordinator::RESULT_BODY_KIB`]),
/// held from before a body is read until its request is served.
fn result_budget(s: &Shared) -> Budget<'_> {
    Budget {
        sem: &s.result_body_kib,
        unit: 1024,
        cap: crate::farm::coordinator::RESULT_BODY_KIB,
    }
}

/// The longest result body a unit may have.
fn result_limit(rect: Rect, samples: &std::ops::Range<u32>) -> usize {
    let per_unit = u64::from(samples.end - samples.start) * rect.area() as u64;
    TileBuffer::encoded_len(rect, per_unit.min(NON_FINITE_LISTED as u64) as usize)
}

/// Decodes a result and checks it is exactly the leased unit: its
/// rectangle, its length, and every pixel's sample count.
pub(super) fn validate_result(
    bytes: &[u8],
    rect: crate::render::Rect,
    samples: std::ops::Range<u32>,
) -> Result<TileBuffer, String> {
    let tile =
        TileBuffer::decode(bytes, rect).map_err(|e| format!("{e} (expected rect {rect})"))?;
    let n = samples.end - samples.start;
    if let Some(p) = tile.pixels.iter().find(|p| p.count != n) {
        return Err(format!("a pixel has {} samples; the unit has {n}", p.count));
    }
    // Each sample adds an i64 (`render::film::to_fixed`). A sum past what
    // n of them make saturates the pixel's merge (`PixelSum::merge`),
    // swallowing the other passes' samples of it, and with sums of both
    // signs makes the image depend on the merge order.
    let most = i128::from(n) * i128::from(i64::MAX);
    let least = i128::from(n) * i128::from(i64::MIN);
    if tile
        .pixels
        .iter()
        .any(|p| p.sum.iter().any(|s| !(least..=most).contains(s)))
    {
        return Err(format!(
            "a pixel's sums are more than {n} samples add up to"
        ));
    }
    let nf = &tile.non_finite;
    let all = u64::from(n) * rect.area() as u64;
    if nf.count > all {
        return Err(format!(
            "{} non-finite samples in a unit of {all} samples",
            nf.count
        ));
    }
    // A sample is clipped or non-finite, never both.
    if tile.clipped > all - nf.count {
        return Err(format!(
            "{} clipped and {} non-finite samples in a unit of {all} samples",
            tile.clipped, nf.count
        ));
    }
    // The first ones, as every worker lists them.
    if nf.first.len() as u64 != nf.count.min(NON_FINITE_LISTED as u64) {
        return Err(format!(
            "{} non-finite samples listed of {} (the first {NON_FINITE_LISTED} are)",
            nf.first.len(),
            nf.count
        ));
    }
    if nf
        .first
        .iter()
        .any(|f| f.sample < samples.start || f.sample >= samples.end)
    {
        return Err("a non-finite sample lies outside the unit's sample range".into());
    }
    Ok(tile)
}

/// Submit finished results in one request, each for its own lease, and
/// lease the next units in the same round trip (`?lease=N`, never waiting).
/// Every item is judged on its own, exactly as `PUT
/// /v1/worker/leases/{id}/result` would judge it; the accepted ones are
/// made durable in one transaction before the answer.
#[utoipa::path(post, path = "/v1/worker/results", tag = "worker",
    params(("worker_id" = Option<String>, Query, description = "The worker; required with `lease`"),
           ("lease" = Option<u32>, Query, description = "Also lease up to this many units, 0..=256 (default 0)")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream",
        description = "Little-endian: magic `PFB1`, u32 count (1..=256), then per result a u16 lease-id length, the id, a u32 length and the `TileBuffer::encode` bytes"),
    responses((status = 200, description = "One status per result, in order, and the new leases", body = ResultBatchReply),
              (status = 400, description = "Malformed batch framing or query, or more than 256 items or leases", body = crate::farm::protocol::ErrorBody),
              (status = 413, description = "Body larger than 64 MiB", body = crate::farm::protocol::ErrorBody),
              (status = 415, description = "Not application/octet-stream", body = crate::farm::protocol::ErrorBody),
              (status = 503, description = "Not durable yet; nothing was applied; or `busy`: a body without Content-Length grew past 1 MiB while other uploads held the memory it needed; retry", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn submit_results(
    State(s): State<AppState>,
    RawQuery(q): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let (worker_id, want) = results_query(&q)?;
    require_media(&headers, RESULT_BATCH_MEDIA_TYPE)?;
    let (bytes, _body_memory) =
        read_body_in_budget(body, MAX_BATCH_BYTES, result_budget(&s)).await?;
    let items = decode_result_batch(&bytes).map_err(ApiError::BadRequest)?;
    let (targets, known_sender): (Vec<ResultTarget>, _) = {
        let sc = s.sched();
        (
            items.iter().map(|(id, _)| sc.result_target(id)).collect(),
            worker_id.clone().filter(|w| sc.knows_worker(w)),
        )
    };

    let pixels = targets
        .iter()
        .map(|t| match t {
            ResultTarget::Open { rect, .. } => rect.area() as u64,
            _ => 0,
        })
        .sum();
    let memory = result_permit(&s, pixels).await?;
    // Every item is judged before anything changes (see `Verdict`).
    let (mut seen_ids, mut seen_units) = (HashSet::new(), HashSet::new());
    let verdicts: Vec<Verdict> = items
        .iter()
        .zip(targets)
        .map(|((id, data), t)| {
            // A lease twice in one batch: the later copy is a duplicate,
            // whatever the first was (a bad copy and then a good one were
            // both applied: the failure reopened the unit, counted against
            // it and the worker, and the good one then took it).
            if !seen_ids.insert(*id) {
                return Verdict::Done(BatchItemStatus::Duplicate);
            }
            match judge(id, t, data, known_sender.as_deref()) {
                // The same unit under two leases: the later one is a
                // duplicate too.
                Verdict::Good { job_id, unit, .. }
                    if !seen_units.insert((job_id.clone(), unit)) =>
                {
                    Verdict::Done(BatchItemStatus::Duplicate)
                }
                v => v,
            }
        })
        .collect();
    // Durable, and the jobs they ended too, which is what the reply tells.
    let results = store_and_merge(&s, &items, verdicts, worker_id.as_deref(), memory).await?;
    tracing::debug!(results = results.len(), "result batch stored");
    // The results are in; a worker this coordinator does not know gets no
    // units here and learns why at its next lease request.
    let leases = match &worker_id {
        Some(w) => lease_units(&s, w, want, None).await.unwrap_or_default(),
        None => Vec::new(),
    };
    let hint = 32 + results.len() * 96 + leases.len() * LEASE_JSON_BYTES;
    Ok(json_sized(&ResultBatchReply { results, leases }, hint))
}

/// The batch route's query: the sender's `worker_id` (required with
/// `lease`) and how many units to lease.
fn results_query(q: &Option<String>) -> ApiResult<(Option<String>, u32)> {
    let mut worker_id = None;
    let mut want = 0u32;
    for (k, v) in query_pairs(q)? {
        match k.as_str() {
            "worker_id" => worker_id = Some(v),
            "lease" => {
                want = v.parse().map_err(|_| {
                    ApiError::BadRequest(format!("lease must be a number 0..={MAX_BATCH}"))
                })?
            }
            _ => return Err(unknown_query(&k)),
        }
    }
    check_batch_size(want, "lease")?;
    let worker_id = match worker_id {
        Some(w) => {
            check_worker_id(&w)?;
            Some(w)
        }
        None if want > 0 => {
            return Err(ApiError::BadRequest("lease needs worker_id".into()));
        }
        None => None,
    };
    Ok((worker_id, want))
}

/// Report that a unit failed to render; it returns to the queue. Repeated
/// failures keep the worker off the job, and fail the job.
#[utoipa::path(post, path = "/v1/worker/leases/{id}/failure", tag = "worker",
    params(("id" = String, Path, description = "Lease id")),
    request_body = FailureReport,
    responses((status = 400, response = super::request::BadQueryOrId),
              (status = 204, description = "Recorded (a lease that already ended changes nothing)"),
              (status = 404, description = "Not a lease of this farm", body = crate::farm::protocol::ErrorBody),
              (status = 503, description = "Its store could not record the job's end; the failure is counted; retry", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn report_failure(
    State(s): State<AppState>,
    PathId(id): PathId,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<StatusCode> {
    let rep: FailureReport = json_body(&headers, body).await?;
    // Escaped for the log line (a newline in it would forge another).
    let error: String = rep.error.chars().take(2000).collect();
    let logged = error.escape_debug().to_string();
    let fin = s
        .sched()
        .fail(&id, &error, Instant::now())
        .ok_or_else(|| ApiError::UnknownLease(format!("no lease {}", shown(&id))))?;
    tracing::warn!(lease = %id, error = %logged, "worker reported a failed unit");
    if let Some(f) = fin {
        s.persist_finished(f)
            .await
            .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    }
    Ok(StatusCode::NO_CONTENT)
}

/// A worker says it stopped, after giving back the leases it knows of: it
/// is listed offline, its id is retired, and any lease still under it (a
/// grant its dropped long poll never delivered) is requeued.
#[utoipa::path(delete, path = "/v1/worker/workers/{id}", tag = "worker",
    params(("id" = String, Path, description = "Worker id, from the registration")),
    responses((status = 400, response = super::request::BadQueryOrId),
              (status = 204, description = "Listed offline"),
              (status = 404, description = "Not a worker this coordinator knows", body = crate::farm::protocol::ErrorBody),
              (status = 503, description = "Its store could not record the leave (it is retired in memory already); retry", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn leave(State(s): State<AppState>, PathId(id): PathId) -> ApiResult<StatusCode> {
    let requeued = s.sched().leave(&id);
    match requeued {
        Some(0) => tracing::info!(worker = %id, "worker stopped"),
        Some(requeued) => tracing::info!(worker = %id, requeued,
            "worker stopped; units of leases still under it requeued (grants it never \
             received, or releases that never arrived)"),
        None => return Err(ApiError::UnknownWorker(format!("no worker {}", shown(&id)))),
    }
    // Retired in memory already; stored so that it stays so after a
    // restart. Asking again is safe.
    let row = Op::WorkerLeft {
        id,
        left_ms: now_ms(),
    };
    s.store
        .write(vec![row])
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    Ok(StatusCode::NO_CONTENT)
}

/// Give a lease back (the worker is stopping, or cannot start the unit);
/// its unit is requeued at once. With `stopping=true` the lease's worker
/// is stopping: it is granted nothing more, and a long poll of its is
/// answered 204 at once (else, woken by the requeue, that poll would be
/// granted the unit back).
#[utoipa::path(delete, path = "/v1/worker/leases/{id}", tag = "worker",
    params(("id" = String, Path, description = "Lease id"),
           ("stopping" = Option<bool>, Query, description = "The worker is stopping: grant it nothing more (default false)")),
    responses((status = 400, description = "Unknown or repeated query parameter, stopping not true or false, or a malformed id", body = crate::farm::protocol::ErrorBody),
              (status = 204, description = "Released (or had already ended)"),
              (status = 404, description = "Not a lease of this farm", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn release(
    State(s): State<AppState>,
    PathId(id): PathId,
    RawQuery(q): RawQuery,
) -> ApiResult<StatusCode> {
    let mut stopping = false;
    for (k, v) in query_pairs(&q)? {
        match k.as_str() {
            "stopping" => {
                stopping = v.parse().map_err(|_| {
                    ApiError::BadRequest(format!(
                        "stopping must be true or false, not {:?}",
                        shown(&v)
                    ))
                })?;
            }
            other => return Err(unknown_query(other)),
        }
    }
    let released = {
        let mut sc = s.sched();
        if stopping {
            sc.release_at_stop(&id)
        } else {
            sc.release(&id)
        }
    };
    if released {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::UnknownLease(format!("no lease {}", shown(&id))))
    }
}

#[cfg(test)]
mod tests {
    use axum::body::Body;
    use axum::http::{Request, StatusCode};
    use tower::ServiceExt;

    /// A pixel's sums are at most what its samples can add up to: each
    /// sample adds an i64 per channel.
    #[test]
    fn a_result_whose_sums_no_samples_make_is_refused() {
        use crate::render::{Rect, TileBuffer};
        let rect = Rect::new(0, 0, 2, 1);
        let with = |sum: i128| {
            let mut t = TileBuffer::new(rect);
            for p in &mut t.pixels {
                p.count = 3;
            }
            t.pixels[1].sum[2] = sum;
            super::validate_result(&t.encode(), rect, 5..8)
        };
        let most = 3 * i128::from(i64::MAX);
        let least = 3 * i128::from(i64::MIN);
        assert!(with(most).is_ok());
        assert!(with(least).is_ok());
        for sum in [most + 1, least - 1, i128::MAX, i128::MIN] {
            let e = with(sum).expect_err("sums past 3 samples'");
            assert!(e.contains("more than 3 samples"), "{e}");
        }
    }

    /// A result body is read only within the bodies' memory budget: every
    /// upload read its body whole before any budget counted it (12 uploads
    /// of 64 MiB at once peaked near 1 GB). The wait is not the client's:
    /// its body time starts at the first read (counted from its headers,
    /// a wait past the body timeout was answered 408, which a worker takes
    /// for a slow link).
    #[tokio::test]
    async fn result_bodies_wait_for_memory_on_the_servers_time() {
        use std::time::Duration;
        let dir = tempfile::tempdir().expect("tempdir");
        let mut cfg = crate::farm::coordinator::CoordinatorConfig::new(dir.path());
        cfg.body_timeout = Duration::from_millis(300);
        let (s, _stop, _) = crate::farm::coordinator::open_state(cfg)
            .await
            .expect("state");
        let app = crate::farm::coordinator::api::router(s.clone());
        let all = s
            .result_body_kib
            .clone()
            .acquire_many_owned(crate::farm::coordinator::RESULT_BODY_KIB)
            .await
            .expect("the whole budget");
        // Its bytes come 100 ms after the first read.
        let body = futures::stream::once(async {
            tokio::time::sleep(Duration::from_millis(100)).await;
            Ok::<_, std::io::Error>(bytes::Bytes::from(vec![0u8; 4096]))
        });
        let req = Request::post("/v1/worker/results")
            .header(
                "content-type",
                crate::farm::protocol::RESULT_BATCH_MEDIA_TYPE,
            )
            .body(Body::from_stream(body))
            .expect("request");
        let answer = tokio::spawn(app.oneshot(req));
        // Unanswered while the budget is held, twice the body time (a 4 KiB
        // body that is not a batch is refused in microseconds; a slow
        // machine can only hide that).
        tokio::time::sleep(Duration::from_millis(600)).await;
        assert!(!answer.is_finished(), "read without memory");
        drop(all);
        let r = answer.await.expect("task").expect("answer");
        assert_eq!(r.status(), StatusCode::BAD_REQUEST, "not a batch");
    }
}
