//! The coordinator's in-memory scheduling state: jobs, their work units, the
//! leases on them and the workers. Pure and synchronous (no I/O): the API
//! layer calls it under one mutex and persists what it returns.
//!
//! A job's units are `pass x tile`, numbered pass-major, so leasing the
//! lowest open index first renders the whole frame at low sample count
//! before any refinement (a quick full preview).

use std::cmp::Reverse;
use std::collections::{BTreeMap, BTreeSet, BinaryHeap, HashMap, HashSet};
use std::ops::Range;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::{Notify, broadcast};

use crate::farm::metrics::{Metrics, inc};
use crate::farm::protocol::{
    CurrentUnit, HeartbeatReply, Job, JobEvent, JobState, JobWorker, Lease, NonFiniteSample,
    Progress, SampleRange, Timings, WorkerState, WorkerView,
};
use crate::render::{Film, Rect, RenderSettings, TileBuffer};

/// How many non-finite samples a job keeps to report (all are counted).
const NON_FINITE_KEEP: usize = 16;

pub fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// A fresh unguessable-enough id: job and lease ids only need to be unique
/// and not collide across restarts.
pub fn new_id(prefix: &str) -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let mut h = blake3::Hasher::new();
    h.update(&COUNTER.fetch_add(1, Ordering::Relaxed).to_le_bytes());
    h.update(
        &SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0)
            .to_le_bytes(),
    );
    // The process id once: `getpid` is a system call each time (glibc no
    // longer caches it), and this runs once per lease.
    static PID: std::sync::OnceLock<u32> = std::sync::OnceLock::new();
    h.update(&PID.get_or_init(std::process::id).to_le_bytes());
    let hex = h.finalize().to_hex();
    // Pushed, not `format!`ted: an id per lease, and the formatting
    // machinery cost more than the hash.
    let mut id = String::with_capacity(prefix.len() + 20);
    id.push_str(prefix);
    id.push_str(&hex.as_str()[..20]);
    id
}

#[derive(Debug, Clone, Copy)]
pub struct SchedConfig {
    pub lease: Duration,
    /// Failures (reported or expired leases) of one unit that fail its job.
    pub max_unit_failures: u32,
    /// Failures of one worker on one job that keep it off that job.
    pub max_worker_failures: u32,
}

impl Default for SchedConfig {
    fn default() -> Self {
        SchedConfig {
            lease: Duration::from_secs(30),
            max_unit_failures: 3,
            max_worker_failures: 2,
        }
    }
}

/// How a job's frame is cut into units.
#[derive(Debug, Clone)]
pub struct Layout {
    pub tiles: Vec<Rect>,
    pub passes: Vec<Range<u32>>,
}

impl Layout {
    pub fn new(s: &RenderSettings) -> Layout {
        let tiles = Rect::tiles(s.width, s.height, s.tile);
        let step = s.samples_per_pass.max(1);
        let mut passes = Vec::new();
        let mut start = 0;
        while start < s.spp {
            let end = start.saturating_add(step).min(s.spp);
            passes.push(start..end);
            start = end;
        }
        Layout { tiles, passes }
    }
    /// Units in a job, computed without building the layout.
    pub fn count(s: &RenderSettings) -> u64 {
        let t = u64::from(s.tile.max(1));
        let tiles = u64::from(s.width).div_ceil(t) * u64::from(s.height).div_ceil(t);
        tiles * u64::from(s.spp).div_ceil(u64::from(s.samples_per_pass.max(1)))
    }
    pub fn len(&self) -> usize {
        self.tiles.len() * self.passes.len()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    pub fn unit(&self, i: u32) -> Option<(Rect, Range<u32>)> {
        let n = self.tiles.len();
        if n == 0 {
            return None;
        }
        let i = i as usize;
        let rect = *self.tiles.get(i % n)?;
        let pass = self.passes.get(i / n)?.clone();
        Some((rect, pass))
    }
}

#[derive(Debug, Clone, Default)]
struct UnitState {
    done: bool,
    lease: Option<String>,
    failures: u32,
}

/// What an unfinished job carries: its units and its accumulation buffer.
#[derive(Debug)]
pub struct RunData {
    layout: Layout,
    units: Vec<UnitState>,
    open: BTreeSet<u32>,
    pub film: Film,
    worker_failures: HashMap<String, u32>,
    pub scene_json: Arc<Vec<u8>>,
    rate_base: Option<(Instant, u64)>,
}

#[derive(Debug)]
pub struct JobEntry {
    pub id: String,
    pub seq: u64,
    pub name: String,
    pub priority: i32,
    pub scene_hash: String,
    pub settings: RenderSettings,
    pub state: JobState,
    pub created_ms: u64,
    pub started_ms: Option<u64>,
    pub finished_ms: Option<u64>,
    pub error: Option<String>,
    pub idempotency_key: Option<String>,
    pub request_hash: Option<String>,
    pub units_total: u64,
    pub units_done: u64,
    pub samples_total: u64,
    pub samples_done: u64,
    pub non_finite_count: u64,
    pub non_finite: Vec<NonFiniteSample>,
    pub run: Option<RunData>,
    /// Worker id -> (name, units merged) of the workers that rendered it.
    pub rendered_by: BTreeMap<String, (String, u64)>,
    /// The final film between the job's end and its durable write; image
    /// requests read it here until the store has it.
    pub final_film: Option<Arc<Film>>,
}

/// Parameters of a newly accepted job.
#[derive(Debug, Clone)]
pub struct NewJob {
    pub id: String,
    pub seq: u64,
    pub name: String,
    pub priority: i32,
    pub scene_hash: String,
    pub scene_json: Arc<Vec<u8>>,
    pub settings: RenderSettings,
    pub created_ms: u64,
    pub idempotency_key: Option<String>,
    pub request_hash: Option<String>,
}

impl JobEntry {
    pub fn new(n: NewJob) -> JobEntry {
        let layout = Layout::new(&n.settings);
        let units = vec![UnitState::default(); layout.len()];
        let open = (0..layout.len() as u32).collect();
        let s = &n.settings;
        JobEntry {
            samples_total: u64::from(s.width) * u64::from(s.height) * u64::from(s.spp),
            units_total: layout.len() as u64,
            run: Some(RunData {
                layout,
                units,
                open,
                film: Film::new(s.width, s.height),
                worker_failures: HashMap::new(),
                scene_json: n.scene_json,
                rate_base: None,
            }),
            id: n.id,
            seq: n.seq,
            name: n.name,
            priority: n.priority,
            scene_hash: n.scene_hash,
            settings: n.settings,
            state: JobState::Queued,
            created_ms: n.created_ms,
            started_ms: None,
            finished_ms: None,
            error: None,
            idempotency_key: n.idempotency_key,
            request_hash: n.request_hash,
            units_done: 0,
            samples_done: 0,
            non_finite_count: 0,
            non_finite: Vec::new(),
            rendered_by: BTreeMap::new(),
            final_film: None,
        }
    }

