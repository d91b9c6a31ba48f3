//! Farm overhead benchmarks (issue 5). Run with `cargo bench --bench farm`.
//!
//! 1. Scheduling throughput: a coordinator on loopback and many simulated
//!    workers (real HTTP/1.1 clients on kept-alive loopback connections,
//!    speaking the worker protocol) that return correctly sized zero results
//!    without tracing. Two measurements, each against a fresh coordinator:
//!    - *closed loop* (saturation throughput): every worker leases a batch,
//!      answers it at once in a batch whose reply carries its next leases,
//!      and repeats. Units per second is the number to read; its round trip
//!      is queueing by construction (Little's law: units in flight /
//!      throughput), so it is printed as such, not as a latency.
//!    - *open loop* (latency at a given throughput): each worker sends its
//!      batch on a fixed schedule, so the coordinator is offered a fixed
//!      rate of units whatever it answers; a request's latency counts from
//!      its *intended* send time, so a late reply also delays the requests
//!      queued behind it in the count (no coordinated omission, as wrk2
//!      does). The time between a reply and the next send stands for
//!      rendering. A run whose completed rate falls short of the offered one
//!      says so.
//!
//!    The simulated workers share the machine's cores with the coordinator;
//!    they all run on one current-thread runtime on a thread of their own,
//!    whose CPU time is reported beside the coordinator's (the rest of the
//!    process), per unit.
//! 2. Farm overhead: the same job rendered by `render_frame` (local) and by
//!    a coordinator with one in-process worker (a slot per core), in rounds
//!    that alternate the two; each round's ratio and the ratio of the
//!    fastest of each, in one run.
//! 3. Job listing under the scheduler's lock: a page of `GET /v1/jobs`
//!    (every state, and `state=queued`) and the metrics' job counts, with
//!    1 000 and with `FARM_BENCH_KEPT` (default 200 000) jobs kept, 99.9 %
//!    of them ended; each a mean over repeated calls, and the ratio of the
//!    two sizes (a page should cost the same however many jobs are kept).
//!
//! Environment: `FARM_BENCH_WORKERS` (simulated workers, default 64),
//! `FARM_BENCH_SLOTS` (units each leases and answers per request, as a real
//! worker with that many slots does; default 8),
//! `FARM_BENCH_UNITS` (tiles of the closed-loop job, default 16384),
//! `FARM_BENCH_RENDER_US` (closed loop: simulated render time of a batch,
//! in microseconds, between a reply and the next request; default 0),
//! `FARM_BENCH_RATE` (open loop: offered units per second, a comma list
//! runs each in turn; default 20000; 0 skips the open loop),
//! `FARM_BENCH_SECONDS` / `FARM_BENCH_WARMUP` (open loop: measured seconds
//! after warm-up seconds, default 5 / 1),
//! `FARM_BENCH_TRACE` (open loop: write every measured request's intended
//! send time and latency to `<value>-<rate>.csv`),
//! `FARM_BENCH_SIZE`/`FARM_BENCH_SPP` (overhead job, default 512 / 64),
//! `FARM_BENCH_ROUNDS` (overhead: alternating local/farm rounds, default 3),
//! `FARM_BENCH_SCENE` (default scenes/spheres.obj),
//! `FARM_BENCH_ONLY` (`throughput`, `overhead` or `listing`: run one),
//! `FARM_BENCH_DURABILITY` (`power`: an fsync per commit, see
//! `--durability`; default `process`).

use std::time::{Duration, Instant};

use portalfarm::farm::client::Client;
use portalfarm::farm::coordinator::scheduler::{JobEntry, NewJob, SchedConfig, Scheduler};
use portalfarm::farm::coordinator::{self, CoordinatorConfig};
use portalfarm::farm::protocol::{
    BatchItemStatus, JobState, LeaseBatchRequest, RESULT_BATCH_MEDIA_TYPE, RegisterWorker,
    Registered, SampleRange, SubmitJob, encode_result_batch,
};
use portalfarm::farm::store::Durability;
use portalfarm::farm::worker::{self, WorkerConfig};
use portalfarm::render::{Limits, Rect, SettingsOverrides, TileBuffer, render_frame};
use portalfarm::scene::model::SceneDefaults;
use portalfarm::scene::{Scene, parse};

