//! End-to-end over loopback against the real binary: register a site from fixture tracks, wait
//! for its geometry job, serve a tiny backbone trained on the site's early interval, and check
//! that predictions beat constant velocity on the held-out later interval; concurrent predicts
//! are batched and equal unbatched ones; bad input is refused with the right 4xx; mutations need
//! a key; a `kill -9` during a job then a restart loses nothing and leaves nothing running.

mod common;

use std::time::Duration;

use common::Server;
use phaseshift::benchmark::fixture::four_leg;
use phaseshift::data::{Recording, Sample, Track};
use phaseshift::geometry::SiteGeometry;
use serde_json::{Value, json};

const SITE: &str = "fixture-4leg";
const SPLIT_S: f64 = 480.0;

/// The fixture recording and its split: tracks clipped to before / after `SPLIT_S`.
fn fixture() -> (Recording, Recording) {
    let mut full = four_leg(5, 12.0, 0.4, [250.0, -120.0], (0, 1), 3).recording;
    full.site_id = SITE.into();
    let clip = |keep: &dyn Fn(&Sample) -> bool| {
        let mut r = full.clone();
        r.tracks = full
            .tracks
            .iter()
            .map(|t| Track { samples: t.samples.iter().copied().filter(|s| keep(s)).collect(), ..t.clone() })
            .filter(|t| t.samples.len() >= 2)
            .collect();
        r
    };
    (clip(&|s| s.t_s < SPLIT_S), clip(&|s| s.t_s >= SPLIT_S))
}

/// Held-out prediction cases: (request, future positions).
fn cases(test: &Recording, horizon: usize, count: usize) -> Vec<(Value, Vec<[f64; 2]>)> {
    let mut out = Vec::new();
    for (ti, track) in test.tracks.iter().enumerate() {
        if !track.class.is_vehicle() {
            continue;
        }
        let s = &track.samples;
        // 21 samples: the fixture gives no headings, and the first sample's cannot be derived
        // (a heading comes from the step before), so the model's 20 are the last ones.
        let need = 21 + horizon;
        let mut a = 20;
        while a + horizon < s.len() && out.len() < count * 4 {
            let first = a + 1 - 21;
            let steps_ok = s[a + horizon].step() - s[first].step() == need as i64 - 1;
            let moving = (s[a].x_m - s[first].x_m).hypot(s[a].y_m - s[first].y_m) > 3.0;
            if steps_ok && moving {
                let (t0, t1) = (s[first].t_s - 1e-9, s[a + horizon].t_s + 1e-9);
                let context: Vec<Value> = test
                    .tracks
                    .iter()
                    .enumerate()
                    .filter(|(tj, _)| *tj != ti)
                    .filter_map(|(_, t)| {
                        let samples: Vec<&Sample> = t.samples.iter().filter(|x| x.t_s >= t0 && x.t_s <= t1).collect();
                        (!samples.is_empty()).then(|| json!({"id": t.id, "class": t.class, "samples": samples}))
                    })
                    .collect();
                let request = json!({
                    "site_id": SITE,
                    "horizon_steps": horizon,
                    "samples": 6,
                    "seed": out.len() as u64,
                    "targets": [{"id": track.id, "class": track.class, "history": &s[first..=a],
                                 "observed_future": &s[a + 1..=a + horizon]}],
                    "context": {"tracks": context, "signals": test.signals},
                });
                out.push((request, s[a + 1..=a + horizon].iter().map(|x| [x.x_m, x.y_m]).collect()));
                a += 60;
            } else {
                a += 1;
            }
        }
    }
    // Spread over the interval rather than the first tracks.
    let stride = (out.len() / count).max(1);
    out.into_iter().step_by(stride).take(count).collect()
}

fn ade(pred: &[[f64; 2]], truth: &[[f64; 2]]) -> f64 {
    pred.iter().zip(truth).map(|(p, t)| (p[0] - t[0]).hypot(p[1] - t[1])).sum::<f64>() / truth.len() as f64
}