    /// Merges a completed unit; `false` if it was done already.
    fn merge(&mut self, unit: u32, tile: &TileBuffer) -> bool {
        let Some(run) = self.run.as_mut() else {
            return false;
        };
        let Some(u) = run.units.get_mut(unit as usize) else {
            return false;
        };
        if u.done {
            return false;
        }
        u.done = true;
        u.lease = None;
        run.open.remove(&unit);
        run.film.merge(tile);
        self.units_done += 1;
        let samples = run
            .layout
            .unit(unit)
            .map(|(r, s)| r.area() as u64 * u64::from(s.end - s.start))
            .unwrap_or(0);
        self.samples_done += samples;
        self.non_finite_count += tile.non_finite.len() as u64;
        for n in &tile.non_finite {
            if self.non_finite.len() >= NON_FINITE_KEEP {
                break;
            }
            self.non_finite.push(NonFiniteSample {
                x: n.x,
                y: n.y,
                sample: n.sample,
            });
        }
        true
    }

    /// Restores a unit completed before a restart.
    pub fn restore_unit(&mut self, unit: u32, data: &[u8]) -> Result<(), String> {
        let (rect, _) = self
            .run
            .as_ref()
            .and_then(|r| r.layout.unit(unit))
            .ok_or_else(|| format!("unit {unit} out of range"))?;
        let tile = TileBuffer::decode(data, rect).map_err(|e| e.to_string())?;
        self.merge(unit, &tile);
        Ok(())
    }

    pub fn progress(&self) -> Progress {
        let fraction = if self.samples_total == 0 {
            0.0
        } else {
            self.samples_done as f64 / self.samples_total as f64
        };
        let eta_seconds = self.run.as_ref().and_then(|r| {
            let (t0, base) = r.rate_base?;
            let done = self.samples_done.checked_sub(base)?;
            let secs = t0.elapsed().as_secs_f64();
            if done == 0 || secs <= 0.0 || self.state.is_terminal() {
                return None;
            }
            let remaining = self.samples_total.saturating_sub(self.samples_done) as f64;
            Some(remaining / (done as f64 / secs))
        });
        Progress {
            units_done: self.units_done,
            units_total: self.units_total,
            samples_done: self.samples_done,
            samples_total: self.samples_total,
            fraction,
            eta_seconds,
        }
    }

    pub fn view(&self) -> Job {
        let render_seconds = self.started_ms.map(|s| {
            let end = self.finished_ms.unwrap_or_else(now_ms);
            end.saturating_sub(s) as f64 / 1000.0
        });
        Job {
            id: self.id.clone(),
            name: self.name.clone(),
            state: self.state,
            priority: self.priority,
            scene_hash: self.scene_hash.clone(),
            settings: self.settings.clone(),
            progress: self.progress(),
            timings: Timings {
                created_ms: self.created_ms,
                started_ms: self.started_ms,
                finished_ms: self.finished_ms,
                render_seconds,
            },
            error: self.error.clone(),
            non_finite_count: self.non_finite_count,
            non_finite: self.non_finite.clone(),
            workers: self
                .rendered_by
                .iter()
                .map(|(id, (name, units))| JobWorker {
                    worker_id: id.clone(),
                    name: name.clone(),
                    units: *units,
                })
                .collect(),
        }
    }

