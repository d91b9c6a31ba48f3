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

/// The answers every route of a kind can give, wherever a handler's own
/// list leaves them out: 401 and 403 on every route behind a token, and on every
/// route that reads a body, 408 (it did not arrive within the body
/// deadline), 413 (longer than the route takes) and 415 (not the media
/// type the route reads, or in a content coding).
struct CommonRefusals;

impl Modify for CommonRefusals {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::{Ref, RefOr};
        let refer = |name: &str| RefOr::Ref(Ref::from_response_name(name));
        for item in doc.paths.paths.values_mut() {
            let ops = [
                item.get.as_mut(),
                item.put.as_mut(),
                item.post.as_mut(),
                item.delete.as_mut(),
            ];
            for op in ops.into_iter().flatten() {
                let mut add = |code: &str, name: &str| {
                    op.responses
                        .responses
                        .entry(code.to_string())
                        .or_insert_with(|| refer(name));
                };
                let secured = op.security.as_ref().is_some_and(|s| !s.is_empty());
                let reads_body = op.request_body.is_some();
                if secured {
                    add("401", "Unauthorized");
                    add("403", "Foreign");
                }
                if reads_body {
                    add("408", "SlowBody");
                    add("413", "TooLarge");
                    add("415", "UnsupportedMedia");
                }
            }
        }
    }
}

/// The event stream's 200 as OpenAPI 3.1 describes a sequential media type:
/// `schema` is one event (`event` name, `data` text), and `data` is JSON
/// text whose `contentSchema` is a `JobEvent`. utoipa has no
/// `contentSchema`, so it goes in through the schema's extension map.
struct EventStream;

impl Modify for EventStream {
    fn modify(&self, doc: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::extensions::Extensions;
        use utoipa::openapi::schema::{ObjectBuilder, Type};
        use utoipa::openapi::{RefOr, Schema};

        let Some(op) = doc
            .paths
            .paths
            .get_mut("/v1/jobs/{id}/events")
            .and_then(|p| p.get.as_mut())
        else {
            return;
        };
        let Some(RefOr::T(ok)) = op.responses.responses.get_mut("200") else {
            return;
        };
        let Some(content) = ok.content.get_mut("text/event-stream") else {
            return;
        };
        let mut data = ObjectBuilder::new()
            .schema_type(Type::String)
            .content_media_type("application/json")
            .description(Some(
                "The event as JSON: a `JobEvent` whose `type` is the event name",
            ))
            .build();
        let content_schema = serde_json::json!({ "$ref": "#/components/schemas/JobEvent" });
        data.extensions = Some(Extensions::from_iter([("contentSchema", content_schema)]));
        let event = ObjectBuilder::new()
            .schema_type(Type::String)
            .enum_values(Some(["state", "progress", "unit"]))
            .build();
        let one = ObjectBuilder::new()
            .description(Some(
                "One server-sent event. Comment lines (keep-alives) carry no event.",
            ))
            .property("event", event)
            .property("data", data)
            .required("event")
            .required("data")
            .build();
        content.schema = Some(RefOr::T(Schema::Object(one)));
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
        api::status::healthz, api::status::readyz, api::status::openapi_yaml,
        api::jobs::create_job, api::jobs::list_jobs, api::jobs::get_job, api::jobs::cancel_job, api::jobs::get_image,
        api::jobs::job_events, api::jobs::list_scenes, api::status::list_workers, api::status::metrics,
        api::worker::register, api::worker::lease, api::worker::lease_batch, api::worker::get_scene, api::worker::heartbeat,
        api::worker::submit_result, api::worker::submit_results,
        api::worker::report_failure, api::worker::release, api::worker::leave,
    ),
    components(responses(
        api::request::BadQuery, api::request::BadQueryOrId, api::request::Unauthorized, api::request::Foreign,
        api::request::SlowBody, api::request::TooLarge, api::request::UnsupportedMedia,
    ), schemas(
        protocol::SubmitJob, protocol::Job, protocol::JobState, protocol::JobList,
        protocol::Progress, protocol::Timings, protocol::NonFiniteSample, protocol::ErrorBody,
        protocol::Health, protocol::JobEvent, protocol::SampleRange, protocol::RegisterWorker,
        protocol::Registered, protocol::LeaseRequest, protocol::Lease, protocol::HeartbeatReply,
        protocol::ResultStatus, protocol::ResultReply, protocol::FailureReport,
        protocol::LeaseBatchRequest, protocol::LeaseBatch, protocol::BatchItemStatus,
        protocol::BatchItemReply, protocol::ResultBatchReply,
        protocol::JobWorker, protocol::BundledScene, protocol::SceneList, protocol::WorkerState,
        protocol::CurrentUnit, protocol::WorkerView, protocol::WorkerList,
        SettingsOverrides, RenderSettings, IntegratorKind, PortalLight, Rect,
    )),
    modifiers(&Security, &EventStream, &CommonRefusals),
    tags(
        (name = "jobs", description = "Submitting, watching and fetching render jobs; bundled scenes; workers' status"),
        (name = "worker", description = "The worker protocol: register, lease, heartbeat, result, release, leave"),
        (name = "health", description = "Liveness, readiness, Prometheus metrics and this document"),
    )
)]
pub struct ApiDoc;

/// The document as YAML.
pub fn yaml() -> Result<String, String> {
    ApiDoc::openapi().to_yaml().map_err(|e| e.to_string())
}
