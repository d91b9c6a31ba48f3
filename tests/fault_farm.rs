//! Fault test (issue 6) with real processes: a coordinator process on a
//! fixed data folder and port, worker processes (some of them reaching it
//! through a TCP proxy that cuts result uploads midway), and small jobs kept
//! queued while a fault schedule drawn from a seed SIGKILLs random workers
//! (and starts replacements), SIGKILLs the coordinator and restarts it on
//! the same port and data, and cuts uploads. At the end every job must be
//! complete, every image byte-identical to its local render, and the logs
//! must show the faults. Prints the seed and the faults injected by kind.
//!
//! Replay another schedule with `PORTALFARM_FAULT_SEED=<u64> cargo test
//! --test fault_farm -- --nocapture`; `PORTALFARM_FAULT_LOGS=<dir>` keeps
//! the data folder and every process's log there.

mod farm_support;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use farm_support::{Proc, SCENE, coordinator, coordinator_log, local_render, pfm, worker};
use portalfarm::farm::protocol::{IDEMPOTENCY_HEADER, Job, JobState};
use portalfarm::render::SettingsOverrides;
use serde_json::json;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

const SEED_VAR: &str = "PORTALFARM_FAULT_SEED";
const LOGS_VAR: &str = "PORTALFARM_FAULT_LOGS";
const DEFAULT_SEED: u64 = 0x5eed_fa17;
const WORKERS: usize = 4;
/// Workers in slots `0..PROXIED` talk through the cutting proxy.
const PROXIED: usize = 2;
/// Short, so a killed worker's unit comes back quickly.
const LEASE_MS: u64 = 1000;
/// A unit whose lease runs out on three killed workers would fail its job
/// (right for a unit that keeps killing workers, a flake here, where the
/// kills are random): this test is about losing nothing, so the limit is
/// out of reach. Stored results fold as soon as they pass the film's size
/// (a few per job), so SIGKILLs land between, during and after folds.
const COORDINATOR_FLAGS: &[&str] = &["--max-unit-failures", "1000", "--fold-bytes", "0"];
const STEPS: usize = 22;
/// Unfinished jobs present before every fault, so each lands on running work.
const BACKLOG: usize = 2;
const DEADLINE: Duration = Duration::from_secs(120);

/// SplitMix64: the whole schedule is a function of the seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `lo..hi` (the modulo bias is irrelevant at these sizes).
    fn range(&mut self, lo: u64, hi: u64) -> u64 {
        lo + self.next() % (hi - lo)
    }
}

#[derive(Debug, Clone, Copy)]
enum Fault {
    /// SIGKILL the worker in this slot and start a replacement there.
    KillWorker(usize),
    /// SIGKILL the coordinator, stay down this many ms, restart it.
    RestartCoordinator(u64),
    /// Cut this many of the next result uploads through the proxy.
    CutUploads(u32),
}

#[derive(Debug)]
struct Step {
    wait_ms: u64,
    fault: Fault,
}

fn seed() -> u64 {
    match std::env::var(SEED_VAR) {
        Ok(s) => {
            let s = s.trim();
            let parsed = match s.strip_prefix("0x") {
                Some(hex) => u64::from_str_radix(hex, 16),
                None => s.parse(),
            };
            parsed.unwrap_or_else(|e| panic!("{SEED_VAR}={s:?} is not a u64: {e}"))
        }
        Err(_) => DEFAULT_SEED,
    }
}

fn shuffle(rng: &mut Rng, v: &mut [u64]) {
    for i in (1..v.len()).rev() {
        let j = rng.range(0, i as u64 + 1) as usize;
        v.swap(i, j);
    }
}

/// Faults drawn at random, every kind at least once. The last third has
/// no coordinator restart but at least two worker kills: a restart reloads
/// every unfinished unit from the database, so only kills after the last
/// restart show that the scheduler itself loses no unit.
fn schedule(rng: &mut Rng) -> Vec<Step> {
    const KILL: u64 = 0;
    const RESTART: u64 = 1;
    const CUT: u64 = 2;
    let tail_len = STEPS / 3;
    let mut head = vec![RESTART];
    while head.len() < STEPS - tail_len {
        // Worker kills 45 %, coordinator restarts 15 %, cuts 40 %.
        head.push(match rng.range(0, 100) {
            0..45 => KILL,
            45..60 => RESTART,
            _ => CUT,
        });
    }
    let mut tail = vec![KILL, KILL, CUT];
    while tail.len() < tail_len {
        tail.push(if rng.range(0, 100) < 55 { KILL } else { CUT });
    }
    shuffle(rng, &mut head);
    shuffle(rng, &mut tail);
    head.into_iter()
        .chain(tail)
        .map(|k| {
            let fault = match k {
                KILL => Fault::KillWorker(rng.range(0, WORKERS as u64) as usize),
                RESTART => Fault::RestartCoordinator(rng.range(100, 600)),
                _ => Fault::CutUploads(rng.range(1, 4) as u32),
            };
            Step {
                wait_ms: rng.range(150, 500),
                fault,
            }
        })
        .collect()
}

