//! The SinD and JSON importers on real SinD sample files and on deliberately broken inputs.
//!
//! Expected counts and state sequences below were counted independently from the files in
//! `tests/fixtures/sind/` (Python's `csv` module), not from this crate's output.

use std::path::{Path, PathBuf};

use phaseshift::data::json::{from_json_file, from_json_str, to_json_string, to_json_string_pretty};
use phaseshift::data::sind::{RAW_FRAME_RATE_HZ, read_recording, read_tracks, read_tracks_meta, read_traffic_lights};
use phaseshift::data::{
    AgentClass, CanonicalSignal, ImportError, Location, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track,
};

const SIND: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sind/");

fn sind(name: &str) -> PathBuf {
    Path::new(SIND).join(name)
}

fn name(path: &Path) -> String {
    path.display().to_string()
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

/// The first `n` raw states of a log, concatenated ("013013...").
fn states(log: &SignalLog, n: usize) -> String {
    log.changes.iter().take(n).map(|c| c.raw_state.as_str()).collect()
}

fn invalid_at(err: ImportError) -> Location {
    match err {
        ImportError::Invalid { at, .. } => at,
        other => panic!("expected an Invalid error, got {other}"),
    }
}

// ---------------------------------------------------------------------------------------------
// SinD, real files

#[test]
fn sind_xian_pedestrian_tracks() {
    let tracks = read_tracks(sind("xian_412_m1_Ped_smoothed_tracks.csv")).unwrap();
    assert_eq!(tracks.len(), 16);
    assert_eq!(tracks.iter().map(|t| t.samples.len()).sum::<usize>(), 3419);
    let ids: Vec<String> = (0..16).map(|i| format!("P{i}")).collect();
    assert_eq!(tracks.iter().map(|t| t.id.clone()).collect::<Vec<_>>(), ids);
    let lengths: Vec<usize> = tracks.iter().map(|t| t.samples.len()).collect();
    assert_eq!(lengths, [11, 336, 198, 263, 80, 231, 274, 267, 312, 194, 145, 169, 319, 501, 88, 31]);
    assert!(tracks.iter().all(|t| t.class == AgentClass::Pedestrian));
    assert!(tracks.iter().flat_map(|t| &t.samples).all(|s| s.heading_rad.is_none()));

    let p0 = &tracks[0].samples;
    assert!(close(p0[0].t_s, 7.607607607607608));
    assert!(close(p0[10].t_s, 8.608608608608609));
    assert_eq!((p0[0].x_m, p0[0].y_m), (-35.46949413587108, 32.35237500310035));
    assert!(close(p0[0].speed_mps.unwrap(), 4.5640610930525325));
    let last = tracks[15].samples.last().unwrap();
    assert!(close(last.t_s, 834.1341341341342));
}

#[test]
fn sind_tianjin_vehicle_meta_classes() {
    let meta = read_tracks_meta(sind("tianjin_8_2_1_Veh_tracks_meta.csv")).unwrap();
    assert_eq!(meta.len(), 611);
    let count = |name: &str| meta.iter().filter(|m| m.sind_class == name).count();
    // The same numbers as tianjin_8_2_1_recording_metas.csv.
    assert_eq!(
        [count("car"), count("truck"), count("bus"), count("bicycle"), count("motorcycle"), count("tricycle")],
        [268, 4, 4, 131, 171, 33]
    );
    let class = |c: AgentClass| meta.iter().filter(|m| m.class == c).count();
    assert_eq!(class(AgentClass::Motorcycle), 171 + 33, "tricycles are read as motorcycles");
    assert_eq!(class(AgentClass::Pedestrian), 0);
    let first = &meta[0];
    assert_eq!((first.track_id.as_str(), first.initial_frame, first.final_frame), ("12", 58, 230));
    assert_eq!(first.cross_type.as_deref(), Some("StraightCross"));
    // Trimmed: the file writes "yellow-light running " with a trailing space.
    assert_eq!(meta[2].signal_violation.as_deref(), Some("yellow-light running"));
}

#[test]
fn sind_xian_lights_with_empty_timestamp_and_out_of_order_rows() {
    let logs = read_traffic_lights(sind("xian_412_m1_Traffic_Lights.csv")).unwrap();
    let groups: Vec<&str> = logs.iter().map(|l| l.group_id.as_str()).collect();
    assert_eq!(groups, ["Traffic light 1", "Traffic light 2"]);
    // 43 rows, some repeated out of order: 22 changes per light once ordered by time.
    assert_eq!(logs.iter().map(|l| l.changes.len()).collect::<Vec<_>>(), [22, 22]);
    assert_eq!(states(&logs[0], 15), "013013013013013");
    assert_eq!(states(&logs[1], 15), "130130130130130");
    // The first row has no timestamp: RawFrameID 42 at 29.97 Hz.
    assert!(close(logs[0].changes[0].t_s, 42.0 / RAW_FRAME_RATE_HZ));
    assert!(close(logs[0].changes[0].t_s, 1.4014014014014013));
    assert!(close(logs[1].changes[0].t_s, 1.4014014014014013));
    let t1: Vec<f64> = logs[0].changes.iter().map(|c| c.t_s).collect();
    assert!(close(t1[1], 63.56356356) && close(t1[2], 125.5255255) && close(t1[3], 128.5285285));
    assert!(close(logs[1].changes[1].t_s, 60.46046046));
    assert!(close(t1[21], 909.2092092));
}

#[test]
fn sind_tianjin_lights_negative_times() {
    let logs = read_traffic_lights(sind("tianjin_8_2_1_TrafficLight.csv")).unwrap();
    assert_eq!(logs.len(), 8);
    for (i, log) in logs.iter().enumerate() {
        assert_eq!(log.group_id, format!("Traffic light {}", i + 1));
        assert_eq!(log.changes.len(), 61, "{}", log.group_id);
        assert!(close(log.changes[0].t_s, -16.3163163163163));
        let expected = if [0, 3, 4, 7].contains(&i) { "130130130130130" } else { "013013013013013" };
        assert_eq!(states(log, 15), expected, "{}", log.group_id);
    }
    assert!(close(logs[0].changes[1].t_s, 9.67634300967634));
    assert!(close(logs[1].changes[1].t_s, 13.6803470136803));
    // The last row repeats the state before it: not a change.
    assert!(close(logs[0].changes[60].t_s, 1183.71705038372));
}

#[test]
fn sind_chongqing_vehicle_and_pedestrian_lights() {
    let logs = read_traffic_lights(sind("chongqing_6_22_NR_1_TrafficLight.csv")).unwrap();
    let groups: Vec<&str> = logs.iter().map(|l| l.group_id.as_str()).collect();
    assert_eq!(
        groups,
        [
            "Vehicle Traffic light 1",
            "Vehicle Traffic light 2",
            "Vehicle Traffic light 3",
            "Vehicle Traffic light 4",
            "Pedestrian Traffic light 1",
            "Pedestrian Traffic light 2",
            "Pedestrian Traffic light 3",
            "Pedestrian Traffic light 4",
        ]
    );
    let counts: Vec<usize> = logs.iter().map(|l| l.changes.len()).collect();
    assert_eq!(counts, [61, 59, 61, 59, 40, 40, 40, 40]);
    assert_eq!(states(&logs[0], 15), "013013013013013");
    assert_eq!(states(&logs[1], 15), "301301301301301");
    assert_eq!(states(&logs[4], 15), "010101010101010");
    assert!(close(logs[0].changes[0].t_s, -14.51451451));
    assert!(close(logs[4].changes[1].t_s, 14.41441441));
}

#[test]
fn sind_changchun_vehicle_lights() {
    let logs = read_traffic_lights(sind("changchun_507_009_Traffic_Lights.csv")).unwrap();
    let groups: Vec<&str> = logs.iter().map(|l| l.group_id.as_str()).collect();
    assert_eq!(groups, ["Vehicle Traffic light 1", "Vehicle Traffic light 2"]);
    assert_eq!(logs.iter().map(|l| l.changes.len()).collect::<Vec<_>>(), [58, 57]);
    assert_eq!(states(&logs[0], 15), "013013013013013");
    assert_eq!(states(&logs[1], 15), "301301301301301");
    assert!(close(logs[0].changes[0].t_s, 27.92792793));
    assert!(close(logs[1].changes[2].t_s, 73.07307307));
}

#[test]
fn sind_xian_recording_validates_and_maps_codes() {
    let ped = sind("xian_412_m1_Ped_smoothed_tracks.csv");
    let lights = sind("xian_412_m1_Traffic_Lights.csv");
    let rec = read_recording("xian_412", &[&ped], Some(&lights)).unwrap();
    assert_eq!(rec.site_id, "xian_412");
    assert_eq!(rec.tracks.len(), 16);
    assert_eq!(rec.signals.len(), 2);
    assert_eq!(rec.signal_mapping, SignalMapping::sind_codes());
    assert_eq!(rec.signal_at("Traffic light 1", 0.0), CanonicalSignal::Unknown);
    assert_eq!(rec.signal_at("Traffic light 1", 62.0), CanonicalSignal::Red);
    assert_eq!(rec.signal_at("Traffic light 1", 64.0), CanonicalSignal::PermissiveGreen);
    assert_eq!(rec.signal_at("Traffic light 2", 61.0), CanonicalSignal::Yellow);

    // The same files twice: every track id is a duplicate, reported at the second file.
    let err = read_recording("xian_412", &[&ped, &ped], None).unwrap_err();
    assert_eq!(invalid_at(err), Location::track(&name(&ped), "P0"));
}

#[test]
fn sind_recording_survives_json_round_trip() {
    let rec =
        read_recording("xian_412", &[sind("xian_412_m1_Ped_smoothed_tracks.csv")], Some(&sind("xian_412_m1_Traffic_Lights.csv"))).unwrap();
    let back = from_json_str("roundtrip", &to_json_string(&rec)).unwrap();
    assert_eq!(back, rec);
}

// ---------------------------------------------------------------------------------------------
// SinD, broken inputs

const PED_HEADER: &str = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,ax,ay\n";

fn temp_file(dir: &tempfile::TempDir, file: &str, content: &[u8]) -> PathBuf {
    let path = dir.path().join(file);
    std::fs::write(&path, content).unwrap();
    path
}

fn tracks_error(body: &str) -> (PathBuf, Location, String) {
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "tracks.csv", format!("{PED_HEADER}{body}").as_bytes());
    let err = read_tracks(&path).unwrap_err();
    let message = err.to_string();
    (path.clone(), invalid_at(err), message)
}

