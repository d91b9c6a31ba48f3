//! One unit's life on a worker: its scene, its render queued on the pool, its
//! heartbeats, and its release or failure report.

use super::http::{MAX_SHORT_REPLY, answers, authed, read_json, refusal_detail, seg, url};
use super::lease::lease_problem;
use super::scenes::scene_for;
use super::upload::{Done, KeepAlive, still_useful};
use super::*;

/// Gives back the leases of results that were not delivered, all at once;
/// how many the coordinator took.
pub(super) async fn release_all(w: &Inner, leases: impl Iterator<Item = &str>) -> usize {
    let taken = futures::future::join_all(leases.map(|id| release(w, id))).await;
    taken.into_iter().filter(|&t| t).count()
}

/// The heartbeats of one lease: every third of the lease, or the
/// registration's interval if shorter. The lease's own duration rules, and
/// each heartbeat's answer says it again: a coordinator restarted with a
/// shorter `--lease-ms` knows this worker's id, so no new registration
/// brings a new interval.
pub(super) struct Pace {
    every: Duration,
    pub(super) tick: tokio::time::Interval,
    /// The lease's duration, as the coordinator last said.
    pub(super) lease_ms: u64,
    hearing: Hearing,
}

/// Whether a held lease's last heartbeat went unheard, counted in
/// [`Inner::unheard`] while it did and the lease is held (until dropped).
/// A lease starts heard: its grant was an answer.
struct Hearing {
    unheard: bool,
    count: watch::Sender<usize>,
}

impl Hearing {
    fn set(&mut self, unheard: bool) {
        if unheard != self.unheard {
            self.unheard = unheard;
            self.count.send_modify(|n| {
                *n = if unheard {
                    n.saturating_add(1)
                } else {
                    n.saturating_sub(1)
                }
            });
        }
    }
}

impl Drop for Hearing {
    fn drop(&mut self) {
        self.set(false);
    }
}

/// Until every lease the worker holds was heard at its last heartbeat
/// ([`Inner::unheard`]): what a request for units waits for. An unheard
/// lease is heard again, or ends (delivered, given up, its render
/// stopped), so the wait ends with the worker's hold on it; and after
/// [`UNHEARD_WAIT`] whatever came of it: heartbeats that fail while the
/// coordinator takes requests for units (a proxy refusing only them, with
/// the uploads) held a result for ever, and the worker asked for nothing.
pub(super) async fn all_heard(w: &Inner) {
    let mut rx = w.unheard.subscribe();
    let most = UNHEARD_WAIT.max(Duration::from_millis(w.reg().lease_ms.saturating_mul(2)));
    let _ = tokio::time::timeout(most, rx.wait_for(|&n| n == 0)).await;
}

/// Longest wait of a request for units for the leases held to be heard
/// (or two leases, if longer): far past any heartbeat round, so that back
/// from an outage of minutes the first heartbeats, not a poll, reach the
/// coordinator first.
const UNHEARD_WAIT: Duration = Duration::from_secs(300);

impl Pace {
    pub(super) fn new(w: &Inner, lease_ms: u64) -> Pace {
        let every = Pace::interval(w, lease_ms);
        Pace {
            every,
            tick: ticker(every),
            lease_ms,
            hearing: Hearing {
                unheard: false,
                count: w.unheard.clone(),
            },
        }
    }

    pub(super) fn interval(w: &Inner, lease_ms: u64) -> Duration {
        Duration::from_millis(w.reg().heartbeat_ms.min(lease_ms / 3).max(10))
    }

    /// Sends one heartbeat and follows the lease time it answers.
    pub(super) async fn beat(&mut self, w: &Inner, lease_id: &str) -> Beat {
        let beat = heartbeat(w, lease_id, beat_timeout(self.lease_ms)).await;
        self.hearing.set(matches!(beat, Beat::Unheard));
        if let Beat::Extended(Some(lease_ms)) = beat {
            let every = Pace::interval(w, lease_ms);
            if every != self.every {
                self.every = every;
                self.tick = ticker(every);
            }
            self.lease_ms = lease_ms;
        }
        beat
    }
}

