//! HTTPS end to end: a coordinator serving TLS with a throwaway certificate,
//! an in-process worker and a client that trust it, and the image equal to
//! a local render; clients that do not trust it, or speak plain HTTP, get
//! nowhere; unusable certificate files stop the coordinator at start-up.

use crate::farm_support;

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
    certificate_for(dir, &["localhost", "127.0.0.1"])
}

/// A self-signed certificate for `names`, as PEM files in `dir`.
fn certificate_for(dir: &Path, names: &[&str]) -> (PathBuf, PathBuf) {
    let names: Vec<String> = names.iter().map(|n| n.to_string()).collect();
    let ck = rcgen::generate_simple_self_signed(names).expect("certificate");
    let (cert, key) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).expect("write cert");
    std::fs::write(&key, ck.signing_key.serialize_pem()).expect("write key");
    (cert, key)
}

/// Job `id` of [`SCENE`] at [`small`] completes within `secs` and its
/// image is the local render's, byte for byte.
async fn completes_as_local(client: &Client, id: &str, secs: u64) {
    let done = tokio::time::timeout(Duration::from_secs(secs), client.wait(id, |_| {}))
        .await
        .expect("in time")
        .expect("completed");
    assert_eq!(done.state, JobState::Completed);
    let img = client
        .image(id, ImageFormat::Pfm, u64::MAX)
        .await
        .expect("image");
    let (_, film) = local_render(SCENE, &small());
    assert_eq!(img, pfm(&film));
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
            connect_to: None,
        },
        async move {
            let _ = wrx2.wait_for(|v| *v).await;
        },
    ));
    completes_as_local(&client, &job.id, 30).await;

    // Trusting only another CA: the handshake fails, nothing is served.
    let other = tempfile::tempdir().expect("tempdir");
    let (stranger, _) = certificate(other.path());
    let untrusting = Client::with_ca_cert(&url, None, Some(&stranger)).expect("client");
    let e = untrusting.job(&job.id).await.expect_err("untrusted");
    assert!(e.to_string().contains("--ca-cert"), "says what to do: {e}");
    // Not an outage to ride out: the image and the wait fail at once.
    let at_once = Duration::from_secs(10);
    let image = tokio::time::timeout(
        at_once,
        untrusting.image(&job.id, ImageFormat::Pfm, u64::MAX),
    );
    let e = image.await.expect("at once").expect_err("untrusted");
    assert!(e.to_string().contains("--ca-cert"), "{e}");
    let wait = tokio::time::timeout(at_once, untrusting.wait(&job.id, |_| {}));
    wait.await.expect("at once").expect_err("untrusted");
    // Plain HTTP on the TLS port gets no answer, and waits for none.
    let plain = Client::new(&format!("http://localhost:{port}"), None).expect("client");
    let e = plain.job(&job.id).await.expect_err("plain http");
    assert!(e.to_string().contains("https://"), "says what to do: {e}");
    let wait = tokio::time::timeout(at_once, plain.wait(&job.id, |_| {}));
    let e = wait.await.expect("at once").expect_err("plain http");
    assert!(e.to_string().contains("https://"), "{e}");

    let _ = wstop.send(true);
    w.await.expect("join").expect("worker ok");
    drop(wrx);
    s.stop().await;
}

/// TLS spoken to a plain HTTP coordinator fails at once, saying to use
/// http://: it is no outage to ride out (a `submit` to such a URL waited
/// 5 minutes in silence before it said anything).
#[tokio::test]
async fn tls_to_a_plain_port_is_no_outage_to_ride_out() {
    let s = Server::start(|_| {}).await;
    let https = Client::new(&format!("https://localhost:{}", s.addr.port()), None).expect("client");
    let job = SubmitJob {
        scene: SCENE.to_string(),
        settings: small(),
        name: None,
        priority: 0,
    };
    let submit = tokio::time::timeout(Duration::from_secs(10), https.submit_keyed(&job, "k"));
    let e = submit
        .await
        .expect("at once")
        .expect_err("TLS to plain HTTP");
    assert!(
        e.to_string().contains("use an http:// URL"),
        "says what to do: {e}"
    );
    s.stop().await;
}

