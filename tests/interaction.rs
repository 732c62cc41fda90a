//! The TAF-BW / INTERACTION importer on the real K729 clips (`tests/fixtures/taf-bw-k729`, a
//! copy of the shared data set), forgiving ingest on damaged copies, and the hint check on real
//! and on tampered velocities.
//!
//! Expected totals were counted independently with Python's `csv` module (15 072 rows, 218
//! tracks: 8 713 car rows and 6 359 pedestrian rows); per-clip counts are re-counted below by
//! splitting the files' lines, not through the importer.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use phaseshift::data::interaction::{InteractionImport, read_dir};
use phaseshift::data::repair::{RepairConfig, RepairKind, RowChecks, ingest};
use phaseshift::data::{AgentClass, ImportError, Location};

const K729: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/taf-bw-k729");

fn k729(checks: RowChecks) -> InteractionImport {
    read_dir("k729", Path::new(K729), checks).unwrap()
}

/// (data rows, distinct track ids) of a clip file, by splitting its lines.
fn count_lines(path: &Path) -> (usize, usize) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let id_col = header.iter().position(|h| *h == "track_id").unwrap();
    let rows: Vec<&str> = lines.filter(|l| !l.trim().is_empty()).collect();
    let ids: HashSet<&str> = rows.iter().map(|l| l.split(',').nth(id_col).unwrap()).collect();
    (rows.len(), ids.len())
}

/// A copy of the fixture directory with `file` rewritten by `edit` (on its lines).
fn damaged_copy(file: &str, edit: impl Fn(Vec<String>) -> Vec<String>) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(K729).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, dir.path().join(path.file_name().unwrap())).unwrap();
    }
    let target = dir.path().join(file);
    let lines: Vec<String> = std::fs::read_to_string(&target).unwrap().lines().map(str::to_string).collect();
    std::fs::write(&target, edit(lines).join("\n") + "\n").unwrap();
    (dir, target)
}

/// `lines` with cell `column` (by header name) of data row `row` set to `value`.
fn set_cell(mut lines: Vec<String>, row: usize, column: &str, value: &str) -> Vec<String> {
    let col = lines[0].split(',').position(|h| h == column).unwrap();
    let mut cells: Vec<String> = lines[row + 1].split(',').map(str::to_string).collect();
    cells[col] = value.to_string();
    lines[row + 1] = cells.join(",");
    lines
}

/// Where a content error is (panics on an unreadable source).
fn invalid_at(err: ImportError) -> Location {
    assert!(matches!(err, ImportError::Invalid { .. }), "expected an Invalid error, got {err}");
    err.location().clone()
}

#[test]
fn every_k729_clip_is_read_and_counts_match_the_csvs() {
    let import = k729(RowChecks::Reject);
    assert_eq!(import.clips.len(), 25);
    for clip in &import.clips {
        let (rows, tracks) = count_lines(Path::new(&clip.file));
        assert_eq!((clip.rows, clip.tracks), (rows, tracks), "clip {}", clip.clip_id);
    }
    let r = &import.recording;
    let samples: usize = r.tracks.iter().map(|t| t.samples.len()).sum();
    assert_eq!((r.tracks.len(), samples), (218, 15_072));
    let mut by_class: BTreeMap<AgentClass, usize> = BTreeMap::new();
    for t in &r.tracks {
        *by_class.entry(t.class).or_default() += t.samples.len();
    }
    assert_eq!(by_class.into_iter().collect::<Vec<_>>(), vec![(AgentClass::Car, 8_713), (AgentClass::Pedestrian, 6_359)]);
    // Track 7179 walks through clips 000 and 001: two tracks, one per clip.
    assert!(r.tracks.iter().any(|t| t.id == "000:7179") && r.tracks.iter().any(|t| t.id == "001:7179"));
    assert_eq!((import.origin_lat_deg, import.origin_lon_deg), (49.01160993928274, 8.43856470258739));
    // Hints: speed = |(vx, vy)|, heading = psi_rad (first row of clip 000's track 17).
    let s = r.tracks.iter().find(|t| t.id == "000:17").unwrap().samples[0];
    assert!((s.speed_mps.unwrap() - 0.2048311800575252f64.hypot(-0.4057961242192399)).abs() < 1e-12);
    assert_eq!(s.heading_rad, Some(-1.1010432563538137));
}

#[test]
fn k729_clips_share_one_time_axis_without_overlap() {
    let import = k729(RowChecks::Reject);
    let clips = &import.clips;
    // In time order, each after the previous one's end.
    for pair in clips.windows(2) {
        assert!(pair[1].offset_s >= pair[0].end_s, "clip {} starts inside clip {}", pair[1].clip_id, pair[0].clip_id);
    }
    let clip = |id: &str| clips.iter().find(|c| c.clip_id == id).unwrap();
    // 000 starts the axis; 001 starts in wall-clock time exactly when 000 ends (11:17:19.098 +
    // 25.5 s), so it is pushed 10 s past that end; 002 starts 127.7 s after 000, after 001's end
    // (35.5 + 9.5 s): it keeps its wall-clock offset.
    assert_eq!(clip("000").offset_s, 0.0);
    assert!((clip("001").offset_s - 35.5).abs() < 1e-9, "{:?}", clip("001"));
    assert!((clip("002").offset_s - 127.7).abs() < 1e-9, "{:?}", clip("002"));
    for t in &import.recording.tracks {
        let c = clip(t.id.split(':').next().unwrap());
        for s in &t.samples {
            assert!(s.t_s >= c.offset_s && s.t_s <= c.end_s, "{} at {} s outside its clip", t.id, s.t_s);
            assert!((s.t_s * 10.0 - (s.t_s * 10.0).round()).abs() < 1e-6, "{} at {} s off the 10-Hz grid", t.id, s.t_s);
        }
    }
}

