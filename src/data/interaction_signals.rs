//! The TAF-BW / INTERACTION signal CSV (`signal_phases_000.csv` beside a clip's track files):
//! one row per signal group and 100-ms sample,
//!
//! ```text
//! signal_group_id,timestamp_ms,movement_state
//! 1,45800,PRE_MOVEMENT
//! 1,46800,PERMISSIVE_MOVEMENT_ALLOWED
//! ```
//!
//! Columns are found by header name (any order, ASCII case-insensitive). `movement_state` is a
//! J2735 `MovementPhaseState` name, mapped with the J2735 table ([`super::j2735::signal_mapping`]);
//! `group_id` is `signal_group_id` as written. Time is `timestamp_ms / 1000` on the clip's own
//! clock, the one its `vehicle_tracks_*.csv` use, so the default epoch is 0. Rows are ordered
//! by time within each group (the files repeat some rows); two different states of one group at
//! one instant are an error. Every error names the file, the group and the data row (0-based;
//! the message gives the line).

use std::path::Path;

use super::j2735::{MovementPhaseState, signal_mapping};
use super::signals::{Epoch, SameTime, SignalImport, StateEvent, build_logs};
use super::sind::{CsvFile, number};
use super::{ImportError, Location};

/// Reads a signal CSV into one log per `signal_group_id`.
pub fn read_signal_csv(path: &Path, epoch: Epoch) -> Result<SignalImport, ImportError> {
    let mut csv = CsvFile::open(path)?;
    let (c_group, c_time, c_state) = (csv.required("signal_group_id")?, csv.required("timestamp_ms")?, csv.required("movement_state")?);
    let name = csv.name.clone();
    let headers = csv.headers.clone();
    let mut events = Vec::new();
    for item in csv.rows() {
        let (row, line, record) = item?;
        let group = record.get(c_group).unwrap_or("");
        if group.is_empty() {
            return Err(ImportError::invalid(Location::file_row(&name, row), format!("empty signal_group_id (line {line})")));
        }
        let at = || Location::row(&name, group, row);
        let ms = number(&record, c_time, &headers[c_time], at, line)?
            .ok_or_else(|| ImportError::invalid(at(), format!("empty timestamp_ms (line {line})")))?;
        let text = record.get(c_state).unwrap_or("");
        let state = MovementPhaseState::parse(text).ok_or_else(|| {
            ImportError::invalid(at(), format!("column `movement_state`: {} (line {line})", MovementPhaseState::unknown_message(text)))
        })?;
        events.push(StateEvent { group_id: group.to_string(), t_us: (ms * 1000.0).round() as i64, raw_state: state.name(), at: at() });
    }
    build_logs(&name, events, SameTime::Contradiction, epoch, signal_mapping())
}
