//! A job as the scheduler keeps it: its layout of units, their states,
//! its film and progress, and what the API and the store are told of it.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::ops::Range;
use std::sync::Arc;
use std::time::Instant;

use super::now_ms;
use crate::farm::coordinator::fold::Partial;
use crate::farm::coordinator::rate::RateWindow;
use crate::farm::protocol::{
    JOB_WORKERS_SHOWN, Job, JobState, JobWorker, NonFiniteSample, OtherWorkers, Progress, Timings,
};
use serde::{Deserialize, Serialize};

use crate::render::film::{NonFinite, NonFiniteSamples};
use crate::render::{Film, Rect, RenderSettings, TileBuffer};

/// How a job's frame is cut into units.
#[derive(Debug, Clone)]
pub struct Layout {
    pub tiles: Vec<Rect>,
    pub passes: Vec<Range<u32>>,
}

impl Layout {
    pub fn new(s: &RenderSettings) -> Layout {
        Layout::of(s.width, s.height, s.tile, s.spp, s.samples_per_pass)
    }

    /// The layout of a `width x height` frame in tiles of `tile` pixels,
    /// `spp` samples a pixel in passes of `samples_per_pass`.
    fn of(width: u32, height: u32, tile: u32, spp: u32, samples_per_pass: u32) -> Layout {
        let tiles = Rect::tiles(width, height, tile);
        let step = samples_per_pass.max(1);
        let mut passes = Vec::new();
        let mut start = 0;
        while start < spp {
            let end = start.saturating_add(step).min(spp);
            passes.push(start..end);
            start = end;
        }
        Layout { tiles, passes }
    }

    /// A digest (16 hex digits) of how unit numbers map to a rectangle and
    /// a sample range, over frames that take every branch (edge tiles, a
    /// short last pass, one unit, a pass past the samples). The store
    /// keeps unit rows by number; a data folder written under another
    /// mapping must not have them read as this one's, so the store drops
    /// the completed units of unfinished jobs when it differs, as it does
    /// for another renderer. The renderer id does not cover this file.
    pub fn fingerprint() -> String {
        let mut h = blake3::Hasher::new();
        for (w, ht, tile, spp, step) in [
            (1, 1, 1, 1, 1),
            (100, 60, 16, 10, 3),
            (7, 300, 64, 1000, 64),
            (64, 64, 64, 5, 8),
            (33, 17, 8, 4, 0),
        ] {
            let layout = Layout::of(w, ht, tile, spp, step);
            h.update(&(layout.len() as u64).to_le_bytes());
            h.update(&Layout::count_of(w, ht, tile, spp, step).to_le_bytes());
            for (rect, pass) in (0..layout.len() as u32).filter_map(|u| layout.unit(u)) {
                for v in [rect.x0, rect.y0, rect.x1, rect.y1, pass.start, pass.end] {
                    h.update(&v.to_le_bytes());
                }
            }
        }
        h.finalize().to_hex()[..16].to_string()
    }
    /// Units in a job, computed without building the layout.
    pub fn count(s: &RenderSettings) -> u64 {
        Layout::count_of(s.width, s.height, s.tile, s.spp, s.samples_per_pass)
    }

