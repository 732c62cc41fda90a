//! The Open Inference Protocol v2 (KServe v2 / Triton / MLServer) over REST, beside `/v1`.
//!
//! A registered checkpoint is a model named by its id (version `1`, checkpoints being
//! immutable; the site to predict at is the `site_id` parameter); `site-{id}` is the site's
//! routed model (unversioned: routing picks the checkpoint per horizon, as `/v1/predict` does;
//! version `<checkpoint id>`: that checkpoint at this site). An infer request's tensors are
//! decoded into a [`PredictRequest`] and served by the same core as `/v1/predict`
//! ([`routes::predict_at`]); the answer's samples come back as tensors. Errors are the
//! protocol's `{"error": "<field>: <message>"}`: bad input 400, unknown model 404.
//! gRPC's `ModelInfer` ([`super::grpc`]) is decoded into the same [`InferenceRequest`] and served
//! by `infer_request`.
//!
//! Tensor layout (T targets, H history steps, N samples, S context steps, G signal groups, F
//! observed future steps; 10 Hz; site frame, metres):
//!
//! | input | datatype | shape | |
//! | --- | --- | --- | --- |
//! | `history_m` | FP32 | [T, H, 2] | required: x, y of each target, oldest first, step k at `t0_s + 0.1 k` |
//! | `heading_rad` | FP32 | [T, H] | optional heading hints |
//! | `target_class` | BYTES | [T] | optional vehicle classes (default `car`) |
//! | `observed_future_m` | FP32 | [T, F, 2] | optional observed future after the history |
//! | `context_m` | FP32 | [N, S, 2] | optional neighbours, step k at `t0_s + 0.1 k` |
//! | `context_valid` | BOOL | [N, S] | optional: which context steps were observed (default all) |
//! | `context_class` | BYTES | [N] | optional context classes (default `car`) |
//! | `signal_groups` | BYTES | [G] | optional signal group ids (with `signal_states`) |
//! | `signal_states` | BYTES | [G, S] | the controller's raw state per step; `""` = unknown |
//!
//! | output | datatype | shape |
//! | --- | --- | --- |
//! | `trajectories_m` | FP32 | [T, N, horizon_steps, 2] |
//! | `headings_rad` | FP32 | [T, N, horizon_steps] |
//! | `log_likelihood_nats` | FP32 | [T, N] |
//! | `observed_future_nll_nats` | FP32 | [T] (only with `observed_future_m`) |

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use axum::extract::{DefaultBodyLimit, Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use super::AppState;
use super::error::{ApiError, JsonBody};
use super::routes::{self, PREDICT_BODY_LIMIT};
use crate::data::{AgentClass, DT_S, Sample, SignalChange, SignalLog, Track};
use crate::registry::{CheckpointRecord, Regime, SiteRecord, SiteStatus};
use crate::serve::Serving;
use crate::serve::predict::{self, ContextInput, PredictRequest, TargetInput};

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

// ---------------------------------------------------------------------- errors

/// The protocol's error body.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct OipErrorBody {
    /// What went wrong, starting with the offending field's path when one is to blame
    /// (`inputs[0].shape: ...`, `parameters.samples: ...`).
    pub error: String,
}

/// An OIP error answer: the status and the message (field first).
#[derive(Debug, Clone)]
pub struct OipError {
    /// HTTP status.
    pub status: StatusCode,
    /// `<field>: <message>` or the message alone.
    pub message: String,
    /// Seconds for a `Retry-After` header.
    pub retry_after_s: Option<u32>,
}

impl OipError {
    /// 400 naming `field`.
    pub fn bad(field: impl std::fmt::Display, message: impl std::fmt::Display) -> Self {
        OipError { status: StatusCode::BAD_REQUEST, message: format!("{field}: {message}"), retry_after_s: None }
    }

    /// 404 naming `field`.
    fn not_found(field: &str, message: impl std::fmt::Display) -> Self {
        OipError { status: StatusCode::NOT_FOUND, message: format!("{field}: {message}"), retry_after_s: None }
    }
}

impl From<ApiError> for OipError {
    /// The service's error as the protocol's: a field out of range (422) is the protocol's bad
    /// input (400); every other status is kept, with `Retry-After`.
    fn from(e: ApiError) -> Self {
        let status = if e.status == StatusCode::UNPROCESSABLE_ENTITY { StatusCode::BAD_REQUEST } else { e.status };
        let message = match e.field {
            Some(f) => format!("{}: {}", tensor_field(&f), e.message),
            None => e.message,
        };
        OipError { status, message, retry_after_s: e.retry_after_s }
    }
}

