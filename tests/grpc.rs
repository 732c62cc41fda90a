//! gRPC on loopback with tonic clients generated from the committed protos: `grpc.health.v1`
//! SERVING; the Open Inference Protocol's `GRPCInferenceService` (live, ready, metadata of
//! `pooled`, and a `ModelInfer` that answers exactly what REST `/v2/.../infer` answers for the
//! same tensors and seed); `phaseshift.v1` (`Predict` as `/v1/predict`, `RegisterSite`, then
//! `SubmitJob` and a `WatchJob` stream to the job's end); bad input `InvalidArgument` naming the
//! field, unknown models `NotFound`, a missing key `Unauthenticated`; and the docs listing every
//! rpc of the protos.

mod common;

use std::collections::HashMap;

use common::{KEY, LANE_SITE, Server, lane_geometry, lane_predict_request, lane_server};
use phaseshift::server::grpc::proto::inference::grpc_inference_service_client::GrpcInferenceServiceClient;
use phaseshift::server::grpc::proto::inference::infer_parameter::ParameterChoice;
use phaseshift::server::grpc::proto::inference::model_infer_request::InferInputTensor;
use phaseshift::server::grpc::proto::inference::*;
use phaseshift::server::grpc::proto::phaseshift_v1 as v1;
use phaseshift::server::grpc::proto::phaseshift_v1::phase_shift_client::PhaseShiftClient;
use serde_json::{Value, json};
use tonic::Code;
use tonic::transport::Channel;

async fn channel(server: &Server) -> Channel {
    Channel::from_shared(format!("http://{}", server.grpc_addr)).unwrap().connect().await.expect("gRPC connects")
}

/// x, y of `n` 10-Hz steps along the lane from x = `x0`, as FP32.
fn lane_points(n: usize, x0: f32) -> Vec<f32> {
    (0..n).flat_map(|k| [x0 + 0.8 * k as f32, 0.0]).collect()
}

fn tensor(name: &str, datatype: &str, shape: &[i64], contents: InferTensorContents) -> InferInputTensor {
    InferInputTensor {
        name: name.into(),
        datatype: datatype.into(),
        shape: shape.to_vec(),
        parameters: HashMap::new(),
        contents: Some(contents),
    }
}

fn fp32(v: Vec<f32>) -> InferTensorContents {
    InferTensorContents { fp32_contents: v, ..Default::default() }
}

fn bytes(v: &[&str]) -> InferTensorContents {
    InferTensorContents { bytes_contents: v.iter().map(|s| s.as_bytes().to_vec()).collect(), ..Default::default() }
}

fn int(i: i64) -> InferParameter {
    InferParameter { parameter_choice: Some(ParameterChoice::Int64Param(i)) }
}

/// The scene of `tests/oip.rs` (a target, a leader, signal group 1 green) as a gRPC request.
fn infer_request(model: &str) -> ModelInferRequest {
    ModelInferRequest {
        model_name: model.into(),
        id: "req-9".into(),
        parameters: HashMap::from([("horizon_steps".into(), int(10)), ("samples".into(), int(3)), ("seed".into(), int(11))]),
        inputs: vec![
            tensor("history_m", "FP32", &[1, 21, 2], fp32(lane_points(21, -20.0))),
            tensor("context_m", "FP32", &[1, 30, 2], fp32(lane_points(30, -10.0))),
            tensor("signal_groups", "BYTES", &[1], bytes(&["1"])),
            tensor("signal_states", "BYTES", &[1, 1], bytes(&["G"])),
        ],
        ..Default::default()
    }
}

/// The same request in the REST form (the FP32 values written exactly).
fn rest_body(r: &ModelInferRequest) -> Value {
    let inputs: Vec<Value> = r
        .inputs
        .iter()
        .map(|t| {
            let c = t.contents.as_ref().unwrap();
            let data: Vec<Value> = if t.datatype == "FP32" {
                c.fp32_contents.iter().map(|&x| json!(f64::from(x))).collect()
            } else {
                c.bytes_contents.iter().map(|b| json!(String::from_utf8(b.clone()).unwrap())).collect()
            };
            json!({"name": t.name, "datatype": t.datatype, "shape": t.shape, "data": data})
        })
        .collect();
    json!({"id": r.id, "parameters": {"horizon_steps": 10, "samples": 3, "seed": 11}, "inputs": inputs})
}

