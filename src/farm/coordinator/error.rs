//! The one error type of the HTTP API. Every handler returns it; its single
//! `status` match decides the code, and `IntoResponse` writes the JSON body.
//! Internal failures are logged with their cause and answered with a generic
//! 503, so nothing internal leaks to a client.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

use crate::farm::protocol::ErrorBody;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    #[error("malformed request")]
    BadRequest(String),
    #[error("invalid scene")]
    InvalidScene { detail: String, line: Option<u32> },
    #[error("invalid settings")]
    InvalidSettings(String),
    #[error("request too large")]
    TooLarge(String),
    /// The request body did not arrive in time.
    #[error("request timeout")]
    Timeout(String),
    #[error("unauthorized")]
    Unauthorized,
    /// Without tokens: a browser request from another site, or under a
    /// host name (DNS rebinding); see `api::auth`.
    #[error("forbidden")]
    Forbidden(String),
    #[error("not found")]
    NotFound(String),
    #[error("unknown lease")]
    UnknownLease(String),
    /// A worker id this coordinator did not make: register again.
    #[error("unknown worker")]
    UnknownWorker(String),
    #[error("bad result")]
    BadResult(String),
    #[error("conflict")]
    Conflict(String),
    #[error("unsupported media type")]
    UnsupportedMedia(String),
    #[error("method not allowed")]
    MethodNotAllowed,
    /// The unfinished jobs hold as many work units as they may
    /// (`--max-open-units`); the detail says how many.
    #[error("queue full")]
    QueueFull(String),
    /// Storage or another internal part failed; the cause is logged only.
    #[error("unavailable")]
    Unavailable(String),
    /// Other requests hold the memory this one needs (its detail says
    /// what); retry in a moment.
    #[error("busy")]
    Busy(String),
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::InvalidScene { .. } | ApiError::InvalidSettings(_) => {
                StatusCode::UNPROCESSABLE_ENTITY
            }
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::Timeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::UnknownLease(_) | ApiError::UnknownWorker(_) => StatusCode::NOT_FOUND,
            ApiError::BadResult(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::UnsupportedMedia(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::QueueFull(_) | ApiError::Unavailable(_) | ApiError::Busy(_) => {
                StatusCode::SERVICE_UNAVAILABLE
            }
        }
    }

    pub fn code(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "bad_request",
            ApiError::InvalidScene { .. } => "invalid_scene",
            ApiError::InvalidSettings(_) => "invalid_settings",
            ApiError::TooLarge(_) => "too_large",
            ApiError::Timeout(_) => "timeout",
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden(_) => "forbidden",
            ApiError::NotFound(_) => "not_found",
            ApiError::UnknownLease(_) => "unknown_lease",
            ApiError::UnknownWorker(_) => "unknown_worker",
            ApiError::BadResult(_) => "bad_result",
            ApiError::Conflict(_) => "conflict",
            ApiError::UnsupportedMedia(_) => "unsupported_media_type",
            ApiError::MethodNotAllowed => "method_not_allowed",
            ApiError::QueueFull(_) => "queue_full",
            ApiError::Unavailable(_) => "unavailable",
            ApiError::Busy(_) => "busy",
        }
    }

    pub fn body(&self) -> ErrorBody {
        let (detail, line) = match self {
            ApiError::BadRequest(d)
            | ApiError::InvalidSettings(d)
            | ApiError::TooLarge(d)
            | ApiError::Timeout(d)
            | ApiError::NotFound(d)
            | ApiError::UnknownLease(d)
            | ApiError::UnknownWorker(d)
            | ApiError::BadResult(d)
            | ApiError::Conflict(d)
            | ApiError::UnsupportedMedia(d)
            | ApiError::Forbidden(d)
            | ApiError::QueueFull(d)
            | ApiError::Busy(d) => (d.clone(), None),
            ApiError::InvalidScene { detail, line } => (detail.clone(), *line),
            // Say nothing about which token or why.
            ApiError::Unauthorized => ("missing or invalid bearer token".to_string(), None),
            ApiError::MethodNotAllowed => ("method not allowed on this path".to_string(), None),
            ApiError::Unavailable(_) => {
                ("the server cannot serve this right now".to_string(), None)
            }
        };
        ErrorBody {
            error: self.code().to_string(),
            detail,
            line,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if let ApiError::Unavailable(cause) = &self {
            tracing::error!(%cause, "internal failure answered with 503");
        }
        let status = self.status();
        let mut resp = (status, axum::Json(self.body())).into_response();
        if status == StatusCode::UNAUTHORIZED {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        // When a retry may work: a full queue drains as jobs end; a failed
        // store is often back in seconds.
        let retry = match self {
            ApiError::QueueFull(_) => Some("30"),
            ApiError::Unavailable(_) => Some("5"),
            ApiError::Busy(_) => Some("1"),
            _ => None,
        };
        if let Some(secs) = retry {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static(secs));
        }
        resp
    }
}
