//! Folding a running job's stored results into its partial film, so that
//! what a job keeps on disk grows with its image, not with its samples.
//!
//! The store keeps every accepted unit's result until its job ends, and a
//! restart merges them again. Unfolded, that is a result per tile and pass:
//! 2.3 GB for a 1024x1024 job at 64 passes (its film is 64 MB), about 10 GB
//! for 3840x2160 at 4096 spp. Once a job's unfolded rows pass
//! [`fold_threshold`], they are folded into its *partial*: the sums of
//! every unit folded so far, which units those are, and what the job's view
//! needs of them (its non-finite samples, who rendered them). The write
//! that stores the new partial deletes the rows it covers, in one
//! transaction. A restart starts from the partial and merges the rows left.
//!
//! A fold reads only the store, never the live film (copying that would
//! hold the scheduler lock): the partial, then the rows beside it a few at
//! a time, and the write deletes exactly the rows read, so whatever
//! commits meanwhile waits for the next fold.
//! Sums are fixed-point integers (DESIGN.md section 3), so folding in any
//! grouping or order changes no byte of the image.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;

use super::AppState;
use super::scheduler::Layout;
use crate::farm::store::{Op, Reader, Store, StoreError, StoredPartial};
use crate::render::film::NonFiniteSamples;
use crate::render::output::{film_from_bytes, film_into_bytes};
use crate::render::{Film, RenderSettings, TileBuffer};

/// Unfolded bytes at which a job's rows fold: `--fold-bytes`, and at least
/// the job's film in memory (64 bytes a pixel), so that writing the
/// partial (20-30 bytes a pixel) costs less than the rows it replaces; but
/// at most a quarter of the `room` left on the store's volume, down to 32
/// bytes a pixel (about the partial's own size, below which a fold saves
/// nothing). Without the room, a large frame's rows on a small volume
/// (8192^2 on the Kubernetes manifest's 5 GiB: 4.3 GB of rows) filled it
/// before their first fold, whose partial then did not fit either, and
/// every result after was refused.
pub fn fold_threshold(fold_bytes: u64, pixels: u64, room: u64) -> u64 {
    let usual = fold_bytes.max(pixels.saturating_mul(64));
    usual.min((room / 4).max(pixels.saturating_mul(32)))
}

/// The units of a job folded so far, decoded.
#[derive(Debug, Clone, PartialEq)]
pub struct Partial {
    pub film: Film,
    /// A bit per unit of the job's layout: folded or not.
    done: Vec<u8>,
    pub non_finite: NonFiniteSamples,
    /// Samples of the folded units that were clipped.
    pub clipped: u64,
    /// Worker id -> units of the partial it rendered (rows that name no
    /// worker are not counted).
    pub workers: BTreeMap<String, u64>,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Summary {
    non_finite_count: u64,
    non_finite: Vec<crate::render::film::NonFinite>,
    /// Absent from partials stored before clipped samples were counted.
    #[serde(default)]
    clipped: u64,
    workers: BTreeMap<String, u64>,
}

impl Partial {
    /// Nothing folded yet, for a job of `units` units.
    pub fn new(s: &RenderSettings, units: usize) -> Partial {
        Partial {
            film: Film::new(s.width, s.height),
            done: vec![0; units.div_ceil(8)],
            non_finite: NonFiniteSamples::default(),
            clipped: 0,
            workers: BTreeMap::new(),
        }
    }

    pub fn is_done(&self, unit: u32) -> bool {
        self.done
            .get(unit as usize / 8)
            .is_some_and(|b| b & (1 << (unit % 8)) != 0)
    }

    /// The folded units, lowest first.
    pub fn units(&self) -> impl Iterator<Item = u32> + '_ {
        (0..self.done.len() as u32 * 8).filter(|u| self.is_done(*u))
    }

    /// Folds one stored row in. `Ok(false)`: the unit was folded already (a
    /// late duplicate stored after its first copy was folded).
    pub fn add(
        &mut self,
        layout: &Layout,
        unit: u32,
        data: &[u8],
        worker: Option<&str>,
    ) -> Result<bool, String> {
        let (rect, _) = layout
            .unit(unit)
            .ok_or_else(|| format!("unit {unit} out of range"))?;
        if self.is_done(unit) {
            return Ok(false);
        }
        let tile = TileBuffer::decode(data, rect).map_err(|e| e.to_string())?;
        self.film.merge(&tile);
        self.non_finite.extend(&tile.non_finite);
        self.clipped = self.clipped.saturating_add(tile.clipped);
        if let Some(byte) = self.done.get_mut(unit as usize / 8) {
            *byte |= 1 << (unit % 8);
        }
        if let Some(w) = worker {
            *self.workers.entry(w.to_string()).or_default() += 1;
        }
        Ok(true)
    }

