//! The INTERACTION-style track CSV layout that TAF-BW publishes: clips `vehicle_tracks_NNN.csv`
//! and one `meta_data.csv`.
//!
//! - A clip has one row per track and frame; columns are found by header name (any order):
//!   `track_id`, `timestamp_ms`, `agent_type`, `x`, `y` (required), `vx`, `vy`, `psi_rad`
//!   (optional; `frame_id`, `length`, `width`, `time` are not used).
//! - `meta_data.csv` has one row per clip: `id` (the clip's number, as in the file name),
//!   `date`, `startTime` (`H:M:S.fff` local time; the seconds need not be zero-padded),
//!   `duration` (s), `originLat`/`originLon` (the WGS84 origin of the local x/y frame) and
//!   optionally `frameRate_hz`, which must be 10.
//!
//! [`read_recording`] turns the clips into one [`Recording`].
//!
//! # Choices
//!
//! - **Track ids** are `<clip>:<track_id>` (`003:258`): TAF-BW numbers tracks per clip, and the
//!   same number in two clips is not known to be the same road user.
//! - **One time axis.** `timestamp_ms` counts from the clip's start. Clips are ordered by their
//!   wall-clock start (`date` + `startTime`) and each is placed at its wall-clock offset from the
//!   earliest clip, or — where that would overlap the clip before — [`CLIP_SEPARATION_S`] after
//!   that clip's end (its start plus the longer of `duration` and its last timestamp). So clips
//!   never overlap, keep their order, and no track or window can join two clips. The real
//!   clips of one day overlap in wall-clock time (several sensor clips at once), so this
//!   shift does happen.
//! - **10 Hz.** Timestamps must lie on the 100-ms grid within ±[`GRID_TOLERANCE_MS`] ms and are
//!   snapped onto it (step-aligned, never interpolated); one further off is an error.
//! - **Classes** come from `agent_type` through [`AgentClass::parse`] (`Car`, `Truck`,
//!   `Pedestrian`, `Bicycle`, ...); INTERACTION's `pedestrian/bicycle` becomes a pedestrian
//!   (context only: the model never generates it). Anything else is an error.
//! - **Hints.** Speed is `hypot(vx, vy)`, heading `psi_rad`; both are hints that
//!   [`super::repair::ingest`] checks against the positions.
//! - **Errors** name the file and the 0-based data row (and the track), with the line number in
//!   the message: a missing column, a cell that is not a number, an unknown class, a track whose
//!   rows are not contiguous or whose class changes, an off-grid timestamp. With
//!   [`RowChecks::Reject`] a non-finite value or a time that does not increase within a track is
//!   an error too; with [`RowChecks::KeepForRepair`] such rows are kept for repair to drop.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::repair::RowChecks;
use super::sind::{CsvFile, any_number, number};
use super::{AgentClass, DT_S, ImportError, Location, Recording, Sample, SignalMapping, Track};

/// Seconds between the end of one clip and the start of the next where they would overlap.
pub const CLIP_SEPARATION_S: f64 = 10.0;

/// How far a timestamp may lie off the 100-ms grid, milliseconds.
pub const GRID_TOLERANCE_MS: f64 = 10.0;

/// The file name of the clip metadata.
pub const META_FILE: &str = "meta_data.csv";

/// Where one clip landed on the recording's time axis.
#[derive(Debug, Clone, PartialEq)]
pub struct ClipPlacement {
    /// The clip's id, as in `meta_data.csv`.
    pub clip_id: String,
    /// The clip's file.
    pub file: String,
    /// Its wall-clock start as written (`date startTime`).
    pub wall_start: String,
    /// Recording time of its `timestamp_ms = 0`, seconds.
    pub offset_s: f64,
    /// Recording time of its end, seconds.
    pub end_s: f64,
    /// Tracks read from it.
    pub tracks: usize,
    /// Data rows read from it.
    pub rows: usize,
}

/// A TAF-BW import: the recording, the WGS84 origin of its x/y frame and the clip placements.
#[derive(Debug, Clone, PartialEq)]
pub struct InteractionImport {
    /// All clips as one recording (validated with [`RowChecks::Reject`]).
    pub recording: Recording,
    /// Latitude of the frame's origin, degrees (WGS84).
    pub origin_lat_deg: f64,
    /// Longitude of the frame's origin, degrees (WGS84).
    pub origin_lon_deg: f64,
    /// One entry per clip, in time order.
    pub clips: Vec<ClipPlacement>,
}