type Error = Box<dyn std::error::Error + Send + Sync>;

fn env_u32(name: &str, default: u32) -> u32 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

async fn start(
    dir: &std::path::Path,
    poll_wait: Duration,
) -> Result<(String, tokio::sync::oneshot::Sender<()>), Error> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let url = format!("http://{}", listener.local_addr()?);
    let mut cfg = CoordinatorConfig::new(dir);
    cfg.poll_wait = poll_wait;
    if std::env::var("FARM_BENCH_DURABILITY").is_ok_and(|d| d == "power") {
        cfg.durability = Durability::Power;
    }
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(async move {
        let _ = coordinator::run(
            listener,
            async move {
                let _ = rx.await;
            },
            cfg,
        )
        .await;
    });
    Ok((url, tx))
}

// ------------------------------------------------------------ throughput

/// Finds `needle` in `hay`.
fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// A minimal HTTP/1.1 client on one kept-alive loopback connection: the
/// request head is written by hand and the reply parsed only as far as its
/// status and `Content-Length`. A simulated worker must cost the shared
/// cores as little as it can, so the benchmark measures the coordinator
/// rather than the client library.
struct Conn {
    stream: tokio::net::TcpStream,
    host: String,
    /// Bytes read and not yet consumed.
    buf: Vec<u8>,
}

impl Conn {
    async fn connect(host: &str) -> Result<Conn, Error> {
        let stream = tokio::net::TcpStream::connect(host).await?;
        stream.set_nodelay(true)?;
        Ok(Conn {
            stream,
            host: host.to_string(),
            buf: Vec::with_capacity(64 << 10),
        })
    }

    /// `POST path` with `body`; the reply's status and body.
    async fn post(
        &mut self,
        path: &str,
        content_type: &str,
        body: &[u8],
    ) -> Result<(u16, Vec<u8>), Error> {
        use std::io::Write as _;
        use tokio::io::AsyncWriteExt as _;
        let mut req = Vec::with_capacity(body.len() + 256);
        write!(
            req,
            "POST {path} HTTP/1.1\r\nhost: {}\r\ncontent-type: {content_type}\r\ncontent-length: {}\r\n\r\n",
            self.host,
            body.len()
        )?;
        req.extend_from_slice(body);
        self.stream.write_all(&req).await?;
        self.response().await
    }

    async fn response(&mut self) -> Result<(u16, Vec<u8>), Error> {
        loop {
            if let Some(end) = find(&self.buf, b"\r\n\r\n") {
                let head = std::str::from_utf8(&self.buf[..end])?;
                let mut lines = head.split("\r\n");
                let status: u16 = lines
                    .next()
                    .and_then(|l| l.split(' ').nth(1))
                    .and_then(|s| s.parse().ok())
                    .ok_or("reply without a status line")?;
                let mut len = 0usize;
                for l in lines {
                    let Some((k, v)) = l.split_once(':') else {
                        continue;
                    };
                    if k.eq_ignore_ascii_case("content-length") {
                        len = v.trim().parse()?;
                    } else if k.eq_ignore_ascii_case("transfer-encoding") {
                        return Err("chunked replies are not expected here".into());
                    }
                }
                let total = end + 4 + len;
                while self.buf.len() < total {
                    self.fill().await?;
                }
                let body = self.buf[end + 4..total].to_vec();
                self.buf.drain(..total);
                return Ok((status, body));
            }
            self.fill().await?;
        }
    }

    async fn fill(&mut self) -> Result<(), Error> {
        use tokio::io::AsyncReadExt as _;
        self.buf.reserve(16 << 10);
        if self.stream.read_buf(&mut self.buf).await? == 0 {
            return Err("the coordinator closed the connection".into());
        }
        Ok(())
    }
}

/// The fields of a lease the simulated worker needs (serde skips the rest).
#[derive(serde::Deserialize)]
struct SimLease {
    lease_id: String,
    rect: Rect,
    samples: SampleRange,
}

#[derive(serde::Deserialize)]
struct SimLeases {
    leases: Vec<SimLease>,
}

#[derive(serde::Deserialize)]
struct SimItem {
    status: BatchItemStatus,
}