    /// [`Layout::count`] of a frame given as [`Layout::of`]'s is.
    fn count_of(width: u32, height: u32, tile: u32, spp: u32, samples_per_pass: u32) -> u64 {
        let t = u64::from(tile.max(1));
        let tiles = u64::from(width).div_ceil(t) * u64::from(height).div_ceil(t);
        tiles * u64::from(spp).div_ceil(u64::from(samples_per_pass.max(1)))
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
pub(super) struct UnitState {
    pub(super) done: bool,
    pub(super) lease: Option<String>,
    pub(super) failures: u32,
}

/// What an unfinished job carries: its units and its accumulation buffer.
#[derive(Debug)]
pub struct RunData {
    pub(super) layout: Layout,
    pub(super) units: Vec<UnitState>,
    /// Units waiting for a lease, except the held-back ones.
    pub(super) open: BTreeSet<u32>,
    /// Units waiting for a lease that may still be rendering on a worker
    /// from before a coordinator restart ([`JobEntry::hold_back`]): leased
    /// only when `open` is empty, so that their workers' heartbeats can take
    /// them back first instead of another worker rendering them again. Kept
    /// apart from `open` so a lease finds its unit in O(log n), however
    /// many are held.
    pub(super) held_back: BTreeSet<u32>,
    /// Made at the first merged unit: a queued job costs no frame of
    /// memory (64 bytes a pixel), however many are queued.
    pub film: Option<Film>,
    /// When each worker's counted failures on this job happened, oldest
    /// first; only those within [`super::SchedConfig::worker_failure_window`]
    /// of now count.
    pub(super) worker_failures: HashMap<String, Vec<Instant>>,
    /// By unit, the worker of each counted failure of it (forgiven ones
    /// taken out): none of them is given the unit again while another
    /// worker may take it (`Scheduler::grant`). Only failed units have an
    /// entry: a field of every unit cost a million-unit job 24 MB.
    pub(super) failed_by: HashMap<u32, Vec<String>>,
    /// When each worker's last lease expiry on this job was counted
    /// against it: a worker that drops off the network loses all its
    /// leases (twice its slots) within one lease time, one outage.
    pub(super) worker_expired: HashMap<String, Instant>,
    pub scene_json: Arc<Vec<u8>>,
    /// The recent rate, from the first lease since the job was loaded;
    /// also when a unit last merged: a job whose merges have stopped has no
    /// ETA ([`JobEntry::progress`]).
    pub(super) rate: Option<RateWindow>,
    /// Pixel samples of the largest unit (a full tile times a full pass).
    pub(super) unit_samples_max: u64,
    /// Bytes of the job's unit rows in the store that are not folded into
    /// its partial film ([`crate::farm::coordinator::fold`]).
    pub(super) unfolded: u64,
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
    /// Bytes of its scene's canonical JSON (what an unfinished job holds,
    /// shared with the other jobs of that scene).
    pub scene_bytes: u64,
    pub units_done: u64,
    pub samples_total: u64,
    pub samples_done: u64,
    /// All counted, the first few kept to report.
    pub non_finite: NonFiniteSamples,
    /// Samples with a channel saturated at the film's fixed-point range.
    pub clipped: u64,
    pub run: Option<RunData>,
    /// Worker id -> (name, units merged) of the workers that rendered it.
    pub rendered_by: BTreeMap<String, (String, u64)>,
    /// The final film between the job's end and its durable write; image
    /// requests read it here until the store has it.
    pub final_film: Option<Arc<Film>>,
    /// Its end is in the store: only then may it be forgotten
    /// ([`crate::farm::coordinator::CoordinatorConfig::keep_finished`]),
    /// or the end's write would come after and find no job.
    pub end_stored: bool,
    /// Bytes of its film in the store, parts included, once its end is
    /// stored: what forgetting it deletes.
    pub stored_film_bytes: u64,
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
    /// The order jobs are served and started in: highest priority first,
    /// then oldest (smallest key first).
    pub fn rank(&self) -> (std::cmp::Reverse<i32>, u64) {
        (std::cmp::Reverse(self.priority), self.seq)
    }

    /// A job with every unit open.
    pub fn new(n: NewJob) -> JobEntry {
        let layout = Layout::new(&n.settings);
        let units = vec![UnitState::default(); layout.len()];
        let open = (0..layout.len() as u32).collect();
        // Unit 0 is the largest: tiles and passes are cut from the top-left
        // and from sample 0, so only the last ones are clipped.
        let unit_samples_max = layout
            .unit(0)
            .map_or(0, |(r, p)| r.area() as u64 * u64::from(p.end - p.start));
        let run = RunData {
            layout,
            units,
            open,
            held_back: BTreeSet::new(),
            film: None,
            worker_failures: HashMap::new(),
            failed_by: HashMap::new(),
            worker_expired: HashMap::new(),
            scene_json: n.scene_json.clone(),
            rate: None,
            unit_samples_max,
            unfolded: 0,
        };
        JobEntry {
            run: Some(run),
            ..JobEntry::without_units(n)
        }
    }

    /// A job without the unit state a running one keeps (`run` is `None`),
    /// for one that ended before a restart: building the units' vector and
    /// open set (a million entries each for a large job) for every ended
    /// job of the history, to throw them away, made restarts slow.
    pub fn without_units(n: NewJob) -> JobEntry {
        let s = &n.settings;
        JobEntry {
            samples_total: u64::from(s.width) * u64::from(s.height) * u64::from(s.spp),
            units_total: Layout::count(s),
            scene_bytes: n.scene_json.len() as u64,
            run: None,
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
            non_finite: NonFiniteSamples::default(),
            clipped: 0,
            rendered_by: BTreeMap::new(),
            final_film: None,
            end_stored: false,
            stored_film_bytes: 0,
        }
    }

    /// Marks a unit completed and counts its samples; `false` if it was
    /// done already (or is not a unit of the job).
    fn mark_done(&mut self, unit: u32) -> bool {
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
        run.held_back.remove(&unit);
        self.units_done += 1;
        self.samples_done += run
            .layout
            .unit(unit)
            .map(|(r, s)| r.area() as u64 * u64::from(s.end - s.start))
            .unwrap_or(0);
        true
    }

    /// Merges a completed unit; `false` if it was done already. `timed`:
    /// this run timed all of the unit's rendering (a lease it granted), so
    /// its samples count towards the rate; otherwise they are left out.
    pub(super) fn merge(&mut self, unit: u32, tile: &TileBuffer, timed: bool) -> bool {
        let before = self.samples_done;
        if !self.mark_done(unit) {
            return false;
        }
        let Some(run) = self.run.as_mut() else {
            return false;
        };
        run.film
            .get_or_insert_with(|| Film::new(self.settings.width, self.settings.height))
            .merge(tile);
        if let Some(rate) = run.rate.as_mut() {
            // Left out before the checkpoint is recorded: after, they were
            // added to the new checkpoint, which had them already.
            if !timed {
                rate.exclude(self.samples_done - before);
            }
            rate.record(Instant::now(), self.samples_done);
        }
        self.non_finite.extend(&tile.non_finite);
        self.clipped = self.clipped.saturating_add(tile.clipped);
        true
    }

    /// Pixels of the job's frame: its film's size, at 64 bytes a pixel.
    pub fn pixels(&self) -> u64 {
        u64::from(self.settings.width) * u64::from(self.settings.height)
    }

    /// Whether the job holds a film, or will as soon as a leased unit's
    /// result lands: it is running (a unit was leased), or it has one
    /// (restored from stored units).
    pub fn holds_film(&self) -> bool {
        self.run
            .as_ref()
            .is_some_and(|r| self.state == JobState::Running || r.film.is_some())
    }

    /// Notes that a unit of the job is being worked on at `now`: a queued
    /// job becomes running. Returns the start time when it did.
    pub(super) fn start(&mut self, now: Instant) -> Option<u64> {
        let run = self.run.as_mut()?;
        if run.rate.is_none() {
            run.rate = Some(RateWindow::new(now, self.samples_done));
        }
        if self.state != JobState::Queued {
            return None;
        }
        self.state = JobState::Running;
        Some(*self.started_ms.get_or_insert(now_ms()))
    }

    /// After a restart, holds back the `n` lowest open units of a job that
    /// had started: units are leased lowest first, so those are the ones
    /// the workers of before the restart may still be rendering (a worker
    /// holds up to twice its slots). Their heartbeats resume them within a
    /// third of a lease; meanwhile other workers get other units, and get
    /// these only when nothing else is open, so a farm whose workers died
    /// with the coordinator waits for nothing.
    pub fn hold_back(&mut self, n: usize) {
        if self.started_ms.is_none() {
            return;
        }
        if let Some(run) = self.run.as_mut() {
            let keep = run
                .open
                .split_off(&run.open.iter().nth(n).copied().unwrap_or(u32::MAX));
            let held = std::mem::replace(&mut run.open, keep);
            run.held_back.extend(held);
        }
    }

    /// Counts one more unit for `worker_id`, named `name` if known (also
    /// when it was not known at its earlier units).
    pub fn credit(&mut self, worker_id: &str, name: Option<&String>) {
        match self.rendered_by.get_mut(worker_id) {
            Some(e) => {
                e.1 += 1;
                if let Some(n) = name.filter(|_| e.0.is_empty()) {
                    e.0.clone_from(n);
                }
            }
            None => {
                self.rendered_by.insert(
                    worker_id.to_string(),
                    (name.cloned().unwrap_or_default(), 1),
                );
            }
        }
    }

    /// Restores a unit completed before a restart; `Ok(false)` if it was
    /// restored already (a late copy stored after the first was folded).
    pub fn restore_unit(&mut self, unit: u32, data: &[u8]) -> Result<bool, String> {
        let (rect, _) = self
            .run
            .as_ref()
            .and_then(|r| r.layout.unit(unit))
            .ok_or_else(|| format!("unit {unit} out of range"))?;
        if self
            .run
            .as_ref()
            .and_then(|r| r.units.get(unit as usize))
            .is_some_and(|u| u.done)
        {
            return Ok(false);
        }
        let tile = TileBuffer::decode(data, rect).map_err(|e| e.to_string())?;
        Ok(self.merge(unit, &tile, false))
    }

    /// Restores the units folded before a restart, before any other: their
    /// sums become the job's film. `names` are the registered workers'.
    pub fn restore_partial(&mut self, p: Partial, names: &HashMap<String, String>) {
        let units: Vec<u32> = p.units().collect();
        for unit in units {
            self.mark_done(unit);
        }
        if let Some(run) = self.run.as_mut() {
            run.film = Some(p.film);
        }
        self.non_finite.extend(&p.non_finite);
        self.clipped = self.clipped.saturating_add(p.clipped);
        for (worker, n) in p.workers {
            let name = names.get(&worker).cloned().unwrap_or_default();
            let e = self.rendered_by.entry(worker).or_insert((name, 0));
            e.1 = e.1.saturating_add(n);
        }
    }

    /// Counts `bytes` more of the job's unit rows in the store; returns its
    /// unfolded bytes.
    pub fn note_stored(&mut self, bytes: u64) -> u64 {
        self.run.as_mut().map_or(0, |r| {
            r.unfolded = r.unfolded.saturating_add(bytes);
            r.unfolded
        })
    }

    /// `bytes` of the job's rows were folded.
    pub fn note_folded(&mut self, bytes: u64) {
        if let Some(r) = self.run.as_mut() {
            r.unfolded = r.unfolded.saturating_sub(bytes);
        }
    }

    pub fn progress(&self) -> Progress {
        let fraction = if self.samples_total == 0 {
            0.0
        } else {
            self.samples_done as f64 / self.samples_total as f64
        };
        let eta_seconds = self.run.as_ref().and_then(|r| {
            if self.state.is_terminal() {
                return None;
            }
            let window = r.rate.as_ref()?;
            let now = Instant::now();
            let rate = window.rate(now, self.samples_done)?;
            // Stalled: no unit merged for twice the time one takes at this
            // rate with as many in flight as are leased now, plus a second.
            // The rate is then a promise nobody keeps (a lost worker's lease
            // running out, every worker gone): no estimate, rather than
            // "done in 0.1 s" for half a minute.
            let leased = self
                .units_total
                .saturating_sub(self.units_done)
                .saturating_sub(r.waiting() as u64)
                .max(1);
            let unit_secs = leased as f64 * r.unit_samples_max as f64 / rate;
            if window.last_merge().is_some_and(|t| {
                now.saturating_duration_since(t).as_secs_f64() > 2.0 * unit_secs + 1.0
            }) {
                return None;
            }
            let remaining = self.samples_total.saturating_sub(self.samples_done) as f64;
            Some(remaining / rate)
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
        let (workers, other_workers) = self.workers_shown();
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
            non_finite_count: self.non_finite.count,
            non_finite: self
                .non_finite
                .first
                .iter()
                .map(|n| NonFiniteSample {
                    x: n.x,
                    y: n.y,
                    sample: n.sample,
                })
                .collect(),
            clipped_count: self.clipped,
            workers,
            other_workers,
        }
    }

    /// The workers a job answer names ([`JOB_WORKERS_SHOWN`] at most: those
    /// with the most units, the lowest id first among equals), by id, and
    /// what the others rendered.
    fn workers_shown(&self) -> (Vec<JobWorker>, Option<OtherWorkers>) {
        if self.rendered_by.len() <= JOB_WORKERS_SHOWN {
            return (self.workers(), None);
        }
        let mut all: Vec<(&String, &(String, u64))> = self.rendered_by.iter().collect();
        all.sort_by(|a, b| b.1.1.cmp(&a.1.1).then_with(|| a.0.cmp(b.0)));
        let rest = all.split_off(JOB_WORKERS_SHOWN);
        all.sort_by(|a, b| a.0.cmp(b.0));
        let shown = all
            .into_iter()
            .map(|(id, (name, units))| JobWorker {
                worker_id: id.clone(),
                name: name.clone(),
                units: *units,
            })
            .collect();
        let others = OtherWorkers {
            workers: rest.len() as u64,
            units: rest.iter().map(|(_, (_, u))| *u).sum(),
        };
        (shown, Some(others))
    }

    /// Who rendered the job's units, as the API and the end summary list
    /// them.
    fn workers(&self) -> Vec<JobWorker> {
        self.rendered_by
            .iter()
            .map(|(id, (name, units))| JobWorker {
                worker_id: id.clone(),
                name: name.clone(),
                units: *units,
            })
            .collect()
    }

    /// What the job's row keeps of it once it has ended.
    pub fn end_summary(&self) -> EndSummary {
        EndSummary {
            count: self.non_finite.count,
            first: self.non_finite.first.clone(),
            clipped: self.clipped,
            units_done: self.units_done,
            samples_done: self.samples_done,
            workers: self.workers(),
        }
    }

    /// Takes back what [`JobEntry::end_summary`] kept, for an ended job
    /// restored from the store.
    pub fn restore_end_summary(&mut self, s: EndSummary) {
        self.non_finite = NonFiniteSamples {
            first: s.first,
            count: s.count,
        };
        self.clipped = s.clipped;
        self.units_done = s.units_done;
        self.samples_done = s.samples_done;
        for w in s.workers {
            self.rendered_by.insert(w.worker_id, (w.name, w.units));
        }
    }
}

/// An ended job's summary as its store row keeps it (JSON, in the column
/// `non_finite`, named for what it first held). The counts a running job
/// rebuilds from its units, an ended one has only here.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EndSummary {
    /// Non-finite samples, all counted.
    pub count: u64,
    /// The first of them, with the fields of the API's `NonFiniteSample`.
    pub first: Vec<NonFinite>,
    // The rest are absent from rows stored by older versions (only the two
    // above at first): such rows load with zeros, as before.
    /// Samples added with a channel saturated.
    #[serde(default)]
    pub clipped: u64,
    #[serde(default)]
    pub units_done: u64,
    #[serde(default)]
    pub samples_done: u64,
    /// Who rendered the job's units, as `Job::workers`.
    #[serde(default)]
    pub workers: Vec<JobWorker>,
}

impl RunData {
    /// Units waiting for a lease, held back or not.
    pub(super) fn waiting(&self) -> usize {
        self.open.len() + self.held_back.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The unit layout, pinned. If this fails, the mapping of unit numbers
    /// changed: a data folder's stored units of unfinished jobs will be
    /// dropped at the upgrade (the store sees another layout), which is
    /// right. Update the value here; never `store::UNRECORDED_LAYOUT`,
    /// which names what older folders hold.
    #[test]
    fn the_unit_layout_is_pinned() {
        assert_eq!(Layout::fingerprint(), "e889da758d6721b4");
        assert_eq!(
            crate::farm::store::UNRECORDED_LAYOUT,
            "e889da758d6721b4",
            "the layout before layouts were recorded is this one"
        );
    }

    /// A job's layout is its settings' frame, tile, samples and pass size
    /// (what the fingerprint hashes), and its count is its length.
    #[test]
    fn a_jobs_layout_is_the_one_its_settings_name() {
        let s = crate::render::SettingsOverrides {
            width: Some(100),
            height: Some(60),
            tile: Some(16),
            spp: Some(10),
            samples_per_pass: Some(3),
            ..Default::default()
        }
        .resolve(
            &crate::scene::model::SceneDefaults::default(),
            &crate::render::Limits::default(),
        )
        .expect("settings");
        let l = Layout::new(&s);
        let of = Layout::of(100, 60, 16, 10, 3);
        assert_eq!((l.tiles.clone(), l.passes.clone()), (of.tiles, of.passes));
        assert_eq!(Layout::count(&s), l.len() as u64);
        assert_eq!(l.len(), 7 * 4 * 4);
    }

    /// Units run tile-major within a pass, passes in order; the last pass
    /// is short.
    #[test]
    fn units_are_tiles_within_passes() {
        let l = Layout::of(3, 2, 2, 5, 2);
        assert_eq!(l.len(), 2 * 3);
        assert_eq!(l.unit(0), Some((Rect::new(0, 0, 2, 2), 0..2)));
        assert_eq!(l.unit(1), Some((Rect::new(2, 0, 3, 2), 0..2)));
        assert_eq!(l.unit(2), Some((Rect::new(0, 0, 2, 2), 2..4)));
        assert_eq!(l.unit(5), Some((Rect::new(2, 0, 3, 2), 4..5)));
        assert_eq!(l.unit(6), None);
    }
}
