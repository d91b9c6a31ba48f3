//! HTTP plumbing shared by the worker's requests: URLs, path segments,
//! tokens, and replies read within a byte limit ([`crate::farm::body`]).

use super::*;

/// Most bytes of a short answer (a registration, a heartbeat, an error):
/// a few hundred each.
pub(super) const MAX_SHORT_REPLY: usize = 64 << 10;

pub(super) fn url(base: &str, path: &str) -> String {
    format!("{}{path}", base.trim_end_matches('/'))
}

/// A path segment from the coordinator (a lease id, a scene hash), escaped.
pub(super) use crate::farm::protocol::path_segment as seg;

pub(super) fn authed(
    rb: reqwest::RequestBuilder,
    token: &Option<String>,
) -> reqwest::RequestBuilder {
    match token {
        Some(t) => rb.bearer_auth(t),
        None => rb,
    }
}

pub(super) use crate::farm::body::{ReadError, read_limited};

/// A JSON reply of at most `limit` bytes.
pub(super) async fn read_json<T: serde::de::DeserializeOwned>(
    r: reqwest::Response,
    limit: usize,
) -> Result<T, String> {
    // (Bounded by the request's own timeout, or the caller's.)
    let body = read_limited(r, limit, Duration::MAX)
        .await
        .map_err(|e| e.to_string())?;
    serde_json::from_slice(&body).map_err(|e| e.to_string())
}

/// The detail of a refusal's error body, for a log line (empty when the
/// answer is not the coordinator's: a proxy's page says nothing useful).
pub(super) async fn refusal_detail(r: reqwest::Response) -> String {
    read_json::<ErrorBody>(r, MAX_SHORT_REPLY)
        .await
        .map(|b| b.detail)
        .unwrap_or_default()
}

/// Whether an error answer is the coordinator's, with this `code` (a
/// proxy's 404 has another body, or none).
pub(super) async fn answers(r: reqwest::Response, code: &str) -> bool {
    matches!(read_json::<ErrorBody>(r, MAX_SHORT_REPLY).await, Ok(b) if b.error == code)
}

/// Longest `Retry-After` followed: a peer must not park a worker for
/// hours. (The nap it sets is jittered like any other, so it may last up
/// to half again: 90 s.)
pub(super) const MAX_RETRY_AFTER: Duration = Duration::from_secs(60);

/// An answer's `Retry-After` in seconds (the coordinator's form; a date
/// is ignored), at most [`MAX_RETRY_AFTER`].
pub(super) fn retry_after(r: &reqwest::Response) -> Option<Duration> {
    let secs: u64 = r
        .headers()
        .get(reqwest::header::RETRY_AFTER)?
        .to_str()
        .ok()?
        .trim()
        .parse()
        .ok()?;
    Some(Duration::from_secs(secs).min(MAX_RETRY_AFTER))
}

/// `d` lengthened by a random part of up to half of it, so that workers
/// that failed together (a coordinator restart, a full disk) do not retry
/// together, in lockstep, for as long as the outage lasts. Not for
/// anything an image depends on: those numbers come from the sampler.
pub(super) fn jittered(d: Duration) -> Duration {
    // (Without the OS's randomness, no jitter: the nap still happens.)
    let r = getrandom::u64().unwrap_or(0);
    let frac = (r >> 11) as f64 / (1u64 << 53) as f64;
    d + d.mul_f64(frac / 2.0)
}
