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

pub mod job;

pub use job::{EndSummary, JobEntry, Layout, NewJob, RunData};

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
    /// The unfinished jobs that hold a film, or will
    /// ([`JobEntry::holds_film`]), and their pixels: the film budget's use,
    /// without a walk of every job ([`Scheduler::note_film`]).
    filmed: HashSet<String>,
    filmed_pixels: u64,
    /// The ended jobs by end time (ms since the epoch), earliest first:
    /// what [`Scheduler::forget_ended_before`] looks at. Kept with
    /// `unfinished`.
    ended: std::collections::BTreeSet<(u64, String)>,
    /// The live leases by id: at most the units the workers hold. Keyed
    /// with foldhash: only the coordinator mints the keys inserted (a made-up
    /// id only misses), so a DoS-resistant hash buys nothing here.
    leases: HashMap<String, LeaseEntry, foldhash::fast::RandomState>,
    /// Signs lease ids ([`lease_id`]).
    lease_key: LeaseKey,
    /// Makes every lease id distinct; starts at random, so ids differ across
    /// restarts too.
    nonce: u64,
    /// Every deadline a lease was given (at grant and at each heartbeat),
    /// earliest first. An entry whose lease has since been extended or ended
    /// is dropped when it comes up, so [`Scheduler::reap`] touches only the
    /// deadlines that passed.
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
            filmed: HashSet::new(),
            filmed_pixels: 0,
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
            idempotency: HashMap::new(),
            scenes: HashMap::new(),
            scenes_kept: 0,
            held_since: None,
            next_seq: 1,
            reserved_units: 0,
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
        let runnable = job.run.is_some() && !job.state.is_terminal();
        if job.state.is_terminal() {
            self.ended
                .insert((job.finished_ms.unwrap_or(0), id.clone()));
        } else if self.unfinished.insert(ranked(&job)) {
            self.unfinished_units = self.unfinished_units.saturating_add(job.units_total);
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
        if self.filmed.contains(id) {
            return;
        }
        if let Some(j) = self.jobs.get(id)
            && !j.state.is_terminal()
            && j.holds_film()
        {
            self.filmed.insert(id.to_string());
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
        }
        if self.filmed.remove(id) {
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
        let filmed: HashSet<String> = live()
            .filter(|j| j.holds_film())
            .map(|j| j.id.clone())
            .collect();
        assert_eq!(self.filmed, filmed);
        let pixels: u64 = live()
            .filter(|j| j.holds_film())
            .map(JobEntry::pixels)
            .sum();
        assert_eq!(self.filmed_pixels, pixels);
    }

    /// Removes a job that could not be made durable.
    pub fn remove_job(&mut self, id: &str) {
        self.unlist(id);
        if let Some(j) = self.jobs.remove(id) {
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
        id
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
        let held = self.filmed_pixels;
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
        let filmed = (!may_start).then(|| {
            let mut v: Vec<&JobEntry> = self
                .filmed
                .iter()
                .filter_map(|id| self.jobs.get(id))
                .collect();
            v.sort_by_key(|j| j.rank());
            v.into_iter()
        });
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
        if let Some(t) = self.jobs.get_mut(job_id).and_then(|j| j.start(now)) {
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
            }
        }
        self.deadlines
            .push(Reverse((deadline, lease_id.to_string())));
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

    /// A worker gives a lease back (shutting down): no failure is counted.
    /// False for an id that is not one of ours; giving back a lease that
    /// already ended changes nothing.
    pub fn release(&mut self, lease_id: &str) -> bool {
        self.close_lease(lease_id).is_some() || self.unit_of(lease_id).is_some()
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
        inc(&m.rays, tile.rays);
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
        job.state = state;
        job.error = error.clone();
        let t = now_ms();
        job.finished_ms = Some(t);
        self.ended.insert((t, id.to_string()));
        let film = job.run.take()?.film.map(Arc::new);
        job.final_film = film.clone();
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
        // Its film no longer counts against the budget: a job that waited
        // for room may start.
        self.work.notify_waiters();
        #[cfg(test)]
        self.check_index();
        Some(fin)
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
        let deadline = now + self.cfg.lease;
        for (id, l) in &mut self.leases {
            if l.deadline < deadline {
                l.deadline = deadline;
                self.deadlines.push(Reverse((deadline, id.clone())));
            }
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
            // Extended since (a later entry stands for it) or ended: nothing
            // to do.
            if self.leases.get(&id).is_some_and(|l| l.deadline <= now) {
                expired.push(id);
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
        let stale = Duration::from_secs(3600);
        let remembered = &mut self.remembered;
        let mut left = Vec::new();
        self.workers.retain(|id, w| {
            let keep = now.saturating_duration_since(w.last_seen) < stale;
            // Out of the list, not forgotten: one that calls again after
            // a long silence (its coordinator unreachable, say) is taken
            // back under its name, as after a restart; one that left stays
            // retired.
            if !keep && w.left {
                left.push(id.clone());
            } else if !keep && remembered.len() < REMEMBERED_WORKERS {
                remembered.insert(id.clone(), (std::mem::take(&mut w.name), w.slots));
            }
            keep
        });
        for id in left {
            self.retire_worker(id);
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

    /// `(state, jobs)` for every job state, zeros included, counted in one
    /// walk over the jobs (a scrape holds the lock meanwhile).
    pub fn job_counts(&self) -> Vec<(&'static str, u64)> {
        let mut counts = [0u64; JobState::ALL.len()];
        for j in self.jobs.values() {
            if let Some(i) = JobState::ALL.iter().position(|&st| st == j.state) {
                counts[i] += 1;
            }
        }
        JobState::ALL
            .into_iter()
            .zip(counts)
            .map(|(st, n)| (st.name(), n))
            .collect()
    }

    /// Number of live leases (for tests and metrics).
    pub fn live_leases(&self) -> usize {
        self.leases.len()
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

    /// Jobs of one scene hold one copy of its text, however each arrived;
    /// the index of copies does not outgrow the jobs that hold them.
    #[test]
    fn jobs_of_one_scene_share_its_text() {
        let mut s = sched(Duration::from_secs(10));
        let with_scene = |s: &Scheduler, id: &str, hash: &str| {
            let mut j = job(s, id, 0, 16, 4);
            j.scene_hash = hash.into();
            if let Some(run) = j.run.as_mut() {
                // A fresh allocation each time, as each submission's is.
                run.scene_json = Arc::new(format!("scene {hash}").into_bytes());
            }
            j
        };
        for (id, hash) in [("a", "x"), ("b", "x"), ("c", "y")] {
            let j = with_scene(&s, id, hash);
            s.add_job(j);
        }
        let text = |s: &Scheduler, id: &str| s.jobs[id].run.as_ref().map(|r| r.scene_json.clone());
        let (a, b, c) = (text(&s, "a"), text(&s, "b"), text(&s, "c"));
        assert!(
            matches!((&a, &b), (Some(a), Some(b)) if Arc::ptr_eq(a, b)),
            "one copy"
        );
        assert!(matches!((&a, &c), (Some(a), Some(c)) if !Arc::ptr_eq(a, c)));
        assert_eq!(c.as_deref().map(Vec::as_slice), Some(&b"scene y"[..]));
        // What a worker's fetch answers with: the same copy, while a job
        // that holds it is unfinished.
        let live = s.live_scene("x");
        assert!(matches!((&live, &a), (Some(l), Some(a)) if Arc::ptr_eq(l, a)));
        drop((live, a, b));
        s.cancel("a");
        assert!(s.live_scene("x").is_some(), "b holds it");
        s.cancel("b");
        assert!(s.live_scene("x").is_none());
        for k in 0..1000 {
            let id = format!("gone{k}");
            let j = with_scene(&s, &id, &format!("h{k}"));
            s.add_job(j);
            s.remove_job(&id);
        }
        assert!(
            s.scenes.len() <= 128,
            "{} entries for 2 scenes",
            s.scenes.len()
        );
    }

    /// An ended job restored without its unit state reads as the same job:
    /// its unit and sample totals are the full job's, for sizes whose last
    /// tiles and passes are cut short.
    #[test]
    fn a_job_without_units_counts_as_the_full_job() {
        for (w, h, tile, spp, pass) in [(16, 4, 4, 1, 1), (17, 5, 4, 7, 3), (1, 1, 64, 9, 4)] {
            let settings = SettingsOverrides {
                width: Some(w),
                height: Some(h),
                tile: Some(tile),
                spp: Some(spp),
                samples_per_pass: Some(pass),
                ..Default::default()
            }
            .resolve(&SceneDefaults::default(), &Limits::default())
            .expect("valid settings");
            let n = || NewJob {
                id: "j".into(),
                seq: 0,
                name: "j".into(),
                priority: 0,
                scene_hash: "h".into(),
                scene_json: Arc::new(Vec::new()),
                settings: settings.clone(),
                created_ms: 0,
                idempotency_key: None,
                request_hash: None,
            };
            let (full, bare) = (JobEntry::new(n()), JobEntry::without_units(n()));
            assert!(bare.run.is_none());
            assert_eq!(
                (bare.units_total, bare.samples_total),
                (full.units_total, full.samples_total),
                "{w}x{h}, tile {tile}, {spp} spp in passes of {pass}"
            );
            assert_eq!(
                full.units_total as usize,
                full.run.as_ref().map_or(0, |r| r.units.len())
            );
        }
    }

    const KEY: LeaseKey = [7; 32];

    /// The failures counted against worker `w` on the job of `run`.
    fn failed(run: &RunData, w: &str) -> Option<u32> {
        run.worker_failures.get(w).map(|t| t.len() as u32)
    }

    fn sched(lease: Duration) -> Scheduler {
        Scheduler::new(
            SchedConfig {
                lease,
                ..SchedConfig::default()
            },
            KEY,
        )
    }

    /// A tile for `lease_id`'s unit, every pixel with one sample.
    fn tile_for(s: &Scheduler, lease_id: &str) -> (String, u32, TileBuffer) {
        let ResultTarget::Open {
            job_id, unit, rect, ..
        } = s.result_target(lease_id)
        else {
            panic!("open unit expected");
        };
        let mut tile = TileBuffer::new(rect);
        for p in &mut tile.pixels {
            p.count = 1;
        }
        (job_id, unit, tile)
    }

    /// A job of the largest seq (a stored number) is added without an
    /// overflow: `seq + 1` panicked in a debug build.
    #[test]
    fn a_job_of_the_largest_seq_is_added() {
        let mut s = sched(Duration::from_secs(30));
        let mut j = job(&s, "last", 0, 4, 4);
        j.seq = u64::MAX;
        s.add_job(j);
        assert_eq!(s.next_seq, u64::MAX);
    }

    /// The metrics' job counts name every state, in order, zeros included.
    #[test]
    fn job_counts_list_every_state() {
        let mut s = sched(Duration::from_secs(30));
        for (i, (id, state)) in [
            ("a", JobState::Queued),
            ("b", JobState::Completed),
            ("c", JobState::Completed),
            ("d", JobState::Canceled),
        ]
        .into_iter()
        .enumerate()
        {
            let mut j = job(&s, id, 0, 4, 4);
            j.seq = i as u64;
            j.state = state;
            s.add_job(j);
        }
        assert_eq!(
            s.job_counts(),
            [
                ("queued", 1),
                ("running", 0),
                ("completed", 2),
                ("failed", 0),
                ("canceled", 1)
            ]
        );
    }

    /// Units to queue (all a results reply asks for, and a long poll's past
    /// its worker's slots) come only from the open units beyond those the
    /// parked long polls wait for: new work goes to idle threads first.
    /// The first poll woken took a small job whole, and another idle
    /// worker, woken with it, got nothing.
    #[test]
    fn units_to_queue_leave_parked_polls_theirs() {
        let now = Instant::now();
        let mut s = sched(Duration::from_secs(30));
        let a = s.register("a".into(), 1);
        let b = s.register("b".into(), 1);
        let c = s.register("c".into(), 2);
        for w in [&a, &b] {
            assert!(s.lease_for(w, 2, true, now).is_empty(), "no work yet");
        }
        let parked_a = s.park(&a, 2);
        assert_eq!(parked_a, 1, "its one idle thread's share");
        let parked_b = s.park(&b, 2);
        let j = job(&s, "two", 0, 8, 4);
        s.add_job(j);
        // Both polls woken; a's served first, while b's still waits.
        s.unpark(parked_a);
        assert_eq!(s.lease_for(&a, 2, true, now).len(), 1, "a's slot's unit");
        assert!(
            s.lease_for(&c, 4, false, now).is_empty(),
            "b's, not c's to queue"
        );
        s.unpark(parked_b);
        assert_eq!(s.lease_for(&b, 2, true, now).len(), 1, "b's unit");
        // With nobody waiting, units to queue are granted.
        let j = job(&s, "six", 0, 24, 4);
        s.add_job(j);
        assert_eq!(s.lease_for(&a, 2, true, now).len(), 2);
        let parked_b = s.park(&b, 1);
        assert_eq!(s.lease_for(&c, 4, false, now).len(), 3, "all but b's");
        s.unpark(parked_b);
        assert_eq!(s.lease_for(&c, 4, false, now).len(), 1);
    }

    /// Units of a job that cannot start (its film does not fit beside the
    /// running ones) are no units to queue: a results reply took the unit
    /// a parked idle worker waited for while such a job was queued.
    #[test]
    fn units_that_cannot_start_do_not_count_as_units_to_queue() {
        let now = Instant::now();
        let mut s = Scheduler::new(
            SchedConfig {
                // One film of 8x4.
                max_film_pixels: 32,
                ..SchedConfig::default()
            },
            KEY,
        );
        let busy = s.register("busy".into(), 2);
        let idle = s.register("idle".into(), 1);
        s.add_job(job(&s, "a", 0, 8, 4));
        let held = s.lease_for(&busy, 2, true, now);
        assert_eq!(held.len(), 2, "a's two units");
        // 4 units whose film would be a second one: it waits.
        s.add_job(job(&s, "big", 0, 8, 8));
        assert!(s.lease_for(&idle, 1, true, now).is_empty(), "big waits");
        let parked = s.park(&idle, 1);
        // A unit of a comes back (a release); the idle worker's poll is
        // woken, but the busy worker's results reply comes first.
        assert!(s.release(&held[1].lease_id));
        assert!(
            s.lease_for(&busy, 2, false, now).is_empty(),
            "the idle worker's, not one to queue"
        );
        s.unpark(parked);
        let got = s.lease_for(&idle, 1, true, now);
        assert_eq!(got.len(), 1);
        assert_eq!((got[0].job_id.as_str(), got[0].unit), ("a", 1));
    }

    /// A job restored ended without an end time is forgotten with its
    /// `ended` entry, keyed (0, id) (it stayed behind).
    #[test]
    fn forgetting_a_job_without_an_end_time_leaves_no_ended_entry() {
        let mut s = sched(Duration::from_secs(30));
        let mut e = job(&s, "e", 0, 8, 8);
        (e.state, e.finished_ms, e.end_stored, e.run) = (JobState::Failed, None, true, None);
        s.add_job(e);
        assert_eq!(s.forget_ended_before(u64::MAX, 10, u64::MAX).0, ["e"]);
        assert!(s.ended.is_empty(), "{:?}", s.ended);
    }

    /// A worker remembered from before a restart has its first long poll's
    /// idle share judged by its own slots (it was judged by 1: the slots
    /// were taken back after the share was computed).
    #[test]
    fn a_remembered_worker_gets_its_slots_on_its_first_poll() {
        let now = Instant::now();
        let mut s = sched(Duration::from_secs(30));
        let b = s.register("b".into(), 1);
        s.remember_worker("w_r".into(), "r".into(), 4);
        let _parked_b = s.park(&b, 1);
        s.add_job(job(&s, "four", 0, 16, 4));
        assert_eq!(
            s.lease_for("w_r", 4, true, now).len(),
            4,
            "its 4 idle threads"
        );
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
            .map(|g| (g.job_id, g.unit))
            .collect();
        let singles: Vec<(String, u32)> = (0..4)
            .filter_map(|_| b.lease("w", now))
            .map(|g| (g.job_id, g.unit))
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

    /// The films of running jobs share a budget: a job that holds none
    /// starts only while its own fits beside theirs, whatever its priority,
    /// and once one of them ends (which wakes the long polls). Every job a
    /// higher priority overtook kept its film, without bound.
    #[test]
    fn films_of_running_jobs_share_a_budget() {
        use futures::FutureExt;
        let t0 = Instant::now();
        let mut s = Scheduler::new(
            SchedConfig {
                lease: Duration::from_secs(10),
                // Two films of 8x4.
                max_film_pixels: 64,
                ..SchedConfig::default()
            },
            KEY,
        );
        let leased = |s: &mut Scheduler| s.lease("w", t0).map(|g| (g.job_id, g.unit));
        // Each job: 8x4 pixels in two 4x4 tiles, one pass.
        s.add_job(job(&s, "a", 0, 8, 4));
        assert_eq!(leased(&mut s), Some(("a".into(), 0)));
        s.add_job(job(&s, "b", 1, 8, 4));
        assert_eq!(leased(&mut s), Some(("b".into(), 0)), "b overtakes a");
        s.add_job(job(&s, "c", 2, 8, 4));
        // c would be a third film: the running jobs go on instead.
        assert_eq!(leased(&mut s), Some(("b".into(), 1)));
        assert_eq!(leased(&mut s), Some(("a".into(), 1)));
        assert_eq!(leased(&mut s), None, "c waits for room");
        let work = s.work.clone();
        let mut woken = std::pin::pin!(work.notified());
        woken.as_mut().enable();
        s.cancel("b").expect("b ends");
        assert!(woken.now_or_never().is_some(), "the long polls are woken");
        assert_eq!(leased(&mut s), Some(("c".into(), 0)));
        // In order: with a's film (32) held, e (64) does not fit, and d
        // (16), behind it, would, but waits: started, it would keep e out
        // for as long as small jobs keep coming.
        s.cancel("c").expect("c ends");
        s.add_job(job(&s, "e", 5, 8, 8));
        s.add_job(job(&s, "d", 0, 4, 4));
        assert_eq!(leased(&mut s), None, "d waits behind e");
        s.cancel("a").expect("a ends");
        assert_eq!(leased(&mut s), Some(("e".into(), 0)));
        // A film larger than the budget alone: it runs when no other is held.
        let mut s = Scheduler::new(
            SchedConfig {
                max_film_pixels: 16,
                ..SchedConfig::default()
            },
            KEY,
        );
        s.add_job(job(&s, "big", 0, 8, 4));
        assert_eq!(leased(&mut s), Some(("big".into(), 0)));
    }

    /// A job's film (64 bytes a pixel) exists from its first merged unit
    /// on: queued jobs, and jobs ended before any unit, hold none.
    #[test]
    fn a_film_is_made_at_the_first_merged_unit() {
        let t0 = Instant::now();
        let mut s = sched(Duration::from_secs(10));
        for id in ["a", "b"] {
            let j = job(&s, id, 0, 8, 4);
            s.add_job(j);
        }
        let film = |s: &Scheduler, id: &str| s.jobs[id].run.as_ref().map(|r| r.film.is_some());
        assert_eq!(film(&s, "a"), Some(false));
        let g = s.lease("w", t0).expect("a unit");
        assert_eq!(g.job_id, "a");
        assert_eq!(film(&s, "a"), Some(false), "leased is not merged");
        let (job_id, unit, tile) = tile_for(&s, &g.lease_id);
        assert!(matches!(
            s.merge(&g.lease_id, &job_id, unit, &tile),
            MergeOutcome::Merged(None)
        ));
        assert_eq!(film(&s, "a"), Some(true));
        let f = s.cancel("b").expect("b ends");
        assert!(f.film.is_none() && s.jobs["b"].final_film.is_none());
        let f = s.cancel("a").expect("a ends");
        assert!(f.film.is_some());
    }

    /// A worker that drops off the network loses every lease it holds
    /// within one lease time: that is one failure against it, not one per
    /// lease (four expiries kept it off the job at max_worker_failures 2).
    /// Each unit still counts its own.
    #[test]
    fn one_outage_is_one_failure_of_its_worker() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        // Eight units: it is not given the four it lost while "b" may take them.
        s.add_job(job(&s, "j", 0, 32, 4));
        let a = s.register("a".into(), 2);
        let held: Vec<String> = (0..4)
            .map(|_| s.lease(&a, t0).expect("unit").lease_id)
            .collect();
        // Two of them were extended a little before the worker went quiet.
        for l in &held[2..] {
            assert!(s.heartbeat(l, Some(&a), t0 + lease / 3).is_some());
        }
        assert!(s.reap(t0 + lease).is_empty());
        assert!(s.reap(t0 + lease + lease / 3).is_empty());
        let failures = |s: &Scheduler| {
            let run = s.jobs["j"].run.as_ref().expect("running");
            let units: Vec<u32> = run.units[..4].iter().map(|u| u.failures).collect();
            (units, failed(run, &a))
        };
        assert_eq!(failures(&s), (vec![1; 4], Some(1)));
        // It is back, and not kept off while another worker could render.
        let b = s.register("b".into(), 1);
        assert!(s.lease(&b, t0 + lease * 2).is_some());
        assert!(s.lease(&a, t0 + lease * 2).is_some(), "a is kept off");
        // Its next outage, a lease time later, is a second one.
        assert!(s.reap(t0 + lease * 4).is_empty());
        assert_eq!(failures(&s).1, Some(2));
    }

    /// A heartbeat sent before its worker reported the unit failed (or
    /// had its result rejected, or gave it back) arrives after: it must not
    /// take the unit back, which then expired unheard as a second failure.
    #[test]
    fn a_heartbeat_after_its_worker_ended_the_lease_does_not_resume_it() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        s.add_job(job(&s, "j", 0, 16, 4));
        let b = s.register("b".into(), 2);
        type End = fn(&mut Scheduler, &str, Instant);
        let ends: [(&str, End); 3] = [
            ("bad result", |s, id, t| {
                s.bad_result(id, "garbled", t);
            }),
            ("failure", |s, id, t| {
                s.fail(id, "crashed", t);
            }),
            ("release", |s, id, _| {
                s.release(id);
            }),
        ];
        let failures = |s: &Scheduler, unit: u32| {
            s.jobs["j"].run.as_ref().expect("running").units[unit as usize].failures
        };
        for (what, end) in ends {
            // A worker of its own each time: failures keep one off the job.
            let a = s.register(what.into(), 2);
            let l = s.lease(&a, t0).expect("unit");
            let before = failures(&s, l.unit);
            end(&mut s, &l.lease_id, t0);
            let r = s
                .heartbeat(&l.lease_id, Some(&a), t0 + lease / 3)
                .expect("our lease");
            assert!(r.cancel, "{what}: {r:?}");
            assert!(s.reap(t0 + lease * 2).is_empty());
            assert_eq!(s.metrics.units_expired.load(Ordering::Relaxed), 0, "{what}");
            // The unit is open again, to anyone.
            let again = s.lease(&b, t0 + lease * 2).expect("unit");
            assert_eq!(again.unit, l.unit, "{what}");
            s.release(&again.lease_id);
            let counted = failures(&s, l.unit) - before;
            assert_eq!(counted, u32::from(what != "release"), "{what}");
        }
        // So after a lease expired, too: its worker's failure report (or
        // release) arriving before its late heartbeat. (A job of its own:
        // unit 0 of the first has failed enough.)
        s.add_job(job(&s, "k", 1, 16, 4));
        let a = s.register("a".into(), 2);
        let l = s.lease(&a, t0 + lease * 2).expect("unit");
        assert!(s.reap(t0 + lease * 3).is_empty());
        assert!(matches!(
            s.fail(&l.lease_id, "crashed", t0 + lease * 3),
            Some(None)
        ));
        let r = s
            .heartbeat(&l.lease_id, Some(&a), t0 + lease * 3)
            .expect("ours");
        assert!(r.cancel, "{r:?}");
        // Past its time the record is gone, and a heartbeat resumes an
        // ended lease nobody took, as after a restart.
        let l = s.lease(&a, t0).expect("unit");
        s.release(&l.lease_id);
        assert!(s.reap(t0 + lease * 4).is_empty());
        assert!(s.closed.is_empty(), "{:?}", s.closed);
        let r = s
            .heartbeat(&l.lease_id, Some(&a), t0 + lease * 4)
            .expect("ours");
        assert!(!r.cancel, "{r:?}");
    }

    /// A lease whose expiry counted a failure, then resumed by its
    /// worker's late heartbeat, counts nothing more when that worker reports
    /// the unit failed: it counted twice for one failure, so a unit failed
    /// its job after fewer real failures than `max_unit_failures`.
    #[test]
    fn a_resumed_lease_that_fails_counts_one_failure() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        s.cfg.max_unit_failures = 100;
        s.add_job(job(&s, "j", 0, 16, 4));
        let failures = |s: &Scheduler, unit: u32| {
            let run = s.jobs["j"].run.as_ref().expect("running");
            (
                run.units[unit as usize].failures,
                run.worker_failures
                    .iter()
                    .map(|(w, t)| (w.clone(), t.len()))
                    .collect::<HashMap<_, _>>(),
            )
        };
        type End = fn(&mut Scheduler, &str, Instant);
        let ends: [(&str, End); 2] = [
            ("failure", |s, id, t| {
                s.fail(id, "crashed", t);
            }),
            ("bad result", |s, id, t| {
                s.bad_result(id, "garbled", t);
            }),
        ];
        for (k, (what, end)) in ends.into_iter().enumerate() {
            let a = s.register(what.into(), 2);
            let t = t0 + lease * (4 * k as u32);
            let l = s.lease(&a, t).expect("unit");
            // Heartbeated once (its worker knew of it), then silent.
            s.heartbeat(&l.lease_id, Some(&a), t + lease / 3);
            let before = failures(&s, l.unit).0;
            assert!(s.reap(t + lease * 2).is_empty());
            let after_expiry = failures(&s, l.unit);
            assert_eq!(after_expiry.0, before + 1, "{what}: the expiry counts");
            let r = s
                .heartbeat(&l.lease_id, Some(&a), t + lease * 2)
                .expect("ours");
            assert!(!r.cancel, "{what}: resumed {r:?}");
            end(&mut s, &l.lease_id, t + lease * 2);
            assert_eq!(failures(&s, l.unit), after_expiry, "{what}");
            // (Its record went with the resume.)
            assert!(s.expired.is_empty());
        }
        // Past the record's time, a late heartbeat resumes it as after a
        // restart, and a failure then counts.
        let a = s.register("late".into(), 2);
        let t = t0 + lease * 12;
        let l = s.lease(&a, t).expect("unit");
        s.heartbeat(&l.lease_id, Some(&a), t + lease / 3);
        assert!(s.reap(t + lease * 2).is_empty());
        let after_expiry = failures(&s, l.unit).0;
        assert!(s.reap(t + lease * 6).is_empty());
        assert!(s.expired.is_empty(), "{:?}", s.expired);
        s.heartbeat(&l.lease_id, Some(&a), t + lease * 6);
        s.fail(&l.lease_id, "crashed", t + lease * 6);
        assert_eq!(failures(&s, l.unit).0, after_expiry + 1);
        // One outage expires three leases of a worker: each unit counts, the
        // worker once. Resumed and then failed, each unit counts nothing
        // more, and the worker the two failures its outage did not count.
        s.add_job(job(&s, "k", 1, 64, 64));
        let w = s.register("outage".into(), 4);
        let t = t0 + lease * 20;
        let ls: Vec<Lease> = (0..3).map(|_| s.lease(&w, t).expect("unit")).collect();
        for l in &ls {
            assert_eq!(l.job_id, "k");
            s.heartbeat(&l.lease_id, Some(&w), t + lease / 3);
        }
        assert!(s.reap(t + lease * 2).is_empty());
        let of_k = |s: &Scheduler| {
            let run = s.jobs["k"].run.as_ref().expect("running");
            let units: Vec<u32> = ls
                .iter()
                .map(|l| run.units[l.unit as usize].failures)
                .collect();
            (units, failed(run, &w))
        };
        assert_eq!(of_k(&s), (vec![1, 1, 1], Some(1)));
        for l in &ls {
            s.heartbeat(&l.lease_id, Some(&w), t + lease * 2);
            s.fail(&l.lease_id, "crashed", t + lease * 2);
        }
        assert_eq!(of_k(&s), (vec![1, 1, 1], Some(3)));
    }

    /// A worker that says it stopped is offline at once and no longer one
    /// who may take a job; the lease still under it (granted to a poll it
    /// dropped) is requeued with nobody blamed, and its id is retired.
    #[test]
    fn a_worker_that_left_is_offline_and_its_lost_grants_requeued() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        s.add_job(job(&s, "j", 0, 4, 4));
        let a = s.register("a".into(), 1);
        let b = s.register("b".into(), 1);
        let state = |s: &Scheduler, w: &str| {
            s.worker_views(t0, Duration::from_secs(60))
                .into_iter()
                .find(|v| v.id == w)
                .map(|v| v.state)
        };
        assert_eq!(state(&s, &b), Some(WorkerState::Idle));
        let run = s.jobs["j"].run.as_ref().expect("running");
        assert!(s.another_may_take(run, &a, t0));
        let lost = s.lease(&b, t0).expect("a unit for b");
        assert_eq!(s.leave(&b), Some(1), "the lease b never heard of");
        assert_eq!(s.leave("w_nobody"), None);
        assert_eq!(state(&s, &b), Some(WorkerState::Offline));
        let run = s.jobs["j"].run.as_ref().expect("running");
        assert!(!s.another_may_take(run, &a, t0), "b left");
        assert!(run.open.contains(&lost.unit), "requeued at once");
        assert_eq!(s.metrics.units_failed.load(Ordering::Relaxed), 0);
        assert_eq!(s.metrics.units_expired.load(Ordering::Relaxed), 0);
        let beat = s.heartbeat(&lost.lease_id, Some(b.as_str()), t0);
        assert!(beat.is_some_and(|r| r.cancel), "no resuming it");
        // Retired: nothing more under its id; another worker takes the unit.
        assert!(!s.knows_worker(&b));
        assert!(s.lease(&b, t0).is_none());
        assert_eq!(state(&s, &b), Some(WorkerState::Offline));
        assert_eq!(s.lease(&a, t0).map(|l| l.unit), Some(lost.unit));
        // Out of the list after an hour's silence, and still retired (a
        // silent one that did not leave is taken back).
        let later = t0 + Duration::from_secs(7200);
        s.reap(later);
        assert_eq!(state(&s, &b), None);
        assert!(!s.knows_worker(&b));
        assert!(s.lease(&b, later).is_none());
        assert!(s.knows_worker(&a));
    }

    /// A worker that stands still past its lease (SIGSTOP, a host paused,
    /// a swap storm) and comes back is not a lost worker: each expiry counts
    /// until its heartbeat resumes the lease, then no more. Three such
    /// pauses failed a one-unit job its worker went on rendering, with
    /// `max_unit_failures` 3; a worker that never comes back still fails it.
    #[test]
    fn a_worker_that_comes_back_after_its_lease_ran_out_is_not_blamed() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        assert_eq!(s.cfg.max_unit_failures, 3);
        // One unit (4x4 pixels in tiles of 4).
        s.add_job(job(&s, "j", 0, 4, 4));
        let count = |s: &Scheduler| {
            let run = s.jobs["j"].run.as_ref().expect("running");
            (
                run.units[0].failures,
                run.worker_failures
                    .values()
                    .map(|t| t.len() as u32)
                    .sum::<u32>(),
            )
        };
        let w = s.register("paused".into(), 1);
        let l = s.lease(&w, t0).expect("unit");
        let mut t = t0;
        for pause in 0..5 {
            s.heartbeat(&l.lease_id, Some(&w), t + lease / 3);
            t += lease * 2;
            assert!(s.reap(t).is_empty(), "pause {pause} failed the job");
            assert_eq!(count(&s), (1, 1), "pause {pause}: the expiry counts");
            let r = s.heartbeat(&l.lease_id, Some(&w), t).expect("ours");
            assert!(!r.cancel, "pause {pause}: resumed {r:?}");
            assert_eq!(count(&s), (0, 0), "pause {pause}: taken back");
        }
        // Then it is lost for good: its lease and the next two run out
        // unheard, and the third expiry fails the job.
        t += lease * 2;
        let mut ended = s.reap(t);
        for _ in 0..2 {
            assert!(ended.is_empty());
            let l = s.lease(&w, t).expect("the unit again");
            s.heartbeat(&l.lease_id, Some(&w), t + lease / 3);
            t += lease * 2;
            ended.extend(s.reap(t));
        }
        assert_eq!(ended.len(), 1, "failed at the third loss");
        assert_eq!(s.jobs["j"].state, JobState::Failed);
    }

    /// The same when what comes back after the expiry is the result, not a
    /// heartbeat: a worker whose link dropped for longer than a lease, twice,
    /// and delivered both units is not kept off the job (two failures would
    /// do it while another worker is live).
    #[test]
    fn a_worker_whose_late_results_land_is_not_blamed() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        assert_eq!(s.cfg.max_worker_failures, 2);
        // Four units (16x4 pixels in tiles of 4).
        s.add_job(job(&s, "j", 0, 16, 4));
        let blamed = |s: &Scheduler| {
            let run = s.jobs["j"].run.as_ref().expect("running");
            run.worker_failures
                .values()
                .map(|t| t.len() as u32)
                .sum::<u32>()
        };
        let w = s.register("paused".into(), 1);
        let other = s.register("other".into(), 1);
        let mut t = t0;
        for outage in 0..2 {
            let l = s.lease(&w, t).expect("a unit");
            s.heartbeat(&l.lease_id, Some(&w), t + lease / 3);
            t += lease * 2;
            assert!(s.reap(t).is_empty());
            assert_eq!(blamed(&s), 1, "outage {outage}: the expiry counts");
            let (job_id, unit, tile) = tile_for(&s, &l.lease_id);
            let got = s.merge_from(&l.lease_id, &job_id, unit, &tile, Some(&w));
            assert!(matches!(got, MergeOutcome::Merged(None)), "{got:?}");
            assert_eq!(blamed(&s), 0, "outage {outage}: taken back");
            // Rendered under a lease this process granted: timed, late or
            // not (its samples were left out of the job's rate).
            assert_eq!(s.metrics.unit_seconds.count(), outage + 1, "timed");
        }
        // `other` is live (it takes a unit and gives it back), and `paused`
        // still gets the job's units.
        let g = s.lease(&other, t).expect("a unit");
        assert!(s.release(&g.lease_id));
        assert!(s.lease(&w, t).is_some(), "not kept off");
    }

    #[test]
    fn a_worker_is_kept_off_a_job_only_while_another_can_take_it() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        // max_worker_failures 2, max_unit_failures 3; leases are given back
        // (release: no failure) unless failed, so unit 0 is always next.
        let j = job(&s, "j", 0, 16, 4);
        s.add_job(j);
        let take = |s: &mut Scheduler, w: &str, t: Instant| {
            let g = s.lease(w, t)?;
            assert!(s.release(&g.lease_id));
            Some(g.unit)
        };
        for _ in 0..2 {
            let l = s.lease("a", t0).expect("a unit").lease_id;
            assert!(matches!(s.fail(&l, "boom", t0), Some(None)));
        }
        // "a" alone: kept off, the job would never end; so it goes on.
        assert_eq!(take(&mut s, "a", t0), Some(0), "the only worker");
        // Another worker, heard from now, that may take the job: "a" waits.
        assert_eq!(take(&mut s, "b", t0), Some(0));
        assert_eq!(take(&mut s, "a", t0), None, "kept off while b can take it");
        // b silent for a lease time: a takes the job up again.
        assert_eq!(take(&mut s, "a", t0 + lease), Some(0));
        // Unit 0's third failure, on a second worker, fails the job.
        let l = s.lease("b", t0 + lease).expect("b").lease_id;
        let f = s
            .fail(&l, "bang", t0 + lease)
            .flatten()
            .expect("the job failed");
        assert!(
            f.error.as_deref().is_some_and(|e| e.contains("bang")),
            "{f:?}"
        );

        // A farm of one worker (`serve`): its failures end the job too.
        let mut s = sched(lease);
        let j = job(&s, "j", 0, 16, 4);
        s.add_job(j);
        let f = std::iter::repeat_with(|| {
            let g = s.lease("a", t0).expect("the only worker goes on");
            s.fail(&g.lease_id, "boom", t0).expect("our lease")
        })
        .take(3)
        .flatten()
        .next()
        .expect("the job failed");
        assert_eq!(f.state, JobState::Failed);
        assert!(
            f.error.as_deref().is_some_and(|e| e.contains("boom")),
            "{f:?}"
        );
        assert!(s.lease("a", t0).is_none());
    }

    /// A worker's failures on a job count only within the window: two
    /// blips hours apart kept it off a long job for good.
    #[test]
    fn a_workers_failures_on_a_job_wear_off() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        s.cfg.max_unit_failures = 100;
        let window = s.cfg.worker_failure_window;
        s.add_job(job(&s, "j", 0, 16, 4));
        let take = |s: &mut Scheduler, w: &str, t: Instant| {
            let g = s.lease(w, t)?;
            assert!(s.release(&g.lease_id));
            Some(g.unit)
        };
        let fail = |s: &mut Scheduler, t: Instant| {
            let l = s.lease("a", t).expect("a unit").lease_id;
            assert!(matches!(s.fail(&l, "blip", t), Some(None)));
        };
        // "b" is heard from just before "a" asks, each time: "a" is kept
        // off whenever its failures say so. (Else it gets unit 1: unit 0,
        // which it failed, is for "b".)
        fail(&mut s, t0);
        let later = t0 + window;
        fail(&mut s, later);
        assert_eq!(take(&mut s, "b", later), Some(0));
        assert_eq!(
            take(&mut s, "a", later),
            Some(1),
            "its first is a window old"
        );
        fail(&mut s, later + lease);
        assert_eq!(take(&mut s, "b", later + lease), Some(0));
        assert_eq!(
            take(&mut s, "a", later + lease),
            None,
            "two within the window"
        );
        // Until the older of those two is a window old.
        let t = later + window;
        assert_eq!(take(&mut s, "b", t), Some(0));
        assert_eq!(take(&mut s, "a", t), Some(1));
    }

    /// A worker that fails every unit of a job (out of memory, say) is
    /// not given a unit it failed while another worker may take it: it
    /// took the same unit straight back (the lowest open), and once its
    /// failures on the job wore off it failed that unit a third time,
    /// failing the job while another worker, busy, would have rendered it.
    #[test]
    fn a_worker_is_not_given_a_unit_it_failed_while_another_may_take_it() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        let window = s.cfg.worker_failure_window;
        s.add_job(job(&s, "j", 0, 16, 4));
        // "busy" renders unit 0 throughout, heard from by its heartbeats.
        let busy = s.lease("busy", t0).expect("unit 0");
        let mut failed = Vec::new();
        for round in 0..4 {
            let t = t0 + window * round;
            assert!(
                !s.heartbeat(&busy.lease_id, Some("busy"), t)
                    .expect("ours")
                    .cancel
            );
            while let Some(l) = s.lease("bad", t) {
                assert!(
                    !failed.contains(&l.unit),
                    "unit {} again, round {round}",
                    l.unit
                );
                failed.push(l.unit);
                assert!(matches!(
                    s.fail(&l.lease_id, "out of memory", t),
                    Some(None)
                ));
            }
        }
        assert_eq!(failed, [1, 2, 3], "two, then one a window later");
        assert_eq!(s.jobs["j"].state, JobState::Running);
        // A unit every worker at hand failed goes to one of them: "busy"
        // fails unit 0, which "bad" failed too (it never had it: give it
        // a failure of its own, by hand, as if it had), and each of them may
        // then take it. It waited for ever, its job with it.
        let t = t0 + window * 3;
        if let Some(by) = s.jobs.get_mut("j").and_then(|j| j.run.as_mut()) {
            by.failed_by.entry(0).or_default().push("bad".into());
        }
        assert!(matches!(
            s.fail(&busy.lease_id, "out of memory", t),
            Some(None)
        ));
        let again = s.lease("busy", t).expect("a unit");
        assert_eq!(again.unit, 0, "both failed it: it is for either");
        assert!(s.release(&again.lease_id));
        // Unless a third worker that has not failed it is at hand.
        let fresh = s.lease("fresh", t).expect("unit 0");
        assert_eq!(fresh.unit, 0);
        assert!(s.release(&fresh.lease_id));
        assert_ne!(s.lease("busy", t).map(|l| l.unit), Some(0));
        // Alone, it is given them again: a failing job still fails.
        let t = t0 + window * 4 + lease;
        let f = std::iter::repeat_with(|| {
            let l = s.lease("bad", t).expect("the only worker goes on");
            s.fail(&l.lease_id, "out of memory", t).expect("ours")
        })
        .take(6)
        .flatten()
        .next()
        .expect("the job failed");
        assert_eq!(f.state, JobState::Failed);
    }

    #[test]
    fn reap_expires_only_passed_deadlines_and_heartbeats_extend_them() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        let j = job(&s, "j", 0, 8, 4);
        s.add_job(j);
        let a = s.lease("w", t0).expect("unit 0").lease_id;
        let b = s.lease("w", t0).expect("unit 1").lease_id;
        // `a` is heartbeated half-way; `b` is not.
        let hb = s.heartbeat(&a, None, t0 + lease / 2).expect("known lease");
        assert!(!hb.cancel);
        assert!(s.reap(t0 + lease - Duration::from_millis(1)).is_empty());
        assert_eq!(s.live_leases(), 2);
        s.reap(t0 + lease);
        assert_eq!(s.live_leases(), 1, "b expired, a was extended");
        assert_eq!(s.metrics.units_expired.load(Ordering::Relaxed), 1);
        // b's unit is open again and leased next.
        assert_eq!(s.lease("w2", t0 + lease).map(|g| g.unit), Some(1));
        s.reap(t0 + lease / 2 + lease);
        assert_eq!(
            s.metrics.units_expired.load(Ordering::Relaxed),
            2,
            "a expired at its extended deadline"
        );
        // An expired lease leaves no record; its late result still lands.
        assert!(matches!(s.result_target(&b), ResultTarget::Open { .. }));
        // The unit leased to w2 is held until its job ends.
        let views = s.worker_views(t0 + lease, lease);
        let current: usize = views.iter().map(|v| v.current.len()).sum();
        assert_eq!(current, 1);
        assert!(s.cancel("j").is_some());
        assert_eq!(s.live_leases(), 0, "a job's end kills its leases");
        let views = s.worker_views(t0 + lease, lease);
        assert!(views.iter().all(|v| v.current.is_empty()));
    }

    /// An expired lease whose worker never heartbeated it but went on
    /// calling (the grant's reply was lost) is requeued without a failure;
    /// one whose worker fell silent, or that was heartbeated before its
    /// worker went away, counts as before.
    #[test]
    fn a_lost_grant_blames_nobody() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(30);
        let mut s = sched(lease);
        let j = job(&s, "j", 0, 16, 4);
        s.add_job(j);
        let lost = s.lease("alive", t0).expect("unit 0").lease_id;
        let silent = s.lease("silent", t0).expect("unit 1").lease_id;
        let known = s.lease("beat-then-gone", t0).expect("unit 2").lease_id;
        assert!(
            !s.heartbeat(&known, None, t0 + lease / 3)
                .expect("ours")
                .cancel
        );
        // "alive" asks for work again, past the time a heartbeat was due.
        let other = s.lease("alive", t0 + lease / 2).expect("unit 3");
        assert!(
            !s.heartbeat(&other.lease_id, None, t0 + lease)
                .expect("ours")
                .cancel
        );
        s.reap(t0 + lease + lease / 3 + Duration::from_millis(1));
        assert_eq!(s.live_leases(), 1, "three expired, `other` lives");
        assert_eq!(s.metrics.units_expired.load(Ordering::Relaxed), 3);
        let run = s.jobs["j"].run.as_ref().expect("running");
        let f = |u: usize, w: &str| (run.units[u].failures, failed(run, w));
        assert_eq!(f(0, "alive"), (0, None), "the lost grant: nobody blamed");
        assert_eq!(f(1, "silent"), (1, Some(1)));
        assert_eq!(f(2, "beat-then-gone"), (1, Some(1)));
        let _ = (lost, silent);
    }

    /// A worker silent for an hour leaves the list, and comes back under
    /// its name when it calls again.
    #[test]
    fn a_worker_silent_for_an_hour_comes_back_under_its_name() {
        let t0 = Instant::now();
        let mut s = sched(Duration::from_secs(30));
        let id = s.register("render-7".into(), 4);
        let later = t0 + Duration::from_secs(3601);
        s.reap(later);
        assert!(!s.workers.contains_key(&id), "out of the list");
        assert!(s.lease(&id, later).is_none(), "no work; it called");
        let w = &s.workers[&id];
        assert_eq!((w.name.as_str(), w.slots), ("render-7", 4));
    }

    /// A queued job whose first unit after a restart comes back on a lease
    /// granted before it: announced as running before the unit, and with no
    /// rate (and so no ETA) from a unit this run did not see rendered.
    #[test]
    fn a_result_from_before_a_restart_starts_the_job_without_a_rate() {
        let mut s = sched(Duration::from_secs(30));
        s.add_job(job(&s, "j", 0, 8, 4));
        let mut rx = s.events.subscribe();
        let old = lease_id::mint(&KEY, "j", 0, 12345);
        let (job_id, unit, tile) = tile_for(&s, &old);
        assert!(matches!(
            s.merge(&old, &job_id, unit, &tile),
            MergeOutcome::Merged(None)
        ));
        let first = rx.try_recv().expect("an event");
        assert!(
            matches!(&*first, JobEvent::State { job } if job.state == JobState::Running),
            "{first:?}"
        );
        assert!(matches!(
            &*rx.try_recv().expect("event"),
            JobEvent::Unit { .. }
        ));
        let p = s.jobs["j"].progress();
        assert_eq!((p.units_done, p.eta_seconds), (1, None));
    }

    /// After the coordinator stood still past its leases' deadlines, the
    /// renewal gives each a full lease from then: nothing expires, nobody
    /// is blamed, and a lease unheard for a whole lease after that expires.
    #[test]
    fn leases_outlive_a_stall_of_the_coordinator() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(10);
        let mut s = sched(lease);
        s.add_job(job(&s, "j", 0, 8, 4));
        let a = s.lease("w1", t0).expect("unit 0").lease_id;
        s.lease("w2", t0).expect("unit 1");
        let woke = t0 + 3 * lease;
        s.renew_all_leases(woke);
        assert!(s.reap(woke).is_empty());
        assert_eq!(s.metrics.units_expired.load(Ordering::Relaxed), 0);
        assert!(
            s.heartbeat(&a, None, woke + lease / 2)
                .is_some_and(|h| !h.cancel)
        );
        s.reap(woke + lease + Duration::from_millis(1));
        assert_eq!(
            s.metrics.units_expired.load(Ordering::Relaxed),
            1,
            "unit 1's, unheard"
        );
        let run = s.jobs["j"].run.as_ref().expect("running");
        assert_eq!(run.units[1].failures, 1);
        assert_eq!(run.units[0].failures, 0);
    }

    /// Leases and the queue bound look at the unfinished jobs only, kept
    /// as jobs are added, end and are removed; a job that ended is never
    /// leased from again.
    #[test]
    fn only_unfinished_jobs_are_looked_at() {
        let t0 = Instant::now();
        let mut s = sched(Duration::from_secs(30));
        for id in ["a", "b", "c"] {
            s.add_job(job(&s, id, 0, 8, 8));
        }
        assert_eq!(s.open_units(), 12);
        assert!(s.cancel("a").is_some());
        s.remove_job("b");
        let ids: Vec<&str> = s.unfinished.iter().map(|(_, id)| id.as_str()).collect();
        assert_eq!(ids, ["c"]);
        assert_eq!(s.open_units(), 4);
        for _ in 0..4 {
            assert_eq!(s.lease("w", t0).expect("a unit of c").job_id, "c");
        }
        assert!(s.lease("w", t0).is_none());
    }

    /// Only ended jobs whose end is stored are forgotten, those that ended
    /// before the cutoff, earliest first and at most `max` at a time, with
    /// their keys; a job not ended never is.
    #[test]
    fn ended_jobs_are_forgotten_once_stored_and_past_the_cutoff() {
        let mut s = sched(Duration::from_secs(30));
        for id in ["a", "b", "c", "d"] {
            let mut j = job(&s, id, 0, 8, 8);
            j.idempotency_key = Some(format!("k-{id}"));
            s.add_job(j);
        }
        // As restored: ended at 5 ms, its end stored.
        let mut e = job(&s, "e", 0, 8, 8);
        (e.state, e.finished_ms, e.end_stored, e.run) = (JobState::Completed, Some(5), true, None);
        s.add_job(e);
        for id in ["a", "b", "c"] {
            assert!(s.cancel(id).is_some());
        }
        assert_eq!(
            s.forget_ended_before(5, 10, u64::MAX).0,
            Vec::<String>::new()
        );
        assert_eq!(s.forget_ended_before(6, 10, u64::MAX).0, ["e"]);
        assert_eq!(
            s.forget_ended_before(u64::MAX, 10, u64::MAX).0,
            Vec::<String>::new(),
            "no end stored"
        );
        for id in ["a", "c", "d"] {
            s.jobs.get_mut(id).expect("job").end_stored = true;
        }
        let (first, more) = s.forget_ended_before(u64::MAX, 1, u64::MAX);
        assert!(more);
        assert_eq!(first.len(), 1);
        let (second, more) = s.forget_ended_before(u64::MAX, 10, u64::MAX);
        assert!(!more);
        let mut both = [first, second].concat();
        both.sort();
        assert_eq!(both, ["a", "c"]);
        let mut kept: Vec<&String> = s.jobs.keys().collect();
        kept.sort();
        assert_eq!(kept, ["b", "d"]);
        let mut keys: Vec<&String> = s.idempotency.keys().collect();
        keys.sort();
        assert_eq!(keys, ["k-b", "k-d"]);
        assert_eq!(s.ended.len(), 1, "b's end, not stored");
    }

    /// A batch of jobs to forget stops at its stored film bytes too, the
    /// rest left for the next: one transaction deleted 256 jobs' films
    /// whatever they weighed, holding the store's one writer. A film
    /// larger than the cap still goes, alone.
    #[test]
    fn a_forget_batch_stops_at_its_film_bytes() {
        let mut s = sched(Duration::from_secs(30));
        for (t, (id, bytes)) in [("a", 40), ("b", 50), ("c", 200), ("d", 10), ("e", 0)]
            .into_iter()
            .enumerate()
        {
            let mut j = job(&s, id, 0, 8, 8);
            (j.state, j.finished_ms, j.end_stored, j.run) =
                (JobState::Completed, Some(t as u64), true, None);
            j.stored_film_bytes = bytes;
            s.add_job(j);
        }
        let mut batch = || s.forget_ended_before(u64::MAX, 10, 100);
        assert_eq!(
            batch(),
            (vec!["a".into(), "b".into()], true),
            "c would pass 100"
        );
        assert_eq!(batch(), (vec!["c".into()], true), "alone, past the cap");
        assert_eq!(batch(), (vec!["d".into(), "e".into()], false));
        assert_eq!(batch(), (vec![], false));
    }

    /// A unit this run did not time (its lease is gone: from before a
    /// restart, or expired) leaves the rate; no checkpoint counts more
    /// samples than are done. Left out after its checkpoint was recorded,
    /// it was counted in that checkpoint twice, and once that checkpoint
    /// was the window's base the rate was too low, or none.
    #[test]
    fn an_untimed_unit_is_left_out_of_the_rate_once() {
        let t0 = Instant::now();
        let mut s = sched(Duration::from_secs(30));
        s.add_job(job(&s, "j", 0, 16, 16));
        let timed = s.lease("w", t0).expect("unit").lease_id;
        let late = s.lease("w", t0).expect("unit").lease_id;
        let (job_id, unit, tile) = tile_for(&s, &timed);
        assert!(matches!(
            s.merge(&timed, &job_id, unit, &tile),
            MergeOutcome::Merged(_)
        ));
        // Past the checkpoint spacing, so the next merge records one.
        std::thread::sleep(crate::farm::coordinator::rate::SPACING + Duration::from_millis(50));
        let (job_id, unit, tile) = tile_for(&s, &late);
        s.leases.remove(&late);
        assert!(matches!(
            s.merge(&late, &job_id, unit, &tile),
            MergeOutcome::Merged(_)
        ));
        let j = &s.jobs["j"];
        let window = j.run.as_ref().and_then(|r| r.rate.as_ref()).expect("rate");
        assert_eq!(window.newest(), Some(j.samples_done));
    }

    /// A job whose merges stop (its last units held by a worker that died)
    /// has no ETA, instead of one that says "done in a moment" until the
    /// leases run out. (Sleeps past the one-second floor of the stall.)
    #[test]
    fn a_stalled_job_has_no_eta() {
        let t0 = Instant::now();
        let mut s = sched(Duration::from_secs(30));
        // 16 x 16 pixels in 4 x 4 tiles: 16 units of 16 samples.
        let j = job(&s, "j", 0, 16, 16);
        s.add_job(j);
        let ids: Vec<String> = (0..16)
            .map(|u| {
                s.lease("w", t0)
                    .unwrap_or_else(|| panic!("unit {u}"))
                    .lease_id
            })
            .collect();
        assert_eq!(s.jobs["j"].progress().eta_seconds, None, "no rate yet");
        for id in &ids[..15] {
            let (job_id, unit, tile) = tile_for(&s, id);
            assert!(matches!(
                s.merge(id, &job_id, unit, &tile),
                MergeOutcome::Merged(_)
            ));
        }
        let eta = s.jobs["j"].progress().eta_seconds;
        assert!(eta.is_some_and(|e| e >= 0.0), "merging: {eta:?}");
        // One unit left, one in flight: at this rate it takes a fifteenth
        // of the time so far, so the stall shows after about a second.
        std::thread::sleep(Duration::from_millis(1500));
        assert_eq!(s.jobs["j"].progress().eta_seconds, None, "stalled");
        let (job_id, unit, tile) = tile_for(&s, &ids[15]);
        assert!(matches!(
            s.merge(&ids[15], &job_id, unit, &tile),
            MergeOutcome::Merged(_)
        ));
    }

    #[test]
    fn ended_leases_leave_no_record_and_their_ids_still_find_their_unit() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(1);
        let mut s = sched(lease);
        let j = job(&s, "j", 0, 16, 4);
        s.add_job(j);
        let done = s.lease("w", t0).expect("unit 0").lease_id;
        let held = s.lease("w", t0).expect("unit 1").lease_id;
        // Its worker is never heard from again (heard from, it would not
        // be blamed: see `a_lost_grant_blames_nobody`).
        let lapsed = s.lease("gone", t0).expect("unit 2").lease_id;
        let (job_id, unit, tile) = tile_for(&s, &done);
        assert!(matches!(
            s.merge(&done, &job_id, unit, &tile),
            MergeOutcome::Merged(None)
        ));
        // `held` lives on by heartbeats; `lapsed` expires.
        for k in 1..=100u32 {
            let t = t0 + lease / 2 * k;
            assert!(!s.heartbeat(&held, None, t).expect("ours").cancel);
            s.reap(t);
        }
        assert_eq!(s.live_leases(), 1, "only the held lease has a record");
        assert_eq!(s.leases.keys().collect::<Vec<_>>(), [&held]);
        assert_eq!(s.result_target(&done), ResultTarget::Duplicate);
        assert!(matches!(
            s.result_target(&lapsed),
            ResultTarget::Open { unit: 2, .. }
        ));
        // Ids not minted under this key name nothing.
        let mut other = Scheduler::new(SchedConfig::default(), [8; 32]);
        let j = job(&other, "j", 0, 12, 4);
        other.add_job(j);
        let foreign = other.lease("w", t0).expect("unit").lease_id;
        assert_eq!(s.result_target(&foreign), ResultTarget::Unknown);
        assert!(s.heartbeat(&foreign, None, t0).is_none());
        assert!(!s.release(&foreign));
        assert!(s.fail(&foreign, "x", t0).is_none());
        // Giving back, failing, or sending garbage on an ended lease changes
        // nothing: the unit's one failure is its expiry.
        assert!(s.release(&lapsed));
        assert!(matches!(s.fail(&lapsed, "late", t0), Some(None)));
        assert!(s.bad_result(&lapsed, "garbage", t0).is_none());
        assert_eq!(s.live_leases(), 1);
        let failures = |s: &Scheduler| {
            let run = s.jobs["j"].run.as_ref().expect("running");
            (run.units[2].failures, failed(run, "gone"))
        };
        assert_eq!(failures(&s), (1, Some(1)));
        // The lapsed lease's heartbeat takes its open unit back ...
        let t = t0 + lease * 60;
        assert!(!s.heartbeat(&lapsed, None, t).expect("ours").cancel);
        assert_eq!(s.live_leases(), 2);
        // ... so it is not leased again, and its result completes it.
        let next = s.lease("w2", t).expect("unit 3");
        assert_eq!(next.unit, 3);
        let (job_id, unit, tile) = tile_for(&s, &lapsed);
        assert!(matches!(
            s.merge(&lapsed, &job_id, unit, &tile),
            MergeOutcome::Merged(None)
        ));
        assert_eq!(s.result_target(&lapsed), ResultTarget::Duplicate);
        assert!(s.heartbeat(&lapsed, None, t).expect("ours").cancel);
    }

    #[test]
    fn leases_from_before_a_restart_land_after_it() {
        let t0 = Instant::now();
        let mut before = sched(Duration::from_secs(30));
        let j = job(&before, "j", 0, 8, 4);
        before.add_job(j);
        let a = before.lease("w", t0).expect("unit 0").lease_id;
        let b = before.lease("w", t0).expect("unit 1").lease_id;
        // The restarted scheduler has the job (from the store), no leases,
        // and the same key.
        let mut after = sched(Duration::from_secs(30));
        let j = job(&after, "j", 0, 8, 4);
        after.add_job(j);
        assert_eq!(after.live_leases(), 0);
        let (job_id, unit, tile) = tile_for(&after, &a);
        assert_eq!(unit, 0);
        assert!(matches!(
            after.merge(&a, &job_id, unit, &tile),
            MergeOutcome::Merged(None)
        ));
        // b's worker heartbeats before anyone else takes unit 1: it resumes.
        assert!(!after.heartbeat(&b, None, t0).expect("ours").cancel);
        assert!(after.lease("w2", t0).is_none(), "both units are taken");
        // Resumed without a known worker: listed under nobody.
        let views = after.worker_views(t0, Duration::from_secs(30));
        assert!(views.iter().all(|v| v.current.is_empty()));
        // The restored job was queued; its first late unit started it.
        assert_eq!(after.jobs["j"].state, JobState::Running);
        let started = after.take_started();
        assert_eq!(started.len(), 1);
        assert_eq!(started[0].0, "j");
        assert!(after.take_started().is_empty());
    }

    /// A worker `name` with `slots` and its leases on units 0 and 1 of a
    /// 16x4 job "j", granted at `t0` by a scheduler that then went away (a
    /// restart): `(worker id, lease of unit 0, lease of unit 1)`.
    fn leased_before_a_restart(name: &str, slots: u32, t0: Instant) -> (String, String, String) {
        let mut before = sched(Duration::from_secs(30));
        before.add_job(job(&before, "j", 0, 16, 4));
        let w = before.register(name.into(), slots);
        let a = before.lease(&w, t0).expect("unit 0").lease_id;
        let b = before.lease(&w, t0).expect("unit 1").lease_id;
        (w, a, b)
    }

    /// After a restart the lowest open units of a started job, the ones
    /// the workers of before may still be rendering, go to other workers
    /// last: their own heartbeats take them back first, and nobody renders
    /// them twice. With nothing else open they are leased at once.
    #[test]
    fn units_held_back_after_a_restart_wait_for_their_heartbeats() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(30);
        let (w, a, b) = leased_before_a_restart("w", 1, t0);
        let mut after = sched(lease);
        let mut j = job(&after, "j", 0, 16, 4);
        j.started_ms = Some(1);
        j.hold_back(2);
        after.add_job(j);
        let x = after.register("x".into(), 1);
        let unit = |l: Option<Lease>| l.expect("a unit").unit;
        assert_eq!(unit(after.lease(&x, t0)), 2, "not a unit held back");
        assert!(!after.heartbeat(&a, Some(&w), t0).expect("ours").cancel);
        assert_eq!(unit(after.lease(&x, t0)), 3);
        // Only a held-back unit is left: no waiting for it.
        assert_eq!(unit(after.lease(&x, t0)), 1);
        let hb = after.heartbeat(&b, Some(&w), t0).expect("ours");
        assert!(hb.cancel, "{hb:?}");
        assert!(after.lease(&x, t0).is_none());
        // A job that never started had no units out: nothing held back.
        let mut fresh = job(&after, "k", 0, 16, 4);
        fresh.hold_back(2);
        assert!(fresh.run.as_ref().is_some_and(|r| r.held_back.is_empty()));
    }

    /// A job `j` of priority 1 restored with its 4 units held back, a job
    /// `k` of priority 0 with 2 open units, and a worker's id.
    fn restored_with_held_units(s: &mut Scheduler) -> String {
        let mut j = job(s, "j", 1, 16, 4);
        j.started_ms = Some(1);
        j.hold_back(4);
        s.add_job(j);
        s.add_job(job(s, "k", 0, 8, 4));
        s.register("x".into(), 1)
    }

    /// Held-back units go after every job's open units, a lower-priority
    /// job's included: a job whose units are all held back gives them
    /// only when no job has an open unit left.
    #[test]
    fn held_back_units_wait_behind_other_jobs_open_units() {
        let t0 = Instant::now();
        let mut s = sched(Duration::from_secs(30));
        let x = restored_with_held_units(&mut s);
        let got: Vec<(String, u32)> = s
            .lease_many(&x, 6, t0)
            .into_iter()
            .map(|l| (l.job_id, l.unit))
            .collect();
        let want: Vec<(String, u32)> = [("k", 0), ("k", 1), ("j", 0), ("j", 1), ("j", 2), ("j", 3)]
            .iter()
            .map(|&(j, u)| (j.to_string(), u))
            .collect();
        assert_eq!(got, want);
    }

    /// A lease after a restart, units still held back are open again:
    /// the workers that held them would have resumed them by then.
    #[test]
    fn held_back_units_are_open_again_a_lease_later() {
        let lease = Duration::from_secs(30);
        let mut s = sched(lease);
        let x = restored_with_held_units(&mut s);
        let half = Instant::now() + lease / 2;
        assert!(s.reap(half).is_empty());
        assert_eq!(s.lease(&x, half).map(|l| l.job_id), Some("k".into()));
        let later = Instant::now() + lease;
        assert!(s.reap(later).is_empty());
        let got: Vec<String> = s
            .lease_many(&x, 2, later)
            .into_iter()
            .map(|l| l.job_id)
            .collect();
        assert_eq!(got, ["j", "j"], "the higher priority first again");
    }

    /// A worker whose first call after a restart is a result (on a lease
    /// from before it) is credited under the name it registered with, and
    /// a name missing from a job's earlier credits is filled in.
    #[test]
    fn a_result_first_after_a_restart_credits_the_registered_name() {
        let t0 = Instant::now();
        let (w, a, b) = leased_before_a_restart("w-a", 2, t0);
        let mut after = sched(Duration::from_secs(30));
        let mut j = job(&after, "j", 0, 16, 4);
        // Credited by an older build without the name.
        j.rendered_by.insert(w.clone(), (String::new(), 1));
        after.add_job(j);
        after.remember_worker(w.clone(), "w-a".into(), 2);
        for l in [&a, &b] {
            let (job_id, unit, tile) = tile_for(&after, l);
            assert!(matches!(
                after.merge_from(l, &job_id, unit, &tile, Some(&w)),
                MergeOutcome::Merged(None)
            ));
        }
        assert_eq!(after.jobs["j"].rendered_by[&w], ("w-a".to_string(), 3));
        let views = after.worker_views(t0, Duration::from_secs(30));
        let v = views.iter().find(|v| v.id == w).expect("w is listed");
        assert_eq!((v.name.as_str(), v.slots, v.units_done), ("w-a", 2, 2));
    }

    /// A heartbeat that resumes a lease from before a restart and names its
    /// sender lists that worker as rendering the unit and credits it with
    /// the unit, but its time, which began before the restart, goes into
    /// no rate and no unit-time histogram. A sender id the farm never
    /// issued is ignored: it would list, credit and blame a phantom.
    #[test]
    fn a_resumed_lease_is_its_senders_without_its_time() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(30);
        let (w, a, b) = leased_before_a_restart("w", 1, t0);
        let mut after = sched(lease);
        after.add_job(job(&after, "j", 0, 16, 4));
        let t = t0 + Duration::from_secs(5);
        // An id this farm never issued is nobody: the lease resumes unnamed.
        assert!(
            !after
                .heartbeat(&b, Some("made-up"), t)
                .expect("ours")
                .cancel
        );
        assert!(!after.knows_worker("made-up"));
        assert!(!after.workers.contains_key("made-up"));
        assert!(!after.heartbeat(&a, Some(&w), t).expect("ours").cancel);
        let views = after.worker_views(t, lease);
        let v = views.iter().find(|v| v.id == w).expect("w is listed");
        assert_eq!(v.state, WorkerState::Rendering);
        assert_eq!(v.current.iter().map(|u| u.unit).collect::<Vec<_>>(), [0]);
        // Another worker's heartbeat on the live lease changes nothing.
        let x = after.register("x".into(), 1);
        assert!(!after.heartbeat(&a, Some(&x), t).expect("ours").cancel);
        let (job_id, unit, tile) = tile_for(&after, &a);
        assert!(matches!(
            after.merge(&a, &job_id, unit, &tile),
            MergeOutcome::Merged(None)
        ));
        // A result for the unnamed lease sent by a made-up id: nobody's.
        let (job_id, unit, tile) = tile_for(&after, &b);
        assert!(matches!(
            after.merge_from(&b, &job_id, unit, &tile, Some("made-up")),
            MergeOutcome::Merged(None)
        ));
        let j = &after.jobs["j"];
        assert_eq!(j.rendered_by.keys().collect::<Vec<_>>(), [&w]);
        assert_eq!(after.workers[&w].units_done, 1);
        assert_eq!(after.workers[&w].rate, None, "no time, no rate");
        assert_eq!(after.metrics.unit_seconds.count(), 0);
        let rate = j.run.as_ref().and_then(|r| r.rate.as_ref());
        assert!(
            rate.is_none_or(|r| r.rate(t, j.samples_done).is_none()),
            "the unit's samples are not this run's speed"
        );
    }

    #[test]
    fn a_late_result_ends_the_lease_of_whoever_else_holds_its_unit() {
        let t0 = Instant::now();
        let lease = Duration::from_secs(1);
        let mut s = sched(lease);
        let j = job(&s, "j", 0, 8, 4);
        s.add_job(j);
        let late = s.lease("w1", t0).expect("unit 0").lease_id;
        s.reap(t0 + lease);
        let holder = s.lease("w2", t0 + lease).expect("unit 0 again");
        assert_eq!(holder.unit, 0);
        let (job_id, unit, tile) = tile_for(&s, &late);
        assert!(matches!(
            s.merge(&late, &job_id, unit, &tile),
            MergeOutcome::Merged(None)
        ));
        assert_eq!(s.live_leases(), 0, "w2's lease is moot");
        let hb = s
            .heartbeat(&holder.lease_id, None, t0 + lease)
            .expect("ours");
        assert!(hb.cancel);
        // w2 is not blamed when its (ended) lease's deadline passes.
        s.reap(t0 + lease * 3);
        assert_eq!(s.metrics.units_expired.load(Ordering::Relaxed), 1);
        let run = s.jobs["j"].run.as_ref().expect("running");
        assert_eq!(failed(run, "w2"), None);
    }
}
