//! Physics candidates over loopback against the real binary: on a lane where every car keeps
//! its speed, an `evaluate` job scores the sampled constant-velocity baseline on the same
//! validation scenarios as a tiny learned backbone, routing chooses it at the evaluated horizon
//! (keeping every candidate's evidence), and `/v1/predict` serves it with the learned model's
//! answer shape and a reason that says so; an unevaluated horizon stays with the pooled model.

mod common;

use std::time::Duration;

use common::{LANE_SITE, Server, lane_geometry, lane_history, lane_predict_request};
use phaseshift::data::{AgentClass, Recording, Sample, SignalChange, SignalLog, Track};
use phaseshift::geometry::SiteGeometry;
use phaseshift::registry::Registry;
use serde_json::json;

/// Ten minutes of cars entering the lane every 3 s at 8, 8.5 or 9 m/s and keeping that speed
/// (exact positions, logged heading and speed) under a signal that stays green.
fn cruising(geometry: &SiteGeometry) -> Recording {
    let tracks = (0..200)
        .map(|i| {
            let (t0, v) = (3.0 * i as f64, 8.0 + 0.5 * (i % 3) as f64);
            let samples = (0..)
                .map(|k| (t0 + 0.1 * k as f64, -50.0 + v * 0.1 * k as f64))
                .take_while(|&(_, x)| x <= 50.0)
                .map(|(t_s, x_m)| Sample { t_s, x_m, y_m: 0.0, heading_rad: Some(0.0), speed_mps: Some(v) })
                .collect();
            Track { id: format!("car{i}"), class: AgentClass::Car, samples }
        })
        .collect();
    Recording {
        site_id: LANE_SITE.into(),
        tracks,
        signals: vec![SignalLog { group_id: "1".into(), changes: vec![SignalChange { t_s: 0.0, raw_state: "G".into() }] }],
        signal_mapping: geometry.signal_mapping.clone(),
    }
}

