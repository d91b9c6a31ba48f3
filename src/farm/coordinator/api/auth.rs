//! Bearer tokens: the client (operator) token guards jobs and status, the
//! worker token the worker protocol.

use axum::extract::{Request, State};
use axum::http::{HeaderMap, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use crate::farm::coordinator::AppState;
use crate::farm::coordinator::error::ApiError;

pub(super) fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// Constant-time in the token: both sides are hashed to fixed length and
/// `blake3::Hash` compares in constant time.
pub(super) fn token_matches(expected: &Option<String>, headers: &HeaderMap) -> bool {
    match expected {
        None => true,
        Some(want) => bearer(headers)
            .is_some_and(|got| blake3::hash(got.as_bytes()) == blake3::hash(want.as_bytes())),
    }
}

pub(super) async fn client_auth(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if !token_matches(&s.cfg.client_token, req.headers()) {
        return ApiError::Unauthorized.into_response();
    }
    next.run(req).await
}

pub(super) async fn worker_auth(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if !token_matches(&s.cfg.worker_token, req.headers()) {
        return ApiError::Unauthorized.into_response();
    }
    next.run(req).await
}
