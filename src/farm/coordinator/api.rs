//! The HTTP router and its handlers. Bodies are read and parsed by hand so
//! every rejection, including a malformed or oversized body, is an
//! [`ApiError`] with the JSON error shape.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::{FromRequestParts, Path, RawQuery, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use futures::{Stream, StreamExt};
use serde::de::DeserializeOwned;
use tokio::sync::broadcast;
use tower_http::trace::TraceLayer;
use tracing::Instrument;

use super::error::ApiError;
use super::scheduler::{JobEntry, MergeOutcome, NewJob, ResultTarget, Scheduler, new_id, now_ms};
use super::{AppState, Shared};
use crate::farm::metrics::Gauges;
use crate::farm::protocol::{
    BatchItemReply, BatchItemStatus, BundledScene, FailureReport, Health, IDEMPOTENCY_HEADER, Job,
    JobEvent, JobList, JobState, Lease, LeaseBatch, LeaseBatchRequest, LeaseRequest, MAX_BATCH,
    MAX_BATCH_BYTES, RESULT_BATCH_MEDIA_TYPE, RegisterWorker, Registered, ResultBatchReply,
    ResultReply, ResultStatus, SceneList, SubmitJob, WorkerList, WorkerState, decode_result_batch,
};
use crate::farm::scene_io;
use crate::farm::store::{JobRow, Op};
use crate::render::output::{ImageFormat, encode};
use crate::render::{Film, Rect, SettingsOverrides, TileBuffer};

type ApiResult<T> = Result<T, ApiError>;

/// Builds the whole API on `state`.
pub fn router(state: AppState) -> Router {
    let body_limit = job_body_limit(state.cfg.max_scene_bytes) + (1 << 20);
    let client = Router::new()
        .route("/v1/jobs", post(create_job).get(list_jobs))
        .route("/v1/jobs/{id}", get(get_job).delete(cancel_job))
        .route("/v1/jobs/{id}/image", get(get_image))
        .route("/v1/jobs/{id}/events", get(job_events))
        .route("/v1/scenes", get(list_scenes))
        .route("/v1/workers", get(list_workers))
        .route("/metrics", get(metrics))
        .route_layer(middleware::from_fn_with_state(state.clone(), client_auth));
    let worker = Router::new()
        .route("/v1/worker/register", post(register))
        .route("/v1/worker/lease", post(lease))
        .route("/v1/worker/leases", post(lease_batch))
        .route("/v1/worker/results", post(submit_results))
        .route("/v1/worker/scenes/{hash}", get(get_scene))
        .route("/v1/worker/leases/{id}/heartbeat", post(heartbeat))
        .route("/v1/worker/leases/{id}/result", put(submit_result))
        .route("/v1/worker/leases/{id}/failure", post(report_failure))
        .route("/v1/worker/leases/{id}", axum::routing::delete(release))
        .route_layer(middleware::from_fn_with_state(state.clone(), worker_auth));
    Router::new()
        .route("/", get(super::dashboard::index))
        .route("/dashboard/app.js", get(super::dashboard::script))
        .route("/dashboard/app.css", get(super::dashboard::style))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/v1/openapi.yaml", get(openapi_yaml))
        .merge(client)
        .merge(worker)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        // Handlers read bodies themselves, with their own limits.
        .layer(axum::extract::DefaultBodyLimit::max(body_limit))
        .layer(middleware::from_fn_with_state(state.clone(), body_deadline))
        // One span per request: method and path only (never headers, so
        // never a token; never the query).
        .layer(
            TraceLayer::new_for_http().make_span_with(|req: &Request| {
                tracing::info_span!("request", method = %req.method(), path = %req.uri().path())
            }),
        )
        .with_state(state)
}

async fn not_found() -> ApiError {
    ApiError::NotFound("no such endpoint".into())
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}

// ---------------------------------------------------------------- auth

fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// Constant-time in the token: both sides are hashed to fixed length and
/// `blake3::Hash` compares in constant time.
fn token_matches(expected: &Option<String>, headers: &HeaderMap) -> bool {
    match expected {
        None => true,
        Some(want) => bearer(headers)
            .is_some_and(|got| blake3::hash(got.as_bytes()) == blake3::hash(want.as_bytes())),
    }
}

async fn client_auth(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if !token_matches(&s.cfg.client_token, req.headers()) {
        return ApiError::Unauthorized.into_response();
    }
    next.run(req).await
}

async fn worker_auth(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if !token_matches(&s.cfg.worker_token, req.headers()) {
        return ApiError::Unauthorized.into_response();
    }
    next.run(req).await
}

// ---------------------------------------------------------------- paths

/// The one `{id}` (or `{hash}`) of a path. axum's own `Path` answers a bad
/// one (`%ff`, not UTF-8) in plain text; this answers like every other
/// error.
pub struct PathId(pub String);

impl<S: Send + Sync> FromRequestParts<S> for PathId {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, Self::Rejection> {
        match Path::<String>::from_request_parts(parts, state).await {
            Ok(Path(id)) => Ok(PathId(id)),
            Err(e) => Err(ApiError::BadRequest(e.body_text())),
        }
    }
}

// ---------------------------------------------------------------- bodies

