//! High-resolution signal controller event logs (the Indiana enumerations ATSPM reads), as
//! parquet or CSV (told apart by the parquet magic `PAR1`, not by the file name).
//!
//! One row is one event: a time, a controller, an event code and its parameter. The columns
//! are found by name, ASCII case-insensitive, in any of the three spellings in use:
//!
//! | role | `atspm` (Python package) | ATSPM 4 `Controller_Event_Log` | ATSPM 5 |
//! | --- | --- | --- | --- |
//! | time | `TimeStamp` | `Timestamp` | `Timestamp` |
//! | controller (optional) | `DeviceId` | `SignalID` | `LocationIdentifier` |
//! | event code | `EventId` | `EventCode` | `EventCode` |
//! | parameter | `Parameter` | `EventParam` | `EventParam` |
//!
//! The events in [`STATE_CODES`] change what a phase or overlap shows; each phase `n` and
//! overlap `n` (the parameter) becomes one signal log, `group_id` `phase-n` / `overlap-n`, whose
//! raw states are the event codes as text (`"1"`, `"8"`, ...). Every other code (phase status
//! such as gap-out or end of yellow, pedestrian, detector, preemption, vendor codes) is read,
//! checked and left out: it does not change a vehicle indication.
//!
//! # Time
//!
//! Controllers log their local wall-clock time without a zone. A CSV time is
//! `YYYY-MM-DD HH:MM:SS[.fff]` (or with a `T`); a parquet time is a timestamp column of any
//! unit (its raw value, a zone annotation is not applied) or text as in CSV. Events at one
//! instant keep their file order, which is the controller's order of occurrence: the later one
//! gives the state from then on.
//!
//! # Errors
//!
//! A missing column, a cell that is not a time or an integer, a phase or overlap number outside
//! 1–255, or a second controller in one file (one site is one controller): each names the file
//! and the data row (0-based, the row after the header is 0; CSV errors also give the line).

use std::fs::File;
use std::io::Read;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Int8Type, Int16Type, Int32Type, Int64Type, TimestampMicrosecondType, TimestampMillisecondType, TimestampNanosecondType,
    TimestampSecondType, UInt8Type, UInt16Type, UInt32Type, UInt64Type,
};
use arrow_array::{Array, ArrayRef};
use arrow_schema::{DataType, TimeUnit};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use super::clock::{self, US_PER_S};
use super::signals::{Epoch, SameTime, SignalImport, StateEvent, build_logs, mapping_of};
use super::sind::CsvFile;
use super::sumo::StrCol;
use super::{CanonicalSignal, ImportError, Location, SignalMapping};

/// An event code that changes a phase's or an overlap's indication.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateCode {
    /// The Indiana event code.
    pub code: i64,
    /// The code as text: the raw state stored in the log.
    pub raw_state: &'static str,
    /// Whether the parameter is an overlap (else a phase).
    pub overlap: bool,
    /// The enumeration's name for it.
    pub name: &'static str,
    /// What it shows from then on.
    pub canonical: CanonicalSignal,
}

const fn code(code: i64, raw_state: &'static str, overlap: bool, name: &'static str, canonical: CanonicalSignal) -> StateCode {
    StateCode { code, raw_state, overlap, name, canonical }
}

/// The event code → state table. A phase's own green is its protected interval; the
/// flashing-yellow-arrow interval (32) is the permissive one. Its end (33) is read as red: the
/// FYA's steady-yellow clearance is not logged on the phase, and the next event for that
/// phase may be long after, so red is the conservative reading.
pub const STATE_CODES: [StateCode; 11] = {
    use CanonicalSignal::*;
    [
        code(1, "1", false, "Phase Begin Green", ProtectedGreen),
        code(8, "8", false, "Phase Begin Yellow Clearance", Yellow),
        code(10, "10", false, "Phase Begin Red Clearance", Red),
        code(32, "32", false, "Phase Begin FYA Permissive", PermissiveGreen),
        code(33, "33", false, "Phase End FYA Permissive", Red),
        code(61, "61", true, "Overlap Begin Green", ProtectedGreen),
        code(62, "62", true, "Overlap Begin Trailing Green", ProtectedGreen),
        code(63, "63", true, "Overlap Begin Yellow", Yellow),
        code(64, "64", true, "Overlap Begin Red Clearance", Red),
        code(65, "65", true, "Overlap Off (Inactive, red)", Red),
        code(66, "66", true, "Overlap Dark", Unknown),
    ]
};