impl IntoResponse for OipError {
    fn into_response(self) -> Response {
        let mut response = (self.status, Json(OipErrorBody { error: self.message })).into_response();
        if let Some(s) = self.retry_after_s {
            response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        response
    }
}

/// The tensor or parameter behind a field path of the prediction core's request (which this
/// module builds from the tensors): `targets[1].history[4].x_m` is `history_m[1][4]`.
fn tensor_field(core: &str) -> String {
    let index = |s: &str| -> Option<(usize, String)> {
        let rest = s.strip_prefix('[')?;
        let (n, tail) = rest.split_once(']')?;
        Some((n.parse().ok()?, tail.to_string()))
    };
    if let Some(rest) = core.strip_prefix("targets")
        && let Some((j, tail)) = index(rest)
    {
        if tail.ends_with(".t_s") {
            return "parameters.t0_s".into();
        }
        let (tensor, tail) = match tail.strip_prefix(".history") {
            Some(t) if t.ends_with(".heading_rad") => ("heading_rad", t.trim_end_matches(".heading_rad").to_string()),
            Some(t) => ("history_m", t.to_string()),
            None => match tail.strip_prefix(".observed_future") {
                Some(t) => ("observed_future_m", t.to_string()),
                None if tail == ".class" => ("target_class", String::new()),
                None => ("history_m", String::new()),
            },
        };
        let step = index(&tail).map(|(k, _)| format!("[{k}]")).unwrap_or_default();
        return format!("{tensor}[{j}]{step}");
    }
    if let Some(rest) = core.strip_prefix("context.tracks") {
        return match index(rest) {
            Some((n, _)) => format!("context_m[{n}]"),
            None => "context_m".into(),
        };
    }
    if let Some(rest) = core.strip_prefix("context.signals") {
        return match index(rest) {
            Some((g, _)) => format!("signal_states[{g}]"),
            None => "signal_states".into(),
        };
    }
    match core {
        "horizon_steps" | "samples" | "seed" => format!("parameters.{core}"),
        "targets" => "history_m".into(),
        "site_id" => "parameters.site_id".into(),
        "context" => "context_m".into(),
        other => other.to_string(),
    }
}

// ---------------------------------------------------------------------- health and metadata

/// `GET /v2/health/live`'s answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ServerLive {
    /// Always true while the process answers.
    pub live: bool,
}

/// A readiness answer (`/v2/health/ready`).
#[derive(Debug, Serialize, ToSchema)]
pub struct ServerReady {
    /// Whether predictions can be served.
    pub ready: bool,
}

/// A model's readiness (`/v2/models/{name}[/versions/{version}]/ready`).
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelReady {
    /// The model.
    pub name: String,
    /// Whether it can serve now.
    pub ready: bool,
}

/// `GET /v2`'s answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct ServerMetadata {
    /// `phaseshift`.
    pub name: &'static str,
    /// The crate version that is serving.
    pub version: &'static str,
    /// Protocol extensions supported (none).
    pub extensions: Vec<String>,
}

/// One tensor of a model's signature; `-1` is a variable dimension.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct MetadataTensor {
    /// Tensor name.
    pub name: &'static str,
    /// Element type (`FP32`, `BOOL`, `BYTES`).
    pub datatype: &'static str,
    /// Shape, `-1` where variable.
    pub shape: Vec<i64>,
}

/// A model's metadata.
#[derive(Debug, Serialize, ToSchema)]
pub struct ModelMetadata {
    /// The model's name.
    pub name: String,
    /// Versions that may be requested explicitly: `1` for a checkpoint, every checkpoint id
    /// for a site model.
    pub versions: Vec<String>,
    /// `phaseshift` (a learned checkpoint or a physics sampler).
    pub platform: &'static str,
    /// Input tensors; only `history_m` is required.
    pub inputs: Vec<MetadataTensor>,
    /// Output tensors.
    pub outputs: Vec<MetadataTensor>,
}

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

