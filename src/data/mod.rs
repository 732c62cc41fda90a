//! Recordings of one intersection: tracks, the signal log, and the importers that build them.
//!
//! A [`Recording`] keeps the site's native frame and its controller's own signal labels; only
//! `harmonize` moves anything into an ego frame, and only a [`SignalMapping`] turns raw labels
//! into [`CanonicalSignal`]s. Missing samples stay gaps: nothing here interpolates.

pub mod atspm;
pub mod clock;
mod error;
pub mod hints;
pub mod interaction;
pub mod interaction_signals;
pub mod j2735;
pub mod json;
pub mod kinematics;
pub mod partition;
pub mod repair;
pub mod signals;
pub mod sind;
pub mod store;
pub mod sumo;
pub mod windows;

use std::collections::BTreeMap;
use std::collections::HashSet;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

pub use error::{ImportError, Location};

/// Sampling period of every recording, in seconds (10 Hz).
pub const DT_S: f64 = 0.1;

/// Road-user class as the recordings and the model know it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AgentClass {
    Car,
    Truck,
    Bus,
    Motorcycle,
    Bicycle,
    Pedestrian,
}

impl AgentClass {
    /// Every class, in a fixed order (the model's one-hot order).
    pub const ALL: [AgentClass; 6] =
        [AgentClass::Car, AgentClass::Truck, AgentClass::Bus, AgentClass::Motorcycle, AgentClass::Bicycle, AgentClass::Pedestrian];

    /// The snake-case name used in files and the API.
    pub fn as_str(self) -> &'static str {
        match self {
            AgentClass::Car => "car",
            AgentClass::Truck => "truck",
            AgentClass::Bus => "bus",
            AgentClass::Motorcycle => "motorcycle",
            AgentClass::Bicycle => "bicycle",
            AgentClass::Pedestrian => "pedestrian",
        }
    }

    /// Parses a class name; accepts the singular snake-case names and common plurals
    /// (`cars`, `buses`, as SinD's metadata writes them).
    pub fn parse(name: &str) -> Option<AgentClass> {
        let lower = name.trim().to_ascii_lowercase();
        let singular = match lower.as_str() {
            "buses" => "bus",
            other => other.strip_suffix('s').filter(|_| other != "bus").unwrap_or(other),
        };
        AgentClass::ALL.into_iter().find(|c| c.as_str() == singular)
    }

    /// Vehicles are what the model generates; pedestrians are context only.
    pub fn is_vehicle(self) -> bool {
        self != AgentClass::Pedestrian
    }
}

/// One observation of a road user, in the recording's native frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Sample {
    /// Time since the recording's epoch, seconds.
    #[schema(minimum = -1000000.0, maximum = 1000000.0)]
    pub t_s: f64,
    /// Position, metres.
    #[schema(minimum = -1000000.0, maximum = 1000000.0)]
    pub x_m: f64,
    /// Position, metres.
    #[schema(minimum = -1000000.0, maximum = 1000000.0)]
    pub y_m: f64,
    /// Counter-clockwise heading from the +x axis, radians, when the source gives one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = -1000000.0, maximum = 1000000.0)]
    pub heading_rad: Option<f64>,
    /// Speed, metres per second, when the source gives one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0.0, maximum = 1000000.0)]
    pub speed_mps: Option<f64>,
}

impl Sample {
    /// The 10-Hz step this sample falls on (time divided by [`DT_S`], rounded).
    pub fn step(&self) -> i64 {
        (self.t_s / DT_S).round() as i64
    }
}

/// The samples of one tracked road user, strictly increasing in time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Track {
    /// The source's own track id.
    pub id: String,
    /// Road-user class.
    pub class: AgentClass,
    /// Observations in increasing time; a missing step is a gap.
    pub samples: Vec<Sample>,
}

impl Track {
    /// First and last sample time, seconds; `None` for an empty track.
    pub fn time_span_s(&self) -> Option<(f64, f64)> {
        Some((self.samples.first()?.t_s, self.samples.last()?.t_s))
    }

    /// The sample at 10-Hz `step`, if the track has one there.
    pub fn sample_at_step(&self, step: i64) -> Option<&Sample> {
        let at = self.samples.partition_point(|s| s.step() < step);
        self.samples.get(at).filter(|s| s.step() == step)
    }
}

/// A site-independent signal state, the only form of signal the model sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CanonicalSignal {
    Red,
    Yellow,
    ProtectedGreen,
    PermissiveGreen,
    Unknown,
}

impl CanonicalSignal {
    /// Protected or permissive green.
    pub fn is_green(self) -> bool {
        matches!(self, CanonicalSignal::ProtectedGreen | CanonicalSignal::PermissiveGreen)
    }

    /// Green or yellow: traffic may cross the line.
    pub fn lets_traffic_go(self) -> bool {
        self.is_green() || self == CanonicalSignal::Yellow
    }
}

