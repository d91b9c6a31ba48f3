use super::http::{ReadError, read_limited, seg};
use super::lease::lease_problem;
use super::scenes::{SCENE_CACHE_BYTES, fetch_and_build, scene_for};
use super::unit::{queue_render, release, report_failure, ticker};
use super::upload::BATCH_BYTES;
use super::*;
use crate::farm::protocol::{ResultBatchReply, SampleRange};
use crate::render::{Rect, SettingsOverrides};
use crate::scene::SceneDesc;
use axum::routing::{delete, get, post};
use axum::{Json, Router};

/// Serves `router` on 127.0.0.1 for the rest of the test; its base URL.
async fn serve(router: Router) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    tokio::spawn(async move {
        let _ = axum::serve(listener, router).await;
    });
    format!("http://{addr}")
}

/// A tiny scene's canonical bytes and hash; each `r` (the sphere's
/// radius) is another scene.
fn scene(r: u32) -> (Vec<u8>, String) {
    let text = format!(
        "camera 0 1 5 0 1 0 0 1 0 45\nmaterial w diffuse 0.8 0.8 0.8\nsphere 0 1 0 {r} w\n"
    );
    let desc = scene_io::parse_scene(&text).expect("scene");
    let bytes = scene_io::canonical_json(&desc);
    let hash = scene_io::hash_bytes(&bytes);
    (bytes, hash)
}

/// A `side`x`side` frame in one tile at `spp`, leased whole as `id`.
fn unit(id: &str, scene_hash: &str, side: u32, spp: u32, lease_ms: u64) -> Lease {
    let o = SettingsOverrides {
        width: Some(side),
        height: Some(side),
        tile: Some(side),
        spp: Some(spp),
        ..Default::default()
    };
    let limits = Limits {
        max_spp: u32::MAX,
        ..Limits::default()
    };
    Lease {
        lease_id: id.into(),
        job_id: "j".into(),
        scene_hash: scene_hash.into(),
        settings: o.resolve(&Default::default(), &limits).expect("settings"),
        unit: 0,
        rect: Rect::new(0, 0, side, side),
        samples: SampleRange { start: 0, end: spp },
        deadline_ms: 0,
        lease_ms,
    }
}

/// A stub's `POST /v1/worker/leases`: grants `leases` once, then holds
/// every later poll open, as a coordinator with no more work does.
fn grant_once(leases: Vec<Lease>) -> axum::routing::MethodRouter {
    let granted = Arc::new(AtomicBool::new(false));
    post(move || {
        let (granted, leases) = (granted.clone(), leases.clone());
        async move {
            if granted.swap(true, Ordering::Relaxed) {
                std::future::pending::<()>().await;
            }
            Json(LeaseBatch { leases })
        }
    })
}

/// A heartbeat's answer: the lease goes on, for `lease_ms`.
fn extended(lease_ms: u64) -> HeartbeatReply {
    HeartbeatReply {
        deadline_ms: 0,
        cancel: false,
        reason: None,
        lease_ms: Some(lease_ms),
    }
}

/// A stub's `POST` route answering `status`, its calls counted in `n`.
fn answering(
    n: Arc<std::sync::atomic::AtomicUsize>,
    status: StatusCode,
) -> axum::routing::MethodRouter {
    post(move || {
        n.fetch_add(1, Ordering::Relaxed);
        async move { status }
    })
}

/// A stub's `DELETE /v1/worker/leases/{id}` (a release), counted in `n`.
fn counting(n: Arc<std::sync::atomic::AtomicUsize>) -> axum::routing::MethodRouter {
    delete(move || {
        n.fetch_add(1, Ordering::Relaxed);
        async { StatusCode::NO_CONTENT }
    })
}

/// A stub coordinator that registers workers with `lease_ms`, grants
/// `leases` to the first poll (later ones wait for ever) and serves the
/// scene `bytes`; a test adds the heartbeat and result routes it watches.
fn granting(lease_ms: u64, leases: Vec<Lease>, bytes: Vec<u8>) -> Router {
    registering(lease_ms, bytes).route("/v1/worker/leases", grant_once(leases))
}

/// A stub coordinator that registers workers with `lease_ms` and serves
/// the scene `bytes`; a test adds the routes for units.
fn registering(lease_ms: u64, bytes: Vec<u8>) -> Router {
    Router::new()
        .route(
            "/v1/worker/register",
            post(move || async move { Json(registered(lease_ms)) }),
        )
        .route(
            "/v1/worker/scenes/{hash}",
            get(move || async move { bytes }),
        )
}

fn registered(lease_ms: u64) -> Registered {
    Registered {
        worker_id: "w_test".into(),
        lease_ms,
        heartbeat_ms: lease_ms / 3,
        poll_wait_ms: 1000,
        takes_wait_ms: true,
        takes_stopping: true,
    }
}

/// A worker's state for `coordinator`, registered, with `threads`
/// render threads; the sender stops it.
fn inner(coordinator: &str, threads: usize) -> (Arc<Inner>, watch::Sender<bool>) {
    let (stop_tx, stop) = watch::channel(false);
    let inner = Inner {
        cfg: WorkerConfig {
            coordinator: coordinator.into(),
            token: None,
            threads,
            name: "test".into(),
            ca_cert: None,
            connect_to: None,
        },
        http: crate::farm::tls::client_builder(None)
            .expect("client")
            .connect_timeout(Duration::from_secs(5))
            .build()
            .expect("client"),
        reg: std::sync::RwLock::new(Arc::new(registered(30_000))),
        scenes: Mutex::new(SceneCache::default()),
        scene_failures: Mutex::new(HashMap::new()),
        stop,
        halt: Arc::new(AtomicBool::new(false)),
        stopped_at: Arc::new(std::sync::OnceLock::new()),
        render: rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool"),
        unheard: watch::Sender::new(0),
    };
    (Arc::new(inner), stop_tx)
}

/// Log lines written while the guard lives, on this thread (a
/// current-thread runtime keeps a test's requests on it).
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().expect("lock").extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for Captured {
    type Writer = Captured;
    fn make_writer(&'a self) -> Captured {
        self.clone()
    }
}

/// A dispatcher alive for the whole test run, beside each test's own.
/// With one dispatcher registered, tracing decides whether a call site is
/// enabled from the thread that reaches it first and caches the answer: a
/// test on another thread that logged "lease released" while a capturing
/// test's subscriber was the only one cached it as never, and the capture
/// then saw nothing. With two, every site is asked again at each event.
static SECOND_DISPATCH: std::sync::LazyLock<tracing::Dispatch> =
    std::sync::LazyLock::new(|| tracing::Dispatch::new(tracing::subscriber::NoSubscriber::new()));

impl Captured {
    fn start() -> (Captured, tracing::subscriber::DefaultGuard) {
        std::sync::LazyLock::force(&SECOND_DISPATCH);
        let c = Captured::default();
        let sub = tracing_subscriber::fmt()
            .with_writer(c.clone())
            .with_ansi(false)
            .with_max_level(tracing::Level::INFO)
            .finish();
        (c.clone(), tracing::subscriber::set_default(sub))
    }
    /// What was logged so far, and forgets it.
    fn take(&self) -> String {
        let bytes = std::mem::take(&mut *self.0.lock().expect("lock"));
        String::from_utf8_lossy(&bytes).into_owned()
    }
}

/// A log line first reached by a thread that captures nothing is still
/// captured where a test captures it (see [`SECOND_DISPATCH`]).
#[test]
fn a_site_first_reached_on_another_thread_is_still_captured() {
    let (log, _guard) = Captured::start();
    let site = || tracing::info!("reached from two threads");
    std::thread::spawn(site).join().expect("thread");
    site();
    assert!(log.take().contains("reached from two threads"));
}

/// A release or failure report that did not reach the coordinator is
/// said to lapse, not logged as given back (it was, whatever the
/// answer); the coordinator's 204, and its 404 for a lease it does not
/// have, are taken.
#[tokio::test]
async fn a_release_that_failed_is_not_logged_as_given_back() {
    let (log, _guard) = Captured::start();
    // A port nobody listens on.
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
        format!("http://{}", l.local_addr().expect("addr"))
    };
    let unknown = || async {
        let body = ErrorBody {
            error: "unknown_lease".into(),
            detail: "no lease l".into(),
            line: None,
        };
        (StatusCode::NOT_FOUND, Json(body))
    };
    let router = Router::new()
        .route(
            "/ok/v1/worker/leases/{id}",
            delete(|| async { StatusCode::NO_CONTENT }),
        )
        .route(
            "/ok/v1/worker/leases/{id}/failure",
            post(|| async { StatusCode::NO_CONTENT }),
        )
        .route("/gone/v1/worker/leases/{id}", delete(unknown))
        .route("/gone/v1/worker/leases/{id}/failure", post(unknown))
        .route(
            "/busy/v1/worker/leases/{id}",
            delete(|| async { StatusCode::SERVICE_UNAVAILABLE }),
        )
        .route(
            "/busy/v1/worker/leases/{id}/failure",
            post(|| async { StatusCode::SERVICE_UNAVAILABLE }),
        );
    let stub = serve(router).await;
    for (base, ok) in [
        (closed, false),
        (format!("{stub}/busy"), false),
        (format!("{stub}/ok"), true),
        (format!("{stub}/gone"), true),
    ] {
        let (w, _stop) = inner(&base, 1);
        assert_eq!(release(&w, "l_1").await, ok, "{base}");
        let said = log.take();
        assert_eq!(said.contains("lease released"), ok, "{base}: {said}");
        assert_eq!(
            said.contains("lapses within the lease time"),
            !ok,
            "{base}: {said}"
        );
        assert_eq!(report_failure(&w, "l_1", "boom").await, ok, "{base}");
        let said = log.take();
        assert_eq!(said.contains("failure not reported"), !ok, "{base}: {said}");
    }
}

/// Once stopped, every upload shares one deadline, [`STOP_UPLOAD`] after
/// the stop (each batch had its own: three that hung took three times as
/// long), however late the first upload sees it (counted from then, a stop
/// during a round of failure reports left the releases after it 1 ms), and
/// one past it is not started.
#[tokio::test(start_paused = true)]
async fn uploads_after_a_stop_share_one_deadline() {
    let (stop_tx, stop) = watch::channel(false);
    let stopped_at = std::sync::OnceLock::new();
    let before = async { tokio::time::sleep(Duration::from_secs(1)).await };
    assert_eq!(
        cut_at_stop(before, stop.clone(), &stopped_at).await,
        Some(())
    );
    let t0 = tokio::time::Instant::now();
    let _ = stopped_at.set(t0);
    let _ = stop_tx.send(true);
    // Busy elsewhere (a failure report) when the stop came.
    tokio::time::advance(Duration::from_secs(2)).await;
    let started = Arc::new(AtomicBool::new(false));
    for _ in 0..3 {
        let hung = async {
            started.store(true, Ordering::Relaxed);
            std::future::pending::<()>().await
        };
        assert_eq!(cut_at_stop(hung, stop.clone(), &stopped_at).await, None);
    }
    assert_eq!(t0.elapsed(), STOP_UPLOAD);
    started.store(false, Ordering::Relaxed);
    let late = async { started.store(true, Ordering::Relaxed) };
    assert_eq!(cut_at_stop(late, stop.clone(), &stopped_at).await, None);
    assert!(
        !started.load(Ordering::Relaxed),
        "not started past the deadline"
    );
}

