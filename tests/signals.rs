//! Signal states from the standard forms agencies hold, on real samples (`tests/fixtures/atspm`,
//! `j2735`, `taf-bw`, each with its SOURCE.md): the importers, their errors, and registration of
//! a site whose signals come in one of these forms over real HTTP.
//!
//! Every expected number below was computed from the raw files with python3 (+ pyarrow for the
//! parquet), not from this crate's output; the commands are beside the assertions.

mod common;

use std::path::{Path, PathBuf};

use phaseshift::benchmark::stats::signal_cycles;
use phaseshift::data::j2735::spat_from_slice;
use phaseshift::data::signals::{Epoch, SignalFormat, SignalImport, read_signals};
use phaseshift::data::{CanonicalSignal, ImportError, Location, SignalLog};
use serde_json::Value;

use common::{KEY, Server, multipart};

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(rel)
}

fn name(path: &Path) -> String {
    path.display().to_string()
}

fn group<'a>(import: &'a SignalImport, id: &str) -> &'a SignalLog {
    import.signals.iter().find(|l| l.group_id == id).unwrap_or_else(|| panic!("no group {id}"))
}

fn changes(log: &SignalLog) -> Vec<(f64, &str)> {
    log.changes.iter().map(|c| (c.t_s, c.raw_state.as_str())).collect()
}

fn ids(import: &SignalImport) -> Vec<&str> {
    import.signals.iter().map(|l| l.group_id.as_str()).collect()
}

fn invalid(err: ImportError) -> (Location, String) {
    match err {
        ImportError::Invalid { at, message } => (at, message),
        other => panic!("expected an Invalid error, got {other}"),
    }
}

fn temp_file(dir: &tempfile::TempDir, file: &str, content: &[u8]) -> PathBuf {
    let path = dir.path().join(file);
    std::fs::write(&path, content).unwrap();
    path
}

// ---------------------------------------------------------------------------------- ATSPM

const ATSPM_PARQUET: &str = "atspm/sample_raw_data.parquet";
const ATSPM_CSV: &str = "atspm/sample_12h00-12h15_atspm5.csv";

/// Change counts and first changes per group:
///
/// ```text
/// python3 -c "import pyarrow.parquet as pq
/// df = pq.read_table('tests/fixtures/atspm/sample_raw_data.parquet').to_pandas()
/// kind = {1: 'phase', 8: 'phase', 10: 'phase', 32: 'phase', 33: 'phase', 61: 'overlap', 62: 'overlap',
///         63: 'overlap', 64: 'overlap', 65: 'overlap', 66: 'overlap'}
/// s = df[df.EventId.isin(list(kind))]; t0 = s.TimeStamp.min(); logs = {}
/// for r in s.itertuples():
///     L = logs.setdefault(f'{kind[r.EventId]}-{r.Parameter}', []); t = (r.TimeStamp - t0).value // 1000 / 1e6
///     if L and L[-1][0] == t: L[-1] = (t, r.EventId)
///     elif not L or L[-1][1] != r.EventId: L.append((t, r.EventId))
/// [print(g, len(L), L[:4]) for g, L in sorted(logs.items())]"
/// ```
#[test]
fn atspm_parquet_gives_one_log_per_phase_and_overlap() {
    let import = read_signals(fixture(ATSPM_PARQUET), SignalFormat::Atspm, None).unwrap();
    assert_eq!(ids(&import), ["overlap-5", "overlap-6", "phase-2", "phase-5", "phase-6", "phase-8"]);
    let counts: Vec<usize> = import.signals.iter().map(|l| l.changes.len()).collect();
    assert_eq!(counts, [272, 293, 242, 272, 293, 242]);
    // The epoch is the first state event, 2024-04-15 12:00:00 (controller time).
    assert_eq!(import.epoch_us, 1_713_182_400_000_000);
    assert_eq!(changes(group(&import, "phase-2"))[..4], [(70.1, "8"), (74.1, "10"), (88.6, "1"), (157.7, "8")]);
    assert_eq!(changes(group(&import, "overlap-5"))[..4], [(0.0, "66"), (13.5, "63"), (17.5, "65"), (150.0, "66")]);
    let m = &import.mapping;
    assert_eq!(m.canonical("phase-2", "1"), CanonicalSignal::ProtectedGreen);
    assert_eq!(m.canonical("phase-2", "8"), CanonicalSignal::Yellow);
    assert_eq!(m.canonical("phase-2", "10"), CanonicalSignal::Red);
    assert_eq!(m.canonical("overlap-5", "66"), CanonicalSignal::Unknown);
}