    /// The stored form; the film's pixels move into the encoder rather than
    /// being copied (a fold holds one film and its encoding, not two films).
    pub fn encode(self) -> StoredPartial {
        let summary = Summary {
            non_finite_count: self.non_finite.count,
            non_finite: self.non_finite.first,
            clipped: self.clipped,
            workers: self.workers,
        };
        StoredPartial {
            film: film_into_bytes(self.film),
            done: self.done,
            // A struct of numbers, strings and maps: serializing cannot fail.
            summary: serde_json::to_string(&summary).unwrap_or_default(),
        }
    }

    /// Reads a stored partial of a job with these settings and `units`
    /// units; an error if it does not fit them.
    pub fn decode(p: &StoredPartial, s: &RenderSettings, units: usize) -> Result<Partial, String> {
        if p.done.len() != units.div_ceil(8) {
            return Err(format!(
                "partial film marks {} bytes of units; the job has {units} units",
                p.done.len()
            ));
        }
        let film = film_from_bytes(&p.film, s.width, s.height)?;
        let summary: Summary = serde_json::from_str(&p.summary).map_err(|e| e.to_string())?;
        let out = Partial {
            film,
            done: p.done.clone(),
            non_finite: NonFiniteSamples {
                first: summary.non_finite,
                count: summary.non_finite_count,
            },
            clipped: summary.clipped,
            workers: summary.workers,
        };
        if out.units().any(|u| u as usize >= units) {
            return Err("partial film marks a unit past the job's last".into());
        }
        let credited = out
            .workers
            .values()
            .try_fold(0u64, |a, n| a.checked_add(*n));
        if credited.is_none_or(|c| c > out.units().count() as u64) {
            return Err("partial film credits more units than it holds".into());
        }
        if out.non_finite.count < out.non_finite.first.len() as u64 {
            return Err("partial film lists more non-finite samples than it counts".into());
        }
        Ok(out)
    }
}

/// A fold ready to commit.
#[derive(Debug)]
pub struct Folded {
    pub op: Op,
    /// Bytes of the rows it folds.
    pub bytes: u64,
    /// The rows it folds.
    pub rows: u64,
}

/// Folds job `job_id`'s stored rows into its stored partial (blocking: it
/// decodes every row). `None` if there are no rows.
pub fn fold(store: &Store, job_id: &str, s: &RenderSettings) -> Result<Option<Folded>, StoreError> {
    store.read_apart(|r| fold_in(r, job_id, s))
}

/// Rows read per statement: each statement is a read transaction, and a
/// long one keeps the WAL from being reset while results pour in.
const ROWS_PER_READ: u32 = 64;

fn fold_in(r: &Reader<'_>, job_id: &str, s: &RenderSettings) -> Result<Option<Folded>, StoreError> {
    let layout = Layout::new(s);
    // Folds of a job run one at a time, so its partial does not change
    // while the rows are read. One that does not read is started afresh,
    // as a restart would: its units are not counted as stored.
    let mut partial = match r.partial(job_id)? {
        Some(p) => Partial::decode(&p, s, layout.len()).unwrap_or_else(|e| {
            tracing::error!(job = %job_id, error = %e, "stored partial film unreadable; folding afresh (its units would be rendered again after a restart)");
            Partial::new(s, layout.len())
        }),
        None => Partial::new(s, layout.len()),
    };
    let mut consumed = Vec::new();
    let mut bytes = 0u64;
    let mut after = -1;
    loop {
        let (n, last) = r.units_after(job_id, after, ROWS_PER_READ, |unit, data, worker| {
            bytes += data.len() as u64;
            consumed.push(unit);
            // An unreadable row would be rendered again after a restart;
            // folded away it still is (the partial does not mark it).
            if let Err(e) = partial.add(&layout, unit, data, worker) {
                tracing::error!(job = %job_id, unit, error = %e, "stored unit unreadable; dropped from the fold");
            }
        })?;
        if n < ROWS_PER_READ {
            break;
        }
        after = last;
    }
    if consumed.is_empty() {
        return Ok(None);
    }
    Ok(Some(Folded {
        rows: consumed.len() as u64,
        bytes,
        op: Op::Fold {
            job_id: job_id.to_string(),
            partial: partial.encode(),
            consumed,
        },
    }))
}