#[tokio::test]
async fn unusable_certificate_files_stop_the_coordinator_with_the_path() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (cert, key) = certificate(dir.path());
    let garbage = dir.path().join("garbage.pem");
    std::fs::write(&garbage, "not a certificate").expect("write");
    let missing = dir.path().join("missing.pem");
    // A key, but another certificate's: both files are named.
    let other = tempfile::tempdir().expect("tempdir");
    let (_, other_key) = certificate(other.path());
    let mismatch = format!(
        "the private key in {} is not the key of the certificate in {}",
        other_key.display(),
        cert.display()
    );
    for (c, k, want) in [
        (&cert, &other_key, mismatch.as_str()),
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
            connect_to: None,
        },
        async {},
    )
    .await;
    let msg = r.expect_err("refused").to_string();
    assert!(msg.contains("garbage.pem"), "{msg}");
}

/// `portalfarm health` and the image's probe script against a coordinator
/// process serving TLS with a certificate that does not name 127.0.0.1:
/// the script's own-process probe passes (liveness on loopback, no identity
/// check), a probe that trusts nothing, or checks the name, fails, one that
/// trusts the certificate passes, and the probe fails once the process is
/// gone.
#[test]
fn the_health_probe_speaks_https() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (cert, key) = certificate_for(dir.path(), &["coord.example", "localhost"]);
    let bin = env!("CARGO_BIN_EXE_portalfarm");
    // The address by environment, not `--addr`: the probe script reads the
    // process's `--addr` first, and port 0 is not where it listens.
    let mut coord = std::process::Command::new(bin)
        .args(["coordinator", "--data"])
        .arg(dir.path().join("data"))
        .arg("--tls-cert")
        .arg(&cert)
        .arg("--tls-key")
        .arg(&key)
        .env("PORTALFARM_ADDR", "127.0.0.1:0")
        .env_remove("PORTALFARM_TOKEN")
        .env_remove("PORTALFARM_WORKER_TOKEN")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .map(KillOnDrop)
        .expect("start the coordinator");
    let port = announced_port(
        coord.0.stdout.take().expect("stdout"),
        "listening on https://",
    );
    let health = |args: &[&str]| {
        let out = std::process::Command::new(bin)
            .arg("health")
            .args(args)
            .env_remove("PORTALFARM_CA_CERT")
            .output()
            .expect("run portalfarm health");
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let ip_url = format!("https://127.0.0.1:{port}/healthz");
    let t0 = std::time::Instant::now();
    while !health(&[&ip_url, "--insecure-loopback"]).0 {
        assert!(
            coord.0.try_wait().expect("poll").is_none(),
            "the coordinator exited"
        );
        assert!(t0.elapsed() < Duration::from_secs(20), "never healthy");
        std::thread::sleep(Duration::from_millis(50));
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/docker/healthcheck.sh");
    let pid = coord.0.id().to_string();
    let probe = |args: &[&str]| {
        let out = std::process::Command::new("bash")
            .arg(script)
            .args(args)
            .env("PORTALFARM_HEALTHCHECK_PID", &pid)
            .env("PORTALFARM_ADDR", format!("127.0.0.1:{port}"))
            .env_remove("PORTALFARM_CA_CERT")
            .env_remove("PORTALFARM_TLS_CERT")
            .output()
            .expect("run the probe script");
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (ok, err) = probe(&[]);
    assert!(ok, "the role's own probe over https: {err}");

    let (ok, err) = health(&[&ip_url]);
    assert!(!ok && err.contains("UnknownIssuer"), "{err}");
    // Said once, by the command's error, not also by the verifier's log.
    assert!(!err.contains("rustls_platform_verifier"), "{err}");
    let cert_s = cert.to_str().expect("utf-8 path");
    let (ok, err) = health(&[&ip_url, "--ca-cert", cert_s]);
    assert!(!ok && err.contains("not valid for name"), "{err}");
    let name_url = format!("https://localhost:{port}/healthz");
    let (ok, err) = health(&[&name_url, "--ca-cert", cert_s]);
    assert!(ok, "{err}");
    let (ok, err) = probe(&[&name_url]);
    assert!(
        !ok,
        "the script's URL probe must check the certificate: {err}"
    );
    let (ok, err) = health(&[
        &format!("https://127.0.0.1:{port}/nope"),
        "--insecure-loopback",
    ]);
    assert!(!ok && err.contains("404"), "{err}");
    let (ok, err) = health(&["https://coord.example/healthz", "--insecure-loopback"]);
    assert!(!ok && err.contains("loopback URLs only"), "{err}");
    let (ok, err) = health(&[&format!("http://127.0.0.1:{port}/healthz")]);
    assert!(!ok, "plain HTTP to a TLS port: {err}");

    coord.0.kill().expect("kill");
    coord.0.wait().expect("wait");
    let (ok, err) = probe(&[]);
    assert!(!ok, "a gone process must be unhealthy: {err}");
}

/// `serve` with TLS on one address that is not where `localhost` goes
/// (127.0.0.2 here; a LAN address in use): its in-process workers ask for
/// `https://localhost:PORT`, the name its certificate holds, at the address
/// it serves. They used to dial `localhost` itself, found nothing there and
/// retried forever, while every job stayed queued.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serve_over_tls_on_one_address_renders_with_its_own_workers() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (cert, key) = certificate_for(dir.path(), &["localhost", "127.0.0.2"]);
    let mut serve = tokio::process::Command::new(env!("CARGO_BIN_EXE_portalfarm"))
        .args(["serve", "--workers", "1", "--addr", "127.0.0.2:0"])
        .arg("--data")
        .arg(dir.path().join("data"))
        .arg("--tls-cert")
        .arg(&cert)
        .arg("--tls-key")
        .arg(&key)
        .env_remove("PORTALFARM_TOKEN")
        .env_remove("PORTALFARM_WORKER_TOKEN")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .kill_on_drop(true)
        .spawn()
        .expect("start serve");
    let stdout = serve
        .stdout
        .take()
        .expect("stdout")
        .into_owned_fd()
        .expect("fd");
    let port = tokio::task::spawn_blocking(move || {
        announced_port(std::fs::File::from(stdout), "dashboard: https://")
    })
    .await
    .expect("read the banner");
    let client = Client::with_ca_cert(&format!("https://127.0.0.2:{port}"), None, Some(&cert))
        .expect("client");
    let submission = SubmitJob {
        scene: SCENE.to_string(),
        settings: small(),
        name: None,
        priority: 0,
    };
    let t0 = std::time::Instant::now();
    let job = loop {
        match client.submit(&submission, None).await {
            Ok(job) => break job,
            Err(e) => {
                assert!(t0.elapsed() < Duration::from_secs(30), "never served: {e}");
                assert!(serve.try_wait().expect("poll").is_none(), "serve exited");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    };
    // (Rendered by serve's own workers.)
    completes_as_local(&client, &job.id, 60).await;
    let _ = serve.start_kill();
    let _ = serve.wait().await;
}

/// The port a server process started on port 0 announces on the first
/// line of its output containing `marker` (`...marker<host>:<port>[/]`),
/// within 30 s. Its output is read on a thread to the end, so the process
/// never blocks writing it. Reading the port a server picked leaves no
/// window in which another test could take a port found free and handed
/// over.
fn announced_port(out: impl std::io::Read + Send + 'static, marker: &str) -> u16 {
    use std::io::BufRead;
    let (tx, rx) = std::sync::mpsc::channel();
    let m = marker.to_string();
    std::thread::spawn(move || {
        let mut lines = std::io::BufReader::new(out).lines().map_while(Result::ok);
        if let Some(line) = lines.by_ref().find(|l| l.contains(&m)) {
            let _ = tx.send(line);
        }
        lines.for_each(drop);
    });
    let line = rx
        .recv_timeout(Duration::from_secs(30))
        .unwrap_or_else(|e| panic!("the server never said {marker}...: {e}"));
    line.trim_end()
        .trim_end_matches('/')
        .rsplit(':')
        .next()
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no port in {line:?}"))
}

/// A child process killed when the test ends, passed or not (a std
/// `Child` dropped keeps running).
struct KillOnDrop(std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Which certificate files `serve`'s own workers, trusting the file itself
/// and asking for `localhost`, accept ([`portalfarm::farm::tls::check_trusted_as`]),
/// and `serve` refusing at start-up one they would not: it started with a
/// self-signed CA certificate, took jobs, and never rendered one.
#[test]
fn serve_refuses_a_certificate_its_own_workers_would_not_trust() {
    use portalfarm::farm::tls::check_trusted_as;
    let dir = tempfile::tempdir().expect("tempdir");
    let write = |name: &str, pem: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, pem).expect("write");
        p
    };
    let names = || vec!["localhost".to_string()];
    // A self-signed leaf naming localhost: trusted.
    let (plain, _) = certificate_for(dir.path(), &["localhost"]);
    assert!(check_trusted_as(&plain, "localhost").is_ok());
    // The same naming another host only: not.
    let other = rcgen::generate_simple_self_signed(vec!["example.com".to_string()]).expect("cert");
    let other = write("other.pem", &other.cert.pem());
    assert!(check_trusted_as(&other, "localhost").is_err());
    // A self-signed CA certificate naming localhost (openssl's default
    // CA:TRUE): a CA is no leaf.
    let ca_key = rcgen::KeyPair::generate().expect("key");
    let mut ca_params = rcgen::CertificateParams::new(names()).expect("params");
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    let ca_cert = ca_params.self_signed(&ca_key).expect("ca");
    let ca = write("ca.pem", &ca_cert.pem());
    let ca_key_file = write("ca-key.pem", &ca_key.serialize_pem());
    assert!(check_trusted_as(&ca, "localhost").is_err());
    // A leaf signed by that CA: not alone, but with the CA after it.
    let leaf_key = rcgen::KeyPair::generate().expect("key");
    let issuer = rcgen::Issuer::new(ca_params, &ca_key);
    let leaf = rcgen::CertificateParams::new(names())
        .expect("params")
        .signed_by(&leaf_key, &issuer)
        .expect("leaf");
    let alone = write("leaf.pem", &leaf.pem());
    assert!(check_trusted_as(&alone, "localhost").is_err());
    let chain = write("chain.pem", &format!("{}{}", leaf.pem(), ca_cert.pem()));
    assert!(check_trusted_as(&chain, "localhost").is_ok());

    // `serve` given the CA certificate stops at once, saying why (a
    // `serve` that started would run on: it is given 60 s); given no
    // certificate at all, it says that, not how to make one.
    let serve = |cert: &Path| {
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_portalfarm"))
            .args(["serve", "--workers", "1", "--addr", "127.0.0.1:0"])
            .arg("--data")
            .arg(dir.path().join("data"))
            .arg("--tls-cert")
            .arg(cert)
            .arg("--tls-key")
            .arg(&ca_key_file)
            .env_remove("PORTALFARM_TOKEN")
            .env_remove("PORTALFARM_WORKER_TOKEN")
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("run serve");
        let t0 = std::time::Instant::now();
        let status = loop {
            if let Some(st) = child.try_wait().expect("poll") {
                break st;
            }
            if t0.elapsed() > Duration::from_secs(60) {
                let _ = child.kill();
                let _ = child.wait();
                panic!("serve started with {}", cert.display());
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        let mut err = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().expect("stderr"), &mut err)
            .expect("read");
        assert!(!status.success(), "{err}");
        err
    };
    let err = serve(&ca);
    assert!(
        err.contains("ca.pem") && err.contains("not trusted for `localhost`"),
        "{err}"
    );
    assert!(err.contains("not a CA"), "{err}");
    let err = serve(&dir.path().join("missing.pem"));
    assert!(err.contains("missing.pem"), "{err}");
    assert!(!err.contains("not a CA"), "{err}");
}
