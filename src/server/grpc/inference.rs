//! `inference.GRPCInferenceService`: the Open Inference Protocol over gRPC, on the REST
//! adapter's mapping ([`oip`]): a `ModelInferRequest` becomes the REST form's
//! [`InferenceRequest`] (the same tensors, names, shapes and checks) and its answer becomes a
//! `ModelInferResponse`. Inputs travel in the typed `contents` (`fp32_contents`,
//! `bool_contents`, `bytes_contents` by datatype); `raw_input_contents` is refused. Outputs come
//! back in `fp32_contents`.

use std::collections::HashMap;
use std::sync::Arc;

use serde_json::Value;
use tonic::{Request, Response, Status};

use super::super::AppState;
use super::super::error::parse_json;
use super::super::oip::{
    self, InferParameters, InferenceRequest, InferenceResponse, MetadataTensor, OipError, RequestInput, RequestOutput,
};
use super::super::routes;
use super::proto::inference::grpc_inference_service_server::GrpcInferenceService;
use super::proto::inference::infer_parameter::ParameterChoice;
use super::proto::inference::model_infer_request::InferInputTensor;
use super::proto::inference::model_infer_response::InferOutputTensor;
use super::proto::inference::model_metadata_response::TensorMetadata;
use super::proto::inference::*;

/// The service over the shared state.
pub struct Inference {
    state: Arc<AppState>,
}

impl Inference {
    /// The service over `state`.
    pub fn new(state: Arc<AppState>) -> Self {
        Inference { state }
    }
}

/// A proto3 string: empty is none.
fn non_empty(v: String) -> Option<String> {
    (!v.is_empty()).then_some(v)
}

#[tonic::async_trait]
impl GrpcInferenceService for Inference {
    async fn server_live(&self, _: Request<ServerLiveRequest>) -> Result<Response<ServerLiveResponse>, Status> {
        Ok(Response::new(ServerLiveResponse { live: oip::server_live().await.live }))
    }

    async fn server_ready(&self, _: Request<ServerReadyRequest>) -> Result<Response<ServerReadyResponse>, Status> {
        Ok(Response::new(ServerReadyResponse { ready: routes::readiness(&self.state).await.ready }))
    }

    async fn model_ready(&self, request: Request<ModelReadyRequest>) -> Result<Response<ModelReadyResponse>, Status> {
        let r = request.into_inner();
        let ready = oip::model_is_ready(&self.state, &r.name, non_empty(r.version).as_deref()).await?;
        Ok(Response::new(ModelReadyResponse { ready }))
    }

    async fn server_metadata(&self, _: Request<ServerMetadataRequest>) -> Result<Response<ServerMetadataResponse>, Status> {
        let m = oip::server_metadata().await.0;
        Ok(Response::new(ServerMetadataResponse { name: m.name.into(), version: m.version.into(), extensions: m.extensions }))
    }

    async fn model_metadata(&self, request: Request<ModelMetadataRequest>) -> Result<Response<ModelMetadataResponse>, Status> {
        let r = request.into_inner();
        let m = oip::metadata(&self.state, r.name, non_empty(r.version)).await?;
        let tensors = |ts: Vec<MetadataTensor>| {
            ts.into_iter().map(|t| TensorMetadata { name: t.name.into(), datatype: t.datatype.into(), shape: t.shape }).collect()
        };
        Ok(Response::new(ModelMetadataResponse {
            name: m.name,
            versions: m.versions,
            platform: m.platform.into(),
            inputs: tensors(m.inputs),
            outputs: tensors(m.outputs),
            properties: HashMap::new(),
        }))
    }

    async fn model_infer(&self, request: Request<ModelInferRequest>) -> Result<Response<ModelInferResponse>, Status> {
        let mut r = request.into_inner();
        if r.model_name.is_empty() {
            return Err(OipError::bad("model_name", "is required").into());
        }
        let (name, model_version) = (std::mem::take(&mut r.model_name), non_empty(std::mem::take(&mut r.model_version)));
        let body = decode(r).map_err(contents_field)?;
        let answer = oip::infer_request(&self.state, name, model_version, body).await.map_err(contents_field)?;
        Ok(Response::new(encode(answer)))
    }
}

/// The REST form's field `inputs[i].data[k]` as gRPC's `inputs[i].contents[k]`.
fn contents_field(mut e: OipError) -> OipError {
    let field = &e.message[..e.message.find(": ").unwrap_or(e.message.len())];
    if field.starts_with("inputs[")
        && let Some(at) = field.find("].data")
        && (field.len() == at + 6 || field[at + 6..].starts_with('['))
    {
        e.message.replace_range(at + 1..at + 6, ".contents");
    }
    e
}

