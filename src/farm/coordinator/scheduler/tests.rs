//! The scheduler's unit tests: leasing, failures, restarts and the
//! indexes (`check_index` runs after every change they make).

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

/// A scheduler whose film budget holds two films of 8x4.
fn two_films_of_8x4() -> Scheduler {
    Scheduler::new(
        SchedConfig {
            lease: Duration::from_secs(10),
            max_film_pixels: 64,
            ..SchedConfig::default()
        },
        KEY,
    )
}

/// The films of running jobs share a budget: a job that holds none
/// starts only while its own fits beside theirs, whatever its priority,
/// and once one of them ends (which wakes the long polls). Every job a
/// higher priority overtook kept its film, without bound.
#[test]
fn films_of_running_jobs_share_a_budget() {
    use futures::FutureExt;
    let t0 = Instant::now();
    let mut s = two_films_of_8x4();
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

/// An ended job's film stays in the budget until its end is stored: a
/// disk refusing those writes kept every such film in memory while new
/// jobs started films beside them.
#[test]
fn an_ended_jobs_film_counts_until_its_end_is_stored() {
    use futures::FutureExt;
    let t0 = Instant::now();
    let mut s = two_films_of_8x4();
    // One priority: oldest first.
    for id in ["a", "b", "c"] {
        s.add_job(job(&s, id, 0, 8, 4));
    }
    let g = s.lease("w", t0).expect("a unit of a");
    let (job_id, unit, tile) = tile_for(&s, &g.lease_id);
    assert!(matches!(
        s.merge(&g.lease_id, &job_id, unit, &tile),
        MergeOutcome::Merged(None)
    ));
    assert_eq!(s.lease("w", t0).map(|g| g.job_id), Some("a".into()));
    assert_eq!(s.lease("w", t0).map(|g| g.job_id), Some("b".into()));
    assert!(s.cancel("a").expect("a ends").film.is_some());
    assert_eq!(
        s.lease("w", t0).map(|g| g.job_id),
        Some("b".into()),
        "a's film is held still"
    );
    assert!(
        s.lease("w", t0).is_none(),
        "c waits for a's end to be stored"
    );
    let work = s.work.clone();
    let mut woken = std::pin::pin!(work.notified());
    woken.as_mut().enable();
    s.end_stored("a", 100);
    assert!(woken.now_or_never().is_some(), "the long polls are woken");
    assert!(s.jobs["a"].final_film.is_none() && s.jobs["a"].end_stored);
    assert_eq!(s.lease("w", t0).map(|g| g.job_id), Some("c".into()));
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

/// A release at a worker's stop marks it stopping before its unit is
/// requeued: its own long poll, woken by the requeue, took the unit back.
/// It is granted nothing more, and not counted as one who may take a unit
/// another worker failed; its heartbeats go on.
#[test]
fn a_worker_stopping_is_granted_nothing_more() {
    let t0 = Instant::now();
    let mut s = sched(Duration::from_secs(10));
    s.add_job(job(&s, "j", 0, 8, 4));
    let a = s.register("a".into(), 2);
    let b = s.register("b".into(), 1);
    let held = s.lease_for(&a, 2, true, t0);
    assert_eq!(held.len(), 2, "both units");
    assert!(!s.is_stopping(&a));
    assert!(
        s.release(&held[0].lease_id),
        "a plain release marks nothing"
    );
    assert!(!s.is_stopping(&a));
    let again = s.lease_for(&a, 1, true, t0);
    assert_eq!(again.len(), 1, "taken back after a plain release");
    let run = s.jobs["j"].run.as_ref().expect("running");
    assert!(s.another_may_take(run, &b, t0));
    assert!(s.release_at_stop(&again[0].lease_id));
    assert!(s.is_stopping(&a));
    assert!(
        s.lease_for(&a, 2, true, t0).is_empty(),
        "its poll takes nothing"
    );
    assert!(
        s.lease_for(&a, 2, false, t0).is_empty(),
        "nor a results reply"
    );
    let run = s.jobs["j"].run.as_ref().expect("running");
    assert!(!s.another_may_take(run, &b, t0), "a takes nothing more");
    let beat = s.heartbeat(&held[1].lease_id, Some(a.as_str()), t0);
    assert!(beat.is_some_and(|r| !r.cancel), "the unit it holds goes on");
    let views = s.worker_views(t0, Duration::from_secs(60));
    let state = views.iter().find(|v| v.id == a).map(|v| v.state);
    assert_eq!(state, Some(WorkerState::Stopping));
    assert_eq!(s.lease(&b, t0).map(|l| l.unit), Some(again[0].unit));
    assert_eq!(s.leave(&a), Some(1), "the unit still under it");
    let views = s.worker_views(t0, Duration::from_secs(60));
    let state = views.iter().find(|v| v.id == a).map(|v| v.state);
    assert_eq!(state, Some(WorkerState::Offline));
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

/// The hold-back runs a lease from when serving starts: a restore that
/// took a lease or more (a big store, the ends it found written) left no
/// time for the workers of before to be heard.
#[test]
fn held_back_units_wait_a_lease_from_when_serving_starts() {
    let lease = Duration::from_secs(30);
    let mut s = sched(lease);
    let x = restored_with_held_units(&mut s);
    let serving = Instant::now() + lease;
    s.serving_started(serving);
    let half = serving + lease / 2;
    assert!(s.reap(half).is_empty());
    assert_eq!(s.lease(&x, half).map(|l| l.job_id), Some("k".into()));
    let later = serving + lease;
    assert!(s.reap(later).is_empty());
    assert_eq!(s.lease(&x, later).map(|l| l.job_id), Some("j".into()));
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

/// A result's ray count goes into `/metrics` bounded by what its samples
/// could trace: one that said 2^64 - 16 rays wrapped the counter round, or,
/// saturating, held it at its top for good.
#[test]
fn a_results_rays_count_at_most_what_its_samples_could_trace() {
    let t0 = Instant::now();
    let mut s = sched(Duration::from_secs(30));
    s.add_job(job(&s, "j", 0, 8, 4));
    let rays = |s: &Scheduler| s.metrics.rays.load(Ordering::Relaxed);
    for (n, claimed) in [(0, u64::MAX - 15), (1, 100)] {
        let id = s.lease("w", t0).expect("a unit").lease_id;
        let (job_id, unit, mut tile) = tile_for(&s, &id);
        assert_eq!(unit, n);
        tile.rays = claimed;
        assert!(matches!(
            s.merge(&id, &job_id, unit, &tile),
            MergeOutcome::Merged(_)
        ));
    }
    // Two 4x4 tiles of one sample a pixel.
    assert_eq!(rays(&s), 16 * RAYS_PER_SAMPLE_MAX + 100);
}

/// A job answer names at most `JOB_WORKERS_SHOWN` workers, those with the
/// most units (the lowest ids among equals), and counts the others; its
/// end summary keeps them all, so a restart restores every count.
#[test]
fn a_job_answer_names_the_workers_that_rendered_most() {
    use crate::farm::protocol::{JOB_WORKERS_SHOWN, OtherWorkers};
    let s = sched(Duration::from_secs(10));
    let mut j = job(&s, "a", 0, 8, 4);
    let credit = |j: &mut JobEntry, i: usize, units: usize| {
        for _ in 0..units {
            j.credit(&format!("w{i:02}"), None);
        }
    };
    for i in 0..JOB_WORKERS_SHOWN {
        credit(&mut j, i, 1);
    }
    let v = j.view();
    assert_eq!(v.workers.len(), JOB_WORKERS_SHOWN);
    assert_eq!(v.other_workers, None, "all named");
    // Worker i renders i + 1 units, for 40 workers.
    for i in 0..40 {
        credit(&mut j, i, i + 1 - usize::from(i < JOB_WORKERS_SHOWN));
    }
    let v = j.view();
    let ids: Vec<&str> = v.workers.iter().map(|w| w.worker_id.as_str()).collect();
    let most: Vec<String> = (8..40).map(|i| format!("w{i:02}")).collect();
    assert_eq!(ids, most, "the 32 with the most units, by id");
    assert!(v.workers.iter().all(|w| w.units >= 9));
    assert_eq!(
        v.other_workers,
        Some(OtherWorkers {
            workers: 8,
            units: (1..=8).sum()
        })
    );
    // Among equals, the lowest ids.
    let mut e = job(&s, "b", 0, 8, 4);
    for i in 0..40 {
        credit(&mut e, i, 2);
    }
    let v = e.view();
    assert_eq!(v.workers.first().map(|w| w.worker_id.as_str()), Some("w00"));
    assert_eq!(v.workers.last().map(|w| w.worker_id.as_str()), Some("w31"));
    assert_eq!(j.end_summary().workers.len(), 40, "the summary keeps all");
}

/// A heartbeat extends its lease without queueing a deadline of its own
/// (one per beat piled up for as long as a worker beat), and the lease
/// still expires at its extended deadline, not at the one it was granted.
#[test]
fn heartbeats_queue_no_deadlines_and_the_last_one_counts() {
    let t0 = Instant::now();
    let lease = Duration::from_secs(10);
    let mut s = sched(lease);
    s.add_job(job(&s, "j", 0, 8, 8));
    let a = s.register("a".into(), 1);
    let l = s.lease(&a, t0).expect("unit").lease_id;
    let mut t = t0;
    for _ in 0..1000 {
        t += Duration::from_millis(10);
        assert!(s.heartbeat(&l, Some(&a), t).is_some());
    }
    assert_eq!(s.deadlines.len(), 1, "one deadline per lease");
    // Its granted deadline passes: it lives on, its entry due again.
    assert!(s.reap(t0 + lease).is_empty());
    assert!(s.leases.contains_key(&l));
    assert_eq!(s.deadlines.len(), 1);
    // Just before the last beat's deadline, then at it.
    assert!(s.reap(t + lease - Duration::from_millis(1)).is_empty());
    assert!(s.leases.contains_key(&l));
    assert!(s.reap(t + lease).is_empty());
    assert!(
        !s.leases.contains_key(&l),
        "expired at the last beat's deadline"
    );
    assert!(s.deadlines.is_empty());
}

/// A worker registering in a loop lists at most about
/// [`MAX_LISTED_WORKERS`]: the longest silent go first, a worker holding a
/// lease or stopping stays, and one taken off is still known (taken back if
/// it calls).
#[test]
fn a_registration_loop_lists_a_bounded_number_of_workers() {
    let t0 = Instant::now();
    let mut s = sched(Duration::from_secs(10));
    s.add_job(job(&s, "j", 0, 8, 8));
    let holder = s.register("holder".into(), 1);
    assert!(s.lease(&holder, t0).is_some());
    let silent = s.register("silent".into(), 1);
    let stopping = s.register("stopping".into(), 1);
    let long_ago = t0.checked_sub(Duration::from_secs(5)).expect("an instant");
    for w in [&holder, &silent, &stopping] {
        s.workers.get_mut(w).expect("listed").last_seen = long_ago;
    }
    // (Unlisted, it would be granted units again.)
    s.workers.get_mut(&stopping).expect("listed").stopping = true;
    let mut last = String::new();
    for i in 0..MAX_LISTED_WORKERS + MAX_LISTED_WORKERS / 8 {
        last = s.register(format!("w{i}"), 1);
    }
    let listed = s.workers.len();
    assert!(
        (MAX_LISTED_WORKERS..=MAX_LISTED_WORKERS + MAX_LISTED_WORKERS / 8).contains(&listed),
        "{listed} listed"
    );
    assert!(s.workers.contains_key(&holder), "holds a lease");
    assert!(s.workers.contains_key(&stopping), "stopping");
    assert!(s.workers.contains_key(&last));
    assert!(!s.workers.contains_key(&silent), "silent longest");
    assert!(s.knows_worker(&silent));
    assert_eq!(
        s.remembered.get(&silent).map(|r| r.0.as_str()),
        Some("silent")
    );
}