#[test]
fn a_physics_baseline_that_beats_the_learned_model_is_routed_and_served() {
    let geometry = SiteGeometry::from_json(lane_geometry().to_string().as_bytes()).unwrap();
    let recording = cruising(&geometry);
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    // The site, ready, with its tracks stored (as after an induction job).
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap().block_on(async {
        let registry = Registry::open(data.path()).await.unwrap();
        assert!(registry.add_inducing_site(&recording).await.unwrap());
        registry.put_site_geometry(&geometry, "uploaded").await.unwrap();
    });
    common::train_tiny(&recording, &geometry, 100, models.path(), "pooled-lane", json!({"regime": "pooled", "source_sites": [LANE_SITE]}));
    let server = Server::start(data.path(), models.path(), &[]);

    // Both physics candidates are listed as checkpoints; before evidence the pooled model serves.
    let listed = server.get("/v1/checkpoints").json();
    let physics: Vec<&str> =
        listed.as_array().unwrap().iter().filter(|c| c["regime"] == "physics").map(|c| c["id"].as_str().unwrap()).collect();
    assert_eq!(physics, ["physics-cv", "physics-idm"], "{listed}");
    let routing = server.get(&format!("/v1/sites/{LANE_SITE}/routing")).json();
    for d in routing["decisions"].as_array().unwrap() {
        assert_eq!(d["checkpoint_id"], "pooled-lane", "{d}");
        let reason = d["reason"].as_str().unwrap();
        assert!(reason.contains("zero-shot") && reason.contains("physics-idm is no candidate"), "{reason}");
    }

    // Evaluate at 2 s: every routing candidate (pooled, physics-cv; no calibration, so no IDM).
    let r =
        server.post("/v1/jobs", &json!({"kind": "evaluate", "params": {"site_id": LANE_SITE, "horizons_steps": [20], "max_windows": 16}}));
    assert_eq!(r.status, 202, "{}", r.text());
    let job = server.wait_job(r.json()["id"].as_str().unwrap(), Duration::from_secs(300));
    assert_eq!(job["state"], "succeeded", "{job}");
    let evaluations = job["result"]["evaluations"].as_array().unwrap();
    let mut scored: Vec<&str> = evaluations.iter().map(|e| e["checkpoint_id"].as_str().unwrap()).collect();
    scored.sort_unstable();
    assert_eq!(scored, ["physics-cv", "pooled-lane"], "{job}");
    let by_id = |id: &str| evaluations.iter().find(|e| e["checkpoint_id"] == id).unwrap();
    let (learned, cv) = (by_id("pooled-lane"), by_id("physics-cv"));
    assert_eq!(learned["windows"], cv["windows"], "the same scenarios");
    let nll = |e: &serde_json::Value| e["metrics"]["nll"].as_f64().unwrap();
    eprintln!(
        "validation at 2 s: nll pooled {:.3}, physics-cv {:.3}; minADE pooled {}, physics-cv {}",
        nll(learned),
        nll(cv),
        learned["metrics"]["min_ade_m"],
        cv["metrics"]["min_ade_m"]
    );
    assert!(nll(cv) < nll(learned), "constant speed: CV must beat the learned model ({} vs {})", nll(cv), nll(learned));

    // Routing chose it at 20 steps and kept both candidates' evidence; 50 steps has none.
    let routing = server.get(&format!("/v1/sites/{LANE_SITE}/routing")).json();
    let decisions = routing["decisions"].as_array().unwrap();
    let d20 = decisions.iter().find(|d| d["horizon_steps"] == 20).unwrap();
    eprintln!("routing at 20 steps: {} ({})", d20["checkpoint_id"], d20["reason"]);
    assert_eq!(d20["checkpoint_id"], "physics-cv", "{d20}");
    assert!(
        d20["reason"].as_str().unwrap().contains("the physics baseline physics-cv beats every learned candidate (best: pooled-lane"),
        "{d20}"
    );
    let candidates = d20["candidates"].as_array().unwrap();
    assert_eq!(candidates.len(), 2, "{d20}");
    assert!(candidates.iter().all(|c| c["evidence_source"] == "evaluate_job" && c["objective_value"].as_f64().is_some()), "{d20}");
    let d50 = decisions.iter().find(|d| d["horizon_steps"] == 50).unwrap();
    assert_eq!(d50["checkpoint_id"], "pooled-lane", "{d50}");

    // /v1/predict at 2 s is served by physics-cv in the learned model's shape.
    let mut request = lane_predict_request();
    request["horizon_steps"] = json!(20);
    request["samples"] = json!(4);
    let future: Vec<_> = lane_history(40, 0.0)[20..].to_vec();
    request["targets"][0]["observed_future"] = json!(future);
    let r = server.post("/v1/predict", &request);
    assert_eq!(r.status, 200, "{}", r.text());
    let answer = r.json();
    assert_eq!(answer["served_by"]["checkpoint_id"], "physics-cv", "{answer}");
    assert_eq!(answer["served_by"]["regime"], "physics");
    assert!(answer["served_by"]["reason"].as_str().unwrap().contains("physics baseline"));
    let target = &answer["targets"][0];
    let samples = target["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 4);
    for s in samples {
        let trajectory = s["trajectory"].as_array().unwrap();
        assert_eq!(trajectory.len(), 20);
        assert!(s["log_likelihood"].as_f64().unwrap().is_finite(), "{s}");
        // 8 m/s from x = −4.8 m at t = 1.9 s: x = 11.2 m at t = 3.9 s, on the lane, within 3 sd
        // of the unmodelled acceleration's spread at 2 s: √Σ(σ_a·τ_k·dt)² over τ_k = 0.05 … 1.95 s
        // is 0.52 m along (σ_a 1 m/s²) and 0.26 m across (0.5 m/s²).
        let last = &trajectory[19];
        assert!((last["t_s"].as_f64().unwrap() - 3.9).abs() < 1e-9, "{last}");
        assert!((last["x_m"].as_f64().unwrap() - 11.2).abs() < 1.6 && last["y_m"].as_f64().unwrap().abs() < 0.8, "{last}");
    }
    let observed_nll = target["observed_future_nll"].as_f64().unwrap();
    assert!(observed_nll.is_finite() && observed_nll < 0.0, "an exact constant-speed future is likely: {observed_nll}");
    assert_eq!(target["observed_future_steps"], 20);
    // Seeded: the same request gives the same samples.
    assert_eq!(server.post("/v1/predict", &request).json()["targets"], answer["targets"]);
    // At 5 s the pooled model still serves (no evidence there).
    request["horizon_steps"] = json!(50);
    let r = server.post("/v1/predict", &request);
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["served_by"]["checkpoint_id"], "pooled-lane");
}
