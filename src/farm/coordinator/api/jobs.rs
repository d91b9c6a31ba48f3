//! The client's side: submit, list, get and cancel jobs, their images
//! and event streams, and the bundled scenes.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{RawQuery, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures::{Stream, StreamExt};
use tokio::sync::broadcast;

use super::ApiResult;
use super::request::{
    Budget, PathId, job_body_limit, parse_json, query_pairs, read_body_in_budget, require_json,
    shown, unknown_query,
};
use crate::farm::coordinator::error::ApiError;
use crate::farm::coordinator::key_locks::KeyGuard;
use crate::farm::coordinator::scheduler::{JobEntry, NewJob, new_id, now_ms};
use crate::farm::coordinator::{AppState, ImageMemory, Shared};
use crate::farm::protocol::{
    BundledScene, IDEMPOTENCY_HEADER, Job, JobEvent, JobList, JobState, SceneList, SubmitJob,
};
use crate::farm::scene_io;
use crate::farm::store::{JobRow, Op};
use crate::render::output::{ImageFormat, encode};
use crate::render::{Rect, SettingsOverrides};

pub(super) fn lookup_job<T>(s: &Shared, id: &str, f: impl FnOnce(&JobEntry) -> T) -> ApiResult<T> {
    s.sched()
        .jobs
        .get(id)
        .map(f)
        .ok_or_else(|| ApiError::NotFound(format!("no job {}", shown(id))))
}

pub(super) fn job_response(status: StatusCode, job: Job) -> Response {
    let loc = format!("/v1/jobs/{}", job.id);
    let mut r = (status, axum::Json(job)).into_response();
    if let Ok(v) = HeaderValue::from_str(&loc) {
        r.headers_mut().insert(header::LOCATION, v);
    }
    r
}

/// Submit a job.
///
/// The scene text is parsed and validated, the settings resolved against
/// the scene's defaults and the server's limits. With an `Idempotency-Key`
/// header a retried identical request returns the job it created (200).
#[utoipa::path(post, path = "/v1/jobs", tag = "jobs",
    request_body = SubmitJob,
    params(("Idempotency-Key" = Option<String>, Header, description = "Makes retries safe: 1 to 200 visible ASCII characters (no spaces), given once")),
    responses(
        (status = 201, description = "Accepted", body = Job,
         headers(("Location" = String, description = "The job's URL"))),
        (status = 200, description = "Same Idempotency-Key and body as an earlier request: that job", body = Job),
        (status = 400, description = "Malformed body", body = crate::farm::protocol::ErrorBody),
        (status = 409, description = "Idempotency-Key reused with a different body, or naming a stored job that could not be restored", body = crate::farm::protocol::ErrorBody),
        (status = 413, description = "Scene or body too large (a scene's canonical JSON larger than `--max-open-scene-bytes` too)", body = crate::farm::protocol::ErrorBody),
        (status = 415, description = "Not JSON", body = crate::farm::protocol::ErrorBody),
        (status = 422, description = "Invalid scene (with line) or settings", body = crate::farm::protocol::ErrorBody),
        (status = 503, description = "`queue_full`: the unfinished jobs hold as many work units as `--max-open-units` allows, are as many as `--max-open-jobs` allows, or hold as many bytes of scenes as `--max-open-scene-bytes` allows (the detail says which and how many), `unavailable`: its store could not record the job, or `busy`: a body without Content-Length grew past 1 MiB while other submissions held the memory it needed. Retry after `Retry-After` seconds (with the same Idempotency-Key, the job is not made twice)", body = crate::farm::protocol::ErrorBody,
         headers(("Retry-After" = u32, description = "Seconds to wait before a retry"))),
    ),
    security(("client_token" = [])))]
pub async fn create_job(
    State(s): State<AppState>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    require_json(&headers)?;
    let key = idempotency_key(&headers)?;
    let limit = job_body_limit(s.cfg.max_scene_bytes);
    let declared = http_body::Body::size_hint(&body).upper();
    if declared.is_some_and(|n| n > limit as u64) {
        // Refused unread, without waiting for the budget.
        return Err(ApiError::TooLarge(format!(
            "body larger than {limit} bytes"
        )));
    }
    // Retries racing each other wait here for the first to be queued, and
    // are then answered with its job. Before the budget: a retry waiting
    // for its key held budget the first one's store write did not need.
    let one_at_a_time = match &key {
        Some(k) => Some(s.submitting.lock(k).await),
        None => None,
    };
    let budget = Budget {
        sem: &s.scene_bytes,
        unit: 1,
        cap: crate::farm::coordinator::scene_budget(&s.cfg),
    };
    // Held while the scene is parsed and built (`parse_scene_in_budget`).
    let (bytes, parsing) = read_body_in_budget(body, limit, budget).await?;
    let request_hash = scene_io::hash_bytes(&bytes);
    if let Some(k) = &key
        && let Some(r) = idempotent_replay(&s, k, &request_hash)
    {
        return r;
    }
    let submit = parse_submission(&s, &bytes)?;
    // The scene text is copied out; the rest waits for the store, outside
    // the budget.
    drop(bytes);
    let limits = scene_limits(&s.cfg.limits, &submit.settings);
    let (desc, scene_json) = parse_scene_in_budget(parsing, submit.scene, limits).await?;
    let settings = submit
        .settings
        .resolve(&desc.defaults, &s.cfg.limits)
        .map_err(|e| ApiError::InvalidSettings(e.to_string()))?;
    let units = crate::farm::coordinator::scheduler::Layout::count(&settings);
    let scene_hash = scene_io::hash_bytes(&scene_json);
    let (seq, reserved) = check_room_and_take_seq(&s, units, &scene_hash, scene_json.len())?;
    let scene_json = Arc::new(scene_json);
    let job = JobEntry::new(NewJob {
        id: new_id("job_"),
        seq,
        name: submit.name.unwrap_or_default(),
        priority: submit.priority,
        scene_hash,
        scene_json: scene_json.clone(),
        settings,
        created_ms: now_ms(),
        idempotency_key: key,
        request_hash: Some(request_hash),
    });
    store_and_queue(s, job, scene_json, one_at_a_time, reserved).await
}

