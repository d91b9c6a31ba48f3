//! Health, readiness, the OpenAPI document, the worker list and the
//! Prometheus metrics.

use std::time::Instant;

use axum::extract::State;
use axum::http::header;
use axum::response::{IntoResponse, Response};

use super::ApiResult;
use crate::farm::coordinator::AppState;
use crate::farm::coordinator::error::ApiError;
use crate::farm::metrics::Gauges;
use crate::farm::protocol::{Health, WorkerList, WorkerState};

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "health",
    responses((status = 200, description = "The process is up", body = Health)))]
pub async fn healthz() -> axum::Json<Health> {
    axum::Json(Health {
        status: "ok".into(),
    })
}

/// Readiness: the database is usable.
#[utoipa::path(get, path = "/readyz", tag = "health",
    responses((status = 200, description = "Ready", body = Health),
              (status = 503, description = "The database is not usable", body = crate::farm::protocol::ErrorBody)))]
pub async fn readyz(State(s): State<AppState>) -> ApiResult<axum::Json<Health>> {
    let s2 = s.clone();
    tokio::task::spawn_blocking(move || s2.store.ping())
        .await
        .map_err(|e| ApiError::Unavailable(e.to_string()))?
        .map_err(|e| ApiError::Unavailable(e.to_string()))?;
    Ok(axum::Json(Health {
        status: "ready".into(),
    }))
}

/// This API's OpenAPI document.
#[utoipa::path(get, path = "/v1/openapi.yaml", tag = "health",
    responses((status = 400, response = super::request::BadQuery),
              (status = 200, description = "OpenAPI 3.1 document (a YAML mapping)", content_type = "application/yaml", body = Object)))]
pub async fn openapi_yaml() -> Response {
    match crate::farm::coordinator::openapi::yaml() {
        Ok(y) => ([(header::CONTENT_TYPE, "application/yaml")], y).into_response(),
        Err(e) => ApiError::Unavailable(e).into_response(),
    }
}

/// The workers seen in the last hour (since the coordinator started): state, current units, throughput.
#[utoipa::path(get, path = "/v1/workers", tag = "jobs",
    responses((status = 400, response = super::request::BadQuery),
              (status = 200, body = WorkerList)),
    security(("client_token" = [])))]
pub async fn list_workers(State(s): State<AppState>) -> axum::Json<WorkerList> {
    let workers = s
        .sched()
        .worker_views(Instant::now(), s.cfg.offline_after());
    axum::Json(WorkerList { workers })
}

/// Prometheus metrics (text format 0.0.4). Protected by the client
/// (operator) token.
#[utoipa::path(get, path = "/metrics", tag = "health",
    responses((status = 400, response = super::request::BadQuery),
              (status = 200, description = "Prometheus text exposition", content_type = "text/plain", body = String)),
    security(("client_token" = [])))]
pub async fn metrics(State(s): State<AppState>) -> Response {
    let gauges = {
        let sc = s.sched();
        let views = sc.worker_views(Instant::now(), s.cfg.offline_after());
        let mut counts = [0u64; WorkerState::ALL.len()];
        for w in &views {
            if let Some(i) = WorkerState::ALL.iter().position(|&st| st == w.state) {
                counts[i] += 1;
            }
        }
        let workers = WorkerState::ALL
            .into_iter()
            .zip(counts)
            .map(|(st, n)| (st.name(), n))
            .collect();
        Gauges {
            jobs: sc.job_counts(),
            workers,
            live_leases: sc.live_leases() as u64,
            parked_polls: sc.parked_polls(),
            disk_full: s.store.disk_full(),
        }
    };
    let s2 = s.clone();
    let db_ok = tokio::task::spawn_blocking(move || s2.store.ping().is_ok())
        .await
        .unwrap_or(false);
    let text = s.metrics.render(&gauges, db_ok, &s.store.db_write);
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        text,
    )
        .into_response()
}