    pub fn non_finite_json(&self) -> String {
        serde_json::json!({"count": self.non_finite_count, "first": self.non_finite}).to_string()
    }
}

#[derive(Debug, Clone)]
struct LeaseEntry {
    job_id: String,
    unit: u32,
    worker_id: String,
    deadline: Instant,
    /// False once expired or released; a late result may still land.
    live: bool,
    issued: Instant,
}

/// Lease records by id, in [`LeaseTable::SHARDS`] hash maps. At thousands
/// of units a second there are hundreds of thousands of records (dead ones
/// are kept for minutes for late results), and a map that doubles rehashes
/// and moves every entry at once, under the scheduler lock: with one
/// SipHash map of ~120-byte buckets that stalled every request for 10-30 ms
/// at 57 k records (the open-loop benchmark's p99.9). In shards an insert
/// doubles at most one shard, 1/64 of the records; the records are boxed so
/// a bucket is a key and a pointer, and keyed with foldhash: only the
/// coordinator mints the keys that get inserted, so a hash that is not
/// DoS-resistant costs nothing here (a peer's made-up id only misses).
#[derive(Debug)]
struct LeaseTable {
    shards: [HashMap<String, Box<LeaseEntry>, foldhash::fast::RandomState>; LeaseTable::SHARDS],
}

impl Default for LeaseTable {
    fn default() -> Self {
        LeaseTable {
            shards: std::array::from_fn(|_| HashMap::default()),
        }
    }
}

impl LeaseTable {
    const SHARDS: usize = 64;

    fn shard(id: &str) -> usize {
        // FNV-1a: the ids are random hex, any spread will do, and it must not
        // depend on a map's own random state.
        let h = id.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
        });
        (h % Self::SHARDS as u64) as usize
    }

    fn get(&self, id: &str) -> Option<&LeaseEntry> {
        self.shards[Self::shard(id)].get(id).map(|b| &**b)
    }

    fn get_mut(&mut self, id: &str) -> Option<&mut LeaseEntry> {
        self.shards[Self::shard(id)].get_mut(id).map(|b| &mut **b)
    }

    fn insert(&mut self, id: String, entry: LeaseEntry) {
        self.shards[Self::shard(&id)].insert(id, Box::new(entry));
    }

    fn remove(&mut self, id: &str) {
        self.shards[Self::shard(id)].remove(id);
    }

    #[cfg(test)]
    fn iter(&self) -> impl Iterator<Item = (&String, &LeaseEntry)> {
        self.shards
            .iter()
            .flat_map(|m| m.iter().map(|(k, v)| (k, &**v)))
    }
}

#[derive(Debug, Clone)]
pub struct WorkerEntry {
    pub name: String,
    pub slots: u32,
    pub last_seen: Instant,
    pub units_done: u64,
    pub samples_done: u64,
    /// Smoothed pixel samples per second over its recent units.
    pub rate: Option<f64>,
}

impl WorkerEntry {
    fn new(name: String, slots: u32, now: Instant) -> WorkerEntry {
        WorkerEntry {
            name,
            slots,
            last_seen: now,
            units_done: 0,
            samples_done: 0,
            rate: None,
        }
    }
}

/// A job that reached a terminal state inside the scheduler; the caller
/// persists it.
#[derive(Debug)]
pub struct Finished {
    pub id: String,
    pub state: JobState,
    pub finished_ms: u64,
    pub error: Option<String>,
    pub non_finite_json: String,
    pub film: Arc<Film>,
}

#[derive(Debug)]
pub struct Granted {
    pub lease: Lease,
    /// Set when this lease started its job (queued -> running).
    pub started: Option<(String, u64)>,
}

/// Where a submitted result stands before it is decoded.
#[derive(Debug, PartialEq, Eq)]
pub enum ResultTarget {
    Unknown,
    Duplicate,
    Discarded,
    Open {
        job_id: String,
        unit: u32,
        rect: Rect,
        samples: Range<u32>,
    },
}

#[derive(Debug)]
pub enum MergeOutcome {
    Duplicate,
    Discarded,
    Merged(Option<Finished>),
}

#[derive(Debug)]
pub struct Scheduler {
    pub cfg: SchedConfig,
    pub jobs: HashMap<String, JobEntry>,
    /// Every lease record, live or kept for late results (see `forget`).
    leases: LeaseTable,
    /// The ids of the leases whose record says `live`: what the worker
    /// list, the live-lease gauge and a job's end look at, without walking
    /// the records of dead leases (kept for minutes, see `forget`).
    live_ids: HashSet<String>,
    /// Every deadline a lease was given (at grant and at each heartbeat),
    /// earliest first. An entry whose lease has since been extended, ended
    /// or forgotten is dropped when it comes up, so [`Scheduler::reap`]
    /// touches only the deadlines that passed instead of every lease record
    /// (records of dead leases are kept for many minutes: hundreds of
    /// thousands of them at thousands of units a second).
    deadlines: BinaryHeap<Reverse<(Instant, String)>>,
    /// When each lease record becomes forgettable (its issue time plus the
    /// retention), earliest first; a record still live then is looked at
    /// again one retention later.
    forget: BinaryHeap<Reverse<(Instant, String)>>,
    pub workers: HashMap<String, WorkerEntry>,
    pub idempotency: HashMap<String, String>,
    pub next_seq: u64,
    /// Wakes long-polling lease requests when work may have appeared.
    pub work: Arc<Notify>,
    pub events: broadcast::Sender<Arc<JobEvent>>,
    pub metrics: Arc<Metrics>,
}