/// A submission's place in the queue's bounds, held in
/// [`Scheduler::reserved_units`] and beside it from its check until it is
/// queued or fails (dropped: given back).
///
/// [`Scheduler::reserved_units`]: crate::farm::coordinator::scheduler::Scheduler::reserved_units
struct Reserved {
    s: AppState,
    units: u64,
    /// Its scene, in [`Scheduler::reserved_scenes`].
    ///
    /// [`Scheduler::reserved_scenes`]: crate::farm::coordinator::scheduler::Scheduler::reserved_scenes
    scene_hash: String,
    /// Whether it is still held.
    held: bool,
}

impl Reserved {
    /// Gives the place back under the lock the job is queued with, so it
    /// is never counted as both open and reserved (a submission beside
    /// it got a spurious `queue_full`).
    fn release(&mut self, sc: &mut crate::farm::coordinator::scheduler::Scheduler) {
        if std::mem::take(&mut self.held) {
            sc.reserved_units = sc.reserved_units.saturating_sub(self.units);
            sc.reserved_scenes.remove(&self.scene_hash);
        }
    }
}

impl Drop for Reserved {
    fn drop(&mut self) {
        if self.held {
            let s = self.s.clone();
            self.release(&mut s.sched());
        }
    }
}

/// The request's `Idempotency-Key`, if it has one: one key of visible
/// characters (no spaces: a key with one was as likely a client's
/// formatting slip as a key), said once (which of two would the retry
/// repeat?).
fn idempotency_key(headers: &HeaderMap) -> ApiResult<Option<String>> {
    let mut keys = headers.get_all(IDEMPOTENCY_HEADER).iter();
    match (keys.next(), keys.next()) {
        (None, _) => Ok(None),
        (Some(v), None)
            if (1..=200).contains(&v.len()) && v.as_bytes().iter().all(u8::is_ascii_graphic) =>
        {
            Ok(v.to_str().ok().map(str::to_string))
        }
        (Some(_), None) => Err(ApiError::BadRequest(
            "Idempotency-Key must be 1..=200 visible ASCII characters".into(),
        )),
        (Some(_), Some(_)) => Err(ApiError::BadRequest(
            "Idempotency-Key is given more than once".into(),
        )),
    }
}

/// `POST /v1/jobs` as it is read: [`SubmitJob`] with its settings left as
/// text, so they are checked on their own (a 422 that names an unknown
/// setting) and no part of the body is built as a generic JSON tree, at
/// 32 bytes a value (a 48 MiB body of `0,` padding was 1.5 GB before its
/// unknown field was refused).
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Submission {
    scene: String,
    #[serde(default)]
    settings: Option<Box<serde_json::value::RawValue>>,
    #[serde(default)]
    name: Option<String>,
    #[serde(default)]
    priority: i32,
}

/// The submission's settings and the rest of it, its scene within
/// `--max-scene-bytes` and its name a valid label.
fn parse_submission(s: &Shared, bytes: &[u8]) -> ApiResult<SubmitJob> {
    let sub: Submission = parse_json(bytes)?;
    let overrides: SettingsOverrides = match sub.settings {
        None => SettingsOverrides::default(),
        // (Not by position from an array, as serde would take them.)
        Some(raw) if !raw.get().starts_with('{') => {
            return Err(ApiError::InvalidSettings(
                "settings must be a JSON object".into(),
            ));
        }
        Some(raw) => serde_json::from_str(raw.get())
            .map_err(|e| ApiError::InvalidSettings(format!("settings: {e}")))?,
    };
    if sub.scene.len() > s.cfg.max_scene_bytes {
        return Err(ApiError::TooLarge(format!(
            "scene is {} bytes; the limit is {}",
            sub.scene.len(),
            s.cfg.max_scene_bytes
        )));
    }
    if let Some(why) =
        crate::farm::protocol::label_problem(sub.name.as_deref().unwrap_or_default(), 1000)
    {
        return Err(ApiError::BadRequest(why));
    }
    Ok(SubmitJob {
        scene: sub.scene,
        settings: overrides,
        name: sub.name,
        priority: sub.priority,
    })
}

/// The limits a submitted scene is read with: the scene defaults, and this
/// server's own samples and pixel limits (`--max-spp`, `--max-pixels`) for
/// the scene's `samples` and `resolution` where the submission's settings do
/// not replace them, so that a scene asking for more is refused at its line
/// (the settings, checked after, have no line to name).
fn scene_limits(
    server: &crate::render::settings::Limits,
    overrides: &SettingsOverrides,
) -> crate::scene::validate::Limits {
    let mut limits = crate::scene::validate::Limits::default();
    if overrides.spp.is_none() {
        limits.max_samples = limits.max_samples.min(server.max_spp);
    }
    if overrides.width.is_none() && overrides.height.is_none() {
        limits.max_pixels = limits.max_pixels.min(server.max_pixels);
        limits.max_image_side = limits.max_image_side.min(server.max_image_side);
    }
    limits
}

