//! A client of the REST API: submit a job, follow it, fetch its image.

use std::time::Duration;

use crate::farm::protocol::{
    ErrorBody, IDEMPOTENCY_HEADER, Job, JobEvent, JobState, SubmitJob, path_segment, time_for_body,
    token_problem,
};
use crate::render::output::ImageFormat;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("--server (PORTALFARM_SERVER): {0}")]
    BadUrl(String),
    /// The client token cannot be sent (see [`token_problem`]).
    #[error("--token (PORTALFARM_TOKEN): {0}")]
    BadToken(&'static str),
    #[error("{}: {}", http_failure(.0), http_message(.0))]
    Http(#[from] reqwest::Error),
    #[error("{}", api_message(*status, body))]
    Api { status: u16, body: ErrorBody },
    #[error("event stream: {0}")]
    Stream(String),
    #[error("the server sent nothing for {} s", .0.as_secs())]
    Silent(Duration),
    #[error("{0}")]
    Tls(#[from] crate::farm::tls::TlsError),
    #[error("encoding the request: {0}")]
    Encode(String),
    /// A job id no path can carry: empty, `.` or `..` ([`crate::farm::protocol::dot_segment`]).
    #[error("`{0}` cannot be a job id")]
    BadJobId(String),
    /// An image answer longer than any encoding of its frame can be
    /// ([`crate::render::output::max_encoded_len`]): not the coordinator's.
    #[error(
        "the image is longer than {0} bytes, more than any encoding of its frame: not portalfarm's answer"
    )]
    TooLarge(u64),
    /// A success answer that is not the JSON asked for, or longer than
    /// any such answer can be (16 MiB).
    #[error("the server's answer could not be read (the request may have taken effect): {0}")]
    Unreadable(String),
    #[error("job {id} {state}{}", error.as_ref().map(|e| format!(": {e}")).unwrap_or_default())]
    JobEnded {
        id: String,
        /// The state's name: a known terminal one, or a newer server's.
        state: String,
        error: Option<String>,
    },
}

/// Most bytes of an error answer read: the server's are a few hundred; a
/// proxy's page may be anything, endless included.
const MAX_ERROR_BODY: usize = 64 << 10;

/// Most bytes of a job answer read (`submit`, `job`, `cancel`): a job is a
/// few KB and its list of workers at most about 280 bytes a worker, so the
/// cap is reached past some 60 000 workers on one job; an endless 200
/// from something in between (a proxy, a captive portal, the wrong port)
/// grew memory at link speed for the whole 120 s of the request.
const MAX_JOB_ANSWER: u64 = 16 << 20;

/// The start of an error answer's body (up to [`MAX_ERROR_BODY`]), as text;
/// what could not be read is left out.
async fn error_text(mut r: reqwest::Response) -> String {
    let mut bytes = Vec::new();
    while bytes.len() < MAX_ERROR_BODY {
        match tokio::time::timeout(STREAM_SILENCE, r.chunk()).await {
            Ok(Ok(Some(c))) => bytes.extend_from_slice(&c),
            _ => break,
        }
    }
    bytes.truncate(MAX_ERROR_BODY);
    String::from_utf8_lossy(&bytes).into_owned()
}

/// `s` as a server's base URL (`http://host:port` or `https://...`, no
/// query, no user or password): an error names what is wrong, so a typo is
/// not taken for a server that is down.
///
/// A password in the URL would be logged with it (a worker names its
/// coordinator in every warning), and the farm's tokens go in a header of
/// their own, so a user or password is refused, and not echoed.
pub(crate) fn server_url(s: &str) -> Result<String, String> {
    let bad = |why: &str| {
        format!(
            "{s:?} is not a server URL ({why}): write it as http://HOST:PORT or https://HOST:PORT"
        )
    };
    let url = reqwest::Url::parse(s).map_err(|e| bad(&e.to_string()))?;
    if let Some(shown) = with_credentials(&url) {
        return Err(format!(
            "{shown:?} is not a server URL (no user or password in it): pass a worker's \
             token with --worker-token or PORTALFARM_WORKER_TOKEN, a client's with \
             --token or PORTALFARM_TOKEN"
        ));
    }
    if !matches!(url.scheme(), "http" | "https") {
        return Err(bad("the scheme must be http or https"));
    }
    if url.host_str().is_none_or(str::is_empty) {
        return Err(bad("no host"));
    }
    if url.query().is_some() || url.fragment().is_some() {
        return Err(bad("no query or fragment"));
    }
    Ok(s.trim_end_matches('/').to_string())
}

/// `url` without its user and password, if it has either (else `None`):
/// what to show when refusing it, since the URL as typed would echo the
/// password.
pub(crate) fn with_credentials(url: &reqwest::Url) -> Option<String> {
    if url.username().is_empty() && url.password().is_none() {
        return None;
    }
    let mut shown = url.clone();
    let _ = shown.set_username("");
    let _ = shown.set_password(None);
    Some(shown.as_str().trim_end_matches('/').to_string())
}

/// What failed, in the words a user acts on: only a connection that was
/// never made means the request did not arrive (a submission timed out or
/// answered unreadably may have made its job).
fn http_failure(e: &reqwest::Error) -> &'static str {
    if e.is_connect() {
        "cannot reach the server"
    } else if e.is_timeout() {
        "no answer from the server in time (the request may have taken effect)"
    } else if e.is_decode() {
        "the server's answer could not be read (the request may have taken effect)"
    } else {
        "the request to the server failed (it may have taken effect)"
    }
}

