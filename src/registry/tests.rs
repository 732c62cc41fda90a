//! Registry tests on a temporary data directory: shipped import and its idempotence, immutable
//! checkpoints, evaluations from metadata feeding routing, and job recovery after a crash.

use candle_core::{DType, Device};

use super::*;
use crate::checkpoint::save_checkpoint;
use crate::geometry::geo::GeoOrigin;
use crate::model::{ModelConfig, PhaseShift};

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

/// Writes a tiny checkpoint `name` with `extra` into `dir`.
fn ship(dir: &Path, name: &str, extra: serde_json::Value) {
    let cfg = ModelConfig::tiny();
    let (_, varmap) = PhaseShift::init(&cfg, 1, DType::F32, &Device::Cpu).unwrap();
    save_checkpoint(&dir.join(name), &varmap, &CheckpointMeta::new("tiny", &cfg, extra)).unwrap();
}

fn geometry_json(site: &str) -> String {
    serde_json::json!({
        "site_id": site,
        "movements": [{"id": "m0", "entry_zone": "a", "exit_zone": "b", "turn": "through",
                       "polyline": [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]], "support": 5}],
        "stop_lines": [{"segment": [[5.0, -2.0], [5.0, 2.0]], "movement_ids": ["m0"], "signal_group": "1"}],
        "signal_mapping": {"default": {"G": "protected_green", "r": "red"}}
    })
    .to_string()
}

#[test]
fn shipped_models_import_once_and_feed_routing() {
    let models = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    ship(models.path(), "pooled-v1", serde_json::json!({"regime": "pooled", "target_site": null, "source_sites": ["a", "b"]}));
    ship(
        models.path(),
        "ft-a",
        serde_json::json!({"regime": "fine_tuned", "target_site": "a", "window_counts": {"a": 1000},
                           "val_metrics": {"20": {"nll": -1.0}, "100": {"nll": 3.0}}}),
    );
    std::fs::create_dir_all(models.path().join("sites")).unwrap();
    std::fs::write(models.path().join("sites/a.json"), geometry_json("a")).unwrap();
    runtime().block_on(async {
        let reg = Registry::open(data.path()).await.unwrap();
        let first = reg.import_shipped(models.path()).await.unwrap();
        assert_eq!(first.checkpoints, ["ft-a", "pooled-v1"]);
        assert_eq!(first.sites, ["a"]);
        // Content-addressed: the object's key holds the hash the row records.
        let ft = reg.checkpoint("ft-a").await.unwrap().unwrap();
        let shipped = std::fs::read(models.path().join("ft-a.safetensors")).unwrap();
        assert_eq!(ft.weights_sha256, blobs::sha256_hex(&shipped));
        let object = data.path().join(format!("checkpoints/ft-a/{}.safetensors", ft.weights_sha256));
        assert_eq!(std::fs::read(&object).unwrap(), shipped);
        // Later starts (a new pool on the same directory) import nothing.
        drop(reg);
        let reg = Registry::open(data.path()).await.unwrap();
        assert_eq!(reg.import_shipped(models.path()).await.unwrap(), ImportReport::default());
        let all = reg.checkpoints().await.unwrap();
        assert_eq!(all.iter().filter(|c| c.regime != Regime::Physics).count(), 2);
        // The physics candidates are registered on every start, once, without weights.
        let physics: Vec<&str> = all.iter().filter(|c| c.regime == Regime::Physics).map(|c| c.id.as_str()).collect();
        assert_eq!(physics, [physics::CV_ID, physics::IDM_ID]);
        assert!(reg.checkpoint_files(&all[0]).await.unwrap_err().to_string().contains("no weights"));
        // Checkpoints are immutable.
        let weights = std::fs::read(models.path().join("ft-a.safetensors")).unwrap();
        let meta: CheckpointMeta = serde_json::from_slice(&std::fs::read(models.path().join("ft-a.json")).unwrap()).unwrap();
        assert!(reg.add_checkpoint("ft-a", &weights, &meta).await.is_err());
        // The fine-tuned model's own validation at site a routes a's 20-step horizon to it; at
        // 100 steps and at an unseen site the pooled model serves (no pooled evidence at a).
        let decisions = reg.reroute("a", &RoutingPolicy::default()).await.unwrap();
        let by_h: Vec<(u32, &str)> = decisions.iter().map(|d| (d.horizon_steps, d.checkpoint_id.as_str())).collect();
        assert_eq!(by_h, [(20, "ft-a"), (50, "pooled-v1"), (100, "ft-a")]);
        assert_eq!(reg.decisions("a").await.unwrap(), decisions);
        let unseen = reg.reroute("zzz", &RoutingPolicy::default()).await.unwrap();
        assert!(unseen.iter().all(|d| d.checkpoint_id == "pooled-v1"));
        // Loading verifies the hash: intact weights load, a flipped byte is refused by name.
        let base = reg.checkpoint_files(&ft).await.unwrap();
        assert!(crate::checkpoint::load_for_serving(&base).is_ok());
        let mut bytes = shipped.clone();
        let middle = bytes.len() / 2;
        bytes[middle] ^= 0x01;
        std::fs::write(&object, &bytes).unwrap();
        let err = reg.checkpoint_files(&ft).await.unwrap_err().to_string();
        assert!(err.contains("SHA-256") && err.contains("checkpoints/ft-a/") && err.contains("refusing"), "{err}");
    });
}