/// The request's parameters (all optional; unknown ones are refused).
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct InferParameters {
    /// The site to predict at: required for a checkpoint model, and if given for `site-{id}`
    /// it must be that id.
    #[schema(min_length = 1, max_length = 64)]
    pub site_id: Option<String>,
    /// Steps to generate at 10 Hz (default 20).
    #[schema(minimum = 1, maximum = 100)]
    pub horizon_steps: Option<u32>,
    /// Samples per target (default 6).
    #[schema(minimum = 1, maximum = 64)]
    pub samples: Option<u32>,
    /// Sampling seed; drawn when absent and returned in the answer's parameters.
    pub seed: Option<u64>,
    /// Time of the first history (and context) step, seconds (default 0).
    #[schema(minimum = -100000.0, maximum = 100000.0)]
    pub t0_s: Option<f64>,
}

/// One input tensor.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RequestInput {
    /// Tensor name (see the model's metadata).
    pub name: String,
    /// Shape; the data holds their product of elements.
    #[schema(min_items = 1, max_items = 3)]
    pub shape: Vec<u64>,
    /// Element type: `FP32` for positions and headings, `BOOL` for `context_valid`, `BYTES`
    /// (strings) for classes and signals.
    pub datatype: String,
    /// Per-tensor parameters (none are used).
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub parameters: Option<serde_json::Map<String, Value>>,
    /// The elements in row-major order, flat or nested: numbers for `FP32`, `true`/`false`
    /// for `BOOL`, strings for `BYTES`.
    #[schema(value_type = Vec<Value>)]
    pub data: Vec<Value>,
}

/// An output asked for by name.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RequestOutput {
    /// Output tensor name.
    pub name: String,
    /// Per-output parameters (none are used).
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub parameters: Option<serde_json::Map<String, Value>>,
}

/// `POST /v2/models/{name}[/versions/{version}]/infer`'s body.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct InferenceRequest {
    /// Echoed in the answer.
    #[serde(default)]
    pub id: Option<String>,
    /// Site, horizon, samples, seed and clock.
    #[serde(default)]
    pub parameters: InferParameters,
    /// The input tensors; `history_m` is required.
    pub inputs: Vec<RequestInput>,
    /// The outputs to return (default all).
    #[serde(default)]
    pub outputs: Option<Vec<RequestOutput>>,
}

/// The answer's parameters: which checkpoint served and why.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct InferResponseParameters {
    /// The site predicted at.
    pub site_id: String,
    /// The checkpoint that served.
    pub checkpoint_id: String,
    /// Its regime.
    pub regime: Regime,
    /// The routing horizon the decision was made for, steps.
    pub routed_horizon_steps: u32,
    /// Why this checkpoint (the routing reason, or `named in the request`).
    pub reason: String,
    /// The seed the samples were drawn with.
    pub seed: u64,
    /// Heading hints that disagreed with the positions and were ignored, `; `-separated.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub warnings: Option<String>,
}

/// One output tensor.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ResponseOutput {
    /// Tensor name.
    pub name: &'static str,
    /// Shape.
    pub shape: Vec<usize>,
    /// `FP32`.
    pub datatype: &'static str,
    /// The elements, flat, row-major.
    pub data: Vec<f32>,
}

/// The infer answer.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct InferenceResponse {
    /// The model as named in the path.
    pub model_name: String,
    /// The version named in the path, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_version: Option<String>,
    /// The request's id, if it gave one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub id: Option<String>,
    /// Which checkpoint served, the seed.
    pub parameters: InferResponseParameters,
    /// The output tensors.
    pub outputs: Vec<ResponseOutput>,
}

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
    let site = routes::ready_site(state, &site_id, "site_id").await?;
    let request = decoded.into_request(site_id, &body.parameters);
    let answer = routes::predict_at(state, site, request, serving, deadline).await?;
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

/// A decoded tensor: its shape and elements in row-major order.
struct Tensor<T> {
    shape: Vec<usize>,
    data: Vec<T>,
}

/// The inputs of one request, checked against each other.
struct Decoded {
    history: Tensor<f64>,
    heading: Option<Tensor<f64>>,
    target_class: Option<Vec<AgentClass>>,
    future: Option<Tensor<f64>>,
    context: Option<Tensor<f64>>,
    context_valid: Option<Vec<bool>>,
    context_class: Option<Vec<AgentClass>>,
    signals: Option<(Vec<String>, Tensor<String>)>,
    has_future: bool,
}

/// The element type and rank each input must have.
const INPUTS: [(&str, &str, usize); 9] = [
    ("history_m", "FP32", 3),
    ("heading_rad", "FP32", 2),
    ("target_class", "BYTES", 1),
    ("observed_future_m", "FP32", 3),
    ("context_m", "FP32", 3),
    ("context_valid", "BOOL", 2),
    ("context_class", "BYTES", 1),
    ("signal_groups", "BYTES", 1),
    ("signal_states", "BYTES", 2),
];