/// The status's code and message, asserting the call failed.
fn failed<T: std::fmt::Debug>(r: Result<tonic::Response<T>, tonic::Status>) -> (Code, String) {
    let status = r.expect_err("the call fails");
    (status.code(), status.message().to_string())
}

#[tokio::test]
async fn health_live_ready_and_metadata() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let server = lane_server(data.path(), models.path());
    let channel = channel(&server).await;

    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    for service in ["", "inference.GRPCInferenceService", "phaseshift.v1.PhaseShift"] {
        let r = health.check(tonic_health::pb::HealthCheckRequest { service: service.into() }).await.unwrap().into_inner();
        assert_eq!(r.status(), tonic_health::pb::health_check_response::ServingStatus::Serving, "{service:?}");
    }

    let mut oip = GrpcInferenceServiceClient::new(channel);
    assert!(oip.server_live(ServerLiveRequest {}).await.unwrap().into_inner().live);
    assert!(oip.server_ready(ServerReadyRequest {}).await.unwrap().into_inner().ready);
    let meta = oip.server_metadata(ServerMetadataRequest {}).await.unwrap().into_inner();
    assert_eq!(meta.name, "phaseshift");

    let model = oip.model_metadata(ModelMetadataRequest { name: "pooled".into(), version: String::new() }).await.unwrap().into_inner();
    assert_eq!((model.name.as_str(), model.versions.as_slice(), model.platform.as_str()), ("pooled", &["1".to_string()][..], "phaseshift"));
    assert_eq!((model.inputs[0].name.as_str(), model.inputs[0].datatype.as_str()), ("history_m", "FP32"));
    assert_eq!(model.inputs[0].shape, [-1, -1, 2]);
    assert_eq!(model.outputs[0].name, "trajectories_m");
    assert!(oip.model_ready(ModelReadyRequest { name: "pooled".into(), version: "1".into() }).await.unwrap().into_inner().ready);
    let site = format!("site-{LANE_SITE}");
    assert!(oip.model_ready(ModelReadyRequest { name: site, version: String::new() }).await.unwrap().into_inner().ready);

    let (code, message) = failed(oip.model_metadata(ModelMetadataRequest { name: "nope".into(), version: String::new() }).await);
    assert_eq!(code, Code::NotFound, "{message}");
    assert!(message.starts_with("model: "), "{message}");
    let (code, message) = failed(oip.model_ready(ModelReadyRequest { name: "pooled".into(), version: "2".into() }).await);
    assert_eq!(code, Code::NotFound, "{message}");
    assert!(message.starts_with("version: "), "{message}");
}

#[tokio::test]
async fn model_infer_answers_what_rest_infer_answers() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let server = lane_server(data.path(), models.path());
    let mut oip = GrpcInferenceServiceClient::new(channel(&server).await);

    let request = infer_request(&format!("site-{LANE_SITE}"));
    let rest = server.post(&format!("/v2/models/site-{LANE_SITE}/infer"), &rest_body(&request));
    assert_eq!(rest.status, 200, "{}", rest.text());
    let rest = rest.json();
    let answer = oip.model_infer(request).await.unwrap().into_inner();
    assert_eq!((answer.model_name.as_str(), answer.id.as_str()), (format!("site-{LANE_SITE}").as_str(), "req-9"));
    let param = |name: &str| answer.parameters[name].parameter_choice.clone().unwrap();
    assert_eq!(param("seed"), ParameterChoice::Uint64Param(11));
    assert_eq!(param("checkpoint_id"), ParameterChoice::StringParam("pooled".into()));
    let names: Vec<&str> = answer.outputs.iter().map(|o| o.name.as_str()).collect();
    assert_eq!(names, ["trajectories_m", "headings_rad", "log_likelihood_nats"]);
    for (o, r) in answer.outputs.iter().zip(rest["outputs"].as_array().unwrap()) {
        assert_eq!(o.name, r["name"].as_str().unwrap());
        assert_eq!(json!(o.shape), r["shape"], "{}", o.name);
        let rest_data: Vec<f32> = r["data"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
        assert_eq!(o.contents.as_ref().unwrap().fp32_contents, rest_data, "{}: the same samples as REST", o.name);
    }
    assert_eq!(answer.outputs[0].shape, [1, 3, 10, 2]);

    // A checkpoint model needs its site as a parameter, as over REST.
    let mut by_checkpoint = infer_request("pooled");
    by_checkpoint
        .parameters
        .insert("site_id".into(), InferParameter { parameter_choice: Some(ParameterChoice::StringParam(LANE_SITE.into())) });
    let answer = oip.model_infer(by_checkpoint).await.unwrap().into_inner();
    assert_eq!(answer.outputs[0].contents.as_ref().unwrap().fp32_contents.len(), 60);
}