/// [`causes`], with what to do about the failures an operator meets first:
/// a certificate the client does not trust, plain HTTP to a TLS port, TLS
/// to a plain HTTP port.
pub(crate) fn http_message(e: &reqwest::Error) -> String {
    let text = causes(e);
    format!("{text}{}", fix_hint(&text).unwrap_or(""))
}

/// What to do about an error whose text (with its causes) is `text`, when
/// it is a certificate or a protocol mismatch rather than a server away.
pub(crate) fn fix_hint(text: &str) -> Option<&'static str> {
    if text.contains("not valid for name") {
        // Trusted, but for other names: --ca-cert cannot help.
        Some(
            " (the certificate does not name the URL's host: use a host it names, e.g. https://localhost:PORT for a certificate made for localhost)",
        )
    } else if text.contains("CaUsedAsEndEntity") {
        Some(
            " (the server's certificate is a CA's (CA:TRUE), which clients refuse from a server: make it with basicConstraints=critical,CA:FALSE, README \"TLS\")",
        )
    } else if text.contains("certificate") {
        Some(" (a self-signed or private-CA certificate needs --ca-cert FILE, the CA's PEM)")
    } else if text.contains("invalid HTTP version") {
        Some(" (the server may speak HTTPS: use an https:// URL)")
    } else if text.contains("corrupt message") || text.contains("InvalidContentType") {
        // rustls meeting an HTTP answer where a TLS record should be.
        Some(" (the server may speak plain HTTP: use an http:// URL)")
    } else {
        None
    }
}

/// An error and its causes, outermost first: reqwest's own message ("error
/// sending request") says nothing of a refused connection or a certificate
/// the handshake rejected.
pub(crate) fn causes(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut next = e.source();
    while let Some(c) = next {
        out.push_str(": ");
        out.push_str(&c.to_string());
        next = c.source();
    }
    out
}

/// The body of a success answer, at most `max_len` bytes (else
/// [`ClientError::TooLarge`], before any wait for them when its declared
/// length says so), never silent for [`STREAM_SILENCE`].
async fn read_body(r: reqwest::Response, max_len: u64) -> Result<Vec<u8>, ClientError> {
    use crate::farm::body::{ReadError, read_limited};
    let limit = usize::try_from(max_len).unwrap_or(usize::MAX);
    read_limited(r, limit, STREAM_SILENCE)
        .await
        .map_err(|e| match e {
            ReadError::TooLong(_) => ClientError::TooLarge(max_len),
            ReadError::Idle(d) => ClientError::Silent(d),
            ReadError::Http(e) => ClientError::Http(e),
        })
}

/// The job a `submit`, `job` or `cancel` answered with, read by
/// [`read_job`]: its error answer as [`ClientError::Api`], a body past
/// [`MAX_JOB_ANSWER`] or not a job as [`ClientError::Unreadable`], a job
/// ended in a state this client does not know as [`ClientError::JobEnded`].
async fn job_answer(r: reqwest::Response) -> Result<Job, ClientError> {
    let bytes = match read_body(Client::check(r).await?, MAX_JOB_ANSWER).await {
        Err(ClientError::TooLarge(n)) => {
            return Err(ClientError::Unreadable(format!(
                "longer than {n} bytes, more than any job's"
            )));
        }
        other => other?,
    };
    read_job(serde_json::from_slice(&bytes).map_err(|e| not_a_job(&e))?)
}

fn not_a_job(e: &serde_json::Error) -> ClientError {
    ClientError::Unreadable(format!("not a job: {e}"))
}

/// A job (any answer or state event that holds one) read with its state
/// taken leniently (README: the API's string enums gain values, and a
/// client reads an unknown one as "other"): a state this build does not
/// know, on a job without `finished_ms` (absent or null), is read as
/// `running`, so a wait goes on to a state it knows, and a submission's
/// job is said to be running (warned once a process); on a job with
/// `finished_ms` (the coordinator sets it at every end) it is the job's
/// end, [`ClientError::JobEnded`] under the server's name for it, from
/// `job` and `cancel` too. Anything else not a [`Job`] is
/// [`ClientError::Unreadable`].
fn read_job(mut v: serde_json::Value) -> Result<Job, ClientError> {
    if let Some(name) = v.get("state").and_then(|s| s.as_str())
        && JobState::from_name(name).is_none()
    {
        let name = name.to_owned();
        let ended = v
            .pointer("/timings/finished_ms")
            .is_some_and(|f| !f.is_null());
        v["state"] = JobState::Running.name().into();
        let job: Job = serde_json::from_value(v).map_err(|e| not_a_job(&e))?;
        if ended {
            return Err(ClientError::JobEnded {
                id: job.id,
                state: name,
                error: job.error,
            });
        }
        static WARNED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
        if !WARNED.swap(true, std::sync::atomic::Ordering::Relaxed) {
            tracing::warn!(
                job = %job.id,
                state = %name,
                "the server names a job state this client does not know (a newer server's); \
                 taken as running until the job reaches one it knows or ends"
            );
        }
        return Ok(job);
    }
    serde_json::from_value(v).map_err(|e| not_a_job(&e))
}

/// A scene error's detail past the line it names first (`line 4: ...`,
/// as the coordinator writes one with a `line`); `None` when it does not.
pub fn detail_past_line(b: &ErrorBody) -> Option<&str> {
    b.detail.strip_prefix(&format!("line {}: ", b.line?))
}