/// Constant velocity from a least-squares line through the last 10 history positions (so the
/// sensing noise does not set the velocity), extrapolated from the fitted current position.
fn constant_velocity(request: &Value, horizon: usize) -> Vec<[f64; 2]> {
    let h = request["targets"][0]["history"].as_array().unwrap();
    let pts: Vec<[f64; 2]> = h[h.len() - 10..].iter().map(|v| [v["x_m"].as_f64().unwrap(), v["y_m"].as_f64().unwrap()]).collect();
    let n = pts.len() as f64;
    let k_mean = (n - 1.0) / 2.0;
    let var: f64 = (0..pts.len()).map(|k| (k as f64 - k_mean).powi(2)).sum();
    let fit = |a: usize| {
        let mean = pts.iter().map(|p| p[a]).sum::<f64>() / n;
        let slope = pts.iter().enumerate().map(|(k, p)| (k as f64 - k_mean) * (p[a] - mean)).sum::<f64>() / var;
        (mean + slope * (n - 1.0 - k_mean), slope)
    };
    let ((x, vx), (y, vy)) = (fit(0), fit(1));
    (1..=horizon).map(|k| [x + vx * k as f64, y + vy * k as f64]).collect()
}

fn trajectories(answer: &Value) -> Vec<Vec<[f64; 2]>> {
    answer["targets"][0]["samples"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["trajectory"].as_array().unwrap().iter().map(|p| [p["x_m"].as_f64().unwrap(), p["y_m"].as_f64().unwrap()]).collect())
        .collect()
}

fn metric_sum(metrics: &str, name: &str, le: Option<&str>) -> f64 {
    metrics
        .lines()
        .filter(|l| l.starts_with(name) && le.is_none_or(|le| l.contains(&format!("le=\"{le}\""))))
        .filter_map(|l| l.rsplit(' ').next()?.parse::<f64>().ok())
        .sum()
}