#[tokio::test]
async fn bad_input_is_invalid_argument_naming_the_field() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let server = lane_server(data.path(), models.path());
    let channel = channel(&server).await;
    let mut oip = GrpcInferenceServiceClient::new(channel.clone());
    let site = format!("site-{LANE_SITE}");

    let mut cases: Vec<(ModelInferRequest, &str)> = Vec::new();
    let mut r = infer_request(&site);
    r.inputs[0].shape = vec![1, 20, 2];
    cases.push((r, "inputs[0].contents: "));
    let mut r = infer_request(&site);
    r.inputs[0].shape = vec![1, 21, 3];
    r.inputs[0].contents = Some(fp32(vec![0.0; 63]));
    cases.push((r, "inputs[0].shape: "));
    let mut r = infer_request(&site);
    r.inputs[0].contents.as_mut().unwrap().fp32_contents[5] = f32::NAN;
    cases.push((r, "inputs[0].contents[5]: "));
    let mut r = infer_request(&site);
    r.inputs[1].datatype = "FP64".into();
    cases.push((r, "inputs[1].datatype: "));
    let mut r = infer_request(&site);
    r.inputs[2].name = "signal_grups".into();
    cases.push((r, "inputs[2].name: "));
    let mut r = infer_request(&site);
    r.parameters.insert("samples".into(), int(0));
    cases.push((r, "parameters.samples: "));
    let mut r = infer_request(&site);
    r.parameters.insert("temperature".into(), int(1));
    cases.push((r, "parameters.temperature: "));
    let mut r = infer_request(&site);
    r.raw_input_contents = vec![vec![0; 4]];
    cases.push((r, "raw_input_contents: "));
    for (request, field) in cases {
        let (code, message) = failed(oip.model_infer(request).await);
        assert_eq!(code, Code::InvalidArgument, "{message}");
        assert!(message.starts_with(field), "{field} in {message:?}");
    }
    let (code, message) = failed(oip.model_infer(infer_request("nope")).await);
    assert_eq!(code, Code::NotFound, "{message}");
    assert!(message.starts_with("model: "), "{message}");

    let mut ps = PhaseShiftClient::new(channel);
    let mut body = lane_predict_request();
    body["samples"] = json!(0);
    let (code, message) = failed(ps.predict(v1::PredictRequest { json: serde_json::to_vec(&body).unwrap() }).await);
    assert_eq!(code, Code::InvalidArgument, "{message}");
    assert!(message.starts_with("samples: "), "{message}");
    let (code, message) = failed(ps.predict(v1::PredictRequest { json: b"{not json".to_vec() }).await);
    assert_eq!(code, Code::InvalidArgument, "{message}");
    assert!(message.starts_with("json: "), "{message}");
    body = lane_predict_request();
    body["site_id"] = json!("nowhere");
    let (code, message) = failed(ps.predict(v1::PredictRequest { json: serde_json::to_vec(&body).unwrap() }).await);
    assert_eq!(code, Code::NotFound, "{message}");
    assert!(message.starts_with("site_id: "), "{message}");
}

/// `request` with the test key in its metadata.
fn keyed<T>(message: T, key: &str) -> tonic::Request<T> {
    let mut request = tonic::Request::new(message);
    request.metadata_mut().insert("authorization", format!("Bearer {key}").parse().unwrap());
    request
}