/// Starts a fold of job `job_id` if its `unfolded` bytes passed the
/// threshold and no fold is running.
pub fn fold_if_due(s: &AppState, job_id: &str, unfolded: u64, pixels: u64) {
    // The volume is asked only past the least threshold its room can make:
    // not once per merged result.
    if unfolded < fold_threshold(s.cfg.fold_bytes, pixels, 0)
        || unfolded < fold_threshold(s.cfg.fold_bytes, pixels, s.store.room())
    {
        return;
    }
    start_fold(s, job_id);
}

/// Starts a fold of job `job_id` unless one is running (one at a time:
/// each holds a film).
fn start_fold(s: &AppState, job_id: &str) {
    if s.folding.swap(true, Ordering::AcqRel) {
        return;
    }
    let (s, job_id) = (s.clone(), job_id.to_string());
    tokio::spawn(async move {
        let folded = fold_now(&s, &job_id).await;
        if let Err(e) = &folded {
            tracing::warn!(job = %job_id, error = %e, "folding stored units failed; they stay as they are");
        }
        // Folded, or nothing to fold, or failed: the job's next fold comes
        // after another threshold of results (a failure is not retried at
        // every result, each reading the rows again).
        if let Some(j) = s.sched().jobs.get_mut(&job_id) {
            j.note_folded(folded.unwrap_or(u64::MAX));
        }
        s.folding.store(false, Ordering::Release);
        // A job that came due meanwhile was turned away.
        fold_the_most_due(&s);
    });
}

/// Starts a fold of the running job furthest past its threshold (the most
/// times over it), if one is due: after a fold ends (a job that came due
/// while it ran was turned away, and waited for its next stored result),
/// and when the store refuses results for a full disk (none is stored
/// then, and a fold is the room the farm can make itself: it deletes the
/// rows it folds before writing the partial, in their pages).
pub fn fold_the_most_due(s: &AppState) {
    let room = s.store.room();
    let most = s
        .sched()
        .most_due(|pixels| fold_threshold(s.cfg.fold_bytes, pixels, room));
    if let Some(job_id) = most {
        start_fold(s, &job_id);
    }
}