/// Flattens nested arrays of `data` into `out` (row-major), refusing more than `limit` elements.
fn flatten<'a>(data: &'a [Value], out: &mut Vec<&'a Value>, limit: usize) -> bool {
    for v in data {
        match v {
            Value::Array(inner) => {
                if !flatten(inner, out, limit) {
                    return false;
                }
            }
            other => {
                if out.len() == limit {
                    return false;
                }
                out.push(other);
            }
        }
    }
    true
}

/// Checks input `i`'s datatype, rank and element count, and converts its elements with `elem`
/// (which says what an element must be when it refuses one).
fn tensor_of<T>(
    i: usize,
    input: &RequestInput,
    datatype: &str,
    rank: usize,
    elem: impl Fn(&Value) -> Option<T>,
    what: &str,
) -> OipResult<Tensor<T>> {
    if input.datatype != datatype {
        return Err(OipError::bad(format!("inputs[{i}].datatype"), format!("{} must be {datatype}, not {:?}", input.name, input.datatype)));
    }
    if input.shape.len() != rank {
        return Err(OipError::bad(
            format!("inputs[{i}].shape"),
            format!("{} must have {rank} dimensions (got {:?})", input.name, input.shape),
        ));
    }
    let count = input.shape.iter().try_fold(1usize, |acc, &d| usize::try_from(d).ok().and_then(|d| acc.checked_mul(d)));
    let count = count.filter(|&c| c <= PREDICT_BODY_LIMIT).ok_or_else(|| OipError::bad(format!("inputs[{i}].shape"), "is too large"))?;
    let mut flat = Vec::with_capacity(count);
    if !flatten(&input.data, &mut flat, count) || flat.len() != count {
        return Err(OipError::bad(format!("inputs[{i}].data"), format!("the shape {:?} needs {count} elements", input.shape)));
    }
    let data = flat
        .iter()
        .enumerate()
        .map(|(k, v)| elem(v).ok_or_else(|| OipError::bad(format!("inputs[{i}].data[{k}]"), format!("must be {what} (got {v})"))))
        .collect::<OipResult<Vec<T>>>()?;
    Ok(Tensor { shape: input.shape.iter().map(|&d| d as usize).collect(), data })
}

fn number(v: &Value) -> Option<f64> {
    v.as_f64().filter(|x| x.is_finite() && x.abs() <= predict::MAX_COORDINATE_M)
}

fn string(v: &Value) -> Option<String> {
    v.as_str().map(str::to_string)
}

fn vehicle_or_context_class(v: &Value) -> Option<AgentClass> {
    v.as_str().and_then(AgentClass::parse)
}