/// Phase 2's cycles through the `bench stats` routine, against this independent computation
/// from the raw events (onset-to-onset cycles of BeginGreen; green = BeginGreen to the next
/// phase-2 event; share = mean over cycles of green in the cycle / cycle length; median = the
/// upper one, index n/2, as `signal_cycles` defines it):
///
/// ```text
/// python3 -c "import pyarrow.parquet as pq, statistics as st
/// df = pq.read_table('tests/fixtures/atspm/sample_raw_data.parquet').to_pandas()
/// e = df[(df.Parameter == 2) & df.EventId.isin([1, 8, 10])]
/// t = [(r.TimeStamp.value // 1000 / 1e6, r.EventId) for r in e.itertuples()]
/// on = [s for s, c in t if c == 1]
/// greens = [(s, next((u for u, d in t if u > s and d != 1), s)) for s, c in t if c == 1]
/// cyc = list(zip(on, on[1:])); L = [b - a for a, b in cyc]
/// share = st.mean(sum(max(0, min(g1, b) - max(g0, a)) for g0, g1 in greens) / (b - a) for a, b in cyc)
/// print(len(cyc), round(sorted(L)[len(L) // 2], 6), round(st.mean(L), 6), round(st.pstdev(L) / st.mean(L), 6), round(share, 6))"
/// 80 77.7 88.33375 0.34289 0.720595
/// ```
#[test]
fn atspm_phase_2_cycles_match_the_independent_computation() {
    let import = read_signals(fixture(ATSPM_PARQUET), SignalFormat::Atspm, None).unwrap();
    let stats = signal_cycles(std::slice::from_ref(group(&import, "phase-2")), &import.mapping);
    let near = |got: f64, want: f64| (got - want).abs() < 5e-6;
    assert_eq!(stats.cycles, 80);
    assert!(near(stats.median_s, 77.7), "{stats:?}");
    assert!(near(stats.mean_s, 88.33375), "{stats:?}");
    assert!(near(stats.cov, 0.34289), "{stats:?}");
    assert!(near(stats.mean_green_split, 0.720595), "{stats:?}");
}

#[test]
fn atspm_csv_in_atspm5_spelling_equals_the_parquet_over_its_quarter_hour() {
    let csv = read_signals(fixture(ATSPM_CSV), SignalFormat::Atspm, None).unwrap();
    let parquet = read_signals(fixture(ATSPM_PARQUET), SignalFormat::Atspm, None).unwrap();
    assert_eq!(csv.epoch_us, parquet.epoch_us);
    assert_eq!(ids(&csv), ids(&parquet));
    for log in &csv.signals {
        let full = changes(group(&parquet, &log.group_id));
        let prefix: Vec<_> = full.into_iter().filter(|(t, _)| *t < 900.0).collect();
        assert_eq!(changes(log), prefix, "{}", log.group_id);
    }
    // 24 phase-2 changes before 12:15 (the python above, counting t < 900).
    assert_eq!(group(&csv, "phase-2").changes.len(), 24);
}

#[test]
fn atspm_epoch_moves_the_time_axis() {
    let epoch = Epoch::parse("2024-04-15 12:01:00").unwrap();
    let import = read_signals(fixture(ATSPM_PARQUET), SignalFormat::Atspm, Some(epoch)).unwrap();
    assert!((group(&import, "phase-2").changes[0].t_s - 10.1).abs() < 1e-9);
    assert_eq!(group(&import, "phase-5").changes[0].t_s, -60.0);
}

#[test]
fn atspm_bad_cell_names_file_and_row() {
    let text = std::fs::read_to_string(fixture(ATSPM_CSV)).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    // Data row 2000 is line 2002 (line 1 is the header).
    let cells: Vec<&str> = lines[2001].split(',').collect();
    lines[2001] = format!("{},{},x{},{}", cells[0], cells[1], cells[2], cells[3]);
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "events.csv", lines.join("\n").as_bytes());
    let (at, message) = invalid(read_signals(&path, SignalFormat::Atspm, None).unwrap_err());
    assert_eq!(at, Location::file_row(&name(&path), 2000));
    assert!(message.contains("EventCode") && message.contains("line 2002"), "{message}");
}

// ---------------------------------------------------------------------------------- J2735

