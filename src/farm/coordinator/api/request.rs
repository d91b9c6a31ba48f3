//! What every handler reads and answers with: the path's id, bodies
//! under a size limit and a deadline, JSON, query strings, and JSON answers
//! sized ahead.

use std::sync::Arc;
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::extract::{FromRequestParts, Path, Request, State};
use axum::http::{HeaderMap, HeaderValue, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use http_body_util::BodyExt;
use serde::de::DeserializeOwned;
use tokio::sync::{AcquireError, OwnedSemaphorePermit, Semaphore, TryAcquireError};

use super::ApiResult;
use crate::farm::coordinator::AppState;
use crate::farm::coordinator::error::ApiError;
use crate::farm::protocol::time_for_body;

/// The one `{id}` (or `{hash}`) of a path. axum's own `Path` answers a bad
/// one (`%ff`, not UTF-8) in plain text; this answers like every other
/// error.
pub struct PathId(pub String);

impl<S: Send + Sync> FromRequestParts<S> for PathId {
    type Rejection = ApiError;

    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &S,
    ) -> Result<Self, Self::Rejection> {
        match Path::<String>::from_request_parts(parts, state).await {
            Ok(Path(id)) => Ok(PathId(id)),
            Err(e) => Err(ApiError::BadRequest(e.body_text())),
        }
    }
}

// ---------------------------------------------------------------- bodies

/// Reads a whole body of at most `limit` bytes. A declared length over the
/// limit is refused before a byte of it is read, and a chunked body stops
/// being read at the limit: either way hyper then closes the connection
/// rather than drain the rest.
pub(super) async fn read_body(body: Body, limit: usize) -> ApiResult<Bytes> {
    if http_body::Body::size_hint(&body).lower() > limit as u64 {
        return Err(too_large(limit));
    }
    axum::body::to_bytes(body, limit)
        .await
        .map_err(|e| read_error(e, limit))
}

fn too_large(limit: usize) -> ApiError {
    ApiError::TooLarge(format!("body larger than {limit} bytes"))
}

/// What a body that could not be read is answered with: past its limit
/// (413), past its deadline (408), else cut off (400).
fn read_error(e: axum::Error, limit: usize) -> ApiError {
    let e = e.into_inner();
    let mut cause: Option<&(dyn std::error::Error + 'static)> = Some(&*e);
    while let Some(c) = cause {
        if c.is::<http_body_util::LengthLimitError>() {
            return too_large(limit);
        }
        if c.is::<BodyTimeout>() {
            return ApiError::Timeout(c.to_string());
        }
        cause = c.source();
    }
    ApiError::BadRequest(format!("could not read body: {e}"))
}

/// A memory budget for request bodies: `sem`'s permits, each `unit` bytes,
/// at most `cap` of them to one body (a body larger than that holds all of
/// them, so it waits for the others to end).
pub(super) struct Budget<'a> {
    pub sem: &'a Arc<Semaphore>,
    pub unit: u64,
    pub cap: u32,
}

impl Budget<'_> {
    /// Permits for `bytes`, at most `cap`.
    fn permits(&self, bytes: u64) -> u32 {
        u32::try_from(bytes.div_ceil(self.unit.max(1)))
            .unwrap_or(u32::MAX)
            .min(self.cap)
    }
}

/// What a body without a declared length (chunked) is charged before it is
/// read. It takes more only as it grows, and only what the budget has free
/// at that moment (twice what it holds, else what it needs): else it is
/// answered 503 `busy`. Charged its
/// whole limit up front, as before, a chunked submission of a kilobyte
/// waited for every other one and then shut all others out while it
/// arrived (for the body deadline, 60 s, if it trickled); and two half-read
/// bodies each waiting for more would wait for each other for good.
pub(super) const UNSIZED_FIRST_BYTES: u64 = 1 << 20;

