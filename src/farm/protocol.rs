//! Wire types of the farm's HTTP API, shared by the coordinator, the worker
//! and the client. Everything here is JSON except a unit's result, which
//! travels as [`crate::render::TileBuffer::encode`] bytes (exact integers, no
//! float formatting on the way).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::render::{Rect, RenderSettings, SettingsOverrides};

/// Media type of a unit's result body.
pub const RESULT_MEDIA_TYPE: &str = "application/octet-stream";
/// Header that makes `POST /v1/jobs` safe to retry.
pub const IDEMPOTENCY_HEADER: &str = "idempotency-key";

/// `POST /v1/jobs` body.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SubmitJob {
    /// The scene: the `.obj`-extended text format, or its JSON form
    /// (`portalfarm convert`: what a scene with external files is sent as).
    pub scene: String,
    /// Render options; missing ones take the scene's defaults.
    #[serde(default)]
    pub settings: SettingsOverrides,
    /// A label for people; defaults to empty. At most 1000 bytes, no
    /// control characters.
    #[serde(default)]
    pub name: Option<String>,
    /// Higher is leased first; among equals the oldest job goes first.
    #[serde(default)]
    pub priority: i32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Completed,
    Failed,
    Canceled,
}

impl JobState {
    /// Every state, in the order the metrics list them.
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Completed,
        JobState::Failed,
        JobState::Canceled,
    ];

    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Completed | JobState::Failed | JobState::Canceled
        )
    }
    pub fn name(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Completed => "completed",
            JobState::Failed => "failed",
            JobState::Canceled => "canceled",
        }
    }
    pub fn from_name(s: &str) -> Option<JobState> {
        JobState::ALL.into_iter().find(|st| st.name() == s)
    }
}

/// How far a job has come. "Samples" count pixel samples (pixels x spp).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Progress {
    pub units_done: u64,
    pub units_total: u64,
    pub samples_done: u64,
    pub samples_total: u64,
    /// `samples_done / samples_total`, in [0, 1].
    pub fraction: f64,
    /// Estimated seconds until completion at the rate of the last 15 s or so
    /// (so added or lost workers show within that time); absent until
    /// there is a rate to go by, while no unit has finished for twice the
    /// time one takes at that rate plus a second (waiting for a lost
    /// worker's lease to run out, say), and once the job is terminal.
    pub eta_seconds: Option<f64>,
}

/// Wall-clock times, milliseconds since the Unix epoch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Timings {
    pub created_ms: u64,
    /// When the first unit was leased.
    pub started_ms: Option<u64>,
    pub finished_ms: Option<u64>,
    /// Seconds from start to finish (or to now while running).
    pub render_seconds: Option<f64>,
}

/// A sample whose radiance was NaN or infinite (it contributed zero).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct NonFiniteSample {
    pub x: u32,
    pub y: u32,
    pub sample: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Job {
    pub id: String,
    pub name: String,
    pub state: JobState,
    pub priority: i32,
    /// blake3 of the parsed scene's canonical JSON.
    pub scene_hash: String,
    /// The resolved settings the job renders with.
    pub settings: RenderSettings,
    pub progress: Progress,
    pub timings: Timings,
    /// Why the job failed.
    pub error: Option<String>,
    /// How many non-finite samples were seen, and the first 16 of them in
    /// frame order (row, column, sample index).
    pub non_finite_count: u64,
    pub non_finite: Vec<NonFiniteSample>,
    /// How many samples had a channel past radiance 2^31 (the film's
    /// fixed-point range): each was added at that bound, so the image is
    /// darker there than the scene says.
    #[serde(default)]
    pub clipped_count: u64,
    /// Workers whose results were merged into the image, with their unit
    /// counts (stored with the units, so kept across restarts), by id: the
    /// 32 that rendered the most units, when more did (`JOB_WORKERS_SHOWN`).
    #[serde(default)]
    pub workers: Vec<JobWorker>,
    /// The workers left out of `workers`, and the units they rendered;
    /// null when none is.
    #[serde(default)]
    pub other_workers: Option<OtherWorkers>,
}

/// Workers a job answer lists by name, at most: an autoscaled farm gives
/// every new process a new id, and a long job's list (about 90 bytes a
/// worker) grew without bound, in every answer and every page of the job
/// list.
pub const JOB_WORKERS_SHOWN: usize = 32;

