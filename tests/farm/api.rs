//! Router-level tests of the farm's HTTP API: every endpoint and error,
//! leases, fencing, expiry, priorities, idempotency, cancel, auth, events,
//! restart. Each test runs its own coordinator on 127.0.0.1:0.

use crate::farm_support;

use std::sync::atomic::AtomicBool;
use std::time::Duration;

use farm_support::{
    SCENE, Server, http, image_pfm, lease, lenient_failures, local_render, metric, pfm, put_result,
    register, render_unit, small, wait_for_expiries,
};
use portalfarm::farm::protocol::{
    BatchItemStatus, ErrorBody, HeartbeatReply, Job, JobList, JobState, Lease, LeaseBatch,
    RESULT_BATCH_MEDIA_TYPE, Registered, ResultBatchReply, ResultReply, ResultStatus, SubmitJob,
    decode_result_batch, encode_result_batch,
};
use portalfarm::farm::worker::{self, WorkerConfig};
use portalfarm::render::output::film_from_bytes;
use portalfarm::render::{Rect, SettingsOverrides, render_tile};
use portalfarm::scene::{Scene, SceneDesc};
use serde_json::json;

type R = reqwest::Response;

async fn submit(c: &reqwest::Client, url: &str, body: serde_json::Value) -> R {
    c.post(format!("{url}/v1/jobs"))
        .json(&body)
        .send()
        .await
        .expect("send")
}

async fn submit_ok(c: &reqwest::Client, url: &str, o: &SettingsOverrides, priority: i32) -> Job {
    let r = submit(
        c,
        url,
        json!({"scene": SCENE, "settings": o, "priority": priority}),
    )
    .await;
    assert_eq!(r.status(), 201);
    r.json().await.expect("job")
}

async fn err(r: R, status: u16, code: &str) -> ErrorBody {
    assert_eq!(r.status().as_u16(), status);
    let b: ErrorBody = r.json().await.expect("error body is JSON");
    assert_eq!(b.error, code, "{b:?}");
    b
}

async fn job(c: &reqwest::Client, url: &str, id: &str) -> Job {
    c.get(format!("{url}/v1/jobs/{id}"))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("job")
}

/// `GET url` (a job list, with its query) on an open coordinator.
pub(crate) async fn list(c: &reqwest::Client, url: &str) -> JobList {
    c.get(url)
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("list")
}

async fn scene_for(c: &reqwest::Client, url: &str, hash: &str) -> Scene {
    let bytes = c
        .get(format!("{url}/v1/worker/scenes/{hash}"))
        .send()
        .await
        .expect("send")
        .bytes()
        .await
        .expect("bytes");
    assert_eq!(portalfarm::farm::scene_io::hash_bytes(&bytes), hash);
    let desc: SceneDesc = serde_json::from_slice(&bytes).expect("scene json");
    assert_eq!(portalfarm::farm::scene_hash(&desc), hash);
    Scene::build(&desc).expect("builds")
}

#[tokio::test]
async fn health_and_readiness() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let r = c
        .get(format!("{}/healthz", s.url))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    let r = c
        .get(format!("{}/readyz", s.url))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    let r = c.get(format!("{}/nope", s.url)).send().await.expect("send");
    err(r, 404, "not_found").await;
    let r = c
        .put(format!("{}/healthz", s.url))
        .send()
        .await
        .expect("send");
    err(r, 405, "method_not_allowed").await;
    let r = c
        .get(format!("{}/v1/openapi.yaml", s.url))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    assert!(r.text().await.expect("text").contains("/v1/worker/lease"));
    s.stop().await;
}

#[tokio::test]
async fn submit_get_list_paginate() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let r = submit(
        &c,
        &s.url,
        json!({"scene": SCENE, "settings": small(), "name": "one"}),
    )
    .await;
    assert_eq!(r.status(), 201);
    let loc = r.headers()["location"].to_str().expect("ascii").to_string();
    let j: Job = r.json().await.expect("job");
    assert_eq!(loc, format!("/v1/jobs/{}", j.id));
    assert_eq!(j.state, JobState::Queued);
    assert_eq!(j.name, "one");
    assert_eq!(j.settings.width, 24);
    // 3x2 tiles x 2 passes
    assert_eq!(j.progress.units_total, 12);
    assert_eq!(j.progress.samples_total, 24 * 16 * 4);
    let got = job(&c, &s.url, &j.id).await;
    assert_eq!(got.id, j.id);

    let mut ids = vec![j.id.clone()];
    for _ in 0..2 {
        ids.push(submit_ok(&c, &s.url, &small(), 0).await.id);
    }
    let page = list(&c, &format!("{}/v1/jobs?limit=2", s.url)).await;
    assert_eq!(
        page.jobs.iter().map(|j| j.id.clone()).collect::<Vec<_>>(),
        vec![ids[2].clone(), ids[1].clone()],
        "newest first"
    );
    let next = page.next.expect("a second page");
    let page2 = list(&c, &format!("{}/v1/jobs?limit=2&before={next}", s.url)).await;
    assert_eq!(page2.jobs.len(), 1);
    assert_eq!(page2.jobs[0].id, ids[0]);
    assert!(page2.next.is_none());
    // Query values are percent-decoded: %32 is 2.
    let encoded = list(&c, &format!("{}/v1/jobs?limit=%32", s.url)).await;
    assert_eq!(encoded.jobs.len(), 2);
    let r = c
        .get(format!("{}/v1/jobs?limit=0", s.url))
        .send()
        .await
        .expect("send");
    err(r, 400, "bad_request").await;
    let r = c
        .get(format!("{}/v1/jobs?state=bogus", s.url))
        .send()
        .await
        .expect("send");
    err(r, 400, "bad_request").await;
    let queued = list(&c, &format!("{}/v1/jobs?state=queued", s.url)).await;
    assert_eq!(queued.jobs.len(), 3);
    s.stop().await;
}

/// A scene under the scene limit is never refused for its JSON escaping:
/// `\u00e9` (Python's `json.dumps` default) makes six bytes of two.
#[tokio::test]
async fn an_escaped_scene_under_the_limit_is_read() {
    let s = Server::start(|c| c.max_scene_bytes = 200_000).await;
    let scene = format!("# {}\n{SCENE}", "é".repeat(95_000));
    assert!(scene.len() < 200_000);
    let escaped = json!({"scene": scene, "settings": small()})
        .to_string()
        .replace('é', "\\u00e9");
    assert!(escaped.len() > 3 * 190_000, "{}", escaped.len());
    let r = http()
        .post(format!("{}/v1/jobs", s.url))
        .header("content-type", "application/json")
        .body(escaped)
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 201, "{:?}", r.text().await);
    s.stop().await;
}

/// A scene's own `samples` and `resolution` past this server's `--max-spp`
/// and `--max-pixels` are refused at their line (as settings they had no
/// line to name); settings that replace them are judged instead.
#[tokio::test]
async fn scene_lines_past_the_servers_limits_are_refused_at_their_line() {
    let s = Server::start(|c| {
        c.limits.max_spp = 100;
        c.limits.max_pixels = 64 * 64;
    })
    .await;
    let c = http();
    let url = &s.url;
    for (line, asks, replaced) in [
        ("samples 4", "samples 200", json!({"spp": 50})),
        (
            "resolution 24 16",
            "resolution 128 128",
            json!({"width": 32, "height": 32}),
        ),
    ] {
        let at = SCENE.lines().position(|l| l == line).expect("line") as u32 + 1;
        let scene = SCENE.replace(line, asks);
        let b = err(
            submit(&c, url, json!({"scene": scene})).await,
            422,
            "invalid_scene",
        )
        .await;
        assert_eq!(b.line, Some(at), "{asks}: {b:?}");
        let r = submit(&c, url, json!({"scene": scene, "settings": replaced})).await;
        assert_eq!(r.status(), 201, "{asks}, replaced: {:?}", r.text().await);
    }
    s.stop().await;
}

#[tokio::test]
async fn bad_requests_get_json_errors() {
    let s = Server::start(|c| {
        c.max_scene_bytes = 4096;
        c.limits.max_pixels = 1 << 20;
    })
    .await;
    let c = http();
    let url = &s.url;
    // Scene error with its line.
    let bad = format!("{SCENE}\nsphere 0 0 0 oops red\n");
    let lines = bad.lines().count() as u32;
    let b = err(
        submit(&c, url, json!({"scene": bad})).await,
        422,
        "invalid_scene",
    )
    .await;
    assert_eq!(b.line, Some(lines), "{b:?}");
    let b = err(
        submit(&c, url, json!({"scene": "portal a 0 0 0 0 0 0 1 a\n"})).await,
        422,
        "invalid_scene",
    )
    .await;
    assert!(!b.detail.is_empty());
    // Unknown and absurd settings.
    let b = err(
        submit(&c, url, json!({"scene": SCENE, "settings": {"wdith": 3}})).await,
        422,
        "invalid_settings",
    )
    .await;
    assert!(b.detail.contains("wdith"), "{b:?}");
    for settings in [
        json!({"width": 0}),
        json!({"width": 100000, "height": 100000}),
        // Within the pixel limit, but wider than a scene may be.
        json!({"width": 16385, "height": 1}),
        json!({"spp": 0}),
        json!({"spp": 10_000_000}),
        json!({"tile": 0}),
        json!({"width": -3}),
        json!({"integrator": "magic"}),
    ] {
        err(
            submit(&c, url, json!({"scene": SCENE, "settings": settings})).await,
            422,
            "invalid_settings",
        )
        .await;
    }
    // Too many units.
    err(
        submit(
            &c,
            url,
            json!({"scene": SCENE, "settings": {"width": 1024, "height": 1024, "tile": 1, "spp": 4, "samples_per_pass": 1}}),
        )
        .await,
        422,
        "invalid_settings",
    )
    .await;
    // Scene too large.
    let huge = format!("{SCENE}{}", "# padding\n".repeat(1000));
    err(
        submit(&c, url, json!({"scene": huge})).await,
        413,
        "too_large",
    )
    .await;
    // A body past the transport limit is refused before it is parsed.
    let r = c
        .post(format!("{url}/v1/jobs"))
        .header("content-type", "application/json")
        .body(vec![b' '; 200_000])
        .send()
        .await
        .expect("send");
    err(r, 413, "too_large").await;
    let r = c
        .get(format!("{url}/v1/jobs/nope/image"))
        .send()
        .await
        .expect("send");
    err(r, 404, "not_found").await;
    // Malformed bodies.
    let r = c
        .post(format!("{url}/v1/jobs"))
        .header("content-type", "application/json")
        .body("{not json")
        .send()
        .await
        .expect("send");
    err(r, 400, "bad_request").await;
    err(submit(&c, url, json!([1, 2])).await, 400, "bad_request").await;
    err(
        submit(&c, url, json!({"settings": {}})).await,
        400,
        "bad_request",
    )
    .await;
    let b = err(
        submit(&c, url, json!({"scene": SCENE, "extra": [0, 0, 0]})).await,
        400,
        "bad_request",
    )
    .await;
    assert!(b.detail.contains("extra"), "{b:?}");
    // A key said twice: which one was meant is the client's to say (a
    // generic JSON tree kept the last).
    let text = json!(SCENE).to_string();
    let twice = format!(r#"{{"scene": {text}, "scene": {text}}}"#);
    let r = c
        .post(format!("{url}/v1/jobs"))
        .header("content-type", "application/json")
        .body(twice)
        .send()
        .await
        .expect("send");
    let b = err(r, 400, "bad_request").await;
    assert!(b.detail.contains("duplicate field"), "{b:?}");
    err(
        submit(&c, url, json!({"scene": SCENE, "priority": "high"})).await,
        400,
        "bad_request",
    )
    .await;
    for not_json in ["text/plain", "notjson", "application/jsonx", "text/json+x"] {
        let r = c
            .post(format!("{url}/v1/jobs"))
            .header("content-type", not_json)
            .body(json!({"scene": SCENE}).to_string())
            .send()
            .await
            .expect("send");
        err(r, 415, "unsupported_media_type").await;
    }
    // A content coding would be read as if plain: refused, not parsed,
    // however it is listed.
    for codings in [&["gzip"][..], &["identity, gzip"], &["identity", "br"]] {
        let mut rb = c
            .post(format!("{url}/v1/jobs"))
            .header("content-type", "application/json");
        for coding in codings {
            rb = rb.header("content-encoding", *coding);
        }
        let r = rb
            .body(json!({"scene": SCENE}).to_string())
            .send()
            .await
            .expect("send");
        err(r, 415, "unsupported_media_type").await;
    }
    // Settings by position from an array, as serde would take them: refused.
    for settings in [json!([8, 8, 2]), json!([])] {
        let r = submit(&c, url, json!({"scene": SCENE, "settings": settings})).await;
        err(r, 422, "invalid_settings").await;
    }
    // What a client sent is quoted, at most 64 characters of it.
    let long = "a".repeat(5000);
    for path in [
        format!("/v1/jobs/{long}"),
        format!("/v1/worker/scenes/{long}"),
    ] {
        let r = c.get(format!("{url}{path}")).send().await.expect("send");
        assert_eq!(r.status(), 404);
        let b: ErrorBody = r.json().await.expect("error body");
        assert!(b.detail.len() < 200, "{}", b.detail.len());
    }
    for json_type in [
        "application/json; charset=utf-8",
        "Application/JSON",
        "application/vnd.x+json",
    ] {
        let r = c
            .post(format!("{url}/v1/jobs"))
            .header("content-type", json_type)
            .body(json!({"scene": SCENE, "settings": small()}).to_string())
            .send()
            .await
            .expect("send");
        assert_eq!(r.status(), 201, "{json_type}");
    }
    // A path segment that is not UTF-8 is answered in JSON like any error.
    for path in [
        "/v1/jobs/%ff",
        "/v1/jobs/%ff/image",
        "/v1/worker/leases/%ff/heartbeat",
    ] {
        let r = if path.ends_with("heartbeat") {
            c.post(format!("{url}{path}")).send().await
        } else {
            c.get(format!("{url}{path}")).send().await
        }
        .expect("send");
        err(r, 400, "bad_request").await;
    }
    // Unknown job, bad image format.
    let r = c
        .get(format!("{url}/v1/jobs/nope"))
        .send()
        .await
        .expect("send");
    err(r, 404, "not_found").await;
    let r = c
        .delete(format!("{url}/v1/jobs/nope"))
        .send()
        .await
        .expect("send");
    err(r, 404, "not_found").await;
    let r = c
        .get(format!("{url}/v1/jobs/nope/events"))
        .send()
        .await
        .expect("send");
    err(r, 404, "not_found").await;
    let j = submit_ok(&c, url, &small(), 0).await;
    let r = c
        .get(format!("{url}/v1/jobs/{}/image?format=gif", j.id))
        .send()
        .await
        .expect("send");
    err(r, 400, "bad_request").await;
    // Worker side: malformed and unknown.
    let r = c
        .post(format!("{url}/v1/worker/lease"))
        .json(&json!({"worker": 1}))
        .send()
        .await
        .expect("send");
    err(r, 400, "bad_request").await;
    // A worker id this coordinator did not make, and one of another farm.
    let other = Server::start(|_| {}).await;
    let foreign = register(&c, &other.url).await.worker_id;
    other.stop().await;
    for id in ["w_made_up", foreign.as_str()] {
        for (path, body) in [
            ("lease", json!({"worker_id": id})),
            ("leases", json!({"worker_id": id, "max": 2})),
        ] {
            let r = c
                .post(format!("{url}/v1/worker/{path}"))
                .json(&body)
                .send()
                .await
                .expect("send");
            err(r, 404, "unknown_worker").await;
        }
    }
    let r = c
        .post(format!("{url}/v1/worker/leases/nope/heartbeat"))
        .send()
        .await
        .expect("send");
    err(r, 404, "unknown_lease").await;
    err(
        put_result(&c, url, "nope", vec![1, 2, 3]).await,
        404,
        "unknown_lease",
    )
    .await;
    let r = c
        .delete(format!("{url}/v1/worker/leases/nope"))
        .send()
        .await
        .expect("send");
    err(r, 404, "unknown_lease").await;
    let r = c
        .post(format!("{url}/v1/worker/leases/nope/failure"))
        .json(&json!({"error": "x"}))
        .send()
        .await
        .expect("send");
    err(r, 404, "unknown_lease").await;
    let r = c
        .get(format!("{url}/v1/worker/scenes/0000"))
        .send()
        .await
        .expect("send");
    err(r, 404, "not_found").await;
    // None of that touched the accepted job.
    let after = job(&c, url, &j.id).await;
    assert_eq!(after.state, JobState::Queued);
    s.stop().await;
}

/// A scene is fetched by hash while a job of it runs (the copy the jobs
/// share), and after the job ended (from the store), the same bytes.
#[tokio::test]
async fn a_scene_is_served_while_and_after_its_job_runs() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let w = register(&c, &s.url).await;
    let l = lease(&c, &s.url, &w.worker_id).await.expect("unit");
    let fetch = || async {
        let r = c
            .get(format!("{}/v1/worker/scenes/{}", s.url, l.scene_hash))
            .send()
            .await
            .expect("send");
        assert_eq!(r.status(), 200);
        r.bytes().await.expect("bytes")
    };
    let live = fetch().await;
    assert_eq!(portalfarm::farm::scene_io::hash_bytes(&live), l.scene_hash);
    let r = c
        .delete(format!("{}/v1/jobs/{}", s.url, j.id))
        .send()
        .await
        .expect("send");
    assert!(r.status().is_success(), "{}", r.status());
    assert_eq!(fetch().await, live);
    s.stop().await;
}