/// [`STATE_CODES`] as a mapping for every group.
pub fn signal_mapping() -> SignalMapping {
    mapping_of(STATE_CODES.map(|c| (c.raw_state, c.canonical)))
}

/// The column names of each role, in the three spellings (matched case-insensitively).
const TIME: &[&str] = &["TimeStamp"];
const DEVICE: &[&str] = &["DeviceId", "SignalID", "LocationIdentifier"];
const CODE: &[&str] = &["EventId", "EventCode"];
const PARAM: &[&str] = &["Parameter", "EventParam"];

/// Reads an event log (parquet or CSV) into one log per phase and overlap with
/// [`signal_mapping`].
pub fn read_event_log(path: &Path, epoch: Epoch) -> Result<SignalImport, ImportError> {
    let name = path.display().to_string();
    let mut magic = [0u8; 4];
    let is_parquet =
        File::open(path).and_then(|mut f| f.read(&mut magic)).map_err(|e| ImportError::unreadable(&name, e))? == 4 && &magic == b"PAR1";
    let mut log = EventLog { source: &name, device: None, events: Vec::new() };
    if is_parquet {
        read_parquet(path, &mut log)?
    } else {
        read_csv(path, &mut log)?
    }
    let events = log.events;
    build_logs(&name, events, SameTime::LastWins, epoch, signal_mapping())
}

/// The state events read so far and the controller they belong to.
struct EventLog<'a> {
    source: &'a str,
    /// The first controller id and the row it was read at.
    device: Option<(String, usize)>,
    events: Vec<StateEvent>,
}

impl EventLog<'_> {
    /// Checks one event and keeps it when it changes an indication; `line` (CSV) goes into
    /// messages.
    fn push(&mut self, row: usize, line: Option<u64>, t_us: i64, device: Option<String>, code: i64, param: i64) -> Result<(), ImportError> {
        let source = self.source;
        let at = || Location::file_row(source, row);
        let line = line.map(|l| format!(" (line {l})")).unwrap_or_default();
        if let Some(device) = device {
            if let Some((first, first_row)) = &self.device
                && *first != device
            {
                return Err(ImportError::invalid(
                    at(),
                    format!(
                        "controller {device} differs from controller {first} of data row \
                         {first_row}{line}: one site is one controller, filter the log first"
                    ),
                ));
            }
            if self.device.is_none() {
                self.device = Some((device, row));
            }
        }
        let Some(state) = STATE_CODES.iter().find(|c| c.code == code) else { return Ok(()) };
        let kind = if state.overlap { "overlap" } else { "phase" };
        if !(1..=255).contains(&param) {
            return Err(ImportError::invalid(at(), format!("event {code} ({}) names {kind} {param}, outside 1–255{line}", state.name)));
        }
        let group_id = format!("{kind}-{param}");
        self.events.push(StateEvent { at: Location::row(source, &group_id, row), group_id, t_us, raw_state: state.raw_state });
        Ok(())
    }
}

/// The first column of `headers` named (case-insensitively) one of `names`.
fn find(headers: &[String], names: &[&str]) -> Option<usize> {
    names.iter().find_map(|n| headers.iter().position(|h| h.eq_ignore_ascii_case(n)))
}

fn missing(source: &str, names: &[&str], headers: &[String]) -> ImportError {
    ImportError::invalid(Location::file(source), format!("missing column {} (header: {})", names.join(" or "), headers.join(",")))
}

fn read_csv(path: &Path, log: &mut EventLog<'_>) -> Result<(), ImportError> {
    let mut csv = CsvFile::open(path)?;
    let headers = csv.headers.clone();
    let name = csv.name.clone();
    let col = |names: &[&str]| find(&headers, names).ok_or_else(|| missing(&name, names, &headers));
    let (c_time, c_code, c_param) = (col(TIME)?, col(CODE)?, col(PARAM)?);
    let c_device = find(&headers, DEVICE);
    for item in csv.rows() {
        let (row, line, record) = item?;
        let cell = |c: usize| record.get(c).unwrap_or("");
        let bad = |c: usize, what: &str| {
            ImportError::invalid(
                Location::file_row(&name, row),
                format!("column `{}`: {:?} is not {what} (line {line})", headers[c], cell(c)),
            )
        };
        let int = |c: usize| cell(c).parse::<i64>().map_err(|_| bad(c, "an integer"));
        let t_us = clock::parse_datetime_us(cell(c_time)).ok_or_else(|| bad(c_time, "a date-time YYYY-MM-DD HH:MM:SS[.fff]"))?;
        let device = c_device.map(|c| cell(c).to_string()).filter(|d| !d.is_empty());
        log.push(row, Some(line), t_us, device, int(c_code)?, int(c_param)?)?;
    }
    Ok(())
}