#[derive(serde::Deserialize)]
struct SimReply {
    results: Vec<SimItem>,
    #[serde(default)]
    leases: Vec<SimLease>,
}

/// What one request of a simulated worker did.
struct Step {
    /// Units whose results the reply accepted.
    accepted: u64,
    /// Leases the reply carried.
    leased: usize,
}

/// One simulated worker with `slots` slots, speaking the real worker's
/// protocol: with nothing held, lease up to `slots` units; with units held,
/// answer all of them with correctly sized zero results in one batch whose
/// reply carries the next leases.
struct SimWorker {
    conn: Conn,
    slots: u32,
    lease_body: Vec<u8>,
    results_path: String,
    held: Vec<SimLease>,
}

impl SimWorker {
    async fn register(host: &str, slots: u32) -> Result<SimWorker, Error> {
        let mut conn = Conn::connect(host).await?;
        let body = serde_json::to_vec(&RegisterWorker {
            name: "bench".into(),
            slots,
            renderer: portalfarm::render::version::renderer_id().to_string(),
        })?;
        let (st, reply) = conn
            .post("/v1/worker/register", "application/json", &body)
            .await?;
        if st != 200 {
            return Err(format!("register: HTTP {st}").into());
        }
        let reg: Registered = serde_json::from_slice(&reply)?;
        Ok(SimWorker {
            conn,
            slots,
            lease_body: serde_json::to_vec(&LeaseBatchRequest {
                worker_id: reg.worker_id.clone(),
                max: slots,
                wait_ms: None,
            })?,
            results_path: format!(
                "/v1/worker/results?worker_id={}&lease={slots}",
                reg.worker_id
            ),
            held: Vec::new(),
        })
    }

    /// One request: a result batch (with its next leases) if units are
    /// held, else a lease request (long poll; 204 gives no leases).
    async fn step(&mut self) -> Result<Step, Error> {
        if self.held.is_empty() {
            let body = std::mem::take(&mut self.lease_body);
            let r = self
                .conn
                .post("/v1/worker/leases", "application/json", &body)
                .await;
            self.lease_body = body;
            let (st, reply) = r?;
            match st {
                204 => {}
                200 => self.held = serde_json::from_slice::<SimLeases>(&reply)?.leases,
                _ => return Err(format!("lease: HTTP {st}").into()),
            }
            return Ok(Step {
                accepted: 0,
                leased: self.held.len(),
            });
        }
        let tiles: Vec<Vec<u8>> = self
            .held
            .iter()
            .map(|l| {
                let mut tile = TileBuffer::new(l.rect);
                let n = l.samples.end - l.samples.start;
                for p in &mut tile.pixels {
                    p.count = n;
                }
                tile.encode()
            })
            .collect();
        let body = encode_result_batch(
            self.held
                .iter()
                .zip(&tiles)
                .map(|(l, t)| (l.lease_id.as_str(), t.as_slice())),
        );
        let (st, reply) = self
            .conn
            .post(&self.results_path, RESULT_BATCH_MEDIA_TYPE, &body)
            .await?;
        if st != 200 {
            return Err(format!("results: HTTP {st}: {}", String::from_utf8_lossy(&reply)).into());
        }
        let reply: SimReply = serde_json::from_slice(&reply)?;
        let accepted = reply
            .results
            .iter()
            .filter(|r| r.status == BatchItemStatus::Accepted)
            .count() as u64;
        self.held = reply.leases;
        debug_assert!(self.held.len() <= self.slots as usize);
        Ok(Step {
            accepted,
            leased: self.held.len(),
        })
    }
}

/// CPU time of the calling thread, from `/proc/thread-self/schedstat`
/// (nanoseconds on a CPU).
fn thread_cpu() -> Duration {
    std::fs::read_to_string("/proc/thread-self/schedstat")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .map(Duration::from_nanos)
        .unwrap_or_default()
}

/// CPU time (user + system) of the whole process so far, every thread, from
/// `/proc/self/stat` (in clock ticks of 1/100 s, Linux's USER_HZ).
fn process_cpu() -> Duration {
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            // Fields after the parenthesised command name; utime and stime
            // are fields 14 and 15 of the whole line.
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<u64> = rest
                .split_whitespace()
                .skip(11)
                .take(2)
                .map(|v| v.parse().ok())
                .collect::<Option<_>>()?;
            Some(Duration::from_millis(10 * (f.first()? + f.get(1)?)))
        })
        .unwrap_or_default()
}