#[test]
fn sind_nan_and_infinite_values_name_track_and_row() {
    for bad in ["NaN", "nan", "inf", "-inf", "1e999"] {
        let (path, at, msg) = tracks_error(&format!("P1,1,100,pedestrian,1,2,0,0,0,0\nP1,2,200,pedestrian,{bad},2,0,0,0,0\n"));
        assert_eq!(at, Location::row(&name(&path), "P1", 1), "{bad}");
        assert!(msg.contains("not finite") && msg.contains("line 3"), "{bad}: {msg}");
    }
    // An optional column too (vy of a speed).
    let (path, at, _) = tracks_error("P1,1,100,pedestrian,1,2,0,0,0,0\nP2,2,200,pedestrian,1,2,0,NaN,0,0\n");
    assert_eq!(at, Location::row(&name(&path), "P2", 1));
    // Not a number at all.
    let (path, at, msg) = tracks_error("P1,1,abc,pedestrian,1,2,0,0,0,0\n");
    assert_eq!(at, Location::row(&name(&path), "P1", 0));
    assert!(msg.contains("timestamp_ms"), "{msg}");
}

#[test]
fn sind_non_increasing_time_names_track_and_row() {
    let (path, at, msg) =
        tracks_error("P1,1,100,pedestrian,1,2,0,0,0,0\nP1,2,200,pedestrian,1,2,0,0,0,0\nP1,3,200,pedestrian,1,2,0,0,0,0\n");
    assert_eq!(at, Location::row(&name(&path), "P1", 2));
    assert!(msg.contains("does not increase"), "{msg}");
    let (path, at, _) = tracks_error("P1,2,200,pedestrian,1,2,0,0,0,0\nP1,1,100,pedestrian,1,2,0,0,0,0\n");
    assert_eq!(at, Location::row(&name(&path), "P1", 1));
}