/// Parses (within `limits`), builds (to validate) and canonicalizes a scene
/// off the runtime's threads, holding the submission's share of the scene
/// budget (`parsing`) while it does: the description and its canonical JSON.
async fn parse_scene_in_budget(
    parsing: tokio::sync::OwnedSemaphorePermit,
    scene_text: String,
    limits: crate::scene::validate::Limits,
) -> ApiResult<(crate::scene::SceneDesc, Vec<u8>)> {
    tokio::task::spawn_blocking(move || {
        let _parsing = parsing;
        let desc = scene_io::parse_scene_with_limits(&scene_text, &limits)?;
        scene_io::build_scene(&desc)?;
        let json = scene_io::canonical_json(&desc);
        Ok::<_, scene_io::SceneProblem>((desc, json))
    })
    .await
    .map_err(|e| ApiError::Unavailable(e.to_string()))?
    .map_err(|p| ApiError::InvalidScene {
        detail: p.message,
        line: p.line,
    })
}

/// Checks that a job of `units` units and a scene of `scene_bytes` fits,
/// alone and beside the unfinished jobs and the submissions in flight
/// (their units, their count, their scenes' bytes), and takes its
/// sequence number and its place in the bounds.
fn check_room_and_take_seq(
    s: &AppState,
    units: u64,
    scene_hash: &str,
    scene_bytes: usize,
) -> ApiResult<(u64, Reserved)> {
    let scene_bytes = scene_bytes as u64;
    let mut sc = s.sched();
    let new_scene = if sc.holds_scene(scene_hash) {
        0
    } else {
        scene_bytes
    };
    if new_scene > s.cfg.max_open_scene_bytes {
        return Err(ApiError::TooLarge(format!(
            "the scene's canonical JSON is {scene_bytes} bytes, more than the {} the unfinished jobs may hold (--max-open-scene-bytes)",
            s.cfg.max_open_scene_bytes
        )));
    }
    // Units are numbered in 32 bits, whatever the configuration says, and
    // a job must fit in the queue on its own.
    let max_units = s
        .cfg
        .max_units
        .min(s.cfg.max_open_units)
        .min(u64::from(u32::MAX));
    if units > max_units {
        return Err(ApiError::InvalidSettings(format!(
            "{units} work units exceed the limit of {max_units}; raise tile or samples_per_pass"
        )));
    }
    // With the submissions in flight: 50 parallel ones of a million units
    // each all passed a bound of 4 Mi while their writes committed.
    let open = sc.open_units().saturating_add(sc.reserved_units);
    if open.saturating_add(units) > s.cfg.max_open_units {
        return Err(ApiError::QueueFull(format!(
            "{open} work units of unfinished jobs are held, and this job's {units} would pass the limit of {}; retry once jobs end",
            s.cfg.max_open_units
        )));
    }
    let jobs = sc.open_jobs().saturating_add(sc.reserved_scenes.jobs);
    if jobs >= s.cfg.max_open_jobs {
        return Err(ApiError::QueueFull(format!(
            "{jobs} jobs are unfinished, the limit of {}; retry once jobs end",
            s.cfg.max_open_jobs
        )));
    }
    let held = sc.scene_bytes_with_reserved();
    if new_scene > 0 && held.saturating_add(new_scene) > s.cfg.max_open_scene_bytes {
        return Err(ApiError::QueueFull(format!(
            "the unfinished jobs hold {held} bytes of scenes, and this job's new scene of {new_scene} would pass the limit of {}; retry once jobs end",
            s.cfg.max_open_scene_bytes
        )));
    }
    // The store keeps seq as SQLite's i64, and a row with a negative one is
    // skipped at load: past i64::MAX a job would be accepted, then lost.
    // Only a hand-edited database gets here (one job a microsecond takes
    // 290 000 years).
    let seq = sc.next_seq;
    if i64::try_from(seq).is_err() {
        return Err(ApiError::Unavailable(format!(
            "job sequence number {seq} does not fit the store's i64"
        )));
    }
    sc.next_seq += 1;
    sc.reserved_units = sc.reserved_units.saturating_add(units);
    sc.reserved_scenes.add(scene_hash, scene_bytes);
    drop(sc);
    Ok((
        seq,
        Reserved {
            s: s.clone(),
            units,
            scene_hash: scene_hash.to_owned(),
            held: true,
        },
    ))
}