/// The workers of a job past the 32 its answer names (`JOB_WORKERS_SHOWN`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct OtherWorkers {
    pub workers: u64,
    pub units: u64,
}

/// A worker's share of a job.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct JobWorker {
    pub worker_id: String,
    pub name: String,
    pub units: u64,
}

/// `GET /v1/jobs` answer, newest first.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct JobList {
    pub jobs: Vec<Job>,
    /// Pass as `before` to get the next (older) page; null on the last page.
    pub next: Option<String>,
}

/// Body of every error answer.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    /// A stable machine-readable code, e.g. `invalid_scene`.
    pub error: String,
    /// What was wrong, for people.
    pub detail: String,
    /// Line of the scene text at fault, for scene errors.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub line: Option<u32>,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Health {
    pub status: String,
}

/// One bundled scene (`scenes/*.obj`, embedded in the binary).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct BundledScene {
    /// File name without `.obj`, e.g. `hallway`.
    pub name: String,
    /// The file's first comment line.
    pub description: String,
    /// The scene text, ready to submit as `SubmitJob.scene`.
    pub text: String,
}

/// `GET /v1/scenes` answer, by name.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct SceneList {
    pub scenes: Vec<BundledScene>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum WorkerState {
    /// Polling for work.
    Idle,
    /// Holding at least one live lease.
    Rendering,
    /// Said it is stopping (it gave a lease back with `stopping=true`):
    /// granted nothing more, it delivers or gives back what it holds, then
    /// says it stopped.
    Stopping,
    /// Not heard from for longer than a lease plus a long poll, or said it
    /// stopped (`DELETE /v1/worker/workers/{id}`).
    Offline,
}

impl WorkerState {
    /// Every state, in the order the metrics list them.
    pub const ALL: [WorkerState; 4] = [
        WorkerState::Idle,
        WorkerState::Rendering,
        WorkerState::Stopping,
        WorkerState::Offline,
    ];

    /// Its name, as in JSON and in the metrics' `state` label.
    pub fn name(self) -> &'static str {
        match self {
            WorkerState::Idle => "idle",
            WorkerState::Rendering => "rendering",
            WorkerState::Stopping => "stopping",
            WorkerState::Offline => "offline",
        }
    }
}

/// A unit a worker holds a live lease on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct CurrentUnit {
    pub job_id: String,
    pub unit: u32,
    pub rect: Rect,
    pub samples: SampleRange,
}

/// A worker as the coordinator sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct WorkerView {
    pub id: String,
    pub name: String,
    pub state: WorkerState,
    /// Units it renders at once.
    pub slots: u32,
    /// The units it is rendering now.
    pub current: Vec<CurrentUnit>,
    /// Units whose results were merged.
    pub units_done: u64,
    /// Pixel samples of those units.
    pub samples_done: u64,
    /// Recent rate (pixel samples per second, lease to result), smoothed
    /// over its last units; absent before its first unit.
    pub samples_per_second: Option<f64>,
    /// Seconds since the worker last called the coordinator.
    pub last_seen_seconds: f64,
}

/// `GET /v1/workers` answer, by name then id.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct WorkerList {
    pub workers: Vec<WorkerView>,
}

// ---------------------------------------------------------------- events

/// One server-sent event of `GET /v1/jobs/{id}/events`; the SSE event name
/// is the `type` tag (`state`, `progress`, `unit`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum JobEvent {
    /// The whole job, sent first and on every state change.
    State {
        job: Box<Job>,
    },
    Progress {
        job_id: String,
        progress: Progress,
    },
    /// A unit's result was merged into the image.
    Unit {
        job_id: String,
        unit: u32,
        rect: Rect,
        samples: SampleRange,
    },
}

impl JobEvent {
    pub fn kind(&self) -> &'static str {
        match self {
            JobEvent::State { .. } => "state",
            JobEvent::Progress { .. } => "progress",
            JobEvent::Unit { .. } => "unit",
        }
    }
}

// ---------------------------------------------------------------- workers

