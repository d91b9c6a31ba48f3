//! A client of the REST API: submit a job, follow it, fetch its image.

use std::time::Duration;

use crate::farm::protocol::{ErrorBody, IDEMPOTENCY_HEADER, Job, SubmitJob};
use crate::render::output::ImageFormat;

#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cannot reach the server: {0}")]
    Http(#[from] reqwest::Error),
    #[error("{}", api_message(*status, body))]
    Api { status: u16, body: ErrorBody },
    #[error("job {id} {state}{}", error.as_ref().map(|e| format!(": {e}")).unwrap_or_default())]
    JobEnded {
        id: String,
        state: &'static str,
        error: Option<String>,
    },
}

fn api_message(status: u16, b: &ErrorBody) -> String {
    match b.line {
        Some(l) => format!("server said {status} {}: {} (line {l})", b.error, b.detail),
        None => format!("server said {status} {}: {}", b.error, b.detail),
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
        Ok(Client {
            base: base.trim_end_matches('/').to_string(),
            token,
            http: reqwest::Client::builder()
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
        let text = r.text().await.unwrap_or_default();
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
        let mut rb = self.req(reqwest::Method::POST, "/v1/jobs").json(job);
        if let Some(k) = idempotency_key {
            rb = rb.header(IDEMPOTENCY_HEADER, k);
        }
        Ok(Self::check(rb.send().await?).await?.json().await?)
    }

    pub async fn job(&self, id: &str) -> Result<Job, ClientError> {
        let r = self
            .req(reqwest::Method::GET, &format!("/v1/jobs/{id}"))
            .send()
            .await?;
        Ok(Self::check(r).await?.json().await?)
    }

    pub async fn cancel(&self, id: &str) -> Result<Job, ClientError> {
        let r = self
            .req(reqwest::Method::DELETE, &format!("/v1/jobs/{id}"))
            .send()
            .await?;
        Ok(Self::check(r).await?.json().await?)
    }

    pub async fn image(&self, id: &str, format: ImageFormat) -> Result<Vec<u8>, ClientError> {
        let path = format!("/v1/jobs/{id}/image?format={}", format.name());
        let r = self.req(reqwest::Method::GET, &path).send().await?;
        Ok(Self::check(r).await?.bytes().await?.to_vec())
    }

    /// Polls the job until it ends, calling `on_update` with each state seen.
    /// Rides out a restarting server (connection errors are retried for a
    /// while). Errors unless the job completed.
    pub async fn wait(
        &self,
        id: &str,
        mut on_update: impl FnMut(&Job),
    ) -> Result<Job, ClientError> {
        let mut failures = 0u32;
        loop {
            match self.job(id).await {
                Ok(job) => {
                    failures = 0;
                    on_update(&job);
                    if job.state.is_terminal() {
                        if job.state == crate::farm::protocol::JobState::Completed {
                            return Ok(job);
                        }
                        return Err(ClientError::JobEnded {
                            id: job.id,
                            state: job.state.name(),
                            error: job.error,
                        });
                    }
                }
                Err(ClientError::Http(e)) if failures < 120 => {
                    failures += 1;
                    tracing::debug!(error = %e, "server unreachable; retrying");
                }
                Err(e) => return Err(e),
            }
            tokio::time::sleep(Duration::from_millis(250)).await;
        }
    }
}
