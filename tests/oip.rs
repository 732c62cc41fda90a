//! The Open Inference Protocol v2 over REST on loopback: health, server and model metadata, an
//! infer request on the routed site model that samples exactly what `/v1/predict` samples for
//! the same scene and seed, a checkpoint model with its `site_id` parameter, and bad input
//! (shapes, non-numbers, NaN, datatypes, unknown names) answered 400 naming the field, unknown
//! models and versions 404, always in the protocol's `{"error": "..."}` shape.

mod common;

use common::{LANE_SITE, lane_server};
use serde_json::{Value, json};

/// x, y of `n` 10-Hz steps of a car at 8 m/s along the lane from x = `x0`.
fn lane_points(n: usize, x0: f64) -> Vec<[f64; 2]> {
    (0..n).map(|k| [x0 + 0.8 * k as f64, 0.0]).collect()
}

/// An infer body: one target with 21 history steps (a heading is derived from the step before), a leader 10 m ahead over 30 steps, signal
/// group 1 green; `parameters` as given.
fn infer_body(parameters: Value) -> Value {
    json!({
        "id": "req-7",
        "parameters": parameters,
        "inputs": [
            {"name": "history_m", "datatype": "FP32", "shape": [1, 21, 2], "data": [lane_points(21, -20.0)]},
            {"name": "context_m", "datatype": "FP32", "shape": [1, 30, 2], "data": lane_points(30, -10.0).concat()},
            {"name": "signal_groups", "datatype": "BYTES", "shape": [1], "data": ["1"]},
            {"name": "signal_states", "datatype": "BYTES", "shape": [1, 1], "data": [["G"]]}
        ]
    })
}

/// The same scene as `/v1/predict`'s body (positions only, no hints).
fn v1_body(horizon_steps: u32, samples: u32, seed: u64) -> Value {
    let samples_of = |points: Vec<[f64; 2]>| -> Vec<Value> {
        points.iter().enumerate().map(|(k, p)| json!({"t_s": k as f64 * 0.1, "x_m": p[0], "y_m": p[1]})).collect()
    };
    json!({
        "site_id": LANE_SITE, "horizon_steps": horizon_steps, "samples": samples, "seed": seed,
        "targets": [{"id": "ego", "history": samples_of(lane_points(21, -20.0))}],
        "context": {"tracks": [{"id": "lead", "class": "car", "samples": samples_of(lane_points(30, -10.0))}],
                    "signals": [{"group_id": "1", "changes": [{"t_s": 0.0, "raw_state": "G"}]}]}
    })
}

fn output<'a>(answer: &'a Value, name: &str) -> &'a Value {
    answer["outputs"].as_array().unwrap().iter().find(|o| o["name"] == name).unwrap_or_else(|| panic!("no output {name}: {answer}"))
}

/// The error of an OIP answer: the protocol's shape, a string.
fn error_of(r: &common::Response) -> String {
    let body = r.json();
    body["error"].as_str().unwrap_or_else(|| panic!("not the protocol's error shape: {body}")).to_string()
}

#[test]
fn health_and_metadata() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let server = lane_server(data.path(), models.path());

    assert_eq!(server.get("/v2/health/live").json()["live"], true);
    let ready = server.get("/v2/health/ready");
    assert_eq!(ready.status, 200, "{}", ready.text());
    assert_eq!(ready.json()["ready"], true);
    let meta = server.get("/v2").json();
    assert_eq!(meta["name"], "phaseshift");
    assert!(meta["extensions"].is_array());

    let model = server.get("/v2/models/pooled").json();
    assert_eq!(model["name"], "pooled");
    assert_eq!(model["versions"], json!(["1"]));
    let inputs: Vec<&str> = model["inputs"].as_array().unwrap().iter().map(|t| t["name"].as_str().unwrap()).collect();
    assert_eq!(inputs[0], "history_m");
    assert_eq!(model["inputs"][0]["datatype"], "FP32");
    assert_eq!(model["inputs"][0]["shape"], json!([-1, -1, 2]));
    assert_eq!(model["outputs"][0]["name"], "trajectories_m");
    assert_eq!(model["outputs"][0]["shape"], json!([-1, -1, -1, 2]));
    assert_eq!(server.get("/v2/models/pooled/versions/1").status, 200);
    assert_eq!(server.get("/v2/models/pooled/ready").status, 200);
    assert_eq!(server.get("/v2/models/physics-cv/ready").json()["ready"], true);

    let site = server.get(&format!("/v2/models/site-{LANE_SITE}")).json();
    let versions = site["versions"].as_array().unwrap();
    assert!(versions.contains(&json!("pooled")) && versions.contains(&json!("physics-cv")), "{site}");
    assert_eq!(server.get(&format!("/v2/models/site-{LANE_SITE}/ready")).json()["ready"], true);
    assert_eq!(server.get(&format!("/v2/models/site-{LANE_SITE}/versions/pooled/ready")).status, 200);

    for path in [
        "/v2/models/nope",
        "/v2/models/site-nope",
        "/v2/models/nope/ready",
        "/v2/models/pooled/versions/2",
        &format!("/v2/models/site-{LANE_SITE}/versions/nope"),
    ] {
        let r = server.get(path);
        assert_eq!(r.status, 404, "{path}: {}", r.text());
        assert!(!error_of(&r).is_empty());
    }
}