fn api_message(status: u16, b: &ErrorBody) -> String {
    let msg = match b.line {
        Some(l) if detail_past_line(b).is_none() => {
            format!("server said {status} {}: {} (line {l})", b.error, b.detail)
        }
        _ => format!("server said {status} {}: {}", b.error, b.detail),
    };
    if status == 401 {
        format!("{msg} (pass the coordinator's client token: --token or PORTALFARM_TOKEN)")
    } else {
        msg
    }
}

#[derive(Debug, Clone)]
pub struct Client {
    base: String,
    token: Option<String>,
    http: reqwest::Client,
}

impl Client {
    pub fn new(base: &str, token: Option<String>) -> Result<Client, ClientError> {
        Client::with_ca_cert(base, token, None)
    }

    /// A client of an `https://` server whose certificate is vouched for by
    /// the CA certificates in the PEM file `ca` (else by the system's roots).
    pub fn with_ca_cert(
        base: &str,
        token: Option<String>,
        ca: Option<&std::path::Path>,
    ) -> Result<Client, ClientError> {
        if let Some(why) = token.as_deref().and_then(token_problem) {
            return Err(ClientError::BadToken(why));
        }
        Ok(Client {
            base: server_url(base).map_err(ClientError::BadUrl)?,
            token,
            http: crate::farm::tls::client_builder(ca)?
                .connect_timeout(Duration::from_secs(10))
                .timeout(Duration::from_secs(120))
                .build()?,
        })
    }

    fn req(&self, m: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let rb = self.http.request(m, format!("{}{path}", self.base));
        match &self.token {
            Some(t) => rb.bearer_auth(t),
            None => rb,
        }
    }

    async fn check(r: reqwest::Response) -> Result<reqwest::Response, ClientError> {
        if r.status().is_success() {
            return Ok(r);
        }
        let status = r.status().as_u16();
        let text = error_text(r).await;
        let body = serde_json::from_str(&text).unwrap_or(ErrorBody {
            error: "http".into(),
            detail: text,
            line: None,
        });
        Err(ClientError::Api { status, body })
    }

    /// Submits a job; `idempotency_key` makes a retry return the same job.
    pub async fn submit(
        &self,
        job: &SubmitJob,
        idempotency_key: Option<&str>,
    ) -> Result<Job, ClientError> {
        // Given the time its body needs, as the server gives it (the
        // client's 120 s cut a large scene's upload on a slow link that
        // the server would have taken, and every retry sent it whole again).
        let body = serde_json::to_vec(job).map_err(|e| ClientError::Encode(e.to_string()))?;
        let mut rb = self
            .req(reqwest::Method::POST, "/v1/jobs")
            .timeout(time_for_body(Duration::from_secs(120), body.len() as u64))
            .header(reqwest::header::CONTENT_TYPE, "application/json")
            .body(body);
        if let Some(k) = idempotency_key {
            rb = rb.header(IDEMPOTENCY_HEADER, k);
        }
        job_answer(rb.send().await?).await
    }

    /// [`Client::submit`] under Idempotency-Key `key`, riding out what
    /// [`Client::wait`] rides out: a submission whose answer was lost (a
    /// timeout, a proxy's 502 after the job was made, a restart) is asked
    /// again under the same key, which answers with the job the first
    /// request made rather than making a second. A full queue is an
    /// answer, not an outage: it is returned at once.
    pub async fn submit_keyed(&self, job: &SubmitJob, key: &str) -> Result<Job, ClientError> {
        let mut outage = Outage::default();
        loop {
            match self.submit(job, Some(key)).await {
                Err(e) if !queue_full(&e) && outage.rides_out(&e) => {
                    outage.tell("submission not answered", &e);
                    outage.pause().await;
                }
                other => return other,
            }
        }
    }

    pub async fn job(&self, id: &str) -> Result<Job, ClientError> {
        let r = self
            .req(reqwest::Method::GET, &job_path(id, "")?)
            .send()
            .await?;
        job_answer(r).await
    }

    pub async fn cancel(&self, id: &str) -> Result<Job, ClientError> {
        let r = self
            .req(reqwest::Method::DELETE, &job_path(id, "")?)
            .send()
            .await?;
        job_answer(r).await
    }

    /// The job's image, riding out what [`Client::wait`] rides out, for up
    /// to 5 minutes: it had one try, so `submit --wait -o` could end in an
    /// error after hours of rendering when the server restarted or a proxy
    /// answered 502 just then. Not bound by the client's 120 s either (a
    /// large frame on a slow link takes longer): its answer must start
    /// within 10 minutes and never pause for 45 s. Nor may it be longer
    /// than `max_len` bytes (for the job's frame,
    /// [`crate::render::output::max_encoded_len`]), so an endless answer
    /// from something in between fails rather than filling memory.
    pub async fn image(
        &self,
        id: &str,
        format: ImageFormat,
        max_len: u64,
    ) -> Result<Vec<u8>, ClientError> {
        let path = job_path(id, &format!("/image?format={}", format.name()))?;
        let mut outage = Outage::default();
        loop {
            match self.image_once(&path, max_len).await {
                Err(e) if outage.rides_out(&e) => {
                    outage.tell("image not fetched", &e);
                    outage.pause().await;
                }
                other => return other,
            }
        }
    }

    async fn image_once(&self, path: &str, max_len: u64) -> Result<Vec<u8>, ClientError> {
        let send = self
            .req(reqwest::Method::GET, path)
            .timeout(Duration::from_secs(7 * 24 * 3600))
            .send();
        let r = tokio::time::timeout(IMAGE_START, send)
            .await
            .map_err(|_| ClientError::Silent(IMAGE_START))??;
        read_body(Self::check(r).await?, max_len).await
    }