impl Scheduler {
    pub fn new(cfg: SchedConfig) -> Scheduler {
        Scheduler {
            cfg,
            jobs: HashMap::new(),
            leases: LeaseTable::default(),
            live_ids: HashSet::new(),
            deadlines: BinaryHeap::new(),
            forget: BinaryHeap::new(),
            workers: HashMap::new(),
            idempotency: HashMap::new(),
            next_seq: 1,
            work: Arc::new(Notify::new()),
            events: broadcast::channel(1024).0,
            metrics: Arc::new(Metrics::default()),
        }
    }

    fn emit(&self, e: JobEvent) {
        // No subscribers is fine.
        let _ = self.events.send(Arc::new(e));
    }

    fn emit_state(&self, id: &str) {
        if let Some(j) = self.jobs.get(id) {
            self.emit(JobEvent::State {
                job: Box::new(j.view()),
            });
        }
    }

    pub fn add_job(&mut self, job: JobEntry) {
        self.next_seq = self.next_seq.max(job.seq + 1);
        if let Some(k) = &job.idempotency_key {
            self.idempotency.insert(k.clone(), job.id.clone());
        }
        let id = job.id.clone();
        let runnable = job.run.is_some() && !job.state.is_terminal();
        self.jobs.insert(id.clone(), job);
        self.emit_state(&id);
        if runnable {
            self.work.notify_waiters();
        }
    }

    /// Removes a job that could not be made durable.
    pub fn remove_job(&mut self, id: &str) {
        if let Some(j) = self.jobs.remove(id)
            && let Some(k) = j.idempotency_key
        {
            self.idempotency.remove(&k);
        }
    }

    pub fn register(&mut self, name: String, slots: u32) -> String {
        let id = new_id("w_");
        self.workers
            .insert(id.clone(), WorkerEntry::new(name, slots, Instant::now()));
        id
    }

    /// How long a dead lease's record is kept, so a late result for it
    /// still finds its unit.
    fn retention(&self) -> Duration {
        self.cfg.lease * 20 + Duration::from_secs(60)
    }

    /// Notes that `worker_id` called.
    fn touch_worker(&mut self, worker_id: &str, now: Instant) {
        match self.workers.get_mut(worker_id) {
            Some(w) => w.last_seen = now,
            // Workers survive a coordinator restart; take them back as is.
            None => {
                self.workers.insert(
                    worker_id.to_string(),
                    WorkerEntry::new(String::new(), 1, now),
                );
            }
        }
    }

    /// The job `worker_id` should take its next unit from: highest
    /// priority first, then oldest, among those with open units that have
    /// not kept the worker off.
    fn pick_job(&self, worker_id: &str) -> Option<String> {
        let max_wf = self.cfg.max_worker_failures;
        Some(
            self.jobs
                .values()
                .filter(|j| matches!(j.state, JobState::Queued | JobState::Running))
                .filter(|j| {
                    j.run.as_ref().is_some_and(|r| {
                        !r.open.is_empty()
                            && r.worker_failures.get(worker_id).copied().unwrap_or(0) < max_wf
                    })
                })
                .min_by_key(|j| (Reverse(j.priority), j.seq))?
                .id
                .clone(),
        )
    }

    /// Leases the lowest open unit (earliest pass) of `job_id`.
    fn grant(&mut self, job_id: &str, worker_id: &str, now: Instant) -> Option<Granted> {
        let lease_ms = self.cfg.lease.as_millis() as u64;
        let job = self.jobs.get_mut(job_id)?;
        let run = job.run.as_mut()?;
        let unit = run.open.pop_first()?;
        let (rect, samples) = run.layout.unit(unit)?;
        let lease_id = new_id("l_");
        if let Some(u) = run.units.get_mut(unit as usize) {
            u.lease = Some(lease_id.clone());
        }
        if run.rate_base.is_none() {
            run.rate_base = Some((now, job.samples_done));
        }
        let mut started = None;
        if job.state == JobState::Queued {
            job.state = JobState::Running;
            let t = now_ms();
            job.started_ms.get_or_insert(t);
            started = Some((job_id.to_string(), t));
        }
        let lease = Lease {
            lease_id: lease_id.clone(),
            job_id: job_id.to_string(),
            scene_hash: job.scene_hash.clone(),
            settings: job.settings.clone(),
            unit,
            rect,
            samples: SampleRange {
                start: samples.start,
                end: samples.end,
            },
            deadline_ms: now_ms() + lease_ms,
            lease_ms,
        };
        let deadline = now + self.cfg.lease;
        self.deadlines.push(Reverse((deadline, lease_id.clone())));
        self.forget
            .push(Reverse((now + self.retention(), lease_id.clone())));
        self.live_ids.insert(lease_id.clone());
        self.leases.insert(
            lease_id,
            LeaseEntry {
                job_id: job_id.to_string(),
                unit,
                worker_id: worker_id.to_string(),
                deadline,
                live: true,
                issued: now,
            },
        );
        inc(&self.metrics.units_leased, 1);
        if started.is_some() {
            self.emit_state(job_id);
        }
        Some(Granted { lease, started })
    }

    /// Hands out the next unit for `worker_id`: highest priority first,
    /// then oldest job, then lowest unit index (earliest pass).
    pub fn lease(&mut self, worker_id: &str, now: Instant) -> Option<Granted> {
        self.lease_many(worker_id, 1, now).pop()
    }

