//! The service refuses bad input with the right 4xx naming the field and stays healthy; every
//! mutation needs a key (401 without, 403 with a wrong one); a `kill -9` during a job, then a
//! restart, keeps sites, checkpoints and the job record, and the job does not stay `running`: a
//! killed fine-tune resumes from its last completed epoch and registers its specialist; the IDM
//! calibration is stored with the site.

mod common;

use std::time::Duration;

use common::{KEY, Server, lane_geometry as geometry, lane_history as history, lane_predict_request as valid};
use serde_json::{Value, json};

const SITE: &str = common::LANE_SITE;

/// `v` with the value at JSON pointer `pointer` set (an object key is added when missing).
fn with(mut v: Value, pointer: &str, value: Value) -> Value {
    let (parent, key) = pointer.rsplit_once('/').unwrap();
    let slot = v.pointer_mut(parent).unwrap_or_else(|| panic!("no {parent}"));
    match slot {
        Value::Object(map) => {
            map.insert(key.to_string(), value);
        }
        other => *other.pointer_mut(&format!("/{key}")).unwrap_or_else(|| panic!("no {pointer}")) = value,
    }
    v
}

#[test]
fn bad_input_gets_the_right_4xx_and_mutations_need_a_key() {
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    common::ship_untrained(models.path(), "pooled-untrained");
    let server = Server::start(data.path(), models.path(), &[]);
    let r = server.post("/v1/sites", &json!({"site_id": SITE, "geometry": geometry()}));
    assert_eq!(r.status, 201, "{}", r.text());
    let ok = server.post("/v1/predict", &valid());
    assert_eq!(ok.status, 200, "{}", ok.text());
    let answer = ok.json();
    assert_eq!(answer["targets"][0]["samples"].as_array().unwrap().len(), 3);
    assert_eq!(answer["served_by"]["checkpoint_id"], "pooled-untrained");

    let raw = |path: &str, ct: &str, body: &[u8]| {
        server.request("POST", path, &[("content-type", ct), ("authorization", &format!("Bearer {KEY}"))], Some(body))
    };
    let mut history_gap = history(20, 0.0);
    history_gap[10]["t_s"] = json!(1.05);
    let mut decreasing = valid()["context"]["tracks"][0].clone();
    decreasing["samples"][3]["t_s"] = json!(0.0);
    let big = vec![b' '; 5 << 20];
    // Over the JSON registration limit (64 MiB), though multipart uploads may be larger.
    let big_site = vec![b' '; (64 << 20) + 1];
    // (what, answer, expected status, expected field)
    let cases: Vec<(&str, common::Response, u16, &str)> = vec![
        ("malformed JSON", raw("/v1/predict", "application/json", b"{\"site_id\": "), 400, "body"),
        ("NaN literal", raw("/v1/predict", "application/json", br#"{"site_id":"lane","horizon_steps":NaN}"#), 400, "body"),
        ("wrong content type", raw("/v1/predict", "text/plain", b"{}"), 415, "content-type"),
        ("missing field", server.post("/v1/predict", &json!({"site_id": SITE, "horizon_steps": 10, "targets": []})), 422, "samples"),
        ("unknown field", server.post("/v1/predict", &with(valid(), "/seed", json!(1)).as_object().map(|o| {
            let mut o = o.clone(); o.insert("horizon_s".into(), json!(1)); Value::Object(o) }).unwrap()), 422, "horizon_s"),
        ("horizon 0", server.post("/v1/predict", &with(valid(), "/horizon_steps", json!(0))), 422, "horizon_steps"),
        ("horizon beyond 10 s", server.post("/v1/predict", &with(valid(), "/horizon_steps", json!(101))), 422, "horizon_steps"),
        ("negative horizon", server.post("/v1/predict", &with(valid(), "/horizon_steps", json!(-5))), 422, "horizon_steps"),
        ("samples 0", server.post("/v1/predict", &with(valid(), "/samples", json!(0))), 422, "samples"),
        ("samples 65", server.post("/v1/predict", &with(valid(), "/samples", json!(65))), 422, "samples"),
        ("samples as string", server.post("/v1/predict", &with(valid(), "/samples", json!("3"))), 422, "samples"),
        ("no targets", server.post("/v1/predict", &with(valid(), "/targets", json!([]))), 422, "targets"),
        ("short history", server.post("/v1/predict", &with(valid(), "/targets/0/history", json!(history(19, 0.0)))), 422, "targets[0].history"),
        ("history gap", server.post("/v1/predict", &with(valid(), "/targets/0/history", json!(history_gap))), 422, "targets[0].history[10].t_s"),
        ("overflowing number", raw("/v1/predict", "application/json", serde_json::to_string(&valid()).unwrap().replace("\"y_m\":0.0", "\"y_m\":1e999").as_bytes()), 400, "body"),
        ("huge coordinate", server.post("/v1/predict", &with(valid(), "/targets/0/history/3/x_m", json!(1e300))), 422, "targets[0].history[3].x_m"),
        ("unknown site", server.post("/v1/predict", &with(valid(), "/site_id", json!("nowhere"))), 404, "site_id"),
        ("unknown class", server.post("/v1/predict", &with(valid(), "/targets/0/class", json!("spaceship"))), 422, "targets[0].class"),
        ("pedestrian target", server.post("/v1/predict", &with(valid(), "/targets/0/class", json!("pedestrian"))), 422, "targets[0].class"),
        ("duplicate ids", server.post("/v1/predict", &with(valid(), "/targets/0/id", json!("lead"))), 422, "targets[0].id"),
        ("future too long", server.post("/v1/predict", &with(valid(), "/targets/0/observed_future", json!(history(11, 2.0)))), 422, "targets[0].observed_future"),
        ("future not next step", server.post("/v1/predict", &with(valid(), "/targets/0/observed_future", json!(history(5, 2.5)))), 422, "targets[0].observed_future[0].t_s"),
        ("context time decreasing", server.post("/v1/predict", &with(valid(), "/context/tracks/0", decreasing)), 422, "context.tracks[0].samples[3]"),
        ("body over the limit", raw("/v1/predict", "application/json", &big), 413, "body"),
        ("site JSON over its limit", raw("/v1/sites", "application/json", &big_site), 413, "body"),
        ("geometry without movements", server.post("/v1/sites", &json!({"site_id": "g2", "geometry": with(with(geometry(), "/movements", json!([])), "/site_id", json!("g2"))})), 422, "geometry.movements"),
        ("site id with a path", server.post("/v1/sites", &json!({"site_id": "../x", "geometry": geometry()})), 422, "site_id"),
        ("site already registered", server.post("/v1/sites", &json!({"site_id": SITE, "geometry": geometry()})), 409, "site_id"),
        ("geometry and recording", server.post("/v1/sites", &json!({"site_id": "g3", "geometry": geometry(), "recording": {}})), 422, "geometry"),
        ("recording with NaN-free but bad time", server.post("/v1/sites", &json!({"site_id": "g4", "recording": {"site_id": "g4",
            "tracks": [{"id": "a", "class": "car", "samples": [{"t_s": 1.0, "x_m": 0.0, "y_m": 0.0}, {"t_s": 0.5, "x_m": 1.0, "y_m": 0.0}]}]}})), 422, "recording.tracks[id=a].samples[1]"),
        ("unknown job kind", server.post("/v1/jobs", &json!({"kind": "mine_bitcoin", "params": {}})), 422, "kind"),
        ("job for an unknown site", server.post("/v1/jobs", &json!({"kind": "reroute", "params": {"site_id": "nowhere"}})), 404, "params.site_id"),
        ("evaluate at horizon 0", server.post("/v1/jobs", &json!({"kind": "evaluate", "params": {"site_id": SITE, "horizons_steps": [20, 0]}})), 422, "params.horizons_steps[1]"),
        ("evaluate an unknown checkpoint", server.post("/v1/jobs", &json!({"kind": "evaluate", "params": {"site_id": SITE, "checkpoint_ids": ["nope"]}})), 404, "params.checkpoint_ids[0]"),
        ("evaluate a site without tracks", server.post("/v1/jobs", &json!({"kind": "evaluate", "params": {"site_id": SITE}})), 409, "params.site_id"),
        ("unknown job parameter", server.post("/v1/jobs", &json!({"kind": "reroute", "params": {"site_id": SITE, "colour": 1}})), 422, "params.colour"),
        ("calibrate on no windows", server.post("/v1/jobs", &json!({"kind": "calibrate_idm", "params": {"site_id": SITE, "windows": 0}})), 422, "params.windows"),
        ("calibrate a site without tracks", server.post("/v1/jobs", &json!({"kind": "calibrate_idm", "params": {"site_id": SITE}})), 409, "params.site_id"),
        ("fine-tune zero epochs", server.post("/v1/jobs", &json!({"kind": "fine_tune", "params": {"site_id": SITE, "max_epochs": 0}})), 422, "params.max_epochs"),
        ("fine-tune by steps", server.post("/v1/jobs", &json!({"kind": "fine_tune", "params": {"site_id": SITE, "steps": 10}})), 422, "params.steps"),
        ("fine-tune learning rate", server.post("/v1/jobs", &json!({"kind": "fine_tune", "params": {"site_id": SITE, "learning_rate": -1.0}})), 422, "params.learning_rate"),
        ("unknown job", server.get("/v1/jobs/job-404"), 404, "id"),
        ("unknown checkpoint", server.get("/v1/checkpoints/nope"), 404, "id"),
        ("unknown site page", server.get("/v1/sites/nope"), 404, "id"),
        ("unknown route", server.get("/v2/everything"), 404, "path"),
    ];
    assert!(cases.len() >= 20);
    for (what, r, status, field) in &cases {
        assert_eq!(r.status, *status, "{what}: {}", r.text());
        let body = r.json();
        assert_eq!(body["error"]["field"], *field, "{what}: {body}");
        assert!(body["error"]["code"].is_string() && body["error"]["message"].is_string(), "{what}: {body}");
    }
    // Still healthy, and still serving.
    assert_eq!(server.get("/health").status, 200);
    assert_eq!(server.post("/v1/predict", &valid()).status, 200);

    // Mutations: 401 without a key, 403 with a wrong one, accepted with either header.
    let geometry2 = with(geometry(), "/site_id", json!("k2"));
    let body = serde_json::to_vec(&json!({"site_id": "k2", "geometry": geometry2})).unwrap();
    let json_ct = ("content-type", "application/json");
    for (path, method) in [("/v1/sites", "POST"), ("/v1/jobs", "POST"), ("/v1/jobs/job-x", "DELETE")] {
        let none = server.request(method, path, &[json_ct], Some(&body));
        assert_eq!(none.status, 401, "{method} {path}: {}", none.text());
        assert_eq!(none.json()["error"]["code"], "unauthorized");
        let wrong = server.request(method, path, &[json_ct, ("authorization", "Bearer not-a-key")], Some(&body));
        assert_eq!(wrong.status, 403, "{method} {path}: {}", wrong.text());
        assert_eq!(wrong.json()["error"]["code"], "forbidden");
    }
    assert_eq!(server.get("/v1/sites/k2").status, 404, "a refused mutation changed nothing");
    let accepted = server.request("POST", "/v1/sites", &[json_ct, ("x-api-key", "second-key")], Some(&body));
    assert_eq!(accepted.status, 201, "{}", accepted.text());
    // The spec and docs are served.
    let spec = server.get("/openapi.json").json();
    assert!(spec["paths"]["/v1/predict"]["post"].is_object());
    assert_eq!(server.get("/docs/").status, 200);
}

#[test]
fn kill_9_during_a_job_then_restart_keeps_everything_and_resumes_it() {
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    common::ship_untrained(models.path(), "pooled-untrained");
    let mut recording = phaseshift::benchmark::fixture::four_leg(8, 40.0, 1.1, [40.0, 90.0], (1, 2), 2).recording;
    recording.site_id = "big".into();
    let mut server = Server::start(data.path(), models.path(), &[]);
    assert_eq!(server.post("/v1/sites", &json!({"site_id": SITE, "geometry": geometry()})).status, 201);
    let r = server.post("/v1/sites", &json!({"site_id": "big", "recording": serde_json::to_value(&recording).unwrap()}));
    assert_eq!(r.status, 202, "{}", r.text());
    let job_id = r.json()["job"]["id"].as_str().unwrap().to_string();
    let t0 = std::time::Instant::now();
    loop {
        let state = server.get(&format!("/v1/jobs/{job_id}")).json()["state"].as_str().unwrap().to_string();
        if state == "running" {
            break;
        }
        assert_eq!(state, "queued", "the job ended before it could be killed: make the fixture longer");
        assert!(t0.elapsed() < Duration::from_secs(30));
        std::thread::sleep(Duration::from_millis(20));
    }
    server.kill9();
    let checkpoints_before = std::fs::read_dir(data.path().join("checkpoints")).unwrap().count();

    let server = Server::start(data.path(), models.path(), &[]);
    assert_eq!(server.get(&format!("/v1/sites/{SITE}")).json()["status"], "ready");
    assert!(server.get("/v1/sites/big").status == 200);
    assert_eq!(common::learned_checkpoints(&server.get("/v1/checkpoints").json()).len(), 1);
    assert_eq!(std::fs::read_dir(data.path().join("checkpoints")).unwrap().count(), checkpoints_before);
    let job = server.wait_job(&job_id, Duration::from_secs(300));
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "{job}");
    assert!(job["error"].as_str().unwrap().contains("interrupted"), "{job}");
    assert_eq!(server.get("/v1/sites/big").json()["status"], "ready");

    // A fine-tune killed after its first epoch resumes from it after the restart, registers a
    // specialist for the site with its validation metrics, which routing then considers.
    let mut server = server;
    let params = json!({"site_id": "big", "windows": 64, "validation_windows": 32, "max_epochs": 30, "patience_epochs": 30});
    let r = server.post("/v1/jobs", &json!({"kind": "fine_tune", "params": params}));
    assert_eq!(r.status, 202, "{}", r.text());
    let tune_id = r.json()["id"].as_str().unwrap().to_string();
    let run_state = data.path().join("jobs").join(&tune_id).join("run/state.json");
    let t0 = std::time::Instant::now();
    while !run_state.exists() {
        assert!(t0.elapsed() < Duration::from_secs(120), "the fine-tune never completed an epoch");
        std::thread::sleep(Duration::from_millis(20));
    }
    server.kill9();
    let server = Server::start(data.path(), models.path(), &[]);
    let job = server.wait_job(&tune_id, Duration::from_secs(300));
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["attempts"], 2, "{job}");
    assert!(job["error"].as_str().unwrap().contains("last completed epoch"), "{job}");
    let resumed = job["result"]["resumed_from_epoch"].as_u64().unwrap();
    assert!(resumed >= 1, "{job}");
    assert!(job["result"]["fit"]["history"].as_array().unwrap().len() as u64 > resumed, "{job}");
    assert!(!data.path().join("jobs").join(&tune_id).exists(), "the run directory is removed");
    let id = job["result"]["checkpoint_id"].as_str().unwrap();
    let ckpt = server.get(&format!("/v1/checkpoints/{id}")).json();
    assert_eq!(ckpt["regime"], "fine_tuned");
    assert_eq!(ckpt["target_site"], "big");
    assert_eq!(ckpt["window_counts"]["big"], 64);
    assert!(ckpt["val_metrics"]["20"]["min_ade_m"].as_f64().unwrap().is_finite(), "{ckpt}");
    let routing = server.get("/v1/sites/big/routing").json();
    for d in routing["decisions"].as_array().unwrap() {
        assert!(d["candidates"].as_array().unwrap().iter().any(|c| c["checkpoint_id"] == id), "{d}");
    }

    // The IDM calibration stores the site's posterior means with the diagnostics.
    let r = server.post(
        "/v1/jobs",
        &json!({"kind": "calibrate_idm", "params": {"site_id": "big", "windows": 20, "warmup_iterations": 300, "sample_iterations": 50}}),
    );
    assert_eq!(r.status, 202, "{}", r.text());
    let job = server.wait_job(r.json()["id"].as_str().unwrap(), Duration::from_secs(300));
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["result"]["calibration"]["diagnostics"]["parameters"].as_array().unwrap().len(), 6, "{job}");
    let idm = &server.get("/v1/sites/big").json()["idm"];
    assert!(idm["posterior_mean"]["v0_mps"].as_f64().unwrap() > 0.0, "{idm}");
    assert!(idm["max_r_hat"].as_f64().unwrap().is_finite(), "{idm}");
    // It keeps posterior draws: the sampled IDM is scored there and becomes a routing candidate.
    let params = json!({"site_id": "big", "checkpoint_ids": ["physics-idm"], "horizons_steps": [20], "max_windows": 8});
    let r = server.post("/v1/jobs", &json!({"kind": "evaluate", "params": params}));
    assert_eq!(r.status, 202, "{}", r.text());
    let job = server.wait_job(r.json()["id"].as_str().unwrap(), Duration::from_secs(300));
    assert_eq!(job["state"], "succeeded", "{job}");
    let evaluation = &job["result"]["evaluations"][0];
    assert_eq!(evaluation["checkpoint_id"], "physics-idm", "{job}");
    assert!(evaluation["metrics"]["nll"].as_f64().unwrap().is_finite(), "{evaluation}");
    let routing = server.get("/v1/sites/big/routing").json();
    let d20 = routing["decisions"].as_array().unwrap().iter().find(|d| d["horizon_steps"] == 20).unwrap();
    assert!(
        d20["candidates"].as_array().unwrap().iter().any(|c| c["checkpoint_id"] == "physics-idm" && c["objective_value"].is_f64()),
        "{d20}"
    );
    assert!(!d20["reason"].as_str().unwrap().contains("physics-idm is no candidate"), "{d20}");

    // A running fine-tune stops at its next update when cancelled, leaving nothing behind.
    let r = server.post("/v1/jobs", &json!({"kind": "fine_tune", "params": {"site_id": "big", "windows": 64, "validation_windows": 8, "max_epochs": 1000, "patience_epochs": 1000}}));
    let cancel_id = r.json()["id"].as_str().unwrap().to_string();
    let t0 = std::time::Instant::now();
    while server.get(&format!("/v1/jobs/{cancel_id}")).json()["progress"].as_f64().unwrap() <= 0.0 {
        assert!(t0.elapsed() < Duration::from_secs(120), "the fine-tune never progressed");
        std::thread::sleep(Duration::from_millis(50));
    }
    let r = server.request("POST", &format!("/v1/jobs/{cancel_id}/cancel"), &[("authorization", &format!("Bearer {KEY}"))], None);
    assert_eq!(r.status, 200, "{}", r.text());
    let job = server.wait_job(&cancel_id, Duration::from_secs(60));
    assert_eq!(job["state"], "cancelled", "{job}");
    assert!(!data.path().join("jobs").join(&cancel_id).exists(), "the run directory is removed");
    let again = server.request("POST", &format!("/v1/jobs/{cancel_id}/cancel"), &[("authorization", &format!("Bearer {KEY}"))], None);
    assert_eq!((again.status, again.json()["error"]["field"].clone()), (409, json!("id")), "an ended job: {}", again.text());
    let unknown = server.request("POST", "/v1/jobs/no-such-job/cancel", &[("authorization", &format!("Bearer {KEY}"))], None);
    assert_eq!(unknown.status, 404, "{}", unknown.text());
    assert_eq!(common::learned_checkpoints(&server.get("/v1/checkpoints").json()).len(), 2, "the pooled model and one specialist");
}

