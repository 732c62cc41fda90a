//! The OpenAPI document (utoipa) served at `/openapi.json`, printed by `phaseshift openapi` and
//! committed as `openapi/openapi.json`, and the swagger UI at `/docs` (vendored assets: nothing
//! is downloaded at build or run time).

use std::sync::Arc;

use axum::Router;
use utoipa::openapi::security::{ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};
use utoipa_swagger_ui::SwaggerUi;

use super::AppState;
use super::{oip, routes, stream};
use crate::serve::stream as serve_stream;

struct Security;

impl Modify for Security {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme("api_key", SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()));
        components.add_security_scheme("api_key_header", SecurityScheme::ApiKey(ApiKey::Header(ApiKeyValue::new("X-API-Key"))));
    }
}

/// Closes every variant of `JobSubmission` (`additionalProperties: false`), as the handler
/// refuses unknown members; utoipa does not carry `deny_unknown_fields` into enum variants.
struct ClosedJobVariants;

impl Modify for ClosedJobVariants {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::RefOr;
        use utoipa::openapi::schema::{AdditionalProperties, Schema};
        let Some(components) = openapi.components.as_mut() else { return };
        if let Some(RefOr::T(Schema::OneOf(one_of))) = components.schemas.get_mut("JobSubmission") {
            for item in &mut one_of.items {
                if let RefOr::T(Schema::Object(object)) = item {
                    object.additional_properties = Some(Box::new(AdditionalProperties::FreeForm(false)));
                }
            }
        }
    }
}

/// Gives every response without a description (OpenAPI requires one) what its status means
/// on this service.
struct DescribedResponses;

/// What a status means on this service, for responses that do not say more.
fn status_meaning(status: &str) -> &'static str {
    match status {
        "200" => "Success",
        "201" => "Created",
        "202" => "Accepted: queued as a job",
        "400" => "Malformed JSON, or on /v2 any bad input; the offending field is named",
        "401" => "No API key (Authorization: Bearer <key> or X-API-Key)",
        "403" => "The API key is not accepted",
        "404" => "Unknown id, model or path",
        "409" => "Conflicts with the resource's state",
        "413" => "Body over the route's limit",
        "415" => "Body is not application/json",
        "422" => "A field out of range or otherwise invalid, named in `field`",
        "503" => "Not ready, overloaded or the registry does not answer; see Retry-After",
        _ => "See the operation's description",
    }
}

impl Modify for DescribedResponses {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::RefOr;
        for item in openapi.paths.paths.values_mut() {
            let operations = [
                &mut item.get,
                &mut item.put,
                &mut item.post,
                &mut item.delete,
                &mut item.options,
                &mut item.head,
                &mut item.patch,
                &mut item.trace,
            ];
            for operation in operations.into_iter().flatten() {
                for (status, response) in operation.responses.responses.iter_mut() {
                    if let RefOr::T(response) = response
                        && response.description.is_empty()
                    {
                        response.description = status_meaning(status).to_string();
                    }
                }
            }
        }
    }
}

/// The service's OpenAPI document.
#[derive(OpenApi)]
#[openapi(
    info(title = "PhaseShift", description = "Trajectory prediction at signalized intersections: sites, predictions, checkpoints, per-site routing, jobs; the Open Inference Protocol v2 under /v2."),
    paths(
        routes::health, routes::ready, routes::metrics_text,
        routes::register_site, routes::list_sites, routes::get_site, routes::add_site_tracks, routes::get_routing, routes::get_recording,
        routes::predict_route, routes::post_outcome, routes::get_outcome, routes::list_checkpoints, routes::get_checkpoint,
        routes::submit_job, routes::list_jobs, routes::get_job, routes::cancel_job, routes::cancel_job_deprecated,
        stream::post_live, stream::stream,
        oip::server_live, oip::server_ready, oip::server_metadata, oip::model_metadata, oip::model_version_metadata,
        oip::model_ready, oip::model_version_ready, oip::infer, oip::infer_version,
    ),
    components(schemas(serve_stream::Subscribed, serve_stream::LiveUpdate, serve_stream::LiveWaiting, serve_stream::LiveError, serve_stream::Dropped)),
    modifiers(&Security, &ClosedJobVariants, &DescribedResponses),
    tags(
        (name = "predict", description = "Sampled futures with likelihoods"),
        (name = "sites", description = "Intersections and their routing"),
        (name = "checkpoints", description = "Registered model checkpoints"),
        (name = "jobs", description = "Background work"),
        (name = "streaming", description = "Live observations in, server-sent prediction updates out"),
        (name = "operations", description = "Health, readiness, metrics"),
        (name = "open inference", description = "The Open Inference Protocol v2 (KServe v2) over REST: checkpoints and `site-{id}` as models"),
    )
)]
pub struct ApiDoc;

/// The document as pretty JSON with a trailing newline (what `phaseshift openapi` prints).
pub fn spec_json() -> String {
    let mut s = ApiDoc::openapi().to_pretty_json().expect("the OpenAPI document serialises");
    s.push('\n');
    s
}

/// `/openapi.json` and the docs page at `/docs`.
pub fn docs() -> Router<Arc<AppState>> {
    SwaggerUi::new("/docs").url("/openapi.json", ApiDoc::openapi()).into()
}
