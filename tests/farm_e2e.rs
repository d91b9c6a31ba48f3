//! End to end with real processes: a coordinator and worker processes
//! render `scenes/hallway.obj`, and the image must equal the local `render`
//! bytes; also with a worker SIGKILLed or SIGTERMed mid-job, and with the
//! coordinator SIGKILLed and restarted on the same data folder.

mod farm_support;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use farm_support::{BIN, coordinator, worker};
use portalfarm::farm::protocol::{Job, JobState};
use serde_json::json;

fn hallway() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes/hallway.obj")
}

/// The local `render` command's PFM bytes.
fn local_pfm(dir: &Path, opts: &[&str]) -> Vec<u8> {
    let out = dir.join("local.pfm");
    let st = Command::new(BIN)
        .arg("render")
        .arg(hallway())
        .arg("-o")
        .arg(&out)
        .args(opts)
        .arg("-q")
        .stdout(Stdio::null())
        .status()
        .expect("render");
    assert!(st.success());
    std::fs::read(out).expect("local image")
}

fn client() -> reqwest::Client {
    portalfarm::farm::tls::client_builder(None)
        .expect("http client")
        .timeout(Duration::from_secs(10))
        .build()
        .expect("client")
}

async fn submit(url: &str, settings: serde_json::Value) -> Job {
    let scene = std::fs::read_to_string(hallway()).expect("scene");
    let r = client()
        .post(format!("{url}/v1/jobs"))
        .json(&json!({"scene": scene, "settings": settings, "name": "e2e"}))
        .send()
        .await
        .expect("submit");
    assert_eq!(r.status(), 201);
    r.json().await.expect("job")
}

/// The job, riding out a coordinator that is restarting.
async fn poll(url: &str, id: &str) -> Option<Job> {
    client()
        .get(format!("{url}/v1/jobs/{id}"))
        .send()
        .await
        .ok()?
        .json()
        .await
        .ok()
}

async fn wait_until(url: &str, id: &str, secs: u64, what: &str, f: impl Fn(&Job) -> bool) -> Job {
    let t0 = Instant::now();
    loop {
        if let Some(j) = poll(url, id).await {
            assert_ne!(j.state, JobState::Failed, "{:?}", j.error);
            if f(&j) {
                return j;
            }
        }
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

async fn farm_pfm(url: &str, id: &str) -> Vec<u8> {
    client()
        .get(format!("{url}/v1/jobs/{id}/image?format=pfm"))
        .send()
        .await
        .expect("image")
        .bytes()
        .await
        .expect("bytes")
        .to_vec()
}

#[tokio::test]
async fn coordinator_and_two_workers_match_local_render() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (_c, url) = coordinator(&dir.path().join("data"), "127.0.0.1:0", 5000, &[]);
    let _w1 = worker(&url, "w1", None);
    let _w2 = worker(&url, "w2", None);
    let out = dir.path().join("farm.pfm");
    // Different tiling and passes than the local render: same bytes.
    let st = Command::new(BIN)
        .arg("submit")
        .arg(hallway())
        .args(["--server", &url, "--wait", "-o"])
        .arg(&out)
        .args(["--width", "48", "--height", "32", "--spp", "4"])
        .args(["--tile", "10", "--samples-per-pass", "1"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .expect("submit");
    assert!(st.success());
    let farm = std::fs::read(&out).expect("farm image");
    let local = local_pfm(
        dir.path(),
        &["--width", "48", "--height", "32", "--spp", "4"],
    );
    assert_eq!(farm, local, "farm image differs from local render");
}

/// `submit --wait` warns of a job's clipped samples, as `render` does for
/// its own (it said only that the job completed).
#[tokio::test]
async fn submit_warns_of_clipped_samples() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (_c, url) = coordinator(&dir.path().join("data"), "127.0.0.1:0", 5000, &[]);
    let _w = worker(&url, "w1", None);
    let scene = dir.path().join("lamp.obj");
    std::fs::write(
        &scene,
        "camera 0 1 0  0 0 0  0 0 -1  60\nmaterial w diffuse 0.8 0.8 0.8\n\
         plane 0 0 0  0 1 0  w\npointlight 0 0.15 0  1e9 1e9 1e9\n",
    )
    .expect("scene");
    let o = Command::new(BIN)
        .arg("submit")
        .arg(&scene)
        .args(["--server", &url, "--wait"])
        .args(["--width", "8", "--height", "6", "--spp", "2"])
        .output()
        .expect("submit");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.lines()
            .any(|l| l.starts_with("warning: ") && l.contains("samples clipped at radiance 2^31")),
        "{err}"
    );
}

/// A scene the server refuses (past its `--max-spp` here) is told as a
/// local parse error is: file, line, keyword, once (it was `server said
/// 422 invalid_scene: line 3: samples: ... (line 3)`, no file); a scene
/// sent as JSON (it has a material library) says its error names JSON's
/// paths.
#[tokio::test]
async fn submit_tells_the_servers_scene_error_at_the_files_line() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (_c, url) = coordinator(
        &dir.path().join("data"),
        "127.0.0.1:0",
        5000,
        &["--max-spp", "8"],
    );
    let text = std::fs::read_to_string(hallway()).expect("scene");
    let plain = dir.path().join("plain.obj");
    std::fs::write(&plain, &text).expect("scene");
    let with_mtl = dir.path().join("with-mtl.obj");
    std::fs::write(&with_mtl, format!("{text}mtllib m.mtl\n")).expect("scene");
    std::fs::write(dir.path().join("m.mtl"), "newmtl grey\nKd 0.5 0.5 0.5\n").expect("mtl");
    let line = text
        .lines()
        .position(|l| l.starts_with("samples "))
        .expect("a samples line")
        + 1;
    for (scene, want) in [
        (&plain, format!("{}:{line}: samples: ", plain.display())),
        (
            &with_mtl,
            format!("{}: defaults.samples", with_mtl.display()),
        ),
    ] {
        let o = Command::new(BIN)
            .arg("submit")
            .arg(scene)
            .args(["--server", &url])
            .output()
            .expect("submit");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{err}");
        assert!(err.contains(&want), "{err}");
        assert!(err.contains("(server said 422 invalid_scene)"), "{err}");
        assert_eq!(err.matches("line").count(), 0, "{err}");
        assert_eq!(err.contains("sent as JSON"), scene == &with_mtl, "{err}");
    }
}