#[tokio::test]
async fn worker_protocol_results_fencing_and_image() {
    // Lenient failure limits: this test sends several bad results.
    let s = Server::start(lenient_failures).await;
    let c = http();
    let url = &s.url;
    let o = small();
    let j = submit_ok(&c, url, &o, 0).await;
    let w = register(&c, url).await;
    let l = lease(&c, url, &w.worker_id).await.expect("a unit");
    assert_eq!(l.job_id, j.id);
    assert_eq!(l.unit, 0);
    assert_eq!(l.rect, Rect::new(0, 0, 8, 8));
    assert_eq!((l.samples.start, l.samples.end), (0, 2));
    assert_eq!(l.scene_hash, j.scene_hash);
    assert_eq!(job(&c, url, &j.id).await.state, JobState::Running);
    let scene = scene_for(&c, url, &l.scene_hash).await;

    let hb: HeartbeatReply = c
        .post(format!("{url}/v1/worker/leases/{}/heartbeat", l.lease_id))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("hb");
    assert!(!hb.cancel);
    assert!(hb.deadline_ms >= l.deadline_ms);

    // Wrong content type, wrong rectangle, truncated, wrong sample count:
    // all refused, and none alters the image.
    let good = render_unit(&scene, &l);
    let r = c
        .put(format!("{url}/v1/worker/leases/{}/result", l.lease_id))
        .header("content-type", "application/json")
        .body(good.clone())
        .send()
        .await
        .expect("send");
    err(r, 415, "unsupported_media_type").await;
    let other = render_tile(&scene, &l.settings, Rect::new(8, 0, 16, 8), 0..2).encode();
    err(
        put_result(&c, url, &l.lease_id, other).await,
        422,
        "bad_result",
    )
    .await;
    // The bad result returned the unit to the queue; lease it again.
    let l2 = lease(&c, url, &w.worker_id).await.expect("requeued unit");
    assert_eq!(l2.unit, 0);
    err(
        put_result(&c, url, &l2.lease_id, good[..good.len() - 1].to_vec()).await,
        422,
        "bad_result",
    )
    .await;
    let l3 = lease(&c, url, &w.worker_id).await.expect("requeued unit");
    assert_eq!(l3.unit, 0);
    let three_samples = render_tile(&scene, &l.settings, l.rect, 0..3).encode();
    err(
        put_result(&c, url, &l3.lease_id, three_samples).await,
        422,
        "bad_result",
    )
    .await;
    let img = image_pfm(&c, url, &j.id).await;
    let empty = pfm(&portalfarm::render::Film::new(24, 16));
    assert_eq!(
        img.as_slice(),
        empty.as_slice(),
        "bad results changed the image"
    );
    let w2 = register(&c, url).await;
    let l4 = lease(&c, url, &w2.worker_id).await.expect("unit");
    assert_eq!(l4.unit, 0);
    // Late result on the first (dead) lease of an open unit is accepted.
    let r: ResultReply = put_result(&c, url, &l.lease_id, good.clone())
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(r.status, ResultStatus::Accepted);
    // The unit is complete: the current holder's result is a duplicate.
    let r: ResultReply = put_result(&c, url, &l4.lease_id, good.clone())
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(r.status, ResultStatus::Duplicate);
    let hb: HeartbeatReply = c
        .post(format!("{url}/v1/worker/leases/{}/heartbeat", l4.lease_id))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("hb");
    assert!(hb.cancel, "unit done elsewhere");
    let j1 = job(&c, url, &j.id).await;
    assert_eq!(j1.progress.units_done, 1);
    assert_eq!(j1.progress.samples_done, 64 * 2);

    // The running image: unit 0 in place, the rest transparent.
    let png = c
        .get(format!("{url}/v1/jobs/{}/image", j.id))
        .send()
        .await
        .expect("send");
    assert_eq!(png.headers()["content-type"], "image/png");
    let png = png.bytes().await.expect("bytes");
    let decoded = image::load_from_memory(&png).expect("png").to_rgba8();
    assert_eq!(decoded.dimensions(), (24, 16));
    assert_eq!(decoded.get_pixel(0, 0)[3], 255);
    assert_eq!(decoded.get_pixel(23, 15)[3], 0);
    let exr = c
        .get(format!("{url}/v1/jobs/{}/image?format=exr", j.id))
        .send()
        .await
        .expect("send");
    assert_eq!(exr.status(), 200);
    assert!(!exr.bytes().await.expect("bytes").is_empty());

    // Finish the job by hand (w2), releasing one lease on the way.
    let l5 = lease(&c, url, &w2.worker_id).await.expect("unit");
    let r = c
        .delete(format!("{url}/v1/worker/leases/{}", l5.lease_id))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 204);
    while let Some(l) = lease(&c, url, &w2.worker_id).await {
        let r: ResultReply = put_result(&c, url, &l.lease_id, render_unit(&scene, &l))
            .await
            .json()
            .await
            .expect("reply");
        assert_eq!(r.status, ResultStatus::Accepted);
    }
    let done = job(&c, url, &j.id).await;
    assert_eq!(done.state, JobState::Completed);
    assert_eq!(done.progress.units_done, 12);
    assert_eq!(done.progress.fraction, 1.0);
    let img = image_pfm(&c, url, &j.id).await;
    let (_, film) = local_render(SCENE, &o);
    assert_eq!(
        img.as_slice(),
        pfm(&film).as_slice(),
        "farm image == local render"
    );
    s.stop().await;
}

#[tokio::test]
async fn lease_expiry_requeues_and_late_result_lands() {
    let s = Server::start(|c| {
        c.sched.lease = Duration::from_millis(1000);
        c.poll_wait = Duration::from_millis(50);
    })
    .await;
    let c = http();
    let url = &s.url;
    let o = SettingsOverrides {
        tile: Some(64),
        spp: Some(2),
        samples_per_pass: Some(2),
        ..small()
    };
    let j = submit_ok(&c, url, &o, 0).await;
    assert_eq!(j.progress.units_total, 1);
    let w = register(&c, url).await;
    let l1 = lease(&c, url, &w.worker_id).await.expect("unit");
    // Nothing left while it is leased.
    assert!(lease(&c, url, &w.worker_id).await.is_none());
    farm_support::wait_for_expiries(&c, url, 1).await;
    let w2 = register(&c, url).await;
    let l2 = lease(&c, url, &w2.worker_id)
        .await
        .expect("expired unit back in the queue");
    assert_eq!(l2.unit, l1.unit);
    assert_ne!(l2.lease_id, l1.lease_id);
    // The expired lease's heartbeat is told to stop (someone else has it).
    let hb: HeartbeatReply = c
        .post(format!("{url}/v1/worker/leases/{}/heartbeat", l1.lease_id))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("hb");
    assert!(hb.cancel);
    let scene = scene_for(&c, url, &l1.scene_hash).await;
    let body = render_unit(&scene, &l1);
    let r: ResultReply = put_result(&c, url, &l1.lease_id, body.clone())
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(
        r.status,
        ResultStatus::Accepted,
        "late result of an open unit"
    );
    let r: ResultReply = put_result(&c, url, &l2.lease_id, body)
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(r.status, ResultStatus::Duplicate);
    assert_eq!(job(&c, url, &j.id).await.state, JobState::Completed);
    s.stop().await;
}

#[tokio::test]
async fn priority_then_age_orders_leases() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let low = submit_ok(&c, url, &small(), 0).await;
    let old_high = submit_ok(&c, url, &small(), 5).await;
    let new_high = submit_ok(&c, url, &small(), 5).await;
    let w = register(&c, url).await;
    let l = lease(&c, url, &w.worker_id).await.expect("unit");
    assert_eq!(l.job_id, old_high.id, "highest priority, then oldest");
    c.delete(format!("{url}/v1/jobs/{}", old_high.id))
        .send()
        .await
        .expect("send");
    let l = lease(&c, url, &w.worker_id).await.expect("unit");
    assert_eq!(l.job_id, new_high.id);
    c.delete(format!("{url}/v1/jobs/{}", new_high.id))
        .send()
        .await
        .expect("send");
    let l = lease(&c, url, &w.worker_id).await.expect("unit");
    assert_eq!(l.job_id, low.id);
    s.stop().await;
}

#[tokio::test]
async fn idempotent_submit() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let body = json!({"scene": SCENE, "settings": small()});
    let post = |key: &'static str, body: serde_json::Value| {
        let c = c.clone();
        let url = url.clone();
        async move {
            c.post(format!("{url}/v1/jobs"))
                .header("idempotency-key", key)
                .json(&body)
                .send()
                .await
                .expect("send")
        }
    };
    let r1 = post("k1", body.clone()).await;
    assert_eq!(r1.status(), 201);
    let j1: Job = r1.json().await.expect("job");
    let r2 = post("k1", body.clone()).await;
    assert_eq!(r2.status(), 200);
    let j2: Job = r2.json().await.expect("job");
    assert_eq!(j1.id, j2.id);
    let other = json!({"scene": SCENE, "settings": {"spp": 2}});
    err(post("k1", other).await, 409, "conflict").await;
    // A key is one header of visible ASCII.
    for key in ["a b", "tab\tkey", ""] {
        err(post2(&c, url, key, &body).await, 400, "bad_request").await;
    }
    let r = c
        .post(format!("{url}/v1/jobs"))
        .header("idempotency-key", "k1")
        .header("idempotency-key", "k2")
        .json(&body)
        .send()
        .await
        .expect("send");
    err(r, 400, "bad_request").await;
    let list = list(&c, &format!("{url}/v1/jobs")).await;
    assert_eq!(list.jobs.len(), 1);
    // The key survives a restart.
    let dir = s.stop().await;
    let s = Server::start_in(dir, |_| {}).await;
    let r3 = post2(&c, &s.url, "k1", &body).await;
    assert_eq!(r3.status(), 200);
    let j3: Job = r3.json().await.expect("job");
    assert_eq!(j3.id, j1.id);
    s.stop().await;
}

/// A store whose last job has seq `i64::MAX` (edited by hand) cannot number
/// another: the next submission is refused (503) and stores nothing, where
/// it was once accepted with a seq the store keeps as negative, and a job
/// with a negative seq is skipped at load: accepted, then lost.
#[tokio::test]
async fn a_submission_past_the_last_sequence_number_is_refused_not_lost() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let body = json!({"scene": SCENE, "settings": small()});
    let r = post2(&c, &s.url, "first", &body).await;
    assert_eq!(r.status(), 201);
    let first: Job = r.json().await.expect("job");
    let dir = s.stop().await;
    let db = dir.path().join("farm.sqlite3");
    rusqlite::Connection::open(&db)
        .and_then(|db| db.execute("UPDATE jobs SET seq = ?1", [i64::MAX]))
        .expect("edit the store");

    let s = Server::start_in(dir, |_| {}).await;
    err(post2(&c, &s.url, "second", &body).await, 503, "unavailable").await;
    let jobs = list(&c, &format!("{}/v1/jobs", s.url)).await.jobs;
    let ids: Vec<_> = jobs.iter().map(|j| j.id.as_str()).collect();
    assert_eq!(ids, [first.id.as_str()]);
    let dir = s.stop().await;
    let s = Server::start_in(dir, |_| {}).await;
    let jobs = list(&c, &format!("{}/v1/jobs", s.url)).await.jobs;
    assert_eq!(jobs.len(), 1, "{jobs:?}");
    s.stop().await;
}

/// Retries of one submission racing each other get one job: a 201 for
/// one of them, a 200 with the same job for the others (the loser of the
/// race to the store once answered 503).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn racing_retries_with_one_key_get_one_job() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let body = json!({"scene": SCENE, "settings": small()});
    for k in 0..16 {
        let key = format!("race-{k}");
        let tries: Vec<_> = (0..8)
            .map(|_| {
                let (c, url, key, body) = (c.clone(), s.url.clone(), key.clone(), body.clone());
                tokio::spawn(async move { post2(&c, &url, &key, &body).await })
            })
            .collect();
        let mut ids = Vec::new();
        let mut created = 0;
        for t in tries {
            let r = t.await.expect("join");
            match r.status().as_u16() {
                201 => created += 1,
                200 => {}
                other => panic!("{key}: {other} {:?}", r.text().await),
            }
            ids.push(r.json::<Job>().await.expect("job").id);
        }
        assert_eq!(created, 1, "{key}");
        assert!(ids.windows(2).all(|w| w[0] == w[1]), "{key}: {ids:?}");
    }
    s.stop().await;
}

async fn post2(c: &reqwest::Client, url: &str, key: &str, body: &serde_json::Value) -> R {
    c.post(format!("{url}/v1/jobs"))
        .header("idempotency-key", key)
        .json(body)
        .send()
        .await
        .expect("send")
}

#[tokio::test]
async fn cancel_is_idempotent_and_stops_workers() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let j = submit_ok(&c, url, &small(), 0).await;
    let w = register(&c, url).await;
    let l = lease(&c, url, &w.worker_id).await.expect("unit");
    let scene = scene_for(&c, url, &l.scene_hash).await;
    let r = c
        .delete(format!("{url}/v1/jobs/{}", j.id))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    let v: Job = r.json().await.expect("job");
    assert_eq!(v.state, JobState::Canceled);
    let r = c
        .delete(format!("{url}/v1/jobs/{}", j.id))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    let v2: Job = r.json().await.expect("job");
    assert_eq!(v2.state, JobState::Canceled);
    assert_eq!(v2.timings.finished_ms, v.timings.finished_ms);
    let hb: HeartbeatReply = c
        .post(format!("{url}/v1/worker/leases/{}/heartbeat", l.lease_id))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("hb");
    assert!(hb.cancel);
    let r: ResultReply = put_result(&c, url, &l.lease_id, render_unit(&scene, &l))
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(r.status, ResultStatus::Discarded);
    assert!(lease(&c, url, &w.worker_id).await.is_none(), "no work left");
    // The image of a canceled job is still served (empty here).
    let r = c
        .get(format!("{url}/v1/jobs/{}/image", j.id))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    s.stop().await;
}

/// A canceled job's unit stops rendering within a heartbeat: the worker's
/// only render thread is free for the next job long before the canceled
/// unit (one 128x128 tile at 65 536 spp, minutes of work) could have ended.
#[tokio::test]
async fn a_canceled_unit_stops_rendering() {
    let s = Server::start(|c| c.sched.lease = Duration::from_millis(600)).await;
    let c = http();
    let url = &s.url;
    let long = SettingsOverrides {
        width: Some(128),
        height: Some(128),
        tile: Some(128),
        spp: Some(1 << 16),
        samples_per_pass: Some(1 << 16),
        ..Default::default()
    };
    let j = submit_ok(&c, url, &long, 0).await;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let workers = farm_support::spawn_workers(url, 1, "w", &stop_rx);
    let t0 = std::time::Instant::now();
    while job(&c, url, &j.id).await.state != JobState::Running {
        assert!(t0.elapsed() < Duration::from_secs(20), "never leased");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let r = c
        .delete(format!("{url}/v1/jobs/{}", j.id))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    let next = submit_ok(&c, url, &small(), 0).await;
    let t0 = std::time::Instant::now();
    while !job(&c, url, &next.id).await.state.is_terminal() {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "the worker is still rendering the canceled unit"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(job(&c, url, &next.id).await.state, JobState::Completed);
    let _ = stop_tx.send(true);
    for h in workers {
        h.await.expect("join").expect("worker ok");
    }
    s.stop().await;
}

/// A worker rendering through a restart of its coordinator with a shorter
/// `--lease-ms` heartbeats at the new lease's pace, which each heartbeat's
/// answer gives: its lease, resumed by the first beat, never expires.
#[tokio::test]
async fn heartbeats_follow_a_lease_shortened_by_a_restart() {
    let lease = |ms: u64| {
        move |c: &mut portalfarm::farm::coordinator::CoordinatorConfig| {
            c.sched.lease = Duration::from_millis(ms);
        }
    };
    let s = Server::start(lease(6000)).await;
    let c = http();
    let long = SettingsOverrides {
        width: Some(128),
        height: Some(128),
        tile: Some(128),
        spp: Some(1 << 16),
        samples_per_pass: Some(1 << 16),
        ..Default::default()
    };
    let j = submit_ok(&c, &s.url, &long, 0).await;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let workers = farm_support::spawn_workers(&s.url, 1, "w", &stop_rx);
    let t0 = std::time::Instant::now();
    while job(&c, &s.url, &j.id).await.state != JobState::Running {
        assert!(t0.elapsed() < Duration::from_secs(20), "never leased");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let addr = s.addr;
    let dir = s.stop().await;
    // (1.5 s: a beat every 500 ms, against the old pace's 2 s, with a
    // second's room for a beat late on a loaded machine while the render
    // takes the cores; 900 ms left 600 ms.)
    let s = Server::start_at(addr, dir, lease(1500)).await;
    // The old pace (2 s) brings the first beat, which resumes the lease;
    // then 3 s of beats every 500 ms, or an expiry at the old pace.
    let expired = || async {
        let text = c
            .get(format!("{}/metrics", s.url))
            .send()
            .await
            .expect("send")
            .text()
            .await
            .expect("text");
        text.lines()
            .find_map(|l| l.strip_prefix("portalfarm_units_total{event=\"expired\"} "))
            .and_then(|n| n.parse::<u64>().ok())
            .expect("the expired counter")
    };
    tokio::time::sleep(Duration::from_secs(5)).await;
    assert_eq!(expired().await, 0, "a live worker's lease expired");
    assert_eq!(job(&c, &s.url, &j.id).await.state, JobState::Running);
    c.delete(format!("{}/v1/jobs/{}", s.url, j.id))
        .send()
        .await
        .expect("cancel");
    let _ = stop_tx.send(true);
    for h in workers {
        h.await.expect("join").expect("worker ok");
    }
    s.stop().await;
}

/// A client that gives up after 50 ms.
fn hasty_client() -> reqwest::Client {
    portalfarm::farm::tls::client_builder(None)
        .expect("client")
        .timeout(Duration::from_millis(50))
        .build()
        .expect("client")
}

/// A connection holding `s`'s store locked for writing until it rolls back.
fn lock_store(s: &Server) -> rusqlite::Connection {
    let lock = rusqlite::Connection::open(s.dir.path().join("farm.sqlite3")).expect("db");
    lock.execute_batch("BEGIN EXCLUSIVE").expect("write lock");
    lock
}

/// A job whose film is big enough (2048x2048, 268 MB to store) that
/// encoding it takes a while, with one unit merged so that it has a film,
/// and a client that gives up on its DELETE after 50 ms, while the store
/// is locked (so the end cannot be written in time, on any machine: a
/// DELETE answered in time tested no hang-up, and the callers passed with
/// the write back in the request). Returns the job and the worker.
async fn cancel_a_big_job_and_hang_up(c: &reqwest::Client, s: &Server) -> (Job, Registered) {
    let o = SettingsOverrides {
        width: Some(2048),
        height: Some(2048),
        spp: Some(1),
        ..Default::default()
    };
    let j = submit_ok(c, &s.url, &o, 0).await;
    let w = register(c, &s.url).await;
    let l = lease(c, &s.url, &w.worker_id).await.expect("unit");
    let sc = scene_for(c, &s.url, &l.scene_hash).await;
    put_result(c, &s.url, &l.lease_id, render_unit(&sc, &l)).await;
    let (hasty, lock) = (hasty_client(), lock_store(s));
    let r = hasty
        .delete(format!("{}/v1/jobs/{}", s.url, j.id))
        .send()
        .await;
    lock.execute_batch("ROLLBACK").expect("unlock");
    assert!(
        r.as_ref().is_err_and(|e| e.is_timeout()),
        "the DELETE was answered while its end could not be stored: {r:?}"
    );
    (j, w)
}

/// A result whose worker hangs up while it is stored (the store locked,
/// the client giving up after 50 ms) is still merged once the write lands.
/// The merge ran in the request's own future, which the hang-up dropped:
/// the result was durable but not merged, its lease live, to be charged
/// as a failure and rendered again when the worker gave up on it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_whose_worker_hung_up_is_merged() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let w = register(&c, &s.url).await;
    let l = lease(&c, &s.url, &w.worker_id).await.expect("unit");
    let sc = scene_for(&c, &s.url, &l.scene_hash).await;
    let body = render_unit(&sc, &l);
    let (hasty, lock) = (hasty_client(), lock_store(&s));
    let r = hasty
        .put(format!("{}/v1/worker/leases/{}/result", s.url, l.lease_id))
        .header("content-type", "application/octet-stream")
        .body(body.clone())
        .send()
        .await;
    lock.execute_batch("ROLLBACK").expect("unlock");
    assert!(
        r.as_ref().is_err_and(|e| e.is_timeout()),
        "the result was answered while the store was locked: {r:?}"
    );
    let t0 = std::time::Instant::now();
    while job(&c, &s.url, &j.id).await.progress.units_done < 1 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the stored result was never merged"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Its lease is done with: the worker's retry is a duplicate.
    let again: ResultReply = put_result(&c, &s.url, &l.lease_id, body)
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(again.status, ResultStatus::Duplicate);
    s.stop().await;
}

/// A cancel whose client hangs up before the answer (here: at once) is
/// still made durable: the job does not come back after a restart. The
/// final write (the film as bytes, then SQLite) once ran in the request's
/// own future, which the disconnect dropped half-way.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_cancel_whose_client_hung_up_survives_a_restart() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let (j, w) = cancel_a_big_job_and_hang_up(&c, &s).await;
    let t0 = std::time::Instant::now();
    while job(&c, &s.url, &j.id).await.state != JobState::Canceled {
        assert!(t0.elapsed() < Duration::from_secs(20), "never canceled");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(job(&c, &s.url, &j.id).await.state, JobState::Canceled);
    // Give the write its time (it no longer depends on the request).
    let t0 = std::time::Instant::now();
    let db = s.dir.path().join("farm.sqlite3");
    loop {
        let stored = stored_state(&db, &j.id);
        if stored.as_deref() == Some("canceled") {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "never stored: {stored:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let dir = s.stop().await;
    let s = Server::start_in(dir, |_| {}).await;
    assert_eq!(job(&c, &s.url, &j.id).await.state, JobState::Canceled);
    assert!(
        lease(&c, &s.url, &w.worker_id).await.is_none(),
        "nothing to lease"
    );
    s.stop().await;
}

/// The retry of that DELETE, while the first one's write still runs, is
/// answered "canceled" only once the store says so: it used to answer at
/// once, and a crash then brought the acknowledged cancel back as a queued
/// job.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_repeated_cancel_answers_once_the_end_is_stored() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let (j, _) = cancel_a_big_job_and_hang_up(&c, &s).await;
    let r = c
        .delete(format!("{}/v1/jobs/{}", s.url, j.id))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    let view: Job = r.json().await.expect("job");
    assert_eq!(view.state, JobState::Canceled);
    let db = s.dir.path().join("farm.sqlite3");
    assert_eq!(stored_state(&db, &j.id).as_deref(), Some("canceled"));
    s.stop().await;
}

#[tokio::test]
async fn failing_units_fail_the_job_and_block_the_worker() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let j = submit_ok(&c, url, &small(), 0).await;
    let fail = |id: String| {
        let c = c.clone();
        let url = url.clone();
        async move {
            let r = c
                .post(format!("{url}/v1/worker/leases/{id}/failure"))
                .json(&json!({"error": "boom"}))
                .send()
                .await
                .expect("send");
            assert_eq!(r.status(), 204);
        }
    };
    let w1 = register(&c, url).await;
    let w2 = register(&c, url).await;
    let w3 = register(&c, url).await;
    let first = lease(&c, url, &w1.worker_id).await.expect("unit");
    assert_eq!(first.unit, 0);
    fail(first.lease_id).await;
    let second = lease(&c, url, &w1.worker_id).await.expect("unit");
    assert_eq!(
        second.unit, 1,
        "not the unit it failed, while others may take it"
    );
    fail(second.lease_id).await;
    assert!(
        lease(&c, url, &w1.worker_id).await.is_none(),
        "a worker failing a job twice is kept off it while another can take it"
    );
    // Unit 0's second and third failures, on two other workers.
    for w in [&w2, &w3] {
        let l = lease(&c, url, &w.worker_id).await.expect("unit");
        assert_eq!(l.unit, 0);
        fail(l.lease_id).await;
    }
    let done = job(&c, url, &j.id).await;
    assert_eq!(done.state, JobState::Failed);
    assert!(
        done.error.as_deref().is_some_and(|e| e.contains("boom")),
        "{done:?}"
    );
    s.stop().await;
}

#[tokio::test]
/// Which token opens which endpoint is tested in `observability`
/// (`each_token_opens_only_its_own_endpoints`); here, the setups a
/// coordinator refuses to start with.
async fn coordinator_refuses_unsafe_token_setups() {
    // Off loopback without tokens: refuse to start.
    let dir = tempfile::tempdir().expect("tempdir");
    let listener = tokio::net::TcpListener::bind("0.0.0.0:0")
        .await
        .expect("bind");
    let r = portalfarm::farm::coordinator::run(
        listener,
        async {},
        portalfarm::farm::coordinator::CoordinatorConfig::new(dir.path()),
    )
    .await;
    assert!(r.is_err());
    // One token without the other, even on loopback: refused (the other
    // API would be open to every local user).
    for (client, worker) in [(Some("c"), None), (None, Some("w"))] {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let mut cfg = portalfarm::farm::coordinator::CoordinatorConfig::new(dir.path());
        cfg.client_token = client.map(String::from);
        cfg.worker_token = worker.map(String::from);
        let r = portalfarm::farm::coordinator::run(listener, async {}, cfg).await;
        let e = r.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("give both"), "{client:?} {worker:?}: {e}");
    }
    // Same token for both roles: refused.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let mut cfg = portalfarm::farm::coordinator::CoordinatorConfig::new(dir.path());
    cfg.client_token = Some("same".into());
    cfg.worker_token = Some("same".into());
    assert!(
        portalfarm::farm::coordinator::run(listener, async {}, cfg)
            .await
            .is_err()
    );
    // Tokens HTTP cannot carry: a client sending the same text would get
    // 401 (headers are trimmed) or could not send it at all. Each is
    // refused naming its flag, and the token itself is not echoed.
    for (client, worker, flag) in [
        ("hunter2\n", "w", "--token"),
        ("c", "hunter2 ", "--worker-token"),
        // The examples' placeholders (docker/.env.example, the Secret's).
        ("replace-me-client-token", "w", "--token"),
        ("c", "REPLACE-ME-worker-token", "--worker-token"),
        (" ", "w", "--token"),
        ("c", "", "--worker-token"),
        ("c", "h\u{fc}nter2", "--worker-token"),
    ] {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let mut cfg = portalfarm::farm::coordinator::CoordinatorConfig::new(dir.path());
        cfg.client_token = Some(client.into());
        cfg.worker_token = Some(worker.into());
        let r = portalfarm::farm::coordinator::run(listener, async {}, cfg).await;
        let e = r.err().map(|e| e.to_string()).unwrap_or_default();
        assert!(
            e.contains(&format!("{flag} (")),
            "{client:?} {worker:?}: {e}"
        );
        assert!(!e.contains("hunter2") && !e.contains("nter2"), "{e}");
    }
    // Printable ASCII of every kind is a token.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let mut cfg = portalfarm::farm::coordinator::CoordinatorConfig::new(dir.path());
    cfg.client_token = Some("a-Z_0.9~+/=!".into());
    cfg.worker_token = Some("w".into());
    portalfarm::farm::coordinator::run(listener, async {}, cfg)
        .await
        .expect("printable tokens are taken");
}

#[tokio::test]
async fn events_stream_state_units_and_progress() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let o = SettingsOverrides {
        tile: Some(64),
        spp: Some(2),
        samples_per_pass: Some(1),
        ..small()
    };
    let j = submit_ok(&c, url, &o, 0).await;
    let mut events = c
        .get(format!("{url}/v1/jobs/{}/events", j.id))
        .send()
        .await
        .expect("send");
    assert_eq!(events.status(), 200);
    let w = register(&c, url).await;
    let mut scene = None;
    while let Some(l) = lease(&c, url, &w.worker_id).await {
        let sc = match &scene {
            Some(s) => s,
            None => scene.insert(scene_for(&c, url, &l.scene_hash).await),
        };
        put_result(&c, url, &l.lease_id, render_unit(sc, &l)).await;
    }
    let mut text = String::new();
    // The stream ends after the terminal state.
    while let Some(chunk) = tokio::time::timeout(Duration::from_secs(10), events.chunk())
        .await
        .expect("events in time")
        .expect("chunk")
    {
        text.push_str(&String::from_utf8_lossy(&chunk));
    }
    let names: Vec<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("event: "))
        .collect();
    assert_eq!(names.first(), Some(&"state"), "{text}");
    assert_eq!(names.iter().filter(|n| **n == "unit").count(), 2, "{text}");
    assert!(names.contains(&"progress"));
    assert!(text.contains("\"state\":\"running\""));
    assert!(text.contains("\"state\":\"completed\""));
    assert!(text.contains("\"rect\":{\"x0\":0,\"y0\":0,\"x1\":24,\"y1\":16}"));
    s.stop().await;
}

