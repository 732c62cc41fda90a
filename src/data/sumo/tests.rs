//! Unit tests of the SUMO importers: small XML written on the spot and the committed fixtures.

use super::*;
use crate::data::CanonicalSignal;

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sumo").join(name)
}

fn classes() -> ClassMap {
    [("car", AgentClass::Car), ("truck", AgentClass::Truck), ("ped", AgentClass::Pedestrian)]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

const FCD_OK: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<fcd-export>
    <timestep time="0.00"/>
    <timestep time="0.10">
        <vehicle id="v1" x="10.00" y="5.00" angle="90.00" type="car" speed="3.00" pos="1.0" lane="a_0"/>
        <person id="p1" x="0.00" y="0.00" angle="0.00" type="ped" speed="1.20" pos="0" edge="a"/>
    </timestep>
    <timestep time="0.20">
        <vehicle id="v1" x="10.30" y="5.00" angle="90.00" type="car" speed="3.00" pos="1.3" lane=":C_0_0"/>
    </timestep>
</fcd-export>
"#;

#[test]
fn angle_converts_to_ccw_radians_from_x() {
    use std::f64::consts::{FRAC_PI_2, PI};
    assert!((sumo_angle_to_heading(0.0) - FRAC_PI_2).abs() < 1e-12); // north
    assert!(sumo_angle_to_heading(90.0).abs() < 1e-12); // east
    assert!((sumo_angle_to_heading(180.0) + FRAC_PI_2).abs() < 1e-12); // south
    assert!((sumo_angle_to_heading(270.0) - PI).abs() < 1e-12); // west
}

#[test]
fn small_xml_reads_vehicles_and_persons() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "fcd.xml", FCD_OK);
    let data = read_fcd_xml_data(&p, &classes()).unwrap();
    assert_eq!(data.tracks.len(), 2);
    let v = &data.tracks[0];
    assert_eq!((v.id.as_str(), v.class, v.samples.len()), ("v1", AgentClass::Car, 2));
    assert!(v.samples[0].heading_rad.unwrap().abs() < 1e-9);
    assert_eq!(data.tracks[1].class, AgentClass::Pedestrian);
    assert_eq!(data.internal_lanes["v1"], vec![":C_0_0".to_string()]);
}

fn err_of(text: &str) -> ImportError {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "bad.xml", text);
    read_fcd_xml(&p, &classes()).unwrap_err()
}