/// A parameter as the JSON value the REST form would carry.
fn parameter_value(p: &InferParameter) -> Value {
    match &p.parameter_choice {
        Some(ParameterChoice::BoolParam(b)) => Value::Bool(*b),
        Some(ParameterChoice::Int64Param(i)) => Value::from(*i),
        Some(ParameterChoice::StringParam(s)) => Value::String(s.clone()),
        Some(ParameterChoice::DoubleParam(x)) => Value::from(*x),
        Some(ParameterChoice::Uint64Param(u)) => Value::from(*u),
        None => Value::Null,
    }
}

/// The request's parameters, checked as REST checks them (unknown ones refused).
fn parameters(map: &HashMap<String, InferParameter>) -> Result<InferParameters, OipError> {
    let json: serde_json::Map<String, Value> = map.iter().map(|(k, p)| (k.clone(), parameter_value(p))).collect();
    let bytes = serde_json::to_vec(&json).map_err(|e| OipError::bad("parameters", e))?;
    parse_json(&bytes).map_err(|e| match e.field.as_deref() {
        None | Some("body") => OipError::bad("parameters", e.message),
        Some(f) => OipError::bad(format!("parameters.{f}"), e.message),
    })
}

/// Input `i` in the REST form: its contents by datatype (`FP32`, `BOOL`, `BYTES` as UTF-8); any
/// other datatype is refused by the shared checks.
fn input(i: usize, t: InferInputTensor) -> Result<RequestInput, OipError> {
    let shape = t.shape.iter().map(|&d| u64::try_from(d)).collect::<Result<Vec<u64>, _>>();
    let shape = shape.map_err(|_| OipError::bad(format!("inputs[{i}].shape"), "dimensions must be ≥ 0"))?;
    let c = t.contents.unwrap_or_default();
    let data = match t.datatype.as_str() {
        "FP32" => c.fp32_contents.into_iter().map(|x| Value::from(f64::from(x))).collect(),
        "BOOL" => c.bool_contents.into_iter().map(Value::Bool).collect(),
        "BYTES" => c
            .bytes_contents
            .into_iter()
            .enumerate()
            .map(|(k, b)| {
                String::from_utf8(b).map(Value::String).map_err(|_| OipError::bad(format!("inputs[{i}].contents[{k}]"), "must be UTF-8"))
            })
            .collect::<Result<_, _>>()?,
        _ => Vec::new(),
    };
    Ok(RequestInput { name: t.name, shape, datatype: t.datatype, parameters: None, data })
}

/// A `ModelInferRequest` as the REST form's body.
fn decode(r: ModelInferRequest) -> Result<InferenceRequest, OipError> {
    if !r.raw_input_contents.is_empty() {
        return Err(OipError::bad("raw_input_contents", "is not supported: send each input's typed contents"));
    }
    let parameters = parameters(&r.parameters)?;
    let inputs = r.inputs.into_iter().enumerate().map(|(i, t)| input(i, t)).collect::<Result<_, _>>()?;
    let outputs =
        (!r.outputs.is_empty()).then(|| r.outputs.into_iter().map(|o| RequestOutput { name: o.name, parameters: None }).collect());
    Ok(InferenceRequest { id: non_empty(r.id), parameters, inputs, outputs })
}

/// The REST form's answer as a `ModelInferResponse`.
fn encode(answer: InferenceResponse) -> ModelInferResponse {
    let p = answer.parameters;
    let param = |choice: ParameterChoice| InferParameter { parameter_choice: Some(choice) };
    let mut parameters = HashMap::from([
        ("site_id".to_string(), param(ParameterChoice::StringParam(p.site_id))),
        ("checkpoint_id".to_string(), param(ParameterChoice::StringParam(p.checkpoint_id))),
        ("regime".to_string(), param(ParameterChoice::StringParam(p.regime.as_str().into()))),
        ("routed_horizon_steps".to_string(), param(ParameterChoice::Int64Param(p.routed_horizon_steps.into()))),
        ("reason".to_string(), param(ParameterChoice::StringParam(p.reason))),
        ("seed".to_string(), param(ParameterChoice::Uint64Param(p.seed))),
    ]);
    if let Some(w) = p.warnings {
        parameters.insert("warnings".into(), param(ParameterChoice::StringParam(w)));
    }
    let outputs = answer
        .outputs
        .into_iter()
        .map(|o| InferOutputTensor {
            name: o.name.into(),
            datatype: o.datatype.into(),
            shape: o.shape.iter().map(|&d| d as i64).collect(),
            parameters: HashMap::new(),
            contents: Some(InferTensorContents { fp32_contents: o.data, ..Default::default() }),
        })
        .collect();
    ModelInferResponse {
        model_name: answer.model_name,
        model_version: answer.model_version.unwrap_or_default(),
        id: answer.id.unwrap_or_default(),
        parameters,
        outputs,
        raw_output_contents: Vec::new(),
    }
}