#[test]
fn per_site_validation_metrics_become_evaluations_of_each_site() {
    let models = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    ship(
        models.path(),
        "pooled-v1",
        serde_json::json!({"regime": "pooled", "source_sites": ["a", "b"], "site_val_metrics": {
            "a": {"100": {"nll": 2.0, "min_ade_m": 1.5, "scenarios": 12}},
            "b": {"20": {"nll": -0.5}, "x": {"nll": 9.0}}}}),
    );
    ship(
        models.path(),
        "ft-a",
        serde_json::json!({"regime": "fine_tuned", "target_site": "a", "val_metrics": {"20": {"nll": -1.0}, "100": {"nll": 3.0}}}),
    );
    runtime().block_on(async {
        let reg = Registry::open(data.path()).await.unwrap();
        reg.import_shipped(models.path()).await.unwrap();
        let at_a: Vec<(String, u32)> =
            reg.evaluations("a").await.unwrap().into_iter().map(|e| (e.checkpoint_id, e.horizon_steps)).collect();
        assert_eq!(at_a, [("ft-a".to_string(), 20), ("ft-a".to_string(), 100), ("pooled-v1".to_string(), 100)]);
        let pooled_a = reg.evaluations("a").await.unwrap().into_iter().find(|e| e.checkpoint_id == "pooled-v1").unwrap();
        assert_eq!(pooled_a.windows, 12, "the scenarios metric counts the windows");
        assert_eq!(pooled_a.metrics.keys().collect::<Vec<_>>(), ["min_ade_m", "nll"]);
        assert_eq!(pooled_a.source, "checkpoint_meta");
        let at_b = reg.evaluations("b").await.unwrap();
        assert_eq!(at_b.len(), 1, "a horizon that is not a number is skipped");
        assert_eq!((at_b[0].horizon_steps, at_b[0].windows), (20, 0));
        // At a's 100-step horizon the pooled model's own evidence now beats the specialist's.
        let decisions = reg.reroute("a", &RoutingPolicy::default()).await.unwrap();
        let by_h: Vec<(u32, &str)> = decisions.iter().map(|d| (d.horizon_steps, d.checkpoint_id.as_str())).collect();
        assert_eq!(by_h, [(20, "ft-a"), (50, "pooled-v1"), (100, "pooled-v1")]);
    });
}

#[test]
fn a_checkpoint_without_a_regime_is_refused() {
    let models = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    ship(models.path(), "anonymous", serde_json::json!({"seed": 3}));
    runtime().block_on(async {
        let reg = Registry::open(data.path()).await.unwrap();
        let err = reg.import_shipped(models.path()).await.unwrap_err();
        assert!(err.to_string().contains("regime"), "{err}");
        assert!(reg.checkpoints().await.unwrap().iter().all(|c| c.regime == Regime::Physics));
    });
}

