//! Signal mapping on the real SinD traffic-light logs: raw integer codes become canonical
//! states through the site mapping, and since SinD's `1` cannot tell protected from permissive
//! green, the harmonizer decides it from the program (which conflicting heads are green).

use std::path::PathBuf;

use phaseshift::data::{CanonicalSignal, Recording, SignalMapping, sind};
use phaseshift::harmonize::map::{MapMovement, MapStopLine, SceneMap};
use phaseshift::harmonize::{GreenResolution, HarmonizeConfig, Harmonizer};

fn sind_file(name: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sind/")).join(name)
}

const LOGS: [&str; 4] = [
    "changchun_507_009_Traffic_Lights.csv",
    "chongqing_6_22_NR_1_TrafficLight.csv",
    "tianjin_8_2_1_TrafficLight.csv",
    "xian_412_m1_Traffic_Lights.csv",
];

fn recording_with_lights(file: &str) -> Recording {
    Recording {
        site_id: file.into(),
        tracks: vec![],
        signals: sind::read_traffic_lights(sind_file(file)).expect("real log reads"),
        signal_mapping: SignalMapping::sind_codes(),
    }
}

#[test]
fn every_real_log_maps_to_canonical_red_yellow_green_cycles() {
    for file in LOGS {
        let rec = recording_with_lights(file);
        assert!(!rec.signals.is_empty(), "{file}: no lights");
        for log in &rec.signals {
            let states: Vec<CanonicalSignal> =
                log.changes.iter().map(|c| rec.signal_mapping.canonical(&log.group_id, &c.raw_state)).collect();
            assert!(states.iter().all(|s| *s != CanonicalSignal::Unknown), "{file} {}: unmapped code", log.group_id);
            // A vehicle head never jumps from green straight to red: yellow comes between.
            if log.group_id.starts_with("Pedestrian") {
                continue;
            }
            for pair in states.windows(2) {
                if pair[0].is_green() {
                    assert_eq!(pair[1], CanonicalSignal::Yellow, "{file} {}: green not followed by yellow", log.group_id);
                }
            }
        }
    }
}

/// A stylised cross for Chongqing's four vehicle heads: heads 1 and 3 hold the north and south
/// approaches (through and left), heads 2 and 4 the east and west ones.
fn chongqing_cross() -> (Vec<MapMovement>, Vec<MapStopLine>) {
    let m = |id: &str, entry: &str, exit: &str, turn: usize, poly: Vec<[f64; 2]>| MapMovement {
        id: id.into(),
        entry_zone: entry.into(),
        exit_zone: exit.into(),
        turn_index: turn,
        polyline: poly,
    };
    let movements = vec![
        m("N-S", "N", "S", 1, vec![[-2.0, 40.0], [-2.0, -40.0]]),
        m("N-E", "N", "E", 0, vec![[-2.0, 40.0], [-2.0, 4.0], [4.0, -2.0], [40.0, -2.0]]),
        m("S-N", "S", "N", 1, vec![[2.0, -40.0], [2.0, 40.0]]),
        m("S-W", "S", "W", 0, vec![[2.0, -40.0], [2.0, -4.0], [-4.0, 2.0], [-40.0, 2.0]]),
        m("E-W", "E", "W", 1, vec![[40.0, 2.0], [-40.0, 2.0]]),
        m("W-E", "W", "E", 1, vec![[-40.0, -2.0], [40.0, -2.0]]),
    ];
    let line = |a: [f64; 2], b: [f64; 2], ms: Vec<usize>, g: &str| MapStopLine { segment: [a, b], movements: ms, signal_group: g.into() };
    let stops = vec![
        line([-4.0, 10.0], [0.0, 10.0], vec![0, 1], "Vehicle Traffic light 1"),
        line([0.0, -10.0], [4.0, -10.0], vec![2, 3], "Vehicle Traffic light 3"),
        line([10.0, 0.0], [10.0, 4.0], vec![4], "Vehicle Traffic light 2"),
        line([-10.0, -4.0], [-10.0, 0.0], vec![5], "Vehicle Traffic light 4"),
    ];
    (movements, stops)
}

#[test]
fn chongqing_greens_are_resolved_from_the_program() {
    let rec = recording_with_lights("chongqing_6_22_NR_1_TrafficLight.csv");
    let (movements, stops) = chongqing_cross();
    let map = SceneMap::new(&movements, &stops, 15.0);
    let h = Harmonizer::new(&rec, &map, HarmonizeConfig::default());
    assert_eq!(h.green_resolution(), GreenResolution::FromProgram, "SinD's 1 cannot tell");
    let green = |group: &str, t: f64| rec.signal_at(group, t).is_green();
    let mut permissive = 0;
    for log in &rec.signals {
        for change in &log.changes {
            let t = change.t_s + 0.05;
            let states = h.stop_line_states(t);
            // North and south heads carry left turns that yield to the opposing through.
            for (line, opposing) in [(0, "Vehicle Traffic light 3"), (1, "Vehicle Traffic light 1")] {
                let own = stops[line].signal_group.as_str();
                if !green(own, t) {
                    assert!(!states[line].is_green());
                } else if green(opposing, t) {
                    assert_eq!(states[line], CanonicalSignal::PermissiveGreen, "t = {t}");
                    permissive += 1;
                } else {
                    assert_eq!(states[line], CanonicalSignal::ProtectedGreen, "t = {t}");
                }
            }
            // East and west heads serve through traffic only; they yield to no green here.
            for line in [2, 3] {
                let own = stops[line].signal_group.as_str();
                let expected = if green(own, t) { CanonicalSignal::ProtectedGreen } else { rec.signal_at(own, t) };
                assert_eq!(states[line], expected, "t = {t}");
            }
        }
    }
    assert!(permissive > 0, "the real log shows both north-south heads green together");
}
