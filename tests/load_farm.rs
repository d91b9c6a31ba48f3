//! Bounded load test of the farm on loopback (issue 6): 100 concurrent
//! clients each submit a tiny job, poll its status and its (partial) image
//! while two in-process workers render, then fetch the final image, which
//! must be byte-identical to a local render with the same settings.
//! Prints requests per second, latency percentiles and the peak RSS of the
//! process (coordinator, workers and clients share it) from /proc/self/status.

mod farm_support;

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use farm_support::{SCENE, Server, local_render, pfm};
use portalfarm::farm::protocol::{Job, JobState};
use portalfarm::render::SettingsOverrides;
use serde_json::json;

const CLIENTS: u64 = 100;
const WORKERS: usize = 2;
/// The whole test must finish within this (it normally takes a few seconds).
const DEADLINE: Duration = Duration::from_secs(45);

fn overrides(seed: u64) -> SettingsOverrides {
    SettingsOverrides {
        width: Some(12),
        height: Some(8),
        spp: Some(2),
        seed: Some(seed),
        tile: Some(4),
        samples_per_pass: Some(1),
        ..Default::default()
    }
}

fn peak_rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn hundred_clients_submit_poll_and_get_correct_images() {
    let server = Server::start(|_| {}).await;
    let url = server.url.clone();
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let workers = farm_support::spawn_workers(&url, WORKERS, "load", &stop_rx);
    let latencies = Arc::new(Mutex::new(Vec::<Duration>::new()));
    let started = Instant::now();
    let mut clients = Vec::new();
    for i in 0..CLIENTS {
        let url = url.clone();
        let lat = latencies.clone();
        clients.push(tokio::spawn(async move {
            let c = portalfarm::farm::tls::client_builder(None)
                .expect("http client")
                .timeout(Duration::from_secs(20))
                .build()
                .expect("client");
            let timed = |d: Duration| lat.lock().expect("lock").push(d);
            let o = overrides(i);
            let t = Instant::now();
            let r = c
                .post(format!("{url}/v1/jobs"))
                .json(&json!({"scene": SCENE, "settings": o}))
                .send()
                .await
                .expect("submit");
            timed(t.elapsed());
            assert_eq!(r.status(), 201, "client {i}: submit");
            let job: Job = r.json().await.expect("job");
            let mut polls = 0u32;
            loop {
                let t = Instant::now();
                let r = c
                    .get(format!("{url}/v1/jobs/{}", job.id))
                    .send()
                    .await
                    .expect("status");
                timed(t.elapsed());
                assert_eq!(r.status(), 200);
                let j: Job = r.json().await.expect("job");
                assert!(
                    !matches!(j.state, JobState::Failed | JobState::Canceled),
                    "client {i}: job {:?}",
                    j.state
                );
                if j.state == JobState::Completed {
                    break;
                }
                polls += 1;
                if polls.is_multiple_of(4) {
                    // The partial image is always available.
                    let t = Instant::now();
                    let r = c
                        .get(format!("{url}/v1/jobs/{}/image", job.id))
                        .send()
                        .await
                        .expect("image");
                    timed(t.elapsed());
                    assert_eq!(r.status(), 200, "client {i}: partial image");
                    let _ = r.bytes().await.expect("bytes");
                }
                tokio::time::sleep(Duration::from_millis(25)).await;
            }
            let t = Instant::now();
            let img = c
                .get(format!("{url}/v1/jobs/{}/image?format=pfm", job.id))
                .send()
                .await
                .expect("image")
                .bytes()
                .await
                .expect("bytes");
            timed(t.elapsed());
            (i, img)
        }));
    }
    let mut images = Vec::new();
    for h in clients {
        let left = DEADLINE.saturating_sub(started.elapsed());
        let r = tokio::time::timeout(left, h)
            .await
            .expect("load test passed its deadline")
            .expect("client task");
        images.push(r);
    }
    let elapsed = started.elapsed();
    let _ = stop_tx.send(true);
    for w in workers {
        let _ = tokio::time::timeout(Duration::from_secs(10), w).await;
    }
    // Every image equals its local render.
    let wrong: Vec<u64> = tokio::task::spawn_blocking(move || {
        images
            .iter()
            .filter(|(i, img)| {
                let (_, film) = local_render(SCENE, &overrides(*i));
                pfm(&film) != img.as_ref()
            })
            .map(|(i, _)| *i)
            .collect()
    })
    .await
    .expect("compare");
    assert!(wrong.is_empty(), "jobs with a wrong image: {wrong:?}");
    let mut lat = latencies.lock().expect("lock").clone();
    lat.sort();
    let n = lat.len();
    eprintln!(
        "load_farm: {CLIENTS} clients, {WORKERS} workers: {n} requests in {:.2} s = {:.0} req/s; latency p50 {:?} p90 {:?} p99 {:?} max {:?}; peak RSS {} KiB; {CLIENTS} jobs complete, images byte-identical to local renders",
        elapsed.as_secs_f64(),
        n as f64 / elapsed.as_secs_f64(),
        percentile(&lat, 0.5),
        percentile(&lat, 0.9),
        percentile(&lat, 0.99),
        lat[n - 1],
        peak_rss_kib().map_or("?".into(), |k| k.to_string()),
    );
    server.stop().await;
}