/// A job with a unit leased and none done when the coordinator stops is
/// running after the restart, its start time kept: it read as queued while
/// its render time went on counting. A job never leased stays queued.
#[tokio::test]
async fn a_started_job_is_running_after_a_restart() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let o = small();
    let started = submit_ok(&c, &s.url, &o, 1).await;
    let waiting = submit_ok(&c, &s.url, &o, 0).await;
    let w = register(&c, &s.url).await;
    let l = lease(&c, &s.url, &w.worker_id).await.expect("unit");
    assert_eq!(l.job_id, started.id, "the higher priority first");
    let before = job(&c, &s.url, &started.id).await;
    assert_eq!(before.state, JobState::Running);
    let dir = s.stop().await;
    let s = Server::start_in(dir, |_| {}).await;
    let after = job(&c, &s.url, &started.id).await;
    assert_eq!(after.state, JobState::Running);
    assert_eq!(after.progress.units_done, 0);
    assert_eq!(after.timings.started_ms, before.timings.started_ms);
    let queued = job(&c, &s.url, &waiting.id).await;
    assert_eq!(queued.state, JobState::Queued);
    assert_eq!(queued.timings.started_ms, None);
    s.stop().await;
}

#[tokio::test]
async fn restart_keeps_jobs_and_completed_units() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let o = small();
    let j = submit_ok(&c, &s.url, &o, 0).await;
    let w = register(&c, &s.url).await;
    let mut scene = None;
    for _ in 0..5 {
        let l = lease(&c, &s.url, &w.worker_id).await.expect("unit");
        let sc = match &scene {
            Some(s) => s,
            None => scene.insert(scene_for(&c, &s.url, &l.scene_hash).await),
        };
        put_result(&c, &s.url, &l.lease_id, render_unit(sc, &l)).await;
    }
    // One more leased but unfinished when the server stops: the lease id
    // still names its unit after the restart (it is signed with the data
    // folder's key), so its result is judged, and lands, as a late one.
    let pending = lease(&c, &s.url, &w.worker_id).await.expect("unit");
    let dir = s.stop().await;
    let s = Server::start_in(dir, |_| {}).await;
    let url = &s.url;
    let back = job(&c, url, &j.id).await;
    assert_eq!(back.progress.units_done, 5);
    assert!(!back.state.is_terminal());
    let r = put_result(&c, url, &pending.lease_id, vec![0; 8]).await;
    err(r, 422, "bad_result").await;
    let sc = scene.expect("scene");
    let r: ResultReply = put_result(&c, url, &pending.lease_id, render_unit(&sc, &pending))
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(r.status, ResultStatus::Accepted);
    assert_eq!(job(&c, url, &j.id).await.progress.units_done, 6);
    // An id altered to name another unit is nobody's.
    let forged = pending.lease_id.replacen("l_", "l_1", 1);
    let r = put_result(&c, url, &forged, render_unit(&sc, &pending)).await;
    err(r, 404, "unknown_lease").await;
    while let Some(l) = lease(&c, url, &w.worker_id).await {
        put_result(&c, url, &l.lease_id, render_unit(&sc, &l)).await;
    }
    let done = job(&c, url, &j.id).await;
    assert_eq!(done.state, JobState::Completed);
    let dir = s.stop().await;
    // Finished jobs come back with their image.
    let s = Server::start_in(dir, |_| {}).await;
    let img = image_pfm(&c, &s.url, &j.id).await;
    let (settings, film) = local_render(SCENE, &o);
    assert_eq!(img.as_slice(), pfm(&film).as_slice());
    let again = job(&c, &s.url, &j.id).await;
    assert_eq!(again.state, JobState::Completed);
    assert_eq!(again.progress.units_done, 12);
    assert_eq!(again.settings, settings);
    let _ = film_from_bytes;
    s.stop().await;
}

#[tokio::test]
async fn in_process_workers_match_local_render() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let o = SettingsOverrides {
        tile: Some(5),
        samples_per_pass: Some(3),
        ..small()
    };
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let mut handles = Vec::new();
    for i in 0..2 {
        let mut rx = stop_rx.clone();
        handles.push(tokio::spawn(worker::run(
            WorkerConfig {
                coordinator: s.url.clone(),
                token: None,
                threads: 2,
                name: format!("w{i}"),
                ca_cert: None,
                connect_to: None,
            },
            async move {
                let _ = rx.wait_for(|v| *v).await;
            },
        )));
    }
    let client = portalfarm::farm::client::Client::new(&s.url, None).expect("client");
    let j = submit_ok(&c, &s.url, &o, 0).await;
    let done = tokio::time::timeout(Duration::from_secs(30), client.wait(&j.id, |_| {}))
        .await
        .expect("in time")
        .expect("completed");
    assert_eq!(done.progress.units_done, done.progress.units_total);
    let img = client
        .image(
            &j.id,
            portalfarm::render::output::ImageFormat::Pfm,
            u64::MAX,
        )
        .await
        .expect("image");
    let (_, film) = local_render(SCENE, &o);
    assert_eq!(img, pfm(&film));
    let _ = stop_tx.send(true);
    for h in handles {
        h.await.expect("join").expect("worker ok");
    }
    s.stop().await;
}

/// Starts `Client::wait` on `id` in a task recording every `units_done` it
/// is shown; returns once the wait has heard from the server.
async fn start_wait(
    url: &str,
    id: &str,
) -> (
    tokio::task::JoinHandle<Result<Job, portalfarm::farm::client::ClientError>>,
    std::sync::Arc<std::sync::Mutex<Vec<u64>>>,
) {
    let client = portalfarm::farm::client::Client::new(url, None).expect("client");
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let (first_tx, first_rx) = tokio::sync::oneshot::channel();
    let (id, rec) = (id.to_string(), seen.clone());
    let h = tokio::spawn(async move {
        let mut first = Some(first_tx);
        client
            .wait(&id, |j| {
                rec.lock().expect("lock").push(j.progress.units_done);
                if let Some(tx) = first.take() {
                    let _ = tx.send(());
                }
            })
            .await
    });
    tokio::time::timeout(Duration::from_secs(10), first_rx)
        .await
        .expect("first update in time")
        .expect("first update");
    (h, seen)
}

/// Lets one in-process worker render until `wait` (from [`start_wait`])
/// ends; the job it completed.
async fn completed_by_a_worker(
    url: &str,
    wait: tokio::task::JoinHandle<Result<Job, portalfarm::farm::client::ClientError>>,
) -> Job {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let workers = farm_support::spawn_workers(url, 1, "w", &stop_rx);
    let done = tokio::time::timeout(Duration::from_secs(30), wait)
        .await
        .expect("in time")
        .expect("join")
        .expect("completed");
    let _ = stop_tx.send(true);
    for h in workers {
        h.await.expect("join").expect("worker ok");
    }
    done
}

/// `Client::wait` follows the job's event stream: it is shown every unit's
/// progress in order (a poll every 250 ms would see a few), and the end.
#[tokio::test]
async fn client_wait_follows_the_event_stream() {
    let s = Server::start(|_| {}).await;
    let j = submit_ok(&http(), &s.url, &small(), 0).await;
    let (wait, seen) = start_wait(&s.url, &j.id).await;
    let done = completed_by_a_worker(&s.url, wait).await;
    let total = done.progress.units_total;
    let seen = seen.lock().expect("lock").clone();
    assert!(seen.windows(2).all(|w| w[0] <= w[1]), "{seen:?}");
    for n in 1..=total {
        assert!(
            seen.contains(&n),
            "no update with {n} of {total} units: {seen:?}"
        );
    }
    s.stop().await;
}

/// `Client::wait` rides out a proxy's 502/503/504 while the server behind
/// it restarts, as it does a refused connection: it gave up at the first,
/// so `submit --wait -o` behind a proxy never saved the image.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_wait_rides_out_a_proxys_bad_gateway() {
    use std::sync::atomic::Ordering;
    // Streams end at once: the wait polls, every 250 ms.
    let s = Server::start(|c| c.events_max = Duration::ZERO).await;
    let j = submit_ok(&http(), &s.url, &small(), 0).await;
    for status in [502, 503, 504] {
        let on = std::sync::Arc::new(AtomicBool::new(false));
        let gate = on.clone();
        let refused = Counter::default();
        let count = refused.clone();
        let proxied = proxy(s.url.clone(), move |path| {
            if path.starts_with("/v1/jobs/") && gate.load(Ordering::SeqCst) {
                count.fetch_add(1, Ordering::SeqCst);
                Hold::Fail(status)
            } else {
                Hold::Pass
            }
        })
        .await;
        let (wait, _) = start_wait(&proxied, &j.id).await;
        on.store(true, Ordering::SeqCst);
        let outage = Duration::from_millis(2500);
        tokio::time::sleep(outage).await;
        assert!(!wait.is_finished(), "{status}: the wait gave up");
        on.store(false, Ordering::SeqCst);
        // Backing off (pauses of 0.25, 0.5, 1 and 2 s after each refused
        // poll): at most 5 rounds of a stream request and a poll in the
        // outage. Polling every 250 ms made 20.
        let asked = refused.load(Ordering::SeqCst);
        assert!(asked <= 10, "{status}: {asked} requests in {outage:?}");
        if status == 504 {
            let done = completed_by_a_worker(&s.url, wait).await;
            assert_eq!(done.state, JobState::Completed);
        } else {
            wait.abort();
        }
    }
    s.stop().await;
}

/// `Client::submit_keyed` asks again, under the same Idempotency-Key,
/// when the answer to a submission is lost (a proxy's 502 after the job
/// was made): one job, the one the first request made, not an error that
/// sent its user to submit a second one. A full queue is an answer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_submission_whose_answer_is_lost_is_asked_again_under_its_key() {
    use std::sync::atomic::Ordering;
    // small(): 12 units; room for one such job.
    let s = Server::start(|c| c.max_open_units = 20).await;
    let posts = Counter::default();
    let count = posts.clone();
    let proxied = proxy(s.url.clone(), move |path| {
        if path != "/v1/jobs" {
            return Hold::Pass;
        }
        match count.fetch_add(1, Ordering::SeqCst) {
            0 => Hold::LoseAnswer(502),
            1 => Hold::Fail(503),
            _ => Hold::Pass,
        }
    })
    .await;
    let client = portalfarm::farm::client::Client::new(&proxied, None).expect("client");
    let job = SubmitJob {
        scene: SCENE.into(),
        settings: small(),
        name: None,
        priority: 0,
    };
    let got = client
        .submit_keyed(&job, "lost-answer-1")
        .await
        .expect("the job after a lost answer and a refusal");
    assert_eq!(posts.load(Ordering::SeqCst), 3);
    let list: JobList = http()
        .get(format!("{}/v1/jobs", s.url))
        .send()
        .await
        .expect("list")
        .json()
        .await
        .expect("json");
    assert_eq!(list.jobs.len(), 1, "{:?}", list.jobs);
    assert_eq!(list.jobs[0].id, got.id);
    // Full: answered at once, not ridden out.
    let full = tokio::time::timeout(
        Duration::from_secs(5),
        client.submit_keyed(&SubmitJob { priority: 1, ..job }, "second"),
    )
    .await
    .expect("a full queue is answered at once");
    assert!(
        matches!(&full, Err(portalfarm::farm::client::ClientError::Api { status: 503, body }) if body.error == "queue_full"),
        "{full:?}"
    );
    s.stop().await;
}