/// Releases and failure reports after a stop end together,
/// [`STOP_UPLOAD`] + [`STOP_RELEASE`] after it: each had its own timeout,
/// so against a hung coordinator every round of results that finished
/// meanwhile added 5 s (a stopped worker took 18-20 s to exit, not 13).
/// The goodbye after them ends [`STOP_LEAVE`] later.
#[tokio::test(start_paused = true)]
async fn releases_after_a_stop_end_within_its_time() {
    // Connections are taken into the backlog and never answered.
    let hung = std::net::TcpListener::bind("127.0.0.1:0").expect("bind");
    let base = format!("http://{}", hung.local_addr().expect("addr"));
    let (w, _stop) = inner(&base, 1);
    let t0 = tokio::time::Instant::now();
    assert!(!release(&w, "l_1").await);
    assert_eq!(
        t0.elapsed(),
        Duration::from_secs(5),
        "not stopping: its own timeout"
    );
    let stop = tokio::time::Instant::now();
    let _ = w.stopped_at.set(stop);
    tokio::time::advance(STOP_UPLOAD + Duration::from_secs(3)).await;
    let t1 = tokio::time::Instant::now();
    assert!(!release(&w, "l_1").await);
    assert!(!report_failure(&w, "l_2", "boom").await);
    // (The report, past the end, fails within its millisecond.)
    let end = STOP_UPLOAD + STOP_RELEASE;
    let took = stop.elapsed();
    assert!(
        took >= end && took <= end + Duration::from_millis(1),
        "{:?}",
        t1.elapsed()
    );
    let t2 = tokio::time::Instant::now();
    assert!(!release(&w, "l_3").await);
    assert!(t2.elapsed() <= Duration::from_millis(1), "past it: at once");
    // The goodbye has a second of its own past the releases: it had what
    // they left, here a millisecond.
    let t3 = tokio::time::Instant::now();
    super::unit::leave(&w).await;
    assert_eq!(stop.elapsed(), end + STOP_LEAVE, "{:?}", t3.elapsed());
}

/// A release says the worker is stopping once it is (`halt`, set a moment
/// before `stop`, counts), and only to a coordinator whose registration
/// says it takes that. One that refuses the query naming it (an older
/// coordinator rolled back on the same data folder, which knows this
/// worker's id) gets the release again without it, and no more: every
/// lease given back at the stop failed, and lapsed unless the goodbye came.
#[tokio::test]
async fn a_release_says_stopping_only_once_stopped_and_only_when_taken() {
    let queries = Arc::new(Mutex::new(Vec::new()));
    let refuse = Arc::new(AtomicBool::new(false));
    let (seen, refusing) = (queries.clone(), refuse.clone());
    let router = Router::new().route(
        "/v1/worker/leases/{id}",
        delete(move |axum::extract::RawQuery(q): axum::extract::RawQuery| {
            let (seen, refusing) = (seen.clone(), refusing.clone());
            async move {
                let refused = q.is_some() && refusing.load(Ordering::Relaxed);
                seen.lock().expect("queries").push(q);
                if refused {
                    let body = ErrorBody {
                        error: "bad_request".into(),
                        detail: "unknown query parameter \"stopping\"".into(),
                        line: None,
                    };
                    axum::response::IntoResponse::into_response((
                        StatusCode::BAD_REQUEST,
                        Json(body),
                    ))
                } else {
                    axum::response::IntoResponse::into_response(StatusCode::NO_CONTENT)
                }
            }
        }),
    );
    let base = serve(router).await;
    let (w, stop) = inner(&base, 1);
    assert!(release(&w, "l_1").await);
    w.halt.store(true, Ordering::Relaxed);
    assert!(release(&w, "l_2").await);
    let _ = stop.send(true);
    assert!(release(&w, "l_3").await);
    refuse.store(true, Ordering::Relaxed);
    assert!(release(&w, "l_4").await, "given back without the query");
    assert!(release(&w, "l_5").await);
    let got = queries.lock().expect("queries").clone();
    let stopping = Some("stopping=true".to_string());
    assert_eq!(
        got,
        [
            None,
            stopping.clone(),
            stopping.clone(),
            stopping,
            None,
            None
        ]
    );
    assert!(!w.reg().takes_stopping);
    // Not told: never sent.
    queries.lock().expect("queries").clear();
    let (w, stop) = inner(&base, 1);
    w.set_reg(Registered {
        takes_stopping: false,
        ..(*w.reg()).clone()
    });
    let _ = stop.send(true);
    assert!(release(&w, "l_6").await);
    assert_eq!(*queries.lock().expect("queries"), [None]);
}

/// A TLS listener on 127.0.0.1 with a self-signed certificate (which no
/// client trusts), for the rest of the test; its address.
async fn untrusted_tls() -> std::net::SocketAddr {
    let dir = tempfile::tempdir().expect("tempdir");
    let ck = rcgen::generate_simple_self_signed(vec!["127.0.0.1".into()]).expect("cert");
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).expect("write cert");
    std::fs::write(&key, ck.signing_key.serialize_pem()).expect("write key");
    let acceptor = crate::farm::tls::acceptor(&cert, &key).expect("acceptor");
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let tls = listener.local_addr().expect("addr");
    tokio::spawn(async move {
        while let Ok((sock, _)) = listener.accept().await {
            let acceptor = acceptor.clone();
            tokio::spawn(async move {
                let _ = acceptor.accept(sock).await;
            });
        }
    });
    tls
}

/// A scene fetch that meets a certificate the worker does not trust, or
/// the other protocol, says so with the fix, as registration does (it
/// said only "error sending request").
#[tokio::test]
async fn scene_fetch_errors_say_what_to_fix() {
    let tls = untrusted_tls().await;
    for (coordinator, fix) in [
        (format!("https://{tls}"), "--ca-cert"),
        (format!("http://{tls}"), "https:// URL"),
    ] {
        let (w, _stop) = inner(&coordinator, 1);
        let Err(e) = fetch_and_build(&w, scene(1).1).await else {
            panic!("{coordinator}: fetched");
        };
        assert!(e.transient, "{coordinator}: {e}");
        assert!(e.message.contains(fix), "{coordinator}: {e}");
    }
}

/// A coordinator whose certificate the worker does not trust, or that
/// speaks the other protocol, is said to be that, with the fix
/// (--ca-cert, an https:// or an http:// URL), not "not reachable" as
/// if it were down; registration goes on trying all the same.
#[tokio::test]
async fn registration_errors_say_what_to_fix() {
    let (log, _guard) = Captured::start();
    let tls = untrusted_tls().await;
    let plain = serve(Router::new()).await;
    let plain = plain.replace("http://", "https://");
    for (coordinator, fix) in [
        (format!("https://{tls}"), "--ca-cert"),
        (format!("http://{tls}"), "https:// URL"),
        (plain, "http:// URL"),
    ] {
        let cfg = WorkerConfig {
            coordinator: coordinator.clone(),
            token: None,
            threads: 1,
            name: "test".into(),
            ca_cert: None,
            connect_to: None,
        };
        let http = crate::farm::tls::client_builder(None)
            .expect("client")
            .build()
            .expect("client");
        let (_stop_tx, mut stop) = watch::channel(false);
        let tried =
            tokio::time::timeout(Duration::from_millis(500), register(&http, &cfg, &mut stop));
        assert!(tried.await.is_err(), "{coordinator}: still trying");
        let said = log.take();
        assert!(said.contains(fix), "{coordinator}: {said}");
        assert!(!said.contains("not reachable"), "{coordinator}: {said}");
    }
}

/// A worker token that HTTP cannot carry ends the worker at once with
/// what is wrong, not as a coordinator that cannot be reached, retried
/// forever.
#[tokio::test]
async fn a_worker_token_http_cannot_carry_is_refused_at_start() {
    let cfg = WorkerConfig {
        coordinator: "http://127.0.0.1:1".into(),
        token: Some("worker-secret\n".into()),
        threads: 1,
        name: "test".into(),
        ca_cert: None,
        connect_to: None,
    };
    let run = tokio::time::timeout(
        Duration::from_secs(5),
        super::run(cfg, std::future::pending()),
    );
    let e = run.await.expect("refused at once").expect_err("refused");
    assert!(matches!(e, WorkerError::BadToken(_)), "{e}");
    let said = e.to_string();
    assert!(
        said.starts_with("--worker-token (PORTALFARM_WORKER_TOKEN): "),
        "{said}"
    );
    assert!(!said.contains("worker-secret"), "{said}");
}

/// A scene used again is kept over scenes used since: eight other
/// scenes after it, then one more, evicted it (by insertion order) and
/// it was fetched and built again.
#[tokio::test]
async fn the_scene_cache_evicts_the_least_recently_used() {
    let scenes: HashMap<String, Vec<u8>> = (1..=10)
        .map(|r| {
            let (bytes, hash) = scene(r);
            (hash, bytes)
        })
        .collect();
    let hashes: Vec<String> = (1..=10).map(|r| scene(r).1).collect();
    let fetches = Arc::new(Mutex::new(HashMap::<String, u32>::new()));
    let counted = fetches.clone();
    let router = Router::new().route(
        "/v1/worker/scenes/{hash}",
        get(
            move |axum::extract::Path(hash): axum::extract::Path<String>| async move {
                *counted
                    .lock()
                    .expect("lock")
                    .entry(hash.clone())
                    .or_default() += 1;
                scenes.get(&hash).cloned().unwrap_or_default()
            },
        ),
    );
    let (w, _stop) = inner(&serve(router).await, 1);
    let a = &hashes[0];
    for h in &hashes[..SCENE_CACHE] {
        scene_for(&w, h).await.expect("scene");
    }
    scene_for(&w, a).await.expect("hit");
    scene_for(&w, &hashes[SCENE_CACHE]).await.expect("one more");
    scene_for(&w, a).await.expect("still a hit");
    let fetched_a = fetches.lock().expect("lock").get(a).copied();
    assert_eq!(fetched_a, Some(1), "fetched once");
    // The least recently used went instead.
    scene_for(&w, &hashes[1]).await.expect("scene");
    assert_eq!(w.scenes.lock().expect("lock").map.len(), SCENE_CACHE);
}

