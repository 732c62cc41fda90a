//! No peeking: what the model is given at step t depends on nothing after t.
//!
//! Changing every position (and stated hint) after a step t changes no pose, token or
//! kinematic input at or before t: through the public harmonizer on a fixture scene whose
//! tracks start, pause and carry no kinematics, and through the service's request
//! preparation (`predict::prepare`), where the replayed context runs past the present.

mod common;

use std::sync::Arc;

use candle_core::{DType, Device};
use common::flat;
use phaseshift::data::{AgentClass, Recording, Sample, SignalMapping, Track};
use phaseshift::harmonize::map::{MapMovement, MapStopLine, SceneMap};
use phaseshift::harmonize::{HarmonizeConfig, Harmonizer};
use phaseshift::model::{ModelConfig, PhaseShift};
use phaseshift::serve::predict::{self, PredictRequest, TargetOutput};

fn map() -> SceneMap {
    let movements = vec![
        MapMovement {
            id: "W-E".into(),
            entry_zone: "W".into(),
            exit_zone: "E".into(),
            turn_index: 1,
            polyline: vec![[-60.0, 0.0], [60.0, 0.0]],
        },
        MapMovement {
            id: "S-N".into(),
            entry_zone: "S".into(),
            exit_zone: "N".into(),
            turn_index: 1,
            polyline: vec![[4.0, -60.0], [4.0, 60.0]],
        },
    ];
    let stops = vec![MapStopLine { segment: [[20.0, -2.0], [20.0, 2.0]], movements: vec![0], signal_group: "A".into() }];
    SceneMap::new(&movements, &stops, 15.0)
}

/// A track of `class` on steps `steps`, at (x0, y0) + step · (vx, vy) · 0.1 s, stating
/// `hints` (heading, speed) or nothing.
fn track(id: &str, class: AgentClass, steps: impl Iterator<Item = i64>, p0: [f64; 2], v: [f64; 2], hints: bool) -> Track {
    let samples = steps
        .map(|k| Sample {
            t_s: k as f64 * 0.1,
            x_m: p0[0] + v[0] * 0.1 * k as f64,
            y_m: p0[1] + v[1] * 0.1 * k as f64,
            heading_rad: hints.then(|| v[1].atan2(v[0])),
            speed_mps: hints.then(|| v[0].hypot(v[1])),
        })
        .collect();
    Track { id: id.into(), class, samples }
}

/// The ego and its neighbours: one starting late (at step 15), one with a gap (steps 8–11
/// missing), a crossing pedestrian, and one track stating its heading and speed.
fn scene() -> Recording {
    let tracks = vec![
        track("ego", AgentClass::Car, 0..40, [-20.0, 0.0], [8.0, 0.0], false),
        track("late", AgentClass::Car, 15..40, [-14.0, 0.5], [7.0, 0.0], false),
        track("gap", AgentClass::Truck, (0..8).chain(12..40), [-25.0, -3.0], [6.0, 0.2], false),
        track("walker", AgentClass::Pedestrian, 3..40, [-12.0, 6.0], [0.3, -1.2], false),
        track("stated", AgentClass::Car, 0..40, [-8.0, 3.5], [9.0, 0.0], true),
    ];
    Recording { site_id: "causal".into(), tracks, signals: vec![], signal_mapping: SignalMapping::sind_codes() }
}

/// `recording` with every sample after step `t` moved (and its stated hints changed).
fn changed_after(recording: &Recording, t: i64) -> Recording {
    let mut out = recording.clone();
    for s in out.tracks.iter_mut().flat_map(|tr| tr.samples.iter_mut()).filter(|s| s.step() > t) {
        let k = s.step() as f64;
        s.x_m += 2.0 + 0.3 * k;
        s.y_m -= 1.5 + 0.1 * k;
        s.heading_rad = s.heading_rad.map(|h| h + 1.0);
        s.speed_mps = s.speed_mps.map(|v| 3.0 * v);
    }
    out
}

/// Poses and tokens of every track at every sample, keyed by (track, step).
fn inputs(recording: &Recording, map: &SceneMap) -> Vec<((usize, i64), Option<(f64, f64, f64)>, Option<Vec<f32>>)> {
    let h = Harmonizer::new(recording, map, HarmonizeConfig::default());
    let mut out = Vec::new();
    for (ti, tr) in recording.tracks.iter().enumerate() {
        for (si, s) in tr.samples.iter().enumerate() {
            let pose = h.pose(ti, si).map(|p| (p.x_m, p.y_m, p.heading_rad));
            out.push(((ti, s.step()), pose, h.tokens(ti, si).as_ref().map(flat)));
        }
    }
    out
}

#[test]
fn changing_positions_after_t_changes_no_harmonized_input_at_or_before_t() {
    let map = map();
    let original = scene();
    let before = inputs(&original, &map);
    // 15 is the late neighbour's first step and 12 the first after the gap: a forward
    // difference there would read the changed step after it.
    for t in [0, 5, 12, 14, 15, 16, 25] {
        let after = inputs(&changed_after(&original, t), &map);
        assert_eq!(before.len(), after.len());
        let mut compared = 0;
        for (b, a) in before.iter().zip(&after) {
            assert_eq!(b.0, a.0);
            let ((track, step), ..) = *b;
            if step <= t {
                assert_eq!(b.1, a.1, "pose of {} at step {step} changed by what came after step {t}", original.tracks[track].id);
                assert_eq!(b.2, a.2, "tokens of {} at step {step} changed by what came after step {t}", original.tracks[track].id);
                compared += usize::from(b.2.is_some());
            }
        }
        assert!(compared > 0 || t == 0, "nothing compared at {t}");
        // Not vacuous: the change does reach the ego's inputs one step later.
        let next = |v: &[((usize, i64), Option<(f64, f64, f64)>, Option<Vec<f32>>)]| {
            v.iter().find(|x| x.0 == (0, t + 1)).and_then(|x| x.2.clone())
        };
        assert_ne!(next(&before), next(&after), "the change after {t} is invisible at {}", t + 1);
    }
}