/// Half-open range of sample indices `start..end`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct SampleRange {
    pub start: u32,
    pub end: u32,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RegisterWorker {
    /// A label for people (host name, ...): at most 200 bytes, no control
    /// characters.
    #[serde(default)]
    pub name: String,
    /// Units the worker renders at once, 1 to 4096.
    #[serde(default = "one")]
    #[schema(minimum = 1, maximum = 4096)]
    pub slots: u32,
    /// The worker's renderer id (`portalfarm --version`): it must equal
    /// the coordinator's, or the worker's samples would differ from the
    /// other workers' (DESIGN section 3). Missing counts as different.
    #[serde(default)]
    pub renderer: String,
}

/// Why `label`, a job's or a worker's name, is refused, if it is: longer
/// than `max_bytes`, or with a control character (a newline or a NUL in a
/// name forged log lines and broke the one-line views that show it), a
/// line or paragraph separator, or a bidirectional override or isolate
/// (which show text in another order than it is: `\u{202e}gnp.exe` reads
/// as `exe.png`, and the dashboard names downloads after the job).
pub fn label_problem(label: &str, max_bytes: usize) -> Option<String> {
    if label.len() > max_bytes {
        return Some(format!(
            "name is {} bytes, longer than {max_bytes}",
            label.len()
        ));
    }
    let (at, c, kind) = label
        .char_indices()
        .find_map(|(at, c)| unshown(c).map(|kind| (at, c, kind)))?;
    Some(format!(
        "name has {kind} ({}) at byte {at}: a name is one line of text, shown as written",
        c.escape_default()
    ))
}

/// What `c` is, if a name may not hold it: a control character, a line or
/// paragraph separator, or a bidirectional control (override, isolate or
/// mark), none of which shows as written.
pub(crate) fn unshown(c: char) -> Option<&'static str> {
    match c {
        c if c.is_control() => Some("a control character"),
        '\u{2028}' | '\u{2029}' => Some("a line separator"),
        '\u{200e}'
        | '\u{200f}'
        | '\u{061c}'
        | '\u{202a}'..='\u{202e}'
        | '\u{2066}'..='\u{2069}' => Some("a bidirectional control"),
        _ => None,
    }
}

fn one() -> u32 {
    1
}

/// Longest lease poll a coordinator holds (`--poll-wait-ms`); a worker
/// told more waits no longer (its poll's timeout is this plus 15 s).
pub const MAX_POLL_WAIT_MS: u64 = 600_000;

/// A string enum read leniently: a value this build does not know (a
/// newer peer's) is kept as written, for the reader to take as "other"
/// (README: the API's enums gain values), where reading it strictly
/// would refuse the whole answer it came in.
#[derive(Debug, Clone, PartialEq, Eq, Deserialize)]
#[serde(untagged)]
pub enum Lenient<T> {
    Known(T),
    /// Anything else: another string, or not a string at all.
    Unknown(serde_json::Value),
}

/// The coordinator's answer to a registration: the worker's id and the
/// timings it should follow.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Registered {
    pub worker_id: String,
    /// How long a lease lasts without a heartbeat.
    pub lease_ms: u64,
    /// How often to heartbeat a lease.
    pub heartbeat_ms: u64,
    /// How long `POST /v1/worker/lease` waits for work before answering
    /// 204: at most 600 000 (10 minutes).
    pub poll_wait_ms: u64,
    /// Whether lease requests may carry `wait_ms`. A coordinator built
    /// before the field refuses it (lease requests deny unknown fields),
    /// and its answer lacks this one, so a worker sends `wait_ms` only
    /// when told: a newer worker got 400 to every lease request from an
    /// older coordinator of the same renderer, and never rendered.
    #[serde(default)]
    pub takes_wait_ms: bool,
    /// Whether lease releases may carry `stopping=true`. A coordinator
    /// built before it refuses the query, so a worker adds it only when
    /// told (as `takes_wait_ms`).
    #[serde(default)]
    pub takes_stopping: bool,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaseRequest {
    pub worker_id: String,
}

/// One work unit leased to a worker: a tile times a range of samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Lease {
    /// Fencing token: every later call about this unit names it.
    pub lease_id: String,
    pub job_id: String,
    /// Fetch the scene with `GET /v1/worker/scenes/{scene_hash}`.
    pub scene_hash: String,
    pub settings: RenderSettings,
    pub unit: u32,
    pub rect: Rect,
    pub samples: SampleRange,
    /// Milliseconds since the Unix epoch after which the unit returns to
    /// the queue unless heartbeated.
    pub deadline_ms: u64,
    /// The lease's duration; heartbeat well within it.
    pub lease_ms: u64,
}

