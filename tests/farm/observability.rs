//! The dashboard's API and the operator's view: `/`, `/v1/scenes`,
//! `/v1/workers`, `/metrics`, image rectangles, and which token opens what.

use crate::farm_support;

use std::time::Duration;

use farm_support::{SCENE, Server, http, image_pfm, small, wait_ended};
use portalfarm::farm::protocol::{ErrorBody, Job, JobState, SceneList, WorkerState};
use portalfarm::farm::worker::{self, WorkerConfig};
use serde_json::json;

fn spawn_worker(url: &str, token: Option<&str>) -> tokio::sync::oneshot::Sender<()> {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let cfg = WorkerConfig {
        coordinator: url.to_string(),
        token: token.map(String::from),
        threads: 2,
        name: "obs-worker".into(),
        ca_cert: None,
        connect_to: None,
    };
    tokio::spawn(worker::run(cfg, async move {
        let _ = rx.await;
    }));
    tx
}

fn metric(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(series)?.strip_prefix(' ')?.parse().ok())
        .unwrap_or_else(|| panic!("no series {series} in\n{text}"))
}

/// A server with both tokens: `client-secret` and `worker-secret`.
async fn tokened() -> Server {
    Server::start(|c| {
        c.client_token = Some("client-secret".into());
        c.worker_token = Some("worker-secret".into());
    })
    .await
}

#[tokio::test]
async fn dashboard_assets_are_served_without_a_token() {
    let s = tokened().await;
    let c = http();
    for (path, media, needle) in [
        ("/", "text/html", "portalfarm"),
        ("/dashboard/app.js", "text/javascript", "sessionStorage"),
        ("/dashboard/app.css", "text/css", "body"),
    ] {
        let r = c
            .get(format!("{}{path}", s.url))
            .send()
            .await
            .expect("send");
        assert_eq!(r.status(), 200, "{path}");
        let ct = r.headers()["content-type"]
            .to_str()
            .expect("ascii")
            .to_string();
        assert!(ct.starts_with(media), "{path}: {ct}");
        assert!(r.headers().contains_key("content-security-policy"));
        let body = r.text().await.expect("text");
        assert!(body.contains(needle), "{path}");
        // The assets carry no secret.
        assert!(!body.contains("client-secret") && !body.contains("worker-secret"));
    }
    s.stop().await;
}

#[tokio::test]
async fn scenes_lists_every_bundled_scene_and_each_submits() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let list: SceneList = c
        .get(format!("{}/v1/scenes", s.url))
        .send()
        .await
        .expect("send")
        .json()
        .await
        .expect("scene list");
    let names: Vec<&str> = list.scenes.iter().map(|s| s.name.as_str()).collect();
    for want in ["basic", "hallway", "spheres", "aerial"] {
        assert!(names.contains(&want), "{names:?}");
    }
    let on_disk = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/scenes"))
        .expect("scenes dir")
        .filter_map(|e| e.ok())
        .filter(|e| e.path().extension().is_some_and(|x| x == "obj"))
        .count();
    assert_eq!(list.scenes.len(), on_disk, "every scenes/*.obj is bundled");
    for sc in &list.scenes {
        assert!(!sc.description.is_empty(), "{} has a description", sc.name);
        let r = c
            .post(format!("{}/v1/jobs", s.url))
            .json(&json!({"scene": sc.text, "settings": {"width": 8, "height": 8, "spp": 1}}))
            .send()
            .await
            .expect("send");
        assert_eq!(r.status(), 201, "{} is accepted", sc.name);
    }
    s.stop().await;
}

