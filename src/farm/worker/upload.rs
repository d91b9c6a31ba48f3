//! Finished results on their way back: batches sized to the link, heartbeats
//! while they wait, retries while the coordinator is away, and when to give
//! one up.

use std::collections::HashSet;

use super::http::{MAX_SHORT_REPLY, authed, read_json, retry_after, seg, url};
use super::lease::{MAX_LEASE_REPLY, keep_asked};
use super::unit::{Beat, Pace, report_failure, sender};
use super::*;

/// Bytes of results sent in one request at most (well under the
/// coordinator's 64 MiB limit).
pub(super) const BATCH_BYTES: usize = 16 << 20;

/// Result bytes a worker sends in one request: halved when an upload runs
/// out of time or is refused as too large, down to one result.
///
/// A refusal as too large (a proxy's body limit, which stays put) also
/// lowers the ceiling for good: growing back met it again, a refusal a
/// time. A timeout does not: it may be a slow link, or a coordinator whose
/// store stood still, so the size grows back (doubling, up to the ceiling)
/// after each upload whose rate would carry twice the size in half its
/// timeout. On a link that stays slow that never times out again; after a
/// stall it brings batches back, where every worker had been sending one
/// result per request for the rest of its life.
///
/// After an upload answered and not stored, the next one carries a single
/// result (a probe), until one is delivered: each retry sent the whole
/// batch again, up to 16 MiB from every worker every few seconds, into a
/// coordinator that reads each body before it can refuse it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct BatchSize {
    pub(super) bytes: usize,
    pub(super) ceiling: usize,
    /// The next upload carries one result.
    pub(super) probe: bool,
}

impl BatchSize {
    pub(super) const fn new() -> BatchSize {
        BatchSize {
            bytes: BATCH_BYTES,
            ceiling: BATCH_BYTES,
            probe: false,
        }
    }
    /// A batch of `sent` bytes was refused as too large.
    pub(super) fn too_large(&mut self, sent: usize) {
        self.bytes = (sent / 2).max(1);
        self.ceiling = self.bytes;
    }
    /// A batch of `sent` bytes ran out of time.
    pub(super) fn timed_out(&mut self, sent: usize) {
        self.bytes = (sent / 2).max(1);
    }
    /// A batch of `sent` bytes was answered `took` after it was sent.
    pub(super) fn delivered(&mut self, sent: usize, took: Duration) {
        self.probe = false;
        if self.bytes >= self.ceiling || sent == 0 {
            return;
        }
        let twice = self.bytes.saturating_mul(2).min(self.ceiling);
        let projected = took.as_secs_f64() * twice as f64 / sent as f64;
        let limit = time_for_body(BATCH_UPLOAD_BASE, twice as u64).as_secs_f64();
        if projected < limit / 2.0 {
            self.bytes = twice;
        }
    }
}

/// Uploads of one result, alone, that may run out of time before it is
/// given up and reported failed. Each one waited the coordinator's whole
/// body deadline (a minute and more): a link that cannot carry the result
/// in that time will not on the ninth try, while the result's heartbeats,
/// which get through, would keep its lease (and the unit) from everyone
/// else for ever.
pub(super) const MAX_SLOW_SENDS: u32 = 8;

/// A result batch's timeout before the time its bytes take (see
/// [`time_for_body`]): the coordinator's default body deadline.
pub(super) const BATCH_UPLOAD_BASE: Duration = Duration::from_secs(60);

/// A single large result's: more, for a coordinator with a longer
/// `--body-timeout-ms` and for the work after the body (a decoding permit,
/// the durable write, a job's final film).
pub(super) const UPLOAD_BASE: Duration = Duration::from_secs(300);

/// A rendered unit waiting to be delivered.
pub(super) struct Done {
    pub(super) lease: Lease,
    /// Its encoding: shared, not copied, by each upload that sends it
    /// alone (a 4096-pixel tile's is up to about 940 MB).
    pub(super) body: bytes::Bytes,
    pub(super) alive: KeepAlive,
    /// Uploads of this result, sent alone, that ran out of time (see
    /// [`MAX_SLOW_SENDS`]).
    pub(super) slow: u32,
    /// Sent alone, and not stored or out of time: while any result is,
    /// uploads carry one result each (it went back into whole batches
    /// refused with it as soon as another result landed), and the results
    /// given up when refusals last ([`Refusals`]) are these, not those
    /// never tried alone.
    pub(super) suspect: bool,
    /// Sent in a batch whose answer did not name it: sent again once,
    /// then given up with a warning and reported failed.
    pub(super) unanswered: bool,
}