/// Decodes and cross-checks the tensors of `body`.
fn decode(body: &InferenceRequest) -> OipResult<Decoded> {
    let mut seen: BTreeMap<&str, usize> = BTreeMap::new();
    for (i, input) in body.inputs.iter().enumerate() {
        if !INPUTS.iter().any(|(n, _, _)| *n == input.name) {
            let names: Vec<&str> = INPUTS.iter().map(|(n, _, _)| *n).collect();
            return Err(OipError::bad(
                format!("inputs[{i}].name"),
                format!("unknown input {:?}; the inputs are {}", input.name, names.join(", ")),
            ));
        }
        if seen.insert(input.name.as_str(), i).is_some() {
            return Err(OipError::bad(format!("inputs[{i}].name"), format!("{} is given twice", input.name)));
        }
    }
    let spec = |name: &str| INPUTS.iter().find(|(n, _, _)| *n == name).map(|&(_, d, r)| (d, r)).expect("a known input");
    let get = |name: &str| seen.get(name).map(|&i| (i, &body.inputs[i]));
    let floats = |name: &str| -> OipResult<Option<(usize, Tensor<f64>)>> {
        let (datatype, rank) = spec(name);
        get(name)
            .map(|(i, input)| {
                tensor_of(i, input, datatype, rank, number, &format!("a finite number within ±{}", predict::MAX_COORDINATE_M))
                    .map(|t| (i, t))
            })
            .transpose()
    };
    let strings = |name: &str| -> OipResult<Option<(usize, Tensor<String>)>> {
        let (datatype, rank) = spec(name);
        get(name).map(|(i, input)| tensor_of(i, input, datatype, rank, string, "a string").map(|t| (i, t))).transpose()
    };
    let classes = |name: &str| -> OipResult<Option<(usize, Tensor<AgentClass>)>> {
        let (datatype, rank) = spec(name);
        get(name)
            .map(|(i, input)| {
                tensor_of(i, input, datatype, rank, vehicle_or_context_class, "a class (car, truck, bus, motorcycle, bicycle, pedestrian)")
                    .map(|t| (i, t))
            })
            .transpose()
    };
    let dims = |i: usize, t_shape: &[usize], want: &[(usize, usize, &str)]| -> OipResult<()> {
        for &(axis, size, what) in want {
            if t_shape[axis] != size {
                return Err(OipError::bad(
                    format!("inputs[{i}].shape"),
                    format!("dimension {axis} must be {size} ({what}), got {:?}", t_shape),
                ));
            }
        }
        Ok(())
    };

    let (hi, history) = floats("history_m")?
        .ok_or_else(|| OipError::bad("inputs", "the input history_m (FP32 [targets, history_steps, 2]) is required"))?;
    dims(hi, &history.shape, &[(2, 2, "x, y")])?;
    let (targets, steps) = (history.shape[0], history.shape[1]);
    if targets == 0 || targets > predict::MAX_TARGETS {
        return Err(OipError::bad(format!("inputs[{hi}].shape"), format!("needs 1–{} targets (got {targets})", predict::MAX_TARGETS)));
    }
    let heading = floats("heading_rad")?
        .map(|(i, t)| dims(i, &t.shape, &[(0, targets, "targets"), (1, steps, "history steps")]).map(|_| t))
        .transpose()?;
    let target_class = classes("target_class")?.map(|(i, t)| dims(i, &t.shape, &[(0, targets, "targets")]).map(|_| t.data)).transpose()?;
    let future =
        floats("observed_future_m")?.map(|(i, t)| dims(i, &t.shape, &[(0, targets, "targets"), (2, 2, "x, y")]).map(|_| t)).transpose()?;
    let context = floats("context_m")?;
    let context_n = context.as_ref().map(|(i, t)| dims(*i, &t.shape, &[(2, 2, "x, y")]).map(|_| (t.shape[0], t.shape[1]))).transpose()?;
    let need_context = |name: &str, i: usize| OipError::bad(format!("inputs[{i}].name"), format!("{name} needs the input context_m"));
    let context_valid = match get("context_valid") {
        None => None,
        Some((i, input)) => {
            let (n, s) = context_n.ok_or_else(|| need_context("context_valid", i))?;
            let t = tensor_of(i, input, "BOOL", 2, Value::as_bool, "true or false")?;
            dims(i, &t.shape, &[(0, n, "context tracks"), (1, s, "context steps")])?;
            Some(t.data)
        }
    };
    let context_class = match classes("context_class")? {
        None => None,
        Some((i, t)) => {
            let (n, _) = context_n.ok_or_else(|| need_context("context_class", i))?;
            dims(i, &t.shape, &[(0, n, "context tracks")])?;
            Some(t.data)
        }
    };
    let signals = match (strings("signal_groups")?, strings("signal_states")?) {
        (None, None) => None,
        (Some((i, _)), None) => return Err(OipError::bad(format!("inputs[{i}].name"), "signal_groups needs the input signal_states")),
        (None, Some((i, _))) => return Err(OipError::bad(format!("inputs[{i}].name"), "signal_states needs the input signal_groups")),
        (Some((_, groups)), Some((i, states))) => {
            dims(i, &states.shape, &[(0, groups.shape[0], "signal groups")])?;
            Some((groups.data, states))
        }
    };
    Ok(Decoded {
        has_future: future.is_some(),
        history,
        heading,
        target_class,
        future,
        context: context.map(|(_, t)| t),
        context_valid,
        context_class,
        signals,
    })
}

