//! Asking the coordinator for units: the long poll, kept in a task of its
//! own, and the lease batch request it sends.

use super::http::{answers, authed, jittered, read_json, refusal_detail, retry_after, url};
use super::upload::SendError;
use super::*;

/// Most bytes of a lease request's answer: 256 leases of well under a KiB
/// each, many times over.
pub(super) const MAX_LEASE_REPLY: usize = 16 << 20;

/// What a lease request came back with: units, `None` when none came up
/// within the long poll, or an error.
pub(super) type Polled = Result<Option<Vec<Lease>>, SendError>;

/// Longest pause after an empty answer that came too soon (see
/// [`too_soon`]); the pauses double from 100 ms up to it.
pub(super) const QUICK_POLL_PAUSE: Duration = Duration::from_secs(1);

/// Whether an empty answer to a lease request `took` too little for a long
/// poll of `poll_wait_ms` (the registration's): under half of it, that
/// half kept within 20..=50 ms. Then the next poll waits a little: it
/// came at once, hundreds a second (a proxy's or a buggy server's instant
/// answer, a coordinator stopping, or `--poll-wait-ms 10`). Not half of any wait: a coordinator restarted
/// with a shorter `--poll-wait-ms` than the registration says answers
/// every poll in its own wait, and each was paused up to 1.5 s.
pub(super) fn too_soon(took: Duration, poll_wait_ms: u64) -> bool {
    took < Duration::from_millis((poll_wait_ms / 2).clamp(20, 50))
}

/// The long poll for more units, running while a render thread has nothing
/// to do. A task of its own: a unit that ends while it waits must not
/// cancel it, since a poll dropped mid-answer loses units the coordinator
/// already granted (they wait out a lease before anyone else gets them).
/// Dropped, it is aborted (the worker is stopping, with nothing left to
/// wait for).
pub(super) struct Poll {
    /// Units it asks for; the results' replies ask for the rest.
    pub(super) asked: usize,
    pub(super) task: tokio::task::JoinHandle<Polled>,
}

