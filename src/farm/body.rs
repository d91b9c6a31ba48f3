//! Answers' bodies read within a byte limit and an idle time: a peer's
//! length is its word, and a proxy's page may be endless. Shared by the
//! worker's requests and the client's.

use std::time::Duration;

/// Why an answer's body was not read.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ReadError {
    #[error("the reply is longer than {0} bytes")]
    TooLong(usize),
    #[error("no byte of the reply for {0:?}")]
    Idle(Duration),
    #[error(transparent)]
    Http(#[from] reqwest::Error),
}

/// An answer's body of at most `limit` bytes (a declared length over it is
/// refused before any of it is read), each part of it within `idle` of
/// the one before.
pub(crate) async fn read_limited(
    mut r: reqwest::Response,
    limit: usize,
    idle: Duration,
) -> Result<Vec<u8>, ReadError> {
    if r.content_length().is_some_and(|n| n > limit as u64) {
        return Err(ReadError::TooLong(limit));
    }
    let mut body = Vec::new();
    while let Some(chunk) = tokio::time::timeout(idle, r.chunk())
        .await
        .map_err(|_| ReadError::Idle(idle))??
    {
        if body.len() + chunk.len() > limit {
            return Err(ReadError::TooLong(limit));
        }
        body.extend_from_slice(&chunk);
    }
    Ok(body)
}