/// One state change of a signal group: from `t_s` on, the group shows `raw_state`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SignalChange {
    /// Time of the change, seconds since the recording's epoch.
    #[schema(minimum = -1000000.0, maximum = 1000000.0)]
    pub t_s: f64,
    /// The controller's own label (a SUMO letter, a SinD integer code, a NEMA colour, ...).
    pub raw_state: String,
}

/// The state changes of one signal group, in increasing time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SignalLog {
    /// The controller's own label for the group.
    pub group_id: String,
    /// Changes in increasing time; before the first change the state is unknown.
    pub changes: Vec<SignalChange>,
}

impl SignalLog {
    /// The raw state in force at `t_s`, if any change happened at or before it.
    pub fn raw_state_at(&self, t_s: f64) -> Option<&str> {
        let idx = self.changes.partition_point(|c| c.t_s <= t_s);
        idx.checked_sub(1).map(|i| self.changes[i].raw_state.as_str())
    }
}

/// A site's translation of its controller's raw labels into canonical states.
///
/// `default` applies to every group; `groups` overrides it for named groups (a SinD "1" is a
/// protected green for one head and a permissive green for another).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SignalMapping {
    /// raw_state → canonical, for every group.
    #[serde(default)]
    pub default: BTreeMap<String, CanonicalSignal>,
    /// group_id → (raw_state → canonical), taking precedence over `default`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub groups: BTreeMap<String, BTreeMap<String, CanonicalSignal>>,
}

impl SignalMapping {
    /// The canonical state of `raw_state` on `group_id`; unmapped labels are `Unknown`.
    pub fn canonical(&self, group_id: &str, raw_state: &str) -> CanonicalSignal {
        self.groups
            .get(group_id)
            .and_then(|m| m.get(raw_state))
            .or_else(|| self.default.get(raw_state))
            .copied()
            .unwrap_or(CanonicalSignal::Unknown)
    }

    /// SUMO's link-state letters (`G` protected, `g` permissive, `y`, `r`/`s`/`u` ...).
    pub fn sumo_letters() -> Self {
        use CanonicalSignal::*;
        let pairs = [
            ("G", ProtectedGreen),
            ("g", PermissiveGreen),
            ("y", Yellow),
            ("Y", Yellow),
            ("u", Yellow),
            ("r", Red),
            ("s", Red),
            ("o", Unknown),
            ("O", PermissiveGreen),
        ];
        SignalMapping { default: pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect(), groups: BTreeMap::new() }
    }

    /// SinD's integer codes: 0 red, 1 green, 3 yellow. Whether a green is protected is a
    /// property of the head, so plain green maps to permissive unless a group override says so.
    pub fn sind_codes() -> Self {
        use CanonicalSignal::*;
        SignalMapping {
            default: [("0", Red), ("1", PermissiveGreen), ("3", Yellow)].into_iter().map(|(k, v)| (k.to_string(), v)).collect(),
            groups: BTreeMap::new(),
        }
    }
}

/// Everything recorded at one intersection, in its native frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Recording {
    /// The site this recording belongs to.
    pub site_id: String,
    /// Tracked road users.
    pub tracks: Vec<Track>,
    /// One log per controller signal group.
    #[serde(default)]
    pub signals: Vec<SignalLog>,
    /// Raw label → canonical state for this site's controller.
    #[serde(default)]
    pub signal_mapping: SignalMapping,
}

impl Recording {
    /// Checks the invariants every importer guarantees: finite values, strictly increasing time
    /// within a track and a signal log, unique track and group ids. `source` names the origin in
    /// the error (a file path, or `request` for the API).
    pub fn validate(&self, source: &str) -> Result<(), ImportError> {
        let mut ids = HashSet::with_capacity(self.tracks.len());
        for track in &self.tracks {
            if !ids.insert(track.id.as_str()) {
                return Err(ImportError::invalid(Location::track(source, &track.id), "duplicate track id"));
            }
            validate_samples(source, &track.id, &track.samples)?;
        }
        let mut groups = HashSet::with_capacity(self.signals.len());
        for log in &self.signals {
            if !groups.insert(log.group_id.as_str()) {
                return Err(ImportError::invalid(Location::track(source, &log.group_id), "duplicate signal group id"));
            }
            let mut last = f64::NEG_INFINITY;
            for (row, change) in log.changes.iter().enumerate() {
                let at = Location::row(source, &log.group_id, row);
                if !change.t_s.is_finite() {
                    return Err(ImportError::invalid(at, "signal change time is not finite"));
                }
                if change.t_s <= last {
                    return Err(ImportError::invalid(at, "signal change times are not increasing"));
                }
                last = change.t_s;
            }
        }
        Ok(())
    }

    /// First and last sample time over all tracks, seconds.
    pub fn time_span_s(&self) -> Option<(f64, f64)> {
        self.tracks.iter().filter_map(Track::time_span_s).fold(None, |acc, (a, b)| {
            Some(match acc {
                None => (a, b),
                Some((lo, hi)) => (f64::min(lo, a), f64::max(hi, b)),
            })
        })
    }