    /// Up to `max` units for `worker_id`, each with its own lease, in the
    /// order [`Scheduler::lease`] hands them out. The job is chosen once
    /// and kept until it has no open unit left (granting a unit changes no
    /// job's priority or age, so this is the order one-by-one leasing
    /// gives).
    pub fn lease_many(&mut self, worker_id: &str, max: u32, now: Instant) -> Vec<Granted> {
        self.touch_worker(worker_id, now);
        let mut out = Vec::with_capacity((max as usize).min(256));
        while out.len() < max as usize {
            let Some(job_id) = self.pick_job(worker_id) else {
                break;
            };
            while out.len() < max as usize {
                match self.grant(&job_id, worker_id, now) {
                    Some(g) => out.push(g),
                    None => break,
                }
            }
        }
        out
    }

    /// Extends a lease. An expired lease whose unit nobody else holds is
    /// taken back; otherwise the worker is told to stop.
    pub fn heartbeat(&mut self, lease_id: &str, now: Instant) -> Option<HeartbeatReply> {
        let lease_dur = self.cfg.lease;
        let l = self.leases.get(lease_id)?.clone();
        if let Some(w) = self.workers.get_mut(&l.worker_id) {
            w.last_seen = now;
        }
        let stop = |reason: &str| HeartbeatReply {
            deadline_ms: now_ms(),
            cancel: true,
            reason: Some(reason.to_string()),
        };
        let Some(job) = self.jobs.get_mut(&l.job_id) else {
            return Some(stop("job gone"));
        };
        if job.state.is_terminal() {
            return Some(stop(job.state.name()));
        }
        let Some(run) = job.run.as_mut() else {
            return Some(stop("job gone"));
        };
        let Some(u) = run.units.get_mut(l.unit as usize) else {
            return Some(stop("unit gone"));
        };
        if u.done {
            return Some(stop("unit already complete"));
        }
        match &u.lease {
            Some(holder) if holder == lease_id => {}
            None if !l.live => {
                // Expired but nobody else took it: resume.
                u.lease = Some(lease_id.to_string());
                run.open.remove(&l.unit);
            }
            _ => return Some(stop("unit re-leased")),
        }
        if let Some(e) = self.leases.get_mut(lease_id) {
            e.deadline = now + lease_dur;
            e.live = true;
            self.live_ids.insert(lease_id.to_string());
            self.deadlines
                .push(Reverse((now + lease_dur, lease_id.to_string())));
        }
        Some(HeartbeatReply {
            deadline_ms: now_ms() + lease_dur.as_millis() as u64,
            cancel: false,
            reason: None,
        })
    }

    /// Ends a lease and reopens its unit if it still holds it.
    fn end_lease(&mut self, lease_id: &str) -> Option<LeaseEntry> {
        let l = self.leases.get_mut(lease_id)?;
        let was_live = l.live;
        l.live = false;
        let l = l.clone();
        self.live_ids.remove(lease_id);
        if !was_live {
            return Some(l);
        }
        if let Some(run) = self.jobs.get_mut(&l.job_id).and_then(|j| j.run.as_mut())
            && let Some(u) = run.units.get_mut(l.unit as usize)
            && u.lease.as_deref() == Some(lease_id)
        {
            u.lease = None;
            if !u.done {
                run.open.insert(l.unit);
                self.work.notify_waiters();
            }
        }
        Some(l)
    }

    /// A worker gives a lease back (shutting down): no failure is counted.
    pub fn release(&mut self, lease_id: &str) -> bool {
        self.end_lease(lease_id).is_some()
    }

    /// A unit failed on a worker. Returns `None` for an unknown lease, and
    /// the job if this failure ended it.
    pub fn fail(&mut self, lease_id: &str, error: &str) -> Option<Option<Finished>> {
        let l = self.end_lease(lease_id)?;
        inc(&self.metrics.units_failed, 1);
        Some(self.count_failure(&l, error))
    }

    fn count_failure(&mut self, l: &LeaseEntry, error: &str) -> Option<Finished> {
        let (max_u, max_w) = (self.cfg.max_unit_failures, self.cfg.max_worker_failures);
        let job = self.jobs.get_mut(&l.job_id)?;
        if job.state.is_terminal() {
            return None;
        }
        let run = job.run.as_mut()?;
        *run.worker_failures.entry(l.worker_id.clone()).or_insert(0) += 1;
        if run.worker_failures.get(&l.worker_id).copied().unwrap_or(0) >= max_w {
            tracing::warn!(job = %l.job_id, worker = %l.worker_id, "worker kept off job");
        }
        let u = run.units.get_mut(l.unit as usize)?;
        if u.done {
            return None;
        }
        u.failures += 1;
        if u.failures >= max_u {
            let msg = format!(
                "unit {} failed {} times; last error: {error}",
                l.unit, u.failures
            );
            return self.finish(&l.job_id, JobState::Failed, Some(msg));
        }
        None
    }

    /// Where a result for `lease_id` would go.
    pub fn result_target(&self, lease_id: &str) -> ResultTarget {
        let Some(l) = self.leases.get(lease_id) else {
            return ResultTarget::Unknown;
        };
        let Some(job) = self.jobs.get(&l.job_id) else {
            return ResultTarget::Discarded;
        };
        // Every unit of a completed job is complete.
        if job.state == JobState::Completed {
            return ResultTarget::Duplicate;
        }
        let Some(run) = job.run.as_ref().filter(|_| !job.state.is_terminal()) else {
            return ResultTarget::Discarded;
        };
        match run.units.get(l.unit as usize) {
            Some(u) if u.done => ResultTarget::Duplicate,
            Some(_) => match run.layout.unit(l.unit) {
                Some((rect, samples)) => ResultTarget::Open {
                    job_id: l.job_id.clone(),
                    unit: l.unit,
                    rect,
                    samples,
                },
                None => ResultTarget::Discarded,
            },
            None => ResultTarget::Discarded,
        }
    }