/// A parquet column of integers of any width, widened.
fn ints(a: &ArrayRef) -> Option<Vec<Option<i64>>> {
    macro_rules! widen {
        ($t:ty) => {
            Some(a.as_primitive::<$t>().iter().map(|v| v.map(|x| x as i64)).collect())
        };
    }
    match a.data_type() {
        DataType::Int8 => widen!(Int8Type),
        DataType::Int16 => widen!(Int16Type),
        DataType::Int32 => widen!(Int32Type),
        DataType::Int64 => widen!(Int64Type),
        DataType::UInt8 => widen!(UInt8Type),
        DataType::UInt16 => widen!(UInt16Type),
        DataType::UInt32 => widen!(UInt32Type),
        DataType::UInt64 => widen!(UInt64Type),
        _ => None,
    }
}

/// A parquet timestamp column of any unit, in microseconds.
fn micros(a: &ArrayRef) -> Option<Vec<Option<i64>>> {
    macro_rules! scale {
        ($t:ty, $f:expr) => {
            Some(a.as_primitive::<$t>().iter().map(|v| v.map($f)).collect())
        };
    }
    match a.data_type() {
        DataType::Timestamp(TimeUnit::Second, _) => scale!(TimestampSecondType, |x| x * US_PER_S),
        DataType::Timestamp(TimeUnit::Millisecond, _) => scale!(TimestampMillisecondType, |x| x * 1000),
        DataType::Timestamp(TimeUnit::Microsecond, _) => scale!(TimestampMicrosecondType, |x| x),
        DataType::Timestamp(TimeUnit::Nanosecond, _) => {
            scale!(TimestampNanosecondType, |x: i64| x.div_euclid(1000))
        }
        _ => None,
    }
}

/// A parquet column of integers, or of text parsed per row.
enum Cells {
    Ints(Vec<Option<i64>>),
    Text(StrCol),
}

impl Cells {
    fn new(a: &ArrayRef, timestamps: bool) -> Option<Cells> {
        let numbers = if timestamps { micros(a) } else { ints(a) };
        numbers.map(Cells::Ints).or_else(|| StrCol::new(a).map(Cells::Text))
    }

    /// The cell as an integer (`parse` reads text); `Err` carries the text that did not parse,
    /// `Ok(None)` is a null.
    fn get(&self, i: usize, parse: impl Fn(&str) -> Option<i64>) -> Result<Option<i64>, String> {
        match self {
            Cells::Ints(v) => Ok(v[i]),
            Cells::Text(s) => s.get(i).map(|t| parse(t).ok_or_else(|| t.to_string())).transpose(),
        }
    }

    fn text(&self, i: usize) -> Option<String> {
        match self {
            Cells::Ints(v) => v[i].map(|x| x.to_string()),
            Cells::Text(s) => s.get(i).map(str::to_string),
        }
    }
}

