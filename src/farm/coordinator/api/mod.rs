//! The HTTP router and its handlers. Bodies are read and parsed by hand so
//! every rejection, including a malformed or oversized body, is an
//! [`ApiError`] with the JSON error shape.
//!
//! # Layout
//! - this file: the router, its fallbacks, and which token guards which route;
//! - [`auth`]: bearer tokens, compared in constant time;
//! - [`request`]: path ids, bodies (size limits, deadlines, JSON), query
//!   strings, and sized JSON answers;
//! - [`jobs`]: the client's jobs: submit, list, get, cancel, image, events,
//!   and the bundled scenes;
//! - [`worker`]: the worker protocol: register, lease, scene, heartbeat,
//!   results, failure, release, leave;
//! - [`status`]: health, readiness, the OpenAPI document, the worker list
//!   and metrics.

pub mod auth;
pub mod jobs;
pub mod request;
pub mod status;
pub mod worker;

use axum::Router;
use axum::extract::Request;
use axum::http::{StatusCode, header};
use axum::middleware;
use axum::response::Response;
use axum::routing::{MethodRouter, get, post, put};
use tower_http::trace::TraceLayer;

use crate::farm::coordinator::AppState;
use crate::farm::coordinator::error::ApiError;

use auth::{client_auth, worker_auth};
use jobs::{cancel_job, create_job, get_image, get_job, job_events, list_jobs, list_scenes};
use request::{body_deadline, job_body_limit, no_query};
use status::{healthz, list_workers, metrics, openapi_yaml, readyz};
use worker::{
    get_scene, heartbeat, lease, lease_batch, leave, register, release, report_failure,
    submit_result, submit_results,
};

/// What every handler returns.
pub(crate) type ApiResult<T> = Result<T, ApiError>;

/// A route's methods that read no query string (see [`no_query`]); methods
/// added to it afterwards are not covered.
fn bare(m: MethodRouter<AppState>) -> MethodRouter<AppState> {
    m.route_layer(middleware::from_fn(no_query))
}

/// Builds the whole API on `state`. Every `/v1` and `/metrics` route
/// refuses query parameters it does not read (the dashboard's pages and
/// the health probes ignore them, as monitors and browsers may add some).
pub fn router(state: AppState) -> Router {
    // Outside every route: axum's method routers add `Allow` to whatever
    // their routes answer with a method they lack, so a 401 named the
    // methods of a path to a caller without its token.
    Router::new()
        .fallback_service(routes(state))
        .layer(middleware::map_response(allow_only_with_405))
}

/// `Allow` belongs to a 405, which comes only past the token check.
async fn allow_only_with_405(mut res: Response) -> Response {
    if res.status() != StatusCode::METHOD_NOT_ALLOWED {
        res.headers_mut().remove(header::ALLOW);
    }
    res
}

fn routes(state: AppState) -> Router {
    let body_limit = job_body_limit(state.cfg.max_scene_bytes) + (1 << 20);
    // A token guards every method of its paths: their 405 is set before the
    // auth layer wraps them (a route layer left it outside, and the 405
    // told a caller without the token that the route exists). The outer
    // fallback replaces these routers' own, so an unknown path is a 404.
    let client = Router::new()
        .route("/v1/jobs", bare(post(create_job)).get(list_jobs))
        .route("/v1/jobs/{id}", bare(get(get_job).delete(cancel_job)))
        .route("/v1/jobs/{id}/image", get(get_image))
        .route("/v1/jobs/{id}/events", bare(get(job_events)))
        .route("/v1/scenes", bare(get(list_scenes)))
        .route("/v1/workers", bare(get(list_workers)))
        .route("/metrics", bare(get(metrics)))
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), client_auth));
    let worker = Router::new()
        .route("/v1/worker/register", bare(post(register)))
        .route("/v1/worker/lease", bare(post(lease)))
        .route("/v1/worker/leases", bare(post(lease_batch)))
        .route("/v1/worker/results", post(submit_results))
        .route("/v1/worker/scenes/{hash}", bare(get(get_scene)))
        .route("/v1/worker/leases/{id}/heartbeat", post(heartbeat))
        .route("/v1/worker/leases/{id}/result", put(submit_result))
        .route("/v1/worker/leases/{id}/failure", bare(post(report_failure)))
        .route("/v1/worker/leases/{id}", axum::routing::delete(release))
        .route(
            "/v1/worker/workers/{id}",
            bare(axum::routing::delete(leave)),
        )
        .method_not_allowed_fallback(method_not_allowed)
        .layer(middleware::from_fn_with_state(state.clone(), worker_auth));
    Router::new()
        .route("/", get(crate::farm::coordinator::dashboard::index))
        .route("/dashboard/app.js", get(crate::farm::coordinator::dashboard::script))
        .route("/dashboard/app.css", get(crate::farm::coordinator::dashboard::style))
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/v1/openapi.yaml", bare(get(openapi_yaml)))
        .merge(client)
        .merge(worker)
        .fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        // Handlers read bodies themselves, with their own limits.
        .layer(axum::extract::DefaultBodyLimit::max(body_limit))
        .layer(middleware::from_fn_with_state(state.clone(), body_deadline))
        // One span per request: method and path only (never headers, so
        // never a token; never the query).
        .layer(
            TraceLayer::new_for_http().make_span_with(|req: &Request| {
                tracing::info_span!("request", method = %req.method(), path = %req.uri().path())
            }),
        )
        .with_state(state)
}

async fn not_found() -> ApiError {
    ApiError::NotFound("no such endpoint".into())
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}
