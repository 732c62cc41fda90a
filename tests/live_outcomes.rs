//! Scoring from live outcomes over real HTTP: a routed prediction's id, the outcome a client
//! reports for it (checked like an observed future, stored once), its background scoring of
//! every candidate (the serving one from the samples it answered with), routing switching on
//! live evidence once enough outcomes count, outcomes taken from a later request's tracks, and
//! pending outcomes surviving a crash.

mod common;

use std::time::{Duration, Instant};

use common::{KEY, LANE_SITE, Server, lane_history, lane_predict_request, lane_server};
use serde_json::{Value, json};

/// What the ego of [`lane_predict_request`] did next: on at 8 m/s for the 10 steps after 1.9 s.
fn straight_on() -> Vec<Value> {
    lane_history(10, 2.0)
}

fn post_outcome(server: &Server, id: &str, body: &Value) -> common::Response {
    let bytes = body.to_string();
    server.request(
        "POST",
        &format!("/v1/predictions/{id}/outcome"),
        &[("Authorization", &format!("Bearer {KEY}")), ("Content-Type", "application/json")],
        Some(bytes.as_bytes()),
    )
}

fn predict(server: &Server, body: &Value) -> Value {
    let r = server.post("/v1/predict", body);
    assert_eq!(r.status, 200, "{}", r.text());
    r.json()
}

/// Polls the outcome of `id` until it is scored (or failed); it may not be stored yet when it
/// comes from a later request.
fn scored(server: &Server, id: &str) -> Value {
    let until = Instant::now() + Duration::from_secs(60);
    loop {
        let r = server.get(&format!("/v1/predictions/{id}/outcome"));
        assert!(r.status == 200 || r.status == 404, "{}", r.text());
        let v = if r.status == 200 { r.json() } else { Value::Null };
        if v["state"] == "scored" || v["state"] == "failed" {
            return v;
        }
        assert!(Instant::now() < until, "outcome of {id} not scored in time: {}", r.text());
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn field(r: &common::Response) -> String {
    r.json()["error"]["field"].as_str().unwrap_or_default().to_string()
}

#[test]
fn a_reported_outcome_is_checked_stored_once_and_scored_for_every_candidate() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let server = lane_server(data.path(), models.path());
    let answer = predict(&server, &lane_predict_request());
    let id = answer["prediction_id"].as_str().expect("a routed prediction has an id").to_string();
    assert!(id.starts_with("pr-"), "{id}");

    // Bad input: no key, unknown id, a target it did not predict, the wrong length, a wrong
    // time, a coordinate out of range; none of it is stored.
    let good = json!({"targets": [{"id": "ego", "observed_future": straight_on()}]});
    let r = server.request(
        "POST",
        &format!("/v1/predictions/{id}/outcome"),
        &[("Content-Type", "application/json")],
        Some(good.to_string().as_bytes()),
    );
    assert_eq!(r.status, 401, "{}", r.text());
    let r = post_outcome(&server, "pr-0000000000000000", &good);
    assert_eq!((r.status, field(&r)), (404, "id".to_string()), "{}", r.text());
    let r = post_outcome(&server, &id, &json!({"targets": [{"id": "lead", "observed_future": straight_on()}]}));
    assert_eq!((r.status, field(&r)), (422, "targets[0].id".to_string()), "{}", r.text());
    let r = post_outcome(&server, &id, &json!({"targets": [{"id": "ego", "observed_future": lane_history(9, 2.0)}]}));
    assert_eq!((r.status, field(&r)), (422, "targets[0].observed_future".to_string()), "{}", r.text());
    let r = post_outcome(&server, &id, &json!({"targets": [{"id": "ego", "observed_future": lane_history(10, 2.1)}]}));
    assert_eq!((r.status, field(&r)), (422, "targets[0].observed_future[0].t_s".to_string()), "{}", r.text());
    let mut far = straight_on();
    far[3]["x_m"] = json!(1.0e9);
    let r = post_outcome(&server, &id, &json!({"targets": [{"id": "ego", "observed_future": far}]}));
    assert_eq!((r.status, field(&r)), (422, "targets[0].observed_future[3].x_m".to_string()), "{}", r.text());
    let r = post_outcome(&server, &id, &json!({"targets": []}));
    assert_eq!((r.status, field(&r)), (422, "targets".to_string()), "{}", r.text());
    assert_eq!(server.get(&format!("/v1/predictions/{id}/outcome")).status, 404);

    let r = post_outcome(&server, &id, &good);
    assert_eq!(r.status, 202, "{}", r.text());
    assert_eq!(r.header("location"), Some(format!("/v1/predictions/{id}/outcome").as_str()));
    assert_eq!((r.json()["state"].as_str(), r.json()["targets"].as_u64()), (Some("pending"), Some(1)));
    let r = post_outcome(&server, &id, &good);
    assert_eq!((r.status, field(&r)), (409, "id".to_string()), "{}", r.text());

    let view = scored(&server, &id);
    assert_eq!(view["state"], "scored", "{view}");
    let scores = view["scores"].as_array().unwrap();
    let serving = answer["served_by"]["checkpoint_id"].as_str().unwrap();
    let ids: Vec<&str> = scores.iter().map(|s| s["checkpoint_id"].as_str().unwrap()).collect();
    assert!(ids.contains(&serving) && ids.contains(&"physics-cv"), "every candidate is scored: {ids:?}");
    assert!(!ids.contains(&"physics-idm"), "an uncalibrated IDM is no candidate: {ids:?}");
    // The serving checkpoint is scored on the very samples it answered with.
    let truth: Vec<[f64; 2]> = straight_on().iter().map(|s| [s["x_m"].as_f64().unwrap(), s["y_m"].as_f64().unwrap()]).collect();
    let served_min_ade = answer["targets"][0]["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let poses = s["trajectory"].as_array().unwrap();
            poses.iter().zip(&truth).map(|(p, g)| (p["x_m"].as_f64().unwrap() - g[0]).hypot(p["y_m"].as_f64().unwrap() - g[1])).sum::<f64>()
                / truth.len() as f64
        })
        .fold(f64::INFINITY, f64::min);
    let own = scores.iter().find(|s| s["checkpoint_id"] == serving).unwrap();
    assert_eq!(own["serving"], true);
    assert!((own["min_ade_m"].as_f64().unwrap() - served_min_ade).abs() < 1e-9, "{own} vs {served_min_ade}");
    for s in scores {
        assert_eq!(s["future_steps"], 10);
        assert!(s["min_ade_m"].as_f64().unwrap() >= 0.0 && s["nll"].as_f64().is_some_and(f64::is_finite), "{s}");
    }
    let metrics = server.get("/metrics").text();
    assert!(metrics.contains("phaseshift_live_scored_total"), "scoring is counted");
}