    /// A result body that did not decode: the unit goes back to the queue
    /// and the worker's failure is counted.
    pub fn bad_result(&mut self, lease_id: &str, why: &str) -> Option<Finished> {
        let l = self.end_lease(lease_id)?;
        inc(&self.metrics.units_failed, 1);
        self.count_failure(&l, why)
    }

    /// Merges a durable unit result into its job.
    pub fn merge(
        &mut self,
        lease_id: &str,
        job_id: &str,
        unit: u32,
        tile: &TileBuffer,
    ) -> MergeOutcome {
        // Borrowed beside `self.jobs` and `self.workers` (distinct fields),
        // so the worker id is not copied per unit.
        self.live_ids.remove(lease_id);
        let lease = self.leases.get_mut(lease_id).map(|l| {
            l.live = false;
            &*l
        });
        let Some(job) = self.jobs.get_mut(job_id) else {
            return MergeOutcome::Discarded;
        };
        if job.state == JobState::Completed {
            return MergeOutcome::Duplicate;
        }
        if job.state.is_terminal() {
            return MergeOutcome::Discarded;
        }
        let before = job.samples_done;
        if !job.merge(unit, tile) {
            return MergeOutcome::Duplicate;
        }
        let unit_samples = job.samples_done - before;
        let m = &self.metrics;
        inc(&m.units_completed, 1);
        inc(&m.samples, unit_samples);
        inc(&m.rays, tile.rays);
        if let Some(l) = lease {
            let took = l.issued.elapsed();
            m.unit_seconds.observe(took);
            let name = match self.workers.get_mut(&l.worker_id) {
                Some(w) => {
                    w.units_done += 1;
                    w.samples_done += unit_samples;
                    let secs = took.as_secs_f64();
                    if secs > 0.0 {
                        let r = unit_samples as f64 / secs;
                        w.rate = Some(w.rate.map_or(r, |old| 0.7 * old + 0.3 * r));
                    }
                    Some(&w.name)
                }
                None => None,
            };
            match job.rendered_by.get_mut(&l.worker_id) {
                Some(e) => e.1 += 1,
                None => {
                    let name = name.cloned().unwrap_or_default();
                    job.rendered_by.insert(l.worker_id.clone(), (name, 1));
                }
            }
        }
        let complete = job.units_done >= job.units_total;
        // Events are built only for someone to hear them (an event stream
        // or the dashboard); with nobody listening they cost two
        // allocations and a progress estimate per unit for nothing.
        if self.events.receiver_count() > 0 {
            let progress = job.progress();
            let rect = tile.rect;
            let samples = job
                .run
                .as_ref()
                .and_then(|r| r.layout.unit(unit))
                .map(|(_, s)| SampleRange {
                    start: s.start,
                    end: s.end,
                })
                .unwrap_or(SampleRange { start: 0, end: 0 });
            self.emit(JobEvent::Unit {
                job_id: job_id.to_string(),
                unit,
                rect,
                samples,
            });
            self.emit(JobEvent::Progress {
                job_id: job_id.to_string(),
                progress,
            });
        }
        if complete {
            return MergeOutcome::Merged(self.finish(job_id, JobState::Completed, None));
        }
        MergeOutcome::Merged(None)
    }

    /// Ends a job: drops its units and leases, keeps its film until the
    /// caller has stored it.
    pub fn finish(&mut self, id: &str, state: JobState, error: Option<String>) -> Option<Finished> {
        let job = self.jobs.get_mut(id)?;
        if job.state.is_terminal() {
            return None;
        }
        job.state = state;
        job.error = error.clone();
        let t = now_ms();
        job.finished_ms = Some(t);
        let film = Arc::new(job.run.take()?.film);
        job.final_film = Some(film.clone());
        let fin = Finished {
            id: id.to_string(),
            state,
            finished_ms: t,
            error,
            non_finite_json: job.non_finite_json(),
            film,
        };
        // Leases of the job are dead; results for them are discarded.
        let leases = &mut self.leases;
        self.live_ids.retain(|lid| match leases.get_mut(lid) {
            Some(l) if l.job_id == id => {
                l.live = false;
                false
            }
            Some(_) => true,
            None => false,
        });
        self.emit_state(id);
        Some(fin)
    }

    pub fn cancel(&mut self, id: &str) -> Option<Finished> {
        self.finish(id, JobState::Canceled, None)
    }