/// How long one heartbeat may wait for its answer: half the lease, from
/// 100 ms up to 10 s. Beats of a lease go one at a time, and with a fixed
/// 10 s one that hung outlasted any lease under 10 s (`--lease-ms` may be
/// as short as 100 ms), which lapsed however the next beats fared.
pub(super) fn beat_timeout(lease_ms: u64) -> Duration {
    Duration::from_millis(lease_ms / 2).clamp(Duration::from_millis(100), Duration::from_secs(10))
}

/// Ticks every `every`, the first one `every` from now. A tick missed (a
/// heartbeat that hung for a while) is taken once, late, and the next one
/// comes `every` after it: with the default, every tick missed came at once
/// when the coordinator answered again, a burst of (stall / `every`)
/// heartbeats per lease at the very moment it was recovering (it renews
/// every lease after a stall anyway, so one heartbeat is enough).
pub(super) fn ticker(every: Duration) -> tokio::time::Interval {
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick
}

/// Renders one leased unit; `None` if it ended without a result (failed,
/// cancelled, or given back at shutdown).
pub(super) async fn work(w: &Arc<Inner>, lease: Lease) -> Option<Done> {
    if let Some(why) = lease_problem(&lease) {
        tracing::warn!(job = %lease.job_id, %why, "lease not renderable");
        report_failure(w, &lease.lease_id, &format!("lease not renderable: {why}")).await;
        return None;
    }
    let mut stop = w.stop.clone();
    let mut pace = Pace::new(w, lease.lease_ms);
    // Beating while the scene is fetched and built: that may take longer
    // than a lease (a large scene, a slow link), and every unit waiting on
    // it would expire and count a failure against this worker.
    let scene = {
        let fetch = scene_for(w, &lease.scene_hash);
        tokio::pin!(fetch);
        loop {
            // The stop before the tick, and raced against the heartbeat: a
            // coordinator that accepts and never answers held each beat for
            // its whole timeout, and a tick always came due meanwhile, so
            // the stop went unheard for as long as it hung.
            let beat = tokio::select! {
                biased;
                s = &mut fetch => break s,
                _ = stopped(&mut stop) => None,
                _ = pace.tick.tick() => tokio::select! {
                    biased;
                    s = &mut fetch => break s,
                    _ = stopped(&mut stop) => None,
                    b = pace.beat(w, &lease.lease_id) => Some(b),
                },
            };
            match beat {
                None => {
                    release(w, &lease.lease_id).await;
                    return None;
                }
                Some(Beat::Stop(why)) if !still_useful(&why) => {
                    tracing::info!(job = %lease.job_id, unit = lease.unit, %why, "unit dropped");
                    return None;
                }
                Some(Beat::Stop(why)) => rendering_on(&lease, &why),
                Some(Beat::Extended(_) | Beat::Unheard) => {}
            }
        }
    };
    let scene = match scene {
        Ok(s) => s,
        // Every unit waiting on the fetch gets the same error: counted as
        // failures, one network blip would fail all of them at once.
        Err(e) if e.transient => {
            tracing::warn!(job = %lease.job_id, error = %e, "scene not fetched; unit given back");
            release(w, &lease.lease_id).await;
            return None;
        }
        Err(e) => {
            tracing::warn!(job = %lease.job_id, error = %e, "scene unusable");
            report_failure(w, &lease.lease_id, &format!("scene: {e}")).await;
            return None;
        }
    };
    let pixel_samples =
        lease.rect.area() as u64 * u64::from(lease.samples.end - lease.samples.start);
    // Queued on the render threads now; set when this task ends, however it
    // ends (a result, a cancel, shutdown, or the task dropped with the
    // worker), so a unit still queued then is skipped and one rendering
    // stops within 256 samples of a pixel.
    let abandoned = Arc::new(AtomicBool::new(false));
    let _skip_if_queued = SetOnDrop(abandoned.clone());
    let mut done_rx = queue_render(w, scene, &lease, abandoned.clone());
    let outcome = loop {
        // A finished render wins over a stop that came at the same time; the
        // stop over a tick, and over a heartbeat in flight (as above).
        tokio::select! {
            biased;
            r = &mut done_rx => break Ok(r),
            _ = stopped(&mut stop) => break Err(Abandon::Shutdown),
            _ = pace.tick.tick() => {
                let beat = tokio::select! {
                    biased;
                    r = &mut done_rx => break Ok(r),
                    _ = stopped(&mut stop) => break Err(Abandon::Shutdown),
                    b = pace.beat(w, &lease.lease_id) => b,
                };
                match beat {
                    Beat::Stop(why) if !still_useful(&why) => {
                        tracing::info!(job = %lease.job_id, unit = lease.unit, %why, "unit dropped");
                        break Err(Abandon::Cancelled);
                    }
                    Beat::Stop(why) => rendering_on(&lease, &why),
                    Beat::Extended(_) | Beat::Unheard => {}
                }
            }
        }
    };
    let body = match outcome {
        Ok(Ok((Ok((body, rays)), took))) => {
            let secs = took.as_secs_f64();
            tracing::info!(
                ms = (secs * 1000.0).round() as u64,
                samples_per_sec = (pixel_samples as f64 / secs.max(1e-9)).round() as u64,
                rays,
                "unit rendered"
            );
            body
        }
        Ok(Ok((Err(_panic), _))) => {
            report_failure(w, &lease.lease_id, "the renderer panicked").await;
            return None;
        }
        // The render thread dropped the unit without a word: skipped as the
        // worker stops, or the pool going away.
        Ok(Err(_)) => {
            release(w, &lease.lease_id).await;
            return None;
        }
        Err(Abandon::Cancelled) => return None,
        Err(Abandon::Shutdown) => {
            // Stopped before the release's round trip: the render thread
            // takes the next unit (or stops) now, not seconds later.
            abandoned.store(true, Ordering::Relaxed);
            release(w, &lease.lease_id).await;
            return None;
        }
    };
    Some(Done {
        body: body.into(),
        alive: KeepAlive::start(w, &lease, pace),
        lease,
        slow: 0,
        suspect: false,
        unanswered: false,
    })
}

