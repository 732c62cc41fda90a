//! The Open Inference Protocol v2 (KServe v2 / Triton / MLServer) over REST, beside `/v1`.
//!
//! A registered checkpoint is a model named by its id (version `1`, checkpoints being
//! immutable; the site to predict at is the `site_id` parameter); `site-{id}` is the site's
//! routed model (unversioned: routing picks the checkpoint per horizon, as `/v1/predict` does;
//! version `<checkpoint id>`: that checkpoint at this site). An infer request's tensors are
//! decoded into a [`PredictRequest`](crate::serve::predict::PredictRequest) and served by the same
//! core as `/v1/predict` ([`crate::serve::Core::predict`]); the answer's samples come back as tensors.
//! Errors are the protocol's `{"error": "<field>: <message>"}`: bad input 400, unknown model
//! 404.
//! gRPC's `ModelInfer` ([`super::grpc`]) is decoded into the same [`InferenceRequest`] and served
//! by `infer_request`.
//!
//! Tensor layout (T targets, H history steps, N samples, S context steps, G signal groups, F
//! observed future steps; 10 Hz; site frame, metres):
//!
//! | input | datatype | shape | |
//! | --- | --- | --- | --- |
//! | `history_m` | FP32 | `[T, H, 2]` | required: x, y of each target, oldest first, step k at `t0_s + 0.1 k` |
//! | `heading_rad` | FP32 | `[T, H]` | optional heading hints |
//! | `target_class` | BYTES | `[T]` | optional vehicle classes (default `car`) |
//! | `observed_future_m` | FP32 | `[T, F, 2]` | optional observed future after the history |
//! | `context_m` | FP32 | `[N, S, 2]` | optional neighbours, step k at `t0_s + 0.1 k` |
//! | `context_valid` | BOOL | `[N, S]` | optional: which context steps were observed (default all) |
//! | `context_class` | BYTES | `[N]` | optional context classes (default `car`) |
//! | `signal_groups` | BYTES | `[G]` | optional signal group ids (with `signal_states`) |
//! | `signal_states` | BYTES | `[G, S]` | the controller's raw state per step; `""` = unknown |
//!
//! | output | datatype | shape |
//! | --- | --- | --- |
//! | `trajectories_m` | FP32 | `[T, N, horizon_steps, 2]` |
//! | `headings_rad` | FP32 | `[T, N, horizon_steps]` |
//! | `log_likelihood_nats` | FP32 | `[T, N]` |
//! | `observed_future_nll_nats` | FP32 | `[T]` (only with `observed_future_m`) |

mod error;
mod tensors;
mod wire;

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{DefaultBodyLimit, Path, Request, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};

use super::AppState;
use super::error::{ApiError, JsonBody};
use super::routes::{self, PREDICT_BODY_LIMIT};
use crate::registry::{CheckpointRecord, Regime, SiteRecord, SiteStatus};
use crate::serve::Serving;
use tensors::{decode, encode};

pub use error::{OipError, OipErrorBody};
pub use wire::{
    InferParameters, InferResponseParameters, InferenceRequest, InferenceResponse, MetadataTensor, ModelMetadata, ModelReady, RequestInput,
    RequestOutput, ResponseOutput, ServerLive, ServerMetadata, ServerReady,
};

/// The prefix of a site's routed model name.
pub const SITE_MODEL_PREFIX: &str = "site-";
/// The only version of a checkpoint model (checkpoints are immutable).
pub const CHECKPOINT_VERSION: &str = "1";
/// Samples per target when the request does not say.
pub const DEFAULT_SAMPLES: u32 = 6;
/// Generated steps when the request does not say (2 s).
pub const DEFAULT_HORIZON_STEPS: u32 = 20;

type OipResult<T> = Result<T, OipError>;
type St = State<Arc<AppState>>;

/// The `/v2` routes.
pub fn routes() -> Router<Arc<AppState>> {
    Router::new()
        .route("/v2", get(server_metadata))
        .route("/v2/health/live", get(server_live))
        .route("/v2/health/ready", get(server_ready))
        .route("/v2/models/{name}", get(model_metadata))
        .route("/v2/models/{name}/versions/{version}", get(model_version_metadata))
        .route("/v2/models/{name}/ready", get(model_ready))
        .route("/v2/models/{name}/versions/{version}/ready", get(model_version_ready))
        .route("/v2/models/{name}/infer", post(infer).layer(DefaultBodyLimit::max(PREDICT_BODY_LIMIT)))
        .route("/v2/models/{name}/versions/{version}/infer", post(infer_version).layer(DefaultBodyLimit::max(PREDICT_BODY_LIMIT)))
}

// ---------------------------------------------------------------------- health and metadata