#[tokio::test]
async fn workers_metrics_and_image_rectangles_after_a_job() {
    let s = Server::start(|_| {}).await;
    let c = http();
    let url = &s.url;
    let stop = spawn_worker(url, None);
    let r = c
        .post(format!("{url}/v1/jobs"))
        .json(&json!({"scene": SCENE, "settings": small(), "name": "obs"}))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 201);
    let job: Job = r.json().await.expect("job");
    let done = wait_ended(&c, url, &job.id).await;
    assert_eq!(done.state, JobState::Completed);
    assert_eq!(done.workers.len(), 1, "{:?}", done.workers);
    assert_eq!(done.workers[0].name, "obs-worker");
    assert_eq!(done.workers[0].units, done.progress.units_total);

    let wl = farm_support::workers(&c, url).await;
    assert_eq!(wl.workers.len(), 1);
    let w = &wl.workers[0];
    assert_eq!(w.name, "obs-worker");
    assert_eq!(w.state, WorkerState::Idle);
    assert!(w.current.is_empty());
    assert_eq!(w.units_done, done.progress.units_total);
    assert_eq!(w.samples_done, done.progress.samples_total);
    assert!(w.samples_per_second.is_some_and(|r| r > 0.0));

    let r = c.get(format!("{url}/metrics")).send().await.expect("send");
    assert_eq!(r.status(), 200);
    assert!(
        r.headers()["content-type"]
            .to_str()
            .expect("ascii")
            .starts_with("text/plain; version=0.0.4")
    );
    let text = r.text().await.expect("text");
    let units = done.progress.units_total as f64;
    assert_eq!(metric(&text, "portalfarm_jobs{state=\"completed\"}"), 1.0);
    assert_eq!(metric(&text, "portalfarm_jobs{state=\"running\"}"), 0.0);
    assert_eq!(
        metric(&text, "portalfarm_units_total{event=\"completed\"}"),
        units
    );
    assert!(metric(&text, "portalfarm_units_total{event=\"leased\"}") >= units);
    assert_eq!(
        metric(&text, "portalfarm_units_total{event=\"expired\"}"),
        0.0
    );
    assert_eq!(
        metric(&text, "portalfarm_units_total{event=\"failed\"}"),
        0.0
    );
    assert_eq!(
        metric(&text, "portalfarm_samples_total"),
        done.progress.samples_total as f64
    );
    assert!(metric(&text, "portalfarm_rays_total") >= done.progress.samples_total as f64);
    assert_eq!(metric(&text, "portalfarm_workers{state=\"idle\"}"), 1.0);
    assert_eq!(metric(&text, "portalfarm_database_up"), 1.0);
    assert_eq!(metric(&text, "portalfarm_disk_full"), 0.0);
    let info = format!(
        "portalfarm_build_info{{version=\"{}\",renderer=\"{}\"}}",
        env!("CARGO_PKG_VERSION"),
        portalfarm::render::version::renderer_id()
    );
    assert_eq!(metric(&text, &info), 1.0);
    assert_eq!(metric(&text, "portalfarm_unit_render_seconds_count"), units);
    // Units granted with results are not timed: at most every unit leased.
    let timed = metric(&text, "portalfarm_lease_latency_seconds_count");
    assert!(timed >= 1.0, "{timed}");
    assert!(timed <= metric(&text, "portalfarm_units_total{event=\"leased\"}"));
    // One durable write per result batch (and per job record), not per unit.
    assert!(metric(&text, "portalfarm_db_write_seconds_count") >= 1.0);
    assert_eq!(
        metric(&text, "portalfarm_unit_render_seconds_bucket{le=\"+Inf\"}"),
        units
    );
    // Every sample line belongs to a declared family.
    for l in text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty())
    {
        let name = l.split(['{', ' ']).next().unwrap_or("");
        let family = name
            .trim_end_matches("_bucket")
            .trim_end_matches("_sum")
            .trim_end_matches("_count");
        assert!(
            text.contains(&format!("# TYPE {name} "))
                || text.contains(&format!("# TYPE {family} ")),
            "{l}"
        );
    }

    // A rectangle of the image is that part of the whole image.
    let whole = image_pfm(&c, url, &job.id).await;
    let part = c
        .get(format!(
            "{url}/v1/jobs/{}/image?format=pfm&x0=8&y0=4&x1=20&y1=16",
            job.id
        ))
        .send()
        .await
        .expect("send");
    assert_eq!(part.status(), 200);
    let part = part.bytes().await.expect("bytes");
    let pfm_px = |b: &[u8], w: usize, h: usize, x: usize, y: usize| -> [u8; 12] {
        let head = format!("PF\n{w} {h}\n-1.0\n").len();
        let row = h - 1 - y; // PFM rows run bottom to top
        let at = head + (row * w + x) * 12;
        b[at..at + 12].try_into().expect("12 bytes")
    };
    let (w, h) = (done.settings.width as usize, done.settings.height as usize);
    for y in 4..16 {
        for x in 8..20 {
            assert_eq!(
                pfm_px(&part, 12, 12, x - 8, y - 4),
                pfm_px(&whole, w, h, x, y),
                "pixel {x},{y}"
            );
        }
    }
    let png = c
        .get(format!(
            "{url}/v1/jobs/{}/image?x0=0&y0=0&x1=8&y1=8",
            job.id
        ))
        .send()
        .await
        .expect("send");
    assert_eq!(png.headers()["content-type"], "image/png");
    for bad in [
        "x0=0&y0=0&x1=8",
        "x0=0&y0=0&x1=999&y1=8",
        "x0=8&y0=0&x1=8&y1=8",
        "x0=-1&y0=0&x1=8&y1=8",
        "x0=a&y0=0&x1=8&y1=8",
    ] {
        let r = c
            .get(format!("{url}/v1/jobs/{}/image?{bad}", job.id))
            .send()
            .await
            .expect("send");
        assert_eq!(r.status(), 400, "{bad}");
        let b: ErrorBody = r.json().await.expect("error body");
        assert_eq!(b.error, "bad_request");
    }
    // A worker that stops says so, and is listed offline at once (it was
    // idle for a long poll and a lease after it was gone).
    // (Silence alone would take the default long poll and lease.)
    let silence = portalfarm::farm::coordinator::CoordinatorConfig::new("unused").offline_after();
    assert!(silence >= Duration::from_secs(10), "{silence:?}");
    let _ = stop.send(());
    let t0 = std::time::Instant::now();
    loop {
        let wl = farm_support::workers(&c, url).await;
        if wl.workers[0].state == WorkerState::Offline {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "still {:?}",
            wl.workers[0].state
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    for (state, want) in [("offline", 1), ("idle", 0)] {
        let series = format!("portalfarm_workers{{state=\"{state}\"}}");
        assert_eq!(
            farm_support::metric(&c, url, &series).await,
            Some(want),
            "{state}"
        );
    }
    // An id it does not know is a 404.
    let r = c
        .delete(format!("{url}/v1/worker/workers/w_nobody"))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 404);
    s.stop().await;
}