    /// Follows the job until it ends, calling `on_update` with each state
    /// and progress seen; errors unless the job completed. Listens to the
    /// job's event stream, so the end is seen the moment it happens rather
    /// than at the next poll; while the stream is unavailable it polls every
    /// 250 ms, riding out a restarting server (connection errors and a
    /// proxy's 502-504 are retried for a while, backing off from 250 ms to
    /// 5 s).
    pub async fn wait(
        &self,
        id: &str,
        mut on_update: impl FnMut(&Job),
    ) -> Result<Job, ClientError> {
        let mut outage = Outage::default();
        loop {
            let t = std::time::Instant::now();
            // A stream opens with the job's state: the server was there,
            // and a failure after it is a new outage (counted from its
            // first poll, the budget was spent by one long before).
            let mut heard = false;
            let mut seen = |j: &Job| {
                heard = true;
                on_update(j);
            };
            let followed = self.follow(id, &mut seen).await;
            if heard {
                outage = Outage::default();
            }
            let streamed = match followed {
                Ok(Some(job)) => return Self::ended(job),
                Err(e @ ClientError::JobEnded { .. }) => return Err(e),
                // The server's streams have a longest life, and a silent one
                // is given up: subscribe again at once, unless it ended at
                // once (a server shutting down).
                Ok(None) => t.elapsed() > Duration::from_secs(1),
                // Whatever kept the stream away (an older server, a proxy's
                // 502 while the server restarts), the poll below tells
                // whether it matters.
                Err(e) => {
                    tracing::debug!(error = %e, "no event stream; polling");
                    false
                }
            };
            // Between streams, or without one: a poll, which also sees an
            // end that no stream brought.
            match self.job(id).await {
                Ok(job) => {
                    outage = Outage::default();
                    on_update(&job);
                    if job.state.is_terminal() {
                        return Self::ended(job);
                    }
                }
                Err(e) if outage.rides_out(&e) => {
                    outage.tell("the job's state not fetched", &e);
                    // Backing off: every client waiting on a restarting
                    // server asked eight times a second for five minutes.
                    outage.pause().await;
                    continue;
                }
                Err(e) => return Err(e),
            }
            if !streamed {
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
        }
    }

    fn ended(job: Job) -> Result<Job, ClientError> {
        if job.state == JobState::Completed {
            return Ok(job);
        }
        Err(ClientError::JobEnded {
            id: job.id,
            state: job.state.name().to_owned(),
            error: job.error,
        })
    }

    /// Reads the job's event stream until it ends: `Some(job)` once the job
    /// is in a terminal state, `None` when the server ended the stream or it
    /// fell silent, [`ClientError::JobEnded`] when it ended in a state this
    /// client does not know ([`read_job`]).
    async fn follow(
        &self,
        id: &str,
        on_update: &mut impl FnMut(&Job),
    ) -> Result<Option<Job>, ClientError> {
        let send = self
            .req(reqwest::Method::GET, &job_path(id, "/events")?)
            // The stream lasts as long as the job; the silence bounds here
            // and below guard it instead of the client's per-request limit.
            .timeout(Duration::from_secs(7 * 24 * 3600))
            .send();
        let Ok(r) = tokio::time::timeout(STREAM_SILENCE, send).await else {
            return Ok(None);
        };
        let r = r?;
        let mut r = Self::check(r).await?;
        let mut events = SseReader::default();
        let mut last: Option<Job> = None;
        loop {
            let Ok(chunk) = tokio::time::timeout(STREAM_SILENCE, r.chunk()).await else {
                return Ok(None);
            };
            let Some(chunk) = chunk? else {
                return Ok(None);
            };
            for data in events.push(&chunk)? {
                // An event this client does not know (a newer server) is
                // skipped; the end is still seen, by a later state or poll.
                let mut event: serde_json::Value = match serde_json::from_str(&data) {
                    Ok(e) => e,
                    Err(e) => {
                        tracing::debug!(error = %e, "event skipped");
                        continue;
                    }
                };
                // A state event's job is read as a job answer is, its state
                // leniently.
                if event.get("type").and_then(|t| t.as_str()) == Some("state") {
                    let job = match event
                        .get_mut("job")
                        .map(serde_json::Value::take)
                        .map(read_job)
                    {
                        Some(Ok(job)) => job,
                        Some(Err(e @ ClientError::JobEnded { .. })) => return Err(e),
                        Some(Err(e)) => {
                            tracing::debug!(error = %e, "state event skipped");
                            continue;
                        }
                        None => {
                            tracing::debug!("state event without a job skipped");
                            continue;
                        }
                    };
                    on_update(&job);
                    if job.state.is_terminal() {
                        return Ok(Some(job));
                    }
                    last = Some(job);
                    continue;
                }
                let event: JobEvent = match serde_json::from_value(event) {
                    Ok(e) => e,
                    Err(e) => {
                        tracing::debug!(error = %e, "event skipped");
                        continue;
                    }
                };
                match event {
                    // Read above.
                    JobEvent::State { .. } => {}
                    JobEvent::Progress { progress, .. } => {
                        if let Some(job) = &mut last {
                            job.progress = progress;
                            on_update(job);
                        }
                    }
                    JobEvent::Unit { .. } => {}
                }
            }
        }
    }
}

/// Longest silence on an event stream before the client gives up on it; the
/// server sends a keep-alive comment every 15 s. Also the longest pause
/// within an image.
const STREAM_SILENCE: Duration = Duration::from_secs(45);

/// How long the client rides out a server it cannot reach, or one that
/// answers 429, 502, 503 or 504: a restart, with a proxy in front or not
/// (`serve` alone may take a minute to stop: its workers, its connections,
/// its store). It was 120 failed polls, 30 s when every poll failed at once.
const OUTAGE: Duration = Duration::from_secs(300);

/// Longest wait for an image's answer to begin: the server encodes the
/// whole frame first, after any image fetches that hold its memory.
const IMAGE_START: Duration = Duration::from_secs(600);

/// A run of failures that say nothing about the request itself: a server
/// away or restarting, a proxy's 502-504 meanwhile, a 429, the server's
/// 503 while its store is away.
#[derive(Debug, Default)]
struct Outage {
    since: Option<std::time::Instant>,
    backoff: Duration,
    /// When the user was last told of it ([`Outage::tell`]).
    told: Option<std::time::Instant>,
}

impl Outage {
    /// Whether to try again after `e`: an error of that kind, within
    /// [`OUTAGE`] of the first one.
    fn rides_out(&mut self, e: &ClientError) -> bool {
        let transient = match e {
            // Not an answer this client cannot read, nor a certificate it
            // does not trust, nor TLS spoken to a plain HTTP port or the
            // other way round ([`fix_hint`]'s cases): trying again changes
            // none of them (a `submit` to an https:// URL of a plain server
            // waited 5 minutes in silence).
            ClientError::Http(e) => {
                !(e.is_decode() || e.is_builder() || fix_hint(&causes(e)).is_some())
            }
            ClientError::Silent(_) => true,
            ClientError::Api { status, .. } => matches!(status, 429 | 502 | 503 | 504),
            _ => false,
        };
        transient
            && self
                .since
                .get_or_insert_with(std::time::Instant::now)
                .elapsed()
                < OUTAGE
    }