/// Runs `f` on a current-thread runtime on a thread of its own, as the
/// simulated workers' side of the benchmark; returns its output and the CPU
/// time of that thread, and of the rest of the process meanwhile (the
/// coordinator).
fn on_client_thread<T: Send + 'static>(
    f: impl std::future::Future<Output = Result<T, Error>> + Send + 'static,
) -> Result<(T, Cpu), Error> {
    let before = process_cpu();
    let h = std::thread::Builder::new()
        .name("bench-clients".into())
        .spawn(move || -> Result<(T, Duration), Error> {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            let c0 = thread_cpu();
            let out = rt.block_on(f)?;
            Ok((out, thread_cpu().saturating_sub(c0)))
        })?;
    let (out, clients) = h.join().map_err(|_| "client thread panicked")??;
    let total = process_cpu().saturating_sub(before);
    Ok((
        out,
        Cpu {
            clients,
            coordinator: total.saturating_sub(clients),
        },
    ))
}

/// CPU time spent during one measurement.
#[derive(Clone, Copy)]
struct Cpu {
    /// The simulated workers' thread.
    clients: Duration,
    /// The rest of the process: the coordinator's runtime threads, its store
    /// writer and checkpointer (the bench's own main thread only waits).
    coordinator: Duration,
}

impl Cpu {
    fn describe(&self, units: u64, wall: f64) -> String {
        let per = |d: Duration| d.as_secs_f64() * 1e6 / units.max(1) as f64;
        format!(
            "CPU coordinator {:.2} s ({:.1} us/unit, {:.0} % of one core), clients {:.2} s ({:.1} us/unit, {:.0} %)",
            self.coordinator.as_secs_f64(),
            per(self.coordinator),
            100.0 * self.coordinator.as_secs_f64() / wall,
            self.clients.as_secs_f64(),
            per(self.clients),
            100.0 * self.clients.as_secs_f64() / wall,
        )
    }
}

/// Latency percentiles in milliseconds, with the sample count.
fn describe_latency(ms: &mut [f64]) -> String {
    ms.sort_by(f64::total_cmp);
    format!(
        "p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms, p99.9 {:.2} ms, max {:.2} ms (n = {})",
        percentile(ms, 0.5),
        percentile(ms, 0.9),
        percentile(ms, 0.99),
        percentile(ms, 0.999),
        ms.last().copied().unwrap_or(f64::NAN),
        ms.len()
    )
}

/// Submits a job of `tiles` 4x4 tiles (a square frame, at least that many)
/// times `passes` one-sample passes: `tiles x passes` units.
async fn submit_units(
    url: &str,
    scene_text: &str,
    tiles: u32,
    passes: u32,
) -> Result<(Client, String), Error> {
    let side = (f64::from(tiles).sqrt().ceil() as u32).max(1);
    let client = Client::new(url, None)?;
    let job = client
        .submit(
            &SubmitJob {
                scene: scene_text.to_string(),
                settings: SettingsOverrides {
                    width: Some(side * 4),
                    height: Some(side * 4),
                    tile: Some(4),
                    spp: Some(passes),
                    samples_per_pass: Some(1),
                    ..Default::default()
                },
                name: Some("throughput".into()),
                priority: 0,
            },
            None,
        )
        .await?;
    Ok((client, job.id))
}

/// What a closed-loop run saw.
struct ClosedRun {
    /// Round trip of every lease, ms (one entry per unit leased).
    latency_ms: Vec<f64>,
    accepted: u64,
    /// From the first request (every worker registered) to the last
    /// accepted result: the final long polls that find the queue empty are
    /// not part of the throughput.
    busy: Duration,
}

async fn register_all(host: &str, workers: u32, slots: u32) -> Result<Vec<SimWorker>, Error> {
    let mut sims = Vec::new();
    for _ in 0..workers {
        sims.push(SimWorker::register(host, slots).await?);
    }
    Ok(sims)
}