#[test]
fn routing_switches_on_live_evidence_once_enough_outcomes_count_and_later_requests_report_outcomes() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    common::ship_untrained(models.path(), "pooled");
    let server = Server::start(data.path(), models.path(), &["--live-min-outcomes", "3", "--objective", "min_ade"]);
    let r = server.post("/v1/sites", &json!({"site_id": LANE_SITE, "geometry": common::lane_geometry()}));
    assert_eq!(r.status, 201, "{}", r.text());
    let routed = |server: &Server| -> Value {
        let v = server.get(&format!("/v1/sites/{LANE_SITE}/routing")).json();
        v["decisions"].as_array().unwrap().iter().find(|d| d["horizon_steps"] == 20).cloned().unwrap()
    };
    assert_eq!(routed(&server)["basis"], "validation");

    let mut last = Value::Null;
    for k in 0..3 {
        let mut request = lane_predict_request();
        request["seed"] = json!(10 + k);
        let answer = predict(&server, &request);
        let id = answer["prediction_id"].as_str().unwrap().to_string();
        assert_eq!(post_outcome(&server, &id, &json!({"targets": [{"id": "ego", "observed_future": straight_on()}]})).status, 202);
        last = scored(&server, &id);
        if k < 2 {
            assert_eq!(routed(&server)["basis"], "validation", "{} outcomes do not count yet", k + 1);
        }
    }
    assert_eq!(last["routed_horizon_steps"], 20);
    let decision = routed(&server);
    assert_eq!(decision["basis"], "live", "{decision}");
    let candidates = decision["candidates"].as_array().unwrap();
    let best = candidates
        .iter()
        .filter(|c| c["live_outcomes"] == 3)
        .min_by(|a, b| a["live_objective_value"].as_f64().unwrap().total_cmp(&b["live_objective_value"].as_f64().unwrap()))
        .unwrap();
    assert!(candidates.iter().filter(|c| c["live_outcomes"] == 3).count() >= 2, "{decision}");
    assert_eq!(decision["checkpoint_id"], best["checkpoint_id"], "{decision}");
    assert!(decision["reason"].as_str().unwrap().contains("over 3 outcomes"), "{decision}");
    let answer = predict(&server, &lane_predict_request());
    assert_eq!(answer["served_by"]["checkpoint_id"], best["checkpoint_id"], "{answer}");

    // A later request whose ego history covers the horizon reports the outcome by itself.
    let id = answer["prediction_id"].as_str().unwrap().to_string();
    let mut later = lane_predict_request();
    later["targets"][0]["history"] = json!(lane_history(30, 0.0));
    predict(&server, &later);
    let view = scored(&server, &id);
    assert_eq!(view["state"], "scored", "{view}");
    assert!(view["scores"].as_array().unwrap().iter().all(|s| s["target_id"] == "ego"), "{view}");
    let r = post_outcome(&server, &id, &json!({"targets": [{"id": "ego", "observed_future": straight_on()}]}));
    assert_eq!(r.status, 409, "taken already: {}", r.text());
}

#[test]
fn pending_outcomes_survive_a_crash_and_are_scored_after_the_restart() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    common::ship_untrained(models.path(), "pooled");
    // A scorer held to 1 % of a core sleeps for seconds after its first outcome: the others are
    // still pending (or being scored) when the process dies.
    let mut server = Server::start(data.path(), models.path(), &["--live-cpu-share", "0.01"]);
    let r = server.post("/v1/sites", &json!({"site_id": LANE_SITE, "geometry": common::lane_geometry()}));
    assert_eq!(r.status, 201, "{}", r.text());
    let mut ids = Vec::new();
    for _ in 0..3 {
        let id = predict(&server, &lane_predict_request())["prediction_id"].as_str().unwrap().to_string();
        assert_eq!(post_outcome(&server, &id, &json!({"targets": [{"id": "ego", "observed_future": straight_on()}]})).status, 202);
        ids.push(id);
    }
    let states: Vec<Value> = ids.iter().map(|id| server.get(&format!("/v1/predictions/{id}/outcome")).json()["state"].clone()).collect();
    assert!(states.iter().any(|s| s != "scored"), "some outcome is still unscored at the crash: {states:?}");
    server.kill9();
    let server = Server::start(data.path(), models.path(), &[]);
    for id in &ids {
        assert_eq!(scored(&server, id)["state"], "scored", "{id}");
    }
}