/// Job `i`: 4 tiles x 4 passes, a few tens of ms of rendering per unit.
fn settings(i: u64) -> SettingsOverrides {
    SettingsOverrides {
        width: Some(32),
        height: Some(32),
        spp: Some(96),
        seed: Some(i),
        tile: Some(16),
        samples_per_pass: Some(24),
        ..Default::default()
    }
}

// ---------------------------------------------------------------- proxy

/// Upload cuts the schedule has asked for, and those made. Cuts alternate
/// between the two ways a line can die during an upload: halfway through
/// the body (nothing reaches the coordinator intact), and after the whole
/// body with the reply lost (the unit is stored; the worker's retry is a
/// stale duplicate that must change nothing).
#[derive(Default)]
struct Cutter {
    armed: AtomicU32,
    made: AtomicU32,
    mid_body: AtomicU32,
    reply_lost: AtomicU32,
}

impl Cutter {
    fn take(&self) -> bool {
        self.armed
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |b| b.checked_sub(1))
            .is_ok()
    }
}

async fn proxy(listener: TcpListener, upstream: SocketAddr, cutter: Arc<Cutter>) {
    loop {
        let Ok((s, _)) = listener.accept().await else {
            return;
        };
        tokio::spawn(pipe(s, upstream, cutter.clone()));
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Where a result upload (`PUT /v1/worker/leases/ID/result`, or the
/// worker's batch `POST /v1/worker/results?...`) starts.
fn upload_start(chunk: &[u8]) -> Option<usize> {
    let (at, method) = match find(chunk, b"/result ") {
        Some(at) => (at, &b"PUT "[..]),
        None => (find(chunk, b"/v1/worker/results")?, &b"POST "[..]),
    };
    Some(
        chunk[..at]
            .windows(method.len())
            .rposition(|w| w == method)
            .unwrap_or(0),
    )
}

fn content_length(head: &[u8]) -> Option<usize> {
    String::from_utf8_lossy(head).lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        if k.trim().eq_ignore_ascii_case("content-length") {
            v.trim().parse().ok()
        } else {
            None
        }
    })
}

/// Forwards an upload's head and then half (`whole == false`) or all of
/// its body; `false` if the worker hung up first.
async fn forward_upload(
    down: &mut (impl AsyncRead + Unpin),
    up: &mut (impl AsyncWrite + Unpin),
    mut req: Vec<u8>,
    whole: bool,
) -> bool {
    let mut buf = vec![0u8; 16 * 1024];
    let head_end = loop {
        if let Some(i) = find(&req, b"\r\n\r\n") {
            break i + 4;
        }
        match down.read(&mut buf).await {
            Ok(0) | Err(_) => return false,
            Ok(n) => req.extend_from_slice(&buf[..n]),
        }
    };
    let body = content_length(&req[..head_end]).unwrap_or(0);
    let keep = head_end + if whole { body } else { body / 2 };
    while req.len() < keep {
        match down.read(&mut buf).await {
            Ok(0) | Err(_) => return false,
            Ok(n) => req.extend_from_slice(&buf[..n]),
        }
    }
    up.write_all(&req[..keep]).await.is_ok() && up.flush().await.is_ok()
}

/// Forwards one connection, cutting the first upload in it while cuts are
/// armed.
async fn pipe(mut down: TcpStream, upstream: SocketAddr, cutter: Arc<Cutter>) {
    let Ok(mut up) = TcpStream::connect(upstream).await else {
        return;
    };
    let (mut dr, mut dw) = down.split();
    let (mut ur, mut uw) = up.split();
    // Set once the upload's reply is to be swallowed.
    let swallow = std::sync::atomic::AtomicBool::new(false);
    let to_up = async {
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            let n = match dr.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            let chunk = &buf[..n];
            if let Some(start) = upload_start(chunk)
                && cutter.take()
            {
                let whole = cutter.made.fetch_add(1, Ordering::SeqCst) % 2 == 1;
                swallow.store(whole, Ordering::SeqCst);
                if uw.write_all(&chunk[..start]).await.is_ok()
                    && forward_upload(&mut dr, &mut uw, chunk[start..].to_vec(), whole).await
                {
                    let kind = if whole {
                        &cutter.reply_lost
                    } else {
                        &cutter.mid_body
                    };
                    kind.fetch_add(1, Ordering::SeqCst);
                    if whole {
                        // The reply, when it comes, ends the connection.
                        std::future::pending::<()>().await;
                    }
                } else {
                    // Not cut after all; leave the cut for the next upload.
                    cutter.made.fetch_sub(1, Ordering::SeqCst);
                    cutter.armed.fetch_add(1, Ordering::SeqCst);
                }
                return;
            }
            if uw.write_all(chunk).await.is_err() {
                return;
            }
        }
    };
    let to_down = async {
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            let n = match ur.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            if swallow.load(Ordering::SeqCst) || dw.write_all(&buf[..n]).await.is_err() {
                return;
            }
        }
    };
    tokio::select! {
        _ = to_up => {},
        _ = to_down => {},
    }
}