    /// The recording over `[from_s, to_s]`, for replay: the tracks with a sample inside, cut to
    /// it, and each signal group's changes inside, led by the one in force at `from_s`.
    pub fn window(self, from_s: f64, to_s: f64) -> Recording {
        let inside = |t: f64| t >= from_s && t <= to_s;
        let tracks = self
            .tracks
            .into_iter()
            .filter_map(|t| {
                let samples: Vec<_> = t.samples.into_iter().filter(|s| inside(s.t_s)).collect();
                (!samples.is_empty()).then_some(Track { samples, ..t })
            })
            .collect();
        let signals = self
            .signals
            .into_iter()
            .map(|log| {
                let first = log.changes.partition_point(|c| c.t_s <= from_s).saturating_sub(1);
                let changes = log.changes.into_iter().skip(first).take_while(|c| c.t_s <= to_s).collect();
                SignalLog { changes, ..log }
            })
            .collect();
        Recording { site_id: self.site_id, tracks, signals, signal_mapping: self.signal_mapping }
    }

    /// The canonical state of `group_id` at `t_s` (`Unknown` before its first change or for
    /// an unknown group).
    pub fn signal_at(&self, group_id: &str, t_s: f64) -> CanonicalSignal {
        self.signals
            .iter()
            .find(|log| log.group_id == group_id)
            .and_then(|log| log.raw_state_at(t_s))
            .map(|raw| self.signal_mapping.canonical(group_id, raw))
            .unwrap_or(CanonicalSignal::Unknown)
    }
}

/// Rejects non-finite values and non-increasing time within one track's samples.
pub(crate) fn validate_samples(source: &str, track_id: &str, samples: &[Sample]) -> Result<(), ImportError> {
    let mut last = f64::NEG_INFINITY;
    for (row, s) in samples.iter().enumerate() {
        let at = || Location::row(source, track_id, row);
        for (name, value) in [("t", Some(s.t_s)), ("x", Some(s.x_m)), ("y", Some(s.y_m))]
            .into_iter()
            .chain([("heading", s.heading_rad), ("speed", s.speed_mps)])
        {
            if let Some(v) = value
                && !v.is_finite()
            {
                return Err(ImportError::invalid(at(), format!("{name} is not finite ({v})")));
            }
        }
        if s.t_s <= last {
            return Err(ImportError::invalid(at(), format!("time {} s does not increase (previous {} s)", s.t_s, last)));
        }
        last = s.t_s;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn class_names_parse_singular_and_plural() {
        assert_eq!(AgentClass::parse("cars"), Some(AgentClass::Car));
        assert_eq!(AgentClass::parse("buses"), Some(AgentClass::Bus));
        assert_eq!(AgentClass::parse("bus"), Some(AgentClass::Bus));
        assert_eq!(AgentClass::parse("Pedestrian"), Some(AgentClass::Pedestrian));
        assert_eq!(AgentClass::parse("tricycle"), None);
    }

    #[test]
    fn signal_state_lookup_uses_last_change() {
        let log = SignalLog {
            group_id: "1".into(),
            changes: vec![SignalChange { t_s: 1.0, raw_state: "0".into() }, SignalChange { t_s: 5.0, raw_state: "1".into() }],
        };
        assert_eq!(log.raw_state_at(0.5), None);
        assert_eq!(log.raw_state_at(1.0), Some("0"));
        assert_eq!(log.raw_state_at(4.9), Some("0"));
        assert_eq!(log.raw_state_at(5.0), Some("1"));
    }

    #[test]
    fn a_window_cuts_tracks_and_leads_each_signal_log_with_the_state_in_force() {
        let at = |t_s: f64| Sample { t_s, x_m: t_s, y_m: 0.0, heading_rad: None, speed_mps: None };
        let change = |t_s: f64, raw: &str| SignalChange { t_s, raw_state: raw.into() };
        let recording = Recording {
            site_id: "s".into(),
            tracks: vec![
                Track { id: "a".into(), class: AgentClass::Car, samples: (0..100).map(|i| at(i as f64 * 0.1)).collect() },
                Track { id: "gone".into(), class: AgentClass::Car, samples: vec![at(9.5)] },
            ],
            signals: vec![SignalLog {
                group_id: "1".into(),
                changes: vec![change(0.0, "r"), change(2.0, "g"), change(4.0, "y"), change(6.0, "r")],
            }],
            signal_mapping: SignalMapping::default(),
        };
        let window = recording.window(3.0, 5.0);
        assert_eq!(window.tracks.len(), 1, "a track with no sample inside goes");
        let times: Vec<f64> = window.tracks[0].samples.iter().map(|s| s.t_s).collect();
        assert!(times.iter().all(|t| (3.0..=5.0).contains(t)) && times.len() == 21, "both ends inclusive: {times:?}");
        let raws: Vec<&str> = window.signals[0].changes.iter().map(|c| c.raw_state.as_str()).collect();
        assert_eq!(raws, ["g", "y"], "led by the change in force at the start, none after the end");
    }
}