/// `submit --wait` against a full queue waits for room, as it waits out a
/// coordinator that is away (it failed at once on the 503 `queue_full`);
/// without `--wait` it still fails at once.
#[tokio::test]
async fn submit_wait_waits_for_room_in_a_full_queue() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (_c, url) = coordinator(
        &dir.path().join("data"),
        "127.0.0.1:0",
        5000,
        &["--max-open-units", "4"],
    );
    // Four units hold the whole queue while no worker runs.
    let first = submit(
        &url,
        json!({"width": 16, "height": 16, "tile": 8, "spp": 1}),
    )
    .await;
    let submit_one = |wait: bool| {
        let mut c = Command::new(BIN);
        c.arg("submit")
            .arg(hallway())
            .args(["--server", &url])
            .args(["--width", "8", "--height", "8", "--spp", "1"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        if wait {
            c.arg("--wait");
        }
        c
    };
    let o = submit_one(false).output().expect("submit");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("queue_full"));
    let mut waiting = submit_one(true).spawn().expect("submit --wait");
    // Its stderr, read as it comes: the worker starts once it said it
    // waits (started after a fixed pause, a slow start of `submit` found
    // the queue already drained, and never waited).
    let stderr = waiting.stderr.take().expect("piped stderr");
    let (said_tx, said_rx) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        use std::io::BufRead;
        let mut all = String::new();
        for line in std::io::BufReader::new(stderr).lines() {
            let Ok(line) = line else { break };
            if line.contains("the server's queue is full") {
                let _ = said_tx.send(());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    let said = tokio::task::spawn_blocking(move || said_rx.recv_timeout(Duration::from_secs(30)))
        .await
        .expect("join");
    assert!(said.is_ok(), "submit --wait never said it waits");
    let _w = worker(&url, "w1", None);
    wait_until(&url, &first.id, 60, "the first job ends", |j| {
        j.state == JobState::Completed
    })
    .await;
    let status = tokio::task::spawn_blocking(move || waiting.wait())
        .await
        .expect("join")
        .expect("submit --wait");
    let err = reader.join().expect("stderr reader");
    assert!(status.success(), "{err}");
    assert!(err.contains("the server's queue is full"), "{err}");
    assert!(err.contains("completed"), "{err}");
}

const SLOW: [&str; 6] = ["--width", "48", "--height", "32", "--spp", "96"];

fn slow_settings() -> serde_json::Value {
    json!({"width": 48, "height": 32, "spp": 96, "tile": 16, "samples_per_pass": 8})
}

#[tokio::test]
async fn worker_killed_or_stopped_mid_job() {
    let dir = tempfile::tempdir().expect("tempdir");
    // A long lease: only an explicit release on SIGTERM frees a unit fast.
    let (_c, url) = coordinator(&dir.path().join("data"), "127.0.0.1:0", 1500, &[]);
    let local = local_pfm(dir.path(), &SLOW);

    // SIGKILL: the lost unit comes back after its lease (1.5 s).
    let mut a = worker(&url, "a", None);
    let job = submit(&url, slow_settings()).await;
    let seen = wait_until(&url, &job.id, 30, "first units", |j| {
        j.progress.units_done >= 4
    })
    .await;
    a.sigkill();
    assert!(
        seen.progress.units_done < seen.progress.units_total,
        "killed after the end"
    );
    let _b = worker(&url, "b", None);
    let done = wait_until(&url, &job.id, 40, "completion after SIGKILL", |j| {
        j.state == JobState::Completed
    })
    .await;
    assert_eq!(done.progress.units_done, done.progress.units_total);
    assert_eq!(farm_pfm(&url, &job.id).await, local);
}

#[tokio::test]
async fn worker_sigterm_releases_its_lease() {
    let dir = tempfile::tempdir().expect("tempdir");
    // With a 60 s lease, finishing quickly proves the lease was released.
    let (_c, url) = coordinator(&dir.path().join("data"), "127.0.0.1:0", 60_000, &[]);
    let mut a = worker(&url, "a", None);
    let job = submit(
        &url,
        json!({"width": 48, "height": 32, "spp": 32, "tile": 16, "samples_per_pass": 4}),
    )
    .await;
    let seen = wait_until(&url, &job.id, 30, "first units", |j| {
        j.progress.units_done >= 2
    })
    .await;
    a.sigterm_and_wait();
    let after = poll(&url, &job.id).await.expect("job");
    assert!(seen.progress.units_done < after.progress.units_total);
    let t0 = Instant::now();
    let _b = worker(&url, "b", None);
    wait_until(&url, &job.id, 30, "completion after SIGTERM", |j| {
        j.state == JobState::Completed
    })
    .await;
    assert!(t0.elapsed() < Duration::from_secs(30));
    let local = local_pfm(
        dir.path(),
        &["--width", "48", "--height", "32", "--spp", "32"],
    );
    assert_eq!(farm_pfm(&url, &job.id).await, local);
}

#[tokio::test]
async fn coordinator_killed_and_restarted_mid_job() {
    let dir = tempfile::tempdir().expect("tempdir");
    let data = dir.path().join("data");
    let (mut c1, url) = coordinator(&data, "127.0.0.1:0", 2000, &[]);
    let addr = url.trim_start_matches("http://").to_string();
    let logs = [dir.path().join("w1.log"), dir.path().join("w2.log")];
    let _w1 = worker(&url, "w1", Some(&logs[0]));
    let _w2 = worker(&url, "w2", Some(&logs[1]));
    let job = submit(&url, slow_settings()).await;
    let before = wait_until(&url, &job.id, 30, "first units", |j| {
        j.progress.units_done >= 6
    })
    .await;
    c1.sigkill();
    assert!(before.progress.units_done < before.progress.units_total);
    // Same address and data folder; the workers reconnect by themselves.
    let (_c2, url2) = coordinator(&data, &addr, 2000, &[]);
    assert_eq!(url2, url);
    let resumed = poll(&url, &job.id).await.expect("job survived the restart");
    assert!(
        resumed.progress.units_done >= before.progress.units_done,
        "acknowledged units lost: {} < {}",
        resumed.progress.units_done,
        before.progress.units_done
    );
    let done = wait_until(&url, &job.id, 60, "completion after restart", |j| {
        j.state == JobState::Completed
    })
    .await;
    assert_eq!(done.progress.units_done, done.progress.units_total);
    assert_eq!(farm_pfm(&url, &job.id).await, local_pfm(dir.path(), &SLOW));
    // Leases issued before the restart are still the restarted
    // coordinator's (their ids are signed with the data folder's key): no
    // worker had a result refused or was told its lease was unknown.
    for log in &logs {
        let text = std::fs::read_to_string(log).expect("worker log");
        assert!(text.contains("worker registered"), "{text}");
        assert!(!text.contains("result refused"), "{text}");
        assert!(!text.contains("lease unknown"), "{text}");
    }
}
