//! Farm overhead benchmarks (issue 5). Run with `cargo bench --bench farm`.
//!
//! 1. Scheduling throughput: a coordinator on loopback and many simulated
//!    workers (real HTTP clients) that return precomputed, correctly sized
//!    results without tracing. Reports units leased and completed per second
//!    and lease latency percentiles.
//! 2. Farm overhead: the same job rendered by `render_frame` (local) and by
//!    a coordinator with in-process workers (one per core), wall time of each
//!    and their ratio, in one run.
//!
//! Environment: `FARM_BENCH_WORKERS` (simulated workers, default 64),
//! `FARM_BENCH_SLOTS` (units each leases and answers per request, as a real
//! worker with that many slots does; default 8),
//! `FARM_BENCH_UNITS` (tiles of the throughput job, default 16384),
//! `FARM_BENCH_SIZE`/`FARM_BENCH_SPP` (overhead job, default 512 / 64),
//! `FARM_BENCH_SCENE` (default scenes/spheres.obj),
//! `FARM_BENCH_ONLY` (`throughput` or `overhead`: run one of the two).

use std::sync::Arc;
use std::time::{Duration, Instant};

use portalfarm::farm::client::Client;
use portalfarm::farm::coordinator::{self, CoordinatorConfig};
use portalfarm::farm::protocol::{
    BatchItemStatus, JobState, Lease, LeaseBatch, LeaseBatchRequest, RESULT_BATCH_MEDIA_TYPE,
    RegisterWorker, Registered, ResultBatchReply, SubmitJob, encode_result_batch,
};
use portalfarm::farm::worker::{self, WorkerConfig};
use portalfarm::render::{Limits, SettingsOverrides, TileBuffer, render_frame};
use portalfarm::scene::{Scene, parse};
use tokio::sync::Mutex;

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

/// One simulated worker with `slots` slots, speaking the real worker's
/// protocol: when idle, lease up to `slots` units in one long poll; answer
/// every unit at once with a correctly sized zero result, in one batch
/// whose reply carries the next leases; repeat until the queue stays empty.
/// A lease's latency is the round trip of the request that brought it.
async fn fake_worker(
    url: String,
    slots: u32,
    latencies: Arc<Mutex<Vec<f64>>>,
    done: Arc<std::sync::atomic::AtomicU64>,
) -> Result<(), Error> {
    let http = reqwest::Client::new();
    let reg: Registered = http
        .post(format!("{url}/v1/worker/register"))
        .json(&RegisterWorker {
            name: "bench".into(),
            slots,
        })
        .send()
        .await?
        .json()
        .await?;
    let results_url = format!(
        "{url}/v1/worker/results?worker_id={}&lease={slots}",
        reg.worker_id
    );
    let mut local = Vec::new();
    let mut empty = 0;
    let mut leases: Vec<Lease> = Vec::new();
    loop {
        let t = Instant::now();
        if leases.is_empty() {
            let r = http
                .post(format!("{url}/v1/worker/leases"))
                .json(&LeaseBatchRequest {
                    worker_id: reg.worker_id.clone(),
                    max: slots,
                })
                .send()
                .await?;
            if r.status() == reqwest::StatusCode::NO_CONTENT {
                empty += 1;
                if empty >= 2 {
                    break;
                }
                continue;
            }
            leases = r.json::<LeaseBatch>().await?.leases;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            local.extend(std::iter::repeat_n(ms, leases.len()));
            continue;
        }
        let bodies: Vec<Vec<u8>> = leases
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
            leases
                .iter()
                .zip(&bodies)
                .map(|(l, b)| (l.lease_id.as_str(), b.as_slice())),
        );
        let t = Instant::now();
        let reply: ResultBatchReply = http
            .post(&results_url)
            .header("content-type", RESULT_BATCH_MEDIA_TYPE)
            .body(body)
            .send()
            .await?
            .error_for_status()?
            .json()
            .await?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let accepted = reply
            .results
            .iter()
            .filter(|r| r.status == BatchItemStatus::Accepted)
            .count();
        done.fetch_add(accepted as u64, std::sync::atomic::Ordering::Relaxed);
        local.extend(std::iter::repeat_n(ms, reply.leases.len()));
        leases = reply.leases;
    }
    latencies.lock().await.extend(local);
    Ok(())
}