impl Drop for Poll {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Poll {
    /// Asks for `asked` units after `delay`, retrying (with backoff) while
    /// the coordinator is away; ends with units, with `None` when none came
    /// up within the long poll, or with an error retrying cannot mend.
    pub(super) fn start(w: &Arc<Inner>, asked: usize, delay: Duration) -> Poll {
        let w = w.clone();
        let task = tokio::spawn(async move {
            tokio::time::sleep(delay).await;
            let mut backoff = Duration::from_millis(100);
            let mut quick = Duration::from_millis(100);
            loop {
                super::unit::all_heard(&w).await;
                // A poll sent before the stop is answered; none is sent
                // after it.
                if *w.stop.borrow() {
                    return Ok(None);
                }
                let sent = tokio::time::Instant::now();
                match lease_batch(&w, asked).await {
                    Ok(Some(leases)) if !leases.is_empty() => {
                        return Ok(Some(keep_asked(&w, leases, asked)));
                    }
                    Ok(_) if too_soon(sent.elapsed(), w.reg().poll_wait_ms) => {
                        tokio::time::sleep(jittered(quick)).await;
                        quick = (quick * 2).min(QUICK_POLL_PAUSE);
                    }
                    Ok(_) => return Ok(None),
                    Err(SendError::Retry) => {
                        tokio::time::sleep(jittered(backoff)).await;
                        backoff = (backoff * 2).min(Duration::from_secs(2));
                    }
                    // Refused (a 429 or 5xx): at least as long as it asks.
                    Err(SendError::NotStored { retry_after, .. }) => {
                        let pause = backoff.max(retry_after.unwrap_or_default());
                        tokio::time::sleep(jittered(pause)).await;
                        backoff = (backoff * 2).min(Duration::from_secs(2));
                    }
                    other => return other,
                }
            }
        });
        Poll { asked, task }
    }
}

/// The first `asked` of the `leases` a reply granted; any past them are
/// given back (in a task of its own, a few at a time). A worker started
/// every lease a reply carried: a coordinator's bug or a forged reply
/// granting thousands had it heartbeat them all, keeping their units from
/// every other worker, and queue results without bound.
pub(super) fn keep_asked(w: &Arc<Inner>, mut leases: Vec<Lease>, asked: usize) -> Vec<Lease> {
    if leases.len() <= asked {
        return leases;
    }
    let extra = leases.split_off(asked);
    tracing::warn!(
        asked,
        granted = asked + extra.len(),
        "the coordinator granted more units than asked for; the rest are given back"
    );
    let w = w.clone();
    tokio::spawn(async move {
        use futures::StreamExt;
        futures::stream::iter(&extra)
            .for_each_concurrent(8, |l| async {
                super::unit::release(&w, &l.lease_id).await;
            })
            .await;
    });
    leases
}

/// The running poll's answer, once it has one (never, when none runs);
/// the poll is then gone. Cancel-safe: dropped before the answer, the poll
/// runs on.
pub(super) async fn answer(poll: &mut Option<Poll>) -> Polled {
    let Some(p) = poll.as_mut() else {
        return std::future::pending().await;
    };
    let r = (&mut p.task).await;
    *poll = None;
    // A poll task ends only by its answer: it is aborted only when dropped.
    r.unwrap_or(Err(SendError::Retry))
}

/// `Ok(None)` when no work came up within the long poll.
pub(super) async fn lease_batch(w: &Inner, max: usize) -> Result<Option<Vec<Lease>>, SendError> {
    let reg = w.reg();
    let r = authed(
        w.http.post(url(&w.cfg.coordinator, "/v1/worker/leases")),
        &w.cfg.token,
    )
    .timeout(Duration::from_millis(reg.poll_wait_ms) + Duration::from_secs(15))
    .json(&LeaseBatchRequest {
        worker_id: reg.worker_id.clone(),
        max: max as u32,
        // (The timeout above gives the answer 15 s more.)
        wait_ms: reg.takes_wait_ms.then_some(reg.poll_wait_ms),
    })
    .send()
    .await;
    match r {
        Ok(r) if r.status() == StatusCode::OK => {
            match read_json::<LeaseBatch>(r, MAX_LEASE_REPLY).await {
                Ok(b) => Ok(Some(b.leases)),
                Err(e) => {
                    tracing::warn!(error = %e, "unreadable leases");
                    Err(SendError::Retry)
                }
            }
        }
        Ok(r) if r.status() == StatusCode::NO_CONTENT => Ok(None),
        Ok(r) if r.status() == StatusCode::UNAUTHORIZED => Err(SendError::Unauthorized),
        Ok(r) if r.status() == StatusCode::NOT_FOUND => {
            if answers(r, "unknown_worker").await {
                Err(SendError::UnknownWorker)
            } else {
                tracing::warn!("lease request answered 404; retrying");
                Err(SendError::Retry)
            }
        }
        Ok(r) => {
            let status = r.status();
            let retry_after = retry_after(&r);
            let detail = refusal_detail(r).await;
            if status == StatusCode::BAD_REQUEST && reg.takes_wait_ms && detail.contains("wait_ms")
            {
                // A coordinator rolled back past `wait_ms` on the same data
                // folder knows this worker's id, and refused every poll.
                // (Only its word naming the field: a proxy's 400 is not
                // that, and long polls without it wait out a lease for a
                // unit granted as the worker's side times them out.)
                tracing::warn!(detail, "lease request refused; asking without wait_ms");
                w.downgrade(&reg, |r| r.takes_wait_ms = false);
            } else {
                tracing::warn!(%status, detail, "lease request refused; retrying");
            }
            Err(SendError::NotStored {
                status,
                waits: false,
                retry_after,
            })
        }
        Err(e) => {
            tracing::debug!(error = %e, "coordinator not reachable");
            Err(SendError::Retry)
        }
    }
}

/// Longest lease id taken. The coordinator's are about a hundred bytes
/// (`lease_id::mint`); a result batch frames an id's length in 16 bits, so
/// one past 64 KiB corrupted the whole batch it was sent in.
pub(super) const MAX_LEASE_ID_BYTES: usize = 1024;

/// Why this worker cannot render a lease, if it cannot: its id or scene
/// hash no path segment can carry, its id past [`MAX_LEASE_ID_BYTES`], its
/// settings past the renderer's limits (any frame size and spp: those
/// limits are the coordinator's), its rectangle
/// not within one tile of the frame, or its samples not a range of the
/// pixel's. A coordinator's bug or a forged reply must not have the worker
/// allocate a tile of terabytes (a failed allocation aborts the process),
/// draw samples the sampler does not have, or send a batch that fails
/// every result in it.
pub(super) fn lease_problem(l: &Lease) -> Option<String> {
    // The scene is fetched by its hash as one segment too: `..` asked for
    // `/v1/worker/`, and its 404 read as "no such scene".
    for (what, id) in [("lease id", &l.lease_id), ("scene hash", &l.scene_hash)] {
        if crate::farm::protocol::dot_segment(id) {
            return Some(format!("{what} `{id}` cannot be a path segment"));
        }
    }
    if l.lease_id.len() > MAX_LEASE_ID_BYTES {
        return Some(format!(
            "lease id of {} bytes, above {MAX_LEASE_ID_BYTES}",
            l.lease_id.len()
        ));
    }
    // Frame size and spp are the coordinator's to limit (--max-pixels,
    // --max-spp); the rest is fixed by the renderer.
    let limits = Limits {
        max_pixels: u64::MAX,
        max_image_side: u32::MAX,
        max_spp: u32::MAX,
        ..Limits::default()
    };
    if let Err(e) = l.settings.validate(&limits) {
        return Some(format!("settings: {e}"));
    }
    let (s, r) = (&l.settings, l.rect);
    if !r.in_frame(s.width, s.height) {
        return Some(format!(
            "rectangle {r} not within the {}x{} frame",
            s.width, s.height
        ));
    }
    if r.width() > s.tile || r.height() > s.tile {
        return Some(format!("rectangle {r} larger than a {} tile", s.tile));
    }
    if l.samples.start >= l.samples.end || l.samples.end > s.spp {
        return Some(format!(
            "samples {}..{} not within 0..{}",
            l.samples.start, l.samples.end, s.spp
        ));
    }
    None
}