/// The clip id a track file's name ends in: `vehicle_tracks_003.csv` → `003`.
pub fn clip_id(file_name: &str) -> Option<String> {
    let stem = file_name.strip_suffix(".csv").unwrap_or(file_name);
    let digits: String = stem.chars().rev().take_while(char::is_ascii_digit).collect();
    (!digits.is_empty()).then(|| digits.chars().rev().collect())
}

/// The class of an `agent_type`.
pub fn interaction_class(name: &str) -> Option<AgentClass> {
    match name.trim().to_ascii_lowercase().as_str() {
        "pedestrian/bicycle" => Some(AgentClass::Pedestrian),
        other => AgentClass::parse(other),
    }
}

/// One row of `meta_data.csv`.
struct ClipMeta {
    id: String,
    row: usize,
    wall_start: String,
    start_s: f64,
    duration_s: f64,
    origin: (f64, f64),
}

/// Days from 1970-01-01 of a proleptic Gregorian date (H. Hinnant's `days_from_civil`).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
}

/// `YYYY-MM-DD` and `H:M:S.fff` → seconds since 1970-01-01 00:00 of the same clock.
fn wall_seconds(date: &str, time: &str) -> Option<f64> {
    let d: Vec<i64> = date.split('-').map(|p| p.trim().parse().ok()).collect::<Option<_>>()?;
    let t: Vec<f64> = time.split(':').map(|p| p.trim().parse().ok()).collect::<Option<_>>()?;
    let (&[y, m, day], &[h, min, s]) = (&d[..], &t[..]) else { return None };
    let valid = (1..=12).contains(&m)
        && (1..=31).contains(&day)
        && (0.0..24.0).contains(&h)
        && (0.0..60.0).contains(&min)
        && (0.0..61.0).contains(&s);
    valid.then(|| days_from_civil(y, m, day) as f64 * 86_400.0 + h * 3600.0 + min * 60.0 + s)
}

/// Reads `meta_data.csv`.
fn read_meta(path: &Path) -> Result<Vec<ClipMeta>, ImportError> {
    let mut csv = CsvFile::open(path)?;
    let [c_id, c_date, c_start, c_duration, c_lat, c_lon] =
        ["id", "date", "startTime", "duration", "originLat", "originLon"].map(|c| csv.required(c));
    let (c_id, c_date, c_start, c_duration, c_lat, c_lon) = (c_id?, c_date?, c_start?, c_duration?, c_lat?, c_lon?);
    let c_rate = csv.column("frameRate_hz");
    let (name, headers) = (csv.name.clone(), csv.headers.clone());
    let mut out: Vec<ClipMeta> = Vec::new();
    for item in csv.rows() {
        let (row, line, record) = item?;
        let at = || Location::file_row(&name, row);
        let text = |c: usize| record.get(c).unwrap_or("").to_string();
        let value = |c: usize| -> Result<f64, ImportError> {
            match number(&record, c, &headers[c], at, line)? {
                Some(v) => Ok(v),
                None => Err(ImportError::invalid(at(), format!("column `{}` is empty (line {line})", headers[c]))),
            }
        };
        let id = text(c_id);
        if id.is_empty() || out.iter().any(|m| m.id == id) {
            return Err(ImportError::invalid(at(), format!("empty or repeated clip id {id:?} (line {line})")));
        }
        if let Some(c) = c_rate
            && value(c)? != 10.0
        {
            return Err(ImportError::invalid(at(), format!("frameRate_hz {:?} is not 10 (line {line})", text(c))));
        }
        let (date, start) = (text(c_date), text(c_start));
        let start_s = wall_seconds(&date, &start).ok_or_else(|| {
            ImportError::invalid(at(), format!("date {date:?} / startTime {start:?} is not YYYY-MM-DD / H:M:S.fff (line {line})"))
        })?;
        let duration_s = value(c_duration)?;
        if duration_s < 0.0 {
            return Err(ImportError::invalid(at(), format!("negative duration (line {line})")));
        }
        let origin = (value(c_lat)?, value(c_lon)?);
        out.push(ClipMeta { id, row, wall_start: format!("{date} {start}"), start_s, duration_s, origin });
    }
    Ok(out)
}

