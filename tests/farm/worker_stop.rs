//! A worker process stopping against a coordinator that hangs: a stub on
//! 127.0.0.1:0 grants one long unit, then answers no heartbeat and no
//! release.

use crate::farm_support;

use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use axum::routing::{delete, get, post};
use axum::{Json, Router};
use portalfarm::farm::protocol::{Lease, LeaseBatch, Registered, SampleRange};
use portalfarm::farm::scene_io;
use portalfarm::render::{Limits, Rect, SettingsOverrides};

fn kill(pid: u32, signal: &str) {
    let st = Command::new("kill")
        .args([signal, &pid.to_string()])
        .status();
    assert!(st.is_ok_and(|s| s.success()), "kill {signal}");
}

/// Waits up to `limit` for `flag`.
async fn until(flag: &AtomicBool, limit: Duration) -> bool {
    let t0 = Instant::now();
    while !flag.load(Ordering::Relaxed) {
        if t0.elapsed() > limit {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    true
}

/// The first SIGTERM has the worker give its lease back, which waits on
/// the hung coordinator (up to the release's 5 s timeout); a second one
/// ends the process at once (it was swallowed, and only SIGKILL helped).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_sigterm_ends_a_stopping_worker_at_once() {
    let desc = scene_io::parse_scene(farm_support::SCENE).expect("scene");
    let bytes = scene_io::canonical_json(&desc);
    let o = SettingsOverrides {
        width: Some(64),
        height: Some(64),
        tile: Some(64),
        spp: Some(1 << 16),
        ..Default::default()
    };
    let limits = Limits {
        max_spp: u32::MAX,
        ..Limits::default()
    };
    let lease = Lease {
        lease_id: "l_0".into(),
        job_id: "j".into(),
        scene_hash: scene_io::hash_bytes(&bytes),
        settings: o.resolve(&desc.defaults, &limits).expect("settings"),
        unit: 0,
        rect: Rect::new(0, 0, 64, 64),
        samples: SampleRange {
            start: 0,
            end: 1 << 16,
        },
        deadline_ms: 0,
        lease_ms: 30_000,
    };
    let granted = Arc::new(AtomicBool::new(false));
    let fetched = Arc::new(AtomicBool::new(false));
    let releasing = Arc::new(AtomicBool::new(false));
    let (f, r) = (fetched.clone(), releasing.clone());
    let router = Router::new()
        .route(
            "/v1/worker/register",
            post(|| async {
                Json(Registered {
                    worker_id: "w_stub".into(),
                    lease_ms: 30_000,
                    heartbeat_ms: 10_000,
                    poll_wait_ms: 1_000,
                    takes_wait_ms: true,
                    takes_stopping: true,
                })
            }),
        )
        .route(
            "/v1/worker/leases",
            post(move || async move {
                if granted.swap(true, Ordering::Relaxed) {
                    std::future::pending::<()>().await;
                }
                Json(LeaseBatch {
                    leases: vec![lease],
                })
            }),
        )
        .route(
            "/v1/worker/scenes/{hash}",
            get(move || async move {
                f.store(true, Ordering::Relaxed);
                bytes
            }),
        )
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post(std::future::pending::<()>),
        )
        .route(
            "/v1/worker/leases/{id}",
            delete(move || async move {
                r.store(true, Ordering::Relaxed);
                std::future::pending::<()>().await
            }),
        );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let url = format!("http://{}", listener.local_addr().expect("addr"));
    tokio::spawn(async move {
        let _ = axum::serve(listener, router).await;
    });

    let mut w = farm_support::worker(&url, "stop-twice", None);
    let pid = w.0.id();
    assert!(
        until(&fetched, Duration::from_secs(20)).await,
        "unit started"
    );
    kill(pid, "-TERM");
    assert!(
        until(&releasing, Duration::from_secs(5)).await,
        "the first SIGTERM gives the lease back"
    );
    assert!(matches!(w.0.try_wait(), Ok(None)), "still giving it back");
    let second = Instant::now();
    kill(pid, "-TERM");
    let status = loop {
        if let Ok(Some(st)) = w.0.try_wait() {
            break st;
        }
        assert!(
            second.elapsed() < Duration::from_secs(2),
            "the second SIGTERM did not end the worker"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    assert_eq!(status.code(), Some(1), "{status}");
}
