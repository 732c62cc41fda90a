//! The SinD CSV layout: smoothed tracks, vehicle track metadata and traffic-light logs.
//!
//! A SinD recording is a set of CSV files sharing one ground frame (metres, the HD map's origin):
//!
//! - `*_Veh_smoothed_tracks.csv` / `*_Ped_smoothed_tracks.csv`: one row per track and data frame,
//!   columns `track_id, frame_id, timestamp_ms, agent_type, x, y, vx, vy` and, for vehicles,
//!   `yaw_rad, heading_rad, length, width, ...` → [`read_tracks`];
//! - `*_Veh_tracks_meta.csv`: one row per vehicle track → [`read_tracks_meta`];
//! - the traffic-light log, whose file name (`*_TrafficLight.csv`, `*_Traffic_Lights.csv`) and
//!   light headers (`Traffic light 1`, `Vehicle Traffic light 1`, `Pedestrian Traffic light 1`)
//!   vary between cities → [`read_traffic_lights`];
//!
//! and [`read_recording`] assembles them into a validated [`Recording`] with
//! [`SignalMapping::sind_codes`].
//!
//! # Choices
//!
//! - **Time.** `timestamp_ms / 1000` seconds, kept native (SinD's data frames are 29.97/3 ≈ 9.99 Hz;
//!   nothing is resampled). An empty timestamp is derived from the frame number: a track row's
//!   from `frame_id · 3 / 29.97` (the format's `Frame · 3 = RawFrameID`), a light row's from
//!   `RawFrameID / 29.97` ([`RAW_FRAME_RATE_HZ`]). Negative times are legal.
//! - **Classes.** `agent_type` (and the metadata's `class`, which may be plural) maps onto
//!   [`AgentClass`]; SinD's `tricycle` has no class of its own and becomes
//!   [`AgentClass::Motorcycle`] (SinD's tricycles are mostly motorised three-wheelers, closest to
//!   motorcycles in size and speed); the upstream spelling `pedestrain` is read as pedestrian.
//!   Anything else is an error.
//! - **Heading and speed.** Heading is `yaw_rad` (the body's longitudinal axis, stable when the
//!   vehicle stands still), else `heading_rad` (the direction of motion); pedestrian files have
//!   neither, so their heading is `None`. Speed is `hypot(vx, vy)` when both are given.
//!   An empty optional cell is a gap (`None`), never a guess.
//! - **Track rows must be contiguous.** SinD writes each track as one block of rows in increasing
//!   time. A track id that reappears after another track's rows is rejected as a duplicate track
//!   id (it means two sources were concatenated or the file is damaged; merging the blocks could
//!   silently join two road users); within a block, time must strictly increase.
//! - **Light logs** keep only changes: a row whose state for a light equals the previous one is
//!   not a change for that light. Rows are ordered by time (stably) before that, because the real
//!   files are not always in order (Xi'an's log repeats some yellow/red rows out of order); two
//!   rows with the same time but different states are an error.
//! - **Rows in errors.** [`Location::row`] is the 0-based data row of the file (the first row
//!   after the header is row 0); the message also gives the 1-based line number.

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;

use csv::{Position, StringRecord};

use super::{AgentClass, ImportError, Location, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track};

/// SinD's raw video frame rate, Hz (`RawFrameID` counts these frames).
pub const RAW_FRAME_RATE_HZ: f64 = 29.97;

/// Raw frames per SinD data frame (`Frame · 3 = RawFrameID`).
pub const RAW_FRAMES_PER_FRAME: f64 = 3.0;

/// SinD's traffic-light codes (0 red, 1 green, 3 yellow), as they appear in the files.
pub const LIGHT_CODES: [&str; 3] = ["0", "1", "3"];

/// The [`AgentClass`] of a SinD class name (`agent_type` or the metadata's plural `class`):
/// `tricycle(s)` → motorcycle, `pedestrain` (upstream's spelling) → pedestrian, otherwise
/// [`AgentClass::parse`]. `None` for a class this importer does not know.
pub fn sind_class(name: &str) -> Option<AgentClass> {
    match name.trim().to_ascii_lowercase().as_str() {
        "tricycle" | "tricycles" => Some(AgentClass::Motorcycle),
        "pedestrain" | "pedestrains" => Some(AgentClass::Pedestrian),
        other => AgentClass::parse(other),
    }
}