#[test]
fn sind_non_contiguous_track_id_is_a_duplicate() {
    let (path, at, msg) =
        tracks_error("P1,1,100,pedestrian,1,2,0,0,0,0\nP2,1,100,pedestrian,1,2,0,0,0,0\nP1,5,500,pedestrian,1,2,0,0,0,0\n");
    assert_eq!(at, Location::row(&name(&path), "P1", 2));
    assert!(msg.contains("duplicate track id"), "{msg}");
}

#[test]
fn sind_unknown_class_names_track_and_row() {
    let (path, at, msg) = tracks_error("P1,1,100,pedestrian,1,2,0,0,0,0\nV9,1,100,scooter,1,2,0,0,0,0\n");
    assert_eq!(at, Location::row(&name(&path), "V9", 1));
    assert!(msg.contains("scooter"), "{msg}");
    // A class that changes within a track.
    let (path, at, _) = tracks_error("V1,1,100,car,1,2,0,0,0,0\nV1,2,200,bus,1,2,0,0,0,0\n");
    assert_eq!(at, Location::row(&name(&path), "V1", 1));
}

#[test]
fn sind_unreadable_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing_Ped_smoothed_tracks.csv");
    for err in [
        read_tracks(&missing).unwrap_err(),
        read_traffic_lights(&missing).unwrap_err(),
        read_tracks_meta(&missing).unwrap_err(),
        read_recording("s", &[&missing], None).unwrap_err(),
    ] {
        assert!(matches!(err, ImportError::Unreadable { .. }), "{err}");
        assert_eq!(err.location(), &Location::file(&name(&missing)));
    }

    // Binary garbage (not UTF-8), text that is not a SinD CSV, and an empty file.
    let binary = temp_file(&dir, "binary.csv", &[0x89, b'P', b'N', b'G', 0xff, 0xfe, 0, 1, b'\n', 0xc3, 0x28]);
    let text = temp_file(&dir, "text.csv", b"Lorem ipsum dolor sit amet\nconsectetur adipiscing\n");
    let empty = temp_file(&dir, "empty.csv", b"");
    for path in [&binary, &text, &empty] {
        for err in [read_tracks(path).unwrap_err(), read_traffic_lights(path).unwrap_err()] {
            assert_eq!(err.location(), &Location::file(&name(path)), "{err}");
        }
    }

    // A row with the wrong number of fields names its data row.
    let ragged = temp_file(&dir, "ragged.csv", format!("{PED_HEADER}P1,1,100,pedestrian,1,2,0,0,0,0\nP1,2\n").as_bytes());
    let err = read_tracks(&ragged).unwrap_err();
    assert_eq!(invalid_at(err), Location::file_row(&name(&ragged), 1));
}