/// Reads a whole body of at most `limit` bytes (as [`read_body`]) holding
/// its share of `budget`, which it returns with the bytes to hold while
/// they are used. A declared length is charged whole before a byte is read
/// (waiting for it in turn); a body without one, see
/// [`UNSIZED_FIRST_BYTES`].
pub(super) async fn read_body_in_budget(
    body: Body,
    limit: usize,
    budget: Budget<'_>,
) -> ApiResult<(Bytes, OwnedSemaphorePermit)> {
    let closed = |e: AcquireError| ApiError::Unavailable(e.to_string());
    let declared = http_body::Body::size_hint(&body).upper();
    if let Some(n) = declared {
        if n > limit as u64 {
            // Refused unread, without waiting for the budget.
            return Err(too_large(limit));
        }
        let held = budget
            .sem
            .clone()
            .acquire_many_owned(budget.permits(n))
            .await;
        let held = held.map_err(closed)?;
        return Ok((read_body(body, limit).await?, held));
    }
    let first = budget.permits(UNSIZED_FIRST_BYTES.min(limit as u64));
    let held = budget.sem.clone().acquire_many_owned(first).await;
    let mut held = held.map_err(closed)?;
    let (mut body, mut read) = (body, Vec::new());
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| read_error(e, limit))?;
        let Ok(data) = frame.into_data() else {
            continue; // trailers
        };
        let len = read.len() + data.len();
        if len > limit {
            return Err(too_large(limit));
        }
        let (need, have) = (budget.permits(len as u64), held.num_permits() as u32);
        if need > have {
            held.merge(grow(&budget, have, need)?);
        }
        read.extend_from_slice(&data);
    }
    // Held while the bytes are used: exactly what they take.
    read.shrink_to_fit();
    let need = budget.permits(read.len() as u64) as usize;
    drop(held.split(held.num_permits().saturating_sub(need)));
    Ok((Bytes::from(read), held))
}

/// More of `budget` for a body holding `have` permits that needs `need`:
/// double what it holds if that is free, else what it needs, else it is
/// answered `busy`.
fn grow(budget: &Budget<'_>, have: u32, need: u32) -> ApiResult<OwnedSemaphorePermit> {
    let doubled = need.max(have.saturating_mul(2)).min(budget.cap);
    let sem = || budget.sem.clone();
    match sem()
        .try_acquire_many_owned(doubled - have)
        .or_else(|_| sem().try_acquire_many_owned(need - have))
    {
        Ok(more) => Ok(more),
        Err(TryAcquireError::Closed) => Err(ApiError::Unavailable("body budget closed".into())),
        Err(TryAcquireError::NoPermits) => Err(ApiError::Busy(format!(
            "other request bodies hold the memory this one needs: a body without \
             Content-Length grows past {UNSIZED_FIRST_BYTES} bytes only into memory \
             free at that moment; retry, or send Content-Length to wait for it"
        ))),
    }
}

/// The error a body past its deadline ends with.
#[derive(Debug, thiserror::Error)]
#[error("the request body did not arrive within {0:?}")]
pub(super) struct BodyTimeout(Duration);

/// A request body that fails with [`BodyTimeout`] once `timeout` has
/// passed since it was first read (waited for), however the bytes trickle
/// in. Not since its headers: a handler that waits for memory before it
/// reads (a result upload, [`super::worker`]) would spend the client's
/// time, and a long wait answered 408, which a worker takes for a slow
/// link.
pub(super) struct DeadlineBody {
    inner: Body,
    timeout: Duration,
    // Made on the first read that waits, so a body never read costs no
    // timer.
    sleep: Option<std::pin::Pin<Box<tokio::time::Sleep>>>,
}