/// Scenes whose text passes [`SCENE_CACHE_BYTES`] together are evicted,
/// least recently used first, except the one just built, which stays
/// even alone over the budget.
#[test]
fn the_scene_cache_keeps_to_a_byte_budget() {
    let mut c = SceneCache::default();
    // (Their senders kept: a cell whose sender is gone unanswered is a
    // lost fetch.)
    let mut senders = Vec::new();
    let mut cell = || {
        let (tx, rx) = watch::channel(None);
        senders.push(tx);
        rx
    };
    let half = SCENE_CACHE_BYTES / 2;
    for h in ["a", "b"] {
        let rx = cell();
        c.insert(h, rx.clone());
        c.built(h, &rx, half);
    }
    assert_eq!((c.map.len(), c.bytes), (2, 2 * half));
    let rx = cell();
    c.insert("c", rx.clone());
    assert!(c.get("a").is_some(), "in flight, c takes no bytes yet");
    c.built("c", &rx, half);
    let mut held: Vec<&String> = c.map.keys().collect();
    held.sort();
    assert_eq!(held, ["a", "c"], "b was the least recently used");
    let rx = cell();
    c.insert("huge", rx.clone());
    c.built("huge", &rx, 3 * SCENE_CACHE_BYTES);
    assert_eq!(c.map.keys().collect::<Vec<_>>(), ["huge"]);
    assert_eq!(c.bytes, 3 * SCENE_CACHE_BYTES);
    // A stale cell (evicted, fetched anew) changes nothing.
    c.built("huge", &cell(), 1);
    c.forget("huge", &cell());
    assert_eq!(c.bytes, 3 * SCENE_CACHE_BYTES);
    c.forget("huge", &rx);
    assert_eq!((c.map.len(), c.order.len(), c.bytes), (0, 0, 0));
}

/// Fetches in flight are not evicted: past [`SCENE_CACHE`] scenes held at
/// once, the oldest fetch went, was not cached when it landed, and its
/// next unit fetched and built the scene a second time.
#[test]
fn the_scene_cache_keeps_fetches_in_flight() {
    let mut c = SceneCache::default();
    let (mut fetches, mut fetching) = (Vec::new(), Vec::new());
    for i in 0..=SCENE_CACHE {
        let (tx, rx) = watch::channel(None);
        c.insert(&format!("f{i}"), rx.clone());
        fetches.push(rx);
        fetching.push(Some(tx));
    }
    assert_eq!(c.map.len(), SCENE_CACHE + 1, "every fetch in flight kept");
    let land = |c: &mut SceneCache, i: usize| c.built(&format!("f{i}"), &fetches[i], 1);
    land(&mut c, 0);
    assert_eq!(
        c.map.len(),
        SCENE_CACHE + 1,
        "the others are still in flight"
    );
    // Once another lands, the least recently used built one goes.
    land(&mut c, 1);
    assert_eq!(c.map.len(), SCENE_CACHE);
    assert!(!c.map.contains_key("f0"), "f0 was the least recently used");
    // A fetch whose task died without an answer is no fetch in flight: the
    // next unit of its scene starts another, and it may be evicted.
    fetching[2] = None;
    assert!(c.get("f2").is_none(), "a lost fetch is dropped");
    assert!(c.get("f3").is_some(), "one in flight is kept");
    fetching[4] = None;
    assert!(c.get("f1").is_some(), "f1 is used again");
    // Two more (nine held): f4 goes, where f1, built, went before it.
    let more: Vec<_> = ["g", "h"].map(|h| (h, watch::channel(None))).into();
    for (h, (_, rx)) in &more {
        c.insert(h, rx.clone());
    }
    assert!(!c.map.contains_key("f4"), "a lost fetch is evicted");
    assert!(c.map.contains_key("f1"), "{:?}", c.order);
}

/// A unit's result is encoded on the render thread (`encode_tile`
/// asserts it), and is the tile's encoding.
#[tokio::test]
async fn a_result_is_encoded_on_the_render_thread() {
    let (bytes, hash) = scene(1);
    let router = Router::new().route(
        "/v1/worker/scenes/{hash}",
        get(move || async move { bytes }),
    );
    let (w, _stop) = inner(&serve(router).await, 1);
    let l = unit("l", &hash, 8, 2, 30_000);
    let done = work(&w, l.clone()).await.expect("rendered");
    let tile = TileBuffer::decode(&done.body, l.rect).expect("decodes");
    let scene = scene_for(&w, &hash).await.expect("scene");
    let again = crate::render::render_tile(&scene, &l.settings, l.rect, 0..2);
    assert_eq!(tile.encode(), again.encode());
}

/// A heartbeat that hung for ten periods is followed by one more, a
/// period later, not by the ten ticks it missed at once.
#[tokio::test(start_paused = true)]
async fn missed_heartbeat_ticks_do_not_burst() {
    use futures::FutureExt;
    let mut tick = ticker(Duration::from_millis(100));
    tokio::time::advance(Duration::from_secs(1)).await;
    let mut ready = 0;
    while ready < 20 && tick.tick().now_or_never().is_some() {
        ready += 1;
    }
    assert_eq!(ready, 1, "ticks ready at once after a 1 s stall");
    tokio::time::advance(Duration::from_millis(99)).await;
    assert!(tick.tick().now_or_never().is_none());
    tokio::time::advance(Duration::from_millis(1)).await;
    assert!(tick.tick().now_or_never().is_some(), "a period after");
}

/// A coordinator that takes heartbeats and never answers them must not
/// hold a stop: the worker gives both its leases back at once and ends
/// (it went on heartbeating, each beat waiting out its timeout, for as
/// long as the coordinator hung, and no result was sent).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stop_is_heard_while_heartbeats_hang() {
    let (bytes, hash) = scene(1);
    // Rendering takes seconds, a pixel milliseconds.
    let leases = vec![unit("l_0", &hash, 64, 1 << 14, 300), {
        let mut l = unit("l_1", &hash, 64, 1 << 14, 300);
        l.unit = 1;
        l
    }];
    let released = Arc::new(Mutex::new(Vec::<String>::new()));
    let results = Arc::new(AtomicBool::new(false));
    let (beat_tx, mut beat_rx) = watch::channel(false);
    let router = Router::new()
        .route(
            "/v1/worker/register",
            post(|| async { Json(registered(300)) }),
        )
        .route("/v1/worker/leases", grant_once(leases))
        .route(
            "/v1/worker/scenes/{hash}",
            get(move || async move { bytes }),
        )
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post(move || async move {
                let _ = beat_tx.send(true);
                std::future::pending::<()>().await
            }),
        )
        .route(
            "/v1/worker/leases/{id}",
            delete({
                let released = released.clone();
                move |axum::extract::Path(id): axum::extract::Path<String>| async move {
                    released.lock().expect("lock").push(id);
                    StatusCode::NO_CONTENT
                }
            }),
        )
        .route(
            "/v1/worker/results",
            post({
                let results = results.clone();
                move || async move {
                    results.store(true, Ordering::Relaxed);
                    StatusCode::SERVICE_UNAVAILABLE
                }
            }),
        );
    let url = serve(router).await;
    let stopped_at = Arc::new(Mutex::new(None));
    let at = stopped_at.clone();
    let shutdown = async move {
        let _ = beat_rx.wait_for(|b| *b).await;
        tokio::time::sleep(Duration::from_millis(200)).await;
        *at.lock().expect("lock") = Some(tokio::time::Instant::now());
    };
    let cfg = WorkerConfig {
        coordinator: url,
        token: None,
        threads: 1,
        name: "test".into(),
        ca_cert: None,
        connect_to: None,
    };
    let ran = tokio::time::timeout(Duration::from_secs(10), run(cfg, shutdown)).await;
    let ended = tokio::time::Instant::now();
    ran.expect("the worker ends while heartbeats hang")
        .expect("worker ok");
    let stopped_at = stopped_at.lock().expect("lock").expect("stopped");
    assert!(
        ended - stopped_at < Duration::from_secs(2),
        "{:?} after the stop",
        ended - stopped_at
    );
    let mut released = released.lock().expect("lock").clone();
    released.sort();
    assert_eq!(released, ["l_0", "l_1"], "both leases given back");
    assert!(!results.load(Ordering::Relaxed), "nothing was rendered");
}

/// A unit still queued on the render threads when the worker is told to
/// stop is skipped, even if its task has not heard of the stop yet (it
/// started rendering after the stop).
#[tokio::test]
async fn a_queued_unit_is_skipped_after_a_stop() {
    let (bytes, _) = scene(1);
    let desc: SceneDesc = serde_json::from_slice(&bytes).expect("desc");
    let scene = Arc::new(scene_io::build_scene(&desc).expect("scene"));
    let (w, _stop) = inner("http://127.0.0.1:9", 1);
    // The one render thread busy until the stop.
    let (busy_tx, busy_rx) = std::sync::mpsc::channel::<()>();
    w.render.spawn(move || {
        let _ = busy_rx.recv();
    });
    let l = unit("l", "h", 4, 1, 1000);
    let abandoned = Arc::new(AtomicBool::new(false));
    let done = queue_render(&w, scene, &l, abandoned);
    w.halt.store(true, Ordering::Relaxed);
    drop(busy_tx);
    let r = tokio::time::timeout(Duration::from_secs(10), done)
        .await
        .expect("in time");
    assert!(r.is_err(), "the unit was skipped, not rendered");
}

/// A one-thread worker against a stub serving `router`, running; the
/// sender stops it.
async fn one_thread_worker(
    router: Router,
) -> (
    oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), WorkerError>>,
) {
    worker_of(router, 1).await
}

/// A worker of `threads` render threads against a stub serving `router`,
/// running; the sender stops it.
async fn worker_of(
    router: Router,
    threads: usize,
) -> (
    oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), WorkerError>>,
) {
    let cfg = WorkerConfig {
        coordinator: serve(router).await,
        token: None,
        threads,
        name: "test".into(),
        ca_cert: None,
        connect_to: None,
    };
    let (shutdown_tx, shutdown_rx) = oneshot::channel::<()>();
    let worker = tokio::spawn(run(cfg, async move {
        let _ = shutdown_rx.await;
    }));
    (shutdown_tx, worker)
}

/// Stops a worker from [`one_thread_worker`] and waits (10 s at most)
/// for it to end without an error.
async fn stop_worker(
    shutdown_tx: oneshot::Sender<()>,
    worker: tokio::task::JoinHandle<Result<(), WorkerError>>,
) {
    let _ = shutdown_tx.send(());
    let ran = tokio::time::timeout(Duration::from_secs(10), worker).await;
    ran.expect("the worker stops")
        .expect("join")
        .expect("worker ok");
}