#[test]
fn a_running_job_is_never_left_running_after_a_restart() {
    let data = tempfile::tempdir().unwrap();
    runtime().block_on(async {
        let reg = Registry::open(data.path()).await.unwrap();
        let store = jobs::JobStore::new(reg.clone());
        let reroute = store.create(JobKind::Reroute, &serde_json::json!({"site_id": "a"})).await.unwrap();
        let tune = store.create(JobKind::FineTune, &serde_json::json!({"site_id": "a"})).await.unwrap();
        let tired = store.create(JobKind::Evaluate, &serde_json::json!({"site_id": "a"})).await.unwrap();
        let waiting = store.create(JobKind::Reroute, &serde_json::json!({"site_id": "b"})).await.unwrap();
        // Simulate a crash mid-run: three started (one on its last allowed attempt), the process died.
        for (id, attempts) in [(&reroute.id, 1), (&tune.id, 1), (&tired.id, jobs::MAX_ATTEMPTS)] {
            sqlx::query("UPDATE jobs SET state = 'running', attempts = $1, worker_id = 'old-process' WHERE id = $2")
                .bind(attempts)
                .bind(id)
                .execute(reg.pool())
                .await
                .unwrap();
        }
        store.recover("new-process").await.unwrap();
        let tune = store.get(&tune.id).await.unwrap().unwrap();
        assert_eq!(tune.state, JobState::Queued);
        assert!(tune.error.unwrap().contains("last completed epoch"));
        let reroute = store.get(&reroute.id).await.unwrap().unwrap();
        assert_eq!(reroute.state, JobState::Queued);
        assert!(reroute.error.unwrap().contains("interrupted"));
        let tired = store.get(&tired.id).await.unwrap().unwrap();
        assert_eq!(tired.state, JobState::Failed);
        assert!(tired.error.unwrap().contains("giving up"));
        assert_eq!(store.get(&waiting.id).await.unwrap().unwrap().state, JobState::Queued);
    });
}

#[test]
fn a_claim_is_exclusive_and_a_lapsed_lease_moves_the_job_to_another_replica() {
    use jobs::Lease;
    use std::time::Duration;
    let data = tempfile::tempdir().unwrap();
    runtime().block_on(async {
        let reg = Registry::open(data.path()).await.unwrap();
        let store = jobs::JobStore::new(reg.clone());
        let first = store.create(JobKind::Reroute, &serde_json::json!({"site_id": "a"})).await.unwrap();
        let second = store.create(JobKind::Reroute, &serde_json::json!({"site_id": "b"})).await.unwrap();
        let long = Duration::from_secs(60);
        // Each job to one claimant (oldest first, to the millisecond); then nothing is left.
        let (one, two) = (store.claim("r1", long).await.unwrap().unwrap(), store.claim("r2", long).await.unwrap().unwrap());
        assert_ne!(one, two);
        assert!([&first.id, &second.id].contains(&&one) && [&first.id, &second.id].contains(&&two));
        assert_eq!(store.claim("r2", long).await.unwrap(), None);
        // Name them by claimant: r1 holds `first`, r2 `second`.
        let (first, second) = if one == first.id { (first, second) } else { (second, first) };
        assert_eq!(store.heartbeat(&first.id, "r1", 0.5, long).await.unwrap(), Lease::Held { cancel_requested: false });
        assert_eq!(store.heartbeat(&first.id, "r2", 0.5, long).await.unwrap(), Lease::Lost, "r2 holds no lease on it");
        // r2 dies: its lease lapses and r1 takes the job over, as attempt 2 with a note.
        store.heartbeat(&second.id, "r2", 0.1, Duration::ZERO).await.unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
        assert_eq!(store.claim("r1", long).await.unwrap().as_deref(), Some(second.id.as_str()));
        let taken = store.get(&second.id).await.unwrap().unwrap();
        assert_eq!((taken.state, taken.attempts, taken.worker_id.as_deref()), (JobState::Running, 2, Some("r1")));
        assert!(taken.error.unwrap().contains("taken over by r1"));
        // The old owner can neither renew nor finish it.
        assert_eq!(store.heartbeat(&second.id, "r2", 0.9, long).await.unwrap(), Lease::Lost);
        assert!(!store.finish(&second.id, "r2", JobState::Succeeded, 1.0, None, None).await.unwrap());
        assert!(store.finish(&second.id, "r1", JobState::Succeeded, 1.0, Some(&serde_json::json!({})), None).await.unwrap());
        assert_eq!(store.get(&second.id).await.unwrap().unwrap().state, JobState::Succeeded);
        // A job whose lease lapses on its last allowed attempt fails with the reason.
        sqlx::query("UPDATE jobs SET attempts = $1 WHERE id = $2")
            .bind(jobs::MAX_ATTEMPTS)
            .bind(&first.id)
            .execute(reg.pool())
            .await
            .unwrap();
        store.heartbeat(&first.id, "r1", 0.5, Duration::ZERO).await.unwrap();
        tokio::time::sleep(Duration::from_millis(5)).await;
        assert_eq!(store.claim("r2", long).await.unwrap(), None);
        let failed = store.get(&first.id).await.unwrap().unwrap();
        assert_eq!(failed.state, JobState::Failed);
        assert!(failed.error.unwrap().contains("giving up"));
    });
}