#[test]
fn a_track_without_kinematics_has_none_at_its_first_sample() {
    // Speed and heading need a past position: at a track's first sample (and the first after a
    // gap) the harmonizer gives the ego no pose and a neighbour no speed, rather than looking
    // at the next sample.
    let map = map();
    let recording = scene();
    let h = Harmonizer::new(&recording, &map, HarmonizeConfig::default());
    let (ego, gap) = (0, 2);
    assert!(h.pose(ego, 0).is_none());
    assert!(h.pose(ego, 1).is_some());
    assert!(h.pose(gap, 8).is_none(), "step 12 follows a gap");
    assert!(h.pose(gap, 9).is_some());
    // The stated track has its pose from its own heading at once.
    assert!(h.pose(4, 0).is_some());
    // The late car at its first step (15) is the ego's nearest neighbour, with its speed and
    // yaw-rate flags off; one step later its speed is known.
    let late_slot = |step: usize| {
        let tokens = h.tokens(ego, step).unwrap();
        let lx = -14.0 + 0.7 * step as f64 - (-20.0 + 0.8 * step as f64);
        let slot = (0..tokens.neighbor_mask.len())
            .find(|&k| tokens.neighbor_mask[k] && (tokens.neighbors[k][0] as f64 * 15.0 - lx).abs() < 1e-3)
            .expect("the late car is a neighbour");
        tokens.neighbors[slot]
    };
    let classes = AgentClass::ALL.len();
    let speed_valid = phaseshift::harmonize::POSE_FEATURES + classes + 2;
    assert_eq!(late_slot(15)[speed_valid], 0.0);
    assert_eq!(late_slot(16)[speed_valid], 1.0);
    assert!((late_slot(16)[speed_valid - 2] as f64 * 20.0 - 7.0).abs() < 1e-4);
}

/// A request: the ego (21 samples without kinematics, steps −1…19) and the neighbour
/// `context` beside it.
fn request(context: &[Sample]) -> PredictRequest {
    let ego = track("ego", AgentClass::Car, -1..20, [-20.0, 0.0], [8.0, 0.0], false);
    serde_json::from_value(serde_json::json!({
        "site_id": "causal", "horizon_steps": 1, "samples": 4, "seed": 11,
        "targets": [{"id": "ego", "class": "car", "history": ego.samples}],
        "context": {"tracks": [{"id": "side", "class": "car", "samples": context}]},
    }))
    .unwrap()
}

/// The neighbour: 8 m/s, its replayed track running 30 steps past the present (step 19),
/// stating 8.8 m/s (within the hint tolerance, so it is used, and differs from the 8 m/s its
/// positions would give if it were dropped).
fn context_track() -> Vec<Sample> {
    let mut side = track("side", AgentClass::Car, -1..50, [-18.0, 3.0], [8.0, 0.0], true);
    for s in &mut side.samples {
        (s.heading_rad, s.speed_mps) = (None, Some(8.8));
    }
    side.samples
}

fn served(model: &PhaseShift, request: PredictRequest) -> (Vec<TargetOutput>, usize) {
    let prepared = predict::prepare(request, Arc::new(map()), &SignalMapping::sind_codes(), model.config.history_steps, 0).unwrap();
    let warnings = prepared.warnings.len();
    let out = predict::run_batch(model, &[&prepared]).pop().unwrap().unwrap();
    (out, warnings)
}

#[test]
fn a_replayed_context_after_the_present_does_not_change_the_prediction_of_the_next_step() {
    let (model, _) = PhaseShift::init(&ModelConfig::tiny(), 5, DType::F32, &Device::Cpu).unwrap();
    let (base, warnings) = served(&model, request(&context_track()));
    assert_eq!(warnings, 0);

    // After the present (step 19) the neighbour goes twice as fast as it states: judged on its
    // whole track, most of its chords would disagree with its speed and drop it from the
    // history's tokens too. Judged up to the present, nothing at or before it changes.
    let mut faster = context_track();
    for s in faster.iter_mut().filter(|s| s.step() > 19) {
        s.x_m += 0.8 * (s.step() - 19) as f64;
    }
    let (after, warnings) = served(&model, request(&faster));
    assert_eq!(warnings, 0, "the verdict on the neighbour's speed read its future");
    assert_eq!(after, base, "the first generated step read the context's future");

    // Not vacuous: the same disagreement within the history is found and changes the answer,
    // and so does moving the neighbour within the history.
    let mut stated_fast = context_track();
    stated_fast.iter_mut().for_each(|s| s.speed_mps = Some(16.0));
    let (dropped, warnings) = served(&model, request(&stated_fast));
    assert_eq!(warnings, 1);
    assert_ne!(dropped, base);
    let mut moved = context_track();
    moved.iter_mut().filter(|s| s.step() <= 19).for_each(|s| s.y_m += 1.0);
    assert_ne!(served(&model, request(&moved)).0, base);
}