/// Stores the new job (its scene, `scene_json`, and its row) and queues
/// it, answering 201 with its view. `one_at_a_time` is its
/// Idempotency-Key's lock, held until the job is queued.
async fn store_and_queue(
    s: AppState,
    job: JobEntry,
    scene_json: Arc<Vec<u8>>,
    one_at_a_time: Option<KeyGuard>,
    reserved: Reserved,
) -> ApiResult<Response> {
    let units = reserved.units;
    let settings_json =
        serde_json::to_string(&job.settings).map_err(|e| ApiError::Unavailable(e.to_string()))?;
    let row = JobRow {
        id: job.id.clone(),
        seq: job.seq,
        name: job.name.clone(),
        priority: job.priority,
        scene_hash: job.scene_hash.clone(),
        settings_json,
        state: JobState::Queued.name().into(),
        created_ms: job.created_ms,
        started_ms: None,
        finished_ms: None,
        error: None,
        idempotency_key: job.idempotency_key.clone(),
        request_hash: job.request_hash.clone(),
        end_summary_json: None,
    };
    let ops = vec![
        Op::Scene {
            hash: job.scene_hash.clone(),
            json: scene_json,
        },
        Op::Job(Box::new(row)),
    ];
    // Stored and queued by a task of its own, which holds the key's lock:
    // a client that hung up while the row committed dropped this handler
    // between the two, and the job was on disk but not queued (rendered
    // only after a restart, its key's retries refused by the unique index
    // until then).
    let queue = tokio::spawn(async move {
        let _one_at_a_time = one_at_a_time;
        // Given back once queued (then counted as open) or failed.
        let mut reserved = reserved;
        if let Err(e) = s.store.write(ops).await {
            // Lost a race on the same Idempotency-Key: answer with the winner.
            if let (Some(k), Some(h)) = (&job.idempotency_key, &job.request_hash)
                && let Some(r) = idempotent_replay(&s, k, h)
            {
                return r;
            }
            return Err(ApiError::Unavailable(e.to_string()));
        }
        let view = job.view();
        let id = job.id.clone();
        {
            let mut sc = s.sched();
            sc.add_job(job);
            reserved.release(&mut sc);
        }
        tracing::info!(job = %id, units, "job accepted");
        Ok(job_response(StatusCode::CREATED, view))
    });
    queue
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))?
}

pub(super) fn idempotent_replay(
    s: &Shared,
    key: &str,
    request_hash: &str,
) -> Option<ApiResult<Response>> {
    let sc = s.sched();
    let id = sc.idempotency.get(key)?;
    let Some(job) = sc.jobs.get(id) else {
        return Some(Err(ApiError::Conflict(format!(
            "Idempotency-Key names job {}, which this coordinator could not restore (its stored row is damaged); use another key",
            shown(id)
        ))));
    };
    if job.request_hash.as_deref() != Some(request_hash) {
        return Some(Err(ApiError::Conflict(
            "Idempotency-Key was used with a different request".into(),
        )));
    }
    Some(Ok(job_response(StatusCode::OK, job.view())))
}

/// List jobs, newest first.
#[utoipa::path(get, path = "/v1/jobs", tag = "jobs",
    params(
        ("limit" = Option<u32>, Query, minimum = 1, maximum = 500, description = "Page size, 1..=500, default 50"),
        ("before" = Option<String>, Query, description = "The `next` cursor of the previous page"),
        ("state" = Option<JobState>, Query, description = "Only jobs in this state"),
    ),
    responses((status = 200, body = JobList),
              (status = 400, description = "Bad query", body = crate::farm::protocol::ErrorBody)),
    security(("client_token" = [])))]
pub async fn list_jobs(
    State(s): State<AppState>,
    RawQuery(q): RawQuery,
) -> ApiResult<axum::Json<JobList>> {
    let mut limit = 50usize;
    let mut before = u64::MAX;
    let mut state = None;
    for (k, v) in query_pairs(&q)? {
        match k.as_str() {
            "limit" => {
                limit = v
                    .parse::<usize>()
                    .ok()
                    .filter(|l| (1..=500).contains(l))
                    .ok_or_else(|| ApiError::BadRequest("limit must be in 1..=500".into()))?;
            }
            "before" => {
                before = v
                    .parse()
                    .map_err(|_| ApiError::BadRequest("bad `before` cursor".into()))?;
            }
            "state" => {
                state = Some(JobState::from_name(&v).ok_or_else(|| {
                    ApiError::BadRequest(format!("unknown state {:?}", shown(&v)))
                })?);
            }
            other => return Err(unknown_query(other)),
        }
    }
    let sc = s.sched();
    let (jobs, more) = sc.page(before, state, limit);
    let next = if more {
        jobs.last().map(|j| j.seq.to_string())
    } else {
        None
    };
    Ok(axum::Json(JobList {
        jobs: jobs.iter().map(|j| j.view()).collect(),
        next,
    }))
}

/// A job's state and progress.
#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses((status = 400, response = super::request::BadQueryOrId),
              (status = 200, body = Job),
              (status = 404, description = "No such job, or one forgotten after `--keep-finished-secs`", body = crate::farm::protocol::ErrorBody)),
    security(("client_token" = [])))]
pub async fn get_job(State(s): State<AppState>, PathId(id): PathId) -> ApiResult<axum::Json<Job>> {
    lookup_job(&s, &id, |j| axum::Json(j.view()))
}

/// Cancel a job (idempotent; a finished job is returned unchanged).
#[utoipa::path(delete, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses((status = 400, response = super::request::BadQueryOrId),
              (status = 200, description = "The job, now canceled (or already ended)", body = Job),
              (status = 404, body = crate::farm::protocol::ErrorBody),
              (status = 503, description = "Its store could not record the end; the job is canceled in memory; retry", body = crate::farm::protocol::ErrorBody)),
    security(("client_token" = [])))]
pub async fn cancel_job(
    State(s): State<AppState>,
    PathId(id): PathId,
) -> ApiResult<axum::Json<Job>> {
    let fin = {
        let mut sc = s.sched();
        if !sc.jobs.contains_key(&id) {
            return Err(ApiError::NotFound(format!("no job {}", shown(&id))));
        }
        sc.cancel(&id)
    };
    if fin.is_some() {
        tracing::info!(job = %id, "job canceled");
    }
    // A job that ended before but whose end is not on disk yet: a repeated
    // cancel (its first client gave up waiting) answers once the write in
    // flight is done, writes the end again if that failed, and says so if
    // it fails again.
    let durable = match fin {
        Some(f) => s.persist_finished(f).await,
        None => s.end_durable(&id).await,
    };
    durable.map_err(|e| ApiError::Unavailable(e.to_string()))?;
    lookup_job(&s, &id, |j| axum::Json(j.view()))
}