/// Logs that a unit whose lease a heartbeat stopped for `why` goes on:
/// its result is still of use ([`still_useful`]: the coordinator takes a
/// result for a unit that is still open, whoever holds it now). Dropped,
/// a unit nearly rendered when its lease lapsed (a pause of this host, a
/// coordinator restart) was rendered again from the start by the worker
/// it went to, and its job, often waiting on that last unit, waited a
/// whole render longer. The heartbeats go on, and say when another
/// worker's result made it useless.
fn rendering_on(lease: &Lease, why: &str) {
    tracing::debug!(job = %lease.job_id, unit = lease.unit, %why, "unit kept: its result is still of use");
}

/// A render thread's answer: the tile's encoded result and its rays (or the
/// renderer's panic), and how long it took.
pub(super) type Rendered = (std::thread::Result<(Vec<u8>, u64)>, Duration);

/// A finished tile's result bytes, encoded on the render thread that made
/// it: on the async runtime, a large tile's encoding (tens to hundreds of
/// milliseconds) held up heartbeats, the pump and other units.
pub(super) fn encode_tile(tile: &TileBuffer) -> Vec<u8> {
    debug_assert!(
        tokio::runtime::Handle::try_current().is_err(),
        "a tile is encoded on a render thread, not on the async runtime"
    );
    tile.encode()
}

/// Queues `lease`'s unit on the render threads. The answer comes once it is
/// rendered; the sender is dropped unsent when the unit is skipped (it was
/// `abandoned`, or the worker halted, before it started), or given up once
/// `abandoned`, at the next pixel or within 256 samples of one.
pub(super) fn queue_render(
    w: &Inner,
    scene: Arc<Scene>,
    lease: &Lease,
    abandoned: Arc<AtomicBool>,
) -> oneshot::Receiver<Rendered> {
    let (settings, rect) = (lease.settings.clone(), lease.rect);
    let samples = lease.samples.start..lease.samples.end;
    let (done_tx, done_rx) = oneshot::channel();
    let halt = w.halt.clone();
    let span = tracing::Span::current();
    w.render.spawn(move || {
        if abandoned.load(Ordering::Relaxed) || halt.load(Ordering::Relaxed) {
            return;
        }
        let _enter = span.enter();
        tracing::info!(
            rect = %rect,
            samples = %format!("{}..{}", samples.start, samples.end),
            "rendering unit"
        );
        let t0 = std::time::Instant::now();
        // A panic must not take a pool thread (rayon aborts on one).
        let tile = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            render_tile_until(&scene, &settings, rect, samples, &abandoned)
                .map(|tile| (encode_tile(&tile), tile.rays))
        }));
        let tile = match tile {
            Ok(Some(tile)) => Ok(tile),
            // Given up: nobody waits for it any more.
            Ok(None) => return,
            Err(panic) => Err(panic),
        };
        let _ = done_tx.send((tile, t0.elapsed()));
    });
    done_rx
}

