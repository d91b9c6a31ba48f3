//! The OpenAPI 3 document, generated from the handlers' annotations. The
//! checked-in `api/openapi.yaml` must equal [`yaml`] (a test checks it; run
//! that test with `PORTALFARM_REGENERATE_OPENAPI=1` to rewrite the file).

use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

use super::api;
use crate::farm::protocol;
use crate::render::{IntegratorKind, PortalLight, Rect, RenderSettings, SettingsOverrides};

struct Security;

impl Modify for Security {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        let bearer = || {
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "Required when the server was started with a token; always off-loopback.",
                    ))
                    .build(),
            )
        };
        let c = doc.components.get_or_insert_with(Default::default);
        c.add_security_scheme("client_token", bearer());
        c.add_security_scheme("worker_token", bearer());
    }
}

#[derive(OpenApi)]
#[openapi(
    info(
        title = "portalfarm",
        description = "A distributed tile render farm for scenes with viewing portals. \
Clients submit jobs and fetch images (tag `jobs`); workers lease work units, render them \
and send binary results (tag `worker`). Errors are JSON `{error, detail, line?}`. \
The web dashboard is served at `/` (not part of this document).",
        version = "1"
    ),
    paths(
        api::healthz, api::readyz, api::openapi_yaml,
        api::create_job, api::list_jobs, api::get_job, api::cancel_job, api::get_image,
        api::job_events, api::list_scenes, api::list_workers, api::metrics,
        api::register, api::lease, api::get_scene, api::heartbeat, api::submit_result,
        api::report_failure, api::release,
    ),
    components(schemas(
        protocol::SubmitJob, protocol::Job, protocol::JobState, protocol::JobList,
        protocol::Progress, protocol::Timings, protocol::NonFiniteSample, protocol::ErrorBody,
        protocol::Health, protocol::JobEvent, protocol::SampleRange, protocol::RegisterWorker,
        protocol::Registered, protocol::LeaseRequest, protocol::Lease, protocol::HeartbeatReply,
        protocol::ResultStatus, protocol::ResultReply, protocol::FailureReport,
        protocol::JobWorker, protocol::BundledScene, protocol::SceneList, protocol::WorkerState,
        protocol::CurrentUnit, protocol::WorkerView, protocol::WorkerList,
        SettingsOverrides, RenderSettings, IntegratorKind, PortalLight, Rect,
    )),
    modifiers(&Security),
    tags(
        (name = "jobs", description = "Submitting, watching and fetching render jobs; bundled scenes; workers' status"),
        (name = "worker", description = "The worker protocol: register, lease, heartbeat, result, release"),
        (name = "health", description = "Liveness, readiness, Prometheus metrics and this document"),
    )
)]
pub struct ApiDoc;

/// The document as YAML.
pub fn yaml() -> Result<String, String> {
    ApiDoc::openapi().to_yaml().map_err(|e| e.to_string())
}
