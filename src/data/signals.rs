//! Signal logs from the standard forms agencies hold, brought into a [`Recording`] beside tracks
//! that came from elsewhere:
//!
//! - [`SignalFormat::J2735Spat`]: SAE J2735 SPaT messages in JSON, the JPO ODE encoding or the
//!   GeoJSON converter's ProcessedSpat → [`super::j2735`];
//! - [`SignalFormat::Atspm`]: high-resolution controller event logs (Indiana enumerations), parquet
//!   or CSV, in the `atspm` package's, ATSPM 4's or ATSPM 5's column names → [`super::atspm`];
//! - [`SignalFormat::InteractionSignals`]: the TAF-BW / INTERACTION signal CSV
//!   (`signal_group_id, timestamp_ms, movement_state`) → [`super::interaction_signals`].
//!
//! Each importer turns its rows into state events on the source's own clock (integer
//! microseconds, see [`super::clock`]); `build_logs` orders them, keeps only the changes and
//! moves them onto the recording's time axis, `t_s = (t − epoch) / 10⁶`. The [`Epoch`] is the
//! source-clock instant that becomes `t_s = 0`: by default the first event for the wall-clock
//! forms (J2735, ATSPM) and 0 for the TAF-BW CSV, whose `timestamp_ms` already shares the clock
//! of the clip's track files.

use std::collections::BTreeMap;
use std::path::Path;

use super::clock::{self, US_PER_S};
use super::{ImportError, Location, Recording, SignalChange, SignalLog, SignalMapping};

/// A signal-log file format the importers read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SignalFormat {
    /// SAE J2735 SPaT in JSON (ODE or ProcessedSpat; one message, an array, or JSON Lines).
    J2735Spat,
    /// A high-resolution controller event log (Indiana enumerations), parquet or CSV.
    Atspm,
    /// The TAF-BW / INTERACTION `signal_group_id, timestamp_ms, movement_state` CSV.
    InteractionSignals,
}

impl SignalFormat {
    /// Every format, in the order their names are listed in messages.
    pub const ALL: [SignalFormat; 3] = [SignalFormat::J2735Spat, SignalFormat::Atspm, SignalFormat::InteractionSignals];

    /// The name used on the API and in the docs.
    pub fn as_str(self) -> &'static str {
        match self {
            SignalFormat::J2735Spat => "j2735_spat",
            SignalFormat::Atspm => "atspm",
            SignalFormat::InteractionSignals => "interaction_signals",
        }
    }

    /// The format named `name`, or a message listing the names.
    pub fn parse(name: &str) -> Result<SignalFormat, String> {
        SignalFormat::ALL.into_iter().find(|f| f.as_str() == name.trim()).ok_or_else(|| {
            let names: Vec<&str> = SignalFormat::ALL.iter().map(|f| f.as_str()).collect();
            format!("unknown signals format {name:?} (expected one of {})", names.join(", "))
        })
    }

    /// The epoch used when none is given (see the module documentation).
    pub fn default_epoch(self) -> Epoch {
        match self {
            SignalFormat::J2735Spat | SignalFormat::Atspm => Epoch::FirstEvent,
            SignalFormat::InteractionSignals => Epoch::AtUs(0),
        }
    }
}

/// The source-clock instant that becomes `t_s = 0` of the recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Epoch {
    /// The earliest state event in the file.
    FirstEvent,
    /// This instant, microseconds since 1970-01-01T00:00 on the source's clock.
    AtUs(i64),
}

impl Epoch {
    /// Parses `first`, a number of seconds on the source's clock (`0`, `1713182400.5`), or a
    /// date-time as [`clock::parse_datetime_us`] reads it (`2024-04-15 12:00:00`,
    /// `2022-10-18T23:02:53.824Z`).
    pub fn parse(text: &str) -> Result<Epoch, String> {
        let text = text.trim();
        if text == "first" {
            return Ok(Epoch::FirstEvent);
        }
        if let Ok(seconds) = text.parse::<f64>() {
            if !seconds.is_finite() || seconds.abs() > 1e11 {
                return Err(format!("epoch {text:?} is not a finite number of seconds"));
            }
            return Ok(Epoch::AtUs((seconds * US_PER_S as f64).round() as i64));
        }
        clock::parse_datetime_us(text).map(Epoch::AtUs).ok_or_else(|| {
            format!(
                "epoch {text:?} is neither `first`, a number of seconds nor a date-time such as \
                 2024-04-15 12:00:00 or 2022-10-18T23:02:53.824Z"
            )
        })
    }
}