/// What a heartbeat came back with.
#[derive(Debug)]
pub(super) enum Beat {
    /// Stop working on the unit, and why.
    Stop(String),
    /// Extended; by this lease duration, when the coordinator says.
    Extended(Option<u64>),
    /// No usable answer (the coordinator away): keep rendering, the result
    /// may still land.
    Unheard,
}

/// The `worker_id=` query naming this worker (its id is the
/// coordinator's to choose, so it is escaped).
pub(super) fn sender(w: &Inner) -> String {
    form_urlencoded::Serializer::new(String::new())
        .append_pair("worker_id", &w.reg().worker_id)
        .finish()
}

pub(super) async fn heartbeat(w: &Inner, lease_id: &str, timeout: Duration) -> Beat {
    // Says who renders a lease from before a coordinator restart.
    let path = format!(
        "/v1/worker/leases/{}/heartbeat?{}",
        seg(lease_id),
        sender(w)
    );
    let send = |timeout| {
        authed(w.http.post(url(&w.cfg.coordinator, &path)), &w.cfg.token)
            .timeout(timeout)
            .send()
    };
    let sent = tokio::time::Instant::now();
    let mut r = send(timeout).await;
    // Once more at once when it failed short of an answer and not for
    // time: a kept-alive connection the coordinator closed as idle (its
    // `--header-timeout-ms`) just as this beat went out on it fails the
    // beat, and the default heartbeat (10 s) is that idle timeout: a
    // one-slot worker's beats raced it on every tick, two lost in a row
    // left the third at the lease's end. Within the beat's own time: the
    // beats of a lease go one at a time.
    let left = timeout.saturating_sub(sent.elapsed());
    if r.as_ref().is_err_and(|e| !e.is_timeout()) && left >= Duration::from_millis(10) {
        r = send(left).await;
    }
    match r {
        Ok(r) if r.status().is_success() => {
            match read_json::<HeartbeatReply>(r, MAX_SHORT_REPLY).await {
                Ok(h) if h.cancel => Beat::Stop(h.reason.unwrap_or_else(|| "canceled".into())),
                Ok(h) => Beat::Extended(h.lease_ms),
                Err(_) => Beat::Unheard,
            }
        }
        // The token is refused: whatever this unit comes to, no upload of
        // it will be taken (a 401 there ends the worker). Stopped now, its
        // render ends and the worker's next request ends it, where it
        // rendered on, unheard, for as long as the unit took.
        Ok(r) if r.status() == StatusCode::UNAUTHORIZED => {
            Beat::Stop("this worker's token is refused (401)".into())
        }
        // The coordinator's own word, not a proxy's 404 (which says
        // nothing about the lease: stopping on it would let the lease lapse).
        Ok(r) if r.status() == StatusCode::NOT_FOUND => {
            if answers(r, "unknown_lease").await {
                Beat::Stop("lease unknown".into())
            } else {
                Beat::Unheard
            }
        }
        _ => Beat::Unheard,
    }
}