/// Liveness.
#[utoipa::path(get, path = "/v2/health/live", tag = "open inference", responses((status = 200, body = ServerLive)))]
pub async fn server_live() -> Json<ServerLive> {
    Json(ServerLive { live: true })
}

/// Readiness: as `/ready` (the registry answers, a model is loaded); 503 when not ready.
#[utoipa::path(get, path = "/v2/health/ready", tag = "open inference", responses((status = 200, body = ServerReady), (status = 503, body = ServerReady)))]
pub async fn server_ready(State(state): St) -> Response {
    let ready = routes::readiness(&state).await.ready;
    let status = if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(ServerReady { ready })).into_response()
}

/// The server's name, version and extensions.
#[utoipa::path(get, path = "/v2", tag = "open inference", responses((status = 200, body = ServerMetadata)))]
pub async fn server_metadata() -> Json<ServerMetadata> {
    Json(ServerMetadata { name: "phaseshift", version: env!("CARGO_PKG_VERSION"), extensions: Vec::new() })
}

fn tensor(name: &'static str, datatype: &'static str, shape: &[i64]) -> MetadataTensor {
    MetadataTensor { name, datatype, shape: shape.to_vec() }
}

/// The signature every model shares.
fn signature() -> (Vec<MetadataTensor>, Vec<MetadataTensor>) {
    let inputs = vec![
        tensor("history_m", "FP32", &[-1, -1, 2]),
        tensor("heading_rad", "FP32", &[-1, -1]),
        tensor("target_class", "BYTES", &[-1]),
        tensor("observed_future_m", "FP32", &[-1, -1, 2]),
        tensor("context_m", "FP32", &[-1, -1, 2]),
        tensor("context_valid", "BOOL", &[-1, -1]),
        tensor("context_class", "BYTES", &[-1]),
        tensor("signal_groups", "BYTES", &[-1]),
        tensor("signal_states", "BYTES", &[-1, -1]),
    ];
    let outputs = vec![
        tensor("trajectories_m", "FP32", &[-1, -1, -1, 2]),
        tensor("headings_rad", "FP32", &[-1, -1, -1]),
        tensor("log_likelihood_nats", "FP32", &[-1, -1]),
        tensor("observed_future_nll_nats", "FP32", &[-1]),
    ];
    (inputs, outputs)
}

/// What a model name and version resolve to.
enum Model {
    /// `site-{id}`, routed or pinned to a checkpoint.
    Site(SiteRecord, Option<CheckpointRecord>),
    /// A checkpoint by id.
    Checkpoint(CheckpointRecord),
}

/// Resolves `name` (and `version`): 404 naming `model` or `version` when unknown.
async fn resolve(state: &AppState, name: &str, version: Option<&str>) -> OipResult<Model> {
    if let Some(site_id) = name.strip_prefix(SITE_MODEL_PREFIX) {
        let site = state.registry.site(site_id).await.map_err(ApiError::from)?;
        let site = site.ok_or_else(|| OipError::not_found("model", format!("no model {name:?} (no site {site_id:?})")))?;
        let pinned = match version {
            None => None,
            Some(v) => Some(state.registry.checkpoint(v).await.map_err(ApiError::from)?.ok_or_else(|| {
                OipError::not_found("version", format!("model {name:?} has no version {v:?} (no checkpoint of that id)"))
            })?),
        };
        return Ok(Model::Site(site, pinned));
    }
    let checkpoint = state.registry.checkpoint(name).await.map_err(ApiError::from)?;
    let checkpoint =
        checkpoint.ok_or_else(|| OipError::not_found("model", format!("no model {name:?} (neither a checkpoint nor site-{{id}})")))?;
    if let Some(v) = version.filter(|v| *v != CHECKPOINT_VERSION) {
        return Err(OipError::not_found("version", format!("model {name:?} has only version {CHECKPOINT_VERSION:?}, not {v:?}")));
    }
    Ok(Model::Checkpoint(checkpoint))
}

/// A model's metadata (REST and gRPC): its versions and the shared signature.
pub(super) async fn metadata(state: &AppState, name: String, version: Option<String>) -> OipResult<ModelMetadata> {
    let versions = match resolve(state, &name, version.as_deref()).await? {
        Model::Site(..) => state.registry.checkpoints().await.map_err(ApiError::from)?.into_iter().map(|c| c.id).collect(),
        Model::Checkpoint(_) => vec![CHECKPOINT_VERSION.to_string()],
    };
    let (inputs, outputs) = signature();
    Ok(ModelMetadata { name, versions, platform: "phaseshift", inputs, outputs })
}