#[test]
fn sind_unknown_light_code_names_light_and_row() {
    let dir = tempfile::tempdir().unwrap();
    let path =
        temp_file(&dir, "x_TrafficLight.csv", b"RawFrameID,timestamp(ms),Traffic light 1,Traffic light 2\n30,1000,0,1\n60,2000,1,2\n");
    let err = read_traffic_lights(&path).unwrap_err();
    let msg = err.to_string();
    assert_eq!(invalid_at(err), Location::row(&name(&path), "Traffic light 2", 1));
    assert!(msg.contains("unknown light code \"2\"") && msg.contains("line 3"), "{msg}");

    for bad in ["", "1.0", "green"] {
        let body = format!("RawFrameID,timestamp(ms),Traffic light 1\n30,1000,{bad}\n");
        let path = temp_file(&dir, "y_TrafficLight.csv", body.as_bytes());
        let err = read_traffic_lights(&path).unwrap_err();
        assert_eq!(invalid_at(err), Location::row(&name(&path), "Traffic light 1", 0), "{bad:?}");
    }

    // A non-finite or missing time names the row.
    let path = temp_file(&dir, "z_TrafficLight.csv", b"RawFrameID,timestamp(ms),Traffic light 1\n30,1000,0\n,,1\n60,inf,1\n");
    let err = read_traffic_lights(&path).unwrap_err();
    assert_eq!(invalid_at(err), Location::file_row(&name(&path), 1));
}