/// One row of `*_Veh_tracks_meta.csv`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackMeta {
    /// `trackId`, as in the tracks file's `track_id`.
    pub track_id: String,
    /// The class, mapped as [`sind_class`] does.
    pub class: AgentClass,
    /// SinD's own class name (`tricycle` survives here).
    pub sind_class: String,
    /// First data frame of the track.
    pub initial_frame: i64,
    /// Last data frame of the track.
    pub final_frame: i64,
    /// Vehicle length, metres, when given.
    pub length_m: Option<f64>,
    /// Vehicle width, metres, when given.
    pub width_m: Option<f64>,
    /// `CrossType` (`StraightCross`, `LeftTurn`, `RightTurn`, `Others`), when given.
    pub cross_type: Option<String>,
    /// `Signal_Violation_Behavior`, when given.
    pub signal_violation: Option<String>,
}

/// An open CSV file with its trimmed header (shared with the other CSV importers).
pub(crate) struct CsvFile {
    pub(crate) name: String,
    reader: csv::Reader<File>,
    pub(crate) headers: Vec<String>,
}

impl CsvFile {
    pub(crate) fn open(path: &Path) -> Result<Self, ImportError> {
        let name = path.display().to_string();
        let file = File::open(path).map_err(|e| ImportError::unreadable(&name, e))?;
        let mut reader = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(file);
        let headers: Vec<String> = reader
            .headers()
            .map_err(|e| csv_error(&name, e))?
            .iter()
            .map(|h| h.trim_start_matches('\u{feff}').trim().to_string())
            .collect();
        if headers.iter().all(String::is_empty) {
            return Err(ImportError::invalid(Location::file(&name), "empty file: no header row"));
        }
        Ok(CsvFile { name, reader, headers })
    }

    /// Index of the column named `name` (ASCII case-insensitive).
    pub(crate) fn column(&self, name: &str) -> Option<usize> {
        self.headers.iter().position(|h| h.eq_ignore_ascii_case(name))
    }

    /// Index of a column that must exist.
    pub(crate) fn required(&self, name: &str) -> Result<usize, ImportError> {
        self.column(name).ok_or_else(|| {
            ImportError::invalid(Location::file(&self.name), format!("missing column `{name}` (header: {})", self.headers.join(",")))
        })
    }

    /// Every data row with its 0-based index and 1-based line number.
    pub(crate) fn rows(&mut self) -> impl Iterator<Item = Result<(usize, u64, StringRecord), ImportError>> + '_ {
        let name = self.name.clone();
        self.reader.records().enumerate().map(move |(row, record)| {
            let record = record.map_err(|e| csv_error(&name, e))?;
            let line = record.position().map_or(row as u64 + 2, Position::line);
            Ok((row, line, record))
        })
    }
}

/// A CSV-level failure: I/O is unreadable, malformed content is invalid at its row.
fn csv_error(name: &str, err: csv::Error) -> ImportError {
    let at = match err.position() {
        Some(pos) if pos.record() > 0 => Location::file_row(name, pos.record() as usize - 1),
        _ => Location::file(name),
    };
    match err.kind() {
        csv::ErrorKind::Io(_) => ImportError::Unreadable { at, message: err.to_string() },
        _ => ImportError::invalid(at, format!("malformed CSV: {err}")),
    }
}

/// A cell parsed as a finite number; `None` when the cell is empty.
pub(crate) fn number(
    record: &StringRecord,
    col: usize,
    header: &str,
    at: impl Fn() -> Location,
    line: u64,
) -> Result<Option<f64>, ImportError> {
    let cell = record.get(col).unwrap_or("");
    let Some(value) = any_number(record, col, header, &at, line)? else {
        return Ok(None);
    };
    if !value.is_finite() {
        return Err(ImportError::invalid(at(), format!("column `{header}`: value {cell:?} is not finite (line {line})")));
    }
    Ok(Some(value))
}