/// The job's image. While it runs: finished units in place, the rest
/// transparent (alpha 0). With `x0`, `y0`, `x1`, `y1` (all four): only that
/// rectangle (half-open, inside the frame), e.g. the `rect` of a `unit`
/// event, so a live view fetches what changed instead of the whole image.
#[utoipa::path(get, path = "/v1/jobs/{id}/image", tag = "jobs",
    params(("id" = String, Path, description = "Job id"),
           ("format" = Option<String>, Query, description = "png (default, RGBA 8-bit sRGB), pfm (linear float RGB) or exr (linear float RGBA)"),
           ("x0" = Option<u32>, Query, description = "Left edge of a rectangle (inclusive)"),
           ("y0" = Option<u32>, Query, description = "Top edge of a rectangle (inclusive)"),
           ("x1" = Option<u32>, Query, description = "Right edge of a rectangle (exclusive)"),
           ("y1" = Option<u32>, Query, description = "Bottom edge of a rectangle (exclusive)")),
    responses((status = 200, description = "The image", content((Vec<u8> = "image/png"), (Vec<u8> = "image/x-portable-floatmap"), (Vec<u8> = "image/x-exr"))),
              (status = 400, body = crate::farm::protocol::ErrorBody),
              (status = 404, body = crate::farm::protocol::ErrorBody),
              (status = 503, description = "Its store could not give the stored image; retry", body = crate::farm::protocol::ErrorBody)),
    security(("client_token" = [])))]
pub async fn get_image(
    State(s): State<AppState>,
    PathId(id): PathId,
    RawQuery(q): RawQuery,
) -> ApiResult<Response> {
    let mut format = ImageFormat::Png;
    let mut edges: [Option<u32>; 4] = [None; 4];
    for (k, v) in query_pairs(&q)? {
        let edge = match k.as_str() {
            "format" => {
                format = ImageFormat::from_name(&v).ok_or_else(|| {
                    ApiError::BadRequest(format!(
                        "unknown format {:?}; use png, pfm or exr",
                        shown(&v)
                    ))
                })?;
                continue;
            }
            "x0" => 0,
            "y0" => 1,
            "x1" => 2,
            "y1" => 3,
            other => return Err(unknown_query(other)),
        };
        let n = v
            .parse::<u32>()
            .map_err(|_| ApiError::BadRequest(format!("{k} must be a pixel coordinate")))?;
        edges[edge] = Some(n);
    }
    let rect = match edges {
        [None, None, None, None] => None,
        [Some(x0), Some(y0), Some(x1), Some(y1)] => Some(Rect::new(x0, y0, x1, y1)),
        _ => {
            return Err(ApiError::BadRequest(
                "a rectangle needs all of x0, y0, x1 and y1".into(),
            ));
        }
    };
    // Large images wait their turn for memory. The copy and the encoding
    // run in a task of their own that holds the permit to the end: a
    // client that hangs up must not free it while they go on. The encoded
    // bytes then carry it until they are sent or dropped, which the send
    // deadline bounds for a client that does not read them.
    let s2 = s.clone();
    let work = tokio::spawn(async move {
        let mut memory = ImageMemory::default();
        if let Some(area) = image_area(&s2, &id, rect) {
            s2.hold_image_memory(&mut memory, area).await?;
        }
        let film = s2
            .film_region(&id, rect, &mut memory)
            .await?
            .ok_or_else(|| ApiError::NotFound(format!("no job {}", shown(&id))))?;
        s2.shrink_image_memory(&mut memory, u64::from(film.width) * u64::from(film.height));
        let bytes = tokio::task::spawn_blocking(move || encode(&film, format))
            .await
            .map_err(|e| ApiError::Unavailable(e.to_string()))?
            .map_err(ApiError::Unavailable)?;
        Ok::<_, ApiError>(bytes::Bytes::from_owner(Held {
            bytes,
            _memory: memory,
        }))
    });
    let bytes = work
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))??;
    Ok((
        [
            (header::CONTENT_TYPE, format.media_type()),
            (header::CACHE_CONTROL, "no-store"),
        ],
        bytes,
    )
        .into_response())
}

/// An encoded image with the memory permit it was made under, so the
/// permit goes when the last of its bytes does.
struct Held {
    bytes: Vec<u8>,
    _memory: ImageMemory,
}

impl AsRef<[u8]> for Held {
    fn as_ref(&self) -> &[u8] {
        &self.bytes
    }
}

/// Pixels an image request of job `id` will hold: `None` for a job that
/// does not exist or a rectangle outside its frame (answered with an
/// error, so they wait for no memory).
fn image_area(s: &Shared, id: &str, rect: Option<Rect>) -> Option<u64> {
    let (w, h, stored) = {
        let sched = s.sched();
        let j = sched.jobs.get(id)?;
        let stored = j.run.is_none() && j.final_film.is_none();
        (j.settings.width, j.settings.height, stored)
    };
    pixels_held(w, h, rect, stored)
}

/// Pixels a request for `rect` (or the whole `w` x `h` frame) holds: the
/// rectangle's, copied from a film in memory; the whole frame's when the
/// film is `stored` only, since it is decoded whole to be cut (a one-pixel
/// crop of a finished 8192² job decoded 4 GB without a permit).
fn pixels_held(w: u32, h: u32, rect: Option<Rect>, stored: bool) -> Option<u64> {
    let whole = Rect::new(0, 0, w, h);
    let r = rect.unwrap_or(whole);
    let held = if stored { whole } else { r };
    r.in_frame(w, h).then(|| held.area() as u64)
}