/// `Client::image` rides out a proxy's 502/503 and a server away, as
/// `Client::wait` does: it had one try, so `submit --wait -o` lost the
/// image of a job that had rendered for hours to one bad answer. An
/// answer about the request (an unknown job) is final at once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_image_rides_out_a_proxys_bad_gateway() {
    use std::sync::atomic::Ordering;
    let s = Server::start(|_| {}).await;
    let c = http();
    let o = small();
    let j = submit_ok(&c, &s.url, &o, 0).await;
    render_through(&c, &s.url, &j.id, s.url.clone(), "image").await;
    let failed = Counter::default();
    let count = failed.clone();
    let proxied = proxy(s.url.clone(), move |path| {
        if !path.contains("/image") {
            return Hold::Pass;
        }
        match count.fetch_add(1, Ordering::SeqCst) {
            1 => Hold::Fail(502),
            0 | 2 => Hold::Fail(503),
            _ => Hold::Pass,
        }
    })
    .await;
    let client = portalfarm::farm::client::Client::new(&proxied, None).expect("client");
    let img = client
        .image(
            &j.id,
            portalfarm::render::output::ImageFormat::Pfm,
            u64::MAX,
        )
        .await
        .expect("image after three refusals");
    assert_eq!(
        failed.load(Ordering::SeqCst),
        4,
        "three refused, one fetched"
    );
    assert_eq!(img, pfm(&local_render(SCENE, &o).1));
    let unknown = tokio::time::timeout(
        Duration::from_secs(10),
        client.image(
            "job_nope",
            portalfarm::render::output::ImageFormat::Pfm,
            u64::MAX,
        ),
    )
    .await
    .expect("answered at once");
    assert!(
        matches!(
            unknown,
            Err(portalfarm::farm::client::ClientError::Api {
                status: 400 | 404,
                ..
            })
        ),
        "{unknown:?}"
    );
    s.stop().await;
}

/// Streams that end at once (here: a longest stream life of zero) leave
/// `Client::wait` polling; it still sees a cancel, and a completion.
#[tokio::test]
async fn client_wait_polls_when_event_streams_end_at_once() {
    let s = Server::start(|c| c.events_max = Duration::ZERO).await;
    let client = portalfarm::farm::client::Client::new(&s.url, None).expect("client");
    let j = submit_ok(&http(), &s.url, &small(), 0).await;
    let (wait, _) = start_wait(&s.url, &j.id).await;
    client.cancel(&j.id).await.expect("cancel");
    let ended = tokio::time::timeout(Duration::from_secs(10), wait)
        .await
        .expect("in time")
        .expect("join");
    assert!(
        matches!(
            &ended,
            Err(portalfarm::farm::client::ClientError::JobEnded { state, .. }) if state == "canceled"
        ),
        "{ended:?}"
    );

    let j = submit_ok(&http(), &s.url, &small(), 0).await;
    let (wait, _) = start_wait(&s.url, &j.id).await;
    let done = completed_by_a_worker(&s.url, wait).await;
    assert_eq!(done.state, JobState::Completed);
    s.stop().await;
}

// ---------------------------------------------------------------- batches

async fn lease_many(c: &reqwest::Client, url: &str, worker: &str, max: u32) -> R {
    c.post(format!("{url}/v1/worker/leases"))
        .json(&json!({"worker_id": worker, "max": max}))
        .send()
        .await
        .expect("send")
}

async fn post_results(c: &reqwest::Client, url: &str, query: &str, body: Vec<u8>) -> R {
    c.post(format!("{url}/v1/worker/results?{query}"))
        .header("content-type", RESULT_BATCH_MEDIA_TYPE)
        .body(body)
        .send()
        .await
        .expect("send")
}

#[tokio::test]
async fn batch_leases_results_fencing_and_image() {
    // Lenient failure limits: the batch carries a bad result.
    let s = Server::start(lenient_failures).await;
    let c = http();
    let url = &s.url;
    let o = small();
    let j = submit_ok(&c, url, &o, 0).await;
    let w = register(&c, url).await;
    let r = lease_many(&c, url, &w.worker_id, 4).await;
    assert_eq!(r.status(), 200);
    let first: LeaseBatch = r.json().await.expect("leases");
    let ls = first.leases;
    assert_eq!(ls.len(), 4);
    assert_eq!(ls.iter().map(|l| l.unit).collect::<Vec<_>>(), [0, 1, 2, 3]);
    let ids: std::collections::HashSet<_> = ls.iter().map(|l| &l.lease_id).collect();
    assert_eq!(ids.len(), 4, "each unit has its own lease");
    assert!(ls.iter().all(|l| l.job_id == j.id && l.deadline_ms > 0));
    let scene = scene_for(&c, url, &ls[0].scene_hash).await;

    // One batch: good, bad (wrong sample count), unknown lease, good, the
    // first result again, and a good copy of the bad one (a lease's later
    // copies are duplicates whatever the first was: the bad one reopened
    // the unit, which the good one then took). Each item is judged on its
    // own.
    let good0 = render_unit(&scene, &ls[0]);
    let bad1 = render_tile(&scene, &ls[1].settings, ls[1].rect, 0..3).encode();
    let good1 = render_unit(&scene, &ls[1]);
    let good2 = render_unit(&scene, &ls[2]);
    let body = encode_result_batch([
        (ls[0].lease_id.as_str(), good0.as_slice()),
        (ls[1].lease_id.as_str(), bad1.as_slice()),
        ("l_nope", good2.as_slice()),
        (ls[2].lease_id.as_str(), good2.as_slice()),
        (ls[0].lease_id.as_str(), good0.as_slice()),
        (ls[1].lease_id.as_str(), good1.as_slice()),
    ]);
    let q = format!("worker_id={}&lease=2", w.worker_id);
    // (Media types are case-insensitive.)
    let r = c
        .post(format!("{url}/v1/worker/results?{q}"))
        .header("content-type", "Application/Octet-Stream")
        .body(body)
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    let rep: ResultBatchReply = r.json().await.expect("reply");
    let st: Vec<_> = rep.results.iter().map(|r| r.status).collect();
    use BatchItemStatus::*;
    assert_eq!(
        st,
        [
            Accepted,
            Rejected,
            UnknownLease,
            Accepted,
            Duplicate,
            Duplicate
        ]
    );
    assert!(rep.results[1].error.is_some());
    assert_eq!(rep.results[2].lease_id, "l_nope");
    // The rejected unit went back to the queue and is leased first.
    let next: Vec<u32> = rep.leases.iter().map(|l| l.unit).collect();
    assert_eq!(next, [1, 4]);
    // Only the lease request's units are timed, not the reply's two.
    let timed = metric(&c, url, "portalfarm_lease_latency_seconds_count").await;
    assert_eq!(timed, Some(4));
    assert_eq!(job(&c, url, &j.id).await.progress.units_done, 2);

    // Fencing, per lease: the completed units' leases are told to stop,
    // the one still rendering is extended, the rejected one lost its unit.
    let hb = |id: String| {
        let c = c.clone();
        async move {
            c.post(format!("{url}/v1/worker/leases/{id}/heartbeat"))
                .send()
                .await
                .expect("send")
                .json::<HeartbeatReply>()
                .await
                .expect("hb")
        }
    };
    assert!(hb(ls[0].lease_id.clone()).await.cancel);
    assert!(hb(ls[2].lease_id.clone()).await.cancel);
    assert!(!hb(ls[3].lease_id.clone()).await.cancel);
    assert!(hb(ls[1].lease_id.clone()).await.cancel, "unit re-leased");
    // A result under one lease for another lease's rectangle is rejected.
    let wrong = render_unit(&scene, &ls[3]);
    let r = post_results(
        &c,
        url,
        "",
        encode_result_batch([(rep.leases[0].lease_id.as_str(), wrong.as_slice())]),
    )
    .await;
    let r2: ResultBatchReply = r.json().await.expect("reply");
    assert_eq!(r2.results[0].status, Rejected);
    assert!(r2.leases.is_empty(), "no lease asked for");

    // Finish the job through batches; a partial batch is all that is left
    // at the end. The image equals the local render byte for byte.
    let mut held: Vec<Lease> = vec![ls[3].clone(), rep.leases[1].clone()];
    held.extend(
        lease_many(&c, url, &w.worker_id, 256)
            .await
            .json::<LeaseBatch>()
            .await
            .expect("leases")
            .leases,
    );
    assert_eq!(held.len(), 12 - 2, "every open unit, and no more");
    let bodies: Vec<Vec<u8>> = held.iter().map(|l| render_unit(&scene, l)).collect();
    let body = encode_result_batch(
        held.iter()
            .zip(&bodies)
            .map(|(l, b)| (l.lease_id.as_str(), b.as_slice())),
    );
    let rep: ResultBatchReply = post_results(&c, url, &q, body)
        .await
        .json()
        .await
        .expect("reply");
    assert!(rep.results.iter().all(|r| r.status == Accepted), "{rep:?}");
    assert!(rep.leases.is_empty());
    let done = job(&c, url, &j.id).await;
    assert_eq!(done.state, JobState::Completed);
    let img = image_pfm(&c, url, &j.id).await;
    let (_, film) = local_render(SCENE, &o);
    assert_eq!(img.as_slice(), pfm(&film).as_slice());
    // Nothing left: a batch lease long-polls, then 204.
    assert_eq!(lease_many(&c, url, &w.worker_id, 8).await.status(), 204);
    s.stop().await;
}

#[tokio::test]
async fn batch_limits_and_malformed_batches() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    submit_ok(&c, url, &small(), 0).await;
    let w = register(&c, url).await;
    let wid = &w.worker_id;
    err(lease_many(&c, url, wid, 257).await, 400, "bad_request").await;
    err(lease_many(&c, url, wid, 0).await, 400, "bad_request").await;
    let r = c
        .post(format!("{url}/v1/worker/leases"))
        .json(&json!({"worker_id": wid, "max": 2, "extra": 1}))
        .send()
        .await
        .expect("send");
    err(r, 400, "bad_request").await;
    let one = encode_result_batch([("l_x", &b"x"[..])]);
    for q in [
        format!("worker_id={wid}&lease=257"),
        "lease=1".to_string(),
        format!("worker_id={wid}&lease=many"),
        "nonsense=1".to_string(),
    ] {
        err(
            post_results(&c, url, &q, one.clone()).await,
            400,
            "bad_request",
        )
        .await;
    }
    // Framing: empty, cut short, trailing bytes, more than 256 items.
    let mut trailing = one.clone();
    trailing.push(0);
    let ids: Vec<String> = (0..257).map(|i| format!("l_{i}")).collect();
    let too_many = encode_result_batch(ids.iter().map(|i| (i.as_str(), &b""[..])));
    for body in [
        encode_result_batch([]),
        one[..one.len() - 1].to_vec(),
        trailing,
        too_many,
        b"not a batch".to_vec(),
    ] {
        err(post_results(&c, url, "", body).await, 400, "bad_request").await;
    }
    for wrong in ["application/json", "application/octet-streamx"] {
        let r = c
            .post(format!("{url}/v1/worker/results"))
            .header("content-type", wrong)
            .body(one.clone())
            .send()
            .await
            .expect("send");
        err(r, 415, "unsupported_media_type").await;
    }
    // None of that leased or touched anything.
    let l = lease_many(&c, url, wid, 256).await;
    assert_eq!(
        l.json::<LeaseBatch>().await.expect("leases").leases.len(),
        12
    );
    s.stop().await;
}

/// A proxy to `upstream` that answers 503 to the first `fail` scene
/// fetches and forwards everything else as is. Returns its URL and the
/// count of fetches it failed.
async fn proxy_failing_scene_fetches(upstream: String, fail: usize) -> (String, Counter) {
    let (url, failed, _) = proxy_scene_fetches(upstream, fail, Duration::ZERO).await;
    (url, failed)
}

type Counter = std::sync::Arc<std::sync::atomic::AtomicUsize>;

/// [`proxy_failing_scene_fetches`], and every scene fetch that gets through
/// is held for `delay` first (a large scene on a slow link). Also returns
/// the count of scene fetches asked for.
async fn proxy_scene_fetches(
    upstream: String,
    fail: usize,
    delay: Duration,
) -> (String, Counter, Counter) {
    use std::sync::atomic::Ordering;
    let failed = Counter::default();
    let fetches = Counter::default();
    let (count, asked) = (failed.clone(), fetches.clone());
    let url = proxy(upstream, move |path| {
        if !path.starts_with("/v1/worker/scenes/") {
            return Hold::Pass;
        }
        asked.fetch_add(1, Ordering::SeqCst);
        let failing = count
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                (n < fail).then_some(n + 1)
            })
            .is_ok();
        if failing {
            Hold::Fail(503)
        } else {
            Hold::Delay(delay)
        }
    })
    .await;
    (url, failed, fetches)
}

/// A proxy to `upstream` that answers 503 to every result upload while its
/// flag is set (a coordinator whose store is failing). Returns its URL, the
/// flag, and the count of uploads it failed.
async fn proxy_failing_results(upstream: String) -> (String, std::sync::Arc<AtomicBool>, Counter) {
    let failing = std::sync::Arc::new(AtomicBool::new(false));
    let (url, failed) = proxy_refusing_results(upstream, 503, failing.clone()).await;
    (url, failing, failed)
}

/// A proxy to `upstream` that answers `status` to every result upload while
/// `on` is set. Returns its URL and the count of uploads it refused.
async fn proxy_refusing_results(
    upstream: String,
    status: u16,
    on: std::sync::Arc<AtomicBool>,
) -> (String, Counter) {
    use std::sync::atomic::Ordering;
    let refused = Counter::default();
    let count = refused.clone();
    let url = proxy(upstream, move |path| {
        let result = path.starts_with("/v1/worker/results") || path.ends_with("/result");
        if result && on.load(Ordering::SeqCst) {
            count.fetch_add(1, Ordering::SeqCst);
            Hold::Fail(status)
        } else {
            Hold::Pass
        }
    })
    .await;
    (url, refused)
}

/// [`lenient_failures`], and leases of `lease_ms`.
fn lenient_with_lease(
    lease_ms: u64,
) -> impl FnOnce(&mut portalfarm::farm::coordinator::CoordinatorConfig) {
    move |c| {
        c.sched.lease = Duration::from_millis(lease_ms);
        lenient_failures(c);
    }
}

/// Waits until `ready` holds (10 s at most), else fails with `what`.
async fn wait_until(ready: impl Fn() -> bool, what: &str) {
    for _ in 0..1000 {
        if ready() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert!(ready(), "{what}");
}

/// What [`proxy`] does with a request.
enum Hold {
    Pass,
    /// Answer with this status and the coordinator's error body for it,
    /// without forwarding.
    Fail(u16),
    /// Forward after this long.
    Delay(Duration),
    /// Forward at once, and pass the answer on after this long.
    DelayAnswer(Duration),
    /// Forward, then lose the answer: answer this status instead (the
    /// request took effect, its client cannot know).
    LoseAnswer(u16),
}

/// A proxy to `upstream` that asks `rule` about each request's path and
/// query. Returns its URL.
async fn proxy(
    upstream: String,
    rule: impl Fn(&str) -> Hold + Clone + Send + Sync + 'static,
) -> String {
    proxy_seeing_bodies(upstream, move |path, _| rule(path)).await
}

/// [`proxy`], whose `rule` also sees each request's body.
async fn proxy_seeing_bodies(
    upstream: String,
    rule: impl Fn(&str, &[u8]) -> Hold + Clone + Send + Sync + 'static,
) -> String {
    let client = http();
    let app = axum::Router::new().fallback(move |req: axum::extract::Request| {
        let (client, upstream, rule) = (client.clone(), upstream.clone(), rule.clone());
        async move {
            let path = req
                .uri()
                .path_and_query()
                .map(|p| p.as_str().to_string())
                .unwrap_or_default();
            let method = req.method().clone();
            let headers = req.headers().clone();
            let body = axum::body::to_bytes(req.into_body(), 256 << 20)
                .await
                .expect("body");
            let hold = rule(&path, &body);
            let answer_after = match hold {
                Hold::DelayAnswer(d) => d,
                _ => Duration::ZERO,
            };
            let refusal = |status: u16| {
                let code = match status {
                    408 => "timeout",
                    404 => "not_found",
                    _ => "unavailable",
                };
                let body = json!({"error": code, "detail": "from the test proxy"});
                axum::response::Response::builder()
                    .status(status)
                    .header("content-type", "application/json")
                    .body(axum::body::Body::from(body.to_string()))
                    .expect("response")
            };
            match hold {
                Hold::Pass | Hold::DelayAnswer(_) | Hold::LoseAnswer(_) => {}
                Hold::Fail(status) => return refusal(status),
                Hold::Delay(d) => tokio::time::sleep(d).await,
            }
            let mut rb = client.request(method, format!("{upstream}{path}"));
            for (k, v) in &headers {
                if k != "host" && k != "content-length" {
                    rb = rb.header(k, v);
                }
            }
            let r = rb.body(body).send().await.expect("upstream");
            if let Hold::LoseAnswer(status) = hold {
                return refusal(status);
            }
            let mut out = axum::response::Response::builder().status(r.status().as_u16());
            for (k, v) in r.headers() {
                if k != "content-length" && k != "transfer-encoding" {
                    out = out.header(k, v);
                }
            }
            let bytes = r.bytes().await.expect("upstream body");
            tokio::time::sleep(answer_after).await;
            out.body(axum::body::Body::from(bytes)).expect("response")
        }
    });
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let url = format!("http://{}", listener.local_addr().expect("addr"));
    tokio::spawn(async move {
        let _ = axum::serve(listener, app).await;
    });
    url
}

/// Scene fetches that fail for a while (a busy or unreachable
/// coordinator) are retried, and then the units waiting on them given
/// back, not failed: one blip used to count a failure on every unit the
/// worker held (they share the fetch), and three failed the job.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn transient_scene_fetch_errors_fail_no_unit() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    // 6: the first fetch's four attempts all fail (its units are given
    // back), the next one succeeds on its third.
    let (proxy, failed) = proxy_failing_scene_fetches(s.url.clone(), 6).await;
    render_through(&c, &s.url, &j.id, proxy, "flaky-link").await;
    assert_eq!(failed.load(std::sync::atomic::Ordering::SeqCst), 6);
    let failed_units = metric(&c, &s.url, "portalfarm_units_total{event=\"failed\"}").await;
    assert_eq!(failed_units, Some(0));
    s.stop().await;
}

/// A worker whose every thread is busy leaves new work to idle workers: a
/// unit it took would wait behind its running one (units to queue come
/// with its results' replies).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_busy_worker_leaves_new_work_to_idle_ones() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let a = submit_ok(&c, &s.url, &one_long_unit(), 0).await;
    let busy = InProcessWorker::start(&s.url, 1, "busy");
    wait_running(&c, &s.url, &a.id).await;
    let b = submit_ok(&c, &s.url, &small(), 0).await;
    // Three long polls' time (300 ms each): nobody asked for it.
    tokio::time::sleep(Duration::from_millis(900)).await;
    assert_eq!(job(&c, &s.url, &b.id).await.state, JobState::Queued);
    let idle = InProcessWorker::start(&s.url, 1, "idle");
    wait_completed(&c, &s.url, &b.id).await;
    cancel(&c, &s.url, &a.id).await;
    busy.stop().await.expect("the worker ends cleanly");
    idle.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// Units a poll brings while results wait to be delivered (a coordinator