impl http_body::Body for DeadlineBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: std::pin::Pin<&mut Self>,
        cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Option<Result<http_body::Frame<Bytes>, axum::Error>>> {
        use std::future::Future;
        let this = &mut *self;
        // Bytes already here win over the deadline.
        if let std::task::Poll::Ready(f) = std::pin::Pin::new(&mut this.inner).poll_frame(cx) {
            return std::task::Poll::Ready(f);
        }
        let timeout = this.timeout;
        let sleep = this
            .sleep
            .get_or_insert_with(|| Box::pin(tokio::time::sleep(timeout)));
        match sleep.as_mut().poll(cx) {
            std::task::Poll::Ready(()) => {
                std::task::Poll::Ready(Some(Err(axum::Error::new(BodyTimeout(this.timeout)))))
            }
            std::task::Poll::Pending => std::task::Poll::Pending,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Gives every request body the server's body deadline, counted from its
/// first read ([`DeadlineBody`]), and a second more per
/// [`MIN_BODY_RATE`](crate::farm::protocol::MIN_BODY_RATE) bytes it
/// declares (a large result on a slow link; a declared length over the
/// route's limit is refused before any of it is read).
pub(super) async fn body_deadline(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if http_body::Body::is_end_stream(req.body()) {
        return next.run(req).await;
    }
    let declared = http_body::Body::size_hint(req.body()).exact().unwrap_or(0);
    let timeout = time_for_body(s.cfg.body_timeout, declared);
    let req = req.map(|inner| {
        Body::new(DeadlineBody {
            inner,
            timeout,
            sleep: None,
        })
    });
    next.run(req).await
}

/// The largest job submission read: a scene of `max_scene_bytes` as a JSON
/// string, where `\uXXXX` escapes (Python's default for non-ASCII text)
/// make up to three bytes of every byte of text, plus the other fields.
pub fn job_body_limit(max_scene_bytes: usize) -> usize {
    max_scene_bytes.saturating_mul(3).saturating_add(64 << 10)
}

/// A body's media type without its parameters, lower-cased (media types
/// are case-insensitive), and the header as sent; `None` when there is none.
/// A body in a content coding (`Content-Encoding: gzip`) is refused: it
/// would be read as if plain.
fn media_type(headers: &HeaderMap) -> ApiResult<Option<(String, &str)>> {
    // Every header and every coding listed in one: `identity, gzip` and a
    // second header are codings too.
    for v in headers.get_all(header::CONTENT_ENCODING) {
        let codings = v.to_str().unwrap_or("?");
        if let Some(coding) = codings
            .split(',')
            .map(str::trim)
            .find(|c| !c.is_empty() && !c.eq_ignore_ascii_case("identity"))
        {
            return Err(ApiError::UnsupportedMedia(format!(
                "content coding {:?} is not accepted; send the body as it is",
                shown(coding)
            )));
        }
    }
    let Some(v) = headers.get(header::CONTENT_TYPE) else {
        return Ok(None);
    };
    let text = v.to_str().unwrap_or("");
    let essence = text
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    Ok(Some((essence, text)))
}

fn wrong_media(expected: &str, got: Option<&str>) -> ApiError {
    ApiError::UnsupportedMedia(format!(
        "expected {expected}, got {}",
        got.map_or("nothing".to_string(), |t| shown(t)
            .escape_debug()
            .to_string())
    ))
}

/// A body said to be JSON: `application/json` or a `+json` type, any
/// parameters; none said is taken as JSON.
pub(super) fn require_json(headers: &HeaderMap) -> ApiResult<()> {
    let Some((essence, text)) = media_type(headers)? else {
        return Ok(());
    };
    let json = essence == "application/json"
        || essence
            .strip_prefix("application/")
            .is_some_and(|sub| sub.ends_with("+json") && sub.len() > "+json".len());
    if json {
        Ok(())
    } else {
        Err(wrong_media("application/json", Some(text)))
    }
}

/// A body said to be `media` (parameters allowed), as a result upload
/// must be.
pub(super) fn require_media(headers: &HeaderMap, media: &str) -> ApiResult<()> {
    match media_type(headers)? {
        Some((essence, _)) if essence == media => Ok(()),
        got => Err(wrong_media(media, got.map(|(_, text)| text))),
    }
}

/// Every body is a JSON object: serde would also take a struct's fields
/// by position from an array (`[8, 8, 2]`), which no client means.
pub(super) fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> ApiResult<T> {
    let first = bytes.iter().find(|b| !b.is_ascii_whitespace());
    if first.is_some_and(|&b| b != b'{') {
        return Err(ApiError::BadRequest("body must be a JSON object".into()));
    }
    serde_json::from_slice(bytes).map_err(|e| {
        ApiError::BadRequest(match e.classify() {
            // Well-formed JSON that is not what the route takes.
            serde_json::error::Category::Data => format!("invalid body: {e}"),
            _ => format!("invalid JSON: {e}"),
        })
    })
}

pub(super) async fn json_body<T: DeserializeOwned>(
    headers: &HeaderMap,
    body: Body,
) -> ApiResult<T> {
    require_json(headers)?;
    let bytes = read_body(body, 1 << 20).await?;
    parse_json(&bytes)
}

/// `key=value&...` into pairs, keys and values percent-decoded as HTML
/// forms encode them (`%35` is `5`, `+` a space). A key given twice is a
/// 400: which of the two was meant is the client's to say (the last one
/// silently won).
pub(super) fn query_pairs(q: &Option<String>) -> ApiResult<Vec<(String, String)>> {
    let Some(q) = q else { return Ok(Vec::new()) };
    let pairs: Vec<(String, String)> = form_urlencoded::parse(q.as_bytes())
        .map(|(k, v)| (k.into_owned(), v.into_owned()))
        .collect();
    let mut seen = std::collections::HashSet::with_capacity(pairs.len());
    if let Some((k, _)) = pairs.iter().find(|(k, _)| !seen.insert(k.as_str())) {
        return Err(ApiError::BadRequest(format!(
            "query parameter {:?} is given more than once",
            shown(k)
        )));
    }
    Ok(pairs)
}

/// The answer to a query parameter a route does not read: the same 400 on
/// every route, quoting at most 64 characters of the name.
pub(super) fn unknown_query(name: &str) -> ApiError {
    let shown = shown(name);
    ApiError::BadRequest(format!("unknown query parameter {shown:?}"))
}

/// At most 64 characters of what a client sent, for an error's detail: a
/// 5000-character id is not echoed back whole, and characters that do not
/// show as written (controls, line separators, bidirectional controls,
/// which reorder the text around them) are escaped (`\u{202e}`).
pub(super) fn shown(text: &str) -> String {
    let mut shown = String::new();
    for c in text.chars().take(64) {
        if crate::farm::protocol::unshown(c).is_some() {
            shown.extend(c.escape_default());
        } else {
            shown.push(c);
        }
    }
    if text.chars().nth(64).is_some() {
        shown.push('…');
    }
    shown
}

/// The 400 of a route that reads no query string (OpenAPI only).
#[derive(utoipa::ToResponse)]
#[response(description = "A query parameter the route does not read")]
#[allow(dead_code)]
pub struct BadQuery(#[to_schema] crate::farm::protocol::ErrorBody);

/// The 400 of a route with a path id that reads no query string (OpenAPI
/// only).
#[derive(utoipa::ToResponse)]
#[response(description = "A query parameter the route does not read, or a malformed id")]
#[allow(dead_code)]
pub struct BadQueryOrId(#[to_schema] crate::farm::protocol::ErrorBody);

/// The 401 of every route behind a token (OpenAPI only).
#[derive(utoipa::ToResponse)]
#[response(
    description = "No token, or not this route's (`WWW-Authenticate: Bearer`; the same body whatever was wrong)"
)]
#[allow(dead_code)]
pub struct Unauthorized(#[to_schema] crate::farm::protocol::ErrorBody);

/// The 403 of every route behind a token, while tokens are off (OpenAPI
/// only).
#[derive(utoipa::ToResponse)]
#[response(
    description = "Only while the coordinator runs without tokens (on loopback): a browser request from another site (`Sec-Fetch-Site` other than `same-origin` or `none`), or a `Host` that is neither an IP address nor `localhost` (DNS rebinding; a proxy)"
)]
#[allow(dead_code)]
pub struct Foreign(#[to_schema] crate::farm::protocol::ErrorBody);

/// The 408 of every route that reads a body (OpenAPI only).
#[derive(utoipa::ToResponse)]
#[response(description = "The body did not arrive within the body deadline (`--body-timeout-ms`)")]
#[allow(dead_code)]
pub struct SlowBody(#[to_schema] crate::farm::protocol::ErrorBody);

/// The 413 of every route that reads a body (OpenAPI only).
#[derive(utoipa::ToResponse)]
#[response(description = "The body is longer than this route takes")]
#[allow(dead_code)]
pub struct TooLarge(#[to_schema] crate::farm::protocol::ErrorBody);

/// The 415 of every route that reads a body (OpenAPI only).
#[derive(utoipa::ToResponse)]
#[response(
    description = "The body is not of the media type this route reads, or comes in a content coding"
)]
#[allow(dead_code)]
pub struct UnsupportedMedia(#[to_schema] crate::farm::protocol::ErrorBody);

/// Middleware of the routes that read no query string: a parameter there
/// is a mistake (misspelt, or meant for another route) and is refused like
/// the unknown ones of the routes that read a query. An empty `?` has no
/// parameters and passes.
pub(super) async fn no_query(req: Request, next: Next) -> Response {
    let first = req
        .uri()
        .query()
        .and_then(|q| form_urlencoded::parse(q.as_bytes()).next());
    match first {
        Some((name, _)) => unknown_query(&name).into_response(),
        None => next.run(req).await,
    }
}

/// A JSON answer serialised into a `Vec` of about the right size. axum's
/// `Json` writes through a `BytesMut` writer that starts at 128 bytes and
/// checks its capacity on every piece; the lease and result replies of the
/// worker's hot path carry kilobytes of JSON per request.
pub(super) fn json_sized<T: serde::Serialize>(v: &T, size_hint: usize) -> Response {
    let mut buf = Vec::with_capacity(size_hint);
    match serde_json::to_writer(&mut buf, v) {
        Ok(()) => (
            [(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/json"),
            )],
            buf,
        )
            .into_response(),
        Err(e) => {
            ApiError::Unavailable(format!("could not encode the answer: {e}")).into_response()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::shown;

    /// An echoed id shows as what was sent: no bidirectional control
    /// reorders the detail around it, no newline breaks it, and a long one
    /// is cut at 64 characters.
    #[test]
    fn echoed_text_is_escaped_and_cut() {
        assert_eq!(shown("j_12ab"), "j_12ab");
        assert_eq!(shown("\u{202e}gnp.exe"), "\\u{202e}gnp.exe");
        assert_eq!(shown("a\nb\u{2028}"), "a\\nb\\u{2028}");
        assert_eq!(shown("é✓"), "é✓");
        let long = "x".repeat(65);
        assert_eq!(shown(&long), format!("{}…", "x".repeat(64)));
        assert_eq!(shown(&long[..64]), "x".repeat(64));
        // Cut by characters, not bytes: 64 two-byte characters are whole.
        assert_eq!(shown(&"é".repeat(64)), "é".repeat(64));
    }
}