impl Decoded {
    /// The `/v1/predict` request these tensors describe at `site_id`.
    fn into_request(self, site_id: String, p: &InferParameters) -> PredictRequest {
        let t0 = p.t0_s.unwrap_or(0.0);
        let at = |k: usize| t0 + k as f64 * DT_S;
        let point = |t: &Tensor<f64>, row: usize, k: usize| {
            let base = (row * t.shape[1] + k) * 2;
            (t.data[base], t.data[base + 1])
        };
        let (targets_n, steps) = (self.history.shape[0], self.history.shape[1]);
        let targets = (0..targets_n)
            .map(|j| TargetInput {
                id: format!("target-{j}"),
                class: self.target_class.as_ref().map_or(AgentClass::Car, |c| c[j]),
                history: (0..steps)
                    .map(|k| {
                        let (x_m, y_m) = point(&self.history, j, k);
                        let heading_rad = self.heading.as_ref().map(|h| h.data[j * steps + k]);
                        Sample { t_s: at(k), x_m, y_m, heading_rad, speed_mps: None }
                    })
                    .collect(),
                observed_future: self.future.as_ref().map(|f| {
                    (0..f.shape[1])
                        .map(|k| {
                            let (x_m, y_m) = point(f, j, k);
                            Sample { t_s: at(steps + k), x_m, y_m, heading_rad: None, speed_mps: None }
                        })
                        .collect()
                }),
            })
            .collect();
        let tracks = self
            .context
            .as_ref()
            .map(|c| {
                let s = c.shape[1];
                (0..c.shape[0])
                    .map(|n| Track {
                        id: format!("context-{n}"),
                        class: self.context_class.as_ref().map_or(AgentClass::Car, |cl| cl[n]),
                        samples: (0..s)
                            .filter(|&k| self.context_valid.as_ref().is_none_or(|v| v[n * s + k]))
                            .map(|k| {
                                let (x_m, y_m) = point(c, n, k);
                                Sample { t_s: at(k), x_m, y_m, heading_rad: None, speed_mps: None }
                            })
                            .collect(),
                    })
                    .collect()
            })
            .unwrap_or_default();
        let signals = self
            .signals
            .map(|(groups, states)| {
                let s = states.shape[1];
                groups
                    .into_iter()
                    .enumerate()
                    .map(|(g, group_id)| {
                        let mut changes: Vec<SignalChange> = Vec::new();
                        for k in 0..s {
                            let raw = &states.data[g * s + k];
                            if !raw.is_empty() && changes.last().is_none_or(|c| c.raw_state != *raw) {
                                changes.push(SignalChange { t_s: at(k), raw_state: raw.clone() });
                            }
                        }
                        SignalLog { group_id, changes }
                    })
                    .collect()
            })
            .unwrap_or_default();
        PredictRequest {
            site_id,
            horizon_steps: p.horizon_steps.unwrap_or(DEFAULT_HORIZON_STEPS),
            samples: p.samples.unwrap_or(DEFAULT_SAMPLES),
            seed: p.seed,
            targets,
            context: ContextInput { tracks, signals },
            format: None,
        }
    }
}

/// The answer's samples as the tensors in `wanted`.
fn encode(answer: &crate::serve::PredictResponse, wanted: &[&'static str]) -> Vec<ResponseOutput> {
    let (t, n, h) = (answer.targets.len(), answer.samples as usize, answer.horizon_steps as usize);
    let samples = || answer.targets.iter().flat_map(|target| target.samples.iter());
    wanted
        .iter()
        .filter_map(|&name| {
            let (shape, data): (Vec<usize>, Vec<f32>) = match name {
                "trajectories_m" => {
                    (vec![t, n, h, 2], samples().flat_map(|s| s.trajectory.iter().flat_map(|p| [p.x_m as f32, p.y_m as f32])).collect())
                }
                "headings_rad" => (vec![t, n, h], samples().flat_map(|s| s.trajectory.iter().map(|p| p.heading_rad as f32)).collect()),
                "log_likelihood_nats" => (vec![t, n], samples().map(|s| s.log_likelihood as f32).collect()),
                _ => {
                    let nll: Option<Vec<f32>> = answer.targets.iter().map(|target| target.observed_future_nll.map(|v| v as f32)).collect();
                    (vec![t], nll?)
                }
            };
            Some(ResponseOutput { name, shape, datatype: "FP32", data })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::tensor_field;

    #[test]
    fn core_fields_name_tensors() {
        assert_eq!(tensor_field("targets[1].history[4].x_m"), "history_m[1][4]");
        assert_eq!(tensor_field("targets[0].history[3].heading_rad"), "heading_rad[0][3]");
        assert_eq!(tensor_field("targets[0].history[3].t_s"), "parameters.t0_s");
        assert_eq!(tensor_field("targets[2].observed_future[0]"), "observed_future_m[2][0]");
        assert_eq!(tensor_field("targets[0].class"), "target_class[0]");
        assert_eq!(tensor_field("context.tracks[3].samples[2]"), "context_m[3]");
        assert_eq!(tensor_field("context.signals[1].changes"), "signal_states[1]");
        assert_eq!(tensor_field("horizon_steps"), "parameters.horizon_steps");
    }
}