/// A worker against a stub whose first heartbeat of the finished
/// result (the first upload is held until then) stops the lease with
/// `reason`, whose first upload is a 503 and whose later ones are
/// accepted: the uploads it saw, and the worker's log, once `done` says
/// the worker is through (or after 5 s).
async fn result_after_a_stop(
    reason: &'static str,
    done: fn(usize, &str) -> bool,
) -> (usize, String) {
    use std::sync::atomic::AtomicUsize;
    let (log, _guard) = Captured::start();
    let (bytes, hash) = scene(1);
    let lease = unit("l_0", &hash, 8, 2, 300);
    let uploads = Arc::new(AtomicUsize::new(0));
    let (stopped_tx, stopped_rx) = watch::channel(false);
    let stopped_tx = Arc::new(stopped_tx);
    let router = granting(300, vec![lease], bytes)
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post({
                let uploads = uploads.clone();
                let stopped_tx = stopped_tx.clone();
                move || async move {
                    let stop = uploads.load(Ordering::Relaxed) > 0 && !*stopped_tx.borrow();
                    if stop {
                        stopped_tx.send_replace(true);
                    }
                    Json(HeartbeatReply {
                        deadline_ms: 0,
                        cancel: stop,
                        reason: stop.then(|| reason.to_string()),
                        lease_ms: (!stop).then_some(300),
                    })
                }
            }),
        )
        // (The heartbeat's answer is in before the first upload's.)
        .route(
            "/v1/worker/results",
            stored_at_try(2, Duration::from_millis(100), uploads.clone(), stopped_rx),
        );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    let t0 = tokio::time::Instant::now();
    let mut said = String::new();
    while t0.elapsed() < Duration::from_secs(5) {
        said.push_str(&log.take());
        if done(uploads.load(Ordering::Relaxed), &said) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    stop_worker(shutdown_tx, worker).await;
    said.push_str(&log.take());
    (uploads.load(Ordering::Relaxed), said)
}

/// A stopping worker tries a failed upload again after its back-off (at
/// most a second) or the 503's `Retry-After`, unless that comes only
/// after [`STOP_UPLOAD`]: then it gives the leases back now, not after a
/// nap to the deadline.
#[test]
fn a_stopping_worker_tries_again_only_in_its_time() {
    let ms = Duration::from_millis;
    let full_disk = |s| SendError::NotStored {
        status: StatusCode::SERVICE_UNAVAILABLE,
        waits: true,
        retry_after: Some(Duration::from_secs(s)),
    };
    let left = Duration::from_secs(8);
    assert_eq!(
        stop_retry_in(&SendError::Retry, ms(100), left),
        Some(ms(100))
    );
    assert_eq!(
        stop_retry_in(&SendError::Slow, ms(2000), left),
        Some(STOP_RETRY_MAX)
    );
    assert_eq!(stop_retry_in(&full_disk(5), ms(100), left), Some(ms(5000)));
    assert_eq!(stop_retry_in(&full_disk(5), ms(100), ms(4000)), None);
    assert_eq!(stop_retry_in(&SendError::Retry, ms(100), ms(100)), None);
}

/// A result batch's answer: `l_0`'s result stored.
fn stored_l0() -> Json<ResultBatchReply> {
    Json(ResultBatchReply {
        results: vec![crate::farm::protocol::BatchItemReply {
            lease_id: "l_0".into(),
            status: BatchItemStatus::Accepted,
            error: None,
        }],
        leases: Vec::new(),
    })
}

/// A stub's `POST /v1/worker/results`, counting `uploads`: the first is
/// answered 503 once `stopped` is set (and `pause` more), the ones after
/// it 503 at once, and try `stored` (from 1) and later ones store `l_0`.
fn stored_at_try(
    stored: usize,
    pause: Duration,
    uploads: Arc<std::sync::atomic::AtomicUsize>,
    stopped: watch::Receiver<bool>,
) -> axum::routing::MethodRouter {
    use axum::response::IntoResponse;
    post(move || {
        let (uploads, mut stopped) = (uploads.clone(), stopped.clone());
        async move {
            let n = uploads.fetch_add(1, Ordering::Relaxed) + 1;
            if n == 1 {
                let _ = stopped.wait_for(|s| *s).await;
                tokio::time::sleep(pause).await;
            }
            if n < stored {
                return StatusCode::SERVICE_UNAVAILABLE.into_response();
            }
            stored_l0().into_response()
        }
    })
}

/// A worker told to stop whose uploads fail goes on trying, within
/// [`STOP_UPLOAD`], before it gives the results' leases back: the first
/// failure after the stop gave them all back, where the coordinator was
/// often back at once (a kept-alive connection it had just closed, a
/// restart beside its workers). Here the upload in flight at the stop
/// and the next two fail, and the fourth is stored.
#[tokio::test]
async fn a_stopped_worker_tries_its_uploads_again_before_it_gives_them_back() {
    use std::sync::atomic::AtomicUsize;
    let (bytes, hash) = scene(1);
    let lease = unit("l_0", &hash, 8, 2, 30_000);
    let (uploads, releases) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let (stopped_tx, stopped_rx) = watch::channel(false);
    let router = granting(30_000, vec![lease], bytes)
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post(|| async { Json(extended(30_000)) }),
        )
        .route("/v1/worker/leases/{id}", counting(releases.clone()))
        .route(
            "/v1/worker/results",
            stored_at_try(4, Duration::from_millis(300), uploads.clone(), stopped_rx),
        );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    let t0 = tokio::time::Instant::now();
    while uploads.load(Ordering::Relaxed) == 0 {
        assert!(t0.elapsed() < Duration::from_secs(10), "no upload came");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // (The first upload's answer comes 300 ms after this.)
    stopped_tx.send_replace(true);
    stop_worker(shutdown_tx, worker).await;
    assert_eq!(
        uploads.load(Ordering::Relaxed),
        4,
        "stored at the fourth try"
    );
    assert_eq!(releases.load(Ordering::Relaxed), 0, "nothing given back");
}

/// A poll on its way at the stop is kept while results keep the worker,
/// and a unit its answer brings is given back without its scene fetched;
/// but no poll is sent after the stop. Here the poll waiting at the stop
/// is answered after it, once with a unit and once 503 (which a poll task
/// tries again), while the result is tried until it is stored.
#[tokio::test]
async fn a_poll_on_its_way_at_a_stop_is_answered_and_none_sent_after() {
    use axum::response::IntoResponse;
    use std::sync::atomic::AtomicUsize;
    for grant in [true, false] {
        let (bytes, hash) = scene(1);
        let (_, late_hash) = scene(2);
        let lease = unit("l_0", &hash, 8, 2, 30_000);
        let late = unit("l_1", &late_hash, 8, 2, 30_000);
        let count = || Arc::new(AtomicUsize::new(0));
        let (uploads, polls, releases, late_fetches) = (count(), count(), count(), count());
        let (stopped_tx, stopped_rx) = watch::channel(false);
        let router = registering(30_000, bytes)
            .route(
                "/v1/worker/leases",
                post({
                    let (polls, stopped_rx) = (polls.clone(), stopped_rx.clone());
                    move || {
                        let (polls, lease, late, mut stopped) = (
                            polls.clone(),
                            lease.clone(),
                            late.clone(),
                            stopped_rx.clone(),
                        );
                        async move {
                            if polls.fetch_add(1, Ordering::Relaxed) == 0 {
                                return Json(LeaseBatch {
                                    leases: vec![lease],
                                })
                                .into_response();
                            }
                            let _ = stopped.wait_for(|s| *s).await;
                            tokio::time::sleep(Duration::from_millis(50)).await;
                            if grant {
                                return Json(LeaseBatch { leases: vec![late] }).into_response();
                            }
                            StatusCode::SERVICE_UNAVAILABLE.into_response()
                        }
                    }
                }),
            )
            .route(
                &format!("/v1/worker/scenes/{late_hash}"),
                get({
                    let n = late_fetches.clone();
                    move || async move {
                        n.fetch_add(1, Ordering::Relaxed);
                        StatusCode::NOT_FOUND
                    }
                }),
            )
            .route(
                "/v1/worker/leases/{id}/heartbeat",
                post(|| async { Json(extended(30_000)) }),
            )
            .route("/v1/worker/leases/{id}", counting(releases.clone()))
            .route(
                "/v1/worker/results",
                post({
                    let (uploads, seen) = (uploads.clone(), Arc::new(std::sync::OnceLock::new()));
                    move || async move {
                        uploads.fetch_add(1, Ordering::Relaxed);
                        // Refused until 200 ms after the stop: the worker
                        // naps between its tries, and the stop ends a nap.
                        let stopped = *stopped_rx.borrow();
                        let since = stopped.then(|| seen.get_or_init(tokio::time::Instant::now));
                        if since.is_none_or(|t| t.elapsed() < Duration::from_millis(200)) {
                            return StatusCode::SERVICE_UNAVAILABLE.into_response();
                        }
                        stored_l0().into_response()
                    }
                }),
            );
        let (shutdown_tx, worker) = one_thread_worker(router).await;
        let t0 = tokio::time::Instant::now();
        while uploads.load(Ordering::Relaxed) == 0 || polls.load(Ordering::Relaxed) < 2 {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "no upload and poll came"
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        stopped_tx.send_replace(true);
        stop_worker(shutdown_tx, worker).await;
        let n = |c: &Arc<AtomicUsize>| c.load(Ordering::Relaxed);
        assert_eq!(n(&polls), 2, "a poll after the stop (grant: {grant})");
        assert_eq!(n(&releases), usize::from(grant), "the late unit given back");
        assert_eq!(n(&late_fetches), 0, "the late unit's scene fetched");
    }
}

/// A heartbeat refused for the token (401) stops the unit and, at the
/// worker's next request, the worker: a unit went on rendering, unheard,
/// for as long as it took, and its upload was what ended the worker. Here
/// the render would take seconds; its beats come every 20 ms.
#[tokio::test]
async fn a_heartbeat_refused_for_the_token_stops_the_worker() {
    use std::sync::atomic::AtomicUsize;
    let (bytes, hash) = scene(1);
    let lease = unit("l_0", &hash, 256, 256, 60);
    let uploads = Arc::new(AtomicUsize::new(0));
    let granted = Arc::new(AtomicBool::new(false));
    let router = Router::new()
        .route(
            "/v1/worker/register",
            post(|| async { Json(registered(60)) }),
        )
        .route(
            "/v1/worker/leases",
            post(move || {
                let (granted, lease) = (granted.clone(), lease.clone());
                async move {
                    use axum::response::IntoResponse;
                    if granted.swap(true, Ordering::Relaxed) {
                        return StatusCode::UNAUTHORIZED.into_response();
                    }
                    Json(LeaseBatch {
                        leases: vec![lease],
                    })
                    .into_response()
                }
            }),
        )
        .route(
            "/v1/worker/scenes/{hash}",
            get(move || async move { bytes }),
        )
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post(|| async { StatusCode::UNAUTHORIZED }),
        )
        .route(
            "/v1/worker/results",
            answering(uploads.clone(), StatusCode::UNAUTHORIZED),
        );
    let (_shutdown_tx, worker) = one_thread_worker(router).await;
    let ran = tokio::time::timeout(Duration::from_secs(30), worker).await;
    let ended = ran.expect("the worker ends").expect("join");
    assert!(matches!(ended, Err(WorkerError::Unauthorized)), "{ended:?}");
    assert_eq!(uploads.load(Ordering::Relaxed), 0, "the render was stopped");
}