/// Reads one clip's tracks; times are 100-ms steps from the clip's start. Returns the tracks
/// with their time still in steps (`t_s` = step count) and the number of data rows.
fn read_clip(path: &Path, clip: &str, checks: RowChecks) -> Result<(Vec<Track>, usize), ImportError> {
    let mut csv = CsvFile::open(path)?;
    let [c_id, c_ts, c_type, c_x, c_y] = ["track_id", "timestamp_ms", "agent_type", "x", "y"].map(|c| csv.required(c));
    let (c_id, c_ts, c_type, c_x, c_y) = (c_id?, c_ts?, c_type?, c_x?, c_y?);
    let (c_vx, c_vy, c_psi) = (csv.column("vx"), csv.column("vy"), csv.column("psi_rad"));
    let (name, headers) = (csv.name.clone(), csv.headers.clone());
    let strict = checks == RowChecks::Reject;
    let mut tracks: Vec<Track> = Vec::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut rows = 0;
    for item in csv.rows() {
        let (row, line, record) = item?;
        rows += 1;
        let raw_id = record.get(c_id).unwrap_or("");
        if raw_id.is_empty() {
            return Err(ImportError::invalid(Location::file_row(&name, row), format!("empty track_id (line {line})")));
        }
        let id = format!("{clip}:{raw_id}");
        let at = || Location::row(&name, &id, row);
        let value = |c: Option<usize>| -> Result<Option<f64>, ImportError> {
            let Some(c) = c else { return Ok(None) };
            if strict { number(&record, c, &headers[c], at, line) } else { any_number(&record, c, &headers[c], at, line) }
        };
        let required = |c: usize| -> Result<f64, ImportError> {
            match value(Some(c))? {
                Some(v) => Ok(v),
                None if !strict => Ok(f64::NAN),
                None => Err(ImportError::invalid(at(), format!("column `{}` is empty (line {line})", headers[c]))),
            }
        };
        let agent_type = record.get(c_type).unwrap_or("");
        let class = interaction_class(agent_type)
            .ok_or_else(|| ImportError::invalid(at(), format!("unknown agent_type {agent_type:?} (line {line})")))?;
        let ms = required(c_ts)?;
        let step = (ms / 100.0).round();
        if (ms - 100.0 * step).abs() > GRID_TOLERANCE_MS {
            return Err(ImportError::invalid(
                at(),
                format!("timestamp_ms {ms} is more than {GRID_TOLERANCE_MS} ms off the 10-Hz grid (line {line})"),
            ));
        }
        let (x_m, y_m) = (required(c_x)?, required(c_y)?);
        let speed_mps = match (value(c_vx)?, value(c_vy)?) {
            (Some(vx), Some(vy)) => Some(vx.hypot(vy)),
            _ => None,
        };
        let heading_rad = value(c_psi)?;

        if tracks.last().is_none_or(|t| t.id != id) {
            if let Some(&first) = seen.get(&id) {
                return Err(ImportError::invalid(
                    at(),
                    format!(
                        "rows of track {raw_id} resume after other tracks' rows (its block started at data row {first}; line {line}): a track's rows must be contiguous"
                    ),
                ));
            }
            seen.insert(id.clone(), row);
            tracks.push(Track { id: id.clone(), class, samples: Vec::new() });
        }
        let track = tracks.last_mut().expect("a current track");
        if track.class != class {
            return Err(ImportError::invalid(at(), format!("agent_type changes within the track to {agent_type:?} (line {line})")));
        }
        if strict
            && let Some(prev) = track.samples.last()
            && step <= prev.t_s
        {
            return Err(ImportError::invalid(
                at(),
                format!("timestamp_ms {ms} does not increase within the track (previous {} ms; line {line})", prev.t_s * 100.0),
            ));
        }
        track.samples.push(Sample { t_s: step, x_m, y_m, heading_rad, speed_mps });
    }
    Ok((tracks, rows))
}

