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
    if let Err(e) = admit(&s.cfg.client_token, req.headers()) {
        return e.into_response();
    }
    next.run(req).await
}

pub(super) async fn worker_auth(State(s): State<AppState>, req: Request, next: Next) -> Response {
    if let Err(e) = admit(&s.cfg.worker_token, req.headers()) {
        return e.into_response();
    }
    next.run(req).await
}

/// The token, or without tokens (which only a loopback listener may run
/// with) a request that is not a browser's from elsewhere: the user's
/// loopback access is not every web page's. A page on another site may
/// send a `POST` no preflight stops (a body without a media type is read
/// as JSON), and one under a DNS name that resolves to this host (DNS
/// rebinding) may read and cancel jobs. So, without tokens, a request must
/// not say it comes from another site (`Sec-Fetch-Site`, which browsers
/// send and other clients do not: absent, `same-origin` or `none`), nor
/// name an `Origin` other than its `Host` (browsers without
/// `Sec-Fetch-Site`, Safari before 16.4, still send `Origin` with such a
/// `POST`), and its `Host`, when it has one, must be an IP address or
/// `localhost`.
fn admit(expected: &Option<String>, headers: &HeaderMap) -> Result<(), ApiError> {
    if expected.is_some() {
        return match token_matches(expected, headers) {
            true => Ok(()),
            false => Err(ApiError::Unauthorized),
        };
    }
    if let Some(site) = headers.get("sec-fetch-site")
        && !matches!(site.as_bytes(), b"same-origin" | b"none")
    {
        return Err(ApiError::Forbidden(
            "a request from another site, to a coordinator without tokens (set --token and \
             --worker-token to serve pages elsewhere)"
                .into(),
        ));
    }
    let host = headers.get(header::HOST).map(|h| h.as_bytes());
    if let Some(origin) = headers.get(header::ORIGIN)
        && !same_origin(origin.as_bytes(), host)
    {
        return Err(ApiError::Forbidden(
            "a request from another origin, to a coordinator without tokens (set --token \
             and --worker-token to serve pages elsewhere)"
                .into(),
        ));
    }
    if let Some(host) = host
        && !local_host(host)
    {
        return Err(ApiError::Forbidden(
            "a host name other than localhost or an IP address, to a coordinator without \
             tokens (behind a proxy or under a DNS name, set --token and --worker-token)"
                .into(),
        ));
    }
    Ok(())
}

/// Whether an `Origin` header (`scheme://host[:port]`) names the
/// authority of the request's `Host` (absent: never; nor `null`, a
/// sandboxed frame's or a file's).
fn same_origin(origin: &[u8], host: Option<&[u8]>) -> bool {
    let authority = std::str::from_utf8(origin)
        .ok()
        .and_then(|o| o.split_once("://"))
        .map(|(_, a)| a.as_bytes());
    matches!((authority, host), (Some(a), Some(h)) if a.eq_ignore_ascii_case(h))
}

/// Whether a `Host` header names an IP address or `localhost` (with or
/// without a port).
fn local_host(value: &[u8]) -> bool {
    let Ok(a) = std::str::from_utf8(value).map(str::parse::<axum::http::uri::Authority>) else {
        return false;
    };
    let Ok(a) = a else { return false };
    let host = a.host();
    host.eq_ignore_ascii_case("localhost")
        || host
            .trim_start_matches('[')
            .trim_end_matches(']')
            .parse::<std::net::IpAddr>()
            .is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&'static str, &'static str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(*k, axum::http::HeaderValue::from_static(v));
        }
        h
    }

    /// Without tokens, browsers from elsewhere and DNS names are refused;
    /// local clients, the dashboard's own page and every request with a
    /// token's check are not affected.
    #[test]
    fn without_tokens_only_local_non_cross_site_requests_pass() {
        let none = None;
        for ok in [
            &[][..],
            &[("host", "127.0.0.1:8080")],
            &[("host", "[::1]:8080"), ("sec-fetch-site", "same-origin")],
            &[("host", "localhost:8080"), ("sec-fetch-site", "none")],
            &[("host", "LOCALHOST")],
            &[("host", "10.1.2.3")],
            &[
                ("host", "127.0.0.1:8080"),
                ("origin", "http://127.0.0.1:8080"),
            ],
            &[("host", "LOCALHOST:80"), ("origin", "http://localhost:80")],
        ] {
            assert_eq!(
                admit(&none, &headers(ok)).map_err(|e| e.code()),
                Ok(()),
                "{ok:?}"
            );
        }
        for refused in [
            &[("host", "127.0.0.1:8080"), ("sec-fetch-site", "cross-site")][..],
            &[("host", "127.0.0.1:8080"), ("sec-fetch-site", "same-site")],
            &[
                ("host", "rebind.example.com:8080"),
                ("sec-fetch-site", "same-origin"),
            ],
            &[("host", "farm.local")],
            &[("host", "bad host")],
            // A browser without Sec-Fetch-Site, from a page elsewhere.
            &[
                ("host", "127.0.0.1:8080"),
                ("origin", "http://evil.example"),
            ],
            &[
                ("host", "127.0.0.1:8080"),
                ("origin", "http://127.0.0.1:9090"),
            ],
            &[("host", "127.0.0.1:8080"), ("origin", "null")],
            &[("origin", "http://127.0.0.1:8080")],
        ] {
            assert_eq!(
                admit(&none, &headers(refused)).map_err(|e| e.code()),
                Err("forbidden"),
                "{refused:?}"
            );
        }
        let token = Some("secret".to_string());
        let cross = headers(&[
            ("host", "farm.example.com"),
            ("sec-fetch-site", "cross-site"),
            ("authorization", "Bearer secret"),
        ]);
        assert_eq!(admit(&token, &cross).map_err(|e| e.code()), Ok(()));
        assert_eq!(
            admit(&token, &headers(&[])).map_err(|e| e.code()),
            Err("unauthorized")
        );
    }
}