/// What the API document says of refusals is what the server does: every
/// operation it lists a 401 for answers 401 without a token, and every one
/// it lists a 415 for answers 415 to a body of another media type.
#[tokio::test]
async fn the_documented_refusals_are_the_servers() {
    use portalfarm::farm::coordinator::openapi::ApiDoc;
    use utoipa::OpenApi;
    let s = tokened().await;
    let c = http();
    let doc = ApiDoc::openapi();
    let (mut unauthorized, mut unsupported) = (0, 0);
    for (path, item) in &doc.paths.paths {
        let concrete = path.replace("{id}", "x").replace("{hash}", "x");
        let ops = [
            ("GET", item.get.as_ref()),
            ("PUT", item.put.as_ref()),
            ("POST", item.post.as_ref()),
            ("DELETE", item.delete.as_ref()),
        ];
        for (method, op) in ops {
            let Some(op) = op else { continue };
            let codes = &op.responses.responses;
            let method = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
            let url = format!("{}{concrete}", s.url);
            if codes.contains_key("401") {
                let r = c.request(method.clone(), &url).send().await.expect("send");
                assert_eq!(r.status(), 401, "{method} {path} without a token");
                unauthorized += 1;
            }
            if codes.contains_key("415") {
                let token = if path.starts_with("/v1/worker") {
                    "worker-secret"
                } else {
                    "client-secret"
                };
                let r = c
                    .request(method.clone(), &url)
                    .bearer_auth(token)
                    .header("content-type", "text/plain")
                    .body("{}")
                    .send()
                    .await
                    .expect("send");
                assert_eq!(r.status(), 415, "{method} {path} with text/plain");
                unsupported += 1;
            }
        }
    }
    assert!(
        unauthorized >= 18 && unsupported >= 7,
        "{unauthorized} {unsupported}"
    );
    s.stop().await;
}