/// Reads the clips `(clip id, file)` with their `meta_data.csv` into one recording of site
/// `site_id` (no signal logs). With [`RowChecks::Reject`] the recording is validated; with
/// [`RowChecks::KeepForRepair`] it is left for [`super::repair::ingest`].
///
/// Besides the row errors of the module docs: a clip without a metadata row, two clips given
/// twice, or clips whose origins differ are errors naming the file (or the metadata row).
pub fn read_recording(
    site_id: &str,
    clips: &[(String, PathBuf)],
    meta: &Path,
    checks: RowChecks,
) -> Result<InteractionImport, ImportError> {
    let meta_name = meta.display().to_string();
    if clips.is_empty() {
        return Err(ImportError::invalid(Location::file(&meta_name), "no track file given"));
    }
    let metas = read_meta(meta)?;
    let same_clip = |a: &str, b: &str| a == b || matches!((a.parse::<u64>(), b.parse::<u64>()), (Ok(x), Ok(y)) if x == y);
    let mut picked: Vec<(&ClipMeta, &String, &PathBuf)> = Vec::with_capacity(clips.len());
    for (id, path) in clips {
        let file = path.display().to_string();
        let m = metas
            .iter()
            .find(|m| same_clip(&m.id, id))
            .ok_or_else(|| ImportError::invalid(Location::file(&file), format!("clip {id} has no row in {meta_name}")))?;
        if picked.iter().any(|(p, ..)| p.id == m.id) {
            return Err(ImportError::invalid(Location::file(&file), format!("clip {id} is given twice")));
        }
        if let Some((first, ..)) = picked.first()
            && (first.origin.0 - m.origin.0).abs().max((first.origin.1 - m.origin.1).abs()) > 1e-9
        {
            return Err(ImportError::invalid(
                Location::file_row(&meta_name, m.row),
                format!("clip {}'s origin differs from clip {}'s: one recording has one frame", m.id, first.id),
            ));
        }
        picked.push((m, id, path));
    }
    picked.sort_by(|a, b| a.0.start_s.total_cmp(&b.0.start_s).then(a.0.row.cmp(&b.0.row)));

    let epoch_s = picked[0].0.start_s;
    let mut tracks = Vec::new();
    let mut placements = Vec::with_capacity(picked.len());
    let mut free_from_step = i64::MIN;
    for (m, id, path) in &picked {
        let (mut clip_tracks, rows) = read_clip(path, id, checks)?;
        let wall_step = ((m.start_s - epoch_s) / DT_S).round() as i64;
        let offset = wall_step.max(free_from_step);
        let last_step = clip_tracks.iter().flat_map(|t| &t.samples).map(|s| s.t_s).filter(|t| t.is_finite()).fold(0.0, f64::max);
        let end = offset + ((m.duration_s / DT_S).round()).max(last_step) as i64;
        free_from_step = end + (CLIP_SEPARATION_S / DT_S).round() as i64;
        for s in clip_tracks.iter_mut().flat_map(|t| t.samples.iter_mut()) {
            s.t_s = (offset as f64 + s.t_s) / 10.0;
        }
        placements.push(ClipPlacement {
            clip_id: m.id.clone(),
            file: path.display().to_string(),
            wall_start: m.wall_start.clone(),
            offset_s: offset as f64 / 10.0,
            end_s: end as f64 / 10.0,
            tracks: clip_tracks.len(),
            rows,
        });
        tracks.extend(clip_tracks);
    }
    let recording = Recording { site_id: site_id.to_string(), tracks, signals: Vec::new(), signal_mapping: SignalMapping::default() };
    if checks == RowChecks::Reject {
        let sources: Vec<String> = clips.iter().map(|(_, p)| p.display().to_string()).collect();
        recording.validate(&sources.join(", "))?;
    }
    let (origin_lat_deg, origin_lon_deg) = picked[0].0.origin;
    Ok(InteractionImport { recording, origin_lat_deg, origin_lon_deg, clips: placements })
}

/// [`read_recording`] of every `*_NNN.csv` clip in `dir` with the directory's `meta_data.csv`.
pub fn read_dir(site_id: &str, dir: &Path, checks: RowChecks) -> Result<InteractionImport, ImportError> {
    let dir_name = dir.display().to_string();
    let entries = std::fs::read_dir(dir).map_err(|e| ImportError::unreadable(&dir_name, e))?;
    let mut clips = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| ImportError::unreadable(&dir_name, e))?.path();
        let file_name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if file_name.ends_with(".csv")
            && file_name != META_FILE
            && let Some(id) = clip_id(file_name)
        {
            clips.push((id, path));
        }
    }
    clips.sort();
    read_recording(site_id, &clips, &dir.join(META_FILE), checks)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_ids_come_from_file_names() {
        assert_eq!(clip_id("vehicle_tracks_003.csv").as_deref(), Some("003"));
        assert_eq!(clip_id("tracks.csv"), None);
    }

    #[test]
    fn wall_clock_handles_unpadded_seconds_and_dates() {
        let a = wall_seconds("2022-03-16", "11:30:1.698").unwrap();
        let b = wall_seconds("2022-03-16", "11:29:59.698").unwrap();
        assert!((a - b - 2.0).abs() < 1e-6);
        let next_day = wall_seconds("2022-03-17", "00:00:00").unwrap();
        assert_eq!(next_day - wall_seconds("2022-03-16", "00:00:00").unwrap(), 86_400.0);
        assert_eq!(wall_seconds("1970-01-01", "00:00:00"), Some(0.0));
        assert_eq!(wall_seconds("2022-13-01", "00:00:00"), None);
    }

    #[test]
    fn pedestrian_bicycle_is_a_pedestrian() {
        assert_eq!(interaction_class("pedestrian/bicycle"), Some(AgentClass::Pedestrian));
        assert_eq!(interaction_class("Car"), Some(AgentClass::Car));
        assert_eq!(interaction_class("hovercraft"), None);
    }
}