    /// Returns the units of expired leases to the queue; forgets lease
    /// records long dead. Returns jobs failed by repeated expiry. Costs the
    /// deadlines and records that came due, not every lease record.
    pub fn reap(&mut self, now: Instant) -> Vec<Finished> {
        let mut expired = Vec::new();
        while self
            .deadlines
            .peek()
            .is_some_and(|Reverse((d, _))| *d <= now)
        {
            let Some(Reverse((_, id))) = self.deadlines.pop() else {
                break;
            };
            // Extended since (a later entry stands for it), ended or
            // forgotten: nothing to do.
            if self
                .leases
                .get(&id)
                .is_some_and(|l| l.live && l.deadline <= now)
            {
                expired.push(id);
            }
        }
        let mut out = Vec::new();
        for id in expired {
            if let Some(l) = self.end_lease(&id) {
                tracing::info!(lease = %id, job = %l.job_id, unit = l.unit, "lease expired");
                inc(&self.metrics.units_expired, 1);
                if let Some(f) = self.count_failure(&l, "lease expired (worker lost)") {
                    out.push(f);
                }
            }
        }
        // Dead leases are kept a while so late results still land.
        let keep = self.retention();
        while self.forget.peek().is_some_and(|Reverse((t, _))| *t <= now) {
            let Some(Reverse((_, id))) = self.forget.pop() else {
                break;
            };
            if self.leases.get(&id).is_some_and(|l| l.live) {
                self.forget.push(Reverse((now + keep, id)));
            } else {
                self.leases.remove(&id);
            }
        }
        let stale = Duration::from_secs(3600);
        self.workers
            .retain(|_, w| now.saturating_duration_since(w.last_seen) < stale);
        out
    }

    /// Every known worker; one not heard from for `offline_after` is
    /// offline.
    pub fn worker_views(&self, now: Instant, offline_after: Duration) -> Vec<WorkerView> {
        let mut current: HashMap<&str, Vec<CurrentUnit>> = HashMap::new();
        for l in self.live_ids.iter().filter_map(|id| self.leases.get(id)) {
            let Some((rect, samples)) = self
                .jobs
                .get(&l.job_id)
                .and_then(|j| j.run.as_ref())
                .and_then(|r| r.layout.unit(l.unit))
            else {
                continue;
            };
            current.entry(&l.worker_id).or_default().push(CurrentUnit {
                job_id: l.job_id.clone(),
                unit: l.unit,
                rect,
                samples: SampleRange {
                    start: samples.start,
                    end: samples.end,
                },
            });
        }
        let mut out: Vec<WorkerView> = self
            .workers
            .iter()
            .map(|(id, w)| {
                let mut cur = current.remove(id.as_str()).unwrap_or_default();
                cur.sort_by(|a, b| (&a.job_id, a.unit).cmp(&(&b.job_id, b.unit)));
                let age = now.saturating_duration_since(w.last_seen);
                let state = if age > offline_after {
                    WorkerState::Offline
                } else if cur.is_empty() {
                    WorkerState::Idle
                } else {
                    WorkerState::Rendering
                };
                WorkerView {
                    id: id.clone(),
                    name: w.name.clone(),
                    state,
                    slots: w.slots,
                    current: cur,
                    units_done: w.units_done,
                    samples_done: w.samples_done,
                    samples_per_second: w.rate,
                    last_seen_seconds: age.as_secs_f64(),
                }
            })
            .collect();
        out.sort_by(|a, b| (&a.name, &a.id).cmp(&(&b.name, &b.id)));
        out
    }

    /// `(state, jobs)` for every job state.
    pub fn job_counts(&self) -> Vec<(&'static str, u64)> {
        use JobState::*;
        [Queued, Running, Completed, Failed, Canceled]
            .into_iter()
            .map(|st| {
                let n = self.jobs.values().filter(|j| j.state == st).count() as u64;
                (st.name(), n)
            })
            .collect()
    }

