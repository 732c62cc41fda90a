//! Global-pose invariance of the harmonizer: rotating and translating a whole site (recording
//! and geometry) leaves every token of every scene unchanged.

mod common;

use common::flat;
use phaseshift::data::{AgentClass, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track};
use phaseshift::harmonize::map::{MapMovement, MapStopLine, SceneMap};
use phaseshift::harmonize::{HarmonizeConfig, Harmonizer};
use proptest::prelude::*;

/// A small random site: vehicles and pedestrians wandering near the origin with headings, gaps
/// and missing kinematics, four movements, two stop lines and a two-group signal log.
fn site(seed: u64) -> (Recording, Vec<MapMovement>, Vec<MapStopLine>) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut tracks = Vec::new();
    for id in 0..25 {
        let class = if id % 5 == 4 { AgentClass::Pedestrian } else { AgentClass::Car };
        let (mut x, mut y) = (rng.random_range(-25.0..25.0), rng.random_range(-25.0..25.0));
        let mut heading: f64 = rng.random_range(-3.1..3.1);
        let speed = rng.random_range(0.0..12.0);
        let start = rng.random_range(0..20);
        let mut samples = Vec::new();
        for step in start..start + 60 {
            heading += rng.random_range(-0.05..0.05);
            x += speed * 0.1 * heading.cos();
            y += speed * 0.1 * heading.sin();
            if rng.random_bool(0.05) {
                continue; // a missed detection
            }
            let given = id % 3 != 0; // a third of the tracks carry no heading or speed
            samples.push(Sample {
                t_s: step as f64 * 0.1,
                x_m: x,
                y_m: y,
                heading_rad: given.then_some(heading),
                speed_mps: given.then_some(speed),
            });
        }
        tracks.push(Track { id: format!("t{id}"), class, samples });
    }
    let movements = vec![
        MapMovement {
            id: "S-N".into(),
            entry_zone: "S".into(),
            exit_zone: "N".into(),
            turn_index: 1,
            polyline: vec![[2.0, -40.0], [2.0, 40.0]],
        },
        MapMovement {
            id: "N-S".into(),
            entry_zone: "N".into(),
            exit_zone: "S".into(),
            turn_index: 1,
            polyline: vec![[-2.0, 40.0], [-2.0, -40.0]],
        },
        MapMovement {
            id: "N-E".into(),
            entry_zone: "N".into(),
            exit_zone: "E".into(),
            turn_index: 0,
            polyline: vec![[-2.0, 40.0], [-2.0, 5.0], [5.0, -2.0], [40.0, -2.0]],
        },
        MapMovement {
            id: "W-E".into(),
            entry_zone: "W".into(),
            exit_zone: "E".into(),
            turn_index: 1,
            polyline: vec![[-40.0, -2.0], [40.0, -2.0]],
        },
    ];
    let stops = vec![
        MapStopLine { segment: [[0.0, -10.0], [4.0, -10.0]], movements: vec![0], signal_group: "A".into() },
        MapStopLine { segment: [[-4.0, 10.0], [0.0, 10.0]], movements: vec![1, 2], signal_group: "A".into() },
        MapStopLine { segment: [[-10.0, 0.0], [-10.0, -4.0]], movements: vec![3], signal_group: "B".into() },
    ];
    let log = |id: &str, offset: f64| SignalLog {
        group_id: id.into(),
        changes: (0..4)
            .flat_map(|k| {
                let c = offset + 3.0 * k as f64;
                [SignalChange { t_s: c, raw_state: "1".into() }, SignalChange { t_s: c + 1.5, raw_state: "0".into() }]
            })
            .collect(),
    };
    let recording = Recording {
        site_id: "inv".into(),
        tracks,
        signals: vec![log("A", 0.0), log("B", 1.5 + 1e-3)],
        signal_mapping: SignalMapping::sind_codes(),
    };
    (recording, movements, stops)
}

fn transform(theta: f64, offset: [f64; 2]) -> impl Fn([f64; 2]) -> [f64; 2] {
    let (s, c) = theta.sin_cos();
    move |p| [c * p[0] - s * p[1] + offset[0], s * p[0] + c * p[1] + offset[1]]
}