/// Reads a whole body of at most `limit` bytes. A declared length over the
/// limit is refused before a byte of it is read, and a chunked body stops
/// being read at the limit: either way hyper then closes the connection
/// rather than drain the rest.
async fn read_body(body: Body, limit: usize) -> ApiResult<Bytes> {
    let too_large = || ApiError::TooLarge(format!("body larger than {limit} bytes"));
    if http_body::Body::size_hint(&body).lower() > limit as u64 {
        return Err(too_large());
    }
    axum::body::to_bytes(body, limit).await.map_err(|e| {
        let e = e.into_inner();
        let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(&*e);
        while let Some(c) = cause {
            if c.is::<http_body_util::LengthLimitError>() {
                return too_large();
            }
            if c.is::<BodyTimeout>() {
                return ApiError::Timeout(c.to_string());
            }
            cause = c.source();
        }
        ApiError::BadRequest(format!("could not read body: {e}"))
    })
}

/// The error a body past its deadline ends with.
#[derive(Debug, thiserror::Error)]
#[error("the request body did not arrive within {0:?}")]
struct BodyTimeout(Duration);

/// A request body that fails with [`BodyTimeout`] once its deadline has
/// passed, however the bytes trickle in.
struct DeadlineBody {
    inner: Body,
    deadline: tokio::time::Instant,
    timeout: Duration,
    // Made on the first read, so a body never read costs no timer.
    sleep: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
}

impl http_body::Body for DeadlineBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Bytes>, axum::Error>>> {
        use std::future::Future;
        let this = &mut *self;
        // Bytes already here win over the deadline.
        if let std::task::Poll::Ready(f) = std::pin::Pin::new(&mut this.inner).poll_frame(cx) {
            return std::task::Poll::Ready(f);
        }
        let deadline = this.deadline;
        let sleep = this
            .sleep
            .get_or_insert_with(|| Box::pin(tokio::time::sleep_until(deadline)));
        match sleep.as_mut().poll(cx) {
            std::task::Poll::Ready(()) => {
                std::task::Poll::Ready(Some(Err(axum::Error::new(BodyTimeout(this.timeout)))))
            }
            std::task::Poll::Pending => std::task::Poll::Pending,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Gives every request body the server's body deadline, counted from the
/// end of its headers.
async fn body_deadline(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if http_body::Body::is_end_stream(req.body()) {
        return next.run(req).await;
    }
    let timeout = s.cfg.body_timeout;
    let deadline = tokio::time::Instant::now() + timeout;
    let req = req.map(|inner| {
        Body::new(DeadlineBody {
            inner,
            deadline,
            timeout,
            sleep: None,
        })
    });
    next.run(req).await
}

/// The largest job submission read: a scene of `max_scene_bytes` as a JSON
/// string, where `\uXXXX` escapes (Python's default for non-ASCII text)
/// make up to three bytes of every byte of text, plus the other fields.
pub fn job_body_limit(max_scene_bytes: usize) -> usize {
    max_scene_bytes.saturating_mul(3).saturating_add(64 << 10)
}

/// A body said to be JSON: `application/json` or a `+json` type, any
/// parameters; none said is taken as JSON.
fn require_json(headers: &HeaderMap) -> ApiResult<()> {
    let Some(v) = headers.get(header::CONTENT_TYPE) else {
        return Ok(());
    };
    let text = v.to_str().unwrap_or("");
    let essence = text
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    let json = essence == "application/json"
        || essence
            .strip_prefix("application/")
            .is_some_and(|sub| sub.ends_with("+json") && sub.len() > "+json".len());
    if json {
        Ok(())
    } else {
        Err(ApiError::UnsupportedMedia(format!(
            "expected application/json, got {}",
            text.escape_debug()
        )))
    }
}

fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> ApiResult<T> {
    serde_json::from_slice(bytes).map_err(|e| ApiError::BadRequest(format!("invalid JSON: {e}")))
}

async fn json_body<T: DeserializeOwned>(headers: &HeaderMap, body: Body) -> ApiResult<T> {
    require_json(headers)?;
    let bytes = read_body(body, 1 << 20).await?;
    parse_json(&bytes)
}

/// `key=value&...` into pairs, keys and values percent-decoded as HTML
/// forms encode them (`%35` is `5`, `+` a space).
fn query_pairs(q: &Option<String>) -> Vec<(String, String)> {
    let Some(q) = q else { return Vec::new() };
    form_urlencoded::parse(q.as_bytes())
        .map(|(k, v)| (k.into_owned(), v.into_owned()))
        .collect()
}

fn lookup_job<T>(s: &Shared, id: &str, f: impl FnOnce(&JobEntry) -> T) -> ApiResult<T> {
    s.sched()
        .jobs
        .get(id)
        .map(f)
        .ok_or_else(|| ApiError::NotFound(format!("no job {id}")))
}

/// A JSON answer serialised into a `Vec` of about the right size. axum's
/// `Json` writes through a `BytesMut` writer that starts at 128 bytes and
/// checks its capacity on every piece; the lease and result replies of the
/// worker's hot path carry kilobytes of JSON per request.
fn json_sized<T: serde::Serialize>(v: &T, size_hint: usize) -> Response {
    let mut buf = Vec::with_capacity(size_hint);
    match serde_json::to_writer(&mut buf, v) {
        Ok(()) => (
            [(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            )],
            buf,
        )
            .into_response(),
        Err(e) => {
            ApiError::Unavailable(format!("could not encode the answer: {e}")).into_response()
        }
    }
}

/// Room for one lease's JSON (about 450 bytes with a 64-character scene
/// hash; a guess only sizes the first allocation).
const LEASE_JSON_BYTES: usize = 512;

fn job_response(status: StatusCode, job: Job) -> Response {
    let loc = format!("/v1/jobs/{}", job.id);
    let mut r = (status, axum::Json(job)).into_response();
    if let Ok(v) = HeaderValue::from_str(&loc) {
        r.headers_mut().insert(header::LOCATION, v);
    }
    r
}

// ---------------------------------------------------------------- health

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "health",
    responses((status = 200, description = "The process is up", body = Health)))]