/// Closed loop: every worker leases, answers at once (after the simulated
/// render time), and repeats until the queue stays empty.
async fn closed_loop(
    host: String,
    workers: u32,
    slots: u32,
    render: Duration,
) -> Result<ClosedRun, Error> {
    let sims = register_all(&host, workers, slots).await?;
    let t0 = Instant::now();
    let tasks: Vec<_> = sims
        .into_iter()
        .map(|mut w| {
            tokio::spawn(async move {
                let mut lat = Vec::new();
                let mut accepted = 0;
                let mut last = t0;
                let mut empty = 0;
                loop {
                    if !w.held.is_empty() && !render.is_zero() {
                        tokio::time::sleep(render).await;
                    }
                    let t = Instant::now();
                    let s = w.step().await?;
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    accepted += s.accepted;
                    if s.accepted > 0 {
                        last = Instant::now();
                    }
                    lat.extend(std::iter::repeat_n(ms, s.leased));
                    if s.leased == 0 && s.accepted == 0 {
                        empty += 1;
                        if empty >= 2 {
                            break;
                        }
                    }
                }
                Ok::<_, Error>((lat, accepted, last))
            })
        })
        .collect();
    let mut run = ClosedRun {
        latency_ms: Vec::new(),
        accepted: 0,
        busy: Duration::ZERO,
    };
    for t in tasks {
        let (l, a, last) = t.await??;
        run.latency_ms.extend(l);
        run.accepted += a;
        run.busy = run.busy.max(last - t0);
    }
    Ok(run)
}

/// What an open-loop run saw.
#[derive(Default)]
struct OpenRun {
    /// Per measured request: reply time minus intended send time, ms.
    latency_ms: Vec<f64>,
    /// Per measured request, beside `latency_ms`: its intended send time,
    /// seconds from the start of the schedule.
    at_s: Vec<f64>,
    /// Per measured request: actual minus intended send time, ms (how far
    /// behind its schedule the worker was).
    behind_ms: Vec<f64>,
    /// Units accepted by replies that arrived inside the measured window.
    accepted_in_window: u64,
    /// Units accepted over the whole run, warm-up included.
    accepted_total: u64,
    /// Requests that found no leases to answer (the job ran dry).
    starved: u64,
}

/// Open loop: worker `i` sends its request number `k` at
/// `start + (i / W + k) * period`, with `period = W * slots / rate`, so the coordinator is
/// offered `rate` units per second in total, evenly spread. A worker whose
/// reply comes after its next send time sends at once (it falls behind);
/// latency still counts from the intended time.
async fn open_loop(
    host: String,
    workers: u32,
    slots: u32,
    rate: f64,
    warmup: Duration,
    measured: Duration,
) -> Result<OpenRun, Error> {
    let mut sims = register_all(&host, workers, slots).await?;
    // Each holds its first leases before the schedule starts.
    for w in &mut sims {
        w.step().await?;
    }
    let period = Duration::from_secs_f64(f64::from(workers * slots) / rate);
    let start = tokio::time::Instant::now() + Duration::from_millis(20);
    let window = (start + warmup, start + warmup + measured);
    let tasks: Vec<_> = sims
        .into_iter()
        .enumerate()
        .map(|(i, mut w)| {
            let phase = period.mul_f64(i as f64 / f64::from(workers));
            tokio::spawn(async move {
                let mut run = OpenRun::default();
                for k in 0u32.. {
                    let intended = start + phase + period * k;
                    if intended >= window.1 {
                        break;
                    }
                    tokio::time::sleep_until(intended).await;
                    let sent = tokio::time::Instant::now();
                    if w.held.is_empty() {
                        run.starved += 1;
                    }
                    let s = w.step().await?;
                    let done = tokio::time::Instant::now();
                    if intended >= window.0 {
                        run.latency_ms.push((done - intended).as_secs_f64() * 1e3);
                        run.at_s.push((intended - start).as_secs_f64());
                        run.behind_ms.push((sent - intended).as_secs_f64() * 1e3);
                    }
                    run.accepted_total += s.accepted;
                    if done >= window.0 && done < window.1 {
                        run.accepted_in_window += s.accepted;
                    }
                }
                Ok::<_, Error>(run)
            })
        })
        .collect();
    let mut all = OpenRun::default();
    for t in tasks {
        let r = t.await??;
        all.latency_ms.extend(r.latency_ms);
        all.at_s.extend(r.at_s);
        all.behind_ms.extend(r.behind_ms);
        all.accepted_in_window += r.accepted_in_window;
        all.accepted_total += r.accepted_total;
        all.starved += r.starved;
    }
    Ok(all)
}