/// that cannot store them yet) start at once and are kept alive: they used
/// to wait, unstarted and unheard, until every result was through, and
/// their leases expired. So are the leases of the results that wait: they
/// expired, counting a failure and handing the unit to be rendered again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn units_a_poll_brings_start_while_results_wait() {
    use std::sync::atomic::Ordering;
    // Leases of 2.5 s: the two long units keep both cores busy, and a
    // heartbeat delayed past a shorter lease by a loaded machine would
    // read as the bug.
    let s = Server::start(lenient_with_lease(2500)).await;
    let c = http();
    let long = one_long_unit();
    let quick = one_unit();
    // A three-thread worker takes both, and polls for its third thread.
    let l = submit_ok(&c, &s.url, &long, 2).await;
    let q = submit_ok(&c, &s.url, &quick, 1).await;
    let (proxy, failing, failed) = proxy_failing_results(s.url.clone()).await;
    failing.store(true, Ordering::SeqCst);
    let w = InProcessWorker::start(&proxy, 3, "waiting-results");
    // The quick unit's result is refused: the worker retries it.
    wait_until(
        || failed.load(Ordering::SeqCst) > 0,
        "no result upload seen",
    )
    .await;
    let r = submit_ok(&c, &s.url, &long, 0).await;
    wait_running(&c, &s.url, &r.id).await;
    // Three leases long, no lease runs out: not the new unit's, and not
    // the quick unit's, whose result waits (its lease is kept alive).
    tokio::time::sleep(Duration::from_millis(7500)).await;
    let expired = metric(&c, &s.url, "portalfarm_units_total{event=\"expired\"}").await;
    assert_eq!(expired, Some(0));
    // Then the waiting result lands: rendered once, by this worker.
    failing.store(false, Ordering::SeqCst);
    wait_completed(&c, &s.url, &q.id).await;
    let leased = metric(&c, &s.url, "portalfarm_units_total{event=\"leased\"}").await;
    assert_eq!(leased, Some(3), "a unit was leased again");
    for id in [&l.id, &r.id] {
        cancel(&c, &s.url, id).await;
    }
    w.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// A result upload answered 408 (the coordinator's body deadline: a large
/// result on a slow link), 429 (a proxy's rate limit), or 404 by something
/// that is not the coordinator judging the lease, is sent again, not
/// dropped: the worker dropped every 4xx, the lease ran out and the unit
/// was rendered again (and on the same slow link, again, until its failures
/// failed the job).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_answered_408_429_or_a_stray_404_are_sent_again() {
    use std::sync::atomic::Ordering;
    for status in [408, 429, 404] {
        // (A lease of 1 s: a heartbeat late on a loaded machine is no
        // expiry, while two leases of refusals are still long enough for
        // results dropped to show as units leased again.)
        let s = Server::start(lenient_with_lease(1000)).await;
        let c = http();
        let j = submit_ok(&c, &s.url, &small(), 0).await;
        let on = std::sync::Arc::new(AtomicBool::new(true));
        let (proxy, refused) = proxy_refusing_results(s.url.clone(), status, on.clone()).await;
        let w = InProcessWorker::start(&proxy, 2, "slow-link");
        let what = format!("{status}: no upload refused");
        wait_until(|| refused.load(Ordering::SeqCst) >= 2, &what).await;
        // Two leases of refusals, then the link heals.
        tokio::time::sleep(Duration::from_millis(2000)).await;
        on.store(false, Ordering::SeqCst);
        wait_completed(&c, &s.url, &j.id).await;
        let units = j.progress.units_total;
        let leased = metric(&c, &s.url, "portalfarm_units_total{event=\"leased\"}").await;
        let expired = metric(&c, &s.url, "portalfarm_units_total{event=\"expired\"}").await;
        assert_eq!(
            (leased, expired),
            (Some(units), Some(0)),
            "{status}: units rendered again"
        );
        w.stop().await.expect("the worker ends cleanly");
        s.stop().await;
    }
}

/// Results finished when the coordinator became unreachable are held
/// through an outage longer than the keep-alive's give-up time (four
/// leases and 30 s) and delivered once it is back: unheard heartbeats used
/// to count towards giving them up, so they were dropped silently and
/// their units rendered again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_held_through_a_long_outage_are_delivered() {
    use std::sync::atomic::Ordering;
    // Not shorter: the count below is exact, and a heartbeat late by a
    // third of a 200 ms lease on a loaded machine reopened a unit before
    // the outage, for an idle slot to lease again.
    let lease = Duration::from_secs(1);
    let s = Server::start(|c| {
        c.sched.lease = lease;
        lenient_failures(c);
    })
    .await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    // The first result upload cuts the worker off: everything it sends
    // then gets a proxy's 503, heartbeats and polls too.
    let down = std::sync::Arc::new(AtomicBool::new(false));
    let (cut, tripped) = (down.clone(), AtomicBool::new(false));
    let tripped = std::sync::Arc::new(tripped);
    let proxy = proxy(s.url.clone(), move |path| {
        if path.starts_with("/v1/worker/results") && !tripped.swap(true, Ordering::SeqCst) {
            cut.store(true, Ordering::SeqCst);
        }
        if cut.load(Ordering::SeqCst) {
            Hold::Fail(503)
        } else {
            Hold::Pass
        }
    })
    .await;
    let w = InProcessWorker::start(&proxy, 2, "cut-off");
    wait_until(|| down.load(Ordering::SeqCst), "no result upload seen").await;
    tokio::time::sleep(lease * 4 + Duration::from_secs(32)).await;
    down.store(false, Ordering::SeqCst);
    wait_completed(&c, &s.url, &j.id).await;
    let leased = metric(&c, &s.url, "portalfarm_units_total{event=\"leased\"}").await;
    assert_eq!(
        leased,
        Some(j.progress.units_total),
        "a unit was rendered again"
    );
    w.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// A worker told to stop while an upload is held up (a slow link, a
/// coordinator that has stalled) gives it a few seconds, then gives back
/// the leases of the results it holds and ends: it waited out the upload's
/// own timeout (a minute and more) and then tried once more, past any
/// orchestrator's patience.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stop_cuts_a_held_up_upload_short() {
    use std::sync::atomic::Ordering;
    // Leases of 5 s: the held results' heartbeats go on through the 8 s of
    // the cut upload, and a beat late by two thirds of a shorter lease on
    // a loaded machine lapsed one.
    let s = Server::start(lenient_with_lease(5000)).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let uploads = Counter::default();
    let seen = uploads.clone();
    let proxy = proxy(s.url.clone(), move |path| {
        if path.starts_with("/v1/worker/results") || path.ends_with("/result") {
            seen.fetch_add(1, Ordering::SeqCst);
            Hold::Delay(Duration::from_secs(300))
        } else {
            Hold::Pass
        }
    })
    .await;
    let w = InProcessWorker::start(&proxy, 2, "held-up");
    wait_until(
        || uploads.load(Ordering::SeqCst) > 0,
        "no result upload seen",
    )
    .await;
    tokio::time::timeout(Duration::from_secs(30), w.stop())
        .await
        .expect("stopped within 30 s")
        .expect("the worker ends cleanly");
    // Given back, not left to lapse: another worker finishes the job with
    // no lease run out.
    render_through(&c, &s.url, &j.id, s.url.clone(), "after").await;
    let expired = metric(&c, &s.url, "portalfarm_units_total{event=\"expired\"}").await;
    assert_eq!(expired, Some(0), "a held result's lease was left to lapse");
    s.stop().await;
}

/// A worker stopped while its results cannot be delivered (the
/// coordinator's store failing) tries again for 8 s, then gives their leases
/// back: it dropped them, and each lease lapsed a lease later with a
/// failure counted against the unit and the worker, its finished work
/// rendered again only then. A unit granted as it stops, its answer on the
/// way, reaches it meanwhile and goes back with them: the stop dropped that
/// poll, and the unit waited for the goodbye after the 8 s, its lease (of
/// 5 s here) lapsing first.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopped_worker_gives_back_the_leases_of_results_it_holds() {
    use std::sync::atomic::Ordering;
    // Leases of 5 s: the held results' heartbeats go on through the 8 s of
    // tries, and a beat late by a lease on a loaded machine is not what
    // this tests.
    let s = Server::start(lenient_with_lease(5000)).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let failed = Counter::default();
    let polls = Counter::default();
    let (fails, polled) = (failed.clone(), polls.clone());
    // Results are refused; the answers to lease requests after the first
    // take 300 ms to come back, so the stop finds the second's grant on
    // its way.
    let proxy = proxy(s.url.clone(), move |path| {
        if path.starts_with("/v1/worker/results") || path.ends_with("/result") {
            fails.fetch_add(1, Ordering::SeqCst);
            Hold::Fail(503)
        } else if path == "/v1/worker/leases" && polled.fetch_add(1, Ordering::SeqCst) > 0 {
            Hold::DelayAnswer(Duration::from_millis(300))
        } else {
            Hold::Pass
        }
    })
    .await;
    let w = InProcessWorker::start(&proxy, 2, "stopping");
    wait_until(
        || failed.load(Ordering::SeqCst) > 0 && polls.load(Ordering::SeqCst) > 1,
        "no refused result and second lease request seen",
    )
    .await;
    w.stop().await.expect("the worker ends cleanly");
    // Another worker finishes the job; no lease ran out on the way (one
    // that lapsed would have kept its unit for 5 s first).
    // The second request was granted units: more than the first's two.
    let leased = metric(&c, &s.url, "portalfarm_units_total{event=\"leased\"}").await;
    assert!(leased > Some(2), "{leased:?}");
    render_through(&c, &s.url, &j.id, s.url.clone(), "after").await;
    let expired = metric(&c, &s.url, "portalfarm_units_total{event=\"expired\"}").await;
    assert_eq!(expired, Some(0), "a lease was left to lapse");
    s.stop().await;
}

/// A unit granted to a worker's long poll as the worker stops never
/// reaches it (the answer is on its way; the worker, idle, ends at once
/// and drops the poll). The
/// worker's goodbye requeues it at once: it was left to lapse, a lease
/// later, counted as a failure against the unit.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_grant_lost_to_a_stop_is_requeued_when_the_worker_leaves() {
    use std::sync::atomic::Ordering;
    // A long poll that outwaits the test: the job is submitted once the
    // poll is parked, whenever that is (a 300 ms wait missed by a slow
    // submit was answered empty, and the poll, its answer held, never
    // came again).
    let s = Server::start(|c| {
        lenient_with_lease(1500)(c);
        c.poll_wait = Duration::from_secs(60);
    })
    .await;
    let c = http();
    let polls = Counter::default();
    let seen = polls.clone();
    // Every lease answer is held up: the worker never gets its units.
    let proxy = proxy(s.url.clone(), move |path| {
        if path.starts_with("/v1/worker/leases") {
            seen.fetch_add(1, Ordering::SeqCst);
            Hold::DelayAnswer(Duration::from_secs(300))
        } else {
            Hold::Pass
        }
    })
    .await;
    let w = InProcessWorker::start(&proxy, 2, "stopping");
    wait_until(|| polls.load(Ordering::SeqCst) > 0, "no long poll seen").await;
    one_poll_parked(&c, &s.url, "the worker's poll").await;
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    for _ in 0..500 {
        if metric(&c, &s.url, "portalfarm_units_total{event=\"leased\"}").await > Some(0) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let leased = metric(&c, &s.url, "portalfarm_units_total{event=\"leased\"}").await;
    assert!(leased > Some(0), "the parked poll was granted nothing");
    w.stop().await.expect("the worker ends cleanly");
    render_through(&c, &s.url, &j.id, s.url.clone(), "after").await;
    for event in ["expired", "failed"] {
        let series = format!("portalfarm_units_total{{event=\"{event}\"}}");
        assert_eq!(metric(&c, &s.url, &series).await, Some(0), "{event}");
    }
    s.stop().await;
}

/// A worker that stops gives back the unit it holds, and its own long
/// poll, parked for its other thread, is answered empty: woken by the
/// requeue, it was granted that unit straight back, which the stopping
/// worker gave back a second time.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stopping_worker_is_not_granted_back_what_it_gives_back() {
    use std::sync::atomic::Ordering;
    // A long poll that outwaits the test, so the second thread's stays
    // parked until the stop.
    let s = Server::start(|c| {
        lenient_with_lease(5000)(c);
        c.poll_wait = Duration::from_secs(60);
    })
    .await;
    let c = http();
    let j = submit_ok(&c, &s.url, &one_unit(), 0).await;
    let (fetches, releases) = (Counter::default(), Counter::default());
    let (fetched, released) = (fetches.clone(), releases.clone());
    // The scene never comes: the unit is held, fetching, at the stop.
    let proxy = proxy(s.url.clone(), move |path| {
        if path.starts_with("/v1/worker/scenes/") {
            fetched.fetch_add(1, Ordering::SeqCst);
            Hold::DelayAnswer(Duration::from_secs(300))
        } else {
            // A release is the lease's own path (its other calls add a
            // segment).
            let lease = path.strip_prefix("/v1/worker/leases/");
            if lease.is_some_and(|rest| !rest.split('?').next().unwrap_or("").contains('/')) {
                released.fetch_add(1, Ordering::SeqCst);
            }
            Hold::Pass
        }
    })
    .await;
    let w = InProcessWorker::start(&proxy, 2, "stopping");
    wait_until(|| fetches.load(Ordering::SeqCst) > 0, "no scene fetch seen").await;
    one_poll_parked(&c, &s.url, "the second thread's poll").await;
    tokio::time::timeout(Duration::from_secs(30), w.stop())
        .await
        .expect("stopped within 30 s")
        .expect("the worker ends cleanly");
    let leased = metric(&c, &s.url, "portalfarm_units_total{event=\"leased\"}").await;
    assert_eq!(leased, Some(1), "the unit given back was granted again");
    assert_eq!(releases.load(Ordering::SeqCst), 1, "releases");
    render_through(&c, &s.url, &j.id, s.url.clone(), "after").await;
    for event in ["expired", "failed"] {
        let series = format!("portalfarm_units_total{{event=\"{event}\"}}");
        assert_eq!(metric(&c, &s.url, &series).await, Some(0), "{event}");
    }
    s.stop().await;
}

/// Waits up to 10 s until exactly one long poll is parked at `url`;
/// fails the test saying `what` if none is.
async fn one_poll_parked(c: &reqwest::Client, url: &str, what: &str) {
    for _ in 0..1000 {
        if metric(c, url, "portalfarm_parked_polls").await == Some(1) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let parked = metric(c, url, "portalfarm_parked_polls").await;
    panic!("{what} never parked: {parked:?} parked polls");
}

/// The status of one long poll of worker `id` for a unit.
async fn poll_status(c: &reqwest::Client, url: &str, id: &str) -> u16 {
    c.post(format!("{url}/v1/worker/leases"))
        .json(&json!({"worker_id": id, "max": 1}))
        .send()
        .await
        .expect("send")
        .status()
        .as_u16()
}

/// `DELETE /v1/worker/workers/{id}`'s status.
async fn leave_status(c: &reqwest::Client, url: &str, id: &str) -> u16 {
    c.delete(format!("{url}/v1/worker/workers/{id}"))
        .send()
        .await
        .expect("send")
        .status()
        .as_u16()
}

/// A long poll is held at most as long as its worker says it waits
/// (`wait_ms`), which a worker registered before a restart with a longer
/// `--poll-wait-ms` would otherwise time out first, losing a unit granted
/// at that moment for a lease.
#[tokio::test]
async fn a_long_poll_ends_within_the_workers_own_wait() {
    let s = Server::start(|c| c.poll_wait = Duration::from_secs(30)).await;
    let c = http();
    let id = farm_support::register(&c, &s.url).await.worker_id;
    let t0 = std::time::Instant::now();
    let r = c
        .post(format!("{}/v1/worker/leases", s.url))
        .json(&json!({"worker_id": id, "max": 1, "wait_ms": 200}))
        .timeout(Duration::from_secs(10))
        .send()
        .await
        .expect("answered before the client's own timeout");
    assert_eq!(r.status().as_u16(), 204);
    let took = t0.elapsed();
    assert!(
        took >= Duration::from_millis(200) && took < Duration::from_secs(5),
        "{took:?}"
    );
}

/// A release with `stopping=true` says its worker is stopping: that
/// worker's parked long poll is answered 204 at once (it took the unit
/// straight back, and without the mark waited out its poll), nor does a
/// new poll of its wait or take a unit; other workers take the unit, and
/// the unit it still holds goes on. A bad `stopping` is a 400.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_release_at_a_stop_answers_the_workers_parked_poll() {
    let s = Server::start(|c| c.poll_wait = Duration::from_secs(30)).await;
    let c = http();
    let a = farm_support::register(&c, &s.url).await.worker_id;
    let two_units = SettingsOverrides {
        width: Some(16),
        ..one_unit()
    };
    let j = submit_ok(&c, &s.url, &two_units, 0).await;
    let first = farm_support::lease(&c, &s.url, &a).await.expect("unit 0");
    let last = farm_support::lease(&c, &s.url, &a).await.expect("unit 1");
    for bad in ["stopping=yes", "stopping=true&stopping=false", "other=1"] {
        let url = format!("{}/v1/worker/leases/{}?{bad}", s.url, first.lease_id);
        let r = c.delete(url).send().await.expect("send");
        assert_eq!(r.status().as_u16(), 400, "{bad}");
    }
    let parked = tokio::spawn({
        let (c, url, a) = (c.clone(), s.url.clone(), a.clone());
        async move { poll_status(&c, &url, &a).await }
    });
    one_poll_parked(&c, &s.url, "the worker's poll").await;
    let url = format!(
        "{}/v1/worker/leases/{}?stopping=true",
        s.url, first.lease_id
    );
    let r = c.delete(url).send().await.expect("send");
    assert_eq!(r.status().as_u16(), 204);
    let woken = tokio::time::timeout(Duration::from_secs(5), parked).await;
    assert_eq!(
        woken.ok().and_then(|r| r.ok()),
        Some(204),
        "the parked poll"
    );
    let t0 = std::time::Instant::now();
    assert_eq!(poll_status(&c, &s.url, &a).await, 204, "a new poll");
    assert!(t0.elapsed() < Duration::from_secs(5), "{:?}", t0.elapsed());
    let beat = c
        .post(format!(
            "{}/v1/worker/leases/{}/heartbeat",
            s.url, last.lease_id
        ))
        .send()
        .await
        .expect("send");
    assert_eq!(beat.status().as_u16(), 200, "the unit it holds");
    let reply: HeartbeatReply = beat.json().await.expect("reply");
    assert!(!reply.cancel);
    let list = farm_support::workers(&c, &s.url).await;
    assert_eq!(
        list.workers[0].state,
        portalfarm::farm::protocol::WorkerState::Stopping
    );
    let b = farm_support::register(&c, &s.url).await.worker_id;
    let l = farm_support::lease(&c, &s.url, &b)
        .await
        .expect("a unit for b");
    assert_eq!((l.job_id.as_str(), l.unit), (j.id.as_str(), first.unit));
    s.stop().await;
}

/// A worker that left (or was made to leave, by hand) is retired: its
/// parked long poll is answered 404 at once, not granted work nor left to
/// wait out the poll, and its id stays retired after a restart, for ids
/// retired before it and for one whose leave is the first call after it.
/// The restart holds back no units for workers that had left.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_that_left_stays_retired_after_a_restart() {
    let long_poll = |c: &mut portalfarm::farm::coordinator::CoordinatorConfig| {
        c.poll_wait = Duration::from_secs(30);
    };
    let s = Server::start(long_poll).await;
    let c = http();
    let mut ids = Vec::new();
    for _ in 0..3 {
        ids.push(farm_support::register(&c, &s.url).await.worker_id);
    }
    let [a, b, late] = [&ids[0], &ids[1], &ids[2]];
    let parked = tokio::spawn({
        let (c, url, a) = (c.clone(), s.url.clone(), a.clone());
        async move { poll_status(&c, &url, &a).await }
    });
    one_poll_parked(&c, &s.url, "a's poll").await;
    assert_eq!(leave_status(&c, &s.url, a).await, 204);
    let woken = tokio::time::timeout(Duration::from_secs(5), parked).await;
    assert_eq!(
        woken.ok().and_then(|r| r.ok()),
        Some(404),
        "the parked poll"
    );
    assert_eq!(leave_status(&c, &s.url, b).await, 204);
    assert_eq!(leave_status(&c, &s.url, "w_nobody").await, 404);
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    // Started (a unit leased), so the restart holds units back, once the
    // start is stored: it is written off the request, and a stop before it
    // lands restores the job as never started (nothing held back).
    let first = farm_support::lease(&c, &s.url, late).await.expect("a unit");
    assert_eq!(first.unit, 0);
    let db = s.dir.path().join("farm.sqlite3");
    let t0 = std::time::Instant::now();
    while stored_state(&db, &j.id).as_deref() != Some("running") {
        assert!(t0.elapsed() < Duration::from_secs(20), "start never stored");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let addr = s.addr;
    let dir = s.stop().await;
    let s = Server::start_at(addr, dir, |_| {}).await;
    assert_eq!(
        leave_status(&c, &s.url, late).await,
        204,
        "first call after"
    );
    for id in [a, b, late] {
        assert_eq!(poll_status(&c, &s.url, id).await, 404, "{id} retired");
    }
    // The restart held back twice the slots of each worker that had not
    // left (`late`, one slot): units 0 and 1, which wait for heartbeats
    // that will not come. Counting `a` and `b` held back 0..6.
    let fresh = farm_support::register(&c, &s.url).await.worker_id;
    let l = farm_support::lease(&c, &s.url, &fresh)
        .await
        .expect("a unit");
    assert_eq!((l.job_id, l.unit), (j.id, 2));
    s.stop().await;
}