pub async fn healthz() -> axum::Json<Health> {
    axum::Json(Health {
        status: "ok".into(),
    })
}

/// Readiness: the database is usable.
#[utoipa::path(get, path = "/readyz", tag = "health",
    responses((status = 200, description = "Ready", body = Health),
              (status = 503, description = "The database is not usable", body = crate::farm::protocol::ErrorBody)))]
pub async fn readyz(State(s): State<AppState>) -> ApiResult<axum::Json<Health>> {
    let s2 = s.clone();
    tokio::task::spawn_blocking(move || s2.store.ping())
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))?
        .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    Ok(axum::Json(Health {
        status: "ready".into(),
    }))
}

/// This API's OpenAPI document.
#[utoipa::path(get, path = "/v1/openapi.yaml", tag = "health",
    responses((status = 200, description = "OpenAPI 3.1 document (a YAML mapping)", content_type = "application/yaml", body = Object)))]
pub async fn openapi_yaml() -> Response {
    match super::openapi::yaml() {
        Ok(y) => ([(header::CONTENT_TYPE, "application/yaml")], y).into_response(),
        Err(e) => ApiError::Unavailable(e).into_response(),
    }
}

// ---------------------------------------------------------------- jobs

/// Submit a job.
///
/// The scene text is parsed and validated, the settings resolved against
/// the scene's defaults and the server's limits. With an `Idempotency-Key`
/// header a retried identical request returns the job it created (200).
#[utoipa::path(post, path = "/v1/jobs", tag = "jobs",
    request_body = SubmitJob,
    params(("Idempotency-Key" = Option<String>, Header, description = "Makes retries safe")),
    responses(
        (status = 201, description = "Accepted", body = Job,
         headers(("Location" = String, description = "The job's URL"))),
        (status = 200, description = "Same Idempotency-Key and body as an earlier request: that job", body = Job),
        (status = 400, description = "Malformed body", body = crate::farm::protocol::ErrorBody),
        (status = 409, description = "Idempotency-Key reused with a different body", body = crate::farm::protocol::ErrorBody),
        (status = 413, description = "Scene or body too large", body = crate::farm::protocol::ErrorBody),
        (status = 415, description = "Not JSON", body = crate::farm::protocol::ErrorBody),
        (status = 422, description = "Invalid scene (with line) or settings", body = crate::farm::protocol::ErrorBody),
    ),
    security(("client_token" = [])))]
pub async fn create_job(
    State(s): State<AppState>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    require_json(&headers)?;
    let bytes = read_body(body, job_body_limit(s.cfg.max_scene_bytes)).await?;
    let key = match headers.get(IDEMPOTENCY_HEADER) {
        None => None,
        Some(v) => match v.to_str() {
            Ok(k) if !k.is_empty() && k.len() <= 200 => Some(k.to_string()),
            _ => {
                return Err(ApiError::BadRequest(
                    "Idempotency-Key must be 1..=200 visible ASCII characters".into(),
                ));
            }
        },
    };
    let request_hash = scene_io::hash_bytes(&bytes);
    // Retries racing each other wait here for the first to be queued, and
    // are then answered with its job.
    let _one_at_a_time = match &key {
        Some(k) => Some(s.submitting.lock(k).await),
        None => None,
    };
    if let Some(k) = &key
        && let Some(r) = idempotent_replay(&s, k, &request_hash)
    {
        return r;
    }

    // Settings are checked on their own so an unknown one is named as such.
    let mut value: serde_json::Value = parse_json(&bytes)?;
    let Some(obj) = value.as_object_mut() else {
        return Err(ApiError::BadRequest("body must be a JSON object".into()));
    };
    let overrides: SettingsOverrides = match obj.remove("settings") {
        None | Some(serde_json::Value::Null) => SettingsOverrides::default(),
        Some(v) => serde_json::from_value(v)
            .map_err(|e| ApiError::InvalidSettings(format!("settings: {e}")))?,
    };
    let submit: SubmitJob = serde_json::from_value(value)
        .map_err(|e| ApiError::BadRequest(format!("invalid job: {e}")))?;
    if submit.scene.len() > s.cfg.max_scene_bytes {
        return Err(ApiError::TooLarge(format!(
            "scene is {} bytes; the limit is {}",
            submit.scene.len(),
            s.cfg.max_scene_bytes
        )));
    }
    let name = submit.name.unwrap_or_default();
    if name.len() > 1000 {
        return Err(ApiError::BadRequest("name longer than 1000 bytes".into()));
    }

    let scene_text = submit.scene;
    let (desc, scene_json) = tokio::task::spawn_blocking(move || {
        let desc = scene_io::parse_scene(&scene_text)?;
        scene_io::build_scene(&desc)?;
        let json = scene_io::canonical_json(&desc);
        Ok::<_, scene_io::SceneProblem>((desc, json))
    })
    .await
    .map_err(|e| ApiError::Unavailable(e.to_string()))?
    .map_err(|p| ApiError::InvalidScene {
        detail: p.message,
        line: p.line,
    })?;
    let settings = overrides
        .resolve(&desc.defaults, &s.cfg.limits)
        .map_err(|e| ApiError::InvalidSettings(e.to_string()))?;
    let units = super::scheduler::Layout::count(&settings);
    if units > s.cfg.max_units {
        return Err(ApiError::InvalidSettings(format!(
            "{units} work units exceed the limit of {}; raise tile or samples_per_pass",
            s.cfg.max_units
        )));
    }
    let scene_hash = scene_io::hash_bytes(&scene_json);
    let scene_json = Arc::new(scene_json);
    let id = new_id("job_");
    let created_ms = now_ms();
    let seq = {
        let mut sc = s.sched();
        let seq = sc.next_seq;
        sc.next_seq += 1;
        seq
    };
    let settings_json =
        serde_json::to_string(&settings).map_err(|e| ApiError::Unavailable(e.to_string()))?;
    let row = JobRow {
        id: id.clone(),
        seq,
        name: name.clone(),
        priority: submit.priority,
        scene_hash: scene_hash.clone(),
        settings_json,
        state: JobState::Queued.name().into(),
        created_ms,
        started_ms: None,
        finished_ms: None,
        error: None,
        idempotency_key: key.clone(),
        request_hash: Some(request_hash.clone()),
        non_finite_json: None,
    };
    let ops = vec![
        Op::Scene {
            hash: scene_hash.clone(),
            json: scene_json.clone(),
        },
        Op::Job(Box::new(row)),
    ];
    if let Err(e) = s.store.write(ops).await {
        // Lost a race on the same Idempotency-Key: answer with the winner.
        if let Some(k) = &key
            && let Some(r) = idempotent_replay(&s, k, &request_hash)
        {
            return r;
        }
        return Err(ApiError::Unavailable(e.to_string()));
    }
    let job = JobEntry::new(NewJob {
        id: id.clone(),
        seq,
        name,
        priority: submit.priority,
        scene_hash,
        scene_json,
        settings,
        created_ms,
        idempotency_key: key,
        request_hash: Some(request_hash),
    });
    let view = job.view();
    s.sched().add_job(job);
    tracing::info!(job = %id, units, "job accepted");
    Ok(job_response(StatusCode::CREATED, view))
}