/// A heartbeat that says the unit was leased to another worker leaves
/// the finished result useful (the coordinator takes a result for a
/// unit that is still open): after a failed upload it is sent again,
/// where it was dropped without a word.
#[tokio::test]
async fn a_result_of_a_re_leased_unit_is_sent_again() {
    let (uploads, said) = result_after_a_stop("unit re-leased", |n, _| n >= 2).await;
    assert_eq!(uploads, 2, "uploaded again: {said}");
    assert!(!said.contains("result dropped"), "{said}");
}

/// A unit whose lease is given to another worker while it renders (it
/// lapsed in a pause, say) is rendered on and its result sent: the
/// coordinator takes it while the unit is open. It was dropped at the
/// heartbeat, and the unit, often a job's last, rendered again from the
/// start.
#[tokio::test]
async fn a_unit_re_leased_while_it_renders_is_finished_and_sent() {
    use std::sync::atomic::AtomicUsize;
    let (log, _guard) = Captured::start();
    let (bytes, hash) = scene(1);
    // Long enough to render (a million samples) that heartbeats, every
    // 10 ms, come meanwhile.
    let lease = unit("l_0", &hash, 64, 256, 30);
    let beats = Arc::new(AtomicUsize::new(0));
    let (results_tx, mut results_rx) = watch::channel(None::<usize>);
    let router = granting(30, vec![lease], bytes)
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post({
                let beats = beats.clone();
                move || async move {
                    beats.fetch_add(1, Ordering::Relaxed);
                    Json(HeartbeatReply {
                        deadline_ms: 0,
                        cancel: true,
                        reason: Some(REASON_RE_LEASED.into()),
                        lease_ms: None,
                    })
                }
            }),
        )
        .route(
            "/v1/worker/results",
            post({
                let beats = beats.clone();
                move || async move {
                    results_tx.send_replace(Some(beats.load(Ordering::Relaxed)));
                    stored_l0()
                }
            }),
        );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    let sent = tokio::time::timeout(
        Duration::from_secs(20),
        results_rx.wait_for(Option::is_some),
    )
    .await
    .map(|r| r.map(|b| *b));
    let _ = shutdown_tx.send(());
    let said = log.take();
    let beats_before = sent
        .unwrap_or_else(|_| panic!("no result sent: {said}"))
        .expect("sender kept")
        .expect("some");
    assert!(beats_before > 0, "a heartbeat came while it rendered");
    assert!(!said.contains("unit dropped"), "{said}");
    let ran = tokio::time::timeout(Duration::from_secs(10), worker).await;
    ran.expect("the worker stops")
        .expect("join")
        .expect("worker ok");
}

/// A reply granting more units than were asked for has only those asked
/// for started; the rest are given back at once. The worker started
/// every one (2000 asked for one: it rendered them all).
#[tokio::test]
async fn units_granted_past_what_was_asked_for_are_given_back() {
    use std::sync::atomic::AtomicUsize;
    let (bytes, hash) = scene(1);
    let leases: Vec<Lease> = (0..50)
        .map(|i| unit(&format!("l_{i}"), &hash, 4, 1, 30_000))
        .collect();
    let (released, rendered) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    // The first results reply grants 30 units past the `lease=N` it was
    // asked for (and N was recorded).
    let wanted = Arc::new(Mutex::new(None::<usize>));
    let more: Vec<Lease> = (0..256)
        .map(|i| unit(&format!("m_{i}"), &hash, 4, 1, 30_000))
        .collect();
    let router =
        granting(30_000, leases, bytes)
            .route("/v1/worker/leases/{id}", counting(released.clone()))
            .route(
                "/v1/worker/results",
                post({
                    let (rendered, wanted) = (rendered.clone(), wanted.clone());
                    move |q: axum::extract::Query<HashMap<String, String>>,
                          body: axum::body::Bytes| async move {
                        let items =
                            crate::farm::protocol::decode_result_batch(&body).expect("batch");
                        rendered.fetch_add(items.len(), Ordering::Relaxed);
                        let mut wanted = wanted.lock().expect("lock");
                        let leases = if wanted.is_none() {
                            let n: usize = q
                                .get("lease")
                                .and_then(|n| n.parse().ok())
                                .expect("lease=N");
                            *wanted = Some(n);
                            more[..n + 30].to_vec()
                        } else {
                            Vec::new()
                        };
                        let results = items
                            .iter()
                            .map(|(id, _)| crate::farm::protocol::BatchItemReply {
                                lease_id: id.to_string(),
                                status: BatchItemStatus::Accepted,
                                error: None,
                            })
                            .collect();
                        Json(ResultBatchReply { results, leases })
                    }
                }),
            );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    let t0 = tokio::time::Instant::now();
    let want = || wanted.lock().expect("lock").unwrap_or(0);
    while t0.elapsed() < Duration::from_secs(10)
        && (released.load(Ordering::Relaxed) < 49 + 30
            || rendered.load(Ordering::Relaxed) < 1 + want())
    {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let want = want();
    stop_worker(shutdown_tx, worker).await;
    let (released, rendered) = (
        released.load(Ordering::Relaxed),
        rendered.load(Ordering::Relaxed),
    );
    assert_eq!(
        (rendered, released),
        (1 + want, 49 + 30),
        "one asked for by the poll, {want} by the results"
    );
}

/// A registration's poll wait past any coordinator's is taken as the
/// longest one: the poll's timeout follows it, and at `u64::MAX` a
/// connection that never answered held the poll for good.
#[test]
fn a_poll_wait_past_any_coordinators_is_bounded() {
    let mut reg = registered(300);
    reg.poll_wait_ms = u64::MAX;
    assert_eq!(bounded(reg).poll_wait_ms, MAX_POLL_WAIT_MS);
    assert_eq!(bounded(registered(300)).poll_wait_ms, 1000);
    reg = registered(300);
    reg.poll_wait_ms = MAX_POLL_WAIT_MS;
    assert_eq!(bounded(reg).poll_wait_ms, MAX_POLL_WAIT_MS);
}

/// A batch's answer is read item by item: a status this worker does not
/// know (a newer coordinator's) is taken as delivered and the leases the
/// answer grants are kept; a result the answer does not name is sent
/// again once, then given up. Read whole, the unknown status made the
/// answer unreadable: the batch went again and again, and the granted
/// lease was never seen.
#[tokio::test]
async fn a_batch_answer_is_read_item_by_item() {
    let (log, _guard) = Captured::start();
    let (bytes, hash) = scene(1);
    let posts = Arc::new(Mutex::new(Vec::<Vec<String>>::new()));
    let asked = Arc::new(Mutex::new(None::<usize>));
    let failed = Arc::new(Mutex::new(Vec::<String>::new()));
    let next = unit("m_0", &hash, 4, 1, 30_000);
    let router =
        granting(30_000, vec![unit("l_0", &hash, 4, 1, 30_000)], bytes)
            .route(
                "/v1/worker/leases/{id}/failure",
                post({
                    let failed = failed.clone();
                    move |axum::extract::Path(id): axum::extract::Path<String>| async move {
                        failed.lock().expect("lock").push(id);
                        StatusCode::NO_CONTENT
                    }
                }),
            )
            .route(
                "/v1/worker/results",
                post({
                    let (posts, asked) = (posts.clone(), asked.clone());
                    move |q: axum::extract::Query<HashMap<String, String>>,
                          body: axum::body::Bytes| async move {
                        let items =
                            crate::farm::protocol::decode_result_batch(&body).expect("batch");
                        let ids: Vec<String> = items.iter().map(|(id, _)| id.to_string()).collect();
                        let mut posts = posts.lock().expect("lock");
                        posts.push(ids.clone());
                        if posts.len() > 1 {
                            return Json(serde_json::json!({ "results": [] }));
                        }
                        *asked.lock().expect("lock") = q.get("lease").and_then(|n| n.parse().ok());
                        Json(serde_json::json!({
                            "results": [{ "lease_id": ids[0], "status": "archived" }],
                            "leases": [next],
                        }))
                    }
                }),
            );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    let count = || posts.lock().expect("lock").len();
    let t0 = tokio::time::Instant::now();
    while count() < 3 && t0.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // A fourth would come at once (or after a back-off of under 2 s).
    tokio::time::sleep(Duration::from_secs(3)).await;
    stop_worker(shutdown_tx, worker).await;
    let said = log.take();
    let posts = posts.lock().expect("lock").clone();
    let asked = *asked.lock().expect("lock");
    assert!(
        asked >= Some(1),
        "the first upload asked for {asked:?} units"
    );
    assert_eq!(posts, [["l_0"], ["m_0"], ["m_0"]], "{said}");
    assert_eq!(*failed.lock().expect("lock"), ["m_0"], "reported failed");
    for warning in ["does not know", "sending them again", "unanswered twice"] {
        assert!(said.contains(warning), "no {warning:?} in {said}");
    }
}

/// A result the coordinator has no use for (its unit complete) is
/// dropped after a failed upload, with a warning naming its lease and
/// why.
#[tokio::test]
async fn a_useless_result_is_dropped_with_a_warning() {
    let (uploads, said) = result_after_a_stop("unit already complete", |_, said| {
        said.contains("result dropped")
    })
    .await;
    assert_eq!(uploads, 1, "not sent again: {said}");
    let line = said
        .lines()
        .find(|l| l.contains("result dropped"))
        .unwrap_or_else(|| panic!("no warning: {said}"));
    assert!(line.contains("WARN"), "{line}");
    assert!(
        line.contains("l_0") && line.contains("unit already complete"),
        "{line}"
    );
}

/// A 64x32 frame of 16-pixel tiles at 8 spp, leased as `rect` and
/// samples `start..end`.
fn lease(rect: Rect, start: u32, end: u32) -> Lease {
    let o = SettingsOverrides {
        width: Some(64),
        height: Some(32),
        tile: Some(16),
        spp: Some(8),
        ..Default::default()
    };
    Lease {
        lease_id: "l".into(),
        job_id: "j".into(),
        scene_hash: "h".into(),
        settings: o
            .resolve(&Default::default(), &Limits::default())
            .expect("settings"),
        unit: 0,
        rect,
        samples: SampleRange { start, end },
        deadline_ms: 0,
        lease_ms: 1000,
    }
}

#[test]
fn only_a_tile_of_the_frame_and_a_range_of_its_samples_is_rendered() {
    let ok = [
        lease(Rect::new(0, 0, 16, 16), 0, 8),
        lease(Rect::new(48, 16, 64, 32), 7, 8),
        lease(Rect::new(60, 30, 61, 31), 0, 1),
    ];
    for l in &ok {
        assert_eq!(lease_problem(l), None, "{}", l.rect);
    }
    let bad = [
        // A tile of terabytes, once allocated.
        lease(Rect::new(0, 0, 1 << 20, 1 << 20), 0, 8),
        lease(Rect::new(0, 0, 32, 16), 0, 8),
        lease(Rect::new(56, 0, 72, 16), 0, 8),
        lease(Rect::new(16, 0, 16, 16), 0, 8),
        lease(Rect::new(16, 16, 0, 0), 0, 8),
        lease(Rect::new(0, 0, 16, 16), 4, 4),
        lease(Rect::new(0, 0, 16, 16), 0, 9),
    ];
    for l in &bad {
        assert!(lease_problem(l).is_some(), "{} {:?}", l.rect, l.samples);
    }
    let mut deep = lease(Rect::new(0, 0, 16, 16), 0, 8);
    deep.settings.max_depth = u32::MAX;
    assert!(lease_problem(&deep).is_some_and(|p| p.contains("max_depth")));
    // Any frame size: that limit is the coordinator's.
    let mut wide = lease(Rect::new(0, 0, 16, 16), 0, 8);
    wide.settings.width = 1 << 20;
    wide.settings.height = 1 << 20;
    assert_eq!(lease_problem(&wide), None);
}

/// A lease id too long for a result batch's 16-bit length is refused
/// before any work: sent, it would corrupt the batch and fail every
/// result in it. So is one no path can carry, and so is such a scene hash.
#[test]
fn a_lease_id_too_long_for_a_batch_or_a_path_is_refused() {
    let mut l = lease(Rect::new(0, 0, 16, 16), 0, 8);
    l.lease_id = "l".repeat(super::lease::MAX_LEASE_ID_BYTES);
    assert_eq!(lease_problem(&l), None);
    l.lease_id = "l".repeat(usize::from(u16::MAX) + 1);
    assert!(lease_problem(&l).is_some_and(|p| p.contains("lease id")));
    // `..` however escaped made `/v1/worker/leases/../heartbeat` another
    // route's path.
    for id in ["", ".", ".."] {
        l.lease_id = id.into();
        assert!(lease_problem(&l).is_some_and(|p| p.contains("path segment")));
    }
    l.lease_id = "...".into();
    assert_eq!(lease_problem(&l), None);
    for hash in ["", ".", ".."] {
        l.scene_hash = hash.into();
        assert!(lease_problem(&l).is_some_and(|p| p.contains("scene hash")));
    }
}

/// Timeouts halve a batch and it grows back once uploads are quick
/// again (it stayed at one result for the worker's life after a store
/// stall); a refusal as too large lowers the ceiling for good; growth
/// never asks for more than the observed rate carries in half a
/// timeout, so a link that stays slow is not timed out again.
#[test]
fn batches_shrink_on_timeouts_and_grow_back_at_a_good_rate() {
    let mut b = BatchSize::new();
    for _ in 0..30 {
        b.timed_out(b.bytes);
    }
    assert_eq!(b.bytes, 1, "down to one result");
    assert_eq!(b.ceiling, BATCH_BYTES);
    // Quick answers: back to the ceiling, doubling.
    let mut steps = 0;
    while b.bytes < BATCH_BYTES {
        let before = b.bytes;
        b.delivered(before, Duration::from_millis(20));
        assert_eq!(b.bytes, (2 * before).min(BATCH_BYTES));
        steps += 1;
    }
    assert_eq!(steps, 24);
    b.delivered(b.bytes, Duration::from_millis(20));
    assert_eq!(b.bytes, BATCH_BYTES, "never past the ceiling");
    // A link that carried 1 MiB in 40 s: twice that would take 80 s,
    // more than half of its timeout (60 s plus the size at the minimum
    // rate): no growth.
    let mut slow = BatchSize {
        bytes: 1 << 20,
        ..BatchSize::new()
    };
    slow.delivered(1 << 20, Duration::from_secs(40));
    assert_eq!(slow.bytes, 1 << 20);
    // Too large: the ceiling comes down with it, and stays.
    b.too_large(8 << 20);
    assert_eq!((b.bytes, b.ceiling), (4 << 20, 4 << 20));
    b.delivered(4 << 20, Duration::from_millis(20));
    assert_eq!(b.bytes, 4 << 20);
    b.timed_out(4 << 20);
    b.delivered(2 << 20, Duration::from_millis(20));
    assert_eq!(b.bytes, 4 << 20);
}

#[test]
fn path_segments_from_the_coordinator_are_escaped() {
    let ours = "l_3_0123456789abcdef_j-1";
    assert_eq!(seg(ours).to_string(), ours, "the farm's own ids pass");
    assert_eq!(seg("../jobs?x#y").to_string(), "%2E%2E%2Fjobs%3Fx%23y");
    assert_eq!(seg("é").to_string(), "%C3%A9");
}

/// Answers one request on `listener` with `head`, then `chunks` of
/// 64 KiB until the client hangs up or they run out.
async fn answer(listener: tokio::net::TcpListener, head: &'static str, chunks: usize) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let Ok((mut sock, _)) = listener.accept().await else {
        return;
    };
    let mut req = [0u8; 4096];
    let _ = sock.read(&mut req).await;
    if sock.write_all(head.as_bytes()).await.is_err() {
        return;
    }
    let chunk = format!("{:x}\r\n{}\r\n", 64 << 10, "x".repeat(64 << 10));
    for _ in 0..chunks {
        if sock.write_all(chunk.as_bytes()).await.is_err() {
            return;
        }
    }
    let _ = sock.write_all(b"0\r\n\r\n").await;
}