/// Results refused for good by something in the way (a proxy's body
/// limit answers 413 to every try) fail their units at once, with the
/// refusal as the reason, and three such failures fail the job with it:
/// the worker dropped them silently, each lease lapsed, and the job failed
/// a lease time per unit later with "lease expired (worker lost)".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_refused_for_good_fail_their_units_with_the_reason() {
    let s = Server::start(|c| c.sched.lease = Duration::from_millis(1500)).await;
    let c = http();
    let one = one_unit();
    let j = submit_ok(&c, &s.url, &one, 0).await;
    let on = std::sync::Arc::new(AtomicBool::new(true));
    let (proxy, _) = proxy_refusing_results(s.url.clone(), 413, on).await;
    let w = InProcessWorker::start(&proxy, 1, "behind-a-proxy");
    let end = farm_support::wait_ended(&c, &s.url, &j.id).await;
    assert_eq!(end.state, JobState::Failed, "{end:?}");
    let error = end.error.unwrap_or_default();
    assert!(error.contains("result refused: HTTP 413"), "{error}");
    let expired = metric(&c, &s.url, "portalfarm_units_total{event=\"expired\"}").await;
    assert_eq!(expired, Some(0));
    w.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// A result batch refused as too large by something in the way (a
/// proxy's body limit, here one result) is sent again at once in smaller
/// batches, down to one result, which gets through: no unit fails, none
/// is rendered twice, and the image is the local one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_batch_refused_as_too_large_is_sent_in_smaller_ones() {
    use std::sync::atomic::Ordering;
    let s = Server::start(|_| {}).await;
    let c = http();
    let o = small();
    let j = submit_ok(&c, &s.url, &o, 0).await;
    let (refused, passed) = (Counter::default(), Counter::default());
    let (big, one) = (refused.clone(), passed.clone());
    let proxy = proxy_seeing_bodies(s.url.clone(), move |path, body| {
        if !path.starts_with("/v1/worker/results") {
            return Hold::Pass;
        }
        let results = decode_result_batch(body).map_or(0, |b| b.len());
        if results > 1 {
            big.fetch_add(1, Ordering::SeqCst);
            Hold::Fail(413)
        } else {
            one.fetch_add(1, Ordering::SeqCst);
            // A slow upload: results finished meanwhile wait for the next
            // batch, so batches of several come up.
            Hold::Delay(Duration::from_millis(150))
        }
    })
    .await;
    render_through(&c, &s.url, &j.id, proxy, "behind-a-body-limit").await;
    let units = j.progress.units_total;
    assert!(
        refused.load(Ordering::SeqCst) > 0,
        "no batch of several results was sent"
    );
    assert_eq!(passed.load(Ordering::SeqCst) as u64, units);
    for (event, want) in [("failed", 0), ("expired", 0), ("leased", units)] {
        let series = format!("portalfarm_units_total{{event=\"{event}\"}}");
        assert_eq!(metric(&c, &s.url, &series).await, Some(want), "{event}");
    }
    let (_, film) = local_render(SCENE, &o);
    assert_eq!(image_pfm(&c, &s.url, &j.id).await, pfm(&film));
    s.stop().await;
}

/// A result whose uploads keep running out of time (408: a link too slow
/// for the coordinator's body deadline) is given up after a few tries and
/// its unit reported failed with why: its heartbeats, which do get
/// through, kept its lease alive, so the unit was neither delivered nor
/// ever handed to anyone else, and the job hung.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_result_that_never_arrives_in_time_is_given_up() {
    use std::sync::atomic::Ordering;
    // (The tries' pauses, not the lease, set its length; 5 s leases leave
    // room for a heartbeat late on a loaded machine.)
    let s = Server::start(lenient_with_lease(5000)).await;
    let c = http();
    let one = one_unit();
    submit_ok(&c, &s.url, &one, 0).await;
    let on = std::sync::Arc::new(AtomicBool::new(true));
    let (proxy, refused) = proxy_refusing_results(s.url.clone(), 408, on).await;
    let w = InProcessWorker::start(&proxy, 1, "slow-link");
    let failed = "portalfarm_units_total{event=\"failed\"}";
    wait_for_metric(&c, &s.url, failed).await;
    assert_eq!(metric(&c, &s.url, failed).await, Some(1), "never given up");
    assert!(refused.load(Ordering::SeqCst) >= 8);
    let expired = metric(&c, &s.url, "portalfarm_units_total{event=\"expired\"}").await;
    assert_eq!(expired, Some(0));
    w.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// A scene this worker can never fetch (a proxy that always refuses it)
/// fails the units waiting on it after a few fetches in a row, with the
/// reason: they were given back and leased to it again, round after
/// round, no failure counted, and the job stuck.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scene_that_can_never_be_fetched_fails_its_units() {
    // (The fetches' pauses, not the lease, set its length.)
    let s = Server::start(lenient_with_lease(5000)).await;
    let c = http();
    submit_ok(&c, &s.url, &small(), 0).await;
    let (proxy, refused) = proxy_failing_scene_fetches(s.url.clone(), usize::MAX).await;
    let w = InProcessWorker::start(&proxy, 1, "no-scene");
    let failed = "portalfarm_units_total{event=\"failed\"}";
    wait_for_metric(&c, &s.url, failed).await;
    assert!(metric(&c, &s.url, failed).await > Some(0), "no unit failed");
    // Five fetches of four tries each.
    assert!(refused.load(std::sync::atomic::Ordering::SeqCst) >= 20);
    let expired = metric(&c, &s.url, "portalfarm_units_total{event=\"expired\"}").await;
    assert_eq!(expired, Some(0));
    w.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// A scene fetch goes on when the units that started it are dropped: a