/// A cell parsed as a number, `NaN` and infinities included; `None` when the cell is empty.
pub(crate) fn any_number(
    record: &StringRecord,
    col: usize,
    header: &str,
    at: impl Fn() -> Location,
    line: u64,
) -> Result<Option<f64>, ImportError> {
    let cell = record.get(col).unwrap_or("");
    if cell.is_empty() {
        return Ok(None);
    }
    cell.parse().map(Some).map_err(|_| ImportError::invalid(at(), format!("column `{header}`: {cell:?} is not a number (line {line})")))
}

/// Reads one `*_smoothed_tracks.csv` (vehicles or pedestrians) into tracks, in file order.
///
/// Errors name the file, the track and the data row: a missing required column, an unknown
/// class, a value that is not a finite number, a track whose class changes, time that does not
/// strictly increase within a track, or a track id whose rows are not contiguous.
pub fn read_tracks(path: impl AsRef<Path>) -> Result<Vec<Track>, ImportError> {
    let mut csv = CsvFile::open(path.as_ref())?;
    let c_id = csv.required("track_id")?;
    let c_type = csv.required("agent_type")?;
    let c_x = csv.required("x")?;
    let c_y = csv.required("y")?;
    let c_ts = csv.column("timestamp_ms");
    let c_frame = csv.column("frame_id");
    if c_ts.is_none() && c_frame.is_none() {
        return Err(ImportError::invalid(
            Location::file(&csv.name),
            "missing column `timestamp_ms` (and no `frame_id` to derive time from)",
        ));
    }
    let (c_vx, c_vy) = (csv.column("vx"), csv.column("vy"));
    let c_heading = [csv.column("yaw_rad"), csv.column("heading_rad")];
    let headers = csv.headers.clone();
    let name = csv.name.clone();

    let mut tracks: Vec<Track> = Vec::new();
    // track id → the data row where its block started
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut last_row_of_current = 0usize;
    for item in csv.rows() {
        let (row, line, record) = item?;
        let id = record.get(c_id).unwrap_or("");
        if id.is_empty() {
            return Err(ImportError::invalid(Location::file_row(&name, row), format!("empty track_id (line {line})")));
        }
        let at = || Location::row(&name, id, row);
        let value = |col: Option<usize>| match col {
            Some(c) => number(&record, c, &headers[c], at, line),
            None => Ok(None),
        };
        let required = |col: usize| {
            value(Some(col))?.ok_or_else(|| ImportError::invalid(at(), format!("column `{}` is empty (line {line})", headers[col])))
        };

        let agent_type = record.get(c_type).unwrap_or("");
        let class =
            sind_class(agent_type).ok_or_else(|| ImportError::invalid(at(), format!("unknown class {agent_type:?} (line {line})")))?;

        let t_s = match value(c_ts)? {
            Some(ms) => ms / 1000.0,
            None => match value(c_frame)? {
                Some(frame) => frame * RAW_FRAMES_PER_FRAME / RAW_FRAME_RATE_HZ,
                None => {
                    return Err(ImportError::invalid(at(), format!("no timestamp_ms and no frame_id (line {line})")));
                }
            },
        };
        let (x_m, y_m) = (required(c_x)?, required(c_y)?);
        let speed_mps = match (value(c_vx)?, value(c_vy)?) {
            (Some(vx), Some(vy)) => Some(vx.hypot(vy)),
            _ => None,
        };
        let mut heading_rad = None;
        for col in c_heading {
            if let Some(h) = value(col)? {
                heading_rad = Some(h);
                break;
            }
        }

        let current = tracks.last().filter(|t| t.id == id).is_some();
        if !current {
            if let Some(&first) = seen.get(id) {
                return Err(ImportError::invalid(
                    at(),
                    format!(
                        "duplicate track id: rows of track {id} resume at line {line} after other \
                         tracks' rows (its block started at data row {first}); a track's rows must \
                         be contiguous"
                    ),
                ));
            }
            seen.insert(id.to_string(), row);
            tracks.push(Track { id: id.to_string(), class, samples: Vec::new() });
        }
        let track = tracks.last_mut().expect("a current track");
        if track.class != class {
            return Err(ImportError::invalid(
                at(),
                format!("class changes within the track from {} to {agent_type:?} (line {line})", track.class.as_str()),
            ));
        }
        if let Some(prev) = track.samples.last()
            && t_s <= prev.t_s
        {
            return Err(ImportError::invalid(
                at(),
                format!(
                    "time {t_s} s does not increase within the track (previous {} s, data row \
                     {last_row_of_current}; line {line})",
                    prev.t_s
                ),
            ));
        }
        track.samples.push(Sample { t_s, x_m, y_m, heading_rad, speed_mps });
        last_row_of_current = row;
    }
    Ok(tracks)
}

