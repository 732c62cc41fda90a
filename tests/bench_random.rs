//! End-to-end: `phaseshift bench generate --random` with SUMO, then `bench stats` against each
//! site's declared parameters (`site.json`), the clean-truth sidecar against the sensed tracks,
//! determinism for a seed, and `phaseshift eval` against the clean future with its noise floor.
//!
//! Needs `sumo` and `netconvert` on PATH (`pip install eclipse-sumo`). Set
//! `PHASESHIFT_SKIP_SUMO=1` to skip these tests on a machine without SUMO.

mod common;

use std::process::Command;

use phaseshift::benchmark::random::SiteDeclaration;
use phaseshift::benchmark::truth::{SiteTruth, read_clean_tracks};
use phaseshift::data::store;

#[test]
fn random_sites_meet_their_declared_parameters() {
    if common::skip_sumo() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    // 8 simulated minutes: at least three cycles of the longest drawn plan.
    common::bench_generate(dir.path(), ["--random", "2"], "8", "5");
    let table = common::bench_stats_json(dir.path());
    let rows = table["randomized"].as_array().expect("randomized rows");
    assert_eq!(rows.len(), 2);
    for row in rows {
        let site = row["site"].as_str().unwrap();
        let site_dir = dir.path().join(site);
        let decl = SiteDeclaration::read(&site_dir).unwrap();
        assert_eq!(row["legs_declared"].as_u64().unwrap() as usize, decl.legs.len());
        let misses = row["misses"].as_array().unwrap();
        assert!(misses.is_empty(), "{site} misses its declaration: {row}");
        // where the site keeps a complete signal log, the cycle was measured (and so checked)
        if decl.sensing.signal_log == phaseshift::benchmark::camera::SignalLogMode::Complete {
            assert!(row["cycles"].as_u64().unwrap() >= 1, "{site}: {row}");
        }

        // clean truth: one clean track per sensed track, same id, class and timestamps, and
        // within the noise and tracker lag of the sensed positions
        let rec = store::read_dir(&site_dir).unwrap();
        let truth = SiteTruth::read(&site_dir).unwrap();
        assert_eq!(truth.region, "random");
        let clean = read_clean_tracks(&site_dir).unwrap();
        assert_eq!(clean.len(), rec.tracks.len(), "{site}");
        let mut errors = Vec::new();
        for (c, t) in clean.iter().zip(&rec.tracks) {
            assert_eq!((c.id.as_str(), c.class), (t.id.as_str(), t.class));
            assert_eq!(c.samples.len(), t.samples.len(), "{site} {}", t.id);
            for (cs, ts) in c.samples.iter().zip(&t.samples) {
                assert_eq!(cs.t_s, ts.t_s);
                errors.push((cs.x_m - ts.x_m).hypot(cs.y_m - ts.y_m));
            }
        }
        errors.sort_by(f64::total_cmp);
        let median = errors[errors.len() / 2];
        assert!(median < 0.3 + 0.5, "{site}: median sensed-vs-clean {median} m");
        // sensed tracks stay inside the declared field of view (noise allowed)
        let fov = truth.field_of_view;
        assert_eq!(fov.radius_m, decl.sensing.fov_radius_m);
        assert!(
            rec.tracks.iter().flat_map(|t| &t.samples).all(|s| (s.x_m - fov.center[0]).hypot(s.y_m - fov.center[1]) < fov.radius_m + 3.0)
        );
        assert_truth_paths_cross_the_field_of_view(&truth);
    }
    let text = Command::new(env!("CARGO_BIN_EXE_phaseshift")).args(["bench", "stats"]).arg(dir.path()).output().unwrap();
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(text.contains("Randomized sites") && text.contains("r5-001") && text.contains("r5-002"), "{text}");
}

#[test]
fn random_generation_is_deterministic_for_a_seed() {
    if common::skip_sumo() {
        return;
    }
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    common::bench_generate(a.path(), ["--random", "1"], "2", "21");
    common::bench_generate(b.path(), ["--random", "1"], "2", "21");
    common::bench_generate(c.path(), ["--random", "1"], "2", "22");
    for file in ["site.json", "tracks.parquet", "recording.json", "truth.json", "truth_tracks.parquet"] {
        let fa = std::fs::read(a.path().join("r21-001").join(file)).unwrap();
        let fb = std::fs::read(b.path().join("r21-001").join(file)).unwrap();
        assert!(fa == fb, "{file} differs between two runs with the same seed");
    }
    // r21-001's three turn bays start about 60 m out, inside its 78-m field of view
    assert_truth_paths_cross_the_field_of_view(&SiteTruth::read(&a.path().join("r21-001")).unwrap());
    let da = SiteDeclaration::read(&a.path().join("r21-001")).unwrap();
    let dc = SiteDeclaration::read(&c.path().join("r22-001")).unwrap();
    assert_ne!(da.legs, dc.legs, "a different seed draws the same site");
}