fn read_parquet(path: &Path, log: &mut EventLog<'_>) -> Result<(), ImportError> {
    let name = path.display().to_string();
    let file = File::open(path).map_err(|e| ImportError::unreadable(&name, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| ImportError::unreadable(&name, e))?;
    let headers: Vec<String> = builder.schema().fields().iter().map(|f| f.name().clone()).collect();
    let col = |names: &[&str]| find(&headers, names).ok_or_else(|| missing(&name, names, &headers));
    let (c_time, c_code, c_param) = (col(TIME)?, col(CODE)?, col(PARAM)?);
    let c_device = find(&headers, DEVICE);
    let mut roots = vec![c_time, c_code, c_param];
    roots.extend(c_device);
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let reader = builder.with_projection(mask).with_batch_size(65_536).build().map_err(|e| ImportError::unreadable(&name, e))?;
    let mut row_base = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| ImportError::unreadable(&name, e))?;
        let cells = |c: usize, timestamps: bool| -> Result<Cells, ImportError> {
            let array = batch.column_by_name(&headers[c]).expect("a projected column");
            Cells::new(array, timestamps).ok_or_else(|| {
                ImportError::invalid(
                    Location::file(&name),
                    format!(
                        "column `{}` is {}, not {}",
                        headers[c],
                        array.data_type(),
                        if timestamps { "a timestamp or text" } else { "integers or text" }
                    ),
                )
            })
        };
        let (time, codes, params) = (cells(c_time, true)?, cells(c_code, false)?, cells(c_param, false)?);
        let devices = c_device.map(|c| cells(c, false)).transpose()?;
        for i in 0..batch.num_rows() {
            let row = row_base + i;
            let need = |cells: &Cells, c: usize, parse: &dyn Fn(&str) -> Option<i64>, what: &str| {
                let at = || Location::file_row(&name, row);
                match cells.get(i, parse) {
                    Ok(Some(v)) => Ok(v),
                    Ok(None) => Err(ImportError::invalid(at(), format!("column `{}` is null", headers[c]))),
                    Err(text) => Err(ImportError::invalid(at(), format!("column `{}`: {text:?} is not {what}", headers[c]))),
                }
            };
            let integer = |t: &str| t.trim().parse::<i64>().ok();
            let t_us = need(&time, c_time, &clock::parse_datetime_us, "a date-time")?;
            let code = need(&codes, c_code, &integer, "an integer")?;
            let param = need(&params, c_param, &integer, "an integer")?;
            log.push(row, None, t_us, devices.as_ref().and_then(|d| d.text(i)), code, param)?;
        }
        row_base += batch.num_rows();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &tempfile::TempDir, text: &str) -> std::path::PathBuf {
        let path = dir.path().join("log.csv");
        std::fs::write(&path, text).unwrap();
        path
    }

    #[test]
    fn fya_and_overlap_events_become_their_groups() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(
            &dir,
            "SignalID,Timestamp,EventCode,EventParam\n\
             7,2024-04-15 12:00:00.0,1,1\n\
             7,2024-04-15 12:00:10.0,8,1\n\
             7,2024-04-15 12:00:14.0,10,1\n\
             7,2024-04-15 12:00:16.0,32,1\n\
             7,2024-04-15 12:00:16.0,82,5\n\
             7,2024-04-15 12:00:40.0,33,1\n\
             7,2024-04-15 12:00:40.0,1,1\n\
             7,2024-04-15 12:00:03.5,61,2\n\
             7,2024-04-15 12:00:30.0,66,2\n",
        );
        let import = read_event_log(&path, Epoch::FirstEvent).unwrap();
        let ids: Vec<&str> = import.signals.iter().map(|l| l.group_id.as_str()).collect();
        assert_eq!(ids, ["overlap-2", "phase-1"]);
        let phase: Vec<(f64, &str)> = import.signals[1].changes.iter().map(|c| (c.t_s, c.raw_state.as_str())).collect();
        // 33 and 1 at 40 s: the later row (a green) is the state from then on.
        assert_eq!(phase, [(0.0, "1"), (10.0, "8"), (14.0, "10"), (16.0, "32"), (40.0, "1")]);
        assert_eq!(import.mapping.canonical("phase-1", "32"), CanonicalSignal::PermissiveGreen);
        assert_eq!(import.mapping.canonical("overlap-2", "66"), CanonicalSignal::Unknown);
    }

    #[test]
    fn bad_cells_and_a_second_controller_name_file_and_row() {
        let dir = tempfile::tempdir().unwrap();
        let head = "DeviceId,TimeStamp,EventId,Parameter\n1,2024-04-15 12:00:00,1,2\n";
        for (body, row, needle) in [
            ("1,2024-04-15 12:00:01,eight,2\n", 1, "EventId"),
            ("1,15/04/2024 12:00,8,2\n", 1, "TimeStamp"),
            ("1,2024-04-15 12:00:01,81,3\n1,2024-04-15 12:00:02,8,0\n", 2, "phase 0"),
            ("2,2024-04-15 12:00:01,81,3\n", 1, "controller 2"),
        ] {
            let path = write(&dir, &format!("{head}{body}"));
            let err = read_event_log(&path, Epoch::FirstEvent).unwrap_err();
            assert_eq!(err.location(), &Location::file_row(&path.display().to_string(), row), "{err}");
            assert!(err.to_string().contains(needle), "{err}");
        }
        let path = write(&dir, "Time,Code,Param\n");
        assert!(read_event_log(&path, Epoch::FirstEvent).unwrap_err().to_string().contains("TimeStamp"));
    }
}