// ---------------------------------------------------------------- farm

struct Farm {
    dir: PathBuf,
    data: PathBuf,
    addr: String,
    url: String,
    proxy_url: String,
    coord: Proc,
    workers: Vec<Proc>,
    /// The name of each slot's worker now.
    names: Vec<String>,
    started: usize,
}

impl Farm {
    /// A new worker process for `slot` (its route fixed by the slot), with
    /// its own log file.
    fn start_worker(&mut self, slot: usize) -> Proc {
        let via = if slot < PROXIED {
            &self.proxy_url
        } else {
            &self.url
        };
        let name = format!("w{slot}-{}", self.started);
        self.started += 1;
        match self.names.get_mut(slot) {
            Some(n) => *n = name.clone(),
            None => self.names.push(name.clone()),
        }
        worker(via, &name, Some(&self.dir.join(format!("{name}.log"))))
    }

    fn kill_worker(&mut self, slot: usize) {
        if let Some(w) = self.workers.get_mut(slot) {
            w.sigkill();
        }
        let fresh = self.start_worker(slot);
        if let Some(w) = self.workers.get_mut(slot) {
            *w = fresh;
        }
    }

    fn restart_coordinator(&mut self, down: Duration) {
        self.coord.sigkill();
        std::thread::sleep(down);
        let (c, url) = coordinator(&self.data, &self.addr, LEASE_MS, COORDINATOR_FLAGS);
        assert_eq!(url, self.url, "restarted coordinator on another address");
        self.coord = c;
    }
}