#[test]
fn bad_xml_inputs_name_file_track_and_row() {
    let nan = FCD_OK.replace(r#"x="10.30""#, r#"x="NaN""#);
    let e = err_of(&nan);
    assert_eq!(e.location().track.as_deref(), Some("v1"));
    assert!(e.location().row.is_some());
    assert!(e.to_string().contains("bad.xml"), "{e}");
    assert!(e.to_string().contains("not finite"), "{e}");

    let inf = FCD_OK.replace(r#"speed="1.20""#, r#"speed="inf""#);
    assert!(err_of(&inf).to_string().contains("p1"));

    let back = FCD_OK.replace(r#"<timestep time="0.20">"#, r#"<timestep time="0.10">"#);
    let e = err_of(&back);
    assert!(e.to_string().contains("does not increase"), "{e}");
    assert_eq!(e.location().track.as_deref(), Some("v1"));

    let dup = FCD_OK.replace(r#"<person id="p1""#, r#"<person id="v1""#);
    let e = err_of(&dup);
    assert!(e.to_string().contains("duplicate id"), "{e}");

    let unknown = FCD_OK.replace(r#"type="ped""#, r#"type="tram""#);
    let e = err_of(&unknown);
    assert!(e.to_string().contains("unknown vehicle type"), "{e}");
    assert_eq!(e.location().track.as_deref(), Some("p1"));

    let missing = FCD_OK.replace(r#" y="5.00""#, "");
    assert!(err_of(&missing).to_string().contains("missing attribute y"));

    let e = err_of("<fcd-export><timestep time=\"0\"><vehicle id=\"a\"");
    assert!(matches!(e, ImportError::Invalid { .. }));

    let e = read_fcd_xml(Path::new("/nonexistent/fcd.xml"), &classes()).unwrap_err();
    assert!(matches!(e, ImportError::Unreadable { .. }));
    assert!(e.to_string().contains("/nonexistent/fcd.xml"));
    let e = read_fcd_parquet(Path::new("/nonexistent/fcd.parquet"), &classes()).unwrap_err();
    assert!(matches!(e, ImportError::Unreadable { .. }));
}

#[test]
fn garbage_parquet_is_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "fcd.parquet", "this is not parquet");
    assert!(read_fcd_parquet(&p, &classes()).is_err());
}

#[test]
fn tls_states_become_one_log_per_link() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "tls.xml",
        r#"<tlsStates>
    <tlsState time="0.00" id="C" programID="0" phase="0" state="Grg"/>
    <tlsState time="30.00" id="C" programID="0" phase="1" state="yrg"/>
    <tlsState time="34.00" id="C" programID="0" phase="2" state="rGg"/>
</tlsStates>"#,
    );
    let logs = read_tls_states(&p, None).unwrap();
    assert_eq!(logs.len(), 3);
    assert_eq!(logs[0].changes.len(), 3);
    assert_eq!(logs[2].changes.len(), 1);
    let rec = Recording { site_id: "t".into(), tracks: vec![], signals: logs, signal_mapping: SignalMapping::sumo_letters() };
    assert_eq!(rec.signal_at("0", 31.0), CanonicalSignal::Yellow);
    assert_eq!(rec.signal_at("1", 40.0), CanonicalSignal::ProtectedGreen);
    assert_eq!(rec.signal_at("2", 40.0), CanonicalSignal::PermissiveGreen);

    let bad = write(
        dir.path(),
        "bad_tls.xml",
        r#"<tlsStates><tlsState time="5" id="C" state="Gr"/><tlsState time="4" id="C" state="rG"/></tlsStates>"#,
    );
    let e = read_tls_states(&bad, None).unwrap_err();
    assert_eq!(e.location().track.as_deref(), Some("C"));
    assert_eq!(e.location().row, Some(1));
}

/// The committed fixture is one short real SUMO 1.28 run written both as parquet and XML.
#[test]
fn parquet_and_xml_fixtures_agree() {
    let classes = fixture_classes();
    let a = read_fcd_parquet_data(&fixture("fcd.parquet"), &classes).unwrap();
    let b = read_fcd_xml_data(&fixture("fcd.xml"), &classes).unwrap();
    assert!(a.tracks.len() > 5);
    assert!(a.tracks.iter().any(|t| t.class == AgentClass::Pedestrian));
    assert!(a.tracks.iter().any(|t| t.class.is_vehicle()));
    assert_eq!(a.tracks.len(), b.tracks.len());
    let by_id: HashMap<_, _> = b.tracks.iter().map(|t| (t.id.as_str(), t)).collect();
    for ta in &a.tracks {
        let tb = by_id[ta.id.as_str()];
        assert_eq!(ta.class, tb.class, "{}", ta.id);
        assert_eq!(ta.samples.len(), tb.samples.len(), "{}", ta.id);
        for (sa, sb) in ta.samples.iter().zip(&tb.samples) {
            // XML rounds to 2 decimals; parquet keeps full precision.
            assert!((sa.t_s - sb.t_s).abs() < 1e-6);
            assert!((sa.x_m - sb.x_m).abs() < 0.006, "{} {sa:?} {sb:?}", ta.id);
            assert!((sa.y_m - sb.y_m).abs() < 0.006, "{} {sa:?} {sb:?}", ta.id);
            let dh = (sa.heading_rad.unwrap() - sb.heading_rad.unwrap()).rem_euclid(std::f64::consts::TAU);
            assert!(dh.min(std::f64::consts::TAU - dh) < 1e-3);
            assert!((sa.speed_mps.unwrap() - sb.speed_mps.unwrap()).abs() < 0.006);
        }
    }
    assert_eq!(a.internal_lanes, b.internal_lanes);
    let rec = read_recording("fx", &fixture("fcd.parquet"), Some(&fixture("tls.xml")), &classes).unwrap();
    assert!(!rec.signals.is_empty());
    assert!(rec.signals.iter().all(|s| !s.changes.is_empty()));
}

fn fixture_classes() -> ClassMap {
    [("car", AgentClass::Car), ("truck", AgentClass::Truck), ("ped", AgentClass::Pedestrian)]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
}

/// When a person is the first road user SUMO writes, the columns are `person_*`.
#[test]
fn person_first_parquet_reads_the_same_way() {
    let data = read_fcd_parquet_data(&fixture("fcd_person_first.parquet"), &fixture_classes()).unwrap();
    assert!(data.tracks.iter().any(|t| t.class == AgentClass::Pedestrian));
    assert!(data.tracks.iter().any(|t| t.class == AgentClass::Car));
}

#[test]
fn unknown_class_in_parquet_is_an_error() {
    let mut classes = fixture_classes();
    classes.remove("ped");
    let e = read_fcd_parquet(&fixture("fcd.parquet"), &classes).unwrap_err();
    assert!(e.to_string().contains("unknown vehicle type"), "{e}");
    assert!(e.location().track.is_some());
}

#[test]
fn missing_column_is_an_error() {
    // The native store's tracks.parquet is parquet but not FCD.
    let dir = tempfile::tempdir().unwrap();
    let rec = Recording {
        site_id: "x".into(),
        tracks: vec![Track {
            id: "a".into(),
            class: AgentClass::Car,
            samples: vec![Sample { t_s: 0.0, x_m: 0.0, y_m: 0.0, heading_rad: None, speed_mps: None }],
        }],
        signals: vec![],
        signal_mapping: SignalMapping::default(),
    };
    crate::data::store::write_dir(&rec, dir.path()).unwrap();
    let e = read_fcd_parquet(&dir.path().join("tracks.parquet"), &classes()).unwrap_err();
    assert!(e.to_string().contains("missing column"), "{e}");
}