/// A model's metadata: its versions and tensor signature.
#[utoipa::path(get, path = "/v2/models/{name}", tag = "open inference",
    params(("name" = String, Path, description = "A checkpoint id, or `site-{id}` for a site's routed model")),
    responses((status = 200, body = ModelMetadata), (status = 404, body = OipErrorBody), (status = 503, body = OipErrorBody)))]
pub async fn model_metadata(State(state): St, Path(name): Path<String>) -> OipResult<Json<ModelMetadata>> {
    metadata(&state, name, None).await.map(Json)
}

/// A model version's metadata.
#[utoipa::path(get, path = "/v2/models/{name}/versions/{version}", tag = "open inference",
    params(("name" = String, Path, description = "A checkpoint id, or `site-{id}`"),
        ("version" = String, Path, description = "`1` for a checkpoint; a checkpoint id for a site model")),
    responses((status = 200, body = ModelMetadata), (status = 404, body = OipErrorBody), (status = 503, body = OipErrorBody)))]
pub async fn model_version_metadata(State(state): St, Path((name, version)): Path<(String, String)>) -> OipResult<Json<ModelMetadata>> {
    metadata(&state, name, Some(version)).await.map(Json)
}

/// Whether a model can serve now (REST and gRPC): 404 when it is unknown.
pub(super) async fn model_is_ready(state: &AppState, name: &str, version: Option<&str>) -> OipResult<bool> {
    let (site_ready, checkpoint) = match resolve(state, name, version).await? {
        Model::Site(site, pinned) => (site.status == SiteStatus::Ready, pinned),
        Model::Checkpoint(c) => (true, Some(c)),
    };
    let ready = site_ready
        && match checkpoint {
            Some(c) => c.regime == Regime::Physics || state.core.batcher(&c).await.is_ok(),
            None => true,
        };
    Ok(ready)
}

async fn readiness_of(state: &AppState, name: String, version: Option<String>) -> OipResult<Response> {
    let ready = model_is_ready(state, &name, version.as_deref()).await?;
    let status = if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    Ok((status, Json(ModelReady { name, ready })).into_response())
}

/// Whether a model can serve: a site model once its geometry is ready, a checkpoint once its
/// weights load (loading them); 503 when not.
#[utoipa::path(get, path = "/v2/models/{name}/ready", tag = "open inference",
    params(("name" = String, Path, description = "A checkpoint id, or `site-{id}`")),
    responses((status = 200, body = ModelReady), (status = 404, body = OipErrorBody), (status = 503, body = ModelReady)))]
pub async fn model_ready(State(state): St, Path(name): Path<String>) -> OipResult<Response> {
    readiness_of(&state, name, None).await
}

/// Whether a model version can serve.
#[utoipa::path(get, path = "/v2/models/{name}/versions/{version}/ready", tag = "open inference",
    params(("name" = String, Path, description = "A checkpoint id, or `site-{id}`"),
        ("version" = String, Path, description = "`1` for a checkpoint; a checkpoint id for a site model")),
    responses((status = 200, body = ModelReady), (status = 404, body = OipErrorBody), (status = 503, body = ModelReady)))]
pub async fn model_version_ready(State(state): St, Path((name, version)): Path<(String, String)>) -> OipResult<Response> {
    readiness_of(&state, name, Some(version)).await
}

// ---------------------------------------------------------------------- infer

const OUTPUTS: [&str; 4] = ["trajectories_m", "headings_rad", "log_likelihood_nats", "observed_future_nll_nats"];

/// Runs inference on a model.
#[utoipa::path(post, path = "/v2/models/{name}/infer", tag = "open inference", request_body = InferenceRequest,
    params(("name" = String, Path, description = "A checkpoint id, or `site-{id}` for a site's routed model")),
    responses((status = 200, body = InferenceResponse), (status = 400, body = OipErrorBody), (status = 404, body = OipErrorBody),
        (status = 409, body = OipErrorBody), (status = 413, body = OipErrorBody), (status = 415, body = OipErrorBody),
        (status = 503, body = OipErrorBody, description = "queue full, deadline passed, model or registry unavailable; see Retry-After")))]
pub async fn infer(State(state): St, Path(name): Path<String>, req: Request) -> OipResult<Json<InferenceResponse>> {
    run_infer(&state, name, None, req).await
}

/// Runs inference on a model version.
#[utoipa::path(post, path = "/v2/models/{name}/versions/{version}/infer", tag = "open inference", request_body = InferenceRequest,
    params(("name" = String, Path, description = "A checkpoint id, or `site-{id}`"),
        ("version" = String, Path, description = "`1` for a checkpoint; a checkpoint id for a site model")),
    responses((status = 200, body = InferenceResponse), (status = 400, body = OipErrorBody), (status = 404, body = OipErrorBody),
        (status = 409, body = OipErrorBody), (status = 413, body = OipErrorBody), (status = 415, body = OipErrorBody),
        (status = 503, body = OipErrorBody, description = "queue full, deadline passed, model or registry unavailable; see Retry-After")))]