/// Signal logs read from one file, with the mapping of their raw states.
#[derive(Debug, Clone, PartialEq)]
pub struct SignalImport {
    /// One log per signal group, groups in natural order (`phase-2` before `phase-10`).
    pub signals: Vec<SignalLog>,
    /// The format's raw state → canonical table.
    pub mapping: SignalMapping,
    /// The source-clock instant of `t_s = 0`, microseconds since 1970-01-01T00:00.
    pub epoch_us: i64,
}

impl SignalImport {
    /// Replaces the recording's signal logs and mapping with these, and validates the result
    /// (`source` names the signal file in errors).
    pub fn apply_to(self, recording: &mut Recording, source: &str) -> Result<(), ImportError> {
        recording.signals = self.signals;
        recording.signal_mapping = self.mapping;
        recording.validate(source)
    }
}

/// Reads a signal file of `format`; `epoch` defaults to [`SignalFormat::default_epoch`].
pub fn read_signals(path: impl AsRef<Path>, format: SignalFormat, epoch: Option<Epoch>) -> Result<SignalImport, ImportError> {
    let epoch = epoch.unwrap_or(format.default_epoch());
    let path = path.as_ref();
    match format {
        SignalFormat::J2735Spat => super::j2735::read_spat(path, epoch),
        SignalFormat::Atspm => super::atspm::read_event_log(path, epoch),
        SignalFormat::InteractionSignals => super::interaction_signals::read_signal_csv(path, epoch),
    }
}

/// One observed state of one signal group, on the source's clock.
#[derive(Debug, Clone)]
pub(crate) struct StateEvent {
    /// The group's id in the recording.
    pub group_id: String,
    /// Microseconds since 1970-01-01T00:00 on the source's clock.
    pub t_us: i64,
    /// The raw state (a MovementPhaseState name, an event code).
    pub raw_state: &'static str,
    /// Where it was read, for errors.
    pub at: Location,
}

/// What two events of one group at the same instant mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum SameTime {
    /// Samples of the state (SPaT, TAF-BW): different states at one instant are an error.
    Contradiction,
    /// Events in order of occurrence (ATSPM): the later one in the file is the state from then on.
    LastWins,
}

/// Orders `events` by time within each group (stably), resolves events at the same instant
/// as `same_time` says, keeps only the changes and moves them onto the recording's time axis.
/// No event at all is an error at `source`.
pub(crate) fn build_logs(
    source: &str,
    events: Vec<StateEvent>,
    same_time: SameTime,
    epoch: Epoch,
    mapping: SignalMapping,
) -> Result<SignalImport, ImportError> {
    if events.is_empty() {
        return Err(ImportError::invalid(Location::file(source), "no signal state in the file"));
    }
    let epoch_us = match epoch {
        Epoch::AtUs(t) => t,
        Epoch::FirstEvent => events.iter().map(|e| e.t_us).min().expect("events is not empty"),
    };
    let mut groups: BTreeMap<(String, u64, String), Vec<StateEvent>> = BTreeMap::new();
    for e in events {
        groups.entry(natural_key(&e.group_id)).or_default().push(e);
    }
    let mut signals = Vec::with_capacity(groups.len());
    for ((_, _, group_id), mut events) in groups {
        events.sort_by_key(|e| e.t_us);
        // One state per instant.
        let mut states: Vec<StateEvent> = Vec::with_capacity(events.len());
        for e in events {
            match states.last_mut() {
                Some(prev) if prev.t_us == e.t_us => {
                    if same_time == SameTime::Contradiction && prev.raw_state != e.raw_state {
                        return Err(ImportError::invalid(
                            e.at.clone(),
                            format!("state {} contradicts state {} read at the same instant ({})", e.raw_state, prev.raw_state, prev.at),
                        ));
                    }
                    *prev = e;
                }
                _ => states.push(e),
            }
        }
        let mut changes: Vec<SignalChange> = Vec::new();
        for e in states {
            if changes.last().is_none_or(|c| c.raw_state != e.raw_state) {
                let t_s = (e.t_us - epoch_us) as f64 / US_PER_S as f64;
                changes.push(SignalChange { t_s, raw_state: e.raw_state.to_string() });
            }
        }
        signals.push(SignalLog { group_id, changes });
    }
    Ok(SignalImport { signals, mapping, epoch_us })
}