async fn fetch(head: &'static str, chunks: usize, limit: usize) -> Result<Vec<u8>, ReadError> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let server = tokio::spawn(answer(listener, head, chunks));
    let http = crate::farm::tls::client_builder(None)
        .expect("client")
        .build()
        .expect("client");
    let r = http
        .get(format!("http://{addr}/"))
        .send()
        .await
        .expect("answer");
    let out = read_limited(r, limit, std::time::Duration::from_secs(60)).await;
    server.abort();
    out
}

/// A reply longer than its limit is refused: at once when its length is
/// declared, after the limit when it is not (a body without end).
#[tokio::test]
async fn replies_are_read_up_to_their_limit() {
    const CHUNKED: &str = "HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n";
    let declared = "HTTP/1.1 200 OK\r\ncontent-length: 1000000000\r\n\r\n";
    let r = fetch(declared, 0, 1 << 20).await;
    assert!(matches!(r, Err(ReadError::TooLong(_))), "{r:?}");
    // Endless, as far as the reader can tell: 64 MiB offered.
    let r = fetch(CHUNKED, 1024, 1 << 20).await;
    assert!(matches!(r, Err(ReadError::TooLong(_))), "{r:?}");
    let r = fetch(CHUNKED, 16, 1 << 20).await.expect("at the limit");
    assert_eq!(r.len(), 1 << 20);
}

/// A stub coordinator whose lease route grants a new small unit at each
/// poll and whose results route answers `results` (a 503), with `lease_ms`
/// leases, extended by every heartbeat unless `beats_fail`; the units it
/// granted and the failure reports it heard, until `done` says so (or 5 s
/// passed), then the worker is stopped.
async fn refusing_stub(
    lease_ms: u64,
    results: fn() -> axum::response::Response,
    beats_fail: bool,
    done: fn(usize, &[String]) -> bool,
) -> (usize, Vec<String>) {
    use axum::response::IntoResponse;
    use std::sync::atomic::AtomicUsize;
    let (bytes, hash) = scene(1);
    let granted = Arc::new(AtomicUsize::new(0));
    let failures = Arc::new(Mutex::new(Vec::<String>::new()));
    let router = Router::new()
        .route(
            "/v1/worker/register",
            post(move || async move { Json(registered(lease_ms)) }),
        )
        .route(
            "/v1/worker/leases",
            post({
                let granted = granted.clone();
                move || async move {
                    let n = granted.fetch_add(1, Ordering::Relaxed);
                    Json(LeaseBatch {
                        leases: vec![unit(&format!("l_{n}"), &hash, 4, 1, lease_ms)],
                    })
                }
            }),
        )
        .route(
            "/v1/worker/scenes/{hash}",
            get(move || async move { bytes }),
        )
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post(move || async move {
                if beats_fail {
                    return StatusCode::BAD_GATEWAY.into_response();
                }
                Json(extended(lease_ms)).into_response()
            }),
        )
        .route(
            "/v1/worker/leases/{id}/failure",
            post({
                let failures = failures.clone();
                move |body: String| async move {
                    failures.lock().expect("lock").push(body);
                    StatusCode::NO_CONTENT
                }
            }),
        )
        .route("/v1/worker/results", post(move || async move { results() }));
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    let t0 = tokio::time::Instant::now();
    let seen = || {
        let f = failures.lock().expect("lock").clone();
        (granted.load(Ordering::Relaxed), f)
    };
    while t0.elapsed() < Duration::from_secs(5) {
        let (g, f) = seen();
        if done(g, &f) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let out = seen();
    let _ = shutdown_tx.send(());
    let ran = tokio::time::timeout(Duration::from_secs(20), worker).await;
    ran.expect("the worker stops")
        .expect("join")
        .expect("worker ok");
    out
}

/// The coordinator's own 503 "unavailable" (its store cannot write):
/// results wait, and count as held, so the worker stops asking for
/// units at twice its slots. It leased unit after unit, their heartbeats
/// keeping them from every other worker.
#[tokio::test]
async fn results_that_cannot_be_stored_count_as_held_units() {
    let unavailable = || refused_with_503("unavailable");
    // 5 s to see no third lease come (each unit renders in microseconds).
    let (granted, failures) = refusing_stub(30_000, unavailable, false, |g, _| g > 2).await;
    assert_eq!(granted, 2, "one slot: one unit rendering, one queued");
    assert!(failures.is_empty(), "{failures:?}");
}

/// Its 503 "busy" (other uploads hold the memory a body without a length
/// needs) is its own word too: the results wait, where a proxy's 503 is
/// given up after four leases
/// (`results_refused_by_a_proxy_are_given_up_after_four_leases`).
#[tokio::test]
async fn results_the_coordinator_is_busy_for_are_not_given_up() {
    let busy = || refused_with_503("busy");
    // 5 s: more than four leases of 300 ms.
    let (_, failures) = refusing_stub(300, busy, false, |_, f| !f.is_empty()).await;
    assert!(failures.is_empty(), "{failures:?}");
}

/// The coordinator's own 503 with error `code`.
fn refused_with_503(code: &str) -> axum::response::Response {
    use axum::response::IntoResponse;
    let body = crate::farm::protocol::ErrorBody {
        error: code.into(),
        detail: "not now".into(),
        line: None,
    };
    (StatusCode::SERVICE_UNAVAILABLE, Json(body)).into_response()
}