async fn throughput(scene_text: &str) -> Result<(), Error> {
    let workers = env_u32("FARM_BENCH_WORKERS", 64);
    let slots = env_u32("FARM_BENCH_SLOTS", 8);
    let units = env_u32("FARM_BENCH_UNITS", 16384);
    let dir = tempfile::tempdir()?;
    let (url, stop) = start(dir.path(), Duration::from_millis(200)).await?;
    let side = (f64::from(units).sqrt().ceil() as u32).max(1);
    let client = Client::new(&url, None)?;
    let job = client
        .submit(
            &SubmitJob {
                scene: scene_text.to_string(),
                settings: SettingsOverrides {
                    width: Some(side * 4),
                    height: Some(side * 4),
                    tile: Some(4),
                    spp: Some(1),
                    samples_per_pass: Some(1),
                    ..Default::default()
                },
                name: Some("throughput".into()),
                priority: 0,
            },
            None,
        )
        .await?;
    let latencies = Arc::new(Mutex::new(Vec::new()));
    let done = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let t0 = Instant::now();
    let tasks: Vec<_> = (0..workers)
        .map(|_| {
            tokio::spawn(fake_worker(
                url.clone(),
                slots,
                latencies.clone(),
                done.clone(),
            ))
        })
        .collect();
    for t in tasks {
        t.await??;
    }
    let secs = t0.elapsed().as_secs_f64();
    let state = client.job(&job.id).await?.state;
    let mut lat = latencies.lock().await.clone();
    lat.sort_by(f64::total_cmp);
    let n = done.load(std::sync::atomic::Ordering::Relaxed);
    println!(
        "throughput: {workers} simulated workers x {slots} slots, {n} units completed in {secs:.2} s = {:.0} units/s; \
         lease latency p50 {:.2} ms, p90 {:.2} ms, p99 {:.2} ms; job {state:?}",
        n as f64 / secs,
        percentile(&lat, 0.5),
        percentile(&lat, 0.9),
        percentile(&lat, 0.99),
    );
    let _ = stop.send(());
    Ok(())
}

async fn overhead(path: &str, scene_text: &str) -> Result<(), Error> {
    let size = env_u32("FARM_BENCH_SIZE", 512);
    let spp = env_u32("FARM_BENCH_SPP", 64);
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

    let t = Instant::now();
    let (film, _) = tokio::task::block_in_place(|| render_frame(&scene, &settings, &|_| {}));
    let local = t.elapsed().as_secs_f64();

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
            },
            async move {
                let _ = wrx.await;
            },
        )
        .await
    });
    let client = Client::new(&url, None)?;
    let t = Instant::now();
    let job = client
        .submit(
            &SubmitJob {
                scene: scene_text.to_string(),
                settings: overrides,
                name: Some("overhead".into()),
                priority: 0,
            },
            None,
        )
        .await?;
    loop {
        let j = client.job(&job.id).await?;
        if j.state == JobState::Completed {
            break;
        }
        if j.state.is_terminal() {
            return Err(format!("job ended {:?}: {:?}", j.state, j.error).into());
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let farm = t.elapsed().as_secs_f64();
    let bytes = client
        .image(&job.id, portalfarm::render::output::ImageFormat::Pfm)
        .await?;
    let same = bytes
        == portalfarm::render::output::encode(&film, portalfarm::render::output::ImageFormat::Pfm)?;
    println!(
        "overhead: {path} {size}x{size} {spp} spp: render {local:.2} s, serve ({cores} in-process worker threads) {farm:.2} s, \
         ratio {:.3}; images identical: {same}",
        farm / local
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
    rt.block_on(async {
        if only != "overhead" {
            throughput(&text).await?;
        }
        if only != "throughput" {
            overhead(&path, &text).await?;
        }
        Ok(())
    })
}