async fn throughput(scene_text: &str) -> Result<(), Error> {
    let workers = env_u32("FARM_BENCH_WORKERS", 64).max(1);
    let slots = env_u32("FARM_BENCH_SLOTS", 8).max(1);
    let units = env_u32("FARM_BENCH_UNITS", 16384);
    let render = Duration::from_micros(env_u32("FARM_BENCH_RENDER_US", 0).into());

    // Closed loop: saturation throughput.
    {
        let dir = tempfile::tempdir()?;
        let (url, stop) = start(dir.path(), Duration::from_millis(200)).await?;
        let (client, job) = submit_units(&url, scene_text, units, 1).await?;
        let host = url.trim_start_matches("http://").to_string();
        let t0 = Instant::now();
        let (mut run, cpu) = on_client_thread(closed_loop(host, workers, slots, render))?;
        let wall = t0.elapsed().as_secs_f64();
        let (n, secs) = (run.accepted, run.busy.as_secs_f64());
        let state = client.job(&job).await?.state;
        let rate = n as f64 / secs;
        println!(
            "throughput, closed loop: {workers} simulated workers x {slots} slots, simulated render {} us per batch: \
             {n} units completed in {secs:.2} s = {rate:.0} units/s; job {state:?}\n  \
             lease round trip (queueing by construction: {} units in flight / {rate:.0} units/s = {:.1} ms) {}\n  {}",
            render.as_micros(),
            workers * slots,
            f64::from(workers * slots) / rate * 1e3,
            describe_latency(&mut run.latency_ms),
            cpu.describe(n, wall),
        );
        let _ = stop.send(());
    }

    // Open loop: latency at fixed offered rates.
    let rates = std::env::var("FARM_BENCH_RATE").unwrap_or_else(|_| "20000".into());
    let seconds = env_u32("FARM_BENCH_SECONDS", 5).max(1);
    let warmup = env_u32("FARM_BENCH_WARMUP", 1);
    for rate in rates
        .split(',')
        .filter_map(|r| r.trim().parse::<f64>().ok())
    {
        if rate <= 0.0 {
            continue;
        }
        let dir = tempfile::tempdir()?;
        let (url, stop) = start(dir.path(), Duration::from_millis(200)).await?;
        // Enough units for the whole run and then some: 4096 tiles times as
        // many one-sample passes as it takes.
        let need = rate * f64::from(seconds + warmup) * 1.5 + f64::from(2 * workers * slots);
        let passes = (need / 4096.0).ceil() as u32;
        let (_client, _job) = submit_units(&url, scene_text, 4096, passes).await?;
        let host = url.trim_start_matches("http://").to_string();
        let t0 = Instant::now();
        let (mut run, cpu) = on_client_thread(open_loop(
            host,
            workers,
            slots,
            rate,
            Duration::from_secs(warmup.into()),
            Duration::from_secs(seconds.into()),
        ))?;
        if let Ok(path) = std::env::var("FARM_BENCH_TRACE") {
            let mut csv = String::from("intended_s,latency_ms\n");
            for (t, l) in run.at_s.iter().zip(&run.latency_ms) {
                csv.push_str(&format!("{t:.6},{l:.3}\n"));
            }
            std::fs::write(format!("{path}-{rate:.0}.csv"), csv)?;
        }
        let achieved = run.accepted_in_window as f64 / f64::from(seconds);
        let mut behind = run.behind_ms.clone();
        behind.sort_by(f64::total_cmp);
        let behind_p99 = percentile(&behind, 0.99);
        // Kept up: the completed rate is within 2 % of the offered one and
        // the workers stayed on their schedule (at most one period behind
        // at p99); anything else is said in so many words.
        let period_ms = f64::from(workers * slots) / rate * 1e3;
        let kept_up = achieved >= 0.98 * rate && behind_p99 <= period_ms && run.starved == 0;
        println!(
            "throughput, open loop: offered {rate:.0} units/s ({workers} workers x {slots} units, one batch each every {period_ms:.1} ms), \
             {seconds} s measured after {warmup} s warm-up: completed {achieved:.0} units/s ({:.3} of offered); {}\n  \
             lease latency from intended send time {}\n  \
             behind schedule at send p99 {behind_p99:.2} ms; requests with nothing to answer {}\n  {}",
            achieved / rate,
            if kept_up {
                "kept up"
            } else {
                "DID NOT KEEP UP (latencies below include the backlog)"
            },
            describe_latency(&mut run.latency_ms),
            run.starved,
            cpu.describe(run.accepted_total, t0.elapsed().as_secs_f64()),
        );
        let _ = stop.send(());
    }
    Ok(())
}

