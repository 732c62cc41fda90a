//! End-to-end: `phaseshift bench generate` with SUMO for all five sites (3 simulated minutes),
//! then `bench stats` over the result; and determinism for one seed.
//!
//! Needs `sumo` and `netconvert` on PATH (`pip install eclipse-sumo`). Set
//! `PHASESHIFT_SKIP_SUMO=1` to skip these tests on a machine without SUMO.

mod common;

use phaseshift::benchmark::sites::SITE_IDS;
use phaseshift::benchmark::truth::SiteTruth;
use phaseshift::data::{AgentClass, store};

#[test]
fn all_five_sites_generate_and_measure() {
    if common::skip_sumo() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    common::bench_generate(dir.path(), ["--sites", &SITE_IDS.join(",")], "3", "7");
    for site in SITE_IDS {
        let site_dir = dir.path().join(site);
        let rec = store::read_dir(&site_dir).unwrap_or_else(|e| panic!("{site}: {e}"));
        assert_eq!(rec.site_id, site);
        let vehicles = rec.tracks.iter().filter(|t| t.class.is_vehicle()).count();
        let peds = rec.tracks.iter().filter(|t| t.class == AgentClass::Pedestrian).count();
        assert!(vehicles > 20, "{site}: {vehicles} vehicle tracks");
        assert!(peds > 0, "{site}: no pedestrians");
        assert!(!rec.signals.is_empty(), "{site}: no signal groups");
        assert!(rec.signals.iter().any(|s| s.changes.len() > 1), "{site}: no signal changes");
        // every raw label the site uses maps to a canonical state
        for log in &rec.signals {
            for c in &log.changes {
                assert_ne!(
                    rec.signal_mapping.canonical(&log.group_id, &c.raw_state),
                    phaseshift::data::CanonicalSignal::Unknown,
                    "{site}: group {} label {}",
                    log.group_id,
                    c.raw_state
                );
            }
        }
        let truth = SiteTruth::read(&site_dir).unwrap();
        assert!(!truth.movements.is_empty(), "{site}: no movements in truth");
        assert!(truth.movements.iter().all(|m| !m.lanes.is_empty() && !m.stop_points.is_empty()));
        assert!(!truth.signal_groups.is_empty());
        assert_eq!(truth.track_ids.len(), rec.tracks.len(), "{site}: truth ids");
        // tracks lie inside the field of view (noise allowed)
        let fov = truth.field_of_view;
        for t in &rec.tracks {
            for s in &t.samples {
                let d = (s.x_m - fov.center[0]).hypot(s.y_m - fov.center[1]);
                assert!(d < fov.radius_m + 3.0, "{site}: {} at {d} m", t.id);
            }
        }
    }
    let table = common::bench_stats_json(dir.path());
    let rows = table["sites"].as_array().expect("sites array");
    assert_eq!(rows.len(), SITE_IDS.len());
    for row in rows {
        let windows = row["eligible_windows"].as_u64().unwrap_or(0);
        assert!(windows > 0, "{}: no eligible windows", row["site"]);
    }
}

#[test]
fn same_seed_gives_identical_recordings() {
    if common::skip_sumo() {
        return;
    }
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    common::bench_generate(a.path(), ["--sites", "s9"], "2", "11");
    common::bench_generate(b.path(), ["--sites", "s9"], "2", "11");
    for file in ["tracks.parquet", "recording.json", "truth.json"] {
        let fa = std::fs::read(a.path().join("s9").join(file)).unwrap();
        let fb = std::fs::read(b.path().join("s9").join(file)).unwrap();
        assert!(fa == fb, "{file} differs between two runs with the same seed");
    }
    let c = tempfile::tempdir().unwrap();
    common::bench_generate(c.path(), ["--sites", "s9"], "2", "12");
    let fa = std::fs::read(a.path().join("s9/tracks.parquet")).unwrap();
    let fc = std::fs::read(c.path().join("s9/tracks.parquet")).unwrap();
    assert!(fa != fc, "a different seed gives the same recording");
}