fn idempotent_replay(s: &Shared, key: &str, request_hash: &str) -> Option<ApiResult<Response>> {
    let sc = s.sched();
    let id = sc.idempotency.get(key)?;
    let job = sc.jobs.get(id)?;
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
    for (k, v) in query_pairs(&q) {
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
                state = Some(
                    JobState::from_name(&v)
                        .ok_or_else(|| ApiError::BadRequest(format!("unknown state {v}")))?,
                );
            }
            other => return Err(ApiError::BadRequest(format!("unknown parameter {other}"))),
        }
    }
    let sc = s.sched();
    let mut jobs: Vec<&JobEntry> = sc
        .jobs
        .values()
        .filter(|j| j.seq < before && state.is_none_or(|st| j.state == st))
        .collect();
    jobs.sort_by_key(|j| std::cmp::Reverse(j.seq));
    let more = jobs.len() > limit;
    jobs.truncate(limit);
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
    responses((status = 200, body = Job),
              (status = 404, body = crate::farm::protocol::ErrorBody)),
    security(("client_token" = [])))]
pub async fn get_job(State(s): State<AppState>, PathId(id): PathId) -> ApiResult<axum::Json<Job>> {
    lookup_job(&s, &id, |j| axum::Json(j.view()))
}

/// Cancel a job (idempotent; a finished job is returned unchanged).
#[utoipa::path(delete, path = "/v1/jobs/{id}", tag = "jobs",
    params(("id" = String, Path, description = "Job id")),
    responses((status = 200, description = "The job, now canceled (or already ended)", body = Job),
              (status = 404, body = crate::farm::protocol::ErrorBody)),
    security(("client_token" = [])))]
pub async fn cancel_job(
    State(s): State<AppState>,
    PathId(id): PathId,
) -> ApiResult<axum::Json<Job>> {
    let fin = {
        let mut sc = s.sched();
        if !sc.jobs.contains_key(&id) {
            return Err(ApiError::NotFound(format!("no job {id}")));
        }
        sc.cancel(&id)
    };
    if fin.is_some() {
        tracing::info!(job = %id, "job canceled");
    }
    // A job that ended before but whose end is not on disk yet (its write
    // failed): a repeated cancel writes it again, and says so if it fails.
    if let Some(f) = fin.or_else(|| s.unpersisted(&id)) {
        s.persist_finished(f)
            .await
            .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    }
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
              (status = 404, body = crate::farm::protocol::ErrorBody)),
    security(("client_token" = [])))]
pub async fn get_image(
    State(s): State<AppState>,
    PathId(id): PathId,
    RawQuery(q): RawQuery,
) -> ApiResult<Response> {
    let mut format = ImageFormat::Png;
    let mut edges: [Option<u32>; 4] = [None; 4];
    for (k, v) in query_pairs(&q) {
        let edge = match k.as_str() {
            "format" => {
                format = ImageFormat::from_name(&v).ok_or_else(|| {
                    ApiError::BadRequest(format!("unknown format {v}; use png, pfm or exr"))
                })?;
                continue;
            }
            "x0" => 0,
            "y0" => 1,
            "x1" => 2,
            "y1" => 3,
            other => return Err(ApiError::BadRequest(format!("unknown parameter {other}"))),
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
    let film = s
        .film_region(&id, rect)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no job {id}")))?;
    let bytes = tokio::task::spawn_blocking(move || encode(&film, format))
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))?
        .map_err(ApiError::Unavailable)?;
    Ok((
        [
            (header::CONTENT_TYPE, format.media_type()),
            (header::CACHE_CONTROL, "no-store"),
        ],
        bytes,
    )
        .into_response())
}