const ODE: &str = "j2735/valid.spat.json";
const PROCESSED: &str = "j2735/sample.processed-spat.json";

#[test]
fn ode_spat_sample_gives_its_six_groups_at_the_dsecond_instant() {
    let import = read_signals(fixture(ODE), SignalFormat::J2735Spat, None).unwrap();
    assert_eq!(ids(&import), ["1", "2", "4", "5", "6", "8"]);
    for (id, state) in
        [("1", "stop-And-Remain"), ("2", "protected-Movement-Allowed"), ("4", "stop-And-Remain"), ("6", "protected-Movement-Allowed")]
    {
        assert_eq!(changes(group(&import, id)), [(0.0, state)], "{id}");
    }
    // odeReceivedAt 2022-10-18T23:02:53.824251Z, moy null, timeStamp 35176 ms → 23:02:35.176Z:
    // python3 -c "import datetime as d; print(int(d.datetime(2022,10,18,23,2,35,176000,tzinfo=d.timezone.utc).timestamp()*1e6))"
    assert_eq!(import.epoch_us, 1_666_134_155_176_000);
    assert_eq!(import.mapping.canonical("2", "protected-Movement-Allowed"), CanonicalSignal::ProtectedGreen);
    assert_eq!(import.mapping.canonical("1", "stop-And-Remain"), CanonicalSignal::Red);
}

#[test]
fn processed_spat_sample_is_read_at_its_utc_time_stamp() {
    let epoch = Epoch::AtUs(0);
    let import = read_signals(fixture(PROCESSED), SignalFormat::J2735Spat, Some(epoch)).unwrap();
    assert_eq!(ids(&import), ["1", "2", "3", "4", "5", "6", "7", "8"]);
    // utcTimeStamp 2022-11-17T22:55:28.744Z = 1668725728.744 s since 1970.
    assert_eq!(changes(group(&import, "7")), [(1_668_725_728.744, "protected-Movement-Allowed")]);
    assert_eq!(changes(group(&import, "3")), [(1_668_725_728.744, "stop-And-Remain")]);
}

/// The ODE sample, then the same message one second later with group 2 in its clearance.
fn two_ode_messages() -> (Value, Value) {
    let first: Value = serde_json::from_slice(&std::fs::read(fixture(ODE)).unwrap()).unwrap();
    let mut second = first.clone();
    let state = second.pointer_mut("/payload/data/intersectionStateList/intersectionStatelist/0").unwrap();
    state["timeStamp"] = 36_176.into();
    state["states"]["movementList"][0]["state_time_speed"]["movementEventList"][0]["eventState"] = "PROTECTED_CLEARANCE".into();
    (first, second)
}

#[test]
fn spat_streams_as_json_lines_or_an_array_give_the_changes() {
    let (first, second) = two_ode_messages();
    let lines = format!("{first}\n{second}\n");
    let array = Value::Array(vec![second.clone(), first.clone()]).to_string();
    for (what, text) in [("lines", lines), ("array", array)] {
        let import = spat_from_slice(what, text.as_bytes(), Epoch::FirstEvent).unwrap();
        assert_eq!(changes(group(&import, "2")), [(0.0, "protected-Movement-Allowed"), (1.0, "protected-clearance")], "{what}");
        assert_eq!(changes(group(&import, "4")), [(0.0, "stop-And-Remain")], "{what}");
    }
}

#[test]
fn spat_unknown_enumeration_names_file_message_and_json_path() {
    let (first, mut second) = two_ode_messages();
    second["payload"]["data"]["intersectionStateList"]["intersectionStatelist"][0]["states"]["movementList"][3]["state_time_speed"]["movementEventList"]
        [0]["eventState"] = "GREEN_ISH".into();
    let text = format!("{first}\n{second}\n");
    let (at, message) = invalid(spat_from_slice("spat.jsonl", text.as_bytes(), Epoch::FirstEvent).unwrap_err());
    assert_eq!(at, Location::file_row("spat.jsonl", 1));
    let path = "$.payload.data.intersectionStateList.intersectionStatelist[0].states.movementList[3].state_time_speed.movementEventList[0].eventState";
    assert!(message.contains(path), "{message}");
    assert!(message.contains("GREEN_ISH") && message.contains("protected-Movement-Allowed"), "{message}");

    // The same in a ProcessedSpat file on disk.
    let text = std::fs::read_to_string(fixture(PROCESSED)).unwrap().replacen("\"PROTECTED_MOVEMENT_ALLOWED\"", "\"GREEN\"", 1);
    let dir = tempfile::tempdir().unwrap();
    let path = temp_file(&dir, "processed.json", text.as_bytes());
    let (at, message) = invalid(read_signals(&path, SignalFormat::J2735Spat, None).unwrap_err());
    assert_eq!(at, Location::file_row(&name(&path), 0));
    assert!(message.contains("$.states[6].stateTimeSpeed[0].eventState") && message.contains("\"GREEN\""), "{message}");
}