/// Reads `*_Veh_tracks_meta.csv` (or a pedestrian metadata file, whose optional columns are
/// absent). Errors name the file, the track and the data row.
pub fn read_tracks_meta(path: impl AsRef<Path>) -> Result<Vec<TrackMeta>, ImportError> {
    let mut csv = CsvFile::open(path.as_ref())?;
    let c_id = csv.required("trackId")?;
    let c_class = csv.column("class");
    let c_first = csv.required("initialFrame")?;
    let c_last = csv.required("finalFrame")?;
    let (c_len, c_wid) = (csv.column("length"), csv.column("width"));
    let (c_cross, c_viol) = (csv.column("CrossType"), csv.column("Signal_Violation_Behavior"));
    let headers = csv.headers.clone();
    let name = csv.name.clone();

    let mut out = Vec::new();
    let mut ids = HashMap::new();
    for item in csv.rows() {
        let (row, line, record) = item?;
        let id = record.get(c_id).unwrap_or("").to_string();
        if id.is_empty() {
            return Err(ImportError::invalid(Location::file_row(&name, row), format!("empty trackId (line {line})")));
        }
        let at = || Location::row(&name, &id, row);
        if let Some(first) = ids.insert(id.clone(), row) {
            return Err(ImportError::invalid(at(), format!("duplicate track id (also at data row {first}; line {line})")));
        }
        // Pedestrian metadata has no class column: its tracks are pedestrians.
        let sind_name = c_class.map_or("pedestrian", |c| record.get(c).unwrap_or(""));
        let class =
            sind_class(sind_name).ok_or_else(|| ImportError::invalid(at(), format!("unknown class {sind_name:?} (line {line})")))?;
        let frame = |col: usize| -> Result<i64, ImportError> {
            let cell = record.get(col).unwrap_or("");
            cell.parse()
                .map_err(|_| ImportError::invalid(at(), format!("column `{}`: {cell:?} is not a frame number (line {line})", headers[col])))
        };
        let value = |col: Option<usize>| match col {
            Some(c) => number(&record, c, &headers[c], at, line),
            None => Ok(None),
        };
        let text = |col: Option<usize>| col.and_then(|c| record.get(c)).filter(|s| !s.is_empty()).map(str::to_string);
        out.push(TrackMeta {
            class,
            sind_class: sind_name.to_string(),
            initial_frame: frame(c_first)?,
            final_frame: frame(c_last)?,
            length_m: value(c_len)?,
            width_m: value(c_wid)?,
            cross_type: text(c_cross),
            signal_violation: text(c_viol),
            track_id: id.clone(),
        });
    }
    Ok(out)
}