/// The scenes bundled with the server (`scenes/*.obj`), by name.
#[utoipa::path(get, path = "/v1/scenes", tag = "jobs",
    responses((status = 200, body = SceneList)),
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

/// The workers seen in the last hour: state, current units, throughput.
#[utoipa::path(get, path = "/v1/workers", tag = "jobs",
    responses((status = 200, body = WorkerList)),
    security(("client_token" = [])))]
pub async fn list_workers(State(s): State<AppState>) -> axum::Json<WorkerList> {
    let workers = s
        .sched()
        .worker_views(Instant::now(), s.cfg.offline_after());
    axum::Json(WorkerList { workers })
}

/// Prometheus metrics (text format 0.0.4). Protected by the client
/// (operator) token.
#[utoipa::path(get, path = "/metrics", tag = "health",
    responses((status = 200, description = "Prometheus text exposition", content_type = "text/plain", body = String)),
    security(("client_token" = [])))]
pub async fn metrics(State(s): State<AppState>) -> Response {
    let gauges = {
        let sc = s.sched();
        let views = sc.worker_views(Instant::now(), s.cfg.offline_after());
        let workers = [
            (WorkerState::Idle, "idle"),
            (WorkerState::Rendering, "rendering"),
            (WorkerState::Offline, "offline"),
        ]
        .into_iter()
        .map(|(st, name)| (name, views.iter().filter(|w| w.state == st).count() as u64))
        .collect();
        Gauges {
            jobs: sc.job_counts(),
            workers,
            live_leases: sc.live_leases() as u64,
        }
    };
    let s2 = s.clone();
    let db_ok = tokio::task::spawn_blocking(move || s2.store.ping().is_ok())
        .await
        .unwrap_or(false);
    let text = s.metrics.render(&gauges, db_ok, &s.store.db_write);
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response()
}

fn event_job_id(e: &JobEvent) -> &str {
    match e {
        JobEvent::State { job } => &job.id,
        JobEvent::Progress { job_id, .. } | JobEvent::Unit { job_id, .. } => job_id,
    }
}