// ---------------------------------------------------------------------------------- TAF-BW

const TAF: &str = "taf-bw/signal_phases_k733_groups_1-2-3-6-13.csv";

/// Changes per group, from the raw rows:
///
/// ```text
/// python3 -c "import csv
/// last = {}; out = {}
/// for r in csv.DictReader(open('tests/fixtures/taf-bw/signal_phases_k733_groups_1-2-3-6-13.csv')):
///     g = r['signal_group_id']
///     if last.get(g) != r['movement_state']: out.setdefault(g, []).append((int(r['timestamp_ms']), r['movement_state'])); last[g] = r['movement_state']
/// print(out)"
/// ```
#[test]
fn taf_bw_signal_csv_gives_changes_with_j2735_names() {
    let import = read_signals(fixture(TAF), SignalFormat::InteractionSignals, None).unwrap();
    assert_eq!(ids(&import), ["1", "2", "3", "6", "13"]);
    assert_eq!(import.epoch_us, 0);
    assert_eq!(
        changes(group(&import, "1")),
        [
            (0.0, "stop-And-Remain"),
            (45.8, "pre-Movement"),
            (46.8, "permissive-Movement-Allowed"),
            (59.8, "permissive-clearance"),
            (62.8, "stop-And-Remain"),
            (134.8, "permissive-Movement-Allowed"),
            (144.8, "permissive-clearance"),
            (147.8, "stop-And-Remain"),
        ]
    );
    assert_eq!(changes(group(&import, "3")), [(0.0, "dark")]);
    assert_eq!(
        changes(group(&import, "13")),
        [
            (0.0, "stop-And-Remain"),
            (63.8, "permissive-Movement-Allowed"),
            (82.8, "stop-And-Remain"),
            (148.8, "permissive-Movement-Allowed")
        ]
    );
    let m = &import.mapping;
    assert_eq!(m.canonical("1", "pre-Movement"), CanonicalSignal::Red);
    assert_eq!(m.canonical("1", "permissive-Movement-Allowed"), CanonicalSignal::PermissiveGreen);
    assert_eq!(m.canonical("1", "permissive-clearance"), CanonicalSignal::Yellow);
    assert_eq!(m.canonical("3", "dark"), CanonicalSignal::Unknown);
}

#[test]
fn taf_bw_unknown_state_and_contradictions_name_file_group_and_row() {
    let text = std::fs::read_to_string(fixture(TAF)).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let dir = tempfile::tempdir().unwrap();
    // Data row 100 (line 102) is group 1 at 10000 ms.
    assert_eq!(lines[101], "1,10000,STOP_AND_REMAIN");
    let mut bad = lines.clone();
    bad[101] = "1,10000,GREEN".into();
    let path = temp_file(&dir, "bad_state.csv", bad.join("\n").as_bytes());
    let (at, message) = invalid(read_signals(&path, SignalFormat::InteractionSignals, None).unwrap_err());
    assert_eq!(at, Location::row(&name(&path), "1", 100));
    assert!(message.contains("\"GREEN\"") && message.contains("line 102"), "{message}");

    lines.push("1,10000,PERMISSIVE_MOVEMENT_ALLOWED".into());
    let path = temp_file(&dir, "contradiction.csv", lines.join("\n").as_bytes());
    let (at, message) = invalid(read_signals(&path, SignalFormat::InteractionSignals, None).unwrap_err());
    assert_eq!(at, Location::row(&name(&path), "1", 7870));
    assert!(message.contains("contradicts"), "{message}");
}

// ---------------------------------------------------------------------------------- HTTP