/// Reads a SinD traffic-light log: one [`SignalLog`] per light column (every column whose header
/// contains `light`), `group_id` = the column header, raw states `"0"`/`"1"`/`"3"`, times in
/// seconds, only the changes kept.
///
/// A row's time is `timestamp(ms) / 1000`, or `RawFrameID / 29.97` when the timestamp is empty.
/// Errors name the file, the light (as the track) and the data row: a code other than 0, 1 or 3,
/// a time that is not a finite number, or two rows with the same time and different states.
pub fn read_traffic_lights(path: impl AsRef<Path>) -> Result<Vec<SignalLog>, ImportError> {
    let mut csv = CsvFile::open(path.as_ref())?;
    let name = csv.name.clone();
    let c_frame = csv.column("RawFrameID").or_else(|| csv.column("FrameID"));
    let c_ts = csv.headers.iter().position(|h| h.to_ascii_lowercase().starts_with("timestamp"));
    let lights: Vec<usize> = (0..csv.headers.len()).filter(|&c| csv.headers[c].to_ascii_lowercase().contains("light")).collect();
    if lights.is_empty() {
        return Err(ImportError::invalid(
            Location::file(&name),
            format!("no traffic-light columns (expected headers like `Traffic light 1`; header: {})", csv.headers.join(",")),
        ));
    }
    if c_ts.is_none() && c_frame.is_none() {
        return Err(ImportError::invalid(
            Location::file(&name),
            "missing column `timestamp(ms)` (and no `RawFrameID` to derive time from)",
        ));
    }
    let headers = csv.headers.clone();

    struct Row {
        t_s: f64,
        row: usize,
        states: Vec<&'static str>,
    }
    let mut rows: Vec<Row> = Vec::new();
    for item in csv.rows() {
        let (row, line, record) = item?;
        let at = || Location::file_row(&name, row);
        let value = |col: Option<usize>| match col {
            Some(c) => number(&record, c, &headers[c], at, line),
            None => Ok(None),
        };
        let t_s = match value(c_ts)? {
            Some(ms) => ms / 1000.0,
            None => match value(c_frame)? {
                Some(raw) => raw / RAW_FRAME_RATE_HZ,
                None => {
                    return Err(ImportError::invalid(at(), format!("neither a timestamp nor a RawFrameID (line {line})")));
                }
            },
        };
        let mut states = Vec::with_capacity(lights.len());
        for &c in &lights {
            let cell = record.get(c).unwrap_or("");
            let code = LIGHT_CODES.into_iter().find(|&k| k == cell).ok_or_else(|| {
                ImportError::invalid(
                    Location::row(&name, &headers[c], row),
                    format!(
                        "column `{}`: unknown light code {cell:?} (line {line}; SinD codes are \
                         0 red, 1 green, 3 yellow)",
                        headers[c]
                    ),
                )
            })?;
            states.push(code);
        }
        rows.push(Row { t_s, row, states });
    }
    // Stable: rows with equal times keep their file order.
    rows.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));

    let mut logs: Vec<SignalLog> = lights.iter().map(|&c| SignalLog { group_id: headers[c].clone(), changes: Vec::new() }).collect();
    for (i, row) in rows.iter().enumerate() {
        let prev = i.checked_sub(1).map(|p| &rows[p]);
        for (k, log) in logs.iter_mut().enumerate() {
            let state = row.states[k];
            if let Some(prev) = prev
                && prev.t_s == row.t_s
                && prev.states[k] != state
            {
                return Err(ImportError::invalid(
                    Location::row(&name, &log.group_id, row.row),
                    format!(
                        "state {state} at {} s contradicts state {} of data row {} at the same time",
                        row.t_s, prev.states[k], prev.row
                    ),
                ));
            }
            if log.changes.last().is_none_or(|c| c.raw_state != state) {
                log.changes.push(SignalChange { t_s: row.t_s, raw_state: state.to_string() });
            }
        }
    }
    Ok(logs)
}