/// An id as one segment of a farm URL's path, escaped: the farm's own ids
/// are `[0-9a-z_]`, which pass unchanged, but a `/`, `?` or `#` in one
/// from a broken or hostile peer (a lease id, a scene hash) or typed by a
/// user (a job id) must not make another URL. Not for a [`dot_segment`]:
/// escaped or not, URL parsers resolve those to another path.
pub fn path_segment(id: &str) -> percent_encoding::PercentEncode<'_> {
    const SEGMENT: &percent_encoding::AsciiSet =
        &percent_encoding::NON_ALPHANUMERIC.remove(b'_').remove(b'-');
    percent_encoding::utf8_percent_encode(id, SEGMENT)
}

/// Whether `id` is empty, `.` or `..`: a path segment no escaping keeps
/// (`%2E%2E` is `..` to a URL parser), so no id of the farm's.
pub fn dot_segment(id: &str) -> bool {
    matches!(id, "" | "." | "..")
}

/// Why `token` cannot be one of the farm's bearer tokens, if it cannot.
///
/// HTTP trims the spaces around a header's value and refuses control
/// characters in it, so a token ending in a newline (a secret read from a
/// file) or a space could be configured but never sent or matched: every
/// request would be a 401, or fail to be built at all. A token is therefore
/// printable ASCII without spaces, which every random or base64 token is.
pub fn token_problem(token: &str) -> Option<&'static str> {
    if token.is_empty() {
        Some("the token is empty")
    } else if token.bytes().all(|b| b.is_ascii_graphic()) {
        None
    } else {
        Some(
            "the token holds a space, a control character (a newline at the end of a \
             secret file?) or a non-ASCII character, which HTTP headers trim or refuse: \
             a token is printable ASCII without spaces",
        )
    }
}

/// A heartbeat's `reason` when another worker holds the lease's unit now.
/// The unit is still open, so a result on this lease is still taken
/// (DESIGN section 4): a worker keeps a finished one.
pub const REASON_RE_LEASED: &str = "unit re-leased";
/// A heartbeat's `reason` when its worker ended the lease (released it,
/// reported it failed); a result on it is still taken while its unit is
/// open.
pub const REASON_ENDED_BY_WORKER: &str = "lease ended by its worker";

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct HeartbeatReply {
    /// New deadline, milliseconds since the Unix epoch.
    pub deadline_ms: u64,
    /// The lease is no longer this worker's alone. `reason` says why: the
    /// job was canceled or finished, or the unit was completed by someone
    /// else (stop working on it); or the unit was re-leased to another
    /// worker, or this worker ended the lease (reasons `unit re-leased`,
    /// `lease ended by its worker`), when the unit is still open and a
    /// result on this lease is still taken: keep a finished one.
    pub cancel: bool,
    /// Why `cancel` is set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// The lease's duration from now on; heartbeat well within it. It
    /// differs from the grant's `lease_ms` when the coordinator restarted
    /// with another `--lease-ms` since.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lease_ms: Option<u64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ResultStatus {
    /// Merged into the job's image (and durable).
    Accepted,
    /// The unit was already complete; this copy was dropped.
    Duplicate,
    /// The job is no longer running; the result was dropped.
    Discarded,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ResultReply {
    pub status: ResultStatus,
}

#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FailureReport {
    /// What went wrong while rendering the unit.
    pub error: String,
}

// ---------------------------------------------------------------- batches
//
// One HTTP round trip per unit caps a coordinator at a few thousand units a
// second, so a worker leases up to its free slots in one request and sends
// every finished result in one request whose reply carries its next leases.
// Each unit still has its own lease (fencing token, deadline).

/// Most units one lease request, or one result batch, may carry.
pub const MAX_BATCH: u32 = 256;
/// Most slots a worker may register with (a worker of this crate sends at
/// most [`MAX_BATCH`]; a coordinator sizes its restart wait by slots).
pub const MAX_SLOTS: u32 = 4096;
/// Largest result batch body, in bytes (workers split larger ones).
pub const MAX_BATCH_BYTES: usize = 64 << 20;

/// Bytes a second that buy a request body time past the coordinator's
/// base deadline (`--body-timeout-ms`): a body declaring `n` bytes may take
/// the base plus `n / MIN_BODY_RATE` seconds, so a large result on a slow
/// link is not cut off while its bytes still flow, and a dripping client
/// gets no more time than the size it declares (within the route's limit).
pub const MIN_BODY_RATE: u64 = 1 << 20;