#[tokio::test]
async fn each_token_opens_only_its_own_endpoints() {
    let s = tokened().await;
    let c = http();
    let url = &s.url;
    let client_gets = [
        "/v1/jobs",
        "/v1/scenes",
        "/v1/workers",
        "/metrics",
        "/v1/jobs/nope",
        "/v1/jobs/nope/image",
        "/v1/jobs/nope/events",
    ];
    let mut bodies = Vec::new();
    for p in client_gets {
        for tok in [None, Some("worker-secret"), Some("client-secreT"), Some("")] {
            let mut rb = c.get(format!("{url}{p}"));
            if let Some(t) = tok {
                rb = rb.bearer_auth(t);
            }
            let r = rb.send().await.expect("send");
            assert_eq!(r.status(), 401, "{p} with {tok:?}");
            assert_eq!(r.headers()["www-authenticate"], "Bearer");
            bodies.push(r.text().await.expect("text"));
        }
        let r = c
            .get(format!("{url}{p}"))
            .bearer_auth("client-secret")
            .send()
            .await
            .expect("send");
        assert_ne!(r.status(), 401, "{p} with the client token");
    }
    // Worker endpoints refuse the client token.
    for (method, p) in [
        ("POST", "/v1/worker/register"),
        ("POST", "/v1/worker/lease"),
        ("POST", "/v1/worker/leases"),
        ("POST", "/v1/worker/results"),
        ("GET", "/v1/worker/scenes/abc"),
        ("POST", "/v1/worker/leases/l_x/heartbeat"),
        ("PUT", "/v1/worker/leases/l_x/result"),
        ("POST", "/v1/worker/leases/l_x/failure"),
        ("DELETE", "/v1/worker/leases/l_x"),
    ] {
        let m = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
        for tok in [None, Some("client-secret")] {
            let mut rb = c.request(m.clone(), format!("{url}{p}"));
            if let Some(t) = tok {
                rb = rb.bearer_auth(t);
            }
            let r = rb.send().await.expect("send");
            assert_eq!(r.status(), 401, "{method} {p} with {tok:?}");
            bodies.push(r.text().await.expect("text"));
        }
        let r = c
            .request(m, format!("{url}{p}"))
            .bearer_auth("worker-secret")
            .json(&json!({}))
            .send()
            .await
            .expect("send");
        assert_ne!(r.status(), 401, "{method} {p} with the worker token");
    }
    // Every 401 is the same bytes: nothing says which token or why.
    bodies.dedup();
    assert_eq!(bodies.len(), 1, "{bodies:?}");
    assert!(!bodies[0].contains("worker") && !bodies[0].contains("client"));
    // Open to all: health, readiness, the API document, the dashboard.
    for p in ["/healthz", "/readyz", "/v1/openapi.yaml", "/"] {
        let r = c.get(format!("{url}{p}")).send().await.expect("send");
        assert_eq!(r.status(), 200, "{p}");
    }
    // A worker with the client token is refused at registration.
    let r = worker::run(
        WorkerConfig {
            coordinator: url.clone(),
            token: Some("client-secret".into()),
            threads: 1,
            name: "wrong".into(),
            ca_cert: None,
            connect_to: None,
        },
        async {
            tokio::time::sleep(Duration::from_secs(10)).await;
        },
    )
    .await;
    assert!(matches!(r, Err(worker::WorkerError::Unauthorized)));
    s.stop().await;
}

