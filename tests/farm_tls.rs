//! HTTPS end to end: a coordinator serving TLS with a throwaway certificate,
//! an in-process worker and a client that trust it, and the image equal to
//! a local render; clients that do not trust it, or speak plain HTTP, get
//! nowhere; unusable certificate files stop the coordinator at start-up.

mod farm_support;

use std::path::{Path, PathBuf};
use std::time::Duration;

use farm_support::{SCENE, Server, local_render, pfm, small};
use portalfarm::farm::client::Client;
use portalfarm::farm::coordinator::{self, CoordinatorConfig, TlsFiles};
use portalfarm::farm::protocol::{JobState, SubmitJob};
use portalfarm::farm::worker::{self, WorkerConfig};
use portalfarm::render::output::ImageFormat;

/// A self-signed certificate for `localhost` and 127.0.0.1, as PEM files
/// in `dir`: `(cert, key)`.
fn certificate(dir: &Path) -> (PathBuf, PathBuf) {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()])
        .expect("certificate");
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).expect("write cert");
    std::fs::write(&key, ck.signing_key.serialize_pem()).expect("write key");
    (cert, key)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_farm_over_https_matches_a_local_render() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (cert, key) = certificate(dir.path());
    let tls = TlsFiles {
        cert: cert.clone(),
        key,
    };
    let s = Server::start(|c| c.tls = Some(tls)).await;
    let port = s.addr.port();
    let url = format!("https://localhost:{port}");

    let client = Client::with_ca_cert(&url, None, Some(&cert)).expect("client");
    let job = client
        .submit(
            &SubmitJob {
                scene: SCENE.to_string(),
                settings: small(),
                name: None,
                priority: 0,
            },
            None,
        )
        .await
        .expect("submitted over https");
    let (wstop, wrx) = tokio::sync::watch::channel(false);
    let mut wrx2 = wrx.clone();
    let w = tokio::spawn(worker::run(
        WorkerConfig {
            coordinator: url.clone(),
            token: None,
            threads: 1,
            name: "tls".into(),
            ca_cert: Some(cert.clone()),
        },
        async move {
            let _ = wrx2.wait_for(|v| *v).await;
        },
    ));
    let done = tokio::time::timeout(Duration::from_secs(30), client.wait(&job.id, |_| {}))
        .await
        .expect("in time")
        .expect("completed");
    assert_eq!(done.state, JobState::Completed);
    let img = client
        .image(&job.id, ImageFormat::Pfm)
        .await
        .expect("image");
    let (_, film) = local_render(SCENE, &small());
    assert_eq!(img, pfm(&film));

    // Trusting only another CA: the handshake fails, nothing is served.
    let other = tempfile::tempdir().expect("tempdir");
    let (stranger, _) = certificate(other.path());
    let untrusting = Client::with_ca_cert(&url, None, Some(&stranger)).expect("client");
    assert!(untrusting.job(&job.id).await.is_err());
    // Plain HTTP on the TLS port gets no answer.
    let plain = Client::new(&format!("http://localhost:{port}"), None).expect("client");
    assert!(plain.job(&job.id).await.is_err());

    let _ = wstop.send(true);
    w.await.expect("join").expect("worker ok");
    drop(wrx);
    s.stop().await;
}

#[tokio::test]
async fn unusable_certificate_files_stop_the_coordinator_with_the_path() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (cert, key) = certificate(dir.path());
    let garbage = dir.path().join("garbage.pem");
    std::fs::write(&garbage, "not a certificate").expect("write");
    let missing = dir.path().join("missing.pem");
    for (c, k, want) in [
        (&missing, &key, "missing.pem"),
        (&garbage, &key, "garbage.pem"),
        (&cert, &garbage, "garbage.pem"),
        // The certificate's key must be the key given: here the
        // certificate itself is not a key.
        (&cert, &cert, "cert.pem"),
    ] {
        let mut cfg = CoordinatorConfig::new(dir.path().join("data"));
        cfg.tls = Some(TlsFiles {
            cert: c.clone(),
            key: k.clone(),
        });
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let r = coordinator::run(listener, async {}, cfg).await;
        let msg = r.expect_err("refused").to_string();
        assert!(msg.contains(want), "{msg}");
    }
    // A worker given an unusable CA file says so before connecting.
    let r = worker::run(
        WorkerConfig {
            coordinator: "https://localhost:1".into(),
            token: None,
            threads: 1,
            name: "w".into(),
            ca_cert: Some(garbage.clone()),
        },
        async {},
    )
    .await;
    let msg = r.expect_err("refused").to_string();
    assert!(msg.contains("garbage.pem"), "{msg}");
}