fn sse_event(e: &JobEvent) -> Event {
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
    responses((status = 200, description = "A stream of events; each `data` is one JobEvent in JSON, and the event name is its `type`", content_type = "text/event-stream", body = JobEvent),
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
            .ok_or_else(|| ApiError::NotFound(format!("no job {id}")))?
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

// ---------------------------------------------------------------- workers

/// Register a worker; the answer fixes the lease timings it must follow.
#[utoipa::path(post, path = "/v1/worker/register", tag = "worker",
    request_body = RegisterWorker,
    responses((status = 200, body = Registered),
              (status = 400, body = crate::farm::protocol::ErrorBody),
              (status = 409, description = "The worker's renderer differs from the coordinator's",
               body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn register(
    State(s): State<AppState>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<axum::Json<Registered>> {
    let req: RegisterWorker = json_body(&headers, body).await?;
    let name: String = req.name.chars().take(200).collect();
    let ours = crate::render::version::renderer_id();
    if req.renderer != ours {
        let theirs: String = req.renderer.chars().take(200).collect();
        // Workers from before renderer ids ask again every 2 s forever: one
        // line a minute, with how many were refused since the last.
        static REFUSED: std::sync::Mutex<(Option<Instant>, u64)> = std::sync::Mutex::new((None, 0));
        let mut r = REFUSED.lock().unwrap_or_else(|p| p.into_inner());
        r.1 += 1;
        if r.0.is_none_or(|t| t.elapsed() >= Duration::from_secs(60)) {
            tracing::warn!(%name, worker_renderer = %theirs, renderer = %ours,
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
    let slots = req.slots.clamp(1, 4096);
    let id = s.sched().register(name.clone(), slots);
    tracing::info!(worker = %id, %name, slots = req.slots, "worker registered");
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
    match lease_units(&s, &req.worker_id, 1, true).await?.pop() {
        Some(l) => Ok(axum::Json(l).into_response()),
        None => Ok(StatusCode::NO_CONTENT.into_response()),
    }
}

fn check_worker_id(id: &str) -> ApiResult<()> {
    if id.is_empty() || id.len() > 100 {
        return Err(ApiError::BadRequest(
            "worker_id must be 1..=100 bytes".into(),
        ));
    }
    Ok(())
}

/// The optional `worker_id` of a worker's call on one lease, its only
/// query parameter.
fn sender_query(q: &Option<String>) -> ApiResult<Option<String>> {
    let mut sender = None;
    for (k, v) in query_pairs(q) {
        match k.as_str() {
            "worker_id" => {
                check_worker_id(&v)?;
                sender = Some(v);
            }
            _ => return Err(ApiError::BadRequest(format!("unknown query parameter {k}"))),
        }
    }
    Ok(sender)
}

fn check_batch_size(n: u32, what: &str) -> ApiResult<()> {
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
async fn ensure_film(s: &AppState, job_id: &str) {
    let Some((w, h)) = s.sched().film_needed(job_id) else {
        return;
    };
    if let Ok(film) = tokio::task::spawn_blocking(move || Film::new(w, h)).await {
        s.sched().provide_film(job_id, film);
    }
}

/// Runs `f` on the scheduler, then persists the start times of the jobs it
/// started, off the request (best effort: a lost start time costs nothing but
/// a timing). Every call that leases, resumes or merges a unit goes through
/// here, since each can start a queued job.
fn sched_starting<T>(s: &AppState, f: impl FnOnce(&mut Scheduler) -> T) -> T {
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

/// Leases up to `max` units for `worker_id`. With `wait`, long-polls up to
/// the server's wait for the first unit; empty if none came up.
/// [`ApiError::UnknownWorker`] for an id this coordinator did not make.
async fn lease_units(s: &AppState, worker_id: &str, max: u32, wait: bool) -> ApiResult<Vec<Lease>> {
    if max == 0 {
        return Ok(Vec::new());
    }
    let asked = Instant::now();
    let deadline = tokio::time::Instant::now() + s.cfg.poll_wait;
    let mut stop = s.shutdown.clone();
    let work = s.sched().work.clone();
    loop {
        let notified = work.notified();
        tokio::pin!(notified);
        notified.as_mut().enable();
        let leases = sched_starting(s, |sc| {
            sc.knows_worker(worker_id)
                .then(|| sc.lease_many(worker_id, max, Instant::now()))
        })
        .ok_or_else(|| {
            ApiError::UnknownWorker(format!(
                "worker `{worker_id}` is not registered with this coordinator \
                 (another farm, or a data folder of another renderer): register again"
            ))
        })?;
        if !leases.is_empty() || !wait {
            let waited = asked.elapsed();
            for l in &leases {
                s.metrics.lease_latency.observe(waited);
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
/// (fencing token and deadline). Long-polls up to the server's wait for the
/// first; 204 if no work came up in that time.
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
    let leases = lease_units(&s, &req.worker_id, req.max, true).await?;
    if leases.is_empty() {
        return Ok(StatusCode::NO_CONTENT.into_response());
    }
    let hint = 16 + leases.len() * LEASE_JSON_BYTES;
    Ok(json_sized(&LeaseBatch { leases }, hint))
}

/// A scene's canonical JSON description, by content hash.
#[utoipa::path(get, path = "/v1/worker/scenes/{hash}", tag = "worker",
    params(("hash" = String, Path, description = "blake3 hex of the scene's canonical JSON")),
    responses((status = 200, description = "The scene description (JSON); its blake3 is the hash", content_type = "application/json", body = Object),
              (status = 404, body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn get_scene(State(s): State<AppState>, PathId(hash): PathId) -> ApiResult<Response> {
    let live = {
        let sc = s.sched();
        sc.jobs
            .values()
            .filter(|j| j.scene_hash == hash)
            .find_map(|j| j.run.as_ref().map(|r| r.scene_json.clone()))
    };
    let bytes = match live {
        Some(b) => b.as_ref().clone(),
        None => s
            .store
            .scene(&hash)
            .map_err(|e| ApiError::Unavailable(e.to_string()))?
            .ok_or_else(|| ApiError::NotFound(format!("no scene {hash}")))?,
    };
    Ok(([(header::CONTENT_TYPE, "application/json")], bytes).into_response())
}

/// Extend a lease. `cancel` tells the worker to drop the unit.
#[utoipa::path(post, path = "/v1/worker/leases/{id}/heartbeat", tag = "worker",
    params(("id" = String, Path, description = "Lease id"),
           ("worker_id" = Option<String>, Query, description = "The sender: named the renderer of a lease from before a coordinator restart, which this heartbeat takes back")),
    responses((status = 200, body = crate::farm::protocol::HeartbeatReply),
              (status = 400, description = "Unknown query parameter or bad worker_id", body = crate::farm::protocol::ErrorBody),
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
    .ok_or_else(|| ApiError::UnknownLease(format!("no lease {id}")))
}

/// Submit a unit's result: the binary `TileBuffer` encoding (little-endian:
/// magic, rect, ray count, non-finite count, per pixel the fixed-point sums
/// and the sample count, then the non-finite samples; `PFT2` writes the
/// pixels compactly, `PFT1` at fixed width, see `render::film::TileEncoding`).
/// Answered only once the result is durable.
#[utoipa::path(put, path = "/v1/worker/leases/{id}/result", tag = "worker",
    params(("id" = String, Path, description = "Lease id"),
           ("worker_id" = Option<String>, Query, description = "The sender: credited with the unit when its lease is from before a coordinator restart")),
    request_body(content = Vec<u8>, content_type = "application/octet-stream", description = "TileBuffer::encode bytes"),
    responses((status = 200, body = ResultReply),
              (status = 400, description = "Unknown query parameter or bad worker_id", body = crate::farm::protocol::ErrorBody),
              (status = 404, description = "Not a lease of this farm", body = crate::farm::protocol::ErrorBody),
              (status = 413, description = "Body larger than the unit allows", body = crate::farm::protocol::ErrorBody),
              (status = 415, description = "Not application/octet-stream", body = crate::farm::protocol::ErrorBody),
              (status = 422, description = "Wrong rectangle, size or sample counts", body = crate::farm::protocol::ErrorBody),
              (status = 503, description = "Not durable yet; retry", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn submit_result(
    State(s): State<AppState>,
    PathId(id): PathId,
    RawQuery(q): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<axum::Json<ResultReply>> {
    let sender = sender_query(&q)?;
    let target = s.sched().result_target(&id);
    let reply = |status| Ok(axum::Json(ResultReply { status }));
    let open = match target {
        ResultTarget::Unknown => return Err(ApiError::UnknownLease(format!("no lease {id}"))),
        ResultTarget::Duplicate => return reply(ResultStatus::Duplicate),
        ResultTarget::Discarded => return reply(ResultStatus::Discarded),
        ResultTarget::Open {
            job_id,
            unit,
            rect,
            samples,
            worker_id,
        } => OpenUnit {
            job_id,
            unit,
            rect,
            samples,
            // A lease from before a restart names nobody: the sender
            // rendered it.
            worker_id: worker_id.or(sender),
        },
    };
    match headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
    {
        Some(ct) if ct.starts_with(crate::farm::protocol::RESULT_MEDIA_TYPE) => {}
        other => {
            return Err(ApiError::UnsupportedMedia(format!(
                "expected application/octet-stream, got {}",
                other.unwrap_or("nothing")
            )));
        }
    }
    let span = tracing::info_span!("unit", job = %open.job_id, unit = open.unit, lease = %id);
    accept_result(s, id, body, open).instrument(span).await
}

/// An open unit a result is for ([`ResultTarget::Open`]).
struct OpenUnit {
    job_id: String,
    unit: u32,
    rect: Rect,
    samples: std::ops::Range<u32>,
    worker_id: Option<String>,
}

async fn accept_result(
    s: AppState,
    id: String,
    body: Body,
    open: OpenUnit,
) -> ApiResult<axum::Json<ResultReply>> {
    let OpenUnit {
        job_id,
        unit,
        rect,
        samples,
        worker_id,
    } = open;
    let reply = |status| Ok(axum::Json(ResultReply { status }));
    let per_unit = u64::from(samples.end - samples.start) * rect.area() as u64;
    let max_nf = per_unit.min(1 << 20) as usize;
    let limit = TileBuffer::encoded_len(rect, max_nf);
    let bytes = match read_body(body, limit).await {
        Ok(b) => b,
        Err(e) => {
            // Only an oversized body is the worker's fault. A body cut by the
            // network says nothing about the unit: the lease stays, and the
            // worker's retry delivers it.
            if matches!(e, ApiError::TooLarge(_)) {
                let fin = s.sched().bad_result(&id, "result body too large");
                if let Some(f) = fin {
                    let _ = s.persist_finished(f).await;
                }
            }
            return Err(e);
        }
    };
    let tile = match validate_result(&bytes, rect, samples.clone()) {
        Ok(t) => t,
        Err(why) => {
            tracing::warn!(lease = %id, job = %job_id, unit, %why, "rejected result");
            let fin = s.sched().bad_result(&id, &why);
            if let Some(f) = fin {
                let _ = s.persist_finished(f).await;
            }
            return Err(ApiError::BadResult(why));
        }
    };
    // Durable first, then merged and acknowledged.
    s.store
        .write(vec![Op::Unit {
            job_id: job_id.clone(),
            unit,
            data: bytes.to_vec(),
            worker_id: worker_id.clone(),
        }])
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    ensure_film(&s, &job_id).await;
    let outcome = sched_starting(&s, |sc| {
        sc.merge_from(&id, &job_id, unit, &tile, worker_id.as_deref())
    });
    tracing::debug!(rays = tile.rays, outcome = ?std::mem::discriminant(&outcome), "unit result stored");
    match outcome {
        MergeOutcome::Duplicate => reply(ResultStatus::Duplicate),
        MergeOutcome::Discarded => reply(ResultStatus::Discarded),
        MergeOutcome::Merged(fin) => {
            if let Some(f) = fin {
                tracing::info!(job = %job_id, "job completed");
                // The result is durable and merged, which is what the reply
                // says; a failed end write is logged and retried.
                let _ = s.persist_finished(f).await;
            }
            reply(ResultStatus::Accepted)
        }
    }
}

/// Decodes a result and checks it is exactly the leased unit: its
/// rectangle, its length, and every pixel's sample count.
fn validate_result(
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
    if tile
        .non_finite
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
              (status = 503, description = "Not durable yet; nothing was applied; retry", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn submit_results(
    State(s): State<AppState>,
    RawQuery(q): RawQuery,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let mut worker_id = None;
    let mut want = 0u32;
    for (k, v) in query_pairs(&q) {
        match k.as_str() {
            "worker_id" => worker_id = Some(v),
            "lease" => {
                want = v.parse().map_err(|_| {
                    ApiError::BadRequest(format!("lease must be a number 0..={MAX_BATCH}"))
                })?
            }
            _ => return Err(ApiError::BadRequest(format!("unknown query parameter {k}"))),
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
    match headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
    {
        Some(ct) if ct.starts_with(RESULT_BATCH_MEDIA_TYPE) => {}
        other => {
            return Err(ApiError::UnsupportedMedia(format!(
                "expected {RESULT_BATCH_MEDIA_TYPE}, got {}",
                other.unwrap_or("nothing")
            )));
        }
    }
    let bytes = read_body(body, MAX_BATCH_BYTES).await?;
    let items = decode_result_batch(&bytes).map_err(ApiError::BadRequest)?;
    let targets: Vec<ResultTarget> = {
        let sc = s.sched();
        items.iter().map(|(id, _)| sc.result_target(id)).collect()
    };

    // Judge every item before anything changes, so a failed commit (503)
    // leaves nothing applied and the worker's retry is judged afresh.
    enum Verdict {
        Done(BatchItemStatus),
        Bad(String),
        Good(String, u32, Box<TileBuffer>),
    }
    let mut seen = std::collections::HashSet::new();
    let mut ops = Vec::new();
    let verdicts: Vec<Verdict> = items
        .iter()
        .zip(targets)
        .map(|((id, data), t)| match t {
            ResultTarget::Unknown => Verdict::Done(BatchItemStatus::UnknownLease),
            ResultTarget::Duplicate => Verdict::Done(BatchItemStatus::Duplicate),
            ResultTarget::Discarded => Verdict::Done(BatchItemStatus::Discarded),
            ResultTarget::Open {
                job_id,
                unit,
                rect,
                samples,
                worker_id: granted_to,
            } => {
                let per_unit = u64::from(samples.end - samples.start) * rect.area() as u64;
                let max_nf = per_unit.min(1 << 20) as usize;
                if data.len() > TileBuffer::encoded_len(rect, max_nf) {
                    return Verdict::Bad("result body too large".into());
                }
                match validate_result(data, rect, samples) {
                    Err(why) => {
                        tracing::warn!(lease = %id, job = %job_id, unit, %why, "rejected result");
                        Verdict::Bad(why)
                    }
                    // The same unit twice in one batch: the later copy is
                    // a duplicate.
                    Ok(_) if !seen.insert((job_id.clone(), unit)) => {
                        Verdict::Done(BatchItemStatus::Duplicate)
                    }
                    Ok(tile) => {
                        ops.push(Op::Unit {
                            job_id: job_id.clone(),
                            unit,
                            data: data.to_vec(),
                            // A lease from before a restart names nobody:
                            // the sender rendered it.
                            worker_id: granted_to.or_else(|| worker_id.clone()),
                        });
                        Verdict::Good(job_id, unit, Box::new(tile))
                    }
                }
            }
        })
        .collect();
    // Durable first (one transaction for the whole batch), then merged.
    if !ops.is_empty() {
        s.store
            .write(ops)
            .await
            .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    }
    let jobs: std::collections::BTreeSet<&str> = seen.iter().map(|(j, _)| j.as_str()).collect();
    for job_id in jobs {
        ensure_film(&s, job_id).await;
    }
    let mut finished = Vec::new();
    let results: Vec<BatchItemReply> = sched_starting(&s, |sc| {
        items
            .iter()
            .zip(verdicts)
            .map(|((id, _), v)| {
                let (status, error) = match v {
                    Verdict::Done(st) => (st, None),
                    Verdict::Bad(why) => {
                        finished.extend(sc.bad_result(id, &why));
                        (BatchItemStatus::Rejected, Some(why))
                    }
                    Verdict::Good(job_id, unit, tile) => {
                        let st = match sc.merge_from(id, &job_id, unit, &tile, worker_id.as_deref())
                        {
                            MergeOutcome::Duplicate => BatchItemStatus::Duplicate,
                            MergeOutcome::Discarded => BatchItemStatus::Discarded,
                            MergeOutcome::Merged(fin) => {
                                if fin.is_some() {
                                    tracing::info!(job = %job_id, "job completed");
                                }
                                finished.extend(fin);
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
    tracing::debug!(results = results.len(), "result batch stored");
    // The results are durable, which is what the reply tells; a job end
    // whose write fails is logged and retried (`persist_finished`), and
    // one failure does not skip the other jobs' ends.
    for f in finished {
        let _ = s.persist_finished(f).await;
    }
    // The results are in; a worker this coordinator does not know gets no
    // units here and learns why at its next lease request.
    let leases = match &worker_id {
        Some(w) => lease_units(&s, w, want, false).await.unwrap_or_default(),
        None => Vec::new(),
    };
    let hint = 32 + results.len() * 96 + leases.len() * LEASE_JSON_BYTES;
    Ok(json_sized(&ResultBatchReply { results, leases }, hint))
}

/// Report that a unit failed to render; it returns to the queue. Repeated
/// failures keep the worker off the job, and fail the job.
#[utoipa::path(post, path = "/v1/worker/leases/{id}/failure", tag = "worker",
    params(("id" = String, Path, description = "Lease id")),
    request_body = FailureReport,
    responses((status = 204, description = "Recorded (a lease that already ended changes nothing)"),
              (status = 404, description = "Not a lease of this farm", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn report_failure(
    State(s): State<AppState>,
    PathId(id): PathId,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<StatusCode> {
    let rep: FailureReport = json_body(&headers, body).await?;
    let error: String = rep.error.chars().take(2000).collect();
    let fin = s
        .sched()
        .fail(&id, &error)
        .ok_or_else(|| ApiError::UnknownLease(format!("no lease {id}")))?;
    tracing::warn!(lease = %id, %error, "worker reported a failed unit");
    if let Some(f) = fin {
        s.persist_finished(f)
            .await
            .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    }
    Ok(StatusCode::NO_CONTENT)
}

/// Give a lease back (the worker is stopping); its unit is requeued at once.
#[utoipa::path(delete, path = "/v1/worker/leases/{id}", tag = "worker",
    params(("id" = String, Path, description = "Lease id")),
    responses((status = 204, description = "Released (or had already ended)"),
              (status = 404, description = "Not a lease of this farm", body = crate::farm::protocol::ErrorBody)),
    security(("worker_token" = [])))]
pub async fn release(State(s): State<AppState>, PathId(id): PathId) -> ApiResult<StatusCode> {
    if s.sched().release(&id) {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::UnknownLease(format!("no lease {id}")))
    }
}