#[test]
fn a_corrupted_k729_copy_names_file_and_row() {
    // A cell with a comma: the row has one field too many.
    let (_dir, file) = damaged_copy("vehicle_tracks_007.csv", |l| set_cell(l, 40, "x", "12,5"));
    let err = read_dir("k729", file.parent().unwrap(), RowChecks::Reject).unwrap_err();
    let text = err.to_string();
    let at = invalid_at(err);
    assert_eq!((at.source.as_str(), at.row), (file.to_str().unwrap(), Some(40)), "{text}");

    let (_dir, file) = damaged_copy("vehicle_tracks_007.csv", |l| set_cell(l, 40, "x", "abc"));
    let err = read_dir("k729", file.parent().unwrap(), RowChecks::Reject).unwrap_err();
    assert!(err.to_string().contains("\"abc\" is not a number (line 42)"), "{err}");
    let at = invalid_at(err);
    assert_eq!((at.source.as_str(), at.row), (file.to_str().unwrap(), Some(40)));
    assert!(at.track.as_deref().unwrap().starts_with("007:"), "{at}");
}

#[test]
fn non_finite_and_repeated_rows_are_refused_strictly_and_repaired_on_request() {
    // Row 10 of clip 002 becomes NaN; row 20 is written twice (a repeated timestamp).
    let (_dir, file) = damaged_copy("vehicle_tracks_002.csv", |l| {
        let mut l = set_cell(l, 10, "y", "nan");
        l.insert(22, l[21].clone());
        l
    });
    let dir = file.parent().unwrap();
    let at = invalid_at(read_dir("k729", dir, RowChecks::Reject).unwrap_err());
    assert_eq!((at.source.as_str(), at.row), (file.to_str().unwrap(), Some(10)));
    let (_d2, only_repeat) = damaged_copy("vehicle_tracks_002.csv", |mut l| {
        l.insert(22, l[21].clone());
        l
    });
    let at = invalid_at(read_dir("k729", only_repeat.parent().unwrap(), RowChecks::Reject).unwrap_err());
    assert_eq!((at.source.as_str(), at.row), (only_repeat.to_str().unwrap(), Some(21)));

    let raw = read_dir("k729", dir, RowChecks::KeepForRepair).unwrap();
    let (recording, report) = ingest(raw.recording, "k729", Some(RepairConfig::default())).unwrap();
    assert_eq!(report.received.samples, 15_073);
    assert_eq!(report.kept.samples, 15_071);
    assert_eq!(report.kept.tracks, 218);
    let non_finite = report.tally(RepairKind::NonFinite);
    let repeated = report.tally(RepairKind::RepeatedTime);
    assert_eq!((non_finite.count, repeated.count), (1, 1));
    // Clip 002's first track holds its first 59 rows: rows 10 and 21 are its samples 10 and 21.
    assert_eq!(non_finite.examples[0].track_id, "002:257");
    assert_eq!((non_finite.examples[0].row, repeated.examples[0].row), (Some(10), Some(21)));
    assert!(recording.validate("k729").is_ok());
}

#[test]
fn real_k729_velocities_pass_the_hint_check_and_tampered_ones_are_rederived() {
    let (_, report) = ingest(k729(RowChecks::Reject).recording, "k729", None).unwrap();
    assert_eq!(report.hints.tracks_checked, 215);
    assert_eq!((report.hints.speed_rederived, report.hints.heading_rederived), (0, 0));
    assert!((report.hints.median_speed_ratio.unwrap() - 0.991).abs() < 0.001, "{:?}", report.hints);

    // Clip 000's velocities scaled by 1.8: its 8 moving tracks lose their speed (not the
    // standing pedestrian 7179), and nothing else does.
    let (_dir, file) = damaged_copy("vehicle_tracks_000.csv", |lines| {
        let header: Vec<&str> = lines[0].split(',').collect();
        let cols: Vec<usize> = ["vx", "vy"].iter().map(|c| header.iter().position(|h| h == c).unwrap()).collect();
        let mut out = vec![lines[0].clone()];
        for line in &lines[1..] {
            let mut cells: Vec<String> = line.split(',').map(str::to_string).collect();
            for &c in &cols {
                cells[c] = (1.8 * cells[c].parse::<f64>().unwrap()).to_string();
            }
            out.push(cells.join(","));
        }
        out
    });
    let import = read_dir("k729", file.parent().unwrap(), RowChecks::Reject).unwrap();
    let (recording, report) = ingest(import.recording, "k729", None).unwrap();
    let tally = report.tally(RepairKind::SpeedRederived);
    assert_eq!(tally.count, 8);
    assert_eq!(tally.examples.len(), 5);
    assert!(
        tally.examples.iter().all(|e| e.track_id.starts_with("000:") && e.detail.contains("speed_mps disagrees")),
        "{:?}",
        tally.examples
    );
    for t in &recording.tracks {
        let kept = t.samples.iter().all(|s| s.speed_mps.is_some());
        let dropped = t.samples.iter().all(|s| s.speed_mps.is_none());
        let tampered = t.id.starts_with("000:") && t.id != "000:7179";
        assert!(if tampered { dropped } else { kept }, "{}", t.id);
    }
}