/// Not a test: writes an untrained checkpoint of the `cpu` preset (the size the shipped models
/// use) as a pooled model into `$PHASESHIFT_LOADTEST_MODELS`, for `load-tests/run.sh` when no
/// trained weights are shipped. Latency depends on the architecture, not on the weights.
#[test]
#[ignore]
fn write_load_test_checkpoint() {
    use candle_core::{DType, Device};
    use phaseshift::checkpoint::{CheckpointMeta, save_checkpoint};
    use phaseshift::model::{ModelConfig, PhaseShift};
    let dir = std::path::PathBuf::from(std::env::var("PHASESHIFT_LOADTEST_MODELS").expect("PHASESHIFT_LOADTEST_MODELS"));
    let cfg = ModelConfig::cpu();
    let (_, varmap) = PhaseShift::init(&cfg, 0, DType::F32, &Device::Cpu).unwrap();
    save_checkpoint(&dir.join("pooled-cpu-untrained"), &varmap, &CheckpointMeta::new("cpu", &cfg, json!({"regime": "pooled"}))).unwrap();
    std::fs::create_dir_all(dir.join("sites")).unwrap();
    std::fs::write(dir.join("sites/lane.json"), serde_json::to_vec_pretty(&geometry()).unwrap()).unwrap();
}