/// Gives a lease back; whether the coordinator took it (or had no such
/// lease, so nothing is left to lapse). Not taken, the lease lapses within
/// its lease time and counts as a failure of the unit and of this worker.
/// Once the worker is stopping it says so (where the coordinator takes
/// it), and is granted nothing more: else its own long poll, kept for a
/// grant on its way, took the unit straight back.
pub(super) async fn release(w: &Inner, lease_id: &str) -> bool {
    let reg = w.reg();
    // `halt` comes a moment before `stop`: a queued unit its render
    // thread skipped for it is released in between.
    let stopping = reg.takes_stopping && (w.halt.load(Ordering::Relaxed) || *w.stop.borrow());
    let outcome = match send_release(w, lease_id, stopping).await {
        Ok(r) if stopping && r.status() == StatusCode::BAD_REQUEST => {
            let detail = refusal_detail(r).await;
            // Only the coordinator's word naming the parameter, as for
            // `wait_ms`: a coordinator rolled back past it refuses it.
            if detail.contains("stopping") {
                tracing::warn!(
                    detail,
                    "release refused; giving leases back without stopping=true"
                );
                w.downgrade(&reg, |r| r.takes_stopping = false);
                taken(send_release(w, lease_id, false).await).await
            } else {
                Err(format!("HTTP 400: {detail}"))
            }
        }
        r => taken(r).await,
    };
    match outcome {
        Ok(()) => {
            tracing::info!(lease = %lease_id, "lease released");
            true
        }
        Err(why) => {
            tracing::warn!(
                lease = %lease_id,
                error = %why,
                "lease not given back: requeued if this worker's goodbye gets through, else it \
                 lapses within the lease time and counts as a failure"
            );
            false
        }
    }
}

/// `DELETE`s lease `lease_id`, saying the worker is `stopping`.
async fn send_release(
    w: &Inner,
    lease_id: &str,
    stopping: bool,
) -> Result<reqwest::Response, reqwest::Error> {
    let mut path = format!("/v1/worker/leases/{}", seg(lease_id));
    if stopping {
        path.push_str("?stopping=true");
    }
    authed(w.http.delete(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(w.bounded(Duration::from_secs(5)))
        .send()
        .await
}

/// Tells the coordinator this worker stopped, once its leases are given
/// back; the coordinator requeues any unit still leased to it (a grant
/// to a poll still waiting when the worker ended). Unheard, the worker goes
/// offline after a long poll and a lease anyway, and such a unit waits out
/// its lease.
pub(super) async fn leave(w: &Inner) {
    let path = format!("/v1/worker/workers/{}", seg(&w.reg().worker_id));
    let r = authed(w.http.delete(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(w.bounded_past(Duration::from_secs(5), super::STOP_LEAVE))
        .send()
        .await;
    match r {
        Ok(r) if r.status().is_success() => {
            tracing::debug!("told the coordinator this worker stopped")
        }
        Ok(r) => {
            tracing::debug!(status = %r.status(), "the coordinator did not take this worker's stop")
        }
        Err(e) => tracing::debug!(error = %e, "could not tell the coordinator this worker stopped"),
    }
}

/// Reports a lease's unit failed with `error`; whether the coordinator
/// took the report (as [`release`]).
pub(super) async fn report_failure(w: &Inner, lease_id: &str, error: &str) -> bool {
    let path = format!("/v1/worker/leases/{}/failure", seg(lease_id));
    let r = authed(w.http.post(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(w.bounded(Duration::from_secs(10)))
        .json(&FailureReport {
            error: error.to_string(),
        })
        .send()
        .await;
    match taken(r).await {
        Ok(()) => true,
        Err(why) => {
            tracing::warn!(
                lease = %lease_id,
                error = %why,
                "failure not reported: the lease lapses within the lease time and counts \
                 as a failure without its reason"
            );
            false
        }
    }
}

/// Whether a release or a failure report was taken: a success, or the
/// coordinator's own word that it has no such lease; else why not.
pub(super) async fn taken(r: Result<reqwest::Response, reqwest::Error>) -> Result<(), String> {
    match r {
        Ok(r) if r.status().is_success() => Ok(()),
        Ok(r) if r.status() == StatusCode::NOT_FOUND => {
            if answers(r, "unknown_lease").await {
                Ok(())
            } else {
                Err(format!("HTTP {}", StatusCode::NOT_FOUND))
            }
        }
        Ok(r) => Err(format!("HTTP {}", r.status())),
        Err(e) => Err(crate::farm::client::http_message(&e)),
    }
}