/// Folds job `job_id`'s rows now; the bytes folded (all the job's
/// unfolded bytes when there was nothing to fold).
async fn fold_now(s: &AppState, job_id: &str) -> Result<u64, StoreError> {
    let Some(settings) = s
        .sched()
        .jobs
        .get(job_id)
        .filter(|j| j.run.is_some())
        .map(|j| j.settings.clone())
    else {
        return Ok(u64::MAX);
    };
    // A fold holds a whole film and its encoding (up to 56 bytes a pixel),
    // as image requests do.
    let pixels = u64::from(settings.width) * u64::from(settings.height);
    let want = super::image_share(&s.cfg, pixels.saturating_mul(2));
    let _memory = s
        .image_pixels
        .acquire_many(want)
        .await
        .map_err(|_| StoreError::Closed)?;
    let me = s.clone();
    let id = job_id.to_string();
    let folded = tokio::task::spawn_blocking(move || fold(&me.store, &id, &settings))
        .await
        .map_err(|e| StoreError::Write(format!("the fold stopped: {e}")))??;
    let Some(f) = folded else {
        return Ok(u64::MAX);
    };
    s.store.write(vec![f.op]).await?;
    crate::farm::metrics::inc(&s.metrics.units_folded, f.rows);
    tracing::info!(job = %job_id, rows = f.rows, bytes = f.bytes, "stored units folded");
    Ok(f.bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::film::PixelSum;

    /// The threshold is `--fold-bytes` or the film's 64 bytes a pixel, and
    /// a quarter of the volume's room when that is less, but never below
    /// the partial's 32 bytes a pixel.
    #[test]
    fn the_fold_threshold_fits_the_volume() {
        const MIB: u64 = 1 << 20;
        let big = 8192 * 8192;
        // Room to spare: as before.
        assert_eq!(fold_threshold(256 * MIB, 1000, u64::MAX), 256 * MIB);
        assert_eq!(fold_threshold(256 * MIB, big, u64::MAX), big * 64);
        // The manifest's 5 GiB volume and the largest frame: the first fold
        // at 2.1 GB of rows (its partial, ~1.3 GB, then fits beside them),
        // not at 4.3 GB.
        assert_eq!(fold_threshold(256 * MIB, big, 5 << 30), big * 32);
        // A volume with a quarter of its room past the partial's size.
        assert_eq!(fold_threshold(256 * MIB, 1 << 20, 512 * MIB), 128 * MIB);
        // Folding off (`--fold-bytes` past any job) folds at a quarter of
        // the room.
        assert_eq!(fold_threshold(u64::MAX, 1000, 100 << 30), 25 << 30);
        // The least the room can make it: what `fold_if_due` asks first.
        assert_eq!(fold_threshold(256 * MIB, big, 0), big * 32);
    }

    fn settings() -> RenderSettings {
        crate::render::SettingsOverrides {
            width: Some(10),
            height: Some(7),
            spp: Some(6),
            samples_per_pass: Some(2),
            tile: Some(4),
            ..Default::default()
        }
        .resolve(&Default::default(), &Default::default())
        .expect("settings")
    }

    /// A unit's result with sums that depend on the unit and the pixel.
    fn row(layout: &Layout, unit: u32) -> Vec<u8> {
        let (rect, pass) = layout.unit(unit).expect("unit");
        let mut t = TileBuffer::new(rect);
        for (i, p) in t.pixels.iter_mut().enumerate() {
            let v = i128::from(unit) * 1_000_003 + i as i128 * 7 - 40;
            *p = PixelSum {
                sum: [v, -v, v << 40],
                count: pass.end - pass.start,
            };
        }
        if unit.is_multiple_of(5) {
            t.non_finite.note(crate::render::film::NonFinite {
                x: rect.x0,
                y: rect.y0,
                sample: pass.start,
            });
        }
        t.clipped = clipped(unit);
        t.encode()
    }

    /// The clipped samples `row` gives unit `unit`.
    fn clipped(unit: u32) -> u64 {
        u64::from(unit % 3 + 1) << 20
    }

    /// Folding any split of a job's rows, in any order, then the rest,
    /// gives the film of merging them all, and counts each unit once.
    #[test]
    fn folds_in_any_grouping_make_the_same_film() {
        let s = settings();
        let layout = Layout::new(&s);
        let n = layout.len() as u32;
        let mut whole = Film::new(s.width, s.height);
        for u in 0..n {
            let t = TileBuffer::decode(&row(&layout, u), layout.unit(u).expect("unit").0)
                .expect("decode");
            whole.merge(&t);
        }
        for split in [0, 1, n / 2, n - 1, n] {
            let mut p = Partial::new(&s, layout.len());
            for u in (0..split).rev() {
                assert!(
                    p.add(&layout, u, &row(&layout, u), Some("w1"))
                        .expect("add")
                );
            }
            // Stored and read back between folds, as the store does.
            let mut p = Partial::decode(&p.encode(), &s, layout.len()).expect("decode");
            for u in split..n {
                assert!(
                    p.add(&layout, u, &row(&layout, u), Some("w2"))
                        .expect("add")
                );
            }
            // A late duplicate of a folded unit changes nothing.
            assert!(
                !p.add(&layout, 0, &row(&layout, 0), Some("w3"))
                    .expect("dup")
            );
            assert_eq!(p.film, whole, "split at {split}");
            assert_eq!(p.units().count() as u32, n);
            assert_eq!(p.workers.get("w1").copied().unwrap_or(0), u64::from(split));
            assert_eq!(
                p.workers.get("w2").copied().unwrap_or(0),
                u64::from(n - split)
            );
            assert!(!p.workers.contains_key("w3"));
            assert_eq!(p.non_finite.count, u64::from(n.div_ceil(5)));
            assert_eq!(p.clipped, (0..n).map(clipped).sum::<u64>());
        }
    }

    #[test]
    fn a_partial_that_does_not_fit_its_job_is_refused() {
        let s = settings();
        let layout = Layout::new(&s);
        let mut p = Partial::new(&s, layout.len());
        p.add(&layout, 3, &row(&layout, 3), None).expect("add");
        let stored = p.clone().encode();
        assert!(Partial::decode(&stored, &s, layout.len() + 8).is_err());
        let other = RenderSettings {
            width: 11,
            ..s.clone()
        };
        assert!(Partial::decode(&stored, &other, layout.len()).is_err());
        // The last byte's spare bits name no unit.
        let mut bad = stored.clone();
        if let Some(b) = bad.done.last_mut() {
            *b |= 0x80;
        }
        assert!(!layout.len().is_multiple_of(8), "the test needs spare bits");
        assert!(Partial::decode(&bad, &s, layout.len()).is_err());
        for summary in [
            "{",
            // Credits past the units it holds, or past any count.
            r#"{"non_finite_count":0,"non_finite":[],"workers":{"w":2}}"#,
            r#"{"non_finite_count":0,"non_finite":[],"workers":{"w":18446744073709551615,"v":1}}"#,
            // Lists more than it counts.
            r#"{"non_finite_count":0,"non_finite":[{"x":0,"y":0,"sample":0}],"workers":{}}"#,
        ] {
            let bad = StoredPartial {
                summary: summary.into(),
                ..stored.clone()
            };
            assert!(
                Partial::decode(&bad, &s, layout.len()).is_err(),
                "{summary}"
            );
        }
        // As stored before clipped samples were counted: none clipped.
        let fine = StoredPartial {
            summary: r#"{"non_finite_count":0,"non_finite":[],"workers":{"w":1}}"#.into(),
            ..stored.clone()
        };
        let old = Partial::decode(&fine, &s, layout.len()).expect("an older partial");
        assert_eq!(old.clipped, 0);
        assert_eq!(Partial::decode(&stored, &s, layout.len()), Ok(p.clone()));
        assert_eq!(p.clipped, clipped(3));
        // Out of range and undecodable rows are errors, and fold nothing.
        assert!(
            p.add(&layout, layout.len() as u32, &row(&layout, 0), None)
                .is_err()
        );
        assert!(p.add(&layout, 4, &row(&layout, 5), None).is_err());
        assert_eq!(p.units().collect::<Vec<_>>(), vec![3]);
    }

    /// 64x32 pixels in tiles of 16, at 8 passes.
    fn wide() -> RenderSettings {
        crate::render::SettingsOverrides {
            width: Some(64),
            height: Some(32),
            spp: Some(16),
            samples_per_pass: Some(2),
            tile: Some(16),
            ..Default::default()
        }
        .resolve(&Default::default(), &Default::default())
        .expect("settings")
    }

    /// A data folder in `dir` as a coordinator left it: each job `(id,
    /// settings, units)` running, with the rows of `units` ([`row`]).
    async fn left_running(
        dir: &std::path::Path,
        jobs: &[(&str, &RenderSettings, std::ops::Range<u32>)],
    ) {
        use crate::farm::store::{Durability, tests::job_row};
        let renderer = crate::render::version::renderer_id();
        let store =
            Store::open(dir, renderer, &Layout::fingerprint(), Durability::Process).expect("open");
        let mut ops = vec![Op::Scene {
            hash: "h".into(),
            json: std::sync::Arc::new(b"{}".to_vec()),
        }];
        for (seq, (id, s, units)) in (1..).zip(jobs) {
            let layout = Layout::new(s);
            let mut job = job_row(id);
            (job.seq, job.state, job.started_ms) = (seq, "running".into(), Some(1));
            job.settings_json = serde_json::to_string(s).expect("settings");
            ops.push(Op::Job(Box::new(job)));
            ops.extend(units.clone().map(|u| Op::Unit {
                job_id: (*id).into(),
                unit: u,
                data: row(&layout, u),
                worker_id: None,
            }));
        }
        store.write(ops).await.expect("rows");
        store.close();
    }

    /// A result the store refuses for a full disk starts a fold of the
    /// job furthest past its fold threshold, and the fold makes room: its
    /// write deletes the rows before it stores the partial, in their pages.
    /// The worker's retry of the result is then stored. Before, a job due for
    /// a fold was folded only after its next stored result, and at a full
    /// disk none was: every result was refused until room was made by hand.
    #[tokio::test]
    async fn a_result_refused_for_a_full_disk_starts_the_fold_that_makes_room() {
        use axum::body::{Body, to_bytes};
        use axum::http::{Request, StatusCode};
        use tower::ServiceExt;
        // Rows of 16x16 pixels: each takes pages of its own, so none fits
        // in a page's spare bytes at the cap.
        let s = wide();
        let layout = Layout::new(&s);
        let n = layout.len() as u32;
        let dir = tempfile::tempdir().expect("tempdir");
        // Seven passes of eight stored, the last to render.
        left_running(dir.path(), &[("a", &s, 0..n - n / 8)]).await;
        let mut cfg = super::super::CoordinatorConfig::new(dir.path());
        cfg.fold_bytes = 0;
        let (state, _stop, _) = super::super::open_state(cfg).await.expect("state");
        let (unfolded, pixels) = state.sched().note_stored("a", 0).expect("a runs");
        assert!(unfolded >= fold_threshold(0, pixels, u64::MAX), "a is due");
        let worker = state.sched().register("w".into(), 1);
        // The disk is full: the database may not grow by a page.
        state
            .store
            .write(vec![Op::CapPages(Some(0))])
            .await
            .expect("cap");
        let app = super::super::api::router(state.clone());
        let lease = app
            .clone()
            .oneshot(
                Request::post("/v1/worker/lease")
                    .header("content-type", "application/json")
                    .body(Body::from(
                        serde_json::json!({ "worker_id": worker }).to_string(),
                    ))
                    .expect("request"),
            )
            .await
            .expect("lease");
        assert_eq!(lease.status(), StatusCode::OK);
        let lease: crate::farm::protocol::Lease =
            serde_json::from_slice(&to_bytes(lease.into_body(), 1 << 20).await.expect("body"))
                .expect("a lease");
        // Black, and nothing clipped (`row`'s counts are not a worker's).
        let (rect, pass) = layout.unit(lease.unit).expect("unit");
        let mut tile = TileBuffer::new(rect);
        for p in &mut tile.pixels {
            p.count = pass.end - pass.start;
        }
        let body = tile.encode();
        let result = || {
            Request::put(format!("/v1/worker/leases/{}/result", lease.lease_id))
                .header("content-type", crate::farm::protocol::RESULT_MEDIA_TYPE)
                .body(Body::from(body.clone()))
                .expect("request")
        };
        assert!(state.store.partial("a").expect("read").is_none());
        let refused = app.clone().oneshot(result()).await.expect("answer");
        assert_eq!(refused.status(), StatusCode::SERVICE_UNAVAILABLE);
        assert!(state.store.disk_full());
        let t0 = std::time::Instant::now();
        let partial = loop {
            if let Some(p) = state.store.partial("a").expect("read") {
                break p;
            }
            assert!(
                t0.elapsed() < std::time::Duration::from_secs(20),
                "the refusal folded nothing"
            );
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        };
        let partial = Partial::decode(&partial, &s, layout.len()).expect("partial");
        assert_eq!(partial.units().count() as u32, n - n / 8);
        let stored = app.oneshot(result()).await.expect("answer");
        assert_eq!(stored.status(), StatusCode::OK);
        assert!(!state.store.disk_full());
    }

    /// The job folded after a fold, or after a refusal for a full disk, is
    /// the one furthest past its own threshold. It was the one with the
    /// most unfolded bytes, and when that was a large frame not yet due, a
    /// small job that was due waited for its next stored result.
    #[tokio::test]
    async fn the_job_folded_next_is_the_one_furthest_past_its_threshold() {
        let (big, small) = (wide(), settings());
        let nb = Layout::new(&big).len() as u32;
        let ns = Layout::new(&small).len() as u32;
        let dir = tempfile::tempdir().expect("tempdir");
        // One pass of eight of the large frame, all but a unit of the small.
        let jobs = [("big", &big, 0..nb / 8), ("small", &small, 0..ns - 1)];
        left_running(dir.path(), &jobs).await;
        let mut cfg = super::super::CoordinatorConfig::new(dir.path());
        cfg.fold_bytes = 0;
        let (state, _stop, _) = super::super::open_state(cfg).await.expect("state");
        let (b, b_pixels) = state.sched().note_stored("big", 0).expect("big runs");
        let (m, m_pixels) = state.sched().note_stored("small", 0).expect("small runs");
        assert!(b > m, "the large frame has the most unfolded bytes");
        assert!(b < fold_threshold(0, b_pixels, u64::MAX), "but is not due");
        assert!(
            m >= fold_threshold(0, m_pixels, u64::MAX),
            "the small one is"
        );
        // Relative to each threshold: by bytes, then by bytes a pixel.
        let most_due = |per_pixel: u64| state.sched().most_due(|pixels| pixels * per_pixel);
        assert_eq!(most_due(0).as_deref(), Some("big"));
        assert_eq!(most_due(1).as_deref(), Some("small"));
        assert_eq!(most_due(1 << 20), None, "none is due");
        fold_the_most_due(&state);
        let t0 = std::time::Instant::now();
        while state.store.partial("small").expect("read").is_none() {
            assert!(
                t0.elapsed() < std::time::Duration::from_secs(20),
                "the job that was due was never folded"
            );
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
        assert!(state.store.partial("big").expect("read").is_none());
    }

    /// A job that came due while another's fold ran is folded once that
    /// one ends: turned away then, it waited for its next stored result,
    /// and on a disk that refuses results none came.
    #[tokio::test]
    async fn a_job_due_while_another_folds_is_folded_next() {
        let s = settings();
        let n = Layout::new(&s).len() as u32;
        let dir = tempfile::tempdir().expect("tempdir");
        // All but one unit: running still.
        left_running(dir.path(), &[("a", &s, 0..n - 1), ("b", &s, 0..n - 1)]).await;
        let mut cfg = super::super::CoordinatorConfig::new(dir.path());
        cfg.fold_bytes = 0;
        let (state, _stop, _) = super::super::open_state(cfg).await.expect("state");
        let (unfolded, pixels) = state.sched().note_stored("a", 0).expect("a runs");
        assert!(unfolded >= fold_threshold(0, pixels, u64::MAX), "a is due");
        // b is due too, but only a is asked (as a result of a's would).
        fold_if_due(&state, "a", unfolded, pixels);
        let t0 = std::time::Instant::now();
        let folded = |id| state.store.partial(id).expect("read").is_some();
        while !(folded("a") && folded("b")) {
            assert!(
                t0.elapsed() < std::time::Duration::from_secs(20),
                "b was never folded"
            );
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
    }

    /// A fold through the store: more rows than one read takes, a late
    /// duplicate of a folded unit (dropped, not counted), and what is left
    /// for the next fold; the folded rows are gone and the partial holds
    /// each unit once.
    #[tokio::test]
    async fn a_fold_reads_every_row_in_short_reads() {
        use crate::farm::store::Durability;
        let s = crate::render::SettingsOverrides {
            width: Some(40),
            height: Some(8),
            tile: Some(4),
            spp: Some(8),
            samples_per_pass: Some(1),
            ..Default::default()
        }
        .resolve(&Default::default(), &Default::default())
        .expect("settings");
        let layout = Layout::new(&s);
        let n = layout.len() as u32;
        assert!(n > 2 * ROWS_PER_READ, "{n} units");
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::open(dir.path(), "r1", "l1", Durability::Process).expect("open");
        let unit = |u: u32| Op::Unit {
            job_id: "j".into(),
            unit: u,
            data: row(&layout, u),
            worker_id: Some(format!("w{}", u % 3)),
        };
        let job = crate::farm::store::tests::job_row("j");
        let first: Vec<Op> = std::iter::once(Op::Job(Box::new(job)))
            .chain((0..n - 10).map(unit))
            .collect();
        store.write(first).await.expect("rows");
        let f = fold(&store, "j", &s).expect("fold").expect("rows to fold");
        assert_eq!(f.rows, u64::from(n - 10));
        store.write(vec![f.op]).await.expect("fold");
        // The rest, and a late copy of unit 0 stored after it was folded.
        let rest: Vec<Op> = (n - 10..n).chain([0]).map(unit).collect();
        store.write(rest).await.expect("rows");
        let f = fold(&store, "j", &s).expect("fold").expect("rows to fold");
        assert_eq!(f.rows, 11);
        store.write(vec![f.op]).await.expect("fold");
        assert!(fold(&store, "j", &s).expect("fold").is_none(), "all folded");
        let p = store.partial("j").expect("read").expect("a partial");
        let p = Partial::decode(&p, &s, layout.len()).expect("decode");
        let mut whole = Film::new(s.width, s.height);
        for u in 0..n {
            let t = TileBuffer::decode(&row(&layout, u), layout.unit(u).expect("unit").0)
                .expect("decode");
            whole.merge(&t);
        }
        assert_eq!(p.film, whole);
        assert_eq!(p.units().count() as u32, n);
        assert_eq!(p.clipped, (0..n).map(clipped).sum::<u64>());
        assert_eq!(p.workers.values().sum::<u64>(), u64::from(n));
        store.close();
    }
}