/// unit that comes later for the same scene waits for it (it fetched the
/// scene again: the first fetch ended with the task of the unit driving it).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_scene_fetch_outlives_the_units_that_started_it() {
    let s = Server::start(|c| c.sched.lease = Duration::from_millis(600)).await;
    let c = http();
    // Two units first (a one-thread worker holds two), then one of the
    // same scene.
    let two = SettingsOverrides {
        width: Some(16),
        height: Some(8),
        tile: Some(8),
        spp: Some(1),
        ..Default::default()
    };
    let first = submit_ok(&c, &s.url, &two, 1).await;
    let later = SettingsOverrides {
        width: Some(8),
        ..two.clone()
    };
    let then = submit_ok(&c, &s.url, &later, 0).await;
    let (proxy, _, fetches) =
        proxy_scene_fetches(s.url.clone(), 0, Duration::from_millis(2000)).await;
    let w = InProcessWorker::start(&proxy, 1, "dropped-fetch");
    for _ in 0..600 {
        if fetches.load(std::sync::atomic::Ordering::SeqCst) > 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    cancel(&c, &s.url, &first.id).await;
    wait_completed(&c, &s.url, &then.id).await;
    assert_eq!(fetches.load(std::sync::atomic::Ordering::SeqCst), 1);
    w.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// One unit of one sample of 8x8 pixels: a job done in a moment.
fn one_unit() -> SettingsOverrides {
    SettingsOverrides {
        width: Some(8),
        height: Some(8),
        tile: Some(8),
        spp: Some(1),
        ..Default::default()
    }
}

/// Waits up to 30 s for counter `series` at `url` to pass 0.
async fn wait_for_metric(c: &reqwest::Client, url: &str, series: &str) {
    for _ in 0..600 {
        if metric(c, url, series).await > Some(0) {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Runs an in-process worker of two threads that talks to `coordinator`
/// until job `id` at `url` completes, then stops it.
async fn render_through(c: &reqwest::Client, url: &str, id: &str, coordinator: String, name: &str) {
    let w = InProcessWorker::start(&coordinator, 2, name);
    wait_completed(c, url, id).await;
    w.stop().await.expect("the worker ends cleanly");
}

/// An in-process worker (`worker::run`) of `threads` render threads.
struct InProcessWorker {
    stop: tokio::sync::watch::Sender<bool>,
    task: tokio::task::JoinHandle<Result<(), worker::WorkerError>>,
}

impl InProcessWorker {
    fn start(coordinator: &str, threads: usize, name: &str) -> InProcessWorker {
        let (stop, mut rx) = tokio::sync::watch::channel(false);
        let task = tokio::spawn(worker::run(
            WorkerConfig {
                coordinator: coordinator.to_string(),
                token: None,
                threads,
                name: name.into(),
                ca_cert: None,
                connect_to: None,
            },
            async move {
                let _ = rx.changed().await;
            },
        ));
        InProcessWorker { stop, task }
    }

    /// Shuts it down as SIGTERM would (its units given back) and waits.
    async fn stop(self) -> Result<(), worker::WorkerError> {
        let _ = self.stop.send(true);
        self.task.await.expect("worker task")
    }
}

/// One unit of 4096 pixels at the most samples a job may have: minutes of
/// rendering, so it is still running when a test is done with it.
fn one_long_unit() -> SettingsOverrides {
    SettingsOverrides {
        width: Some(64),
        height: Some(64),
        tile: Some(64),
        spp: Some(1 << 16),
        samples_per_pass: Some(1 << 16),
        ..Default::default()
    }
}

/// Waits until job `id` runs (a unit of it was leased).
async fn wait_running(c: &reqwest::Client, url: &str, id: &str) {
    for _ in 0..500 {
        if job(c, url, id).await.state == JobState::Running {
            return;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    panic!("job {id} did not start");
}

async fn cancel(c: &reqwest::Client, url: &str, id: &str) {
    let r = c
        .delete(format!("{url}/v1/jobs/{id}"))
        .send()
        .await
        .expect("cancel");
    assert_eq!(r.status(), 200);
}

/// A scene fetch slower than a lease: the worker beats for the units that
/// wait on it, so none expires (they all did, each a failure against the
/// worker and its unit, and enough such workers failed the job).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leases_live_through_a_slow_scene_fetch() {
    // A fetch of 2.7 leases of 3 s: unbeaten, every lease lapses; beaten
    // every second, a beat may be 2 s late (leases of 600 ms, then 1 s,
    // were a late heartbeat away from an expiry on a loaded machine).
    let s = Server::start(|c| c.sched.lease = Duration::from_secs(3)).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let (proxy, ..) = proxy_scene_fetches(s.url.clone(), 0, Duration::from_millis(8000)).await;
    render_through(&c, &s.url, &j.id, proxy, "slow-link").await;
    let expired = metric(&c, &s.url, "portalfarm_units_total{event=\"expired\"}").await;
    assert_eq!(expired, Some(0));
    s.stop().await;
}

/// A worker whose slots are not all busy keeps asking for work while its
/// units run: a job submitted behind a long one is rendered on the idle
/// slot at once (it waited for the long unit to end: minutes here).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_slots_take_new_work_while_a_long_unit_runs() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let a = submit_ok(&c, &s.url, &one_long_unit(), 0).await;
    let w = InProcessWorker::start(&s.url, 2, "two-slots");
    wait_running(&c, &s.url, &a.id).await;
    let b = submit_ok(&c, &s.url, &small(), 0).await;
    wait_completed(&c, &s.url, &b.id).await;
    let a_now = job(&c, &s.url, &a.id).await;
    assert_eq!(
        (a_now.state, a_now.progress.units_done),
        (JobState::Running, 0),
        "the long unit was still rendering"
    );
    cancel(&c, &s.url, &a.id).await;
    w.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// A unit whose every sample is NaN is one small result: all its samples
/// counted, the first 16 listed (each was listed: 12 bytes a sample, and
/// past 2^20 of them the body was refused as too large and the job failed).
/// A list that is not the first 16, a count past the unit's samples, or
/// clipped samples past those the non-finite ones leave, is refused.
#[tokio::test]
async fn a_unit_of_nan_is_counted_whole_and_listed_in_part() {
    use portalfarm::render::TileBuffer;
    use portalfarm::render::film::{NonFinite, NonFiniteSamples, PixelSum};
    let s = Server::start(lenient_failures).await;
    let (c, url) = (http(), s.url.as_str());
    let j = submit_ok(&c, url, &small(), 0).await;
    let w = register(&c, url).await;
    let nan_unit = |l: &Lease, keep: usize, extra: u64| {
        let mut t = TileBuffer::new(l.rect);
        let n = l.samples.end - l.samples.start;
        let mut nf = NonFiniteSamples::default();
        for (k, p) in t.pixels.iter_mut().enumerate() {
            *p = PixelSum {
                sum: [0; 3],
                count: n,
            };
            for sample in l.samples.start..l.samples.end {
                nf.note(NonFinite {
                    x: l.rect.x0 + k as u32 % l.rect.width(),
                    y: l.rect.y0 + k as u32 / l.rect.width(),
                    sample,
                });
            }
        }
        nf.first.truncate(keep);
        nf.count += extra;
        t.non_finite = nf;
        t.encode()
    };
    let l = lease(&c, url, &w.worker_id).await.expect("unit");
    let all = u64::from(l.samples.end - l.samples.start) * l.rect.area() as u64;
    assert!(all > 16);
    for (keep, extra) in [(15, 0), (16, 1)] {
        err(
            put_result(&c, url, &l.lease_id, nan_unit(&l, keep, extra)).await,
            422,
            "bad_result",
        )
        .await;
    }
    let l = lease(&c, url, &w.worker_id).await.expect("requeued unit");
    // A sample is non-finite or clipped, not both: one clipped sample more
    // than the unit has room for beside its non-finite ones is refused.
    let mut over = TileBuffer::decode(&nan_unit(&l, 16, 0), l.rect).expect("decode");
    over.clipped = 1;
    err(
        put_result(&c, url, &l.lease_id, over.encode()).await,
        422,
        "bad_result",
    )
    .await;
    let l = lease(&c, url, &w.worker_id).await.expect("requeued unit");
    let r: ResultReply = put_result(&c, url, &l.lease_id, nan_unit(&l, 16, 0))
        .await
        .json()
        .await
        .expect("reply");
    assert_eq!(r.status, ResultStatus::Accepted);
    let j = job(&c, url, &j.id).await;
    assert_eq!((j.non_finite_count, j.non_finite.len()), (all, 16));
    s.stop().await;
}

/// A query parameter a route does not read is a 400 on every `/v1` route,
/// with one message (some routes ignored them, others said "unknown
/// parameter"); the health probes and the dashboard ignore them.
#[tokio::test]
async fn query_parameters_a_route_does_not_read_are_refused() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let routes = [
        ("POST", "/v1/jobs"),
        ("GET", "/v1/jobs"),
        ("GET", "/v1/jobs/nope"),
        ("DELETE", "/v1/jobs/nope"),
        ("GET", "/v1/jobs/nope/image"),
        ("GET", "/v1/jobs/nope/events"),
        ("GET", "/v1/scenes"),
        ("GET", "/v1/workers"),
        ("GET", "/metrics"),
        ("GET", "/v1/openapi.yaml"),
        ("POST", "/v1/worker/register"),
        ("POST", "/v1/worker/lease"),
        ("POST", "/v1/worker/leases"),
        ("POST", "/v1/worker/results"),
        ("GET", "/v1/worker/scenes/nope"),
        ("POST", "/v1/worker/leases/nope/heartbeat"),
        ("PUT", "/v1/worker/leases/nope/result"),
        ("POST", "/v1/worker/leases/nope/failure"),
        ("DELETE", "/v1/worker/leases/nope"),
    ];
    for (method, path) in routes {
        let detail = refused_query(&c, method, &format!("{url}{path}?bogus=1")).await;
        assert_eq!(
            detail, r#"unknown query parameter "bogus""#,
            "{method} {path}"
        );
    }
    // The parameters a route does read still work, beside a bare method.
    let r = c
        .get(format!("{url}/v1/jobs?limit=5&"))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    // An empty query has no parameters.
    let r = c
        .get(format!("{url}/v1/scenes?"))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    for path in ["/healthz?probe=1", "/readyz?probe=1", "/?utm=x"] {
        let r = c.get(format!("{url}{path}")).send().await.expect("send");
        assert_eq!(r.status(), 200, "{path}");
    }
    s.stop().await;
}

/// A query parameter given twice is a 400 on every route that reads a
/// query (the last one silently won: `limit=5&limit=500` listed 500).
#[tokio::test]
async fn query_parameters_given_twice_are_refused() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let routes = [
        ("GET", "/v1/jobs?limit=5&state=queued&limit=500", "limit"),
        ("GET", "/v1/jobs/nope/image?format=png&format=exr", "format"),
        ("GET", "/v1/jobs/nope/image?x0=1&x0=2", "x0"),
        (
            "POST",
            "/v1/worker/leases/nope/heartbeat?worker_id=a&worker_id=b",
            "worker_id",
        ),
        ("POST", "/v1/worker/results?lease=1&lease=2", "lease"),
    ];
    for (method, path, name) in routes {
        let detail = refused_query(&c, method, &format!("{url}{path}")).await;
        assert_eq!(
            detail,
            format!("query parameter {name:?} is given more than once"),
            "{method} {path}"
        );
    }
    s.stop().await;
}

/// The detail of the 400 `bad_request` that `method url` must get.
async fn refused_query(c: &reqwest::Client, method: &str, url: &str) -> String {
    let method = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
    let r = c.request(method, url).send().await.expect("send");
    err(r, 400, "bad_request").await.detail
}

/// Names of jobs and workers are one line of text of bounded length,
/// shown as written: a newline or a NUL in one forged the coordinator's
/// log lines, a long worker name was cut without a word, and a
/// right-to-left override made `\u{202e}gnp.exe` read as `exe.png`.
#[tokio::test]
async fn names_with_control_characters_or_too_long_are_refused() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let ours = portalfarm::render::version::renderer_id();
    for name in ["a\nb", "a\u{0}b", "tab\there", &"w".repeat(201)] {
        let r = c
            .post(format!("{}/v1/worker/register", s.url))
            .json(&json!({"name": name, "slots": 1, "renderer": ours}))
            .send()
            .await
            .expect("send");
        err(r, 400, "bad_request").await;
    }
    for name in [
        "a\nb",
        "a\u{1b}[31mred",
        &"j".repeat(1001),
        "\u{202e}gnp.exe",
        "a\u{2028}b",
        "x\u{2067}y",
        "\u{200f}abc",
    ] {
        let r = submit(&c, &s.url, json!({"scene": SCENE, "name": name})).await;
        err(r, 400, "bad_request").await;
    }
    let fine = "Ünïcode name, 200 bytes at most";
    let r = submit(&c, &s.url, json!({"scene": SCENE, "name": fine})).await;
    assert_eq!(r.status(), 201);
    let r = c
        .post(format!("{}/v1/worker/register", s.url))
        .json(&json!({"name": fine, "slots": 1, "renderer": ours}))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    // Slots out of range were clamped without a word.
    for (slots, status) in [(0, 400), (4097, 400), (4096, 200)] {
        let r = c
            .post(format!("{}/v1/worker/register", s.url))
            .json(&json!({"name": "w", "slots": slots, "renderer": ours}))
            .send()
            .await
            .expect("send");
        assert_eq!(r.status(), status, "slots {slots}");
        if status == 400 {
            let b = err(r, 400, "bad_request").await;
            assert!(b.detail.contains("1..=4096"), "{b:?}");
        }
    }
    s.stop().await;
}

/// Samples of two renderers do not add up to one image (DESIGN section 3):
/// a worker of another renderer, or one that names none, is refused at
/// registration with both ids in the answer.
#[tokio::test]
async fn workers_of_another_renderer_are_refused() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let ours = portalfarm::render::version::renderer_id();
    let reg = |body: serde_json::Value| {
        c.post(format!("{}/v1/worker/register", s.url))
            .json(&body)
            .send()
    };
    for body in [
        json!({"name": "old", "slots": 1, "renderer": "0.0.1+src.0000000000000000"}),
        json!({"name": "unnamed", "slots": 1}),
    ] {
        let r = reg(body.clone()).await.expect("send");
        assert_eq!(r.status(), 409, "{body}");
        let e: ErrorBody = r.json().await.expect("error body");
        assert_eq!(e.error, "conflict");
        assert!(e.detail.contains(ours), "{}", e.detail);
        if let Some(theirs) = body["renderer"].as_str() {
            assert!(e.detail.contains(theirs), "{}", e.detail);
        }
    }
    let r = reg(json!({"name": "same", "slots": 1, "renderer": ours}))
        .await
        .expect("send");
    assert_eq!(r.status(), 200);

    // A real worker whose registration arrives with another renderer (a
    // proxy rewrites it) stops with the coordinator's reason instead of
    // asking again forever.
    let upstream = s.url.clone();
    let client = http();
    let app = axum::Router::new().route(
        "/v1/worker/register",
        axum::routing::post(move |body: axum::body::Bytes| {
            let (client, upstream) = (client.clone(), upstream.clone());
            async move {
                let mut v: serde_json::Value = serde_json::from_slice(&body).expect("json");
                v["renderer"] = json!("0.0.1+src.ffffffffffffffff");
                let r = client
                    .post(format!("{upstream}/v1/worker/register"))
                    .json(&v)
                    .send()
                    .await
                    .expect("upstream");
                let status = r.status().as_u16();
                let bytes = r.bytes().await.expect("upstream body");
                axum::response::Response::builder()
                    .status(status)
                    .header("content-type", "application/json")
                    .body(axum::body::Body::from(bytes))
                    .expect("response")
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let proxy = format!("http://{}", listener.local_addr().expect("addr"));
    tokio::spawn(async move { axum::serve(listener, app).await });
    let run = worker::run(
        WorkerConfig {
            coordinator: proxy,
            token: None,
            threads: 1,
            name: "other-build".into(),
            ca_cert: None,
            connect_to: None,
        },
        std::future::pending(),
    );
    let err = tokio::time::timeout(Duration::from_secs(20), run)
        .await
        .expect("the worker gives up at once")
        .expect_err("refused");
    let msg = err.to_string();
    assert!(
        msg.contains("409") && msg.contains(ours) && msg.contains("ffffffffffffffff"),
        "{msg}"
    );
    s.stop().await;
}

async fn wait_completed(c: &reqwest::Client, url: &str, id: &str) {
    let end = farm_support::wait_ended(c, url, id).await;
    assert_eq!(end.state, JobState::Completed, "{end:?}");
}

/// A coordinator restarted on a data folder written by another renderer
/// voids its worker ids with its lease key: a running worker is told its id
/// is unknown, registers again (and would be refused if its renderer
/// differed) and goes on rendering under its new id.
#[tokio::test]
async fn a_worker_registers_again_when_the_coordinator_forgets_it() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let w = InProcessWorker::start(&s.url, 1, "survivor");
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    wait_completed(&c, &s.url, &j.id).await;
    let workers = |url: String| {
        let c = c.clone();
        async move {
            let list = farm_support::workers(&c, &url).await;
            list.workers.into_iter().map(|w| w.id).collect::<Vec<_>>()
        }
    };
    let first = workers(s.url.clone()).await;
    assert_eq!(first.len(), 1, "{first:?}");
    let addr = s.addr;
    let dir = s.stop().await;
    // As another build would leave it.
    let db = rusqlite::Connection::open(dir.path().join("farm.sqlite3")).expect("db");
    db.execute(
        "UPDATE meta SET value = CAST('0.0.1+src.0000000000000000' AS BLOB) \
         WHERE key = 'renderer'",
        [],
    )
    .expect("update");
    drop(db);
    let s = Server::start_at(addr, dir, |_| {}).await;
    let r = c
        .post(format!("{}/v1/worker/leases", s.url))
        .json(&json!({"worker_id": first[0], "max": 1}))
        .send()
        .await
        .expect("send");
    err(r, 404, "unknown_worker").await;
    let j2 = submit_ok(&c, &s.url, &small(), 0).await;
    wait_completed(&c, &s.url, &j2.id).await;
    let second = workers(s.url.clone()).await;
    assert_eq!(second.len(), 1, "{second:?}");
    assert_ne!(second[0], first[0], "registered again, under a new id");
    w.stop().await.expect("the worker ends cleanly");
    s.stop().await;
}

/// A worker keeps its id across a coordinator restart (it is made under
/// the data folder's key), and the restarted coordinator shows it under the
/// name and slots it registered with, not as a blank one-slot worker.
#[tokio::test]
async fn a_worker_keeps_its_name_across_a_coordinator_restart() {
    let quick = |c: &mut portalfarm::farm::coordinator::CoordinatorConfig| {
        c.poll_wait = Duration::from_millis(50);
    };
    let s = Server::start(quick).await;
    let c = http();
    let reg: serde_json::Value = c
        .post(format!("{}/v1/worker/register", s.url))
        .json(&json!({"name": "w-kept", "slots": 3,
                      "renderer": portalfarm::render::version::renderer_id()}))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("registered");
    let id = reg["worker_id"].as_str().expect("worker id").to_string();
    let addr = s.addr;
    let dir = s.stop().await;
    let s = Server::start_at(addr, dir, quick).await;
    let r = c
        .post(format!("{}/v1/worker/leases", s.url))
        .json(&json!({"worker_id": id, "max": 1}))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 204, "no work, but a known worker");
    let list = farm_support::workers(&c, &s.url).await;
    let w = list
        .workers
        .iter()
        .find(|w| w.id == id)
        .unwrap_or_else(|| panic!("{id} not listed: {list:?}"));
    assert_eq!((w.name.as_str(), w.slots), ("w-kept", 3), "{w:?}");
    s.stop().await;
}

/// Who rendered a finished job is kept with it: the same `workers` after a
/// restart.
#[tokio::test]
async fn a_finished_jobs_workers_survive_a_restart() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let w = register(&c, &s.url).await;
    let mut scene = None;
    while let Some(l) = lease(&c, &s.url, &w.worker_id).await {
        let sc = match &scene {
            Some(sc) => sc,
            None => scene.insert(scene_for(&c, &s.url, &l.scene_hash).await),
        };
        assert_eq!(
            put_result(&c, &s.url, &l.lease_id, render_unit(sc, &l))
                .await
                .status(),
            200
        );
    }
    let done = job(&c, &s.url, &j.id).await;
    assert_eq!(done.state, JobState::Completed);
    assert_eq!(done.workers.len(), 1, "{:?}", done.workers);
    assert_eq!(done.workers[0].units, done.progress.units_total);
    let addr = s.addr;
    let dir = s.stop().await;
    let s = Server::start_at(addr, dir, |_| {}).await;
    assert_eq!(job(&c, &s.url, &j.id).await.workers, done.workers);
    s.stop().await;
}

/// Units a worker rendered before a coordinator restart stay its units in
/// the job's `workers`: each unit's row names its worker.
#[tokio::test]
async fn units_done_before_a_restart_stay_credited() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let w = register(&c, &s.url).await;
    let mut scene = None;
    let mut deliver = async |url: &str, n: usize| {
        for _ in 0..n {
            let Some(l) = lease(&c, url, &w.worker_id).await else {
                return;
            };
            let sc = match &scene {
                Some(sc) => sc,
                None => scene.insert(scene_for(&c, url, &l.scene_hash).await),
            };
            let r = put_result(&c, url, &l.lease_id, render_unit(sc, &l)).await;
            assert_eq!(r.status(), 200);
        }
    };
    deliver(&s.url, 5).await;
    let addr = s.addr;
    let dir = s.stop().await;
    let s = Server::start_at(addr, dir, |_| {}).await;
    deliver(&s.url, usize::MAX).await;
    let done = job(&c, &s.url, &j.id).await;
    assert_eq!(done.state, JobState::Completed);
    assert_eq!(done.workers.len(), 1, "{:?}", done.workers);
    assert_eq!(done.workers[0].worker_id, w.worker_id);
    assert_eq!(
        done.workers[0].units, done.progress.units_total,
        "{:?}",
        done.workers
    );
    s.stop().await;
}

/// The rows of job `id` still in the store under `dir`, and the units its
/// partial film holds, if it has one.
fn stored_rows(dir: &std::path::Path, id: &str) -> (u64, Option<u64>) {
    let c = rusqlite::Connection::open(dir.join("farm.sqlite3")).expect("open the store");
    let rows: i64 = c
        .query_row("SELECT count(*) FROM units WHERE job_id = ?1", [id], |r| {
            r.get(0)
        })
        .expect("count units");
    let done: Option<Vec<u8>> = c
        .query_row("SELECT done FROM partials WHERE job_id = ?1", [id], |r| {
            r.get(0)
        })
        .ok();
    let folded = done.map(|d| d.iter().map(|b| u64::from(b.count_ones())).sum());
    (rows as u64, folded)
}

/// Waits until the coordinator has folded a unit into a partial film
/// (folds run beside the results), for at most 20 s: a guard against a
/// hang, not a measure of speed.
async fn wait_for_a_fold(c: &reqwest::Client, url: &str) {
    let t0 = std::time::Instant::now();
    while metric(c, url, "portalfarm_units_folded_total").await < Some(1) {
        assert!(t0.elapsed() < Duration::from_secs(20), "no folds");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A running job's stored results fold into its partial film, and their
/// rows are deleted, so the store keeps about a film per job rather than a
/// result per unit. A restart resumes from the partial: the units it holds
/// stay done and credited, and the finished image is the local render's to
/// the byte, rows and partial having been merged in another grouping.
#[tokio::test]
async fn a_restart_resumes_from_folded_results() {
    // The threshold is then the film's 64 bytes a pixel (24 KiB), passed
    // every 20 or so units.
    let fold = |c: &mut portalfarm::farm::coordinator::CoordinatorConfig| c.fold_bytes = 0;
    let s = Server::start(fold).await;
    let c = http();
    let o = SettingsOverrides {
        spp: Some(24),
        samples_per_pass: Some(1),
        ..small()
    };
    let j = submit_ok(&c, &s.url, &o, 0).await;
    let total = j.progress.units_total;
    assert_eq!(total, 6 * 24);
    let w = register(&c, &s.url).await;
    let mut scene = None;
    let delivered = total / 2;
    for _ in 0..delivered {
        let l = lease(&c, &s.url, &w.worker_id).await.expect("unit");
        let sc = match &scene {
            Some(sc) => sc,
            None => scene.insert(scene_for(&c, &s.url, &l.scene_hash).await),
        };
        let r = put_result(&c, &s.url, &l.lease_id, render_unit(sc, &l)).await;
        assert_eq!(r.status(), 200);
    }
    // Folds run beside the results: wait for one (whatever else is under
    // way lands or not; the store's count is checked below).
    wait_for_a_fold(&c, &s.url).await;
    let addr = s.addr;
    let dir = s.stop().await;
    let (rows, folded) = stored_rows(dir.path(), &j.id);
    let folded = folded.expect("a partial film was stored");
    assert_eq!(rows + folded, delivered, "each unit is folded or kept");
    assert!(
        folded > 0 && rows < delivered,
        "{rows} of {delivered} rows are left"
    );

    let s = Server::start_at(addr, dir, fold).await;
    let back = job(&c, &s.url, &j.id).await;
    assert_eq!(back.progress.units_done, delivered);
    assert_eq!(back.workers.len(), 1, "{:?}", back.workers);
    assert_eq!(back.workers[0].units, delivered);
    // The rest by real workers, whose results come in batches.
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let workers = farm_support::spawn_workers(&s.url, 2, "w", &stop_rx);
    let done = farm_support::wait_ended(&c, &s.url, &j.id).await;
    let _ = stop_tx.send(true);
    for h in workers {
        h.await.expect("join").expect("worker ok");
    }
    assert_eq!(done.state, JobState::Completed);
    let credited: u64 = done.workers.iter().map(|w| w.units).sum();
    assert_eq!(credited, total, "{:?}", done.workers);
    let (_, film) = local_render(SCENE, &o);
    let same = image_pfm(&c, &s.url, &j.id).await == pfm(&film);
    assert!(same, "the farm's image differs from the local render");
    let dir = s.stop().await;
    assert_eq!(
        stored_rows(dir.path(), &j.id),
        (0, None),
        "the end removes both"
    );
}

/// Clipped samples (the ball lit from 0.15 in front by a point light of
/// 1e9 W/sr, past the film's 2^31) are counted by the farm as by a local
/// render: from results,
/// from the stored rows and folded partial a restart resumes from, and from
/// a finished job's stored summary after another restart. The farm's own
/// scene counts none.
#[tokio::test]
async fn clipped_samples_are_counted_through_folds_and_restarts() {
    use portalfarm::render::{Limits, TileBuffer, render_frame};
    let bright = format!("{SCENE}pointlight 0 1 0.65  1e9 1e9 1e9\n");
    let fold = |c: &mut portalfarm::farm::coordinator::CoordinatorConfig| c.fold_bytes = 0;
    let o = SettingsOverrides {
        spp: Some(24),
        samples_per_pass: Some(1),
        ..small()
    };
    let c = http();
    for (text, clips) in [(bright.as_str(), true), (SCENE, false)] {
        let desc = portalfarm::scene::parse::parse_str(text, None).expect("scene");
        let settings = o
            .resolve(&desc.defaults, &Limits::default())
            .expect("settings");
        let scene = Scene::build(&desc).expect("builds");
        let local = render_frame(&scene, &settings, &|_| {}).1.clipped;
        assert_eq!(local > 0, clips, "{local} clipped locally");

        let s = Server::start(fold).await;
        let r = submit(&c, &s.url, json!({"scene": text, "settings": o})).await;
        assert_eq!(r.status(), 201);
        let j: Job = r.json().await.expect("job");
        let w = register(&c, &s.url).await;
        let mut sent = 0;
        for _ in 0..j.progress.units_total / 2 {
            let l = lease(&c, &s.url, &w.worker_id).await.expect("unit");
            let body = render_unit(&scene, &l);
            sent += TileBuffer::decode(&body, l.rect).expect("decode").clipped;
            let r = put_result(&c, &s.url, &l.lease_id, body).await;
            assert_eq!(r.status(), 200);
        }
        assert_eq!(job(&c, &s.url, &j.id).await.clipped_count, sent);
        wait_for_a_fold(&c, &s.url).await;
        let addr = s.addr;
        let dir = s.stop().await;
        let (rows, folded) = stored_rows(dir.path(), &j.id);
        let half = j.progress.units_total / 2;
        assert!(
            folded.is_some_and(|f| f > 0 && rows + f == half),
            "{rows} rows and {folded:?} folded of {half}"
        );

        let s = Server::start_at(addr, dir, fold).await;
        assert_eq!(job(&c, &s.url, &j.id).await.clipped_count, sent);
        let w = register(&c, &s.url).await;
        while let Some(l) = lease(&c, &s.url, &w.worker_id).await {
            let r = put_result(&c, &s.url, &l.lease_id, render_unit(&scene, &l)).await;
            assert_eq!(r.status(), 200);
        }
        let done = farm_support::wait_ended(&c, &s.url, &j.id).await;
        assert_eq!(done.state, JobState::Completed);
        assert_eq!(done.clipped_count, local);
        let dir = s.stop().await;

        let s = Server::start_at(addr, dir, |_| {}).await;
        let ended = job(&c, &s.url, &j.id).await;
        assert_eq!(
            (ended.state, ended.clipped_count),
            (JobState::Completed, local)
        );
        s.stop().await;
    }
}

/// Leases from before a restart name their worker when it says who it is:
/// a heartbeat that takes one back shows the worker rendering it (not
/// idle) and credits it with the unit, and a result sent alone by `PUT`
/// with no heartbeat first is credited to its sender. Without
/// `?worker_id=` both units were credited to nobody.
#[tokio::test]
async fn leases_from_before_a_restart_are_credited_to_who_says_so() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let w = register(&c, &s.url).await;
    let beaten = lease(&c, &s.url, &w.worker_id).await.expect("unit");
    let sent = lease(&c, &s.url, &w.worker_id).await.expect("unit");
    let addr = s.addr;
    let dir = s.stop().await;
    let s = Server::start_at(addr, dir, |_| {}).await;
    let url = &s.url;
    let hb: HeartbeatReply = c
        .post(format!(
            "{url}/v1/worker/leases/{}/heartbeat?worker_id={}",
            beaten.lease_id, w.worker_id
        ))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("heartbeat");
    assert!(!hb.cancel, "{hb:?}");
    let list = farm_support::workers(&c, url).await;
    let me = list
        .workers
        .iter()
        .find(|v| v.id == w.worker_id)
        .expect("the worker is listed");
    assert_eq!(
        me.state,
        portalfarm::farm::protocol::WorkerState::Rendering,
        "{me:?}"
    );
    assert_eq!(
        me.current.iter().map(|u| u.unit).collect::<Vec<_>>(),
        [beaten.unit],
        "{me:?}"
    );
    let sc = scene_for(&c, url, &beaten.scene_hash).await;
    let r = put_result(&c, url, &beaten.lease_id, render_unit(&sc, &beaten)).await;
    assert_eq!(r.status(), 200);
    let r = c
        .put(format!(
            "{url}/v1/worker/leases/{}/result?worker_id={}",
            sent.lease_id, w.worker_id
        ))
        .header("content-type", "application/octet-stream")
        .body(render_unit(&sc, &sent))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 200);
    while let Some(l) = lease(&c, url, &w.worker_id).await {
        let r = put_result(&c, url, &l.lease_id, render_unit(&sc, &l)).await;
        assert_eq!(r.status(), 200);
    }
    let done = job(&c, url, &j.id).await;
    assert_eq!(done.state, JobState::Completed);
    assert_eq!(done.workers.len(), 1, "{:?}", done.workers);
    assert_eq!(
        done.workers[0].units, done.progress.units_total,
        "{:?}",
        done.workers
    );
    // Only `worker_id` may be asked, and only a valid one.
    for q in ["worker=x", "worker_id="] {
        let r = c
            .post(format!(
                "{url}/v1/worker/leases/{}/heartbeat?{q}",
                sent.lease_id
            ))
            .send()
            .await
            .expect("send");
        err(r, 400, "bad_request").await;
    }
    s.stop().await;
}

/// The image of a running job bigger than one copy band (the coordinator
/// copies a live film a band of rows at a time, 16 384 pixels, outside its
/// lock) is exactly the units merged so far: the whole frame (two bands),
/// rectangles of two bands (one inset from every edge) and of one.
#[tokio::test]
async fn a_running_jobs_image_is_its_merged_units_band_by_band() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let o = SettingsOverrides {
        width: Some(200),
        height: Some(130),
        spp: Some(1),
        tile: Some(64),
        samples_per_pass: Some(1),
        ..Default::default()
    };
    let j = submit_ok(&c, url, &o, 0).await;
    let w = register(&c, url).await;
    let (settings, _) = local_render(SCENE, &o);
    let mut expected = portalfarm::render::Film::new(200, 130);
    let mut scene = None;
    for _ in 0..7 {
        let l = lease(&c, url, &w.worker_id).await.expect("unit");
        let sc = match &scene {
            Some(s) => s,
            None => scene.insert(scene_for(&c, url, &l.scene_hash).await),
        };
        let body = render_unit(sc, &l);
        expected.merge(&portalfarm::render::TileBuffer::decode(&body, l.rect).expect("tile"));
        put_result(&c, url, &l.lease_id, body).await;
    }
    assert_eq!(settings.width, 200);
    assert!(!job(&c, url, &j.id).await.state.is_terminal());
    let id = j.id.as_str();
    let get = |q: String| {
        let c = c.clone();
        async move {
            let r = c
                .get(format!("{url}/v1/jobs/{id}/image?format=pfm{q}"))
                .send()
                .await
                .expect("send");
            assert_eq!(r.status(), 200);
            r.bytes().await.expect("bytes").to_vec()
        }
    };
    assert_eq!(get(String::new()).await, pfm(&expected), "whole frame");
    for r in [
        Rect::new(10, 5, 190, 125),
        Rect::new(0, 0, 200, 120),
        Rect::new(10, 70, 190, 100),
        Rect::new(199, 0, 200, 130),
    ] {
        let q = format!("&x0={}&y0={}&x1={}&y1={}", r.x0, r.y0, r.x1, r.y1);
        let want = portalfarm::render::output::crop(&expected, r).expect("crop");
        assert_eq!(get(q).await, pfm(&want), "{r}");
    }
    s.stop().await;
}