// ---------------------------------------------------------------------------------------------
// JSON

fn sample(t_s: f64, x_m: f64) -> Sample {
    Sample { t_s, x_m, y_m: -x_m / 3.0, heading_rad: Some(0.1 * t_s), speed_mps: None }
}

fn example() -> Recording {
    let mut mapping = SignalMapping::sind_codes();
    mapping.groups.insert("Traffic light 1".into(), [("1".to_string(), CanonicalSignal::ProtectedGreen)].into_iter().collect());
    Recording {
        site_id: "site/ä".into(),
        tracks: AgentClass::ALL
            .iter()
            .enumerate()
            .map(|(i, &class)| Track {
                id: format!("t{i}"),
                class,
                samples: (0..5).map(|k| sample(k as f64 * 0.1 + i as f64 / 7.0, 1.0 / (k + 1) as f64)).collect(),
            })
            .collect(),
        signals: vec![
            SignalLog {
                group_id: "Traffic light 1".into(),
                changes: vec![
                    SignalChange { t_s: -16.3163163163163, raw_state: "1".into() },
                    SignalChange { t_s: 9.67634300967634, raw_state: "3".into() },
                ],
            },
            SignalLog { group_id: "empty".into(), changes: vec![] },
        ],
        signal_mapping: mapping,
    }
}

#[test]
fn json_round_trip_is_lossless() {
    let rec = example();
    assert_eq!(from_json_str("request", &to_json_string(&rec)).unwrap(), rec);
    assert_eq!(from_json_str("request", &to_json_string_pretty(&rec)).unwrap(), rec);

    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "rec.json", to_json_string(&rec).as_bytes());
    assert_eq!(from_json_file(&path).unwrap(), rec);
}

/// A two-sample, one-track document with `sample1` as the second sample's JSON.
fn doc_with(sample1: &str) -> String {
    format!(
        r#"{{"site_id": "s",
  "tracks": [
    {{"id": "a", "class": "car", "samples": [
      {{"t_s": 0.0, "x_m": 1.0, "y_m": 2.0}},
      {sample1}
    ]}}
  ]}}"#
    )
}

fn json_error(text: &str) -> (Location, String) {
    let err = from_json_str("request", text).unwrap_err();
    let msg = err.to_string();
    (invalid_at(err), msg)
}

#[test]
fn json_infinite_and_nan_values_name_track_and_row() {
    let (at, msg) = json_error(&doc_with(r#"{"t_s": 0.1, "x_m": 1e999, "y_m": 2.0}"#));
    assert_eq!(at, Location::row("request", "a", 1));
    assert!(msg.contains("out of range") && msg.contains("line 5"), "{msg}");
    let (at, _) = json_error(&doc_with(r#"{"t_s": 0.1, "x_m": 1.0, "y_m": 2.0, "speed_mps": -1e400}"#));
    assert_eq!(at, Location::row("request", "a", 1));
    let (at, msg) = json_error(&doc_with(r#"{"t_s": 0.1, "x_m": NaN, "y_m": 2.0}"#));
    assert_eq!(at, Location::row("request", "a", 1));
    assert!(msg.contains("line 5"), "{msg}");
    // A signal change time.
    let text = r#"{"site_id":"s","tracks":[],"signals":[{"group_id":"g","changes":[{"t_s":1e999,"raw_state":"0"}]}]}"#;
    assert_eq!(json_error(text).0, Location::row("request", "g", 0));
    // A recording built in code with an infinite value is rejected by validate as well.
    let mut rec = example();
    rec.tracks[2].samples[3].x_m = f64::INFINITY;
    let err = rec.validate("request").unwrap_err();
    assert_eq!(err.location(), &Location::row("request", "t2", 3));
}

#[test]
fn json_non_increasing_time_names_track_and_row() {
    let (at, msg) = json_error(&doc_with(r#"{"t_s": 0.0, "x_m": 1.0, "y_m": 2.0}"#));
    assert_eq!(at, Location::row("request", "a", 1));
    assert!(msg.contains("does not increase"), "{msg}");
    let text = r#"{"site_id":"s","tracks":[],"signals":[{"group_id":"g","changes":[
        {"t_s":1,"raw_state":"0"},{"t_s":0.5,"raw_state":"1"}]}]}"#;
    assert_eq!(json_error(text).0, Location::row("request", "g", 1));
}

#[test]
fn json_duplicate_track_ids_name_the_track() {
    let text = r#"{"site_id":"s","tracks":[
        {"id":"a","class":"car","samples":[]},
        {"id":"b","class":"bus","samples":[]},
        {"id":"a","class":"truck","samples":[]}]}"#;
    let (at, msg) = json_error(text);
    assert_eq!(at, Location::track("request", "a"));
    assert!(msg.contains("duplicate track id"), "{msg}");
    let text = r#"{"site_id":"s","tracks":[],"signals":[{"group_id":"g","changes":[]},{"group_id":"g","changes":[]}]}"#;
    assert_eq!(json_error(text).0, Location::track("request", "g"));
}

#[test]
fn json_unknown_class_names_the_track() {
    let text = r#"{"site_id":"s","tracks":[
        {"id":"a","class":"car","samples":[]},
        {"id":"b","class":"tricycle","samples":[{"t_s":0,"x_m":0,"y_m":0}]}]}"#;
    let (at, msg) = json_error(text);
    assert_eq!(at, Location::track("request", "b"));
    assert!(msg.contains("tricycle") && msg.contains("motorcycle"), "{msg}");
    // The API takes the canonical names only.
    let (at, _) = json_error(&text.replace("tricycle", "Cars"));
    assert_eq!(at, Location::track("request", "b"));
}