    /// Number of live leases (for tests and metrics).
    pub fn live_leases(&self) -> usize {
        self.live_ids.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::{Limits, SettingsOverrides};
    use crate::scene::model::SceneDefaults;

    /// A job of `w x h` pixels in 4x4 tiles, one pass.
    fn job(sched: &Scheduler, id: &str, priority: i32, w: u32, h: u32) -> JobEntry {
        let settings = SettingsOverrides {
            width: Some(w),
            height: Some(h),
            tile: Some(4),
            spp: Some(1),
            ..Default::default()
        }
        .resolve(&SceneDefaults::default(), &Limits::default())
        .expect("valid settings");
        JobEntry::new(NewJob {
            id: id.into(),
            seq: sched.next_seq,
            name: id.into(),
            priority,
            scene_hash: "h".into(),
            scene_json: Arc::new(Vec::new()),
            settings,
            created_ms: 0,
            idempotency_key: None,
            request_hash: None,
        })
    }

    #[test]
    fn lease_table_finds_removes_and_spreads_records() {
        let mut t = LeaseTable::default();
        let now = Instant::now();
        let entry = |unit| LeaseEntry {
            job_id: "j".into(),
            unit,
            worker_id: "w".into(),
            deadline: now,
            live: true,
            issued: now,
        };
        for i in 0..2000u32 {
            t.insert(new_id("l_"), entry(i));
        }
        let ids: Vec<String> = t.iter().map(|(k, _)| k.clone()).collect();
        assert_eq!(ids.len(), 2000);
        let used = t.shards.iter().filter(|m| !m.is_empty()).count();
        assert_eq!(used, LeaseTable::SHARDS, "every shard gets records");
        for id in &ids {
            assert!(t.get(id).is_some());
            if let Some(l) = t.get_mut(id) {
                l.live = false;
            }
        }
        assert!(t.iter().all(|(_, l)| !l.live));
        assert!(t.get("l_not-a-lease").is_none());
        for id in &ids[..1000] {
            t.remove(id);
        }
        assert_eq!(t.iter().count(), 1000);
        assert!(ids[..1000].iter().all(|id| t.get(id).is_none()));
        assert!(ids[1000..].iter().all(|id| t.get(id).is_some()));
    }

    /// `live_ids` names exactly the records that say `live`.
    fn check_live(s: &Scheduler) {
        let live: HashSet<String> = s
            .leases
            .iter()
            .filter(|(_, l)| l.live)
            .map(|(id, _)| id.clone())
            .collect();
        assert_eq!(live, s.live_ids);
    }

    fn sched(lease: Duration) -> Scheduler {
        Scheduler::new(SchedConfig {
            lease,
            ..SchedConfig::default()
        })
    }

    #[test]
    fn a_batch_takes_units_in_the_order_single_leases_would() {
        let now = Instant::now();
        let mut a = sched(Duration::from_secs(30));
        let mut b = sched(Duration::from_secs(30));
        for s in [&mut a, &mut b] {
            // Two units in the old low-priority job, three in the new high one.
            let j = job(s, "low", 0, 8, 4);
            s.add_job(j);
            let j = job(s, "high", 5, 12, 4);
            s.add_job(j);
        }
        let batch: Vec<(String, u32)> = a
            .lease_many("w", 4, now)
            .into_iter()
            .map(|g| (g.lease.job_id, g.lease.unit))
            .collect();
        let singles: Vec<(String, u32)> = (0..4)
            .filter_map(|_| b.lease("w", now))
            .map(|g| (g.lease.job_id, g.lease.unit))
            .collect();
        assert_eq!(batch, singles);
        let want: Vec<(String, u32)> = vec![
            ("high".into(), 0),
            ("high".into(), 1),
            ("high".into(), 2),
            ("low".into(), 0),
        ];
        assert_eq!(batch, want);
        assert_eq!(a.lease_many("w", 4, now).len(), 1, "one unit was left");
        assert!(a.lease("w", now).is_none());
    }

    #[test]
    fn reap_expires_only_passed_deadlines_and_heartbeats_extend_them() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        let j = job(&s, "j", 0, 8, 4);
        s.add_job(j);
        let a = s.lease("w", t0).expect("unit 0").lease.lease_id;
        let b = s.lease("w", t0).expect("unit 1").lease.lease_id;
        // `a` is heartbeated half-way; `b` is not.
        let hb = s.heartbeat(&a, t0 + lease / 2).expect("known lease");
        assert!(!hb.cancel);
        assert!(s.reap(t0 + lease - Duration::from_millis(1)).is_empty());
        assert_eq!(s.live_leases(), 2);
        s.reap(t0 + lease);
        assert_eq!(s.live_leases(), 1, "b expired, a was extended");
        check_live(&s);
        assert_eq!(s.metrics.units_expired.load(Ordering::Relaxed), 1);
        // b's unit is open again and leased next.
        assert_eq!(s.lease("w2", t0 + lease).map(|g| g.lease.unit), Some(1));
        s.reap(t0 + lease / 2 + lease);
        assert_eq!(
            s.metrics.units_expired.load(Ordering::Relaxed),
            2,
            "a expired at its extended deadline"
        );
        // An expired lease's record is kept, so its late result still lands.
        assert!(matches!(s.result_target(&b), ResultTarget::Open { .. }));
        check_live(&s);
        // The unit leased to w2 is held until its job ends.
        let views = s.worker_views(t0 + lease, lease);
        let current: usize = views.iter().map(|v| v.current.len()).sum();
        assert_eq!(current, 1);
        assert!(s.cancel("j").is_some());
        assert_eq!(s.live_leases(), 0, "a job's end kills its leases");
        check_live(&s);
        let views = s.worker_views(t0 + lease, lease);
        assert!(views.iter().all(|v| v.current.is_empty()));
    }

    #[test]
    fn dead_lease_records_are_forgotten_after_the_retention_live_ones_are_not() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(1);
        let mut s = sched(lease);
        let keep = s.retention();
        let j = job(&s, "j", 0, 8, 4);
        s.add_job(j);
        let done = s.lease("w", t0).expect("unit 0").lease.lease_id;
        let held = s.lease("w", t0).expect("unit 1").lease.lease_id;
        let ResultTarget::Open {
            job_id, unit, rect, ..
        } = s.result_target(&done)
        else {
            panic!("open unit expected");
        };
        let mut tile = TileBuffer::new(rect);
        for p in &mut tile.pixels {
            p.count = 1;
        }
        assert!(matches!(
            s.merge(&done, &job_id, unit, &tile),
            MergeOutcome::Merged(None)
        ));
        // `held` stays live by heartbeats all along.
        let mut t = t0;
        while t < t0 + keep + keep / 2 {
            t += lease / 2;
            assert!(!s.heartbeat(&held, t).expect("still known").cancel);
            s.reap(t);
            if t < t0 + keep {
                assert_eq!(s.result_target(&done), ResultTarget::Duplicate);
            }
        }
        assert_eq!(s.result_target(&done), ResultTarget::Unknown, "forgotten");
        assert!(matches!(s.result_target(&held), ResultTarget::Open { .. }));
        assert_eq!(s.live_leases(), 1);
        check_live(&s);
    }
}