    /// Tells the user, at the first failure and every 30 s after, that
    /// `doing` failed with `e` and is tried again: the waits were silent
    /// (debug logs only), so a server that was never there looked like a
    /// hung client for 5 minutes.
    fn tell(&mut self, doing: &str, e: &ClientError) {
        let now = std::time::Instant::now();
        if self
            .told
            .is_some_and(|t| now.duration_since(t) < Duration::from_secs(30))
        {
            return;
        }
        self.told = Some(now);
        let left = self
            .since
            .map_or(OUTAGE, |t| OUTAGE.saturating_sub(now.duration_since(t)));
        tracing::warn!(
            "{doing}: {e}; trying again for up to {} s more (Ctrl-C to stop)",
            left.as_secs()
        );
    }

    /// Waits before the next try: 250 ms, doubling to 5 s.
    async fn pause(&mut self) {
        self.backoff = (self.backoff * 2).clamp(Duration::from_millis(250), Duration::from_secs(5));
        tokio::time::sleep(self.backoff).await;
    }
}

/// The server's answer that its queue is full (503 `queue_full`): no job
/// was made, and asking again at once cannot make room.
pub fn queue_full(e: &ClientError) -> bool {
    matches!(e, ClientError::Api { status: 503, body } if body.error == "queue_full")
}

/// Largest event the client buffers (a job's state is a few kilobytes).
const MAX_EVENT_BYTES: usize = 4 << 20;

/// Splits a `text/event-stream` body into the `data` of each event, across
/// chunk boundaries. Comments (keep-alives) and other fields are skipped.
#[derive(Debug, Default)]
struct SseReader {
    buf: Vec<u8>,
    /// How much of `buf` is known to hold no event end.
    scanned: usize,
}

impl SseReader {
    fn push(&mut self, chunk: &[u8]) -> Result<Vec<String>, ClientError> {
        self.buf
            .extend(chunk.iter().copied().filter(|&b| b != b'\r'));
        let mut out = Vec::new();
        loop {
            // Resume one byte back: an end may straddle two chunks.
            let from = self.scanned.saturating_sub(1);
            let Some(at) = self.buf[from..].windows(2).position(|w| w == b"\n\n") else {
                self.scanned = self.buf.len();
                break;
            };
            let end = from + at;
            let block: Vec<u8> = self.buf.drain(..end + 2).collect();
            self.scanned = 0;
            let text = String::from_utf8_lossy(&block);
            let data: Vec<&str> = text
                .lines()
                .filter_map(|l| l.strip_prefix("data:"))
                .map(|d| d.strip_prefix(' ').unwrap_or(d))
                .collect();
            if !data.is_empty() {
                out.push(data.join("\n"));
            }
        }
        if self.buf.len() > MAX_EVENT_BYTES {
            return Err(ClientError::Stream("event too large".into()));
        }
        Ok(out)
    }
}

/// The path of job `id`'s resource `rest` (`""`, `"/events"`...), the id
/// escaped as one segment; an empty id, `.` or `..` is refused, as URL
/// parsers resolve those (`%2E%2E` too) to another path.
fn job_path(id: &str, rest: &str) -> Result<String, ClientError> {
    if crate::farm::protocol::dot_segment(id) {
        return Err(ClientError::BadJobId(id.to_owned()));
    }
    Ok(format!("/v1/jobs/{}{rest}", path_segment(id)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Only a connection never made says the server was not reached; a
    /// request that timed out, or whose answer could not be read, may have
    /// taken effect (a submission made its job), and says so.
    #[tokio::test]
    async fn http_errors_say_whether_the_request_may_have_arrived() {
        let text = |e: reqwest::Error| ClientError::Http(e).to_string();
        let closed = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = closed.local_addr().expect("addr");
        drop(closed);
        let http = crate::farm::tls::client_builder(None)
            .expect("builder")
            .build()
            .expect("client");
        let e = http
            .get(format!("http://{addr}/"))
            .send()
            .await
            .expect_err("refused");
        assert!(text(e).starts_with("cannot reach the server: "));

        // A server that reads the request and never answers.
        let silent = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = silent.local_addr().expect("addr");
        let held = tokio::spawn(async move {
            let mut conns = Vec::new();
            while let Ok((c, _)) = silent.accept().await {
                conns.push(c);
            }
        });
        let e = http
            .get(format!("http://{addr}/"))
            .timeout(Duration::from_millis(100))
            .send()
            .await
            .expect_err("silent");
        let t = text(e);
        assert!(
            t.starts_with("no answer from the server in time (the request may"),
            "{t}"
        );
        held.abort();

        // An answer that is not the JSON asked for.
        let app = axum::Router::new().route("/", axum::routing::get(|| async { "not json" }));
        let (addr, served) = serving(app).await;
        let r = http
            .get(format!("http://{addr}/"))
            .send()
            .await
            .expect("answer");
        let e = r.json::<Job>().await.expect_err("not a job");
        let t = text(e);
        assert!(
            t.starts_with("the server's answer could not be read (the request may"),
            "{t}"
        );
        served.abort();
    }

    #[test]
    fn sse_reader_splits_events_across_chunks_and_skips_comments() {
        let body = b": keep-alive\n\nevent: state\ndata: {\"a\":1}\n\nevent: unit\r\ndata: x\r\ndata: y\r\n\r\n";
        // Every way of cutting the body in two gives the same events.
        for cut in 0..=body.len() {
            let mut r = SseReader::default();
            let mut got = r.push(&body[..cut]).unwrap_or_default();
            got.extend(r.push(&body[cut..]).unwrap_or_default());
            assert_eq!(got, ["{\"a\":1}", "x\ny"], "cut at {cut}");
            assert!(r.buf.is_empty());
        }
    }

    #[test]
    fn sse_reader_refuses_an_endless_event() {
        let mut r = SseReader::default();
        let line = vec![b'x'; MAX_EVENT_BYTES + 1];
        assert!(matches!(r.push(&line), Err(ClientError::Stream(_))));
    }

    /// rustls's words for the certificate failures an operator meets, as
    /// they came through reqwest, and the fix each is told.
    #[test]
    fn certificate_errors_are_told_their_own_fix() {
        let hint = |t: &str| fix_hint(t).unwrap_or_default();
        let name = "error sending request: client error (Connect): invalid peer certificate: \
                    certificate not valid for name \"127.0.0.1\"; certificate is only valid for \
                    DnsName(\"farm-host\")";
        assert!(
            hint(name).contains("does not name the URL's host"),
            "{}",
            hint(name)
        );
        assert!(!hint(name).contains("--ca-cert"));
        let ca = "invalid peer certificate: Other(OtherError(CaUsedAsEndEntity))";
        assert!(hint(ca).contains("CA:FALSE"), "{}", hint(ca));
        let unknown = "invalid peer certificate: UnknownIssuer";
        assert!(hint(unknown).contains("--ca-cert"), "{}", hint(unknown));
        assert_eq!(fix_hint("connection refused"), None);
    }

    #[test]
    fn a_token_http_cannot_carry_is_refused_before_any_request() {
        for bad in ["tok\n", "tok ", " tok", "t\tok", "t\u{f6}k", ""] {
            let e = Client::new("http://127.0.0.1:1", Some(bad.into())).expect_err(bad);
            assert!(matches!(e, ClientError::BadToken(_)), "{bad:?}: {e}");
            assert!(
                e.to_string().starts_with("--token (PORTALFARM_TOKEN): "),
                "{e}"
            );
        }
        assert!(Client::new("http://127.0.0.1:1", Some("a-Z_0.9~+/=".into())).is_ok());
        assert!(Client::new("http://127.0.0.1:1", None).is_ok());
    }

    #[test]
    fn server_urls_are_checked_before_any_request() {
        for ok in [
            "http://127.0.0.1:8080",
            "https://farm-1:8443/",
            "http://[::1]:80",
        ] {
            assert!(server_url(ok).is_ok(), "{ok}");
        }
        assert_eq!(server_url("http://h:1/").as_deref(), Ok("http://h:1"));
        for bad in [
            "127.0.0.1:8080",
            "localhost:8080",
            "farm-1",
            "ftp://farm-1:21",
            "http://",
            "http://h:1/?x=1",
            "",
        ] {
            let e = server_url(bad).expect_err(bad);
            assert!(e.contains("http://HOST:PORT"), "{bad}: {e}");
        }
        assert!(matches!(
            Client::new("localhost:8080", None),
            Err(ClientError::BadUrl(_))
        ));
    }

    /// A user or password in the URL is refused, naming where tokens go,
    /// and the password is not repeated (a worker logged it every 30 s).
    #[test]
    fn server_urls_carry_no_credentials() {
        for bad in [
            "http://u:s3cret@h:1",
            "https://:s3cret@h:1/",
            "http://u@h:1",
        ] {
            let e = server_url(bad).expect_err(bad);
            assert!(
                e.contains("--worker-token") && e.contains("--token"),
                "{bad}: {e}"
            );
            assert!(!e.contains("s3cret") && !e.contains("u@"), "{bad}: {e}");
            assert!(e.contains("h:1"), "{bad}: {e}");
        }
    }

    /// A job id goes into a path as one segment: `a/b?c` asked for the
    /// image of job `a`, or for job `a/b` with a query.
    #[tokio::test]
    async fn a_job_id_is_one_path_segment() {
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::<String>::new()));
        let app = axum::Router::new().fallback({
            let seen = seen.clone();
            move |uri: axum::http::Uri| async move {
                seen.lock().expect("lock").push(uri.to_string());
                axum::http::StatusCode::NOT_FOUND
            }
        });
        let (addr, served) = serving(app).await;
        let c = Client::new(&format!("http://{addr}"), None).expect("client");
        let id = "a/../b?c#d e";
        assert!(c.job(id).await.is_err());
        assert!(c.cancel(id).await.is_err());
        assert!(c.image(id, ImageFormat::Pfm, 1 << 10).await.is_err());
        // Dot segments, however escaped, are another path: never sent.
        for id in ["", ".", ".."] {
            assert!(matches!(c.job(id).await, Err(ClientError::BadJobId(_))));
            assert!(matches!(c.cancel(id).await, Err(ClientError::BadJobId(_))));
            let image = c.image(id, ImageFormat::Pfm, 1 << 10).await;
            assert!(matches!(image, Err(ClientError::BadJobId(_))));
        }
        served.abort();
        let one = "a%2F%2E%2E%2Fb%3Fc%23d%20e";
        assert_eq!(
            *seen.lock().expect("lock"),
            [
                format!("/v1/jobs/{one}"),
                format!("/v1/jobs/{one}"),
                format!("/v1/jobs/{one}/image?format=pfm"),
            ]
        );
    }

    /// Serves `app` on a port of its own until the handle is aborted.
    async fn serving(
        app: axum::Router,
    ) -> (
        std::net::SocketAddr,
        tokio::task::JoinHandle<std::io::Result<()>>,
    ) {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        (
            addr,
            tokio::spawn(async move { axum::serve(listener, app).await }),
        )
    }

    /// A scene error's line is said once: its detail names it already.
    #[test]
    fn an_error_names_its_line_once() {
        let body = |detail: &str| ErrorBody {
            error: "invalid_scene".into(),
            detail: detail.into(),
            line: Some(3),
        };
        assert_eq!(
            api_message(422, &body("line 3: samples: too many")),
            "server said 422 invalid_scene: line 3: samples: too many"
        );
        assert_eq!(
            api_message(422, &body("samples: too many")),
            "server said 422 invalid_scene: samples: too many (line 3)"
        );
    }

    /// A job as the coordinator sends it but in the state named `state`
    /// (any name), with `finished_ms` set when `ended`.
    fn job_json(state: &str, ended: bool) -> serde_json::Value {
        use crate::farm::protocol::{Progress, Timings};
        let settings = crate::render::SettingsOverrides::default()
            .resolve(&Default::default(), &Default::default())
            .expect("settings");
        let job = Job {
            id: "j_1".into(),
            name: String::new(),
            state: JobState::Queued,
            priority: 0,
            scene_hash: String::new(),
            settings,
            progress: Progress {
                units_done: 0,
                units_total: 1,
                samples_done: 0,
                samples_total: 1,
                fraction: 0.0,
                eta_seconds: None,
            },
            timings: Timings {
                created_ms: 1,
                started_ms: None,
                finished_ms: ended.then_some(2),
                render_seconds: None,
            },
            error: None,
            non_finite_count: 0,
            non_finite: vec![],
            clipped_count: 0,
            workers: vec![],
            other_workers: None,
        };
        let mut v = serde_json::to_value(job).expect("json");
        v["state"] = state.into();
        v
    }

    /// A job state this build does not know (a newer server's: README, the
    /// API's enums gain values) is read as `running` while the job has no
    /// `finished_ms`, so a wait goes on to the end it knows, and as the
    /// job's end, under the server's name, once it has; in a job answer
    /// and in a state event alike. It made every answer "not a job".
    #[tokio::test]
    async fn a_job_state_this_client_does_not_know_is_read_as_other() {
        use axum::response::IntoResponse;
        let submitted = read_job(job_json("pending", false)).expect("a job");
        assert_eq!(submitted.state, JobState::Running);
        let ended = read_job(job_json("archived", true));
        assert!(
            matches!(&ended, Err(ClientError::JobEnded { id, state, .. })
                if id == "j_1" && state == "archived"),
            "{ended:?}"
        );
        // Not a job is still not one.
        let mut v = job_json("pending", false);
        v["progress"] = serde_json::Value::Null;
        assert!(matches!(read_job(v), Err(ClientError::Unreadable(_))));

        // Polled (no event stream), then streamed: each server answers
        // with its states in turn, the last one again after them.
        for streamed in [false, true] {
            for (states, want) in [
                (vec![("paused", false), ("completed", true)], Ok(())),
                (vec![("paused", false), ("archived", true)], Err("archived")),
            ] {
                let asked = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
                let answer = move |asked: &std::sync::atomic::AtomicUsize| {
                    let k = asked.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let (state, ended) = states[k.min(states.len() - 1)];
                    job_json(state, ended)
                };
                let answer = std::sync::Arc::new(answer);
                let app = axum::Router::new()
                    .route(
                        "/v1/jobs/j_1",
                        axum::routing::get({
                            let (asked, answer) = (asked.clone(), answer.clone());
                            move || async move { axum::Json(answer(&asked)) }
                        }),
                    )
                    .route(
                        "/v1/jobs/j_1/events",
                        axum::routing::get({
                            let (asked, answer) = (asked.clone(), answer.clone());
                            move || async move {
                                if !streamed {
                                    return axum::http::StatusCode::NOT_FOUND.into_response();
                                }
                                let mut body = String::new();
                                for _ in 0..2 {
                                    let event = serde_json::json!({
                                        "type": "state", "job": answer(&asked)
                                    });
                                    body += &format!("event: state\ndata: {event}\n\n");
                                }
                                // Held open: only the events end the wait.
                                let rest =
                                    futures::stream::pending::<Result<String, std::io::Error>>();
                                let head = futures::stream::once(async move { Ok(body) });
                                axum::body::Body::from_stream(futures::StreamExt::chain(head, rest))
                                    .into_response()
                            }
                        }),
                    );
                let (addr, served) = serving(app).await;
                let c = Client::new(&format!("http://{addr}"), None).expect("client");
                let mut seen = Vec::new();
                let r = tokio::time::timeout(
                    Duration::from_secs(20),
                    c.wait("j_1", |j| seen.push(j.state)),
                )
                .await
                .expect("in time");
                served.abort();
                match (r, want) {
                    (Ok(job), Ok(())) => assert_eq!(job.state, JobState::Completed),
                    (Err(ClientError::JobEnded { state, .. }), Err(name)) => {
                        assert_eq!(state, name)
                    }
                    (r, want) => panic!("streamed {streamed}: {r:?}, not {want:?}"),
                }
                assert_eq!(seen[0], JobState::Running, "streamed {streamed}");
                assert_eq!(
                    asked.load(std::sync::atomic::Ordering::Relaxed),
                    2,
                    "streamed {streamed}"
                );
            }
        }
    }

    /// An error answer's body is read up to its cap: a proxy's endless
    /// page held the client, and its memory grew, for as long as it went on.
    #[tokio::test]
    async fn an_endless_error_page_is_read_to_its_cap() {
        let (addr, server) = endless_answer("502 Bad Gateway").await;
        let c = Client::new(&format!("http://{addr}"), None).expect("client");
        let r = tokio::time::timeout(Duration::from_secs(20), c.job("j_1")).await;
        server.abort();
        let Ok(Err(ClientError::Api { status, body })) = r else {
            panic!("not a capped error: {r:?}");
        };
        assert_eq!(status, 502);
        assert_eq!(body.detail.len(), MAX_ERROR_BODY);
    }

    /// An image answer stops at its cap, whether it runs on past it or says
    /// up front that it will (then before any wait for its bytes).
    #[tokio::test]
    async fn an_endless_image_is_read_to_its_cap() {
        let cap = 1 << 20;
        for head in ["200 OK", "200 OK\r\ncontent-length: 1048577"] {
            let (addr, server) = endless_answer(head).await;
            let c = Client::new(&format!("http://{addr}"), None).expect("client");
            let r = tokio::time::timeout(
                Duration::from_secs(20),
                c.image("j_1", ImageFormat::Pfm, cap),
            )
            .await;
            server.abort();
            assert!(
                matches!(r, Ok(Err(ClientError::TooLarge(n))) if n == cap),
                "{head}: {r:?}"
            );
        }
    }

    /// A job answer is read to its cap too (`submit --wait` asks for the
    /// job at every poll), and one that is not a job says it may have
    /// taken effect, and is not asked again.
    #[tokio::test]
    async fn an_endless_job_answer_is_read_to_its_cap() {
        for head in ["200 OK", "200 OK\r\ncontent-length: 16777217"] {
            let (addr, server) = endless_answer(head).await;
            let c = Client::new(&format!("http://{addr}"), None).expect("client");
            let r = tokio::time::timeout(Duration::from_secs(20), c.job("j_1")).await;
            server.abort();
            let Ok(Err(e @ ClientError::Unreadable(_))) = r else {
                panic!("{head}: not a capped answer: {r:?}");
            };
            assert!(e.to_string().contains("longer than 16777216 bytes"), "{e}");
            assert!(!Outage::default().rides_out(&e));
        }

        let app = axum::Router::new().route("/v1/jobs/j_1", axum::routing::get(|| async { "{}" }));
        let (addr, served) = serving(app).await;
        let c = Client::new(&format!("http://{addr}"), None).expect("client");
        let e = c.job("j_1").await.expect_err("not a job");
        served.abort();
        assert!(
            e.to_string()
                .starts_with("the server's answer could not be read (the request may have taken effect): not a job"),
            "{e}"
        );
    }

    /// A server answering one request with `status` (a status line's code
    /// and reason, and any headers after it) and an endless chunked body;
    /// with a `content-length` among the headers, nothing after the head.
    async fn endless_answer(
        status: &'static str,
    ) -> (std::net::SocketAddr, tokio::task::JoinHandle<()>) {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        let server = tokio::spawn(async move {
            let Ok((mut sock, _)) = listener.accept().await else {
                return;
            };
            let mut req = [0u8; 4096];
            let _ = sock.read(&mut req).await;
            if status.contains("content-length") {
                let head = format!("HTTP/1.1 {status}\r\n\r\n");
                if sock.write_all(head.as_bytes()).await.is_ok() {
                    std::future::pending::<()>().await;
                }
                return;
            }
            let head = format!("HTTP/1.1 {status}\r\ntransfer-encoding: chunked\r\n\r\n");
            if sock.write_all(head.as_bytes()).await.is_err() {
                return;
            }
            let chunk = format!("{:x}\r\n{}\r\n", 4096, "x".repeat(4096));
            while sock.write_all(chunk.as_bytes()).await.is_ok() {}
        });
        (addr, server)
    }
}
