//! The coordinator's in-memory scheduling state: jobs, their work units, the
//! leases on them and the workers. Pure and synchronous (no I/O): the API
//! layer calls it under one mutex and persists what it returns.
//!
//! A job's units are `pass x tile`, numbered pass-major, so leasing the
//! lowest open index first renders the whole frame at low sample count
//! before any refinement (a quick full preview).
//!
//! This file holds the [`Scheduler`]: leases, heartbeats, merges, expiries
//! and the workers; [`job`] holds one job's state ([`JobEntry`]) and what
//! is reported of it.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap, HashSet};
use std::ops::Range;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::{Notify, broadcast};

use crate::farm::coordinator::lease_id::{self, LeaseKey};
use crate::farm::metrics::{Metrics, inc};
use crate::farm::protocol::{
    CurrentUnit, HeartbeatReply, JobEvent, JobState, Lease, REASON_ENDED_BY_WORKER,
    REASON_RE_LEASED, SampleRange, WorkerState, WorkerView,
};
use crate::farm::store::REMEMBERED_WORKERS;
use crate::render::{Film, Rect, TileBuffer};

pub mod by_seq;
pub mod job;

pub use job::{EndSummary, JobEntry, Layout, NewJob, RunData};

/// Most workers listed ([`Scheduler::workers`]) after a registration
/// grew the list an eighth past it: the longest silent of those holding
/// no lease are taken off (`Scheduler::unlist_the_longest_silent`).
pub const MAX_LISTED_WORKERS: usize = REMEMBERED_WORKERS;

pub fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}

/// A fresh job id, `prefix` and 20 hex digits: a counter, the time and the
/// process id, hashed, so ids do not collide across restarts. (Lease and
/// worker ids come from [`lease_id`].)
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
    h.update(&std::process::id().to_le_bytes());
    format!("{prefix}{}", &h.finalize().to_hex().as_str()[..20])
}

#[derive(Debug, Clone, Copy)]
pub struct SchedConfig {
    pub lease: Duration,
    /// Failures (reported or expired leases) of one unit that fail its job.
    pub max_unit_failures: u32,
    /// Failures of one worker on one job, within `worker_failure_window`
    /// of each other, that keep it off that job.
    pub max_worker_failures: u32,
    /// How long a worker's failure on a job counts towards
    /// `max_worker_failures`: two blips hours apart say nothing about the
    /// worker, and kept it off a long job for good.
    pub worker_failure_window: Duration,
    /// Pixels of the films that running jobs may hold together (64 bytes
    /// a pixel). A job that holds none yet starts only while its own fits
    /// beside them, or when no job holds one: otherwise every job a
    /// higher priority overtook would keep its film, without bound.
    pub max_film_pixels: u64,
}

impl Default for SchedConfig {
    fn default() -> Self {
        SchedConfig {
            lease: Duration::from_secs(30),
            max_unit_failures: 3,
            max_worker_failures: 2,
            worker_failure_window: Duration::from_secs(600),
            // Two frames of the largest size a job may have.
            max_film_pixels: 2 * crate::render::Limits::default().max_pixels,
        }
    }
}

/// Rays a sample can trace, at most, as `/metrics` counts them: far past
/// any path's (64 bounces, each with its light connection through the
/// portal chains and its disc points).
const RAYS_PER_SAMPLE_MAX: u64 = 1 << 24;

/// An unfinished job's place in the order jobs are served
/// ([`JobEntry::rank`]), its id last so that every key is its own.
type Ranked = ((std::cmp::Reverse<i32>, u64), String);

fn ranked(j: &JobEntry) -> Ranked {
    (j.rank(), j.id.clone())
}

/// A live lease: granted and not yet ended (completed, expired, released,
/// failed, or its job ended). Dead leases leave no record: their ids still
/// name their unit (see [`lease_id`]).
#[derive(Debug, Clone)]
struct LeaseEntry {
    job_id: String,
    unit: u32,
    /// Who renders it: its grantee, or for a resumed lease the worker
    /// whose heartbeat resumed it (`None` if that heartbeat did not say).
    worker_id: Option<String>,
    deadline: Instant,
    /// When granted, or when resumed.
    issued: Instant,
    /// Extended by a heartbeat at least once: its worker knew of it.
    beaten: bool,
    /// Taken back by a heartbeat after a restart: rendered partly before
    /// this process granted anything, so its time is no measure of speed.
    resumed: bool,
}

/// A lease whose expiry counted a failure, kept a while in case its worker
/// turns out to have been paused ([`Scheduler::expired`]).
#[derive(Debug, Clone)]
struct Expiry {
    at: Instant,
    counted: Counted,
    worker_id: Option<String>,
    /// When it was granted, if this process timed all of its rendering (a
    /// lease it granted, not one resumed): a late result's time, so its
    /// samples count towards the job's rate and its worker's speed.
    issued: Option<Instant>,
}

/// What a count of a failure counted: its unit's failure, and its worker's
/// (not when it was one of the worker's expiries in one outage).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Counted {
    unit: bool,
    worker: bool,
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
    /// Said it stopped ([`Scheduler::leave`]): offline, and its id retired
    /// (a call under it is an unknown worker's).
    pub left: bool,
    /// Said it is stopping ([`Scheduler::release_at_stop`]): granted
    /// nothing more, and a long poll of its is answered empty at once. Its
    /// heartbeats and results are taken as before, until it leaves.
    pub stopping: bool,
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
            left: false,
            stopping: false,
        }
    }
}

/// A job that reached a terminal state inside the scheduler; the caller
/// persists it.
#[derive(Debug, Clone)]
pub struct Finished {
    pub id: String,
    pub state: JobState,
    pub finished_ms: u64,
    pub error: Option<String>,
    /// Taken as the job ended; nothing changes it after.
    pub end_summary: EndSummary,
    /// `None` when no unit was merged (the stored film is then empty).
    pub film: Option<Arc<Film>>,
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
        /// Who renders the live lease: its grantee, or the worker whose
        /// heartbeat resumed it; none for a lease from before a restart
        /// that no named heartbeat resumed.
        worker_id: Option<String>,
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
    /// The jobs not ended (queued or running), in the order they are
    /// served ([`JobEntry::rank`]): what a lease and the queue bound look
    /// at, so the jobs that ended before, kept until `--keep-finished-secs`
    /// (by default, always), cost them nothing, and a lease looks at the
    /// jobs ahead of the one it takes, not at every job queued (clearing N
    /// one-unit jobs was O(N²)). Kept by [`Scheduler::add_job`],
    /// [`Scheduler::finish`] and [`Scheduler::remove_job`].
    unfinished: std::collections::BTreeSet<Ranked>,
    /// Work units of the jobs in `unfinished` ([`Scheduler::open_units`]).
    unfinished_units: u64,
    /// The scenes of the jobs in `unfinished` ([`Scheduler::open_scene_bytes`]).
    unfinished_scenes: SceneRefs,
    /// The unfinished jobs that hold a film, or will
    /// ([`JobEntry::holds_film`]), and their pixels: the film budget's use,
    /// without a walk of every job ([`Scheduler::note_film`]). In rank
    /// order, as `unfinished`: while the budget is full, a lease walks
    /// these alone.
    filmed: std::collections::BTreeSet<Ranked>,
    filmed_pixels: u64,
    /// Pixels of the films of ended jobs kept until their end is stored
    /// ([`JobEntry::final_film`], [`Scheduler::end_stored`]): in the budget
    /// too. Out of it, a disk refusing the ends' writes kept them in memory
    /// while new jobs started films beside them.
    ending_pixels: u64,
    /// The ended jobs by end time (ms since the epoch), earliest first:
    /// what [`Scheduler::forget_ended_before`] looks at. Kept with
    /// `unfinished`.
    ended: std::collections::BTreeSet<(u64, String)>,
    /// Every job by state and sequence number: a page of the job list and
    /// the metrics' counts, without a walk of every job. Kept wherever a
    /// job's state changes.
    by_seq: by_seq::BySeq,
    /// The live leases by id: at most the units the workers hold. Keyed
    /// with foldhash: only the coordinator mints the keys inserted (a made-up
    /// id only misses), so a DoS-resistant hash buys nothing here.
    leases: HashMap<String, LeaseEntry, foldhash::fast::RandomState>,
    /// Signs lease ids ([`lease_id`]).
    lease_key: LeaseKey,
    /// Makes every lease id distinct; starts at random, so ids differ across
    /// restarts too.
    nonce: u64,
    /// A deadline for each lease, at or before its own, earliest first:
    /// pushed when a lease is granted (or resumed), not when it is extended.
    /// An entry that comes up for a lease extended since is pushed again at
    /// the lease's deadline, and one for a lease that ended is dropped, so
    /// [`Scheduler::reap`] touches only the deadlines that passed. (A push at
    /// every heartbeat left entries behind as fast as a worker beat, for a
    /// lease each.)
    deadlines: BinaryHeap<Reverse<(Instant, String)>>,
    /// Leases their worker's own word ended (a reported failure, a rejected
    /// result, a release), and when: a heartbeat already on its way must
    /// not take the unit back, or the lease would expire unheard, a second
    /// failure for one. Kept for [`Scheduler::closed_for`].
    closed: HashMap<String, Instant>,
    /// Leases whose expiry counted a failure, when, what it counted and
    /// against which worker: a heartbeat on its way may still resume one,
    /// which takes the count back. Kept for [`Scheduler::closed_for`].
    expired: HashMap<String, Expiry>,
    /// Jobs started and not yet handed to [`Scheduler::take_started`].
    started: Vec<(String, u64)>,
    pub workers: HashMap<String, WorkerEntry>,
    /// Name and slots of workers registered before a restart, from the
    /// store: a worker that calls again is taken back under them.
    remembered: HashMap<String, (String, u32)>,
    /// Above this many listed workers a registration unlists some
    /// (`Scheduler::unlist_the_longest_silent`).
    unlist_above: usize,
    /// Ids of workers that left ([`Scheduler::leave`]) and are no longer
    /// listed (an hour on, or before a restart): still retired. At most
    /// [`REMEMBERED_WORKERS`], as the store's rows.
    retired: HashSet<String>,
    pub idempotency: HashMap<String, String>,
    /// Since when units are held back ([`JobEntry::hold_back`]); a lease
    /// later they are open again ([`Scheduler::reap`]).
    held_since: Option<Instant>,
    /// The scene texts jobs hold, by hash ([`Scheduler::share_scene`]).
    scenes: HashMap<String, std::sync::Weak<Vec<u8>>>,
    /// Entries left at the last sweep of `scenes`.
    scenes_kept: usize,
    pub next_seq: u64,
    /// Work units of submissions checked against `--max-open-units` but
    /// not yet queued (their store write in flight): counted with the
    /// unfinished jobs' so that concurrent submissions cannot all pass the
    /// bound at once.
    pub reserved_units: u64,
    /// The scenes of submissions checked against `--max-open-jobs` and
    /// `--max-open-scene-bytes` but not queued yet (counted once with the
    /// unfinished jobs' scenes, [`Scheduler::scene_bytes_with_reserved`]).
    pub reserved_scenes: SceneRefs,
    /// Wakes long-polling lease requests when work may have appeared.
    pub work: Arc<Notify>,
    /// Units the parked long polls wait for, for their workers' idle render
    /// threads ([`Scheduler::park`]): units to queue go to others only
    /// beyond them.
    parked: u64,
    /// Long polls parked now, for `/metrics`.
    parked_polls: u64,
    pub events: broadcast::Sender<Arc<JobEvent>>,
    pub metrics: Arc<Metrics>,
}

