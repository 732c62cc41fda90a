//! The protocol's JSON bodies: health and metadata answers, the infer request and its answer.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::ToSchema;

use crate::registry::Regime;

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
