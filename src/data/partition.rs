//! Chronological partitioning of a recording into disjoint geometry-building, training,
//! validation and test intervals.
//!
//! The geometry-building interval comes first and is disjoint from the behavioural intervals;
//! the rest is split by time in the Appendix's 80/10/10 proportions (train, validation, test,
//! in that order, so the test interval is the latest). As in the paper, a track that crosses a
//! boundary is removed rather than cut, so no track and hence no window spans two intervals.

use serde::{Deserialize, Serialize};

use super::{Recording, SignalChange, SignalLog, Track};

/// Which interval a piece of data belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    Geometry,
    Train,
    Validation,
    Test,
}

impl Split {
    /// The four splits in chronological order.
    pub const ALL: [Split; 4] = [Split::Geometry, Split::Train, Split::Validation, Split::Test];
}

/// Proportions of the partition. `geometry_fraction` is taken from the start of the recording;
/// `train`, `validation` and `test` divide the remainder and must sum to one.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PartitionSpec {
    /// Share of the whole recording used to build geometry.
    pub geometry_fraction: f64,
    /// Share of the remainder used for training.
    pub train: f64,
    /// Share of the remainder used for validation.
    pub validation: f64,
    /// Share of the remainder used for testing.
    pub test: f64,
}

impl Default for PartitionSpec {
    /// 15 % for geometry: at the benchmark's rarest movements (12–50 veh/h) a 9-minute (10 %)
    /// interval of a 90-minute recording can hold no vehicle of a movement at all (seed 7's s10
    /// draws its first north-to-west vehicle 11.1 minutes in); 13.5 minutes holds one in every
    /// generated site, and the paper's one trajectory suffices for induction.
    fn default() -> Self {
        PartitionSpec { geometry_fraction: 0.15, train: 0.8, validation: 0.1, test: 0.1 }
    }
}

/// A half-open time interval `[start_s, end_s)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// Inclusive start, seconds.
    pub start_s: f64,
    /// Exclusive end, seconds.
    pub end_s: f64,
}

impl Interval {
    /// Length in seconds.
    pub fn duration_s(&self) -> f64 {
        self.end_s - self.start_s
    }

    /// Whether `t_s` lies inside.
    pub fn contains(&self, t_s: f64) -> bool {
        t_s >= self.start_s && t_s < self.end_s
    }
}

/// One interval's share of the recording.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// Which split.
    pub split: Split,
    /// Its time interval.
    pub interval: Interval,
    /// The tracks lying wholly inside it, with the signal logs clipped to it.
    pub recording: Recording,
}

/// The four parts of one recording, plus what the boundaries cost.
#[derive(Debug, Clone, PartialEq)]
pub struct Partitions {
    /// Geometry, train, validation, test, in that order.
    pub parts: [Part; 4],
    /// Tracks removed because they crossed a boundary.
    pub dropped_tracks: usize,
}

impl Partitions {
    /// The part for `split`.
    pub fn get(&self, split: Split) -> &Part {
        &self.parts[Split::ALL.iter().position(|s| *s == split).expect("every split exists")]
    }
}

/// Splits `recording` chronologically according to `spec`.
pub fn partition(recording: &Recording, spec: &PartitionSpec) -> Partitions {
    let (t0, t1) = recording.time_span_s().unwrap_or((0.0, 0.0));
    let duration = t1 - t0;
    let geometry_end = t0 + duration * spec.geometry_fraction;
    let rest = t1 - geometry_end;
    let train_end = geometry_end + rest * spec.train;
    let validation_end = train_end + rest * spec.validation;
    // The last interval is closed at the end of the recording so the final sample belongs to it.
    let bounds = [t0, geometry_end, train_end, validation_end, f64::from_bits(t1.to_bits() + 1)];

    let mut buckets: [Vec<Track>; 4] = Default::default();
    let mut dropped_tracks = 0;
    for track in &recording.tracks {
        let Some((first, last)) = track.time_span_s() else { continue };
        let home = (0..4).find(|&i| first >= bounds[i] && first < bounds[i + 1]);
        match home {
            Some(i) if last < bounds[i + 1] => buckets[i].push(track.clone()),
            _ => dropped_tracks += 1,
        }
    }

    let parts = std::array::from_fn(|i| {
        let interval = Interval { start_s: bounds[i], end_s: bounds[i + 1] };
        Part {
            split: Split::ALL[i],
            interval,
            recording: Recording {
                site_id: recording.site_id.clone(),
                tracks: std::mem::take(&mut buckets[i]),
                signals: recording.signals.iter().map(|log| clip_log(log, interval)).collect(),
                signal_mapping: recording.signal_mapping.clone(),
            },
        }
    });
    Partitions { parts, dropped_tracks }
}

/// The changes of `log` inside `interval`, preceded by the state in force at its start.
fn clip_log(log: &SignalLog, interval: Interval) -> SignalLog {
    let mut changes = Vec::new();
    if let Some(raw) = log.raw_state_at(interval.start_s)
        && !log.changes.iter().any(|c| c.t_s == interval.start_s)
    {
        changes.push(SignalChange { t_s: interval.start_s, raw_state: raw.to_string() });
    }
    changes.extend(log.changes.iter().filter(|c| interval.contains(c.t_s)).cloned());
    SignalLog { group_id: log.group_id.clone(), changes }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{AgentClass, Sample, SignalMapping};

    fn track(id: &str, from_s: f64, to_s: f64) -> Track {
        let n = ((to_s - from_s) / 0.1).round() as usize;
        Track {
            id: id.into(),
            class: AgentClass::Car,
            samples: (0..=n)
                .map(|k| Sample { t_s: from_s + k as f64 * 0.1, x_m: 0.0, y_m: 0.0, heading_rad: None, speed_mps: None })
                .collect(),
        }
    }

    #[test]
    fn boundary_crossing_tracks_are_dropped_and_signals_clipped() {
        let recording = Recording {
            site_id: "s".into(),
            tracks: vec![track("a", 0.0, 5.0), track("b", 9.0, 11.0), track("c", 92.0, 100.0)],
            signals: vec![SignalLog {
                group_id: "1".into(),
                changes: vec![SignalChange { t_s: 0.0, raw_state: "r".into() }, SignalChange { t_s: 30.0, raw_state: "G".into() }],
            }],
            signal_mapping: SignalMapping::sumo_letters(),
        };
        let spec = PartitionSpec { geometry_fraction: 0.1, ..PartitionSpec::default() };
        let parts = partition(&recording, &spec);
        assert_eq!(parts.dropped_tracks, 1, "b crosses the geometry/train boundary at 10 s");
        assert_eq!(parts.get(Split::Geometry).recording.tracks[0].id, "a");
        assert_eq!(parts.get(Split::Test).recording.tracks[0].id, "c");
        let train = &parts.get(Split::Train).recording.signals[0];
        assert_eq!(train.changes[0].t_s, 10.0);
        assert_eq!(train.changes[0].raw_state, "r");
        assert_eq!(train.changes[1].raw_state, "G");
    }
}