/// The scenes a set of jobs holds, by hash: how many jobs hold each and its
/// bytes, and the totals (every job, each scene's bytes once).
#[derive(Debug, Default)]
pub struct SceneRefs {
    by_hash: HashMap<String, (u64, u64)>,
    /// The jobs in the set.
    pub jobs: u64,
    /// The bytes of its scenes, each once.
    pub bytes: u64,
}

impl SceneRefs {
    /// A job of scene `hash`, of `bytes`, joins the set.
    pub fn add(&mut self, hash: &str, bytes: u64) {
        let held = self.by_hash.entry(hash.to_owned()).or_insert((0, bytes));
        if held.0 == 0 {
            self.bytes = self.bytes.saturating_add(bytes);
        }
        held.0 += 1;
        self.jobs += 1;
    }

    /// A job of scene `hash` leaves the set (none of it: nothing changes).
    pub fn remove(&mut self, hash: &str) {
        let Some(held) = self.by_hash.get_mut(hash) else {
            return;
        };
        held.0 -= 1;
        self.jobs = self.jobs.saturating_sub(1);
        if held.0 == 0 {
            self.bytes = self.bytes.saturating_sub(held.1);
            self.by_hash.remove(hash);
        }
    }

    pub fn contains(&self, hash: &str) -> bool {
        self.by_hash.contains_key(hash)
    }

    pub fn is_empty(&self) -> bool {
        self.by_hash.is_empty()
    }
}

