//! Units go to idle render threads first: in-process workers against an
//! in-process coordinator.

use crate::farm_support::{self, Server, http, wait_ended, workers};

use std::time::{Duration, Instant};

use portalfarm::farm::protocol::{Job, JobState};
use portalfarm::render::SettingsOverrides;
use serde_json::json;

/// Two idle one-thread workers share a job of two units, one each. The
/// first long poll served asked for twice its slots and got both units, so
/// one worker rendered them one after the other while the other idled (a
/// job as long as two units instead of one). Each unit takes about a
/// second, so the worker that has none asks again long before the other
/// could end its first: the split is decided by the grants, not by timing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_idle_workers_share_a_two_unit_job() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let handles = farm_support::spawn_workers(&s.url, 2, "idle", &stop_rx);
    let t0 = Instant::now();
    while workers(&c, &s.url).await.workers.len() < 2 {
        assert!(t0.elapsed() < Duration::from_secs(20), "workers registered");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Their first long polls wait for work.
    tokio::time::sleep(Duration::from_millis(200)).await;
    let o = SettingsOverrides {
        width: Some(32),
        height: Some(16),
        tile: Some(16),
        spp: Some(4096),
        samples_per_pass: Some(4096),
        ..Default::default()
    };
    let r = c
        .post(format!("{}/v1/jobs", s.url))
        .json(&json!({"scene": farm_support::SCENE, "settings": o}))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 201);
    let job: Job = r.json().await.expect("job");
    assert_eq!(job.progress.units_total, 2);
    let ended = wait_ended(&c, &s.url, &job.id).await;
    assert_eq!(ended.state, JobState::Completed);
    let list = workers(&c, &s.url).await;
    let done: Vec<u64> = list.workers.iter().map(|w| w.units_done).collect();
    assert_eq!(done, [1, 1], "units rendered by each worker: {list:?}");
    let _ = stop_tx.send(true);
    for h in handles {
        h.await.expect("join").expect("worker ok");
    }
    s.stop().await;
}