impl Done {
    /// Its upload alone failed with `e`: out of time, counted towards
    /// [`MAX_SLOW_SENDS`]; that or not stored makes it suspect.
    fn failed_alone(&mut self, e: &SendError) {
        match e {
            SendError::Slow => {
                self.slow += 1;
                self.suspect = true;
            }
            SendError::NotStored { .. } => self.suspect = true,
            _ => {}
        }
    }
}

/// Heartbeats a finished unit's lease while its result waits: queued
/// behind other uploads, retried while the coordinator cannot store it, or
/// on a slow link. Left to lapse, the lease would count a failure against
/// the unit and this worker for work that is done, and hand it to someone
/// else to render again. Ends when dropped (the result delivered or given
/// up) or when the coordinator says the result is of no more use.
pub(super) struct KeepAlive {
    task: tokio::task::JoinHandle<()>,
    /// When to give the result up, and why.
    give_up: Arc<Mutex<GiveUp>>,
}

/// When a waiting result is given up: now once the coordinator said it has
/// no use for it, else four leases and 30 s after the last heartbeat,
/// which moves it on whether extended or unheard. A coordinator away
/// (restarting, or cut off) gave the unit to nobody, and takes the result
/// once back (an expired lease whose unit is open is accepted, a unit done
/// meanwhile acknowledged): counting unheard beats, an outage of 2.5
/// minutes dropped every finished result the worker held.
pub(super) struct GiveUp {
    at: tokio::time::Instant,
    /// The coordinator's reason, once it said the result is of no use.
    why: Option<String>,
    /// The last heartbeat was answered by the coordinator (extended, or
    /// stopped with the result still of use): it is up, whatever its
    /// uploads meet ([`Refusals`]).
    heard: bool,
}