/// Until worker `name` holds a unit, the backlog kept up meanwhile (the
/// jobs it would hold may have ended). Given up after 30 s, which fails
/// the test here: the kill went on, and a victim found idle at every kill
/// after the last restart failed the expiry check at the end instead, its
/// cause unsaid.
async fn wait_holding(c: &reqwest::Client, url: &str, name: &str, jobs: &mut Vec<(u64, String)>) {
    let t0 = Instant::now();
    let mut topped = Instant::now();
    loop {
        assert!(
            t0.elapsed() < Duration::from_secs(30),
            "worker {name} held no unit within 30 s"
        );
        if topped.elapsed() > Duration::from_millis(500) {
            keep_backlog(c, url, jobs).await;
            topped = Instant::now();
        }
        if let Ok(r) = c.get(format!("{url}/v1/workers")).send().await
            && let Ok(list) = r.json::<portalfarm::farm::protocol::WorkerList>().await
            && list
                .workers
                .iter()
                .any(|w| w.name == name && !w.current.is_empty())
        {
            return;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

fn client() -> reqwest::Client {
    portalfarm::farm::tls::client_builder(None)
        .expect("http client")
        .timeout(Duration::from_secs(10))
        .build()
        .expect("client")
}

/// Submits job `i`; the idempotency key makes a retry return the same job.
async fn submit(c: &reqwest::Client, url: &str, i: u64) -> String {
    let t0 = Instant::now();
    loop {
        let r = c
            .post(format!("{url}/v1/jobs"))
            .header(IDEMPOTENCY_HEADER, format!("fault-{i}"))
            .json(&json!({"scene": SCENE, "settings": settings(i), "name": format!("fault-{i}")}))
            .send()
            .await;
        if let Ok(r) = r
            && r.status().is_success()
            && let Ok(j) = r.json::<Job>().await
        {
            return j.id;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "cannot submit job {i}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The job, or `None` while the coordinator is unreachable. A failed or
/// canceled job fails the test at once.
async fn job(c: &reqwest::Client, url: &str, i: u64, id: &str) -> Option<Job> {
    let j: Job = c
        .get(format!("{url}/v1/jobs/{id}"))
        .send()
        .await
        .ok()?
        .json()
        .await
        .ok()?;
    assert!(
        !matches!(j.state, JobState::Failed | JobState::Canceled),
        "job {i} ({id}) {:?}: {:?}",
        j.state,
        j.error
    );
    Some(j)
}

fn completed(j: &Option<Job>) -> bool {
    j.as_ref().is_some_and(|j| j.state == JobState::Completed)
}

/// Submits jobs until `BACKLOG` of them are unfinished.
async fn keep_backlog(c: &reqwest::Client, url: &str, jobs: &mut Vec<(u64, String)>) {
    let mut open = 0;
    for (i, id) in jobs.iter() {
        if !completed(&job(c, url, *i, id).await) {
            open += 1;
        }
    }
    while open < BACKLOG {
        let i = jobs.len() as u64;
        jobs.push((i, submit(c, url, i).await));
        open += 1;
    }
}

fn lines_with(text: &str, all: &[&str]) -> usize {
    text.lines()
        .filter(|l| all.iter().all(|w| l.contains(w)))
        .count()
}

/// The text of every worker log in `dir`, proxied workers' and direct.
fn worker_logs(dir: &Path) -> (String, String) {
    let (mut proxied, mut direct) = (String::new(), String::new());
    let Ok(entries) = std::fs::read_dir(dir) else {
        return (proxied, direct);
    };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(slot) = name
            .strip_prefix('w')
            .and_then(|r| r.split('-').next())
            .and_then(|s| s.parse::<usize>().ok())
        else {
            continue;
        };
        let text = std::fs::read_to_string(e.path()).unwrap_or_default();
        if slot < PROXIED {
            proxied.push_str(&text);
        } else {
            direct.push_str(&text);
        }
    }
    (proxied, direct)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jobs_survive_killed_workers_restarted_coordinator_and_cut_uploads() {
    let seed = seed();
    eprintln!("fault_farm: seed {seed:#x} (set {SEED_VAR} to run another schedule)");
    let plan = schedule(&mut Rng(seed));
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = match std::env::var_os(LOGS_VAR) {
        Some(d) => {
            let d = PathBuf::from(d);
            std::fs::create_dir_all(&d).expect("create the logs folder");
            // Old logs would be counted again.
            let empty = std::fs::read_dir(&d).is_ok_and(|mut e| e.next().is_none());
            assert!(
                empty,
                "{LOGS_VAR}={} must be a new or empty folder",
                d.display()
            );
            d
        }
        None => tmp.path().to_path_buf(),
    };
    let data = dir.join("data");
    let (coord, url) = coordinator(&data, "127.0.0.1:0", LEASE_MS, COORDINATOR_FLAGS);
    let addr = url.trim_start_matches("http://").to_string();
    let upstream: SocketAddr = addr.parse().expect("coordinator address");
    let cutter = Arc::new(Cutter::default());
    let listener = TcpListener::bind("127.0.0.1:0").await.expect("bind proxy");
    let proxy_url = format!("http://{}", listener.local_addr().expect("proxy addr"));
    let proxy_task = tokio::spawn(proxy(listener, upstream, cutter.clone()));
    let mut farm = Farm {
        dir: dir.clone(),
        data: data.clone(),
        addr,
        url: url.clone(),
        proxy_url,
        coord,
        workers: Vec::new(),
        names: Vec::new(),
        started: 0,
    };
    for slot in 0..WORKERS {
        let w = farm.start_worker(slot);
        farm.workers.push(w);
    }

    let c = client();
    let mut jobs = Vec::new();
    let (mut kills, mut restarts) = (0u32, 0u32);
    let t0 = Instant::now();
    let last_restart = plan
        .iter()
        .rposition(|s| matches!(s.fault, Fault::RestartCoordinator(_)));
    for (i, step) in plan.iter().enumerate() {
        tokio::time::sleep(Duration::from_millis(step.wait_ms)).await;
        keep_backlog(&c, &url, &mut jobs).await;
        match step.fault {
            Fault::KillWorker(slot) => {
                // After the last restart, a kill must leave a lease to
                // expire (what the test checks there): the victim is
                // killed once it holds one (a replacement started a
                // moment before may hold none yet).
                if last_restart.is_some_and(|r| i > r) {
                    wait_holding(&c, &url, &farm.names[slot], &mut jobs).await;
                }
                tokio::task::block_in_place(|| farm.kill_worker(slot));
                kills += 1;
            }
            Fault::RestartCoordinator(down) => {
                let down = Duration::from_millis(down);
                tokio::task::block_in_place(|| farm.restart_coordinator(down));
                restarts += 1;
            }
            Fault::CutUploads(n) => {
                cutter.armed.fetch_add(n, Ordering::SeqCst);
            }
        }
    }
    let faults_over = t0.elapsed();

    let mut units = 0;
    for (i, id) in &jobs {
        loop {
            let j = job(&c, &url, *i, id).await;
            if let Some(j) = &j
                && j.state == JobState::Completed
            {
                assert_eq!(j.progress.units_done, j.progress.units_total);
                units += j.progress.units_total;
                break;
            }
            assert!(
                t0.elapsed() < DEADLINE,
                "job {i} ({id}) not complete after {DEADLINE:?}: {:?}",
                j.map(|j| j.progress)
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }
    let all_done = t0.elapsed();
    let (mid_body, reply_lost) = (
        cutter.mid_body.load(Ordering::SeqCst),
        cutter.reply_lost.load(Ordering::SeqCst),
    );
    let cuts = mid_body + reply_lost;

    for (i, id) in &jobs {
        let img = c
            .get(format!("{url}/v1/jobs/{id}/image?format=pfm"))
            .send()
            .await
            .expect("image")
            .bytes()
            .await
            .expect("image bytes");
        let o = settings(*i);
        let (_, film) = tokio::task::spawn_blocking(move || local_render(SCENE, &o))
            .await
            .expect("local render");
        assert!(
            pfm(&film) == img.as_ref(),
            "job {i} ({id}): farm image differs from the local render"
        );
    }

    // The faults, as the processes saw them.
    let clog = std::fs::read_to_string(coordinator_log(&data)).unwrap_or_default();
    let (plog, dlog) = worker_logs(&dir);
    let listening = lines_with(&clog, &["coordinator listening"]);
    let resumed = lines_with(&clog, &["job resumed"]);
    let expired = lines_with(&clog, &["lease expired"]);
    let folds = lines_with(&clog, &["stored units folded"]);
    let last_start = clog.rfind("coordinator listening").unwrap_or(0);
    let expired_late = lines_with(&clog[last_start..], &["lease expired"]);
    let unreachable = lines_with(&plog, &["coordinator not reachable"])
        + lines_with(&dlog, &["coordinator not reachable"]);
    // The failed request's URL names the upload.
    let upload_retries = lines_with(&plog, &["not reachable", "/result"]);
    let duplicates = lines_with(&plog, &["result delivered", "status=Duplicate"]);
    eprintln!(
        "fault_farm: faults injected: {kills} worker SIGKILL, {restarts} coordinator restarts, {cuts} cut uploads, total {} (cuts: {mid_body} mid-body, {reply_lost} reply lost)",
        kills + restarts + cuts
    );
    eprintln!(
        "fault_farm: {} jobs ({} units) complete and byte-identical to local renders; faults over {:.1} s, all done at {:.1} s; {} worker processes",
        jobs.len(),
        units,
        faults_over.as_secs_f64(),
        all_done.as_secs_f64(),
        farm.started
    );
    eprintln!(
        "fault_farm: logs: coordinator {listening} starts, {resumed} jobs resumed, {folds} folds, {expired} leases expired ({expired_late} after the last restart); workers {unreachable} unreachable-coordinator retries, {upload_retries} upload retries behind the proxy, {duplicates} acknowledged as duplicates"
    );
    assert!(
        kills > 0 && restarts > 0 && cuts > 0,
        "a fault kind was never injected"
    );
    assert_eq!(
        listening as u32,
        restarts + 1,
        "coordinator log does not show every restart"
    );
    assert!(
        resumed as u32 >= restarts,
        "each restart found unfinished jobs, but only {resumed} resumed"
    );
    assert!(folds > 0, "no stored results were folded");
    assert!(
        expired_late > 0,
        "no killed worker's lease expired after the last restart"
    );
    assert!(
        unreachable > 0,
        "no worker log shows the coordinator going away"
    );
    assert!(
        upload_retries > 0,
        "no proxied worker log shows a retried upload"
    );
    assert!(
        reply_lost == 0 || duplicates > 0,
        "uploads whose reply was lost were never retried as duplicates"
    );
    proxy_task.abort();
}