#[test]
fn a_site_keeps_its_origin_across_reopening_and_re_induction() {
    let data = tempfile::tempdir().unwrap();
    runtime().block_on(async {
        let reg = Registry::open(data.path()).await.unwrap();
        let geometry = SiteGeometry::from_json(geometry_json("geo").as_bytes()).unwrap();
        let origin = GeoOrigin { lat_deg: 39.5952649, lon_deg: -105.0914122 };
        assert!(reg.add_ready_site(&geometry, Some(origin), "map").await.unwrap());
        assert!(!reg.add_ready_site(&geometry, None, "map").await.unwrap(), "a second registration stores nothing");
        assert!(reg.add_ready_site(&SiteGeometry { site_id: "plain".into(), ..geometry.clone() }, None, "uploaded").await.unwrap());
        drop(reg);
        let reg = Registry::open(data.path()).await.unwrap();
        let site = reg.site("geo").await.unwrap().unwrap();
        assert_eq!((site.status, site.source.as_str(), site.origin), (SiteStatus::Ready, "map", Some(origin)));
        assert_eq!(reg.site("plain").await.unwrap().unwrap().origin, None);
        // Tracks refining the geometry later replace it and keep the origin.
        reg.put_site_geometry(&geometry, "induced").await.unwrap();
        assert_eq!(reg.site("geo").await.unwrap().unwrap().origin, Some(origin));
    });
}

#[test]
fn jobs_list_newest_first_filtered_by_site_and_state() {
    let data = tempfile::tempdir().unwrap();
    runtime().block_on(async {
        let store = jobs::JobStore::new(Registry::open(data.path()).await.unwrap());
        // `a_b` would match `a.b` and `aXb` under a LIKE pattern: the filter is exact.
        let mut ids = Vec::new();
        for site in ["a_b", "aXb", "a_b", "c"] {
            ids.push(store.create(JobKind::Reroute, &serde_json::json!({"site_id": site})).await.unwrap().id);
            // Ids order by their millisecond.
            tokio::time::sleep(std::time::Duration::from_millis(2)).await;
        }
        let all = store.list(None, None, 10).await.unwrap();
        assert_eq!(all.iter().map(|j| j.id.clone()).collect::<Vec<_>>(), ids.iter().rev().cloned().collect::<Vec<_>>());
        let of_site = store.list(Some("a_b"), None, 10).await.unwrap();
        assert_eq!(of_site.iter().map(|j| j.id.as_str()).collect::<Vec<_>>(), [ids[2].as_str(), ids[0].as_str()]);
        assert_eq!(store.list(Some("a_b"), None, 1).await.unwrap().len(), 1);
        assert!(store.list(Some("a"), None, 10).await.unwrap().is_empty());
        assert_eq!(store.list(None, Some(JobState::Queued), 10).await.unwrap().len(), 4);
        assert!(store.list(None, Some(JobState::Running), 10).await.unwrap().is_empty());
    });
}

fn live_outcome(id: &str, site: &str) -> live::LiveOutcome {
    live::LiveOutcome {
        id: id.into(),
        site_id: site.into(),
        routed_horizon_steps: 20,
        serving_checkpoint: "physics-cv".into(),
        request: serde_json::json!({"site_id": site}),
        answer: serde_json::json!([]),
        predicted_unix_s: 1,
    }
}