/// A heartbeat that hangs is given up after half a lease, and the next
/// one goes: with a fixed 10 s, one hung beat let any shorter lease
/// lapse (the beats of a lease go one at a time).
#[tokio::test]
async fn a_hung_heartbeat_is_given_up_within_its_lease() {
    use std::sync::atomic::AtomicUsize;
    let (_, hash) = scene(1);
    let beats = Arc::new(AtomicUsize::new(0));
    let router = Router::new()
        .route(
            "/v1/worker/register",
            post(|| async { Json(registered(600)) }),
        )
        .route(
            "/v1/worker/leases",
            grant_once(vec![unit("l_0", &hash, 4, 1, 600)]),
        )
        // The scene never comes: the unit heartbeats while it waits.
        .route("/v1/worker/scenes/{hash}", get(std::future::pending::<()>))
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post({
                let beats = beats.clone();
                move || async move {
                    if beats.fetch_add(1, Ordering::Relaxed) == 0 {
                        std::future::pending::<()>().await;
                    }
                    Json(extended(600))
                }
            }),
        )
        .route(
            "/v1/worker/leases/{id}",
            delete(|| async { StatusCode::NO_CONTENT }),
        );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    // Every 200 ms, the first given up at 300 ms: the fourth about 0.9 s
    // after the grant. With the old fixed 10 s, the second came at 10 s;
    // 5 s leaves the rest for the worker's start on a loaded machine.
    let t0 = tokio::time::Instant::now();
    while beats.load(Ordering::Relaxed) < 4 && t0.elapsed() < Duration::from_secs(5) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    stop_worker(shutdown_tx, worker).await;
    let beats = beats.load(Ordering::Relaxed);
    assert!(beats >= 4, "{beats} heartbeats in 5 s");
    assert_eq!(super::unit::beat_timeout(100), Duration::from_millis(100));
    assert_eq!(super::unit::beat_timeout(30_000), Duration::from_secs(10));
}

/// A registration or lease request refused with a `Retry-After` (a
/// proxy's 429, a coordinator's 503) is sent again no sooner than it asks:
/// the pauses were the back-off's, 0.1 s doubling to 2 s, whatever it
/// said.
#[tokio::test]
async fn a_refused_request_for_work_waits_as_asked() {
    use axum::response::IntoResponse;
    let refused = || {
        (
            StatusCode::SERVICE_UNAVAILABLE,
            [(axum::http::header::RETRY_AFTER, "1")],
        )
            .into_response()
    };
    for path in ["/v1/worker/register", "/v1/worker/leases"] {
        let calls = Arc::new(Mutex::new(Vec::new()));
        let counted = {
            let calls = calls.clone();
            post(move || async move {
                let mut calls = calls.lock().unwrap_or_else(|p| p.into_inner());
                calls.push(tokio::time::Instant::now());
                refused()
            })
        };
        let router = if path == "/v1/worker/register" {
            Router::new().route(path, counted)
        } else {
            Router::new()
                .route(
                    "/v1/worker/register",
                    post(|| async { Json(registered(30_000)) }),
                )
                .route(path, counted)
        };
        let (shutdown_tx, worker) = one_thread_worker(router).await;
        let t0 = tokio::time::Instant::now();
        let count = || calls.lock().unwrap_or_else(|p| p.into_inner()).len();
        while count() < 2 {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "{path}: no second call"
            );
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        stop_worker(shutdown_tx, worker).await;
        // The second at 1 s or later (1.5 s with its jitter); with the
        // back-off's pause, 0.1 s (0.15 s). A stall only lengthens it.
        let calls = calls.lock().unwrap_or_else(|p| p.into_inner());
        let gap = calls[1] - calls[0];
        assert!(gap >= Duration::from_secs(1), "{path}: again after {gap:?}");
    }
}

/// Empty answers that come at once (a proxy's, a buggy server's) are
/// followed by a pause before the next poll: it came at once, hundreds a
/// second. One that waited as a long poll does is followed at once.
#[tokio::test]
async fn empty_answers_that_did_not_wait_slow_the_polls_down() {
    use std::sync::atomic::AtomicUsize;
    assert!(super::lease::too_soon(Duration::from_millis(49), 1000));
    assert!(
        !super::lease::too_soon(Duration::from_millis(50), 1000),
        "a ceiling of 50 ms"
    );
    assert!(super::lease::too_soon(Duration::from_millis(29), 60));
    assert!(!super::lease::too_soon(Duration::from_millis(30), 60));
    assert!(
        super::lease::too_soon(Duration::from_millis(19), 10),
        "a floor of 20 ms"
    );
    assert!(!super::lease::too_soon(Duration::from_millis(20), 10));
    let polls = Arc::new(AtomicUsize::new(0));
    let router = Router::new()
        .route(
            "/v1/worker/register",
            post(|| async { Json(registered(30_000)) }),
        )
        .route(
            "/v1/worker/leases",
            answering(polls.clone(), StatusCode::NO_CONTENT),
        );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    // Counted over the 2 s from the first poll (the worker's start is not
    // part of what is timed).
    let t0 = tokio::time::Instant::now();
    while polls.load(Ordering::Relaxed) == 0 && t0.elapsed() < Duration::from_secs(20) {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    tokio::time::sleep(Duration::from_secs(2)).await;
    stop_worker(shutdown_tx, worker).await;
    // Pauses of 0.1, 0.2, 0.4, 0.8 s and more (each up to half again):
    // about 5 polls. Unpaused, one a round trip: hundreds. An answer
    // slowed past 50 ms by a loaded machine reads as a long poll and
    // starts the pauses again (4 polls more each), so the bound leaves
    // room for three of those and is still far below the unpaused rate.
    let polls = polls.load(Ordering::Relaxed);
    assert!((2..=20).contains(&polls), "{polls} polls in 2 s");
}

/// Lease requests carry `wait_ms` only to a coordinator that says it takes
/// it: one built before the field refuses requests that have it (400, to
/// every poll, for ever). One that takes it and then refuses it (rolled
/// back on the same data folder, where the worker's id still stands) is
/// asked without it from then on: the worker sat idle. A 400 that does
/// not name `wait_ms` (a proxy's) is not that, and changes nothing.
#[tokio::test]
async fn lease_requests_carry_wait_ms_only_when_the_coordinator_takes_it() {
    use axum::response::IntoResponse;
    // (Says it takes `wait_ms`, refuses it with this detail.)
    let unknown = Some("invalid JSON: unknown field `wait_ms`");
    let other = Some("bad request");
    for (takes, refuses) in [(false, None), (true, None), (true, unknown), (true, other)] {
        let (seen_tx, mut seen_rx) = watch::channel(Vec::<serde_json::Value>::new());
        let mut reg = serde_json::to_value(registered(30_000)).expect("json");
        if !takes {
            // An older coordinator's answer has no such field.
            reg.as_object_mut().expect("object").remove("takes_wait_ms");
        }
        let router = Router::new()
            .route(
                "/v1/worker/register",
                post(move || async move { Json(reg) }),
            )
            .route(
                "/v1/worker/leases",
                post(move |Json(body): Json<serde_json::Value>| async move {
                    let waits = body.get("wait_ms").is_some();
                    seen_tx.send_modify(|s| s.push(body));
                    if let Some(detail) = refuses.filter(|_| waits) {
                        let body = crate::farm::protocol::ErrorBody {
                            error: "bad_request".into(),
                            detail: detail.into(),
                            line: None,
                        };
                        return (StatusCode::BAD_REQUEST, Json(body)).into_response();
                    }
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    axum::response::IntoResponse::into_response(StatusCode::NO_CONTENT)
                }),
            );
        let (shutdown_tx, worker) = one_thread_worker(router).await;
        let two = seen_rx.wait_for(|s| s.len() >= 2);
        let got = tokio::time::timeout(Duration::from_secs(20), two).await;
        let seen = got
            .expect("two lease requests")
            .expect("sender kept")
            .clone();
        stop_worker(shutdown_tx, worker).await;
        let waits: Vec<_> = seen.iter().map(|b| b.get("wait_ms").cloned()).collect();
        let asked = Some(serde_json::json!(1000));
        let expected = match (takes, refuses) {
            (false, _) => [None, None],
            (true, d) if d == unknown => [asked, None],
            (true, _) => [asked.clone(), asked],
        };
        assert_eq!(
            waits[..2],
            expected,
            "takes {takes}, refuses {refuses:?}: {seen:?}"
        );
    }
}

/// A stub coordinator that registers workers with 30 s leases, grants a
/// new 4x4 one-sample unit `l_N` at each of the first `units` polls
/// (later ones wait for ever), counted in `granted`, serves its scene and
/// extends every heartbeat; a test adds the results route it watches.
fn granting_each_poll(units: usize, granted: Arc<std::sync::atomic::AtomicUsize>) -> Router {
    let (bytes, hash) = scene(1);
    Router::new()
        .route(
            "/v1/worker/register",
            post(|| async { Json(registered(30_000)) }),
        )
        .route(
            "/v1/worker/leases",
            post(move || async move {
                let n = granted.fetch_add(1, Ordering::Relaxed);
                if n >= units {
                    std::future::pending::<()>().await;
                }
                Json(LeaseBatch {
                    leases: vec![unit(&format!("l_{n}"), &hash, 4, 1, 30_000)],
                })
            }),
        )
        .route(
            "/v1/worker/scenes/{hash}",
            get(move || async move { bytes }),
        )
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post(|| async { Json(extended(30_000)) }),
        )
}

/// Uploads the coordinator cannot store (503 `unavailable`, `Retry-After:
/// 1`) are sent again no sooner than it asked, one result at a time until
/// one is stored. They came every 2 s (100 ms at first), each with the
/// whole batch again.
#[tokio::test]
async fn uploads_not_stored_wait_as_asked_and_probe_with_one_result() {
    use axum::response::IntoResponse;
    use std::sync::atomic::AtomicUsize;
    let granted = Arc::new(AtomicUsize::new(0));
    // (When, and how many results.)
    let uploads = Arc::new(Mutex::new(Vec::<(tokio::time::Instant, usize)>::new()));
    let router = granting_each_poll(usize::MAX, granted).route(
        "/v1/worker/results",
        post({
            let uploads = uploads.clone();
            move |body: axum::body::Bytes| async move {
                let n = crate::farm::protocol::decode_result_batch(&body)
                    .map_or(0, |items| items.len());
                uploads
                    .lock()
                    .expect("lock")
                    .push((tokio::time::Instant::now(), n));
                let body = crate::farm::protocol::ErrorBody {
                    error: "unavailable".into(),
                    detail: "the server cannot serve this right now".into(),
                    line: None,
                };
                (
                    StatusCode::SERVICE_UNAVAILABLE,
                    [(axum::http::header::RETRY_AFTER, "1")],
                    Json(body),
                )
                    .into_response()
            }
        }),
    );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    // Three uploads refused (about 2.3 s from the first: 1 s asked, each
    // up to half again), however long the worker took to start.
    let t0 = tokio::time::Instant::now();
    while uploads.lock().expect("lock").len() < 3 && t0.elapsed() < Duration::from_secs(20) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let stopped_at = tokio::time::Instant::now();
    let _ = shutdown_tx.send(());
    let ran = tokio::time::timeout(Duration::from_secs(20), worker).await;
    ran.expect("the worker stops")
        .expect("join")
        .expect("worker ok");
    let uploads = uploads.lock().expect("lock").clone();
    assert!(uploads.len() >= 3, "{uploads:?}");
    // (The stop's last try comes when it comes.)
    let before_stop: Vec<_> = uploads.iter().filter(|u| u.0 < stopped_at).collect();
    for pair in before_stop.windows(2) {
        let gap = pair[1].0 - pair[0].0;
        assert!(gap >= Duration::from_secs(1), "{gap:?} apart: {uploads:?}");
        // 1 s asked, up to half again, and a second for a loaded machine.
        assert!(
            gap <= Duration::from_millis(2500),
            "{gap:?} apart: {uploads:?}"
        );
    }
    assert!(uploads[1..].iter().all(|u| u.1 == 1), "probes: {uploads:?}");
}