/// How long a body of `len` bytes may take to arrive: `base`, plus the time
/// its bytes take at [`MIN_BODY_RATE`]. The coordinator's deadline for a
/// body, and a worker's timeout for an upload.
pub fn time_for_body(base: std::time::Duration, len: u64) -> std::time::Duration {
    base.saturating_add(std::time::Duration::from_secs_f64(
        len as f64 / MIN_BODY_RATE as f64,
    ))
}
/// Media type of a result batch body ([`encode_result_batch`]); the same as
/// a single result's, so generic clients and tools can send it (the magic
/// `PFB1` tells the framing).
pub const RESULT_BATCH_MEDIA_TYPE: &str = "application/octet-stream";
const BATCH_MAGIC: &[u8; 4] = b"PFB1";

/// `POST /v1/worker/leases` body.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct LeaseBatchRequest {
    pub worker_id: String,
    /// Most units to lease, `1..=256` (the worker's free slots).
    #[serde(default = "one")]
    #[schema(minimum = 1, maximum = 256)]
    pub max: u32,
    /// How long the worker waits for the answer, in milliseconds: the poll
    /// is held at most this long (and at most the coordinator's
    /// `--poll-wait-ms`). Without it, the coordinator's wait. A worker
    /// keeps its registration (and the wait it was told) across a
    /// coordinator restart with a longer wait, and timed its polls out
    /// first: a unit granted at that moment waited out a lease.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wait_ms: Option<u64>,
}

/// Units leased in one request, each with its own lease.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LeaseBatch {
    pub leases: Vec<Lease>,
}

/// What became of one result of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum BatchItemStatus {
    /// Merged into the job's image (and durable).
    Accepted,
    /// The unit was already complete; this copy was dropped.
    Duplicate,
    /// The job is no longer running; the result was dropped.
    Discarded,
    /// No such lease.
    UnknownLease,
    /// Wrong rectangle, size or sample counts; the unit was requeued and
    /// the failure counted, as for a single bad result.
    Rejected,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct BatchItemReply {
    pub lease_id: String,
    pub status: BatchItemStatus,
    /// Why the item was rejected.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// `POST /v1/worker/results` answer: one entry per result, in order, and
/// the leases asked for with `?lease=N`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ResultBatchReply {
    pub results: Vec<BatchItemReply>,
    #[serde(default)]
    pub leases: Vec<Lease>,
}

/// A result batch's magic and u32 item count.
const BATCH_HEADER_LEN: usize = BATCH_MAGIC.len() + 4;

/// The bytes one item takes in a result batch: its u16 lease-id length,
/// the id, its u32 result length and the result.
pub const fn framed_item_len(id_len: usize, data_len: usize) -> usize {
    2 + id_len + 4 + data_len
}

/// The length of a result batch holding one result.
pub const fn encode_result_batch_len(id_len: usize, data_len: usize) -> usize {
    BATCH_HEADER_LEN + framed_item_len(id_len, data_len)
}

/// Frames results for `POST /v1/worker/results`, little-endian: magic
/// `PFB1`, u32 item count, then per item a u16 lease-id length, the id's
/// bytes, a u32 result length and the result (`TileBuffer::encode` bytes).
pub fn encode_result_batch<'a>(items: impl IntoIterator<Item = (&'a str, &'a [u8])>) -> Vec<u8> {
    let items: Vec<_> = items.into_iter().collect();
    let len: usize = items
        .iter()
        .map(|(id, d)| framed_item_len(id.len(), d.len()))
        .sum();
    let mut out = Vec::with_capacity(BATCH_HEADER_LEN + len);
    out.extend_from_slice(BATCH_MAGIC);
    out.extend_from_slice(&(items.len() as u32).to_le_bytes());
    for (id, data) in items {
        out.extend_from_slice(&(id.len() as u16).to_le_bytes());
        out.extend_from_slice(id.as_bytes());
        out.extend_from_slice(&(data.len() as u32).to_le_bytes());
        out.extend_from_slice(data);
    }
    out
}