/// Sort key putting `phase-2` before `phase-10` and `2` before `10`: the id's text before its
/// trailing digits, the digits' value, then the id itself.
fn natural_key(id: &str) -> (String, u64, String) {
    let stem = id.trim_end_matches(|c: char| c.is_ascii_digit());
    let number = id[stem.len()..].parse().unwrap_or(0);
    (stem.to_string(), number, id.to_string())
}

/// A canonical table from `(raw_state, canonical)` pairs, for every group.
pub(crate) fn mapping_of(pairs: impl IntoIterator<Item = (&'static str, super::CanonicalSignal)>) -> SignalMapping {
    SignalMapping { default: pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect(), groups: BTreeMap::new() }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn event(group: &str, t_us: i64, raw_state: &'static str, row: usize) -> StateEvent {
        StateEvent { group_id: group.into(), t_us, raw_state, at: Location::row("f", group, row) }
    }

    fn changes(import: &SignalImport, group: &str) -> Vec<(f64, String)> {
        let log = import.signals.iter().find(|l| l.group_id == group).unwrap();
        log.changes.iter().map(|c| (c.t_s, c.raw_state.clone())).collect()
    }

    #[test]
    fn events_become_changes_in_natural_group_order() {
        let events = vec![
            event("phase-10", 5_000_000, "1", 0),
            event("phase-2", 3_000_000, "8", 1),
            event("phase-2", 1_000_000, "1", 2),
            event("phase-2", 2_000_000, "1", 3),
            event("overlap-1", 4_000_000, "61", 4),
        ];
        let import = build_logs("f", events, SameTime::LastWins, Epoch::FirstEvent, SignalMapping::default()).unwrap();
        let ids: Vec<&str> = import.signals.iter().map(|l| l.group_id.as_str()).collect();
        assert_eq!(ids, ["overlap-1", "phase-2", "phase-10"]);
        assert_eq!(import.epoch_us, 1_000_000);
        assert_eq!(changes(&import, "phase-2"), [(0.0, "1".into()), (2.0, "8".into())]);
    }

    #[test]
    fn same_instant_is_last_wins_or_a_located_contradiction() {
        let events = || vec![event("2", 0, "a", 0), event("2", 1_000_000, "a", 1), event("2", 1_000_000, "b", 2)];
        let last = build_logs("f", events(), SameTime::LastWins, Epoch::AtUs(0), SignalMapping::default()).unwrap();
        assert_eq!(changes(&last, "2"), [(0.0, "a".into()), (1.0, "b".into())]);
        let err = build_logs("f", events(), SameTime::Contradiction, Epoch::AtUs(0), SignalMapping::default()).unwrap_err();
        assert_eq!(err.location(), &Location::row("f", "2", 2));
    }

    #[test]
    fn epochs_parse_and_empty_files_are_errors() {
        assert_eq!(Epoch::parse("first"), Ok(Epoch::FirstEvent));
        assert_eq!(Epoch::parse("1.5"), Ok(Epoch::AtUs(1_500_000)));
        assert_eq!(Epoch::parse("2024-04-15 12:00:00"), Ok(Epoch::AtUs(1_713_182_400_000_000)));
        assert!(Epoch::parse("noon").is_err());
        assert!(Epoch::parse("NaN").is_err());
        let err = build_logs("f", Vec::new(), SameTime::LastWins, Epoch::AtUs(0), SignalMapping::default()).unwrap_err();
        assert_eq!(err.location(), &Location::file("f"));
        assert_eq!(SignalFormat::parse("atspm"), Ok(SignalFormat::Atspm));
        assert!(SignalFormat::parse("ntcip").unwrap_err().contains("j2735_spat"));
    }
}