impl Drop for KeepAlive {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Whether a result whose lease a heartbeat stopped for `why` (the
/// scheduler's reasons) is still worth delivering: the coordinator takes a
/// result for a unit that is still open, whoever holds it now (DESIGN
/// section 4), and the unit is done sooner than by the other worker's
/// render. A complete unit, a job gone or ended, or a lease the
/// coordinator does not know, make it useless.
pub(super) fn still_useful(why: &str) -> bool {
    why == REASON_RE_LEASED || why == REASON_ENDED_BY_WORKER
}

impl KeepAlive {
    pub(super) fn start(w: &Arc<Inner>, lease: &Lease, mut pace: Pace) -> KeepAlive {
        let grace = |lease_ms: u64| {
            Duration::from_millis(lease_ms.saturating_mul(4)) + Duration::from_secs(30)
        };
        let give_up = Arc::new(Mutex::new(GiveUp {
            at: tokio::time::Instant::now() + grace(lease.lease_ms),
            why: None,
            heard: false,
        }));
        let (w, lease_id, until) = (w.clone(), lease.lease_id.clone(), give_up.clone());
        let set = move |at, why, heard| {
            *until.lock().unwrap_or_else(|p| p.into_inner()) = GiveUp { at, why, heard }
        };
        let task = tokio::spawn(async move {
            loop {
                pace.tick.tick().await;
                let beat = pace.beat(&w, &lease_id).await;
                let next = tokio::time::Instant::now() + grace(pace.lease_ms);
                match beat {
                    // Beating on: a later answer says when it is of no use
                    // (the other worker's result landed), and one resumes
                    // the lease if its unit is let go meanwhile.
                    Beat::Stop(why) if still_useful(&why) => {
                        tracing::debug!(lease = %lease_id, %why, "result kept: still of use");
                        set(next, None, true);
                    }
                    Beat::Stop(why) => return set(tokio::time::Instant::now(), Some(why), true),
                    // (`beat` has followed a new lease time already.)
                    Beat::Extended(_) => set(next, None, true),
                    Beat::Unheard => set(next, None, false),
                }
            }
        });
        KeepAlive { task, give_up }
    }

    /// When to give the result up, and why (`None`: no heartbeat came back
    /// in time).
    pub(super) fn give_up(&self) -> (tokio::time::Instant, Option<String>) {
        let g = self.give_up.lock().unwrap_or_else(|p| p.into_inner());
        (g.at, g.why.clone())
    }

    /// Whether the last heartbeat was answered by the coordinator.
    pub(super) fn heard(&self) -> bool {
        self.give_up.lock().unwrap_or_else(|p| p.into_inner()).heard
    }
}

/// Why a result batch was not delivered.
pub(super) enum SendError {
    Unauthorized,
    /// The coordinator does not know this worker's id: register again.
    UnknownWorker,
    /// The coordinator is away or not durable yet: send again later.
    Retry,
    /// Answered, but not stored: a 5xx, a 429 or a 404 that is not about
    /// the lease (a lease request's refusal too, with `waits` false). Sent
    /// again later; `waits` says the coordinator itself said it cannot
    /// store now (its `unavailable` or `busy`), where waiting loses nothing, else (a
    /// proxy in the way, say) the results are given up after a while
    /// ([`refused_for`]).
    NotStored {
        status: StatusCode,
        waits: bool,
        /// The answer's `Retry-After`, if it had one.
        retry_after: Option<Duration>,
    },
    /// The upload ran out of time (the coordinator's 408, or no answer
    /// within the request's timeout): send again, fewer bytes at once.
    Slow,
    /// The batch was refused as too large: send fewer at once, now.
    Smaller,
}

/// How long uploads may be answered and not stored (see
/// [`SendError::NotStored`]) while the coordinator answers every waiting
/// result's heartbeats, before those results are given up: four leases,
/// the heartbeats keeping the units from every other worker meanwhile. A
/// proxy that refused every upload stalled the job for good, without a
/// word above debug level. While heartbeats go unheard too, the
/// coordinator is away (restarting behind its proxy, say): the results
/// wait for it, as [`GiveUp`] says.
pub(super) fn refused_for(lease_ms: u64) -> Duration {
    Duration::from_millis(lease_ms.saturating_mul(4))
}

/// Uploads answered and not stored, in a row.
#[derive(Debug, Default)]
pub(super) struct Refusals {
    /// Since when, unless the coordinator itself said it cannot store.
    since: Option<tokio::time::Instant>,
    warned: Option<tokio::time::Instant>,
}

impl Refusals {
    /// One more, answered `status`, while the coordinator answered (`heard`)
    /// or not the last heartbeats of every result waiting; whether those
    /// are to be given up now. Warns every 30 s meanwhile.
    pub(super) fn refused(
        &mut self,
        status: StatusCode,
        waits: bool,
        heard: bool,
        lease_ms: u64,
    ) -> bool {
        let now = tokio::time::Instant::now();
        let warn = self
            .warned
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(30));
        if warn {
            self.warned = Some(now);
        }
        if waits || !heard {
            // Nothing is lost by waiting, and the worker leases no more
            // while its results wait (they count as held).
            self.since = None;
            if warn {
                tracing::warn!(%status, "results not stored: the coordinator cannot store them now, or is away; they wait (this repeats every 30 s)");
            }
            return false;
        }
        let since = *self.since.get_or_insert(now);
        let limit = refused_for(lease_ms);
        if warn {
            tracing::warn!(
                %status,
                refused_for_s = now.duration_since(since).as_secs(),
                give_up_after_s = limit.as_secs(),
                "result uploads answered and not stored (a proxy in front of the coordinator?); retrying (this repeats every 30 s)"
            );
        }
        now.duration_since(since) >= limit
    }
}

/// Reports `refused` failed ([`Refusals`]): their units go to other
/// workers, and a job no worker can deliver fails with the reason.
pub(super) async fn give_up_refused(w: &Inner, refused: &[Done], status: StatusCode) {
    let secs = refused_for(w.reg().lease_ms).as_secs();
    let error = format!(
        "result not delivered: its uploads were answered HTTP {status} and not stored for {secs} s \
             (a proxy in front of the coordinator?)"
    );
    tracing::warn!(results = refused.len(), %error, "results given up");
    report_all(w, refused, &error).await;
}

/// Reports the leases of `dropped` results failed with `error`, all at
/// once: a failure counted now, with its reason, where a lease left to
/// lapse counts one later as "worker lost".
pub(super) async fn report_all(w: &Inner, dropped: &[Done], error: &str) {
    let reports = dropped
        .iter()
        .map(|d| report_failure(w, &d.lease.lease_id, error));
    futures::future::join_all(reports).await;
}

/// Drops the results of `pending` whose give-up time has passed (see
/// [`GiveUp`]), each with a warning: a finished render thrown away without
/// a word left the operator nothing to go on. Not reported failed: the
/// coordinator said the result is of no use (its unit complete, its job
/// over). (Every heartbeat, answered or not, moves the give-up time on,
/// so the other way, no heartbeat for four leases and 30 s, needs the
/// heartbeats themselves to have stopped.)
pub(super) fn drop_given_up(pending: &mut Vec<Done>) {
    let now = tokio::time::Instant::now();
    pending.retain(|d| {
        let (at, why) = d.alive.give_up();
        if at > now {
            return true;
        }
        let why = why.unwrap_or_else(|| "no heartbeat was sent for four leases and 30 s".into());
        tracing::warn!(
            lease = %d.lease.lease_id,
            job = %d.lease.job_id,
            unit = d.lease.unit,
            reason = %why,
            "result dropped"
        );
        false
    });
}

/// Drops, and reports failed, the results of `pending` that ran out of
/// time [`MAX_SLOW_SENDS`] times.
pub(super) async fn give_up_slow(w: &Inner, pending: &mut Vec<Done>) {
    let (slow, keep): (Vec<Done>, Vec<Done>) = std::mem::take(pending)
        .into_iter()
        .partition(|d| d.slow >= MAX_SLOW_SENDS);
    *pending = keep;
    let reports = slow.iter().map(|d| {
        let error = format!(
            "result not delivered: its upload of {} bytes ran out of time {} times \
             (a link too slow for the coordinator's --body-timeout-ms?)",
            d.body.len(),
            d.slow
        );
        tracing::warn!(lease = %d.lease.lease_id, %error, "result given up");
        async move { report_failure(w, &d.lease.lease_id, &error).await }
    });
    futures::future::join_all(reports).await;
}

/// Sends the first results of `pending` (up to the batch limits and
/// `batch`'s size) in one request that also leases units, up to `room`
/// less the results that stay waiting (any granted past that are given
/// back); removes what the coordinator answered for, or refused outright.
pub(super) async fn send_results(
    w: &Arc<Inner>,
    pending: &mut Vec<Done>,
    room: usize,
    batch: &mut BatchSize,
) -> Result<Vec<Lease>, SendError> {
    if let Some(first) = pending.first()
        && too_big_for_a_batch(&first.lease.lease_id, first.body.len())
    {
        return send_one_result(w, pending).await.map(|()| Vec::new());
    }
    let mut n = 0;
    let mut bytes = 0;
    let most = if batch.probe { 1 } else { MAX_BATCH as usize };
    while n < pending.len() && n < most {
        let len = framed_item_len(pending[n].lease.lease_id.len(), pending[n].body.len());
        if n > 0 && bytes + len > batch.bytes {
            break;
        }
        bytes += len;
        n += 1;
    }
    let body = encode_result_batch(
        pending[..n]
            .iter()
            .map(|d| (d.lease.lease_id.as_str(), &d.body[..])),
    );
    // Those not sent now still count as held; none while a held lease
    // went unheard ([`Inner::unheard`]; this batch's own are merged before
    // anything is granted, but which those are is not counted apart).
    let want = if *w.unheard.borrow() > 0 {
        0
    } else {
        room.saturating_sub(pending.len() - n)
    };
    let path = format!("/v1/worker/results?{}&lease={want}", sender(w));
    let sent_at = tokio::time::Instant::now();
    let r = authed(w.http.post(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(time_for_body(BATCH_UPLOAD_BASE, body.len() as u64))
        .header(reqwest::header::CONTENT_TYPE, RESULT_BATCH_MEDIA_TYPE)
        .body(body)
        .send()
        .await;
    let r = match r {
        Ok(r) if r.status().is_success() => r,
        other => {
            let refusal = match refused(other).await {
                // Too large together (a proxy's body limit, say) says
                // nothing of each: fewer at once, down to one, which is
                // judged alone.
                Ok(r) if r.status == StatusCode::PAYLOAD_TOO_LARGE && n > 1 => {
                    tracing::debug!(results = n, "result batch too large; sending fewer");
                    batch.too_large(bytes);
                    return Err(SendError::Smaller);
                }
                Ok(refusal) => refusal,
                Err(e) => {
                    // Fewer bytes next time, down to one result, which
                    // counts its own timeouts.
                    if matches!(e, SendError::Slow) {
                        batch.timed_out(bytes);
                    }
                    if n == 1 {
                        pending[0].failed_alone(&e);
                    }
                    return Err(e);
                }
            };
            tracing::warn!(%refusal, results = n, "result batch refused");
            let dropped: Vec<Done> = pending.drain(..n).collect();
            report_all(w, &dropped, &format!("result refused: {refusal}")).await;
            return Ok(Vec::new());
        }
    };
    let reply = read_json::<BatchAnswer>(r, MAX_LEASE_REPLY)
        .await
        .map_err(|e| {
            // Cut on the way back: the results are durable or not; a
            // resend is judged afresh (a duplicate at worst).
            tracing::debug!(error = %e, "result answer lost; resending");
            SendError::Retry
        })?;
    for item in &reply.results {
        match &item.status {
            Lenient::Known(st @ (BatchItemStatus::Rejected | BatchItemStatus::UnknownLease)) => {
                tracing::warn!(
                    lease = %item.lease_id,
                    status = ?st,
                    error = item.error.as_deref().unwrap_or(""),
                    "result refused"
                )
            }
            Lenient::Known(st) => {
                tracing::debug!(lease = %item.lease_id, status = ?st, "result delivered")
            }
            // Judged, by a newer coordinator: sent again, it would be
            // judged the same.
            Lenient::Unknown(st) => tracing::warn!(
                lease = %item.lease_id,
                status = %st,
                error = item.error.as_deref().unwrap_or(""),
                "result answered with a status this worker does not know; taken as delivered"
            ),
        }
    }
    let answered: HashSet<&str> = reply.results.iter().map(|i| i.lease_id.as_str()).collect();
    let sent: Vec<Done> = pending.drain(..n).collect();
    let (mut again, mut given_up) = (Vec::new(), Vec::new());
    let mut any_answered = false;
    for mut d in sent {
        if answered.contains(d.lease.lease_id.as_str()) {
            any_answered = true;
            continue;
        }
        if d.unanswered {
            tracing::warn!(
                lease = %d.lease.lease_id,
                "result left unanswered twice by the coordinator; given up"
            );
            given_up.push(d);
        } else {
            d.unanswered = true;
            again.push(d);
        }
    }
    if !again.is_empty() {
        tracing::warn!(
            results = again.len(),
            "the coordinator's answer left results unanswered; sending them again"
        );
    }
    pending.splice(0..0, again);
    // Reported, as other results given up are: a failure counted now, not
    // a lease lapsing a lease later with the unit idle meanwhile.
    report_all(
        w,
        &given_up,
        "result not delivered: the coordinator's answer did not name it, twice",
    )
    .await;
    // An answer that named none of them says nothing of the link.
    if any_answered {
        batch.delivered(bytes, sent_at.elapsed());
    }
    Ok(keep_asked(w, reply.leases, want))
}

/// A result batch's answer ([`ResultBatchReply`](crate::farm::protocol::ResultBatchReply)) as this worker reads it:
/// an item's status this build does not know does not make the whole
/// answer unreadable. Read strictly, every resend of the batch met the
/// same status, the results counted as held so little else was leased,
/// and the leases the answer granted were never seen.
#[derive(Debug, serde::Deserialize)]
struct BatchAnswer {
    results: Vec<ItemAnswer>,
    #[serde(default)]
    leases: Vec<Lease>,
}

#[derive(Debug, serde::Deserialize)]
struct ItemAnswer {
    lease_id: String,
    status: Lenient<BatchItemStatus>,
    #[serde(default)]
    error: Option<String>,
}

/// Results refused for good: the answer's status and what its body said.
pub(super) struct Refusal {
    status: StatusCode,
    detail: Option<String>,
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "HTTP {}", self.status)?;
        match &self.detail {
            Some(d) => write!(f, ": {d}"),
            None => Ok(()),
        }
    }
}

/// A result upload's answer that is not a success: the refusal when the
/// results were refused for good (the caller drops them and reports their
/// leases failed), else the error that has the caller try again (or stop:
/// unauthorized).
///
/// For good means the results themselves were judged: malformed, too
/// large (by the coordinator, or by a proxy's body limit, which every
/// retry meets again), not a result, or of a lease it has never heard of.
/// A body that did not arrive in time (408, or no answer within the
/// request's timeout), a proxy's 429 and a 404 that is not about the lease
/// say nothing about the results, so they are sent again: the
/// coordinator's 408 keeps the lease for exactly that.
pub(super) async fn refused(
    r: Result<reqwest::Response, reqwest::Error>,
) -> Result<Refusal, SendError> {
    let r = match r {
        Ok(r) => r,
        // (A connect timeout is a coordinator away, not a slow upload.)
        Err(e) if e.is_timeout() && !e.is_connect() => {
            tracing::debug!(error = %e, "result upload timed out; retrying");
            return Err(SendError::Slow);
        }
        Err(e) => {
            tracing::debug!(error = %e, "coordinator not reachable; retrying");
            return Err(SendError::Retry);
        }
    };
    let status = r.status();
    match status {
        StatusCode::UNAUTHORIZED => return Err(SendError::Unauthorized),
        StatusCode::REQUEST_TIMEOUT => return Err(SendError::Slow),
        _ => {}
    }
    let retry_after = retry_after(&r);
    let body = read_json::<ErrorBody>(r, MAX_SHORT_REPLY).await.ok();
    let not_stored = status == StatusCode::TOO_MANY_REQUESTS
        || !status.is_client_error()
        || status == StatusCode::NOT_FOUND
            && body.as_ref().is_none_or(|b| b.error != "unknown_lease");
    if not_stored {
        tracing::debug!(%status, "results not stored yet; retrying");
        // The coordinator's own word that it will take them: its store
        // cannot write now, or other uploads hold the memory a body needs.
        let waits = body.is_some_and(|b| b.error == "unavailable" || b.error == "busy");
        return Err(SendError::NotStored {
            status,
            waits,
            retry_after,
        });
    }
    Ok(Refusal {
        status,
        detail: body.map(|b| b.detail),
    })
}

/// Whether a result with this lease id and body length would not fit a
/// batch body alone (the coordinator refuses batches over
/// [`MAX_BATCH_BYTES`]; a unit's result can be bigger).
pub(super) fn too_big_for_a_batch(lease_id: &str, body_len: usize) -> bool {
    encode_result_batch_len(lease_id.len(), body_len) > MAX_BATCH_BYTES
}

/// Sends the first result of `pending` alone, by `PUT
/// /v1/worker/leases/{id}/result`, whose limit is the unit's own largest
/// encoding: for a result bigger than a batch may be (a 4096-pixel tile).
pub(super) async fn send_one_result(w: &Inner, pending: &mut Vec<Done>) -> Result<(), SendError> {
    let Some(first) = pending.first() else {
        return Ok(());
    };
    let path = format!(
        "/v1/worker/leases/{}/result?{}",
        seg(&first.lease.lease_id),
        sender(w)
    );
    let r = authed(w.http.put(url(&w.cfg.coordinator, &path)), &w.cfg.token)
        .timeout(time_for_body(UPLOAD_BASE, first.body.len() as u64))
        .header(reqwest::header::CONTENT_TYPE, "application/octet-stream")
        .body(first.body.clone())
        .send()
        .await;
    match r {
        Ok(r) if r.status().is_success() => {
            tracing::debug!(lease = %first.lease.lease_id, "large result delivered");
        }
        other => match refused(other).await {
            Ok(refusal) => {
                tracing::warn!(lease = %first.lease.lease_id, %refusal, "result refused");
                let error = format!("result refused: {refusal}");
                report_all(w, std::slice::from_ref(first), &error).await;
            }
            Err(e) => {
                if let Some(first) = pending.first_mut() {
                    first.failed_alone(&e);
                }
                return Err(e);
            }
        },
    }
    pending.remove(0);
    Ok(())
}