impl Scheduler {
    /// A scheduler whose lease ids are signed with `lease_key` (the store's,
    /// so that they outlive a restart).
    pub fn new(cfg: SchedConfig, lease_key: LeaseKey) -> Scheduler {
        let nonce = getrandom::u64().unwrap_or_else(|_| {
            SystemTime::now()
                .duration_since(UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0)
        });
        Scheduler {
            cfg,
            jobs: HashMap::new(),
            unfinished: Default::default(),
            unfinished_units: 0,
            unfinished_scenes: SceneRefs::default(),
            filmed: std::collections::BTreeSet::new(),
            filmed_pixels: 0,
            ending_pixels: 0,
            ended: Default::default(),
            leases: HashMap::default(),
            lease_key,
            nonce,
            deadlines: BinaryHeap::new(),
            closed: HashMap::new(),
            expired: HashMap::new(),
            started: Vec::new(),
            workers: HashMap::new(),
            remembered: HashMap::new(),
            retired: HashSet::new(),
            unlist_above: MAX_LISTED_WORKERS + MAX_LISTED_WORKERS / 8,
            idempotency: HashMap::new(),
            scenes: HashMap::new(),
            scenes_kept: 0,
            held_since: None,
            next_seq: 1,
            by_seq: by_seq::BySeq::default(),
            reserved_units: 0,
            reserved_scenes: SceneRefs::default(),
            work: Arc::new(Notify::new()),
            parked: 0,
            parked_polls: 0,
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

    pub fn add_job(&mut self, mut job: JobEntry) {
        if let Some(run) = job.run.as_mut() {
            self.share_scene(&job.scene_hash, &mut run.scene_json);
            if !run.held_back.is_empty() {
                self.held_since.get_or_insert_with(Instant::now);
            }
        }
        // Saturating: a seq is a stored number, and `u64::MAX + 1` panicked.
        self.next_seq = self.next_seq.max(job.seq.saturating_add(1));
        if let Some(k) = &job.idempotency_key {
            self.idempotency.insert(k.clone(), job.id.clone());
        }
        let id = job.id.clone();
        self.by_seq.insert(job.seq, &id, job.state);
        let runnable = job.run.is_some() && !job.state.is_terminal();
        if job.state.is_terminal() {
            self.ended
                .insert((job.finished_ms.unwrap_or(0), id.clone()));
        } else if self.unfinished.insert(ranked(&job)) {
            self.unfinished_units = self.unfinished_units.saturating_add(job.units_total);
            self.unfinished_scenes.add(&job.scene_hash, job.scene_bytes);
        }
        self.jobs.insert(id.clone(), job);
        self.note_film(&id);
        #[cfg(test)]
        self.check_index();
        self.emit_state(&id);
        if runnable {
            self.work.notify_waiters();
        }
    }

    /// Serving begins: the hold-back of restored units runs from now, not
    /// from the restore. Restoring a big store and writing the ends it
    /// found can take longer than a lease, and every held unit was then
    /// open at the first reap, before a worker of before could say it
    /// still renders it.
    pub fn serving_started(&mut self, now: Instant) {
        if self.held_since.is_some() {
            self.held_since = Some(now);
        }
    }

    /// A lease after units were held back at a restart, their workers of
    /// before have resumed what they still render (their heartbeats come
    /// every third of a lease): the rest are open like any other unit.
    /// Held back for good, a high-priority job restored with units whose
    /// workers died with the coordinator waited behind every other job's
    /// units, its film held meanwhile.
    fn release_held(&mut self, now: Instant) {
        let Some(since) = self.held_since else {
            return;
        };
        if now.saturating_duration_since(since) < self.cfg.lease {
            return;
        }
        self.held_since = None;
        let mut any = false;
        for (_, id) in &self.unfinished {
            if let Some(run) = self.jobs.get_mut(id).and_then(|j| j.run.as_mut()) {
                any |= !run.held_back.is_empty();
                let held = std::mem::take(&mut run.held_back);
                run.open.extend(held);
            }
        }
        if any {
            self.work.notify_waiters();
        }
    }

    /// Points `json` at the copy of scene `hash` that another job holds,
    /// if one does, else makes it the copy to share: jobs of one scene hold
    /// one (a client queuing many small jobs of a 1 MiB scene held a
    /// mebibyte per job). A lost scene (empty) is left alone. Entries
    /// whose jobs are all gone are dropped each time the map doubles.
    fn share_scene(&mut self, hash: &str, json: &mut Arc<Vec<u8>>) {
        if json.is_empty() {
            return;
        }
        if let Some(live) = self.scenes.get(hash).and_then(std::sync::Weak::upgrade) {
            *json = live;
            return;
        }
        if self.scenes.len() >= 2 * self.scenes_kept.max(64) {
            self.scenes.retain(|_, w| w.strong_count() > 0);
            self.scenes_kept = self.scenes.len();
        }
        self.scenes.insert(hash.to_owned(), Arc::downgrade(json));
    }

    /// The text of scene `hash` that unfinished jobs hold, if any does
    /// (as `share_scene` keeps them): found by hash, not by walking every
    /// job.
    pub fn live_scene(&self, hash: &str) -> Option<Arc<Vec<u8>>> {
        self.scenes.get(hash).and_then(std::sync::Weak::upgrade)
    }

    /// Notes that job `id` holds a film now, or will, if it is unfinished
    /// ([`Scheduler::filmed`]): when it is added, started, or given a film.
    fn note_film(&mut self, id: &str) {
        if let Some(j) = self.jobs.get(id)
            && !j.state.is_terminal()
            && j.holds_film()
            && self.filmed.insert(ranked(j))
        {
            self.filmed_pixels = self.filmed_pixels.saturating_add(j.pixels());
        }
    }

    /// Takes job `id` out of the unfinished jobs' indexes, as it ends or
    /// is removed.
    fn unlist(&mut self, id: &str) {
        let Some(j) = self.jobs.get(id) else {
            return;
        };
        if self.unfinished.remove(&ranked(j)) {
            self.unfinished_units = self.unfinished_units.saturating_sub(j.units_total);
            self.unfinished_scenes.remove(&j.scene_hash);
        }
        if self.filmed.remove(&ranked(j)) {
            self.filmed_pixels = self.filmed_pixels.saturating_sub(j.pixels());
        }
    }

    /// The indexes of the unfinished jobs agree with the jobs: the tests
    /// check after every change.
    #[cfg(test)]
    fn check_index(&self) {
        let live = || self.jobs.values().filter(|j| !j.state.is_terminal());
        let unfinished: std::collections::BTreeSet<Ranked> = live().map(ranked).collect();
        assert_eq!(self.unfinished, unfinished);
        assert_eq!(
            self.unfinished_units,
            live().map(|j| j.units_total).sum::<u64>()
        );
        let scenes: HashMap<&str, u64> = live()
            .map(|j| (j.scene_hash.as_str(), j.scene_bytes))
            .collect();
        assert_eq!(self.unfinished_scenes.by_hash.len(), scenes.len());
        assert_eq!(self.unfinished_scenes.bytes, scenes.values().sum::<u64>());
        assert_eq!(self.unfinished_scenes.jobs, live().count() as u64);
        let filmed: std::collections::BTreeSet<Ranked> =
            live().filter(|j| j.holds_film()).map(ranked).collect();
        assert_eq!(self.filmed, filmed);
        let pixels: u64 = live()
            .filter(|j| j.holds_film())
            .map(JobEntry::pixels)
            .sum();
        assert_eq!(self.filmed_pixels, pixels);
        let ending: u64 = self
            .jobs
            .values()
            .filter(|j| j.final_film.is_some())
            .map(JobEntry::pixels)
            .sum();
        assert_eq!(self.ending_pixels, ending);
        let by_seq: std::collections::BTreeSet<(u64, String, &str)> = self
            .jobs
            .values()
            .map(|j| (j.seq, j.id.clone(), j.state.name()))
            .collect();
        assert_eq!(self.by_seq.entries(), by_seq);
    }

    /// Removes a job that could not be made durable.
    pub fn remove_job(&mut self, id: &str) {
        self.unlist(id);
        if let Some(j) = self.jobs.remove(id) {
            if j.final_film.is_some() {
                self.ending_pixels = self.ending_pixels.saturating_sub(j.pixels());
            }
            self.by_seq.remove(j.seq, &j.id, j.state);
            // (Keyed as `add_job` and `finish` keyed it.)
            self.ended.remove(&(j.finished_ms.unwrap_or(0), j.id));
            if let Some(k) = j.idempotency_key {
                self.idempotency.remove(&k);
            }
        }
        #[cfg(test)]
        self.check_index();
    }

    /// Forgets up to `max` of the jobs that ended before `cutoff_ms` (ms
    /// since the epoch) and whose end is stored, earliest first, whose
    /// stored films add up to at most `max_bytes` (always at least one
    /// job), and returns their ids, and whether more were due: the caller
    /// removes them from the store. A job whose end is not stored yet waits
    /// for a later call.
    pub fn forget_ended_before(
        &mut self,
        cutoff_ms: u64,
        max: usize,
        max_bytes: u64,
    ) -> (Vec<String>, bool) {
        let (mut due, mut bytes, mut more) = (Vec::new(), 0u64, false);
        for (_, id) in self.ended.iter().take_while(|(t, _)| *t < cutoff_ms) {
            let Some(j) = self.jobs.get(id).filter(|j| j.end_stored) else {
                continue;
            };
            let with = bytes.saturating_add(j.stored_film_bytes);
            if due.len() == max || (!due.is_empty() && with > max_bytes) {
                more = true;
                break;
            }
            bytes = with;
            due.push(id.clone());
        }
        for id in &due {
            self.remove_job(id);
        }
        (due, more)
    }

    pub fn register(&mut self, name: String, slots: u32) -> String {
        self.nonce = self.nonce.wrapping_add(1);
        let id = lease_id::mint_worker(&self.lease_key, self.nonce);
        self.workers
            .insert(id.clone(), WorkerEntry::new(name, slots, Instant::now()));
        if self.workers.len() > self.unlist_above {
            self.unlist_the_longest_silent();
        }
        id
    }

    /// Takes the workers silent longest, of those holding no lease, off the
    /// list down to [`MAX_LISTED_WORKERS`], as [`Scheduler::reap`] takes
    /// those silent for an hour: a worker that registers in a loop (a bug,
    /// or a crash loop of many) grew the list, `GET /v1/workers` and
    /// `/metrics` with each registration for an hour.
    fn unlist_the_longest_silent(&mut self) {
        let holding: HashSet<&str> = self
            .leases
            .values()
            .filter_map(|l| l.worker_id.as_deref())
            .collect();
        let mut idle: Vec<(Instant, String)> = self
            .workers
            .iter()
            // (A stopping worker, unlisted, would be granted units again.)
            .filter(|(id, w)| !holding.contains(id.as_str()) && !w.stopping)
            .map(|(id, w)| (w.last_seen, id.clone()))
            .collect();
        idle.sort_unstable();
        let excess = self.workers.len().saturating_sub(MAX_LISTED_WORKERS);
        for (_, id) in idle.into_iter().take(excess) {
            self.unlist_worker(id);
        }
        // An eighth over what is left, so that the sort is paid once per
        // many registrations, also when few could go.
        self.unlist_above = self.workers.len().max(MAX_LISTED_WORKERS) + MAX_LISTED_WORKERS / 8;
    }

    /// Takes a worker off the list, not out of mind: one that calls again
    /// is taken back under its name, as after a restart; one that left
    /// stays retired.
    fn unlist_worker(&mut self, id: String) {
        let Some(w) = self.workers.remove(&id) else {
            return;
        };
        if w.left {
            self.retire_worker(id);
        } else if self.remembered.len() < REMEMBERED_WORKERS {
            self.remembered.insert(id, (w.name, w.slots));
        }
    }

    /// Remembers a worker registered before a restart ([`Store::load_workers`]).
    ///
    /// [`Store::load_workers`]: crate::farm::store::Store::load_workers
    pub fn remember_worker(&mut self, id: String, name: String, slots: u32) {
        self.remembered.insert(id, (name, slots));
    }

    /// Whether `id` registered here, or with this data folder's coordinator
    /// before a restart (its id is made under the lease key). Anything else
    /// (another farm's id, or one from before the key was replaced for a
    /// new renderer) must register again.
    pub fn knows_worker(&self, id: &str) -> bool {
        !self.is_retired(id)
            && (self.workers.contains_key(id) || lease_id::is_worker(&self.lease_key, id))
    }

    /// Whether worker `id` left ([`Scheduler::leave`]), listed still or not.
    fn is_retired(&self, id: &str) -> bool {
        self.workers
            .get(id)
            .map_or_else(|| self.retired.contains(id), |w| w.left)
    }

    /// Retires the id of a worker that left before a restart
    /// ([`Store::load_workers`]).
    ///
    /// [`Store::load_workers`]: crate::farm::store::Store::load_workers
    pub fn retire_worker(&mut self, id: String) {
        if self.retired.len() < REMEMBERED_WORKERS {
            self.retired.insert(id);
        }
    }

    /// The job and unit of lease `id`: from its record while it lives, else
    /// from the id itself if it is one of ours.
    fn unit_of<'a>(&'a self, id: &'a str) -> Option<(&'a str, u32)> {
        match self.leases.get(id) {
            Some(l) => Some((l.job_id.as_str(), l.unit)),
            None => lease_id::open(&self.lease_key, id),
        }
    }

    /// Notes that `worker_id` called.
    fn touch_worker(&mut self, worker_id: &str, now: Instant) {
        match self.workers.get_mut(worker_id) {
            Some(w) => w.last_seen = now,
            // Workers survive a coordinator restart; take them back under
            // the name they registered with.
            None => {
                let (name, slots) = self
                    .remembered
                    .remove(worker_id)
                    .unwrap_or_else(|| (String::new(), 1));
                self.workers
                    .insert(worker_id.to_string(), WorkerEntry::new(name, slots, now));
            }
        }
    }

    /// The job `worker_id` should take its next unit from: highest
    /// priority first, then oldest, among those with open units that have
    /// not kept the worker off.
    ///
    /// Jobs that hold no film yet start in that order too, each only once
    /// its film fits beside those of the jobs that do
    /// ([`SchedConfig::max_film_pixels`]): while the first of them does not
    /// fit, none starts (a smaller one behind it would keep the budget
    /// full, and it would never start), and the running jobs go on.
    ///
    /// Units held back after a restart ([`JobEntry::hold_back`]) go last
    /// of all, after every job's open units: a job with only those is
    /// picked only when no job has an open unit, and then says so (`true`).
    /// A higher-priority job's held-back units went first, to be told
    /// "re-leased" at the next heartbeat of the worker rendering them.
    ///
    /// `skip` lists jobs whose waiting units `worker_id` all failed, while
    /// another worker may take them ([`Scheduler::grant`]).
    fn pick_job(&self, worker_id: &str, now: Instant, skip: &[String]) -> Option<(String, bool)> {
        let held_only = |j: &JobEntry| j.run.as_ref().is_none_or(|r| r.open.is_empty());
        // In rank order: the first with open units, else the first with
        // held-back ones.
        let mut first_held = None;
        for j in self
            .leasable_jobs(worker_id, now)
            .filter(|j| !skip.contains(&j.id))
        {
            if !held_only(j) {
                return Some((j.id.clone(), false));
            }
            first_held.get_or_insert(j);
        }
        first_held.map(|j| (j.id.clone(), true))
    }

    /// The unfinished jobs [`Scheduler::pick_job`] chooses among, in rank
    /// order: those with units waiting that `worker_id` may take now. Lazy:
    /// who stops at the first costs the jobs ahead of it (running ones with
    /// every unit leased, ones the worker is kept off), not every job.
    fn leasable_jobs<'a>(
        &'a self,
        worker_id: &'a str,
        now: Instant,
    ) -> impl Iterator<Item = &'a JobEntry> + 'a {
        let held = self.filmed_pixels.saturating_add(self.ending_pixels);
        // (Past the film holders ahead of it.)
        let next_to_start = self
            .unfinished_jobs()
            .find(|j| !j.holds_film() && j.run.as_ref().is_some_and(|r| r.waiting() > 0));
        let may_start = next_to_start.is_none_or(|j| {
            held == 0 || held.saturating_add(j.pixels()) <= self.cfg.max_film_pixels
        });
        // While none may start, only the film holders lease: those alone,
        // not every job queued behind them.
        let all = may_start.then(|| self.unfinished_jobs());
        let filmed =
            (!may_start).then(|| self.filmed.iter().filter_map(|(_, id)| self.jobs.get(id)));
        all.into_iter()
            .flatten()
            .chain(filmed.into_iter().flatten())
            .filter(move |j| j.holds_film() || may_start)
            .filter(move |j| {
                j.run.as_ref().is_some_and(|r| {
                    r.waiting() > 0
                        && (!self.kept_off(r, worker_id, now)
                            || !self.another_may_take(r, worker_id, now))
                })
            })
    }