/// Every truth lane path starts and ends outside the field of view, turn-bay legs included
/// (their path starts on the approach lane before the bay), so the truth covers every track.
fn assert_truth_paths_cross_the_field_of_view(truth: &SiteTruth) {
    let fov = &truth.field_of_view;
    let r = |p: &[f64; 2]| (p[0] - fov.center[0]).hypot(p[1] - fov.center[1]);
    for lane in truth.movements.iter().flat_map(|m| &m.lanes) {
        let (first, last) = (lane.shape.first().unwrap(), lane.shape.last().unwrap());
        assert!(r(first) > fov.radius_m && r(last) > fov.radius_m, "{} {:?}: {first:?} … {last:?}", truth.site_id, lane.lane_ids);
    }
}

/// The first seed from 100 on whose first randomized site has no position noise and whose
/// second has at least 0.15 m (drawn without SUMO: the draw is the declaration).
fn seed_with_clean_then_noisy_site() -> u64 {
    use phaseshift::benchmark::random::draw;
    (100..)
        .find(|&seed| draw(seed, 1).declaration.sensing.noise_sigma_m == 0.0 && draw(seed, 2).declaration.sensing.noise_sigma_m >= 0.15)
        .expect("some seed")
}

#[test]
fn eval_scores_against_the_clean_future_with_the_noise_floor_beside_it() {
    use phaseshift::data::partition::Split;
    use phaseshift::eval::{CleanMetrics, ScenarioSet, evaluate_baseline};
    if common::skip_sumo() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let seed = seed_with_clean_then_noisy_site();
    common::bench_generate(dir.path(), ["--random", "2"], "12", &seed.to_string());
    for (index, noisy) in [(1, false), (2, true)] {
        let site = phaseshift::benchmark::random::site_id(seed, index);
        let site_dir = dir.path().join(&site);
        let sigma = SiteDeclaration::read(&site_dir).unwrap().sensing.noise_sigma_m;

        // The CLI: `clean` beside the recorded-truth metrics.
        let out = Command::new(env!("CARGO_BIN_EXE_phaseshift"))
            .args(["eval", "--method", "cv", "--horizon-s", "2", "--scenarios", "400", "--json", "--site", &site, "--data"])
            .arg(dir.path())
            .output()
            .unwrap();
        assert!(out.status.success(), "eval failed: {}", String::from_utf8_lossy(&out.stderr));
        let cell: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let clean = &cell["clean"];
        for key in ["min_ade", "min_fde", "noise_floor_ade_m"] {
            assert!(clean[key].as_f64().is_some_and(f64::is_finite), "{site}: no clean {key}: {cell}");
        }

        // Stationary egos (moved under 1 m in the 2 s): the recorded future is clean truth plus
        // the sensing error, so there the floor is the noise alone.
        let data = phaseshift::dataset::SiteData::load(&site_dir).unwrap();
        let mut set = ScenarioSet::draw(&data, Split::Test, 20, 400, 0);
        set.attach_clean_truth(&read_clean_tracks(&site_dir).unwrap()).unwrap();
        // CV, and holding the last observed pose: (recorded, clean, floor) ADE over standing egos.
        let standing = |results: Vec<phaseshift::eval::ScenarioResult>| {
            let picked: Vec<_> = (0..results.len()).filter(|&i| set.true_displacement_m(i) < 1.0).map(|i| results[i].clone()).collect();
            assert!(picked.len() >= 10, "{site}: only {} standing egos", picked.len());
            let recorded = picked.iter().map(|r| r.ade_m[0]).sum::<f64>() / picked.len() as f64;
            let c = CleanMetrics::of(&picked).unwrap();
            (picked.len(), recorded, c.min_ade, c.noise_floor_ade_m)
        };
        let cv = standing(evaluate_baseline(&set, phaseshift::baselines::cv::predict));
        let hold = standing(evaluate_baseline(&set, |scene, steps| vec![scene.current().pose; steps]));
        eprintln!("{site} (σ {sigma} m), standing egos (n, recorded ADE, clean ADE, floor): CV {cv:.3?}, hold {hold:.3?}; cell {cell}");
        let (_, recorded, clean, floor) = cv;
        if noisy {
            assert!(floor > 0.5 * sigma, "{site}: floor {floor} m for σ {sigma} m");
            assert!(clean < recorded, "{site}: CV scores {clean} m on clean truth, {recorded} m on recorded");
            // Holding the last observed position is off the clean one by the sensing error at
            // that sample, as each recorded future sample is: it scores about the floor.
            assert!((hold.2 - floor).abs() < 0.1, "{site}: holding still scores {} m on clean truth, floor {floor} m", hold.2);
        } else {
            assert!(floor < 0.02, "{site}: floor {floor} m without noise");
            assert!((clean - recorded).abs() < 0.02, "{site}: {clean} m on clean truth, {recorded} m on recorded");
        }
    }
}