#[test]
fn a_site_registered_with_atspm_or_spat_signals_stores_those_groups() {
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    let server = Server::start(data.path(), models.path(), &[]);
    let fcd = std::fs::read(fixture("sumo/fcd.parquet")).unwrap();
    let atspm = std::fs::read(fixture(ATSPM_PARQUET)).unwrap();
    let spat = std::fs::read(fixture(ODE)).unwrap();
    let key = format!("Bearer {KEY}");
    let post = |parts: &[(&str, Option<&str>, &[u8])]| {
        let (ct, body) = multipart(parts);
        server.request("POST", "/v1/sites", &[("content-type", &ct), ("authorization", &key)], Some(&body))
    };
    let stored = |site: &str| phaseshift::data::json::from_json_file(data.path().join(format!("recordings/{site}.json"))).unwrap();

    let r = post(&[
        ("site_id", None, b"atspm-site"),
        ("format", None, b"sumo"),
        ("fcd", Some("fcd.parquet"), &fcd),
        ("signals", Some("events.parquet"), &atspm),
        ("signals_format", None, b"atspm"),
    ]);
    assert_eq!(r.status, 202, "{}", r.text());
    let recording = stored("atspm-site");
    let groups: Vec<&str> = recording.signals.iter().map(|l| l.group_id.as_str()).collect();
    assert_eq!(groups, ["overlap-5", "overlap-6", "phase-2", "phase-5", "phase-6", "phase-8"]);
    assert!(!recording.tracks.is_empty());
    assert_eq!(recording.signal_at("phase-2", 100.0), CanonicalSignal::ProtectedGreen);

    let r = post(&[
        ("site_id", None, b"spat-site"),
        ("format", None, b"sumo"),
        ("fcd", Some("fcd.parquet"), &fcd),
        ("signals", Some("spat.json"), &spat),
        ("signals_format", None, b"j2735_spat"),
        ("signals_epoch", None, b"2022-10-18T23:02:30Z"),
    ]);
    assert_eq!(r.status, 202, "{}", r.text());
    let recording = stored("spat-site");
    let groups: Vec<&str> = recording.signals.iter().map(|l| l.group_id.as_str()).collect();
    assert_eq!(groups, ["1", "2", "4", "5", "6", "8"]);
    assert_eq!(recording.signals[1].changes[0].t_s, 5.176);
    assert_eq!(recording.signal_at("2", 6.0), CanonicalSignal::ProtectedGreen);

    let bad_spat = String::from_utf8(spat.clone()).unwrap().replacen("\"STOP_AND_REMAIN\"", "\"GREEN_ISH\"", 1);
    let bad = [
        (
            post(&[
                ("site_id", None, b"b1"),
                ("format", None, b"sumo"),
                ("fcd", Some("fcd.parquet"), &fcd),
                ("signals", Some("spat.json"), bad_spat.as_bytes()),
                ("signals_format", None, b"j2735_spat"),
            ]),
            "signals",
            "GREEN_ISH",
        ),
        (
            post(&[
                ("site_id", None, b"b2"),
                ("format", None, b"sumo"),
                ("fcd", Some("fcd.parquet"), &fcd),
                ("signals", Some("spat.json"), &spat),
                ("signals_format", None, b"ntcip"),
            ]),
            "signals_format",
            "ntcip",
        ),
        (
            post(&[
                ("site_id", None, b"b3"),
                ("format", None, b"sumo"),
                ("fcd", Some("fcd.parquet"), &fcd),
                ("signals", Some("spat.json"), &spat),
            ]),
            "signals_format",
            "missing",
        ),
        (
            post(&[
                ("site_id", None, b"b4"),
                ("format", None, b"sumo"),
                ("fcd", Some("fcd.parquet"), &fcd),
                ("signals", Some("spat.json"), &spat),
                ("signals_format", None, b"j2735_spat"),
                ("signals_epoch", None, b"noon"),
            ]),
            "signals_epoch",
            "noon",
        ),
        (
            post(&[
                ("site_id", None, b"b5"),
                ("format", None, b"sumo"),
                ("fcd", Some("fcd.parquet"), &fcd),
                ("signals", Some("events.csv"), b"when,what\n1,2\n"),
                ("signals_format", None, b"atspm"),
            ]),
            "signals",
            "missing column",
        ),
    ];
    for (r, field, needle) in bad {
        assert_eq!(r.status, 422, "{}", r.text());
        let error = &r.json()["error"];
        assert_eq!(error["field"], field, "{error}");
        let message = error["message"].as_str().unwrap();
        assert!(message.contains(needle), "{message}");
        assert!(!message.contains(&data.path().display().to_string()), "{message}");
    }
    assert_eq!(server.get("/v1/sites/b1").status, 404);
    assert_eq!(server.get("/health").status, 200);
}