/// Waits (up to 20 s) until the store says job `id` is in `state`: a
/// failed job-end write's retry has landed.
async fn wait_stored(db: &std::path::Path, id: &str, state: &str) {
    let t0 = std::time::Instant::now();
    while stored_state(db, id).as_deref() != Some(state) {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the retry never landed"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

fn stored_state(db: &std::path::Path, id: &str) -> Option<String> {
    rusqlite::Connection::open(db)
        .and_then(|c| c.query_row("SELECT state FROM jobs WHERE id = ?1", [id], |r| r.get(0)))
        .ok()
}

/// A job end whose write fails (SQLite itself refuses it here: a trigger
/// added from outside aborts the update) is not lost: the cancel answers
/// 503, so does a repeated cancel while the store still refuses, and once
/// the store takes writes again the reaper's retry lands it, so a restart
/// finds the job canceled.
#[tokio::test]
async fn a_failed_job_end_write_is_retried_until_it_lands() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let w = register(&c, &s.url).await;
    let l = lease(&c, &s.url, &w.worker_id).await.expect("unit");
    let sc = scene_for(&c, &s.url, &l.scene_hash).await;
    put_result(&c, &s.url, &l.lease_id, render_unit(&sc, &l)).await;
    let db = s.dir.path().join("farm.sqlite3");
    let fault = rusqlite::Connection::open(&db).expect("db");
    fault
        .execute_batch(
            "CREATE TRIGGER refuse_end BEFORE UPDATE OF state ON jobs
             WHEN NEW.state = 'canceled'
             BEGIN SELECT RAISE(ABORT, 'injected: disk refuses'); END;",
        )
        .expect("trigger");
    let cancel = || c.delete(format!("{}/v1/jobs/{}", s.url, j.id)).send();
    err(cancel().await.expect("send"), 503, "unavailable").await;
    assert_eq!(job(&c, &s.url, &j.id).await.state, JobState::Canceled);
    err(cancel().await.expect("send"), 503, "unavailable").await;
    // Past the first back-off (1 s), the reaper's retries fail too.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_ne!(stored_state(&db, &j.id).as_deref(), Some("canceled"));
    fault
        .execute_batch("DROP TRIGGER refuse_end")
        .expect("drop trigger");
    drop(fault);
    // Back-off doubles from 1 s: the next retry is at most 4 s away.
    wait_stored(&db, &j.id, "canceled").await;
    let dir = s.stop().await;
    let s = Server::start_in(dir, |_| {}).await;
    assert_eq!(job(&c, &s.url, &j.id).await.state, JobState::Canceled);
    assert!(lease(&c, &s.url, &w.worker_id).await.is_none());
    s.stop().await;
}

/// A job found ended while the store is restored (here its scene is gone)
/// whose end the store then refuses to write (a full disk, often why the
/// end was not written before) does not keep the coordinator from
/// starting: it serves, the job reads failed, and the reaper's retry lands
/// the end once the store takes writes again. The failed write stopped
/// the start with "stored data is corrupt".
#[tokio::test]
async fn a_job_end_the_store_refuses_at_start_does_not_stop_the_start() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let j = submit_ok(&c, &s.url, &small(), 0).await;
    let dir = s.stop().await;
    let db = dir.path().join("farm.sqlite3");
    let fault = rusqlite::Connection::open(&db).expect("db");
    fault
        .execute_batch(
            "DELETE FROM scenes;
             CREATE TRIGGER refuse_end BEFORE UPDATE OF state ON jobs
             BEGIN SELECT RAISE(ABORT, 'injected: disk refuses'); END;",
        )
        .expect("fault");
    let s = Server::start_in(dir, |_| {}).await;
    let ready = c
        .get(format!("{}/readyz", s.url))
        .send()
        .await
        .expect("the coordinator serves");
    assert_eq!(ready.status(), 200);
    assert_eq!(job(&c, &s.url, &j.id).await.state, JobState::Failed);
    assert_ne!(stored_state(&db, &j.id).as_deref(), Some("failed"));
    fault
        .execute_batch("DROP TRIGGER refuse_end")
        .expect("drop trigger");
    drop(fault);
    wait_stored(&db, &j.id, "failed").await;
    s.stop().await;
}

/// Unfinished jobs hold at most `max_open_units` work units between them:
/// each unit's state exists from the submission on, and any number of
/// queued jobs used to be taken. Past the bound a job is a 503 with the
/// count and a Retry-After; once a job ends there is room again. A job
/// larger than the bound on its own could never be taken: a 422.
#[tokio::test]
async fn unfinished_jobs_hold_a_bounded_number_of_units() {
    // small(): 3 x 2 tiles, 2 passes: 12 units.
    let s = Server::start(|c| c.max_open_units = 20).await;
    let c = http();
    let first = submit_ok(&c, &s.url, &small(), 0).await;
    assert_eq!(first.progress.units_total, 12);
    let r = submit(&c, &s.url, json!({"scene": SCENE, "settings": small()})).await;
    assert_eq!(
        r.headers().get("retry-after").and_then(|v| v.to_str().ok()),
        Some("30")
    );
    let e = err(r, 503, "queue_full").await;
    assert!(e.detail.contains("12 work units"), "{}", e.detail);
    let big = SettingsOverrides {
        tile: Some(4),
        ..small()
    };
    err(
        submit(&c, &s.url, json!({"scene": SCENE, "settings": big})).await,
        422,
        "invalid_settings",
    )
    .await;
    cancel(&c, &s.url, &first.id).await;
    submit_ok(&c, &s.url, &small(), 0).await;
    s.stop().await;
}

/// Unfinished jobs are bounded in number (a one-unit job still holds its
/// entry) and in the scene bytes they hold, each scene once: jobs of a
/// scene already held add nothing, a new scene past the bound is a 503
/// until jobs end, and one larger than the bound alone a 413.
#[tokio::test]
async fn unfinished_jobs_are_bounded_in_number_and_scene_bytes() {
    use portalfarm::farm::scene_io::{canonical_json, parse_scene};
    let c = http();
    let s = Server::start(|c| c.max_open_jobs = 2).await;
    let first = submit_ok(&c, &s.url, &small(), 0).await;
    submit_ok(&c, &s.url, &small(), 0).await;
    let r = submit(&c, &s.url, json!({"scene": SCENE, "settings": small()})).await;
    let e = err(r, 503, "queue_full").await;
    assert!(e.detail.contains("2 jobs are unfinished"), "{}", e.detail);
    cancel(&c, &s.url, &first.id).await;
    submit_ok(&c, &s.url, &small(), 0).await;
    s.stop().await;

    let bytes = canonical_json(&parse_scene(SCENE).expect("scene")).len() as u64;
    let s = Server::start(|c| c.max_open_scene_bytes = bytes * 3 / 2).await;
    submit_ok(&c, &s.url, &small(), 0).await;
    submit_ok(&c, &s.url, &small(), 0).await;
    let other = format!("{SCENE}\nsphere 9 9 9 0.5 white\n");
    let r = submit(&c, &s.url, json!({"scene": other, "settings": small()})).await;
    let e = err(r, 503, "queue_full").await;
    assert!(e.detail.contains("bytes of scenes"), "{}", e.detail);
    s.stop().await;
    let s = Server::start(|c| c.max_open_scene_bytes = bytes - 1).await;
    let r = submit(&c, &s.url, json!({"scene": SCENE, "settings": small()})).await;
    err(r, 413, "too_large").await;
    s.stop().await;
}

/// A job whose stored settings cannot be read is skipped at restore, and
/// its number and key stay taken: the next submission was given the same
/// number, met the store's unique index and got 503, and so did every
/// retry with the job's key. The key's retry is now a 409 that says why.
#[tokio::test]
async fn a_job_skipped_at_restore_keeps_its_number_and_key() {
    skipped_job_keeps_its_key("UPDATE jobs SET settings = '{' WHERE id = ?1").await;
}

/// So does a job skipped at load for a negative seq (its key's retries
/// got the unique index's 503).
#[tokio::test]
async fn a_job_skipped_for_its_seq_keeps_its_key() {
    skipped_job_keeps_its_key("UPDATE jobs SET seq = -1 WHERE id = ?1").await;
}

/// Submits two jobs, the second with a key; damages the second's row with
/// `damage` (its id as `?1`) and restarts; then expects a new job to be
/// accepted and the key's retry to get a 409 that says why.
async fn skipped_job_keeps_its_key(damage: &str) {
    let s = Server::start(|_| {}).await;
    let c = http();
    submit_ok(&c, &s.url, &small(), 0).await;
    let keyed = || {
        c.post(format!("{}/v1/jobs", s.url))
            .header("idempotency-key", "key-b")
            .json(&json!({"scene": SCENE, "settings": small()}))
            .send()
    };
    let r = keyed().await.expect("send");
    assert_eq!(r.status(), 201);
    let last: Job = r.json().await.expect("job");
    let dir = s.stop().await;
    rusqlite::Connection::open(dir.path().join("farm.sqlite3"))
        .and_then(|db| db.execute(damage, [&last.id]))
        .expect("row damaged");
    let s = Server::start_in(dir, |_| {}).await;
    let next = submit(&c, &s.url, json!({"scene": SCENE, "settings": small()})).await;
    assert_eq!(next.status(), 201);
    let retry = c
        .post(format!("{}/v1/jobs", s.url))
        .header("idempotency-key", "key-b")
        .json(&json!({"scene": SCENE, "settings": small()}))
        .send()
        .await
        .expect("send");
    let e = err(retry, 409, "conflict").await;
    assert!(e.detail.contains("could not restore"), "{}", e.detail);
    s.stop().await;
}

/// The reaper does not wait for the job-end writes it starts. It did: a
/// write held up by the store (here another connection holds the write
/// lock, so the store's writer waits its 5 s busy timeout) stopped every
/// other lease from expiring meanwhile, and the late tick that followed
/// read as the whole process standing still, which renewed every lease,
/// a silent worker's too.
#[tokio::test]
async fn leases_expire_on_time_while_a_job_end_write_waits() {
    // Long enough that a reaper tick late under load (which renews every
    // lease, as after a stall) is rare, short against the 5 s wait.
    let lease_time = Duration::from_secs(1);
    let s = Server::start(|c| {
        c.sched.lease = lease_time;
        c.sched.max_unit_failures = 1;
        c.poll_wait = Duration::from_millis(50);
    })
    .await;
    let c = http();
    let one_unit = SettingsOverrides {
        width: Some(8),
        height: Some(8),
        spp: Some(2),
        tile: Some(8),
        samples_per_pass: Some(2),
        ..Default::default()
    };
    let a = submit_ok(&c, &s.url, &one_unit, 1).await;
    let b = submit_ok(&c, &s.url, &one_unit, 0).await;
    let (w1, w2) = (register(&c, &s.url).await, register(&c, &s.url).await);
    let db = s.dir.path().join("farm.sqlite3");
    let lock = rusqlite::Connection::open(&db).expect("db");
    lock.execute_batch("BEGIN EXCLUSIVE").expect("write lock");
    let t0 = std::time::Instant::now();
    let la = lease(&c, &s.url, &w1.worker_id).await.expect("a unit");
    assert_eq!(la.job_id, a.id);
    tokio::time::sleep(lease_time / 2).await;
    let lb = lease(&c, &s.url, &w2.worker_id).await.expect("b unit");
    assert_eq!(lb.job_id, b.id);
    // Neither worker is heard from again. A's lease expires first, which
    // fails A, whose end's write waits for the lock; B's expires a half
    // lease later.
    wait_for_expiries(&c, &s.url, 2).await;
    let took = t0.elapsed();
    lock.execute_batch("ROLLBACK").expect("unlock");
    // 1.5 leases when on time; the reaper waiting for the write made it
    // at least the store's 5 s busy timeout past the first expiry (6 s).
    // The bound lies between the two, with room for three stall renewals.
    assert!(
        took < lease_time * 5,
        "the second lease expired {took:?} after the first was granted (leases of {lease_time:?})"
    );
    assert_eq!(job(&c, &s.url, &b.id).await.state, JobState::Failed);
    s.stop().await;
}

/// Without tokens a page on another site cannot submit (a `POST` without
/// a media type needs no preflight), nor a DNS name rebound to loopback
/// read or register: 403 on both APIs, while a local client passes.
#[tokio::test]
async fn without_tokens_other_sites_and_host_names_are_refused() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let body = json!({"scene": SCENE, "settings": small()}).to_string();
    let r = c
        .post(format!("{}/v1/jobs", s.url))
        .header("sec-fetch-site", "cross-site")
        .body(body.clone())
        .send()
        .await
        .expect("send");
    err(r, 403, "forbidden").await;
    for path in ["/v1/jobs", "/v1/worker/scenes/x"] {
        let r = c
            .get(format!("{}{path}", s.url))
            .header("host", "rebind.example.com")
            .send()
            .await
            .expect("send");
        err(r, 403, "forbidden").await;
    }
    assert!(
        list(&c, &format!("{}/v1/jobs", s.url))
            .await
            .jobs
            .is_empty()
    );
    let r = c
        .post(format!("{}/v1/jobs", s.url))
        .body(body)
        .send()
        .await
        .expect("send");
    assert_eq!(
        r.status().as_u16(),
        201,
        "a local client without a media type"
    );
    s.stop().await;
}

/// Submissions whose store writes are in flight count against
/// `--max-open-units`: two that fit one at a time only, sent together while
/// the store is locked, get one 503 `queue_full` at once (both passed the
/// check, which counted only queued jobs, and both were queued: 50 such of
/// a million units each held 50 Mi against a bound of 4 Mi), and the
/// other its job once the write lands.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn submissions_in_flight_count_against_the_queue_bound() {
    // small(): 12 units; room for one.
    let s = Server::start(|c| c.max_open_units = 20).await;
    let c = http();
    // Answered once the coordinator has opened its store: locked before
    // that, on a loaded machine, its start failed on the lock.
    assert!(
        list(&c, &format!("{}/v1/jobs", s.url))
            .await
            .jobs
            .is_empty()
    );
    let db = s.dir.path().join("farm.sqlite3");
    let lock = rusqlite::Connection::open(&db).expect("db");
    lock.execute_batch("BEGIN EXCLUSIVE").expect("write lock");
    let body = json!({"scene": SCENE, "settings": small()});
    let mut both: futures::stream::FuturesUnordered<_> =
        (0..2).map(|_| submit(&c, &s.url, body.clone())).collect();
    use futures::StreamExt;
    let first = tokio::time::timeout(Duration::from_secs(10), both.next())
        .await
        .expect("one answered while the store is locked")
        .expect("an answer");
    err(first, 503, "queue_full").await;
    lock.execute_batch("ROLLBACK").expect("unlock");
    let second = tokio::time::timeout(Duration::from_secs(30), both.next())
        .await
        .expect("the other answered")
        .expect("an answer");
    assert_eq!(second.status().as_u16(), 201);
    let jobs = list(&c, &format!("{}/v1/jobs", s.url)).await.jobs;
    assert_eq!(jobs.len(), 1);
    // The queued job's units are its own now, not reserved as well: once
    // it ends there is room again.
    let r = c
        .delete(format!("{}/v1/jobs/{}", s.url, jobs[0].id))
        .send()
        .await
        .expect("cancel");
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(submit(&c, &s.url, body).await.status().as_u16(), 201);
    drop(both);
    s.stop().await;
}

/// The results that start a job arrive together; each used to make a whole
/// film of its own before all but one were thrown away (32 results on a
/// 2048x2048 job peaked at 6.7 GB for one 268 MB film). One is made.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn results_that_start_a_job_together_make_one_film() {
    // Room for one whole frame of images at a time: the fetches below take
    // turns.
    let s = Server::start(|c| c.limits.max_pixels = 1024 * 1024).await;
    let c = http();
    let url = &s.url;
    let o = SettingsOverrides {
        width: Some(1024),
        height: Some(1024),
        spp: Some(1),
        tile: Some(32),
        ..Default::default()
    };
    submit_ok(&c, url, &o, 0).await;
    let w = register(&c, url).await;
    let r = lease_many(&c, url, &w.worker_id, 32).await;
    let leases = r.json::<LeaseBatch>().await.expect("leases").leases;
    assert_eq!(leases.len(), 32);
    let scene = scene_for(&c, url, &leases[0].scene_hash).await;
    let bodies: Vec<(String, Vec<u8>)> = leases
        .iter()
        .map(|l| (l.lease_id.clone(), render_unit(&scene, l)))
        .collect();
    let sent = futures::future::join_all(bodies.into_iter().map(|(id, body)| {
        let c = &c;
        async move { put_result(c, url, &id, body).await.status() }
    }))
    .await;
    assert!(sent.iter().all(|st| st.as_u16() == 200), "{sent:?}");
    let made = metric(&c, url, "portalfarm_films_made_total").await;
    assert_eq!(made, Some(1));
    // Whole-frame images wait their turn for memory, and all are answered.
    let fetched = futures::future::join_all((0..4).map(|_| async {
        let r = c
            .get(format!(
                "{url}/v1/jobs/{}/image?format=pfm",
                leases[0].job_id
            ))
            .send()
            .await
            .expect("send");
        (
            r.status().as_u16(),
            r.bytes().await.map(|b| b.len()).unwrap_or(0),
        )
    }))
    .await;
    assert!(
        fetched
            .iter()
            .all(|&(st, n)| st == 200 && n > 1024 * 1024 * 12),
        "{fetched:?}"
    );
    s.stop().await;
}