/// Builds one site's [`Recording`] from its track files (vehicles, pedestrians, in any number)
/// and its traffic-light log, with [`SignalMapping::sind_codes`], validated.
///
/// A track id that appears in two track files is a duplicate, reported at the later file.
pub fn read_recording<P: AsRef<Path>>(site_id: &str, track_files: &[P], light_file: Option<&Path>) -> Result<Recording, ImportError> {
    let mut tracks: Vec<Track> = Vec::new();
    let mut origin: HashMap<String, String> = HashMap::new();
    for path in track_files {
        let path = path.as_ref();
        let name = path.display().to_string();
        for track in read_tracks(path)? {
            if let Some(other) = origin.insert(track.id.clone(), name.clone()) {
                return Err(ImportError::invalid(
                    Location::track(&name, &track.id),
                    format!("duplicate track id: track {} is also in {other}", track.id),
                ));
            }
            tracks.push(track);
        }
    }
    let signals = match light_file {
        Some(path) => read_traffic_lights(path)?,
        None => Vec::new(),
    };
    let recording = Recording { site_id: site_id.to_string(), tracks, signals, signal_mapping: SignalMapping::sind_codes() };
    let mut sources: Vec<String> = track_files.iter().map(|p| p.as_ref().display().to_string()).collect();
    sources.extend(light_file.map(|p| p.display().to_string()));
    recording.validate(&sources.join(", "))?;
    Ok(recording)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &tempfile::TempDir, name: &str, text: &str) -> std::path::PathBuf {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        path
    }

    const VEH_HEADER: &str = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,yaw_rad,heading_rad,length,width\n";

    #[test]
    fn classes_map_tricycle_to_motorcycle() {
        assert_eq!(sind_class("tricycle"), Some(AgentClass::Motorcycle));
        assert_eq!(sind_class("tricycles"), Some(AgentClass::Motorcycle));
        assert_eq!(sind_class("pedestrain"), Some(AgentClass::Pedestrian));
        assert_eq!(sind_class("buses"), Some(AgentClass::Bus));
        assert_eq!(sind_class(" car "), Some(AgentClass::Car));
        assert_eq!(sind_class("scooter"), None);
    }

    #[test]
    fn vehicle_rows_give_yaw_heading_and_speed() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(
            &dir,
            "v.csv",
            &format!(
                "{VEH_HEADER}1,10,1001.001,car,1.0,2.0,3.0,4.0,0.5,0.6,4.5,1.8\n\
                 1,11,1101.101,car,1.3,2.4,3.0,4.0,,0.6,4.5,1.8\n\
                 2,11,1101.101,tricycle,0.0,0.0,,,,,,\n"
            ),
        );
        let tracks = read_tracks(&path).unwrap();
        assert_eq!(tracks.len(), 2);
        let s = &tracks[0].samples;
        assert_eq!(s[0].t_s, 1.001001);
        assert_eq!(s[0].heading_rad, Some(0.5));
        assert_eq!(s[0].speed_mps, Some(5.0));
        // empty yaw falls back to the direction of motion
        assert_eq!(s[1].heading_rad, Some(0.6));
        assert_eq!(tracks[1].class, AgentClass::Motorcycle);
        assert_eq!(tracks[1].samples[0].heading_rad, None);
        assert_eq!(tracks[1].samples[0].speed_mps, None);
    }

    #[test]
    fn empty_track_timestamp_derives_from_frame() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(&dir, "p.csv", "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy\nP1,100,,pedestrian,0,0,0,0\n");
        let tracks = read_tracks(&path).unwrap();
        assert!((tracks[0].samples[0].t_s - 300.0 / 29.97).abs() < 1e-12);
    }

    #[test]
    fn light_rows_at_same_time_with_different_states_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(
            &dir,
            "l.csv",
            "RawFrameID,timestamp(ms),Traffic light 1,Traffic light 2\n\
             30,1000,0,1\n60,2000,1,1\n60,2000,1,0\n",
        );
        let err = read_traffic_lights(&path).unwrap_err();
        assert_eq!(err.location(), &Location::row(&path.display().to_string(), "Traffic light 2", 2));
    }

    #[test]
    fn out_of_order_light_rows_are_ordered_by_time() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(&dir, "l.csv", "RawFrameID,timestamp(ms),Traffic light 1\n90,3000,1\n30,1000,0\n90,3000,1\n60,2000,0\n");
        let logs = read_traffic_lights(&path).unwrap();
        let got: Vec<(f64, &str)> = logs[0].changes.iter().map(|c| (c.t_s, c.raw_state.as_str())).collect();
        assert_eq!(got, vec![(1.0, "0"), (3.0, "1")]);
    }
}