/// Uploads answered 503 by something other than the coordinator (a proxy
/// in front of it), while heartbeats pass: after four leases the results
/// are given up, reported failed with the status, so other workers render
/// their units and a job nobody can deliver fails with the reason.
#[tokio::test]
async fn results_refused_by_a_proxy_are_given_up_after_four_leases() {
    use axum::response::IntoResponse;
    let proxy = || StatusCode::SERVICE_UNAVAILABLE.into_response();
    let (_, failures) = refusing_stub(300, proxy, false, |_, f| !f.is_empty()).await;
    assert!(
        failures.first().is_some_and(|f| f.contains("HTTP 503")),
        "{failures:?}"
    );
}

/// The same refusals while heartbeats go unheard too: the coordinator
/// is away (restarting behind its proxy), and the results wait for it,
/// for the give-up time of unheard heartbeats (four leases and 30 s).
/// They were given up after four leases, lost.
#[tokio::test]
async fn results_refused_while_the_coordinator_is_away_wait() {
    use axum::response::IntoResponse;
    let proxy = || StatusCode::BAD_GATEWAY.into_response();
    // 5 s: more than four leases of 300 ms.
    let (_, failures) = refusing_stub(300, proxy, true, |_, f| !f.is_empty()).await;
    assert!(failures.is_empty(), "{failures:?}");
}

/// A worker asks for no units while a lease it holds went unheard at its
/// last heartbeat: back from an outage, a coordinator that heard a poll
/// (or a results batch asking for units) before the held result's
/// heartbeat granted that lapsed unit again, and the worker rendered it a
/// second time. Phases of the stub: 0, everything but the first grant
/// refused (the result held, its heartbeats unheard); 1, polls answered
/// (empty, at once) while heartbeats and uploads are still refused; 2,
/// heartbeats answered too. No poll may arrive in phase 1 and no upload
/// there may ask for units; one must arrive in phase 2.
#[tokio::test]
async fn no_units_are_asked_for_while_a_held_lease_is_unheard() {
    use axum::response::IntoResponse;
    use std::sync::atomic::{AtomicU8, AtomicUsize};
    let (bytes, hash) = scene(1);
    let lease = unit("l_0", &hash, 8, 2, 600);
    let phase = Arc::new(AtomicU8::new(0));
    let refused_beats = Arc::new(AtomicUsize::new(0));
    // Requests for units by phase: polls, and uploads asking for some.
    let asked = Arc::new(Mutex::new([0usize; 3]));
    let granted = Arc::new(AtomicBool::new(false));
    let router = registering(600, bytes)
        .route(
            "/v1/worker/leases",
            post({
                let (phase, asked) = (phase.clone(), asked.clone());
                move || async move {
                    if !granted.swap(true, Ordering::Relaxed) {
                        return Json(LeaseBatch {
                            leases: vec![lease],
                        })
                        .into_response();
                    }
                    let p = phase.load(Ordering::Relaxed);
                    if p == 0 {
                        return StatusCode::SERVICE_UNAVAILABLE.into_response();
                    }
                    asked.lock().expect("lock")[p as usize] += 1;
                    if p == 2 {
                        std::future::pending::<()>().await;
                    }
                    Json(LeaseBatch { leases: Vec::new() }).into_response()
                }
            }),
        )
        .route(
            "/v1/worker/leases/{id}/heartbeat",
            post({
                let (phase, refused_beats) = (phase.clone(), refused_beats.clone());
                move || async move {
                    if phase.load(Ordering::Relaxed) < 2 {
                        refused_beats.fetch_add(1, Ordering::Relaxed);
                        return StatusCode::SERVICE_UNAVAILABLE.into_response();
                    }
                    Json(extended(600)).into_response()
                }
            }),
        )
        .route(
            "/v1/worker/results",
            post({
                let (phase, asked) = (phase.clone(), asked.clone());
                move |q: axum::extract::Query<HashMap<String, String>>| async move {
                    let p = phase.load(Ordering::Relaxed) as usize;
                    if q.get("lease").is_some_and(|n| n != "0") {
                        asked.lock().expect("lock")[p] += 1;
                    }
                    StatusCode::SERVICE_UNAVAILABLE
                }
            }),
        );
    let (shutdown_tx, worker) = one_thread_worker(router).await;
    let t0 = tokio::time::Instant::now();
    while refused_beats.load(Ordering::Relaxed) < 2 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "no heartbeat refused"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // A request that passed before the first refused beat is answered by
    // now, even late on a loaded machine: not counted against phase 1.
    tokio::time::sleep(Duration::from_millis(500)).await;
    phase.store(1, Ordering::Relaxed);
    // Longer than the poll's longest pause after an empty answer, with its
    // jitter (1.5 s), and than its backoff after the refusals (3 s).
    tokio::time::sleep(Duration::from_millis(3500)).await;
    phase.store(2, Ordering::Relaxed);
    let t2 = tokio::time::Instant::now();
    while asked.lock().expect("lock")[2] == 0 && t2.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    stop_worker(shutdown_tx, worker).await;
    let asked = *asked.lock().expect("lock");
    assert_eq!(
        asked[1], 0,
        "units asked for while the held lease was unheard"
    );
    assert!(asked[2] > 0, "no units asked for once it was heard");
}

/// A heartbeat sent on a kept-alive connection that the coordinator
/// closes unanswered (its idle timeout firing as the beat goes out) is
/// sent again on a new one, and heard.
#[tokio::test]
async fn a_heartbeat_on_a_connection_closed_under_it_is_sent_again() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let addr = listener.local_addr().expect("addr");
    let reply = serde_json::to_string(&extended(30_000)).expect("json");
    // Each connection's first request is answered, kept alive; its second
    // is read and the connection closed without a word.
    let server = tokio::spawn(async move {
        loop {
            let Ok((mut sock, _)) = listener.accept().await else {
                return;
            };
            let reply = reply.clone();
            tokio::spawn(async move {
                let mut buf = [0u8; 4096];
                for n in 0.. {
                    match sock.read(&mut buf).await {
                        Ok(0) | Err(_) => return,
                        Ok(_) if n > 0 => return,
                        Ok(_) => {}
                    }
                    let head = format!(
                        "HTTP/1.1 200 OK\r\ncontent-type: application/json\r\ncontent-length: {}\r\n\r\n{reply}",
                        reply.len()
                    );
                    if sock.write_all(head.as_bytes()).await.is_err() {
                        return;
                    }
                }
            });
        }
    });
    let (w, _stop) = inner(&format!("http://{addr}"), 1);
    for beat in 0..3 {
        let b = super::unit::heartbeat(&w, "l_0", Duration::from_secs(5)).await;
        assert!(
            matches!(b, super::unit::Beat::Extended(Some(30_000))),
            "beat {beat}: {b:?}"
        );
    }
    server.abort();
}

/// Scene bytes that are not the scene of their hash (a proxy's page in
/// the way) are a fetch that failed, counted towards the fifth; bytes that
/// are the scene and cannot be used are the scene's problem at once.
#[tokio::test]
async fn scene_bytes_unlike_their_hash_are_a_failed_fetch() {
    let (_, hash) = scene(1);
    let router = Router::new().route(
        "/v1/worker/scenes/{hash}",
        get(|| async { "<html>captive portal</html>" }),
    );
    let (w, _stop) = inner(&serve(router).await, 1);
    let Err(e) = fetch_and_build(&w, hash).await else {
        panic!("a page taken for the scene");
    };
    assert!(e.transient, "{e}");
    assert!(e.message.contains("do not match"), "{e}");
    // Bytes of their hash that do not parse: lasting.
    let junk = b"{\"not\": \"a scene\"}".to_vec();
    let junk_hash = scene_io::hash_bytes(&junk);
    let router = Router::new().route("/v1/worker/scenes/{hash}", get(move || async move { junk }));
    let (w, _stop) = inner(&serve(router).await, 1);
    let Err(e) = fetch_and_build(&w, junk_hash).await else {
        panic!("junk built");
    };
    assert!(!e.transient, "{e}");
}

/// One result the coordinator keeps refusing (its own 503, so the worker
/// waits for it) does not hold back the others: each probe tries the next
/// result. Always the first, the worker delivered nothing more. Nor does
/// it go back into a batch once another lands: every upload after the
/// first refusal carries one result.
#[tokio::test]
async fn a_result_refused_again_and_again_holds_back_no_other() {
    use axum::response::IntoResponse;
    use std::sync::atomic::AtomicUsize;
    let granted = Arc::new(AtomicUsize::new(0));
    let delivered = Arc::new(Mutex::new(Vec::<String>::new()));
    let batched = Arc::new(AtomicUsize::new(0));
    let router = granting_each_poll(4, granted.clone()).route(
        "/v1/worker/results",
        post({
            let (delivered, batched) = (delivered.clone(), batched.clone());
            move |body: axum::body::Bytes| async move {
                let Ok(items) = crate::farm::protocol::decode_result_batch(&body) else {
                    return StatusCode::BAD_REQUEST.into_response();
                };
                if items.len() > 1 {
                    batched.fetch_add(1, Ordering::Relaxed);
                }
                if items.iter().any(|(id, _)| *id == "l_0") {
                    let body = crate::farm::protocol::ErrorBody {
                        error: "unavailable".into(),
                        detail: "the server cannot serve this right now".into(),
                        line: None,
                    };
                    return (StatusCode::SERVICE_UNAVAILABLE, Json(body)).into_response();
                }
                let mut d = delivered.lock().expect("lock");
                d.extend(items.iter().map(|(id, _)| id.to_string()));
                Json(ResultBatchReply {
                    results: items
                        .iter()
                        .map(|(id, _)| crate::farm::protocol::BatchItemReply {
                            lease_id: id.to_string(),
                            status: BatchItemStatus::Accepted,
                            error: None,
                        })
                        .collect(),
                    leases: Vec::new(),
                })
                .into_response()
            }
        }),
    );
    let (shutdown_tx, worker) = worker_of(router, 3).await;
    let t0 = tokio::time::Instant::now();
    while delivered.lock().expect("lock").len() < 3 && t0.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let _ = shutdown_tx.send(());
    let _ = tokio::time::timeout(Duration::from_secs(20), worker).await;
    assert!(granted.load(Ordering::Relaxed) >= 4, "four units leased");
    let mut got = delivered.lock().expect("lock").clone();
    got.sort();
    assert_eq!(got, ["l_1", "l_2", "l_3"]);
    // (The first upload may carry l_0 with others.)
    assert!(
        batched.load(Ordering::Relaxed) <= 1,
        "the refused result went back into batches"
    );
}