#[test]
fn infer_samples_what_v1_predict_samples() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let server = lane_server(data.path(), models.path());

    let r = server.post(&format!("/v2/models/site-{LANE_SITE}/infer"), &infer_body(json!({"horizon_steps": 10, "samples": 3, "seed": 11})));
    assert_eq!(r.status, 200, "{}", r.text());
    let answer = r.json();
    assert_eq!(answer["model_name"], format!("site-{LANE_SITE}"));
    assert_eq!(answer["id"], "req-7");
    assert_eq!(answer["parameters"]["seed"], 11);
    assert_eq!(answer["parameters"]["checkpoint_id"], "pooled");
    let traj = output(&answer, "trajectories_m");
    assert_eq!(traj["datatype"], "FP32");
    assert_eq!(traj["shape"], json!([1, 3, 10, 2]));
    assert_eq!(traj["data"].as_array().unwrap().len(), 60);
    assert_eq!(output(&answer, "headings_rad")["shape"], json!([1, 3, 10]));
    assert_eq!(output(&answer, "log_likelihood_nats")["shape"], json!([1, 3]));
    assert!(answer["outputs"].as_array().unwrap().iter().all(|o| o["name"] != "observed_future_nll_nats"), "no future was given");

    // The same scene and seed through /v1/predict: the same samples (to FP32 precision).
    let v1 = server.post("/v1/predict", &v1_body(10, 3, 11));
    assert_eq!(v1.status, 200, "{}", v1.text());
    let v1 = v1.json();
    assert_eq!(v1["served_by"]["checkpoint_id"], "pooled");
    let v1_xy: Vec<f64> = v1["targets"][0]["samples"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| {
            s["trajectory"]
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|p| [p["x_m"].as_f64().unwrap(), p["y_m"].as_f64().unwrap()])
                .collect::<Vec<_>>()
        })
        .collect();
    let oip_xy: Vec<f64> = traj["data"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(v1_xy.len(), oip_xy.len());
    for (a, b) in v1_xy.iter().zip(&oip_xy) {
        assert!((a - b).abs() < 1e-3 * a.abs().max(1.0), "v1 {a} vs OIP {b}");
    }
    let v1_ll = v1["targets"][0]["samples"][0]["log_likelihood"].as_f64().unwrap();
    let oip_ll = output(&answer, "log_likelihood_nats")["data"][0].as_f64().unwrap();
    assert!((v1_ll - oip_ll).abs() < 1e-3 * v1_ll.abs().max(1.0), "v1 {v1_ll} vs OIP {oip_ll}");

    // A checkpoint model with its site, only the outputs asked for, an observed future.
    let mut body = infer_body(json!({"site_id": LANE_SITE, "horizon_steps": 5, "samples": 2}));
    body["inputs"].as_array_mut().unwrap().push(json!({"name": "observed_future_m", "datatype": "FP32", "shape": [1, 5, 2],
        "data": lane_points(26, -20.0)[21..].concat()}));
    body["outputs"] = json!([{"name": "log_likelihood_nats"}, {"name": "observed_future_nll_nats"}]);
    let r = server.post("/v2/models/pooled/versions/1/infer", &body);
    assert_eq!(r.status, 200, "{}", r.text());
    let answer = r.json();
    assert_eq!(answer["model_version"], "1");
    assert_eq!(answer["parameters"]["reason"], "named in the request");
    let names: Vec<&str> = answer["outputs"].as_array().unwrap().iter().map(|o| o["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["log_likelihood_nats", "observed_future_nll_nats"]);
    assert!(output(&answer, "observed_future_nll_nats")["data"][0].as_f64().unwrap().is_finite());

    // The site model pinned to a physics checkpoint by version.
    let r = server.post(&format!("/v2/models/site-{LANE_SITE}/versions/physics-cv/infer"), &infer_body(json!({"samples": 4})));
    assert_eq!(r.status, 200, "{}", r.text());
    let answer = r.json();
    assert_eq!(answer["parameters"]["checkpoint_id"], "physics-cv");
    assert_eq!(output(&answer, "trajectories_m")["shape"], json!([1, 4, 20, 2]), "defaults: 20 steps");
}

#[test]
fn bad_input_is_400_naming_the_field_and_unknown_models_404() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let server = lane_server(data.path(), models.path());
    let path = format!("/v2/models/site-{LANE_SITE}/infer");
    let base = infer_body(json!({"seed": 1}));
    let with_input = |i: usize, key: &str, value: Value| {
        let mut b = base.clone();
        b["inputs"][i][key] = value;
        b
    };
    let mut cases: Vec<(&str, Value, &str)> = vec![
        ("wrong rank", with_input(0, "shape", json!([20, 2])), "inputs[0].shape"),
        ("three coordinates", with_input(0, "shape", json!([1, 21, 2, 1])), "inputs[0].shape"),
        ("shape and data disagree", with_input(0, "shape", json!([2, 21, 2])), "inputs[0].data"),
        ("a huge shape", with_input(0, "shape", json!([u64::MAX, 2, 2])), "inputs[0].shape"),
        ("NaN as a string", with_input(0, "data", json!([[[f64::NAN.to_string(), 0.0]], lane_points(20, -19.2)])), "inputs[0].data[0]"),
        ("out of range", with_input(0, "data", json!([[[1.0e9, 0.0]], lane_points(20, -19.2)])), "inputs[0].data[0]"),
        ("wrong datatype", with_input(0, "datatype", json!("INT64")), "inputs[0].datatype"),
        ("an unknown input", with_input(1, "name", json!("lidar")), "inputs[1].name"),
        ("a context tensor of 3 coordinates", with_input(1, "shape", json!([1, 20, 3])), "inputs[1].shape"),
        (
            "states of more groups than named",
            {
                let mut b = with_input(3, "shape", json!([2, 1]));
                b["inputs"][3]["data"] = json!([["G"], ["r"]]);
                b
            },
            "inputs[3].shape",
        ),
        ("a signal state that is no string", with_input(3, "data", json!([[1]])), "inputs[3].data[0]"),
        ("a history too short", with_input(0, "shape", json!([1, 10, 2])), "inputs[0].data"),
        ("too many samples", json!({"parameters": {"samples": 65}, "inputs": base["inputs"]}), "parameters.samples"),
        ("horizon 0", json!({"parameters": {"horizon_steps": 0}, "inputs": base["inputs"]}), "parameters.horizon_steps"),
        ("an unknown parameter", json!({"parameters": {"temperature": 1}, "inputs": base["inputs"]}), "parameters"),
        ("no history", json!({"inputs": []}), "inputs"),
        ("an unknown output", json!({"inputs": base["inputs"], "outputs": [{"name": "mode_probs"}]}), "outputs[0].name"),
        (
            "a future NLL without a future",
            json!({"inputs": base["inputs"], "outputs": [{"name": "observed_future_nll_nats"}]}),
            "outputs[0].name",
        ),
        ("another site", json!({"parameters": {"site_id": "elsewhere"}, "inputs": base["inputs"]}), "parameters.site_id"),
    ];
    let mut short = base.clone();
    short["inputs"][0] = json!({"name": "history_m", "datatype": "FP32", "shape": [1, 10, 2], "data": lane_points(10, -20.0).concat()});
    cases.push(("a 10-step history", short, "history_m[0]"));
    for (what, body, field) in cases {
        let r = server.post(&path, &body);
        assert_eq!(r.status, 400, "{what}: {}", r.text());
        let error = error_of(&r);
        assert!(error.starts_with(field), "{what}: {error:?} should name {field}");
    }

    // A bare NaN token is not JSON: 400 naming the body.
    let raw = base.to_string().replacen("-20.0", "NaN", 1);
    let r = server.request("POST", &path, &[("content-type", "application/json")], Some(raw.as_bytes()));
    assert_eq!(r.status, 400, "{}", r.text());
    assert!(error_of(&r).starts_with("body"));
    let r = server.request("POST", &path, &[("content-type", "text/plain")], Some(base.to_string().as_bytes()));
    assert_eq!(r.status, 415, "{}", r.text());
    error_of(&r);

    // A checkpoint model needs its site; unknown models and versions are 404.
    let r = server.post("/v2/models/pooled/infer", &base);
    assert_eq!(r.status, 400, "{}", r.text());
    assert!(error_of(&r).starts_with("parameters.site_id"));
    let r = server.post("/v2/models/pooled/infer", &infer_body(json!({"site_id": "nope"})));
    assert_eq!(r.status, 404, "{}", r.text());
    assert!(error_of(&r).starts_with("parameters.site_id"));
    for p in ["/v2/models/nope/infer", "/v2/models/site-nope/infer", "/v2/models/pooled/versions/9/infer"] {
        let r = server.post(p, &base);
        assert_eq!(r.status, 404, "{p}: {}", r.text());
        error_of(&r);
    }
    // Still serving; a number with no fractional part is an integer, as JSON Schema says.
    assert_eq!(server.post(&path, &base).status, 200);
    let r = server.post(&path, &infer_body(json!({"samples": 2.0, "horizon_steps": 5.0})));
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(output(&r.json(), "trajectories_m")["shape"], json!([1, 2, 5, 2]));
    let r = server.post(&path, &infer_body(json!({"samples": 2.5})));
    assert_eq!(r.status, 400, "{}", r.text());
    assert!(error_of(&r).starts_with("parameters.samples"), "{}", error_of(&r));
}