    /// Whether `worker_id` failed `run`'s job often enough, lately, to be
    /// kept off it.
    fn kept_off(&self, run: &RunData, worker_id: &str, now: Instant) -> bool {
        let window = self.cfg.worker_failure_window;
        run.worker_failures.get(worker_id).is_some_and(|times| {
            let recent = times
                .iter()
                .filter(|&&t| now.saturating_duration_since(t) < window);
            recent.count() >= self.cfg.max_worker_failures as usize
        })
    }

    /// Whether a worker other than `worker_id`, heard from within the lease
    /// time, is not kept off `run`'s job. A worker is kept off a job only
    /// while someone else can take it: else a farm of one worker (`serve`)
    /// would hold a failing job running forever, where now its units go on
    /// failing until `max_unit_failures` fails the job with their error.
    fn another_may_take(&self, run: &RunData, worker_id: &str, now: Instant) -> bool {
        self.others_who_may_take(run, worker_id, now)
            .next()
            .is_some()
    }

    /// The workers other than `worker_id`, heard from within the lease
    /// time, that are not kept off `run`'s job: who may take its units
    /// instead.
    fn others_who_may_take<'a>(
        &'a self,
        run: &'a RunData,
        worker_id: &'a str,
        now: Instant,
    ) -> impl Iterator<Item = &'a String> + 'a {
        self.workers
            .iter()
            .filter(move |(id, w)| {
                id.as_str() != worker_id
                    && !w.left
                    && !w.stopping
                    && now.saturating_duration_since(w.last_seen) < self.cfg.lease
                    && !self.kept_off(run, id, now)
            })
            .map(|(id, _)| id)
    }

    /// Leases the lowest open unit (earliest pass) of `job_id`, or with
    /// `held` the lowest held back, except one that `worker_id` failed
    /// while another worker that has not may take it: a worker that fails
    /// a unit (out of memory, say) took it straight back, the lowest open,
    /// and once its failures on the job wore off it failed that unit a
    /// third time, failing the job that another worker could render. (A
    /// unit that every worker at hand failed goes to any of them: else it
    /// waited for ever, and its job with it.)
    fn grant(&mut self, job_id: &str, worker_id: &str, held: bool, now: Instant) -> Option<Lease> {
        let lease_ms = self.cfg.lease.as_millis() as u64;
        let others = self.jobs.get(job_id).and_then(|j| j.run.as_ref()).map(|r| {
            // Only if this worker failed a unit of the job: a few entries.
            let failed_any = r
                .failed_by
                .values()
                .any(|by| by.iter().any(|w| w == worker_id));
            if failed_any {
                self.others_who_may_take(r, worker_id, now)
                    .cloned()
                    .collect()
            } else {
                Vec::new()
            }
        });
        let others = others.unwrap_or_default();
        let job = self.jobs.get_mut(job_id)?;
        let run = job.run.as_mut()?;
        // Nothing in flight: the job may have waited (pre-empted, or every
        // worker gone), and that wait is not its speed.
        let in_flight = job
            .units_total
            .saturating_sub(job.units_done)
            .saturating_sub(run.waiting() as u64);
        if in_flight == 0
            && let Some(rate) = run.rate.as_mut()
        {
            rate.resume(now, job.samples_done);
        }
        let for_another = |u: u32| {
            run.failed_by.get(&u).is_some_and(|by| {
                by.iter().any(|w| w == worker_id)
                    && others.iter().any(|o| by.iter().all(|w| w != o))
            })
        };
        let pool = if held { &run.held_back } else { &run.open };
        // (Past only the units this worker failed, a few.)
        let unit = pool.iter().copied().find(|&u| !for_another(u))?;
        run.open.remove(&unit);
        run.held_back.remove(&unit);
        let (rect, samples) = run.layout.unit(unit)?;
        self.nonce = self.nonce.wrapping_add(1);
        let lease_id = lease_id::mint(&self.lease_key, job_id, unit, self.nonce);
        if let Some(u) = run.units.get_mut(unit as usize) {
            u.lease = Some(lease_id.clone());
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
        self.leases.insert(
            lease_id,
            LeaseEntry {
                job_id: job_id.to_string(),
                unit,
                worker_id: Some(worker_id.to_string()),
                deadline,
                issued: now,
                beaten: false,
                resumed: false,
            },
        );
        inc(&self.metrics.units_leased, 1);
        self.start_job(job_id, now);
        Some(lease)
    }

    /// A unit of `job_id` is being worked on (leased, resumed, or a late
    /// result landed): a queued job becomes running, which is announced and
    /// queued for [`Scheduler::take_started`].
    fn start_job(&mut self, job_id: &str, now: Instant) {
        let Some(job) = self.jobs.get_mut(job_id) else {
            return;
        };
        if let Some(t) = job.start(now) {
            self.by_seq
                .moved(job.seq, job_id, JobState::Queued, JobState::Running);
            self.started.push((job_id.to_string(), t));
            self.note_film(job_id);
            self.emit_state(job_id);
        }
        #[cfg(test)]
        self.check_index();
    }

    /// The jobs started since the last call, with their start times, for the
    /// caller to persist.
    pub fn take_started(&mut self) -> Vec<(String, u64)> {
        std::mem::take(&mut self.started)
    }

    /// Hands out the next unit for `worker_id`, as [`Scheduler::lease_many`]
    /// does; the tests' one-unit lease.
    #[cfg(test)]
    pub fn lease(&mut self, worker_id: &str, now: Instant) -> Option<Lease> {
        self.lease_many(worker_id, 1, now).pop()
    }

    /// Up to `max` units for `worker_id`, each with its own lease: highest
    /// priority first, then oldest job, then lowest unit index (earliest
    /// pass). The job is chosen once and kept until it has no open unit
    /// left (granting a unit changes no job's priority or age, so this is
    /// the order one-by-one leasing gives).
    pub fn lease_many(&mut self, worker_id: &str, max: u32, now: Instant) -> Vec<Lease> {
        // Retired ([`Scheduler::leave`]); the API answers it as unknown.
        if self.is_retired(worker_id) {
            return Vec::new();
        }
        self.touch_worker(worker_id, now);
        let mut out = Vec::with_capacity((max as usize).min(256));
        let mut skip = Vec::new();
        while out.len() < max as usize {
            let Some((job_id, held)) = self.pick_job(worker_id, now, &skip) else {
                break;
            };
            while out.len() < max as usize {
                match self.grant(&job_id, worker_id, held, now) {
                    Some(g) => out.push(g),
                    None => {
                        // Units left that this worker failed: another job.
                        let left = self.jobs.get(&job_id).and_then(|j| j.run.as_ref());
                        let pool = left.map(|r| if held { &r.held_back } else { &r.open });
                        if pool.is_some_and(|p| !p.is_empty()) {
                            skip.push(job_id);
                        }
                        break;
                    }
                }
            }
        }
        #[cfg(test)]
        self.check_index();
        out
    }

    /// Units for one lease request of `worker_id`: up to `max`, of which a
    /// long poll's (`long_poll`) first ones, up to the worker's slots, are
    /// for its render threads with nothing to do and are granted as
    /// [`Scheduler::lease_many`] does. The rest, and all a results reply
    /// asks for, are units to queue behind running ones: they hide the
    /// round trip of the next lease, but an idle thread elsewhere would
    /// start them at once, so they come only from the open units beyond
    /// those the parked long polls wait for. When new work appears, every
    /// parked poll is woken, and the first request served took it whole: a
    /// small job, or a job's last units, rendered one after the other on
    /// one worker while others idled.
    ///
    /// Only the units this worker could be granted now count as open: a
    /// job it is kept off, or one whose film does not fit yet, has units
    /// nobody may take, and counting them let a results reply take the
    /// unit a parked idle worker waited for.
    pub fn lease_for(
        &mut self,
        worker_id: &str,
        max: u32,
        long_poll: bool,
        now: Instant,
    ) -> Vec<Lease> {
        // First: a worker known only from before a restart gets back its
        // slots here, which its idle share is judged by.
        self.touch_worker(worker_id, now);
        if self.is_stopping(worker_id) {
            return Vec::new();
        }
        let idle = if long_poll {
            self.idle_part(worker_id, max)
        } else {
            0
        };
        let mut out = self.lease_many(worker_id, idle, now);
        let queue = max.saturating_sub(idle);
        if queue > 0 {
            // Counted only as far as needed.
            let need = self.parked.saturating_add(u64::from(queue));
            let mut open = 0u64;
            for r in self
                .leasable_jobs(worker_id, now)
                .filter_map(|j| j.run.as_ref())
            {
                open = open.saturating_add(r.waiting() as u64);
                if open >= need {
                    break;
                }
            }
            let spare = open.saturating_sub(self.parked);
            let n = u64::from(queue).min(spare) as u32;
            out.extend(self.lease_many(worker_id, n, now));
        }
        out
    }

    /// How many of a long poll's `max` units are for idle render threads:
    /// at most the worker's slots (a worker asks for more only to queue).
    fn idle_part(&self, worker_id: &str, max: u32) -> u32 {
        let slots = self.workers.get(worker_id).map_or(1, |w| w.slots.max(1));
        max.min(slots)
    }

    /// A long poll of `worker_id` for `max` units found none and waits:
    /// its idle threads' share is held for it against units to queue
    /// ([`Scheduler::lease_for`]). Returns what to give to
    /// [`Scheduler::unpark`] when it stops waiting, however it stops.
    pub fn park(&mut self, worker_id: &str, max: u32) -> u64 {
        let n = u64::from(self.idle_part(worker_id, max));
        self.parked = self.parked.saturating_add(n);
        // (A poll counts while it holds units: `unpark(0)` ends none.)
        if n > 0 {
            self.parked_polls += 1;
        }
        n
    }

    /// Ends a wait that [`Scheduler::park`] counted `n` for.
    pub fn unpark(&mut self, n: u64) {
        self.parked = self.parked.saturating_sub(n);
        if n > 0 {
            self.parked_polls = self.parked_polls.saturating_sub(1);
        }
    }

    /// Long polls waiting for units now ([`Scheduler::park`]).
    pub fn parked_polls(&self) -> u64 {
        self.parked_polls
    }

    /// Extends a lease. A lease without a record (expired, or issued before
    /// a restart) whose unit is open and held by nobody is taken back, for
    /// `sender` if it is a worker this farm issued; otherwise the worker is
    /// told to stop, and the lease ends. `None` for an id that is not one of
    /// ours.
    pub fn heartbeat(
        &mut self,
        lease_id: &str,
        sender: Option<&str>,
        now: Instant,
    ) -> Option<HeartbeatReply> {
        let lease_dur = self.cfg.lease;
        let sender = sender.filter(|w| self.knows_worker(w));
        let live = self.leases.get(lease_id);
        // The grantee of a live lease is who renders it, whoever says else.
        let worker = live
            .and_then(|l| l.worker_id.clone())
            .or_else(|| sender.map(str::to_string));
        let is_live = live.is_some();
        let keep = self.closed_for();
        let closed = self
            .closed
            .get(lease_id)
            .is_some_and(|t| now.saturating_duration_since(*t) < keep);
        let (job_id, unit) = self.unit_of(lease_id)?;
        let job_id = job_id.to_string();
        if let Some(w) = &worker {
            self.touch_worker(w, now);
        }
        let verdict = match self.jobs.get_mut(&job_id) {
            None => Err("job gone"),
            Some(job) if job.state.is_terminal() => Err(job.state.name()),
            Some(job) => match job.run.as_mut() {
                None => Err("job gone"),
                Some(run) => match run.units.get_mut(unit as usize) {
                    None => Err("unit gone"),
                    Some(u) if u.done => Err("unit already complete"),
                    Some(u) => match &u.lease {
                        Some(holder) if holder == lease_id => Ok(false),
                        None if !is_live && closed => Err(REASON_ENDED_BY_WORKER),
                        None if !is_live => {
                            // Ended but nobody else took it: resume.
                            u.lease = Some(lease_id.to_string());
                            run.open.remove(&unit);
                            run.held_back.remove(&unit);
                            Ok(true)
                        }
                        _ => Err(REASON_RE_LEASED),
                    },
                },
            },
        };
        let resumed = match verdict {
            Ok(resumed) => resumed,
            Err(reason) => {
                // The worker drops the unit: its lease ends here, not at its
                // deadline (which would count a failure against the worker).
                self.leases.remove(lease_id);
                return Some(HeartbeatReply {
                    deadline_ms: now_ms(),
                    cancel: true,
                    reason: Some(reason.to_string()),
                    lease_ms: None,
                });
            }
        };
        if resumed {
            self.start_job(&job_id, now);
        }
        let deadline = now + lease_dur;
        match self.leases.get_mut(lease_id) {
            Some(e) => {
                e.deadline = deadline;
                e.beaten = true;
                // Resumed by a heartbeat that did not say who sent it.
                if e.worker_id.is_none() {
                    e.worker_id = worker;
                }
            }
            None => {
                // Its worker is back (a lease id is known to its grantee
                // alone): the expiry was a pause (a stopped process, a host
                // that stood still, a stalled network), not a lost worker,
                // and what it counted is taken back. Three pauses failed a
                // job its worker went on rendering; a worker that is lost
                // never beats again, so a unit that kills workers still
                // fails its job.
                if let Some(e) = self.expired.remove(lease_id) {
                    self.forgive(&job_id, unit, &e);
                }
                self.leases.insert(
                    lease_id.to_string(),
                    LeaseEntry {
                        job_id,
                        unit,
                        worker_id: worker,
                        deadline,
                        issued: now,
                        beaten: true,
                        resumed: true,
                    },
                );
                self.deadlines
                    .push(Reverse((deadline, lease_id.to_string())));
            }
        }
        Some(HeartbeatReply {
            deadline_ms: now_ms() + lease_dur.as_millis() as u64,
            cancel: false,
            reason: None,
            lease_ms: Some(lease_dur.as_millis() as u64),
        })
    }

    /// Ends a live lease and reopens its unit if it still holds it; `None`
    /// if the lease was not live.
    fn end_lease(&mut self, lease_id: &str) -> Option<LeaseEntry> {
        let l = self.leases.remove(lease_id)?;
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

    /// A worker says it stopped, having given back every lease it knows
    /// of (or an operator says so for it). It shows offline at once (it
    /// counted as idle for a long poll and a lease after every scale-down),
    /// and its id is retired (the caller stores that, for after a
    /// restart): a long poll of its still parked here (behind a proxy that
    /// kept the connection) is woken and granted nothing, and a process
    /// still running under it must register again. The leases still under
    /// its name are ones the worker never heard of (granted to a poll it
    /// dropped as it stopped) or whose release never arrived: their units
    /// are requeued now, nobody blamed, where each waited out a lease and
    /// counted as a failure. Returns how many, or `None` for an id this
    /// farm did not issue.
    pub fn leave(&mut self, worker_id: &str) -> Option<usize> {
        match self.workers.get_mut(worker_id) {
            Some(w) => w.left = true,
            // Known from before a restart, which ended its leases.
            None if lease_id::is_worker(&self.lease_key, worker_id) => {
                self.remembered.remove(worker_id);
                self.retire_worker(worker_id.to_string());
                return Some(0);
            }
            None => return None,
        }
        self.work.notify_waiters();
        let held: Vec<String> = self
            .leases
            .iter()
            .filter(|(_, l)| l.worker_id.as_deref() == Some(worker_id))
            .map(|(id, _)| id.clone())
            .collect();
        for id in &held {
            self.close_lease(id);
        }
        Some(held.len())
    }

    /// A worker gives a lease back (shutting down, or a unit it cannot
    /// start): no failure is counted. False for an id that is not one of
    /// ours; giving back a lease that already ended changes nothing.
    pub fn release(&mut self, lease_id: &str) -> bool {
        self.close_lease(lease_id).is_some() || self.unit_of(lease_id).is_some()
    }

    /// [`Scheduler::release`] by a worker that is stopping, which is
    /// granted nothing more from now on ([`WorkerEntry::stopping`]), marked
    /// in the same step as the requeue: a long poll of its own, parked here
    /// and woken by the requeue, finds it marked (it took the unit straight
    /// back, and the worker gave it back again, a round trip later, or,
    /// that release missing its deadline, at its goodbye). The worker is
    /// the lease's: one that already ended names none, and marks none.
    pub fn release_at_stop(&mut self, lease_id: &str) -> bool {
        let worker = self.leases.get(lease_id).and_then(|l| l.worker_id.clone());
        if let Some(w) = worker.and_then(|id| self.workers.get_mut(&id))
            && !w.stopping
        {
            w.stopping = true;
            // Its parked poll answers now, whether or not a unit is requeued.
            self.work.notify_waiters();
        }
        self.release(lease_id)
    }

    /// Whether worker `id` said it is stopping ([`WorkerEntry::stopping`]).
    pub fn is_stopping(&self, id: &str) -> bool {
        self.workers.get(id).is_some_and(|w| w.stopping)
    }

    /// Ends a lease at its worker's word ([`Scheduler::end_lease`]), live
    /// or not (one that expired may still be resumed by a heartbeat that
    /// was on its way), so that no heartbeat resumes it.
    fn close_lease(&mut self, lease_id: &str) -> Option<LeaseEntry> {
        let l = self.end_lease(lease_id);
        // Only ids this farm minted: the record stays bounded.
        if l.is_some() || self.unit_of(lease_id).is_some() {
            self.closed.insert(lease_id.to_string(), Instant::now());
        }
        l
    }

    /// How long a lease its worker ended stays so: two leases, and at least
    /// 30 s, past the 10 s a worker's heartbeat request may take.
    fn closed_for(&self) -> Duration {
        (self.cfg.lease * 2).max(Duration::from_secs(30))
    }

    /// A unit failed on a worker. Returns `None` for an id that is not one
    /// of ours, and the job if this failure ended it. A lease that already
    /// ended (expired, whose expiry was counted; released; completed) counts
    /// nothing more.
    pub fn fail(&mut self, lease_id: &str, error: &str, now: Instant) -> Option<Option<Finished>> {
        let Some(l) = self.close_lease(lease_id) else {
            return self.unit_of(lease_id).map(|_| None);
        };
        inc(&self.metrics.units_failed, 1);
        let w = l.worker_id.as_deref();
        Some(
            self.count_failure(&l.job_id, l.unit, w, error, now, false)
                .0,
        )
    }

    /// Takes back what the expiry of `e` counted against its unit and
    /// worker on the job.
    fn forgive(&mut self, job_id: &str, unit: u32, e: &Expiry) {
        let counted = e.counted;
        let Some(run) = self.jobs.get_mut(job_id).and_then(|j| j.run.as_mut()) else {
            return;
        };
        if counted.unit
            && let Some(u) = run.units.get_mut(unit as usize)
        {
            u.failures = u.failures.saturating_sub(1);
            let w = e.worker_id.as_deref();
            if let Some(by) = run.failed_by.get_mut(&unit)
                && let Some(i) = by.iter().position(|f| Some(f.as_str()) == w)
            {
                by.swap_remove(i);
            }
        }
        // (Gone if it aged out of the window meanwhile.)
        if counted.worker
            && let Some(times) = e
                .worker_id
                .as_ref()
                .and_then(|w| run.worker_failures.get_mut(w))
            && let Some(i) = times.iter().position(|&t| t == e.at)
        {
            times.remove(i);
        }
    }

    /// Counts a failure of `unit` and of `worker_id` on the job at `now`;
    /// returns the job if this ended it, and what was counted. `expiry`
    /// says it is a lease expiry: the worker's expiries within one lease
    /// time of the one last counted are the same outage, so they count
    /// once against it (each still counts for its unit).
    fn count_failure(
        &mut self,
        job_id: &str,
        unit: u32,
        worker_id: Option<&str>,
        error: &str,
        now: Instant,
        expiry: bool,
    ) -> (Option<Finished>, Counted) {
        let max_u = self.cfg.max_unit_failures;
        let lease = self.cfg.lease;
        let window = self.cfg.worker_failure_window;
        let mut counted = Counted::default();
        let Some(run) = self
            .jobs
            .get_mut(job_id)
            .filter(|j| !j.state.is_terminal())
            .and_then(|j| j.run.as_mut())
        else {
            return (None, counted);
        };
        let same_outage = |run: &RunData, w: &str| {
            expiry
                && run
                    .worker_expired
                    .get(w)
                    .is_some_and(|&t| now.saturating_duration_since(t) < lease)
        };
        if let Some(w) = worker_id
            && !same_outage(run, w)
        {
            if expiry {
                run.worker_expired.insert(w.to_string(), now);
            }
            let times = run.worker_failures.entry(w.to_string()).or_default();
            // Those out of the window count no more: what is kept is
            // bounded by the failures of one window.
            times.retain(|&t| now.saturating_duration_since(t) < window);
            times.push(now);
            counted.worker = true;
            if times.len() >= self.cfg.max_worker_failures as usize {
                tracing::warn!(job = %job_id, worker = %w, "worker kept off job while others can take it");
            }
        }
        let Some(u) = run.units.get_mut(unit as usize).filter(|u| !u.done) else {
            return (None, counted);
        };
        u.failures += 1;
        counted.unit = true;
        // One entry a counted failure (at most `max_unit_failures`), so
        // that forgiving one of two leaves the worker listed.
        if let Some(w) = worker_id {
            run.failed_by.entry(unit).or_default().push(w.to_string());
        }
        if u.failures >= max_u {
            let msg = format!(
                "unit {unit} failed {} times; last error: {error}",
                u.failures
            );
            return (self.finish(job_id, JobState::Failed, Some(msg)), counted);
        }
        (None, counted)
    }

    /// Where a result for `lease_id` would go. A lease that ended still
    /// lands on its unit while the unit is open.
    pub fn result_target(&self, lease_id: &str) -> ResultTarget {
        let Some((job_id, unit)) = self.unit_of(lease_id) else {
            return ResultTarget::Unknown;
        };
        let Some(job) = self.jobs.get(job_id) else {
            return ResultTarget::Discarded;
        };
        // Every unit of a completed job is complete.
        if job.state == JobState::Completed {
            return ResultTarget::Duplicate;
        }
        let Some(run) = job.run.as_ref().filter(|_| !job.state.is_terminal()) else {
            return ResultTarget::Discarded;
        };
        match run.units.get(unit as usize) {
            Some(u) if u.done => ResultTarget::Duplicate,
            Some(_) => match run.layout.unit(unit) {
                Some((rect, samples)) => ResultTarget::Open {
                    job_id: job_id.to_string(),
                    unit,
                    rect,
                    samples,
                    worker_id: self.leases.get(lease_id).and_then(|l| l.worker_id.clone()),
                },
                None => ResultTarget::Discarded,
            },
            None => ResultTarget::Discarded,
        }
    }

    /// A result body that did not decode: a live lease ends, its unit goes
    /// back to the queue and a failure is counted against the unit and the
    /// worker. From a lease that already ended it changes nothing (else any
    /// stale id could fail a job that others are rendering).
    pub fn bad_result(&mut self, lease_id: &str, why: &str, now: Instant) -> Option<Finished> {
        let l = self.close_lease(lease_id)?;
        inc(&self.metrics.units_failed, 1);
        let w = l.worker_id.as_deref();
        self.count_failure(&l.job_id, l.unit, w, why, now, false).0
    }

    /// [`Scheduler::merge_from`] with no sender; the tests' merge.
    #[cfg(test)]
    pub fn merge(
        &mut self,
        lease_id: &str,
        job_id: &str,
        unit: u32,
        tile: &TileBuffer,
    ) -> MergeOutcome {
        self.merge_from(lease_id, job_id, unit, tile, None)
    }

    /// The unfinished job whose stored rows not yet folded are the most
    /// times over `threshold(its pixels)`, if one has reached its own.
    /// Relative, so a large job not yet due does not hide a smaller one
    /// that is.
    pub fn most_due(&self, threshold: impl Fn(u64) -> u64) -> Option<String> {
        self.unfinished_jobs()
            .filter_map(|j| {
                let unfolded = j.run.as_ref()?.unfolded;
                let at = threshold(j.pixels()).max(1);
                (unfolded >= at).then_some((j, unfolded, at))
            })
            // a/b against c/d as a*d against c*b.
            .max_by(|(_, a, b), (_, c, d)| {
                (u128::from(*a) * u128::from(*d)).cmp(&(u128::from(*c) * u128::from(*b)))
            })
            .map(|(j, ..)| j.id.clone())
    }

    /// Counts `bytes` more stored rows of job `job_id`; its unfolded bytes
    /// and pixels, for [`crate::farm::coordinator::fold::fold_if_due`]
    /// (`None` once it has ended).
    pub fn note_stored(&mut self, job_id: &str, bytes: u64) -> Option<(u64, u64)> {
        let job = self.jobs.get_mut(job_id).filter(|j| j.run.is_some())?;
        Some((job.note_stored(bytes), job.pixels()))
    }

    /// Merges a durable unit result into its job. `sender` is credited
    /// with the unit when its lease names no worker (one from before a
    /// restart) and it is a worker this farm issued.
    pub fn merge_from(
        &mut self,
        lease_id: &str,
        job_id: &str,
        unit: u32,
        tile: &TileBuffer,
        sender: Option<&str>,
    ) -> MergeOutcome {
        let sender = sender.filter(|w| self.knows_worker(w));
        // Called in: back in the list, under its registered name, before it
        // is credited (its first call after a restart can be a result).
        if let Some(w) = sender {
            self.touch_worker(w, Instant::now());
        }
        // The lease ends with its result, whatever the result's fate.
        let lease = self.leases.remove(lease_id);
        // A result of a lease that expired: its worker was paused, not lost
        // (as when a heartbeat resumes the lease), and what the expiry
        // counted is taken back, or two pauses would keep a worker that
        // delivered both units off the job.
        let expiry = self.expired.remove(lease_id);
        if let Some(e) = &expiry {
            self.forgive(job_id, unit, e);
        }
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
        let holder = job
            .run
            .as_ref()
            .and_then(|r| r.units.get(unit as usize))
            .and_then(|u| u.lease.clone());
        if job
            .run
            .as_ref()
            .and_then(|r| r.units.get(unit as usize))
            .is_none_or(|u| u.done)
        {
            return MergeOutcome::Duplicate;
        }
        // A job restored queued can get its first unit from a lease issued
        // before the restart; started before the merge, so that the rate
        // is measured from here.
        let started = job.start(Instant::now());
        if started.is_some() {
            self.by_seq
                .moved(job.seq, job_id, JobState::Queued, JobState::Running);
        }
        // The unit's time, when this process timed all of it: a lease it
        // granted. One from before a restart (resumed by a heartbeat or
        // not) was rendered partly before, and is not this run's speed.
        // A result that outlived its lease was timed too: rendered here,
        // late (its samples left out, the rate read low and the ETA long).
        let took = lease
            .as_ref()
            .filter(|l| !l.resumed)
            .map(|l| l.issued)
            .or_else(|| expiry.and_then(|e| e.issued))
            .map(|issued| issued.elapsed());
        if !job.merge(unit, tile, took.is_some()) {
            return MergeOutcome::Duplicate;
        }
        // A late result completed a unit someone else holds: that lease is
        // moot, and ends now rather than expire against its worker.
        if let Some(h) = holder.filter(|h| h != lease_id) {
            self.leases.remove(&h);
        }
        let unit_samples = job.samples_done - before;
        let m = &self.metrics;
        inc(&m.units_completed, 1);
        inc(&m.samples, unit_samples);
        // The worker's count, bounded by what its samples could trace: one
        // result that said 2^64 rays held the counter at its top for good.
        inc(
            &m.rays,
            tile.rays
                .min(unit_samples.saturating_mul(RAYS_PER_SAMPLE_MAX)),
        );
        if let Some(t) = took {
            m.unit_seconds.observe(t);
        }
        // Who rendered it: the lease's worker, else (a lease from before a
        // restart that nobody named) the sender.
        let renderer = lease
            .as_ref()
            .and_then(|l| l.worker_id.as_deref())
            .or(sender);
        if let Some(worker_id) = renderer {
            let name = self.workers.get_mut(worker_id).map(|w| {
                w.units_done += 1;
                w.samples_done += unit_samples;
                // Its speed from results in time only: a late one's time
                // holds the pause that made it late.
                let in_time = lease.as_ref().and(took);
                if let Some(secs) = in_time.map(|t| t.as_secs_f64()).filter(|&s| s > 0.0) {
                    let r = unit_samples as f64 / secs;
                    w.rate = Some(w.rate.map_or(r, |old| 0.7 * old + 0.3 * r));
                }
                &w.name
            });
            job.credit(worker_id, name);
        }
        let complete = job.units_done >= job.units_total;
        if let Some(t) = started {
            self.started.push((job_id.to_string(), t));
            self.note_film(job_id);
            self.emit_state(job_id);
        }
        let Some(job) = self.jobs.get(job_id) else {
            return MergeOutcome::Merged(None);
        };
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
        if self.jobs.get(id)?.state.is_terminal() {
            return None;
        }
        self.unlist(id);
        let job = self.jobs.get_mut(id)?;
        self.by_seq.moved(job.seq, id, job.state, state);
        job.state = state;
        job.error = error.clone();
        let t = now_ms();
        job.finished_ms = Some(t);
        self.ended.insert((t, id.to_string()));
        let film = job.run.take()?.film.map(Arc::new);
        job.final_film = film.clone();
        if film.is_some() {
            self.ending_pixels = self.ending_pixels.saturating_add(job.pixels());
        }
        let fin = Finished {
            id: id.to_string(),
            state,
            finished_ms: t,
            error,
            end_summary: job.end_summary(),
            film,
        };
        // Leases of the job are dead; results for them are discarded.
        self.leases.retain(|_, l| l.job_id != id);
        self.emit_state(id);
        // Its units are no longer leased: polls may find others'. (Its
        // film leaves the budget once stored: `end_stored`.)
        self.work.notify_waiters();
        #[cfg(test)]
        self.check_index();
        Some(fin)
    }

    /// Notes that job `id`'s end is stored, its film taking `film_bytes`:
    /// the film kept in memory until then goes, and with it its share of
    /// the film budget, so a job that waited for room may start.
    pub fn end_stored(&mut self, id: &str, film_bytes: u64) {
        let Some(j) = self.jobs.get_mut(id) else {
            return;
        };
        j.end_stored = true;
        j.stored_film_bytes = film_bytes;
        if j.final_film.take().is_some() {
            let pixels = j.pixels();
            self.ending_pixels = self.ending_pixels.saturating_sub(pixels);
            self.work.notify_waiters();
        }
        #[cfg(test)]
        self.check_index();
    }

    /// The frame size of `job_id`'s film if the job is live and has none
    /// yet (see [`Scheduler::provide_film`]).
    pub fn film_needed(&self, job_id: &str) -> Option<(u32, u32)> {
        let j = self.jobs.get(job_id)?;
        let run = j.run.as_ref()?;
        run.film
            .is_none()
            .then_some((j.settings.width, j.settings.height))
    }

    /// Gives a live job the film made outside the lock, unless it got one
    /// meanwhile.
    pub fn provide_film(&mut self, job_id: &str, film: Film) {
        let Some(j) = self.jobs.get_mut(job_id) else {
            return;
        };
        let size = (j.settings.width, j.settings.height);
        if let Some(run) = j.run.as_mut()
            && run.film.is_none()
            && (film.width, film.height) == size
        {
            run.film = Some(film);
            self.note_film(job_id);
        }
        #[cfg(test)]
        self.check_index();
    }

    /// Work units of the jobs not ended yet, each of which holds its
    /// units' state ([`crate::farm::coordinator::CoordinatorConfig::max_open_units`]).
    pub fn open_units(&self) -> u64 {
        self.unfinished_units
    }

    /// Jobs not ended yet ([`crate::farm::coordinator::CoordinatorConfig::max_open_jobs`]).
    pub fn open_jobs(&self) -> u64 {
        self.unfinished.len() as u64
    }

    /// Bytes of the scenes unfinished jobs hold, each scene once
    /// ([`crate::farm::coordinator::CoordinatorConfig::max_open_scene_bytes`]).
    pub fn open_scene_bytes(&self) -> u64 {
        self.unfinished_scenes.bytes
    }

    /// Whether an unfinished job or a submission in flight holds scene
    /// `hash` (another job of it adds no scene bytes).
    pub fn holds_scene(&self, hash: &str) -> bool {
        self.unfinished_scenes.contains(hash) || self.reserved_scenes.contains(hash)
    }

    /// Bytes of the scenes unfinished jobs and submissions in flight hold,
    /// each scene once (parallel submissions of one new scene reserved it
    /// once each, and a bound of 1.5 times it refused the second).
    pub fn scene_bytes_with_reserved(&self) -> u64 {
        let reserved: u64 = self
            .reserved_scenes
            .by_hash
            .iter()
            .filter(|(hash, _)| !self.unfinished_scenes.contains(hash))
            .map(|(_, &(_, bytes))| bytes)
            .sum();
        self.unfinished_scenes.bytes.saturating_add(reserved)
    }

    /// The jobs queued or running, in rank order.
    fn unfinished_jobs(&self) -> impl Iterator<Item = &JobEntry> {
        self.unfinished
            .iter()
            .filter_map(|(_, id)| self.jobs.get(id))
    }

    pub fn cancel(&mut self, id: &str) -> Option<Finished> {
        self.finish(id, JobState::Canceled, None)
    }

    /// Whether expired lease `l` never reached its worker: never
    /// heartbeated, while the worker was heard from half a lease after the
    /// grant, when a heartbeat for every unit it knows of (each third of a
    /// lease) was due. An expiry counts as a failure because a unit that
    /// kills its workers must not loop; a worker that lives on after the
    /// grant was not killed by this unit, and blaming a lost reply would
    /// fail good units (three lost replies failed a job) and keep a healthy
    /// worker off its job.
    fn orphaned(&self, l: &LeaseEntry) -> bool {
        !l.beaten
            && l.worker_id
                .as_ref()
                .and_then(|w| self.workers.get(w))
                .is_some_and(|w| w.last_seen >= l.issued + self.cfg.lease / 2)
    }

    /// Gives every lease a full lease from `now`, after the coordinator
    /// itself stood still (stopped, paused with its VM, starved of CPU) for
    /// longer than a heartbeat may be missed: the heartbeats sent meanwhile
    /// went unheard through no fault of the workers, and expiring their
    /// leases would count failures against them (three pauses would fail
    /// a job). A worker that died meanwhile costs one lease more.
    pub fn renew_all_leases(&mut self, now: Instant) {
        // (Their entries in `deadlines` come up early and are pushed again.)
        let deadline = now + self.cfg.lease;
        for l in self.leases.values_mut() {
            l.deadline = l.deadline.max(deadline);
        }
    }

    /// Returns the units of expired leases to the queue. Returns jobs failed
    /// by repeated expiry. Costs the deadlines that came due, not every
    /// lease.
    pub fn reap(&mut self, now: Instant) -> Vec<Finished> {
        self.release_held(now);
        let mut expired = Vec::new();
        while self
            .deadlines
            .peek()
            .is_some_and(|Reverse((d, _))| *d <= now)
        {
            let Some(Reverse((_, id))) = self.deadlines.pop() else {
                break;
            };
            match self.leases.get(&id) {
                Some(l) if l.deadline <= now => expired.push(id),
                // Extended since: due again at its deadline.
                Some(l) => self.deadlines.push(Reverse((l.deadline, id))),
                // Ended: nothing to do.
                None => {}
            }
        }
        let mut out = Vec::new();
        for id in expired {
            if let Some(l) = self.end_lease(&id) {
                inc(&self.metrics.units_expired, 1);
                if self.orphaned(&l) {
                    tracing::info!(lease = %id, job = %l.job_id, unit = l.unit,
                        "lease expired unheard while its worker kept calling (the grant was lost on the way): requeued, nobody blamed");
                    continue;
                }
                tracing::info!(lease = %id, job = %l.job_id, unit = l.unit, "lease expired");
                let w = l.worker_id.as_deref();
                let (f, counted) = self.count_failure(
                    &l.job_id,
                    l.unit,
                    w,
                    "lease expired (worker lost)",
                    now,
                    true,
                );
                if counted.unit {
                    let e = Expiry {
                        at: now,
                        counted,
                        worker_id: l.worker_id.clone(),
                        issued: (!l.resumed).then_some(l.issued),
                    };
                    self.expired.insert(id.clone(), e);
                }
                out.extend(f);
            }
        }
        let keep = self.closed_for();
        self.closed
            .retain(|_, t| now.saturating_duration_since(*t) < keep);
        self.expired
            .retain(|_, e| now.saturating_duration_since(e.at) < keep);
        // (One that calls again after a long silence, its coordinator
        // unreachable, say, is taken back.)
        let stale = Duration::from_secs(3600);
        let silent: Vec<String> = self
            .workers
            .iter()
            .filter(|(_, w)| now.saturating_duration_since(w.last_seen) >= stale)
            .map(|(id, _)| id.clone())
            .collect();
        for id in silent {
            self.unlist_worker(id);
        }
        #[cfg(test)]
        self.check_index();
        out
    }

    /// Every known worker; one not heard from for `offline_after` is
    /// offline.
    pub fn worker_views(&self, now: Instant, offline_after: Duration) -> Vec<WorkerView> {
        let mut current: HashMap<&str, Vec<CurrentUnit>> = HashMap::new();
        for l in self.leases.values() {
            let Some(worker_id) = &l.worker_id else {
                continue;
            };
            let Some((rect, samples)) = self
                .jobs
                .get(&l.job_id)
                .and_then(|j| j.run.as_ref())
                .and_then(|r| r.layout.unit(l.unit))
            else {
                continue;
            };
            current.entry(worker_id).or_default().push(CurrentUnit {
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
                let state = if w.left || age > offline_after {
                    WorkerState::Offline
                } else if w.stopping {
                    WorkerState::Stopping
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

    /// `(state, jobs)` for every job state, zeros included.
    pub fn job_counts(&self) -> Vec<(&'static str, u64)> {
        JobState::ALL
            .into_iter()
            .map(|st| (st.name(), self.by_seq.count(st)))
            .collect()
    }

    /// Up to `limit` jobs with a sequence number below `before`, newest
    /// first, of `state` or of any; and whether more follow. Reads the
    /// jobs it returns and one more, however many are kept.
    pub fn page(
        &self,
        before: u64,
        state: Option<JobState>,
        limit: usize,
    ) -> (Vec<&JobEntry>, bool) {
        let mut ids = self.by_seq.newest_before(before, state);
        let jobs: Vec<&JobEntry> = ids
            .by_ref()
            .take(limit)
            .filter_map(|id| self.jobs.get(id))
            .collect();
        (jobs, ids.next().is_some())
    }

    /// Number of live leases (for tests and metrics).
    pub fn live_leases(&self) -> usize {
        self.leases.len()
    }
}

#[cfg(test)]
mod tests;
