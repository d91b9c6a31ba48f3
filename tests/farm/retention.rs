//! `--keep-finished-secs`: ended jobs are forgotten after their keeping,
//! in memory and in the store; unfinished ones never are.

use std::path::Path;
use std::time::{Duration, Instant};

use portalfarm::farm::protocol::{Job, JobState};
use serde_json::json;

use crate::farm_support::{SCENE, Server, http, metric, small, spawn_workers, wait_ended};

async fn submit(c: &reqwest::Client, url: &str, key: &str) -> (u16, Job) {
    let r = c
        .post(format!("{url}/v1/jobs"))
        .header("idempotency-key", key)
        .json(&json!({"scene": SCENE, "settings": small()}))
        .send()
        .await
        .expect("send");
    let status = r.status().as_u16();
    (status, r.json().await.expect("job"))
}

async fn status_of(c: &reqwest::Client, url: &str) -> u16 {
    c.get(url).send().await.expect("send").status().as_u16()
}

/// Waits (up to 30 s) until job `id` is forgotten: a 404.
async fn wait_forgotten(c: &reqwest::Client, url: &str, id: &str) {
    let deadline = Instant::now() + Duration::from_secs(30);
    while status_of(c, &format!("{url}/v1/jobs/{id}")).await != 404 {
        assert!(Instant::now() < deadline, "job {id} was never forgotten");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Rows of each table of the store in `dir` (the coordinator stopped).
fn rows(dir: &Path) -> Vec<(&'static str, i64)> {
    let db = rusqlite::Connection::open(dir.join("farm.sqlite3")).expect("open the store");
    ["jobs", "films", "blob_parts", "units", "partials", "scenes"]
        .into_iter()
        .map(|t| {
            let n = db
                .query_row(&format!("SELECT COUNT(*) FROM {t}"), [], |r| r.get(0))
                .expect("count");
            (t, n)
        })
        .collect()
}

#[tokio::test]
async fn ended_jobs_are_forgotten_after_their_keeping() {
    // Kept while no keeping is set: a completed job, its film stored.
    let s = Server::start(|_| {}).await;
    let c = http();
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let workers = spawn_workers(&s.url, 1, "w", &stop_rx);
    let (st, done) = submit(&c, &s.url, "k-done").await;
    assert_eq!(st, 201);
    assert_eq!(
        wait_ended(&c, &s.url, &done.id).await.state,
        JobState::Completed
    );
    let _ = stop_tx.send(true);
    for w in workers {
        w.await.expect("worker task").expect("worker");
    }
    let dir = s.stop().await;
    let before = rows(dir.path());
    assert!(
        before.contains(&("jobs", 1)) && before.contains(&("films", 1)),
        "{before:?}"
    );

    // Restarted with a keeping of a second: the restored job goes, with
    // its film and scene.
    let s = Server::start_in(dir, |c| c.keep_finished = Some(Duration::from_secs(1))).await;
    let url = s.url.clone();
    wait_forgotten(&c, &url, &done.id).await;
    assert_eq!(
        status_of(&c, &format!("{url}/v1/jobs/{}/image", done.id)).await,
        404
    );
    let list = crate::api::list(&c, &format!("{url}/v1/jobs")).await;
    assert!(list.jobs.is_empty(), "{:?}", list.jobs);
    // The counter moves once the store's delete commits, after the job has
    // left memory (and the API): wait for it, then check it counted one.
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut forgotten = None;
    while forgotten.is_none_or(|n| n < 1) && Instant::now() < deadline {
        forgotten = metric(&c, &url, "portalfarm_jobs_forgotten_total").await;
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(forgotten, Some(1));

    // Its key is free: the same submission is a new job (201, not the old
    // job's 200), and, queued with no worker, it is never forgotten.
    let (st, queued) = submit(&c, &url, "k-done").await;
    assert_eq!(st, 201);
    assert_ne!(queued.id, done.id);
    // Three keepings: a dozen rounds of forgetting.
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert_eq!(
        status_of(&c, &format!("{url}/v1/jobs/{}", queued.id)).await,
        200
    );
    // Canceled, it ends, and goes after its keeping too.
    let r = c
        .delete(format!("{url}/v1/jobs/{}", queued.id))
        .send()
        .await
        .expect("cancel");
    assert_eq!(r.status(), 200);
    wait_forgotten(&c, &url, &queued.id).await;
    let dir = s.stop().await;
    let after = rows(dir.path());
    assert!(
        after.iter().all(|(_, n)| *n == 0),
        "left in the store: {after:?}"
    );

    // And a restart keeping everything finds nothing back.
    let s = Server::start_in(dir, |_| {}).await;
    assert_eq!(
        status_of(&c, &format!("{}/v1/jobs/{}", s.url, done.id)).await,
        404
    );
    s.stop().await;
}

/// A job whose removal the store refuses (a trigger added from outside
/// aborts it) keeps its key's row, so a new job with that key is a 503
/// until the retry lands; the client sees a plain message, never the
/// store's (a unique index, a table, SQLite's words), which is logged.
#[tokio::test]
async fn a_key_whose_job_the_store_keeps_is_refused_in_plain_words() {
    let s = Server::start(|c| c.keep_finished = Some(Duration::from_secs(1))).await;
    let c = http();
    let (st, first) = submit(&c, &s.url, "k-kept").await;
    assert_eq!(st, 201);
    let fault = rusqlite::Connection::open(s.dir.path().join("farm.sqlite3")).expect("db");
    fault
        .execute_batch(
            "CREATE TRIGGER refuse_forget BEFORE DELETE ON jobs
             BEGIN SELECT RAISE(ABORT, 'injected: disk refuses'); END;",
        )
        .expect("trigger");
    let r = c
        .delete(format!("{}/v1/jobs/{}", s.url, first.id))
        .send()
        .await
        .expect("cancel");
    assert_eq!(r.status(), 200);
    // Forgotten in memory; its row stays.
    wait_forgotten(&c, &s.url, &first.id).await;
    let r = c
        .post(format!("{}/v1/jobs", s.url))
        .header("idempotency-key", "k-kept")
        .json(&json!({"scene": SCENE, "settings": small()}))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 503);
    let body = r.text().await.expect("body");
    let e: portalfarm::farm::protocol::ErrorBody =
        serde_json::from_str(&body).expect("an error body");
    assert_eq!(e.error, "unavailable", "{body}");
    for word in [
        "sqlite",
        "constraint",
        "unique",
        "idem_key",
        "jobs.",
        "injected",
    ] {
        assert!(!body.to_lowercase().contains(word), "{word:?} in {body}");
    }
    s.stop().await;
}