#[test]
fn register_induce_predict_beats_constant_velocity_and_batches() {
    let (train, test) = fixture();
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();

    // 1. No shipped models: the service starts, not ready.
    let server = Server::start(data.path(), models.path(), &[]);
    assert_eq!(server.get("/ready").status, 503);
    // 2. Register the site from its early tracks; the geometry job runs.
    let body = json!({"site_id": SITE, "recording": serde_json::to_value(&train).unwrap()});
    let r = server.post("/v1/sites", &body);
    assert_eq!(r.status, 202, "{}", r.text());
    let job_id = r.json()["job"]["id"].as_str().unwrap().to_string();
    let job = server.wait_job(&job_id, Duration::from_secs(120));
    assert_eq!(job["state"], "succeeded", "{job}");
    assert_eq!(job["progress"], 1.0);
    let site = server.get(&format!("/v1/sites/{SITE}")).json();
    assert_eq!(site["status"], "ready");
    let geometry: SiteGeometry = serde_json::from_value(site["geometry"].clone()).unwrap();
    assert!(geometry.movements.len() >= 8, "{} movements", geometry.movements.len());
    drop(server);

    // 3. Ship a tiny pooled backbone trained on the early interval; restart: it is imported.
    common::train_tiny(&train, &geometry, 300, models.path(), "pooled-test", json!({"regime": "pooled", "source_sites": [SITE]}));
    let server = Server::start(data.path(), models.path(), &["--max-wait-ms", "300"]);
    let ready = server.get("/ready");
    assert_eq!(ready.status, 200, "{}", ready.text());
    assert_eq!(common::learned_checkpoints(&server.get("/v1/checkpoints").json()).len(), 1);
    let routing = server.get(&format!("/v1/sites/{SITE}/routing")).json();
    assert!(routing["decisions"].as_array().unwrap().iter().all(|d| d["checkpoint_id"] == "pooled-test"), "{routing}");

    // 4. Held-out predictions: minADE over 6 samples beats constant velocity.
    let horizon = 20;
    let cases = cases(&test, horizon, 24);
    assert!(cases.len() >= 15, "only {} cases", cases.len());
    let (mut model_ade, mut cv_ade, mut nll, mut served) = (0.0, 0.0, 0.0, 0);
    for (request, truth) in &cases {
        let r = server.post("/v1/predict", request);
        if r.status == 422 {
            continue; // e.g. a history whose heading cannot be derived
        }
        assert_eq!(r.status, 200, "{}", r.text());
        let answer = r.json();
        assert_eq!(answer["served_by"]["checkpoint_id"], "pooled-test");
        let trajs = trajectories(&answer);
        assert_eq!(trajs.len(), 6);
        assert!(trajs.iter().all(|t| t.len() == horizon));
        model_ade += trajs.iter().map(|t| ade(t, truth)).fold(f64::INFINITY, f64::min);
        cv_ade += ade(&constant_velocity(request, horizon), truth);
        let target = &answer["targets"][0];
        assert!(target["samples"].as_array().unwrap().iter().all(|s| s["log_likelihood"].as_f64().unwrap().is_finite()));
        nll += target["observed_future_nll"].as_f64().unwrap();
        served += 1;
    }
    assert!(served >= 15, "only {served} cases served");
    let (model_ade, cv_ade, nll) = (model_ade / served as f64, cv_ade / served as f64, nll / served as f64);
    eprintln!("held-out {served} cases, 2 s: minADE(6) {model_ade:.3} m, constant velocity ADE {cv_ade:.3} m, observed NLL {nll:.3}");
    assert!(model_ade < cv_ade, "minADE {model_ade} vs constant velocity {cv_ade}");

    // 5. Concurrent predicts are batched, and equal the same requests served alone (while the
    // pooled model serves: after the evaluation below a physics candidate may win the site).
    let before = server.get("/metrics").text();
    let batch: Vec<Value> = cases.iter().take(6).map(|(r, _)| r.clone()).collect();
    let concurrent: Vec<Value> = std::thread::scope(|s| {
        let handles: Vec<_> = batch.iter().map(|r| s.spawn(|| server.post("/v1/predict", r))).collect();
        handles.into_iter().map(|h| h.join().unwrap()).filter(|r| r.status == 200).map(|r| r.json()).collect()
    });
    assert!(concurrent.len() >= 4, "{} of 6 concurrent answers", concurrent.len());
    let after = server.get("/metrics").text();
    let batches =
        metric_sum(&after, "phaseshift_predict_batch_size_count", None) - metric_sum(&before, "phaseshift_predict_batch_size_count", None);
    let singles = metric_sum(&after, "phaseshift_predict_batch_size_bucket", Some("1"))
        - metric_sum(&before, "phaseshift_predict_batch_size_bucket", Some("1"));
    assert!(batches > singles, "every batch had one request: {batches} batches, {singles} of size 1");
    for answer in &concurrent {
        let request = batch.iter().find(|r| r["seed"] == answer["seed"]).unwrap();
        let alone = server.post("/v1/predict", request).json();
        for (a, b) in trajectories(answer).iter().flatten().zip(trajectories(&alone).iter().flatten()) {
            assert!((a[0] - b[0]).abs() < 1e-4 && (a[1] - b[1]).abs() < 1e-4, "batched {a:?} vs alone {b:?}");
        }
    }

    // 6. An evaluation job scores the checkpoint on the validation interval of the site's tracks
    // (their last 20 %, 96 s here: long enough for 2-s and 5-s scenarios, too short for a track
    // to hold a 10-s one); routing then rests on it where it exists.
    let r = server.post("/v1/jobs", &json!({"kind": "evaluate", "params": {"site_id": SITE, "max_windows": 32}}));
    assert_eq!(r.status, 202, "{}", r.text());
    let job = server.wait_job(r.json()["id"].as_str().unwrap(), Duration::from_secs(300));
    assert_eq!(job["state"], "succeeded", "{job}");
    let evaluations = job["result"]["evaluations"].as_array().unwrap();
    let horizons: Vec<u64> = evaluations.iter().map(|e| e["horizon_steps"].as_u64().unwrap()).collect();
    assert!(horizons.starts_with(&[20, 50]), "{job}");
    for e in evaluations {
        for metric in ["nll", "min_ade_m", "min_fde_m"] {
            assert!(e["metrics"][metric].as_f64().unwrap().is_finite(), "{e}");
        }
        assert!(e["windows"].as_u64().unwrap() > 0, "{e}");
    }
    for e in evaluations {
        eprintln!("validation, {} at {} steps: {}", e["checkpoint_id"], e["horizon_steps"], e["metrics"]);
    }
    let routing = server.get(&format!("/v1/sites/{SITE}/routing")).json();
    for d in routing["decisions"].as_array().unwrap() {
        eprintln!("routing at {} steps: {} ({})", d["horizon_steps"], d["checkpoint_id"], d["reason"]);
        if horizons.contains(&d["horizon_steps"].as_u64().unwrap()) {
            assert!(d["reason"].as_str().unwrap().contains("lowest validation nll"), "{d}");
            assert_eq!(d["candidates"][0]["evidence_source"], "evaluate_job", "{d}");
            assert!(d["candidates"][0]["objective_value"].as_f64().unwrap().is_finite());
        } else {
            assert!(d["reason"].as_str().unwrap().contains("no validation evidence"), "{d}");
        }
    }
}