/// `portalfarm_parked_polls` counts the long polls waiting for work: one
/// while a worker's poll finds none, none once a job's unit answers it.
#[tokio::test]
async fn the_parked_polls_gauge_counts_waiting_long_polls() {
    // A wait longer than the test: the poll ends only with a unit.
    let s = Server::start(|c| c.poll_wait = Duration::from_secs(60)).await;
    let c = http();
    let url = s.url.clone();
    let parked = || farm_support::metric(&c, &url, "portalfarm_parked_polls");
    assert_eq!(parked().await, Some(0));
    let w = farm_support::register(&c, &url).await;
    let poll = tokio::spawn({
        let (c, url) = (c.clone(), url.clone());
        async move { farm_support::lease(&c, &url, &w.worker_id).await }
    });
    let t0 = std::time::Instant::now();
    while parked().await != Some(1) {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the poll never parked"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let r = c
        .post(format!("{url}/v1/jobs"))
        .json(&json!({"scene": SCENE, "settings": small()}))
        .send()
        .await
        .expect("send");
    assert_eq!(r.status(), 201);
    assert!(poll.await.expect("poll task").is_some(), "a unit");
    assert_eq!(parked().await, Some(0));
    s.stop().await;
}

/// A guarded path asked with a method it does not take is a 401 without
/// its token, as with one it takes: the 405 told anyone that the route
/// exists, and so did its `Allow` header, which only the 405 with the
/// token carries. With the token it is a 405; the open paths answer 405 to
/// anyone, and a path that does not exist is a 404.
#[tokio::test]
async fn a_wrong_method_without_a_token_is_refused_before_it_is_judged() {
    let s = tokened().await;
    let c = http();
    let url = &s.url;
    let send = |method: &str, path: &str, token: Option<&str>| {
        let m = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
        let mut rb = c.request(m, format!("{url}{path}"));
        if let Some(t) = token {
            rb = rb.bearer_auth(t);
        }
        async move {
            let r = rb.send().await.expect("send");
            let allow = r
                .headers()
                .get("allow")
                .map(|v| v.to_str().unwrap_or("?").to_owned());
            (r.status().as_u16(), allow)
        }
    };
    let status = |r: (u16, Option<String>)| r.0;
    for (method, path, token) in [
        ("PATCH", "/v1/jobs", "client-secret"),
        ("POST", "/v1/jobs/x/image", "client-secret"),
        ("PUT", "/metrics", "client-secret"),
        ("DELETE", "/v1/workers", "client-secret"),
        ("GET", "/v1/worker/register", "worker-secret"),
        ("GET", "/v1/worker/leases/l_x/result", "worker-secret"),
        ("PATCH", "/v1/worker/leases/l_x", "worker-secret"),
        ("OPTIONS", "/v1/jobs", "client-secret"),
        ("HEAD", "/v1/worker/register", "worker-secret"),
    ] {
        assert_eq!(
            send(method, path, None).await,
            (401, None),
            "{method} {path}"
        );
        let other = if token == "client-secret" {
            "worker-secret"
        } else {
            "client-secret"
        };
        assert_eq!(
            send(method, path, Some(other)).await,
            (401, None),
            "{method} {path} with the other token"
        );
        let (code, allow) = send(method, path, Some(token)).await;
        assert_eq!(code, 405, "{method} {path} with its token");
        assert!(
            allow.is_some_and(|a| !a.is_empty() && !a.contains(method)),
            "{method} {path} with its token: the methods it takes"
        );
    }
    for path in [
        "/",
        "/dashboard/app.js",
        "/healthz",
        "/readyz",
        "/v1/openapi.yaml",
    ] {
        assert_eq!(status(send("POST", path, None).await), 405, "POST {path}");
    }
    for path in ["/nope", "/v1/nope", "/v1/jobs/x/nope"] {
        assert_eq!(send("GET", path, None).await, (404, None), "GET {path}");
    }
    s.stop().await;
}