#[test]
fn json_malformed_documents_name_the_source_and_position() {
    for (text, line) in [
        ("", "line 1"),
        ("not json", "line 1"),
        ("{\"site_id\": \"s\",\n \"tracks\": [] ,}", "line 2"),
        ("[1, 2, 3]", "line 1"),
        ("{\"tracks\": []}", "line 1"),
        ("{\"site_id\": \"s\", \"tracks\": [], \"signal_mapping\": {\"default\": {\"0\": \"purple\"}}}", "line 1"),
        ("{\"site_id\": \"s\", \"tracks\": []} trailing", "line 1"),
    ] {
        let (at, msg) = json_error(text);
        assert_eq!(at, Location::file("request"), "{text:?}");
        assert!(msg.starts_with("request: ") && msg.contains(line), "{text:?}: {msg}");
    }
    // Inside a track: the track and the sample are named.
    let (at, msg) = json_error(&doc_with(r#"{"t_s": 0.1, "x_m": "one", "y_m": 2.0}"#));
    assert_eq!(at, Location::row("request", "a", 1));
    assert!(msg.contains("line 5"), "{msg}");
    let (at, _) = json_error(&doc_with(r#"{"t_s": 0.1, "y_m": 2.0}"#));
    assert_eq!(at, Location::row("request", "a", 1));
    // Cut off in the middle of a sample.
    let text = doc_with(r#"{"t_s": 0.1, "x_m": 1.0, "y_m": 2.0}"#);
    let (at, _) = json_error(&text[..text.find("0.1").unwrap()]);
    assert_eq!(at, Location::row("request", "a", 1));
}

#[test]
fn json_unreadable_files_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("missing.json");
    let err = from_json_file(&missing).unwrap_err();
    assert!(matches!(err, ImportError::Unreadable { .. }), "{err}");
    assert_eq!(err.location(), &Location::file(&name(&missing)));

    let binary = temp_file(&dir, "binary.json", &[0x89, b'P', b'N', b'G', 0xff, 0xfe, 0, 1]);
    let err = from_json_file(&binary).unwrap_err();
    assert_eq!(invalid_at(err), Location::file(&name(&binary)));
    // Invalid UTF-8 inside a string.
    let mut bytes = br#"{"site_id":"s","tracks":[{"id":"#.to_vec();
    bytes.extend_from_slice(&[b'"', 0xff, b'"']);
    bytes.extend_from_slice(br#","class":"car","samples":[]}]}"#);
    let path = temp_file(&dir, "utf8.json", &bytes);
    let err = from_json_file(&path).unwrap_err();
    assert_eq!(err.location().source, name(&path));
    assert_eq!(err.location().track.as_deref(), Some("tracks[0]"));
}