fn moved_site(
    (recording, movements, stops): &(Recording, Vec<MapMovement>, Vec<MapStopLine>),
    theta: f64,
    offset: [f64; 2],
) -> (Recording, Vec<MapMovement>, Vec<MapStopLine>) {
    let f = transform(theta, offset);
    let mut recording = recording.clone();
    for t in &mut recording.tracks {
        for s in &mut t.samples {
            [s.x_m, s.y_m] = f([s.x_m, s.y_m]);
            s.heading_rad = s.heading_rad.map(|h| h + theta);
        }
    }
    let movements = movements.iter().map(|m| MapMovement { polyline: m.polyline.iter().map(|p| f(*p)).collect(), ..m.clone() }).collect();
    let stops = stops.iter().map(|s| MapStopLine { segment: [f(s.segment[0]), f(s.segment[1])], ..s.clone() }).collect();
    (recording, movements, stops)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn invariance_under_rigid_motion_of_the_whole_site(
        seed in any::<u64>(),
        theta in -std::f64::consts::PI..std::f64::consts::PI,
        ox in -5000.0..5000.0f64,
        oy in -5000.0..5000.0f64,
    ) {
        let original = site(seed);
        let moved = moved_site(&original, theta, [ox, oy]);
        let map_a = SceneMap::new(&original.1, &original.2, 15.0);
        let map_b = SceneMap::new(&moved.1, &moved.2, 15.0);
        let a = Harmonizer::new(&original.0, &map_a, HarmonizeConfig::default());
        let b = Harmonizer::new(&moved.0, &map_b, HarmonizeConfig::default());
        let mut compared = 0;
        for (ti, track) in original.0.tracks.iter().enumerate() {
            for si in (0..track.samples.len()).step_by(7) {
                let (ta, tb) = (a.tokens(ti, si), b.tokens(ti, si));
                prop_assert_eq!(ta.is_some(), tb.is_some());
                let (Some(ta), Some(tb)) = (ta, tb) else { continue };
                prop_assert_eq!(ta.neighbor_mask, tb.neighbor_mask);
                prop_assert_eq!(ta.pedestrian_mask, tb.pedestrian_mask);
                prop_assert_eq!(ta.lane_mask, tb.lane_mask);
                prop_assert_eq!(ta.stop_line_mask, tb.stop_line_mask);
                for (i, (x, y)) in flat(&ta).iter().zip(flat(&tb)).enumerate() {
                    prop_assert!((x - y).abs() <= 1e-4, "feature {i} of track {ti} sample {si} differs: {x} vs {y}");
                }
                compared += 1;
            }
        }
        prop_assert!(compared > 50);
    }
}

#[test]
fn scenes_see_neighbours_lanes_and_program_resolved_signals() {
    let (recording, movements, stops) = site(3);
    let map = SceneMap::new(&movements, &stops, 15.0);
    let h = Harmonizer::new(&recording, &map, HarmonizeConfig::default());
    assert_eq!(h.green_resolution(), phaseshift::harmonize::GreenResolution::FromProgram);
    // At 0.5 s only A has a state (green): its lines are protected, B is still unknown.
    let states = h.stop_line_states(0.5);
    use phaseshift::data::CanonicalSignal::*;
    assert_eq!(states, vec![ProtectedGreen, ProtectedGreen, Unknown]);
    // At 2.0 s B is green and A red.
    assert_eq!(h.stop_line_states(2.0), vec![Red, Red, ProtectedGreen]);
    // For a millisecond after 3.0 s both are green: every line has a conflicting movement of
    // equal or higher priority on the other group, so every green is permissive.
    assert_eq!(h.stop_line_states(3.0005), vec![PermissiveGreen; 3]);
    let mut seen = [false; 3];
    for (ti, t) in recording.tracks.iter().enumerate() {
        for si in 0..t.samples.len() {
            if let Some(tok) = h.tokens(ti, si) {
                seen[0] |= tok.neighbor_mask[0];
                seen[1] |= tok.lane_mask[0][0];
                seen[2] |= tok.stop_line_mask[0];
            }
        }
    }
    assert_eq!(seen, [true; 3]);
}