/// Not a test: writes the `big` fixture site's registration body (`{site_id, recording}`, 40
/// simulated minutes of a four-leg intersection) to `$PHASESHIFT_FIXTURE_SITE`, for trying the
/// training jobs by hand against a server with the shipped models.
#[test]
#[ignore]
fn write_fixture_site() {
    let path = std::env::var("PHASESHIFT_FIXTURE_SITE").expect("PHASESHIFT_FIXTURE_SITE");
    let mut recording = phaseshift::benchmark::fixture::four_leg(8, 40.0, 1.1, [40.0, 90.0], (1, 2), 2).recording;
    recording.site_id = "big".into();
    std::fs::write(path, serde_json::to_vec(&json!({"site_id": "big", "recording": recording})).unwrap()).unwrap();
}

#[test]
fn a_sumo_upload_registers_a_site_and_bad_uploads_name_the_part() {
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    let server = Server::start(data.path(), models.path(), &[]);
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sumo");
    let fcd = std::fs::read(fixtures.join("fcd.parquet")).unwrap();
    let tls = std::fs::read(fixtures.join("tls.xml")).unwrap();
    let key = format!("Bearer {KEY}");
    let post = |parts: &[(&str, Option<&str>, &[u8])]| {
        let (ct, body) = common::multipart(parts);
        server.request("POST", "/v1/sites", &[("content-type", &ct), ("authorization", &key)], Some(&body))
    };
    let r = post(&[
        ("site_id", None, b"sumo-small"),
        ("format", None, b"sumo"),
        ("fcd", Some("fcd.parquet"), &fcd),
        ("tls", Some("tls.xml"), &tls),
    ]);
    assert_eq!(r.status, 202, "{}", r.text());
    let answer = r.json();
    assert_eq!(answer["site"]["status"], "inducing");
    let job = server.wait_job(answer["job"]["id"].as_str().unwrap(), Duration::from_secs(120));
    // 30 simulated seconds may be too little to induce movements; either way the job ends and
    // says why, and the site follows it.
    let site = server.get("/v1/sites/sumo-small").json();
    match job["state"].as_str().unwrap() {
        "succeeded" => assert_eq!(site["status"], "ready"),
        "failed" => {
            assert_eq!(site["status"], "failed");
            assert!(site["error"].is_string() && job["error"].is_string());
        }
        other => panic!("job ended {other}: {job}"),
    }
    let bad = [
        (post(&[("site_id", None, b"s2"), ("format", None, b"sumo"), ("fcd", Some("fcd.xml"), b"<not-fcd/>")]), 422, "fcd"),
        (post(&[("site_id", None, b"s3"), ("format", None, b"vissim")]), 422, "format"),
        (post(&[("site_id", None, b"s4"), ("format", None, b"sumo")]), 422, "fcd"),
        (post(&[("format", None, b"sind"), ("tracks", Some("t.csv"), b"x")]), 422, "site_id"),
        (post(&[("site_id", None, b"s5"), ("colour", None, b"red")]), 422, "colour"),
    ];
    for (r, status, field) in bad {
        assert_eq!(r.status, status, "{}", r.text());
        assert_eq!(r.json()["error"]["field"], field, "{}", r.text());
    }
    assert_eq!(server.get("/health").status, 200);
}