pub async fn infer_version(
    State(state): St,
    Path((name, version)): Path<(String, String)>,
    req: Request,
) -> OipResult<Json<InferenceResponse>> {
    run_infer(&state, name, Some(version), req).await
}

async fn run_infer(state: &Arc<AppState>, name: String, version: Option<String>, req: Request) -> OipResult<Json<InferenceResponse>> {
    let deadline = Instant::now() + state.predict_deadline;
    // The model first: an unknown one is 404 whatever the body.
    let model = resolve(state, &name, version.as_deref()).await?;
    let JsonBody(body) = <JsonBody<InferenceRequest> as axum::extract::FromRequest<Arc<AppState>>>::from_request(req, state).await?;
    infer_resolved(state, model, name, version, body, deadline).await.map(Json)
}

/// Runs an infer request decoded from another protocol (gRPC's `ModelInfer`) on model `name`.
pub(super) async fn infer_request(
    state: &AppState,
    name: String,
    version: Option<String>,
    body: InferenceRequest,
) -> OipResult<InferenceResponse> {
    let deadline = Instant::now() + state.predict_deadline;
    let model = resolve(state, &name, version.as_deref()).await?;
    infer_resolved(state, model, name, version, body, deadline).await
}

/// Runs `body` on the resolved `model` before `deadline`: decodes the tensors, predicts on the
/// shared core, encodes the samples.
async fn infer_resolved(
    state: &AppState,
    model: Model,
    name: String,
    version: Option<String>,
    body: InferenceRequest,
    deadline: Instant,
) -> OipResult<InferenceResponse> {
    let (site_id, serving) = match model {
        Model::Site(site, pinned) => {
            if let Some(given) = body.parameters.site_id.as_deref().filter(|s| *s != site.id) {
                return Err(OipError::bad("parameters.site_id", format!("{given:?} differs from the model's site {:?}", site.id)));
            }
            (site.id, pinned.map_or(Serving::Routed, Serving::Named))
        }
        Model::Checkpoint(c) => {
            let site_id = body
                .parameters
                .site_id
                .clone()
                .ok_or_else(|| OipError::bad("parameters.site_id", "a checkpoint model needs the site to predict at"))?;
            (site_id, Serving::Named(c))
        }
    };
    let wanted = requested_outputs(body.outputs.as_deref())?;
    let decoded = decode(&body)?;
    if wanted.contains(&"observed_future_nll_nats") && !decoded.has_future && body.outputs.is_some() {
        let i = body.outputs.iter().flatten().position(|o| o.name == "observed_future_nll_nats").unwrap_or(0);
        return Err(OipError::bad(format!("outputs[{i}].name"), "observed_future_nll_nats needs the input observed_future_m"));
    }
    let site = state.registry.ready_site(&site_id, "site_id").await.map_err(ApiError::from)?;
    let request = decoded.into_request(site_id, &body.parameters);
    let answer = state.core.predict(site, request, serving, deadline).await.map_err(ApiError::from)?;
    let outputs = encode(&answer, &wanted);
    let warnings = (!answer.warnings.is_empty())
        .then(|| answer.warnings.iter().map(|w| format!("{}: {}", w.track_id, w.message)).collect::<Vec<_>>().join("; "));
    Ok(InferenceResponse {
        model_name: name,
        model_version: version,
        id: body.id,
        parameters: InferResponseParameters {
            site_id: answer.site_id,
            checkpoint_id: answer.served_by.checkpoint_id,
            regime: answer.served_by.regime,
            routed_horizon_steps: answer.served_by.routed_horizon_steps,
            reason: answer.served_by.reason,
            seed: answer.seed,
            warnings,
        },
        outputs,
    })
}

/// The outputs to return, in the protocol's order of the request (all by default).
fn requested_outputs(outputs: Option<&[RequestOutput]>) -> OipResult<Vec<&'static str>> {
    let Some(outputs) = outputs else { return Ok(OUTPUTS.to_vec()) };
    let mut wanted = Vec::new();
    for (i, o) in outputs.iter().enumerate() {
        let name = OUTPUTS.iter().find(|n| **n == o.name).ok_or_else(|| {
            OipError::bad(format!("outputs[{i}].name"), format!("unknown output {:?}; the outputs are {}", o.name, OUTPUTS.join(", ")))
        })?;
        if wanted.contains(name) {
            return Err(OipError::bad(format!("outputs[{i}].name"), format!("{name} is asked for twice")));
        }
        wanted.push(*name);
    }
    Ok(wanted)
}