/// Splits a result batch into `(lease id, result bytes)`; `Err` says what
/// is wrong with the framing (item contents are checked per item later).
pub fn decode_result_batch(bytes: &[u8]) -> Result<Vec<(&str, &[u8])>, String> {
    fn take<'a>(b: &mut &'a [u8], n: usize, what: &str) -> Result<&'a [u8], String> {
        if b.len() < n {
            return Err(format!("result batch cut short in {what}"));
        }
        let (head, rest) = b.split_at(n);
        *b = rest;
        Ok(head)
    }
    let mut b = bytes;
    if take(&mut b, 4, "the magic")? != BATCH_MAGIC {
        return Err("not a result batch (magic PFB1 expected)".into());
    }
    let mut n4 = [0u8; 4];
    n4.copy_from_slice(take(&mut b, 4, "the count")?);
    let count = u32::from_le_bytes(n4);
    if count == 0 || count > MAX_BATCH {
        return Err(format!(
            "a result batch holds 1..={MAX_BATCH} items, not {count}"
        ));
    }
    let mut items = Vec::with_capacity(count as usize);
    for i in 0..count {
        let mut n2 = [0u8; 2];
        n2.copy_from_slice(take(&mut b, 2, "a lease id length")?);
        let id = take(&mut b, usize::from(u16::from_le_bytes(n2)), "a lease id")?;
        let id = std::str::from_utf8(id).map_err(|_| format!("item {i}: lease id is not UTF-8"))?;
        n4.copy_from_slice(take(&mut b, 4, "a result length")?);
        let data = take(&mut b, u32::from_le_bytes(n4) as usize, "a result")?;
        items.push((id, data));
    }
    if !b.is_empty() {
        return Err(format!("{} bytes after the last result", b.len()));
    }
    Ok(items)
}

#[cfg(test)]
mod tests {
    use super::{BatchItemStatus, JobState, Lenient, WorkerState};

    /// A known value reads as itself, anything else (another string, or
    /// not a string) as `Unknown`, never as an error.
    #[test]
    fn lenient_values_read_known_or_unknown() {
        let read = |j: &str| serde_json::from_str::<Lenient<BatchItemStatus>>(j).expect(j);
        assert_eq!(
            read("\"unknown_lease\""),
            Lenient::Known(BatchItemStatus::UnknownLease)
        );
        assert_eq!(read("\"archived\""), Lenient::Unknown("archived".into()));
        assert_eq!(read("null"), Lenient::Unknown(serde_json::Value::Null));
        assert_eq!(read("7"), Lenient::Unknown(7.into()));
    }

    /// A state's name is its JSON, every state is listed once, and a job
    /// state's name reads back as it.
    #[test]
    fn state_names_are_their_json() {
        for st in JobState::ALL {
            let json = serde_json::to_string(&st).expect("json");
            assert_eq!(json, format!("\"{}\"", st.name()));
            assert_eq!(JobState::from_name(st.name()), Some(st));
            assert_eq!(JobState::ALL.iter().filter(|&&o| o == st).count(), 1);
        }
        assert_eq!(JobState::from_name("done"), None);
        for st in WorkerState::ALL {
            let json = serde_json::to_string(&st).expect("json");
            assert_eq!(json, format!("\"{}\"", st.name()));
            assert_eq!(WorkerState::ALL.iter().filter(|&&o| o == st).count(), 1);
        }
    }

    #[test]
    fn one_result_batch_length_is_its_encoding_length() {
        for (id, data) in [("l_1_x", vec![0u8; 0]), ("l_abc_0123_j", vec![7; 1000])] {
            let enc = encode_result_batch([(id, data.as_slice())]);
            assert_eq!(enc.len(), encode_result_batch_len(id.len(), data.len()));
        }
    }
    use super::*;

    #[test]
    fn result_batch_round_trips_and_refuses_bad_framing() {
        let body = encode_result_batch([("l_a", &b"xyz"[..]), ("l_bb", &b""[..])]);
        let items = decode_result_batch(&body).expect("decodes");
        assert_eq!(items, vec![("l_a", &b"xyz"[..]), ("l_bb", &b""[..])]);
        for cut in 0..body.len() {
            assert!(decode_result_batch(&body[..cut]).is_err(), "cut at {cut}");
        }
        let mut extra = body.clone();
        extra.push(0);
        assert!(decode_result_batch(&extra).is_err());
        assert!(decode_result_batch(&encode_result_batch([])).is_err());
    }
}