/// The scenes bundled with the server (`scenes/*.obj`), by name.
#[utoipa::path(get, path = "/v1/scenes", tag = "jobs",
    responses((status = 400, response = super::request::BadQuery),
              (status = 200, body = SceneList)),
    security(("client_token" = [])))]
pub async fn list_scenes() -> axum::Json<SceneList> {
    let scenes = crate::farm::scenes::BUNDLED
        .iter()
        .map(|(name, text)| BundledScene {
            name: (*name).to_string(),
            description: crate::farm::scenes::description(text),
            text: (*text).to_string(),
        })
        .collect();
    axum::Json(SceneList { scenes })
}

pub(super) fn event_job_id(e: &JobEvent) -> &str {
    match e {
        JobEvent::State { job } => &job.id,
        JobEvent::Progress { job_id, .. } | JobEvent::Unit { job_id, .. } => job_id,
    }
}

pub(super) fn sse_event(e: &JobEvent) -> Event {
    let data = serde_json::to_string(e).unwrap_or_else(|_| "{}".into());
    Event::default().event(e.kind()).data(data)
}

/// Server-sent events of one job: `state` (first, and on every change),
/// `progress`, and `unit` (with its rectangle). Ends after a terminal state,
/// and after the server's longest stream life (default 10 minutes): a
/// client that still wants events reconnects and starts from a fresh
/// `state`, so nothing is lost.
#[utoipa::path(get, path = "/v1/jobs/{id}/events", tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses((status = 400, response = super::request::BadQueryOrId),
              (status = 200, description = "A stream of events; each `data` is one JobEvent in JSON, and the event name is its `type`", content_type = "text/event-stream", body = JobEvent),
              (status = 404, body = crate::farm::protocol::ErrorBody)),
    security(("client_token" = [])))]