async fn overhead(path: &str, scene_text: &str) -> Result<(), Error> {
    let size = env_u32("FARM_BENCH_SIZE", 512);
    let spp = env_u32("FARM_BENCH_SPP", 64);
    let rounds = env_u32("FARM_BENCH_ROUNDS", 3).max(1);
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let overrides = SettingsOverrides {
        width: Some(size),
        height: Some(size),
        spp: Some(spp),
        ..Default::default()
    };
    let desc = parse::parse_str(scene_text, None)?;
    let scene = Scene::build(&desc)?;
    let settings = overrides.resolve(&desc.defaults, &Limits::default())?;

    // One coordinator and one worker for all rounds, as a farm that stays up:
    // the first round pays the worker's scene fetch, later ones find it cached.
    let dir = tempfile::tempdir()?;
    let (url, stop) = start(dir.path(), Duration::from_secs(2)).await?;
    let (wstop, wrx) = tokio::sync::oneshot::channel::<()>();
    let wurl = url.clone();
    let w = tokio::spawn(async move {
        worker::run(
            WorkerConfig {
                coordinator: wurl,
                token: None,
                threads: cores,
                name: "bench".into(),
                ca_cert: None,
                connect_to: None,
            },
            async move {
                let _ = wrx.await;
            },
        )
        .await
    });
    let client = Client::new(&url, None)?;

    // Rounds alternate local and farm so that load from elsewhere on a shared
    // machine falls on both; the fastest of each is the figure least disturbed.
    let (mut locals, mut farms, mut same) = (Vec::new(), Vec::new(), true);
    for round in 0..rounds {
        let (t, cpu) = (Instant::now(), process_cpu());
        let (film, _) = tokio::task::block_in_place(|| render_frame(&scene, &settings, &|_| {}));
        let local = t.elapsed().as_secs_f64();
        let local_cpu = (process_cpu() - cpu).as_secs_f64();

        let (t, cpu) = (Instant::now(), process_cpu());
        let job = client
            .submit(
                &SubmitJob {
                    scene: scene_text.to_string(),
                    settings: overrides.clone(),
                    name: Some(format!("overhead-{round}")),
                    priority: 0,
                },
                None,
            )
            .await?;
        // As `submit --wait` does: the job's event stream says when it ends.
        client.wait(&job.id, |_| {}).await?;
        let farm = t.elapsed().as_secs_f64();
        let farm_cpu = (process_cpu() - cpu).as_secs_f64();
        let (w, h) = (job.settings.width, job.settings.height);
        let max_len = portalfarm::render::output::max_encoded_len(w, h);
        let bytes = client
            .image(
                &job.id,
                portalfarm::render::output::ImageFormat::Pfm,
                max_len,
            )
            .await?;
        same &= bytes
            == portalfarm::render::output::encode(
                &film,
                portalfarm::render::output::ImageFormat::Pfm,
            )?;
        println!(
            "overhead round {}: render {local:.3} s ({local_cpu:.2} s CPU), serve {farm:.3} s \
             ({farm_cpu:.2} s CPU), ratio {:.3} (CPU {:.3})",
            round + 1,
            farm / local,
            farm_cpu / local_cpu,
        );
        locals.push(local);
        farms.push(farm);
    }
    let fastest = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
    let mut ratios: Vec<f64> = locals.iter().zip(&farms).map(|(l, f)| f / l).collect();
    ratios.sort_by(f64::total_cmp);
    println!(
        "overhead: {path} {size}x{size} {spp} spp, {rounds} alternating rounds: fastest render {:.3} s, \
         fastest serve ({cores} in-process worker threads) {:.3} s, ratio of fastest {:.3}; \
         per-round ratios {:.3}..{:.3}, median {:.3}; images identical: {same}",
        fastest(&locals),
        fastest(&farms),
        fastest(&farms) / fastest(&locals),
        ratios[0],
        ratios[ratios.len() - 1],
        percentile(&ratios, 0.5),
    );
    let _ = wstop.send(());
    let _ = w.await;
    let _ = stop.send(());
    Ok(())
}