fn live_score(target: &str, checkpoint: &str, ade: f64, nll: Option<f64>) -> live::LiveScore {
    live::LiveScore {
        target_id: target.into(),
        checkpoint_id: checkpoint.into(),
        serving: checkpoint == "physics-cv",
        min_ade_m: ade,
        min_fde_m: 2.0 * ade,
        nll,
        future_steps: 20,
    }
}

#[test]
fn live_outcomes_are_stored_once_claimed_once_aggregated_and_pruned_by_count() {
    let data = tempfile::tempdir().unwrap();
    runtime().block_on(async {
        let reg = Registry::open(data.path()).await.unwrap();
        assert!(reg.put_live_outcome(&live_outcome("p1", "a")).await.unwrap());
        assert!(!reg.put_live_outcome(&live_outcome("p1", "a")).await.unwrap(), "one outcome per prediction");
        assert!(reg.put_live_outcome(&live_outcome("p2", "a")).await.unwrap());
        assert_eq!(reg.live_backlog().await.unwrap(), 2);
        // Claims go oldest first and never twice while held; a lapsed claim is taken over.
        let held = std::time::Duration::from_secs(60);
        let first = reg.claim_live_outcome("r1", held).await.unwrap().unwrap();
        let second = reg.claim_live_outcome("r2", held).await.unwrap().unwrap();
        assert_ne!(first.id, second.id);
        assert!(reg.claim_live_outcome("r3", held).await.unwrap().is_none());
        assert_eq!(first.request, serde_json::json!({"site_id": "a"}));
        // A restarted SQLite process hands its claims back.
        assert_eq!(reg.recover_live_claims().await.unwrap(), 2);
        let first = reg.claim_live_outcome("r1", held).await.unwrap().unwrap();
        let second = reg.claim_live_outcome("r1", held).await.unwrap().unwrap();
        reg.finish_live_outcome(
            &first,
            &[live_score("ego", "physics-cv", 1.0, Some(2.0)), live_score("ego", "pool", 3.0, Some(1.0))],
            None,
        )
        .await
        .unwrap();
        reg.finish_live_outcome(&second, &[live_score("ego", "physics-cv", 2.0, Some(4.0)), live_score("ego", "pool", 5.0, None)], None)
            .await
            .unwrap();
        assert_eq!(reg.live_backlog().await.unwrap(), 0);
        let view = reg.live_outcome("p1").await.unwrap().unwrap();
        assert_eq!((view.state, view.scores.len()), (live::OutcomeState::Scored, 2));
        let evals = reg.live_evaluations("a").await.unwrap();
        let cv = evals.iter().find(|e| e.checkpoint_id == "physics-cv").unwrap();
        assert_eq!((cv.windows, cv.source.as_str(), cv.horizon_steps), (2, live::LIVE_SOURCE, 20));
        assert_eq!((cv.metrics["min_ade_m"], cv.metrics["min_fde_m"], cv.metrics["nll"]), (1.5, 3.0, 3.0));
        let pool = evals.iter().find(|e| e.checkpoint_id == "pool").unwrap();
        assert!(!pool.metrics.contains_key("nll"), "a mean NLL needs every outcome's NLL");
        assert!(reg.live_evaluations("b").await.unwrap().is_empty());
        // Retention by count keeps the newest outcome only (ties in time break by id).
        let one = live::LiveRetention { max_age_s: 3600, max_outcomes_per_site: 1 };
        assert_eq!(reg.prune_live("a", one).await.unwrap(), 1);
        assert!(reg.live_outcome("p1").await.unwrap().is_none());
        assert_eq!(reg.live_outcome("p2").await.unwrap().unwrap().scores.len(), 2);
        assert_eq!(reg.live_evaluations("a").await.unwrap().iter().map(|e| e.windows).collect::<Vec<_>>(), [1, 1]);
        // Retention by age.
        let none = live::LiveRetention { max_age_s: -10, max_outcomes_per_site: 100 };
        assert_eq!(reg.prune_live("a", none).await.unwrap(), 1);
        assert!(reg.live_evaluations("a").await.unwrap().is_empty());
    });
}