pub async fn job_events(
    State(s): State<AppState>,
    PathId(id): PathId,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    // Subscribe before the snapshot so nothing falls between them.
    let (rx, snapshot) = {
        let sc = s.sched();
        let rx = sc.events.subscribe();
        let job = sc
            .jobs
            .get(&id)
            .ok_or_else(|| ApiError::NotFound(format!("no job {}", shown(&id))))?
            .view();
        (rx, job)
    };
    let terminal = snapshot.state.is_terminal();
    let first = futures::stream::once(async move {
        Ok(sse_event(&JobEvent::State {
            job: Box::new(snapshot),
        }))
    });
    struct St {
        rx: broadcast::Receiver<Arc<JobEvent>>,
        stop: tokio::sync::watch::Receiver<bool>,
        id: String,
        done: bool,
        shared: AppState,
    }
    let st = St {
        rx,
        stop: s.shutdown.clone(),
        id,
        done: terminal,
        shared: s.clone(),
    };
    let rest = futures::stream::unfold(st, |mut st| async move {
        if st.done {
            return None;
        }
        loop {
            let got = tokio::select! {
                r = st.rx.recv() => Some(r),
                _ = st.stop.wait_for(|v| *v) => None,
            };
            match got? {
                Ok(e) if event_job_id(&e) == st.id => {
                    if let JobEvent::State { job } = &*e {
                        st.done = job.state.is_terminal();
                    }
                    let ev = sse_event(&e);
                    return Some((Ok(ev), st));
                }
                Ok(_) => continue,
                Err(broadcast::error::RecvError::Lagged(_)) => {
                    // Fell behind: resend the whole state instead.
                    let job = st.shared.sched().jobs.get(&st.id).map(|j| j.view())?;
                    st.done = job.state.is_terminal();
                    let ev = sse_event(&JobEvent::State { job: Box::new(job) });
                    return Some((Ok(ev), st));
                }
                Err(broadcast::error::RecvError::Closed) => return None,
            }
        }
    });
    // A stream of a job that never ends must end some time too.
    let events = first
        .chain(rest)
        .take_until(tokio::time::sleep(s.cfg.events_max));
    Ok(Sse::new(events).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

#[cfg(test)]
mod tests {
    use super::pixels_held;
    use crate::render::Rect;

    const SMALL_SCENE: &str = "camera 0 1 5  0 1 0  0 1 0  45\nresolution 8 8\n\
                               material white diffuse 0.8 0.8 0.8\nplane 0 0 0  0 1 0  white\n";

    /// A coordinator's state and router without a socket, in `dir`, the
    /// body of a job request for a small scene, and the shutdown sender
    /// (kept for the test's life: dropped, it would read as a shutdown).
    async fn app_and_job(
        dir: &std::path::Path,
    ) -> (
        crate::farm::coordinator::AppState,
        axum::Router,
        String,
        tokio::sync::watch::Sender<bool>,
    ) {
        let cfg = crate::farm::coordinator::CoordinatorConfig::new(dir);
        let (s, stop, _) = crate::farm::coordinator::open_state(cfg)
            .await
            .expect("state");
        let app = crate::farm::coordinator::api::router(s.clone());
        let body = serde_json::json!({ "scene": SMALL_SCENE }).to_string();
        (s, app, body, stop)
    }

    /// A chunked submission is charged 1 MiB first and grows into what is
    /// free at that moment: double what it holds, else what it needs, else
    /// it is answered 503 `busy` at once (it waited for its whole limit
    /// before, holding every other submission off while it arrived). What
    /// it holds after the read is exactly its size.
    #[tokio::test]
    async fn a_chunked_submission_grows_only_into_free_memory() {
        use axum::body::Body;
        use axum::http::{Request, StatusCode};
        use tower::ServiceExt;

        let dir = tempfile::tempdir().expect("tempdir");
        let mut cfg = crate::farm::coordinator::CoordinatorConfig::new(dir.path());
        // A scene budget of 2 MiB.
        cfg.max_scene_bytes = 1 << 20;
        let (s, _stop, _) = crate::farm::coordinator::open_state(cfg)
            .await
            .expect("state");
        let app = crate::farm::coordinator::api::router(s.clone());
        let budget = s.scene_bytes.available_permits();
        assert_eq!(budget, 2 << 20);
        // A job request padded with whitespace to `len` bytes, in 64 KiB
        // chunks.
        let submit = |len: usize| {
            let mut body = serde_json::json!({ "scene": SMALL_SCENE }).to_string();
            body.push_str(&" ".repeat(len - body.len()));
            let chunks: Vec<Result<bytes::Bytes, std::io::Error>> = body
                .as_bytes()
                .chunks(64 << 10)
                .map(|c| Ok(bytes::Bytes::copy_from_slice(c)))
                .collect();
            let req = Request::post("/v1/jobs")
                .header("content-type", "application/json")
                .body(Body::from_stream(futures::stream::iter(chunks)))
                .expect("request");
            // Each is answered at once: none waits for the budget.
            let answer =
                tokio::time::timeout(std::time::Duration::from_secs(10), app.clone().oneshot(req));
            async move { answer.await.expect("answered at once").expect("answer") }
        };
        let hold = |bytes: u32| {
            s.scene_bytes
                .clone()
                .try_acquire_many_owned(bytes)
                .expect("free")
        };
        let big = 3 << 19; // 1.5 MiB

        // Free: it doubles to the whole budget.
        assert_eq!(submit(big).await.status(), StatusCode::CREATED);
        assert_eq!(s.scene_bytes.available_permits(), budget, "all given back");
        // 0.4 MiB held: the double is not free, what it needs is.
        let held = hold(400 << 10);
        assert_eq!(submit(big).await.status(), StatusCode::CREATED);
        // 0.75 MiB held: neither is.
        drop(held);
        let held = hold(3 << 18);
        let r = submit(big).await;
        assert_eq!(r.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert_eq!(
            r.headers().get("retry-after").map(|v| v.as_bytes()),
            Some(&b"1"[..])
        );
        let body = axum::body::to_bytes(r.into_body(), 1 << 20)
            .await
            .expect("body");
        let e: crate::farm::protocol::ErrorBody = serde_json::from_slice(&body).expect("error");
        assert_eq!(e.error, "busy");
        assert!(e.detail.contains("Content-Length"), "{}", e.detail);
        // Below its first charge it is taken meanwhile.
        assert_eq!(submit(1 << 19).await.status(), StatusCode::CREATED);
        drop(held);
        assert_eq!(s.scene_bytes.available_permits(), budget);
    }

    /// What a body without a declared length holds once read is what it
    /// takes, not the doubled charge it grew by.
    #[tokio::test]
    async fn a_chunked_body_holds_its_size_once_read() {
        use axum::body::Body;
        let sem = std::sync::Arc::new(tokio::sync::Semaphore::new(4 << 20));
        let budget = super::Budget {
            sem: &sem,
            unit: 1,
            cap: 4 << 20,
        };
        let chunks: Vec<Result<bytes::Bytes, std::io::Error>> = (0..24)
            .map(|_| Ok(bytes::Bytes::from(vec![b' '; 64 << 10])))
            .collect();
        let body = Body::from_stream(futures::stream::iter(chunks));
        let (bytes, held) = super::read_body_in_budget(body, 8 << 20, budget)
            .await
            .expect("read");
        assert_eq!(bytes.len(), 24 * (64 << 10));
        assert_eq!(held.num_permits(), bytes.len());
        assert_eq!(sem.available_permits(), (4 << 20) - bytes.len());
    }

    /// A submission whose request is dropped (its client hung up) after
    /// its row committed is still queued, and its key's retry is answered
    /// with it: the job stayed on disk only, and every retry met the
    /// key's unique index, a 503, until a restart.
    #[tokio::test]
    async fn a_submission_dropped_once_stored_is_still_queued() {
        use axum::body::Body;
        use axum::http::{Request, StatusCode};
        use std::future::Future;
        use std::task::Poll;
        use tower::ServiceExt;

        let dir = tempfile::tempdir().expect("tempdir");
        let (s, app, body, _stop) = app_and_job(dir.path()).await;
        let submit = |key: &str| {
            let req = Request::post("/v1/jobs")
                .header("content-type", "application/json")
                .header("idempotency-key", key)
                .body(Body::from(body.clone()))
                .expect("request");
            app.clone().oneshot(req)
        };
        // Polled by hand, so nothing runs between the row's commit and the
        // drop: the handler is dropped where hyper drops it.
        let mut dropped = None;
        for attempt in 0..20 {
            let key = format!("k{attempt}");
            let mut handler = Box::pin(submit(&key));
            let stored = loop {
                let polled =
                    std::future::poll_fn(|cx| Poll::Ready(handler.as_mut().poll(cx))).await;
                if polled.is_ready() {
                    break false;
                }
                tokio::time::sleep(std::time::Duration::from_millis(1)).await;
                let rows = s.store.load().expect("load");
                if rows
                    .iter()
                    .any(|j| j.row.idempotency_key.as_deref() == Some(&key))
                {
                    break true;
                }
            };
            if stored {
                drop(handler);
                dropped = Some(key);
                break;
            }
        }
        let key = dropped.expect("the handler ended before its row was seen, 20 times");
        let retry = submit(&key).await.expect("retry");
        assert_eq!(
            retry.status(),
            StatusCode::OK,
            "the retry gets the stored job"
        );
        let bytes = axum::body::to_bytes(retry.into_body(), 1 << 20)
            .await
            .expect("body");
        let job: crate::farm::protocol::Job = serde_json::from_slice(&bytes).expect("job");
        assert!(s.sched().jobs.contains_key(&job.id), "queued");
    }

    /// The ends of jobs finished together (by one result batch) are all
    /// written though the caller goes away after its first await: they
    /// were written one after another, so a worker that hung up during the
    /// first write left the others ended in memory, never written, and in
    /// no list of writes to retry.
    #[tokio::test]
    async fn every_job_end_is_written_though_the_caller_goes_away() {
        use axum::body::Body;
        use axum::http::Request;
        use std::future::Future;
        use std::task::Poll;
        use tower::ServiceExt;

        let dir = tempfile::tempdir().expect("tempdir");
        let (s, app, body, _stop) = app_and_job(dir.path()).await;
        let mut ids = Vec::new();
        for _ in 0..3 {
            let req = Request::post("/v1/jobs")
                .header("content-type", "application/json")
                .body(Body::from(body.clone()))
                .expect("request");
            let r = app.clone().oneshot(req).await.expect("submit");
            let bytes = axum::body::to_bytes(r.into_body(), 1 << 20)
                .await
                .expect("body");
            let job: crate::farm::protocol::Job = serde_json::from_slice(&bytes).expect("job");
            ids.push(job.id);
        }
        let ends: Vec<_> = ids
            .iter()
            .map(|id| s.sched().cancel(id).expect("queued"))
            .collect();
        let mut persist = Box::pin(s.persist_all(ends));
        let polled = std::future::poll_fn(|cx| Poll::Ready(persist.as_mut().poll(cx))).await;
        assert!(polled.is_pending(), "the writes were not awaited");
        drop(persist);
        s.drain_persists(std::time::Duration::from_secs(10)).await;
        let rows = s.store.load().expect("load");
        for id in &ids {
            let row = rows.iter().find(|j| &j.row.id == id).expect("stored");
            assert_eq!(row.row.state, "canceled", "{id}");
        }
    }

    /// Scenes are parsed within a budget of bytes (two of the largest at
    /// once): parsing holds about 15 times its text, and every submission
    /// parsed at once. A submission waits while the budget is spent, and
    /// goes on once it is given back.
    #[tokio::test]
    async fn scenes_are_parsed_within_a_budget_of_bytes() {
        use axum::body::Body;
        use axum::http::{Request, StatusCode};
        use tower::ServiceExt;

        let dir = tempfile::tempdir().expect("tempdir");
        let (s, app, body, _stop) = app_and_job(dir.path()).await;
        let budget = crate::farm::coordinator::scene_budget(&s.cfg);
        assert_eq!(budget as usize, 2 * s.cfg.max_scene_bytes);
        let scene_len = SMALL_SCENE.len() as u32;
        let req = Request::post("/v1/jobs")
            .header("content-type", "application/json")
            .body(Body::from(body))
            .expect("request");
        // All but fewer bytes than the scene has are taken.
        let held = s
            .scene_bytes
            .acquire_many(budget - scene_len + 1)
            .await
            .expect("permits");
        let mut submit = Box::pin(app.oneshot(req));
        let waited =
            tokio::time::timeout(std::time::Duration::from_millis(300), submit.as_mut()).await;
        assert!(waited.is_err(), "parsed beyond the budget");
        drop(held);
        let r = submit.await.expect("response");
        assert_eq!(r.status(), StatusCode::CREATED);
    }

    /// Submissions in flight of one new scene reserve its bytes once, as
    /// queued jobs of one scene hold them once; another scene past the
    /// bound waits, and the place is given back when they are dropped.
    #[tokio::test]
    async fn submissions_in_flight_of_one_scene_reserve_it_once() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (s, _app, _body, _stop) = app_and_job(dir.path()).await;
        let bound = s.cfg.max_open_scene_bytes;
        let size = (bound / 3 * 2) as usize;
        let a = super::check_room_and_take_seq(&s, 1, "scene-a", size).expect("first");
        let b = super::check_room_and_take_seq(&s, 1, "scene-a", size).expect("same scene");
        let c = super::check_room_and_take_seq(&s, 1, "scene-b", size).map(|_| ());
        assert!(matches!(c, Err(super::ApiError::QueueFull(_))), "{c:?}");
        drop((a, b));
        assert!(s.sched().reserved_scenes.is_empty());
        super::check_room_and_take_seq(&s, 1, "scene-b", size).expect("room again");
    }

    #[test]
    fn a_crop_of_a_stored_film_holds_the_whole_frame() {
        let crop = Some(Rect::new(0, 0, 1, 1));
        assert_eq!(pixels_held(8192, 4096, crop, false), Some(1));
        assert_eq!(pixels_held(8192, 4096, crop, true), Some(8192 * 4096));
        assert_eq!(pixels_held(64, 32, None, false), Some(64 * 32));
        assert_eq!(pixels_held(64, 32, None, true), Some(64 * 32));
        // Outside the frame: an error, which waits for no memory.
        assert_eq!(
            pixels_held(64, 32, Some(Rect::new(0, 0, 65, 1)), true),
            None
        );
    }
}