fn main() -> Result<(), Error> {
    // `cargo bench` passes `--bench`; nothing else to parse.
    let path = std::env::var("FARM_BENCH_SCENE").unwrap_or_else(|_| "scenes/spheres.obj".into());
    let text = std::fs::read_to_string(&path)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let only = std::env::var("FARM_BENCH_ONLY").unwrap_or_default();
    let runs = |part: &str| only.is_empty() || only == part;
    if runs("listing") {
        listing()?;
    }
    rt.block_on(async {
        if runs("throughput") {
            throughput(&text).await?;
        }
        if runs("overhead") {
            overhead(&path, &text).await?;
        }
        Ok(())
    })
}

/// A scheduler holding `n` jobs of one 4x4 unit, every thousandth still
/// queued and the rest completed, as a coordinator that keeps ended jobs
/// (the default) holds them after a long run.
fn scheduler_with_jobs(n: u64) -> Result<Scheduler, Error> {
    let mut s = Scheduler::new(SchedConfig::default(), [7; 32]);
    let settings = SettingsOverrides {
        width: Some(4),
        height: Some(4),
        tile: Some(4),
        spp: Some(1),
        ..Default::default()
    }
    .resolve(&SceneDefaults::default(), &Limits::default())?;
    let scene = std::sync::Arc::new(Vec::new());
    for i in 0..n {
        let mut j = JobEntry::new(NewJob {
            id: format!("j_{i:09}"),
            seq: i + 1,
            name: String::new(),
            priority: 0,
            scene_hash: "h".into(),
            scene_json: scene.clone(),
            settings: settings.clone(),
            created_ms: i,
            idempotency_key: None,
            request_hash: None,
        });
        if i % 1000 != 0 {
            j.state = JobState::Completed;
            j.run = None;
            j.finished_ms = Some(i);
        }
        s.add_job(j);
    }
    Ok(s)
}

/// Mean seconds of one call of `f`, over enough calls to fill 0.2 s.
fn mean_secs(mut f: impl FnMut() -> usize) -> f64 {
    let mut sink = 0;
    let (mut calls, t0) = (0u64, Instant::now());
    while calls < 10 || t0.elapsed() < Duration::from_millis(200) {
        sink += f();
        calls += 1;
    }
    std::hint::black_box(sink);
    t0.elapsed().as_secs_f64() / calls as f64
}

fn listing() -> Result<(), Error> {
    let kept = u64::from(env_u32("FARM_BENCH_KEPT", 200_000));
    let small = scheduler_with_jobs(1000)?;
    let large = scheduler_with_jobs(kept)?;
    println!("job listing (one thread, the scheduler's calls alone):");
    type Case<'a> = (&'a str, &'a dyn Fn(&Scheduler) -> usize);
    let cases: [Case; 3] = [
        ("page of 100, every state", &|s| {
            s.page(u64::MAX, None, 100).0.len()
        }),
        ("page of 100, state=queued", &|s| {
            s.page(u64::MAX, Some(JobState::Queued), 100).0.len()
        }),
        ("job counts (/metrics)", &|s| s.job_counts().len()),
    ];
    for (what, f) in cases {
        let a = mean_secs(|| f(&small));
        let b = mean_secs(|| f(&large));
        println!(
            "  {what}: {:.2} us with 1000 jobs kept ({} listed), {:.2} us with {kept} ({} listed); ratio {:.2}",
            a * 1e6,
            f(&small),
            b * 1e6,
            f(&large),
            b / a
        );
    }
    Ok(())
}