#[tokio::test]
async fn predict_register_submit_and_watch() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let server = lane_server(data.path(), models.path());
    let mut ps = PhaseShiftClient::new(channel(&server).await);

    // Predict answers what /v1/predict answers for the same body.
    let body = lane_predict_request();
    let answer = ps.predict(v1::PredictRequest { json: serde_json::to_vec(&body).unwrap() }).await.unwrap().into_inner();
    let mut answer: Value = serde_json::from_slice(&answer.json).unwrap();
    let rest = server.post("/v1/predict", &body);
    assert_eq!(rest.status, 200, "{}", rest.text());
    // Each prediction has its own id; the rest is the same answer.
    let mut rest = rest.json();
    let ids = [answer.as_object_mut().unwrap().remove("prediction_id"), rest.as_object_mut().unwrap().remove("prediction_id")];
    assert!(ids[0].is_some() && ids[0] != ids[1], "{ids:?}");
    assert_eq!(answer, rest);
    assert_eq!(answer["targets"][0]["samples"].as_array().unwrap().len(), 3);

    // RegisterSite needs a key, as POST /v1/sites does.
    let mut geometry = lane_geometry();
    geometry["site_id"] = json!("lane-2");
    let register = v1::RegisterSiteRequest { json: serde_json::to_vec(&json!({"site_id": "lane-2", "geometry": geometry})).unwrap() };
    let (code, message) = failed(ps.register_site(register.clone()).await);
    assert_eq!(code, Code::Unauthenticated, "{message}");
    assert!(message.starts_with("authorization: "), "{message}");
    let (code, _) = failed(ps.register_site(keyed(register.clone(), "wrong-key")).await);
    assert_eq!(code, Code::PermissionDenied);
    let site = ps.register_site(keyed(register.clone(), KEY)).await.unwrap().into_inner();
    assert_eq!((site.site_id.as_str(), site.status.as_str(), site.job_id.as_deref()), ("lane-2", "ready", None));
    let (code, message) = failed(ps.register_site(keyed(register, KEY)).await);
    assert_eq!(code, Code::FailedPrecondition, "{message}");
    assert!(message.starts_with("site_id: "), "{message}");

    // SubmitJob, then WatchJob streams until the job ends.
    let submit = |kind: &str, params: Value| v1::SubmitJobRequest { kind: kind.into(), params_json: serde_json::to_vec(&params).unwrap() };
    let (code, message) = failed(ps.submit_job(keyed(submit("reboot", json!({"site_id": "lane-2"})), KEY)).await);
    assert_eq!(code, Code::InvalidArgument, "{message}");
    assert!(message.starts_with("kind: "), "{message}");
    let (code, message) = failed(ps.submit_job(keyed(submit("reroute", json!({"site_id": "nowhere"})), KEY)).await);
    assert_eq!(code, Code::NotFound, "{message}");
    assert!(message.starts_with("params.site_id: "), "{message}");
    let job = ps.submit_job(keyed(submit("reroute", json!({"site_id": "lane-2"})), KEY)).await.unwrap().into_inner();
    assert_eq!(job.kind, "reroute");
    let mut stream = ps.watch_job(v1::WatchJobRequest { job_id: job.id.clone() }).await.unwrap().into_inner();
    let mut updates = Vec::new();
    let watched = tokio::time::timeout(std::time::Duration::from_secs(60), async {
        while let Some(update) = stream.message().await.unwrap() {
            updates.push(update);
        }
    });
    watched.await.expect("the job ends within 60 s and the stream closes");
    let last = updates.last().expect("at least the job's record");
    assert_eq!((last.id.as_str(), last.state.as_str(), last.progress), (job.id.as_str(), "succeeded", 1.0), "{updates:?}");
    assert!(updates.windows(2).all(|w| (w[0].state.as_str(), w[0].progress) != (w[1].state.as_str(), w[1].progress)), "only changes");
    let record: Value = serde_json::from_slice(&last.json).unwrap();
    assert_eq!(record, server.get(&format!("/v1/jobs/{}", job.id)).json());

    let (code, message) = failed(ps.watch_job(v1::WatchJobRequest { job_id: "nope".into() }).await);
    assert_eq!(code, Code::NotFound, "{message}");
    assert!(message.starts_with("job_id: "), "{message}");
}

/// The documentation lists every rpc of the committed protos (which `build.rs` compiles, so the
/// server cannot drift from them).
#[test]
fn docs_list_every_rpc() {
    let doc = std::fs::read_to_string("docs/open-inference.md").unwrap();
    for proto in ["proto/inference/open_inference_grpc.proto", "proto/phaseshift/v1/phaseshift.proto"] {
        let text = std::fs::read_to_string(proto).unwrap();
        let rpcs: Vec<&str> =
            text.lines().filter_map(|l| l.trim().strip_prefix("rpc ")).map(|l| l.split('(').next().unwrap().trim()).collect();
        assert!(!rpcs.is_empty(), "{proto}");
        for rpc in rpcs {
            assert!(doc.contains(&format!("`{rpc}`")), "docs/open-inference.md does not list {rpc} of {proto}");
        }
    }
}
