//! Fault test (issue 6): workers reach the coordinator through a TCP proxy
//! that cuts connections in the middle of result uploads (the request is
//! half sent, then both sides are dropped). The coordinator must not let a
//! truncated body change any image, the units must be rendered again, and at
//! the end every job is complete and byte-identical to its local render.
//! Prints the number of faults injected. (SIGKILL of workers and of the
//! coordinator with restart are in `tests/farm_e2e.rs`.)

mod farm_support;

use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use farm_support::{SCENE, Server, local_render, pfm};
use portalfarm::farm::protocol::{Job, JobState};
use portalfarm::render::SettingsOverrides;
use serde_json::json;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

const JOBS: u64 = 4;
const DEADLINE: Duration = Duration::from_secs(40);

fn overrides(seed: u64) -> SettingsOverrides {
    SettingsOverrides {
        width: Some(16),
        height: Some(8),
        spp: Some(2),
        seed: Some(seed),
        tile: Some(8),
        samples_per_pass: Some(1),
        ..Default::default()
    }
}

/// Forwards one connection; cuts it inside the first result upload it sees
/// while `budget` lasts.
async fn pipe(mut down: TcpStream, upstream: std::net::SocketAddr, budget: Arc<AtomicU32>) {
    let Ok(mut up) = TcpStream::connect(upstream).await else {
        return;
    };
    let (mut dr, mut dw) = down.split();
    let (mut ur, mut uw) = up.split();
    let to_up = async {
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            let n = match dr.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            let chunk = &buf[..n];
            let is_upload = chunk.windows(7).any(|w| w == b"/result");
            if is_upload
                && budget
                    .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |b| b.checked_sub(1))
                    .is_ok()
            {
                // Half of what the worker sent, then the line goes dead.
                let _ = uw.write_all(&chunk[..n / 2]).await;
                let _ = uw.flush().await;
                return;
            }
            if uw.write_all(chunk).await.is_err() {
                return;
            }
        }
    };
    let to_down = async {
        let _ = tokio::io::copy(&mut ur, &mut dw).await;
    };
    tokio::select! {
        _ = to_up => {},
        _ = to_down => {},
    }
}

/// Two cuts: each lands on some unit at most twice, under the coordinator's
/// three-failures-per-unit limit; every job must complete correctly.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn uploads_cut_midway_change_no_image() {
    run(2).await;
}

/// Twelve cuts, as a flaky link makes them: the worker's retries of one
/// upload are cut again. A cut body is not a bad result, so no unit fails
/// and every job still completes.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn many_uploads_cut_midway_still_complete_every_job() {
    run(12).await;
}

async fn run(faults: u32) {
    let server = Server::start(|c| {
        c.sched.lease = Duration::from_millis(1500);
    })
    .await;
    let budget = Arc::new(AtomicU32::new(faults));
    let proxy = TcpListener::bind("127.0.0.1:0").await.expect("bind");
    let proxy_url = format!("http://{}", proxy.local_addr().expect("addr"));
    let upstream = server.addr;
    let b = budget.clone();
    let proxy_task = tokio::spawn(async move {
        loop {
            let Ok((s, _)) = proxy.accept().await else {
                return;
            };
            tokio::spawn(pipe(s, upstream, b.clone()));
        }
    });
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let workers = farm_support::spawn_workers(&proxy_url, 2, "fault", &stop_rx);
    let c = farm_support::http();
    let mut jobs = Vec::new();
    for i in 0..JOBS {
        let r = c
            .post(format!("{}/v1/jobs", server.url))
            .json(&json!({"scene": SCENE, "settings": overrides(i)}))
            .send()
            .await
            .expect("submit");
        assert_eq!(r.status(), 201);
        let j: Job = r.json().await.expect("job");
        jobs.push((i, j.id));
    }
    let started = Instant::now();
    for (i, id) in &jobs {
        loop {
            let j: Job = c
                .get(format!("{}/v1/jobs/{id}", server.url))
                .send()
                .await
                .expect("status")
                .json()
                .await
                .expect("job");
            assert!(
                !matches!(j.state, JobState::Failed | JobState::Canceled),
                "job {i}: {:?} {:?}",
                j.state,
                j.error
            );
            if j.state == JobState::Completed {
                break;
            }
            assert!(
                started.elapsed() < DEADLINE,
                "job {i} not complete: {:?}",
                j.progress
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
    let injected = faults - budget.load(Ordering::SeqCst);
    for (i, id) in &jobs {
        let img = c
            .get(format!("{}/v1/jobs/{id}/image?format=pfm", server.url))
            .send()
            .await
            .expect("image")
            .bytes()
            .await
            .expect("bytes");
        let o = overrides(*i);
        let (_, film) = tokio::task::spawn_blocking(move || local_render(SCENE, &o))
            .await
            .expect("local");
        assert!(
            pfm(&film) == img.as_ref(),
            "job {i}: image differs from local render"
        );
    }
    eprintln!(
        "fault_farm: {injected} uploads cut midway over {JOBS} jobs; all complete, images byte-identical to local renders, in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    assert!(injected > 0, "no fault was injected");
    let _ = stop_tx.send(true);
    for w in workers {
        let _ = tokio::time::timeout(Duration::from_secs(10), w).await;
    }
    proxy_task.abort();
    server.stop().await;
}
