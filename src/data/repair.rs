//! Forgiving ingest: repair what a recording gets wrong, and say what was done.
//!
//! [`ingest`] is the one path every registration takes. Strict (no [`RepairConfig`]), the
//! recording must pass [`Recording::validate`] and the first bad field is the error. With
//! repair, inside each track:
//!
//! - a sample with a non-finite time, position, heading or speed is dropped ([`RepairKind::NonFinite`]);
//! - a sample whose time equals the previous kept sample's is dropped ([`RepairKind::RepeatedTime`]),
//!   one earlier than it is dropped ([`RepairKind::DecreasingTime`]);
//! - the track is split where two kept samples are more than [`RepairConfig::gap_limit_s`] apart
//!   ([`RepairKind::GapSplit`]; default 1 s): the first piece keeps the id, later pieces are
//!   `<id>#2`, `<id>#3`, ... (a tracker that loses an object for over a second may give its id to
//!   another road user, and no window may bridge the hole anyway);
//! - a track left without samples is removed ([`RepairKind::EmptyTrack`]).
//!
//! Either way the kinematic hints are then checked against the positions
//! ([`super::hints::check_tracks`]): a disagreeing `speed_mps` or `heading_rad` is removed from
//! its track ([`RepairKind::SpeedRederived`], [`RepairKind::HeadingRederived`]).
//!
//! The [`IngestReport`] counts each kind, keeps the first [`MAX_EXAMPLES`] examples of each with
//! the track id and the row (the sample's 0-based index within its track as received), and
//! what was received and kept.

use std::collections::HashSet;

use serde::Serialize;
use utoipa::ToSchema;

use super::hints::{self, HintCheck, HintField, HintTolerance};
use super::{ImportError, Recording, Sample, Track};

/// Examples kept per repair kind.
pub const MAX_EXAMPLES: usize = 5;

/// What repair may do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RepairConfig {
    /// A track is split where consecutive samples are further apart than this, seconds.
    pub gap_limit_s: f64,
}

impl Default for RepairConfig {
    fn default() -> Self {
        RepairConfig { gap_limit_s: 1.0 }
    }
}

/// How a file reader treats rows that break the recording contract (non-finite values, time
/// that does not increase within a track).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowChecks {
    /// The first such row is an error naming the file and row.
    Reject,
    /// Such rows are kept for [`ingest`] with repair to drop and count.
    KeepForRepair,
}

/// One kind of repair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RepairKind {
    /// A sample with a non-finite value was dropped.
    NonFinite,
    /// A sample repeating the previous sample's time was dropped.
    RepeatedTime,
    /// A sample earlier than the previous sample was dropped.
    DecreasingTime,
    /// A track was split at a gap longer than the limit (the row starts the new piece).
    GapSplit,
    /// A track left without samples was removed.
    EmptyTrack,
    /// A track's `speed_mps` disagreed with its positions and was removed.
    SpeedRederived,
    /// A track's `heading_rad` disagreed with its direction of motion and was removed.
    HeadingRederived,
}

impl RepairKind {
    /// Every kind, in report order.
    pub const ALL: [RepairKind; 7] = [
        RepairKind::NonFinite,
        RepairKind::RepeatedTime,
        RepairKind::DecreasingTime,
        RepairKind::GapSplit,
        RepairKind::EmptyTrack,
        RepairKind::SpeedRederived,
        RepairKind::HeadingRederived,
    ];
}

/// One repaired spot.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct RepairExample {
    /// The track, by its id as received.
    pub track_id: String,
    /// The sample's 0-based index within the track as received (absent for whole-track repairs).
    pub row: Option<usize>,
    /// What was found.
    pub detail: String,
}

/// The count and first examples of one repair kind.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct RepairTally {
    /// The kind.
    pub kind: RepairKind,
    /// How often it was applied.
    pub count: usize,
    /// The first [`MAX_EXAMPLES`] applications.
    pub examples: Vec<RepairExample>,
}

/// Tracks and samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct Counts {
    /// Tracks.
    pub tracks: usize,
    /// Samples over all tracks.
    pub samples: usize,
}

impl Counts {
    fn of(tracks: &[Track]) -> Self {
        Counts { tracks: tracks.len(), samples: tracks.iter().map(|t| t.samples.len()).sum() }
    }
}

/// The check of the recording's speed and heading hints.
#[derive(Debug, Clone, Default, PartialEq, Serialize, ToSchema)]
pub struct HintSummary {
    /// Tracks with enough comparable samples to be judged.
    pub tracks_checked: usize,
    /// Tracks whose speed is now derived from positions.
    pub speed_rederived: usize,
    /// Tracks whose heading is now derived from positions.
    pub heading_rederived: usize,
    /// Median over judged moving tracks of (median stated speed / median position-derived speed).
    pub median_speed_ratio: Option<f64>,
}

impl HintSummary {
    /// The counts and median ratio of what [`hints::check_tracks`] found.
    pub fn of(check: &HintCheck) -> HintSummary {
        let speed_rederived = check.verdicts.iter().filter(|v| v.field == HintField::SpeedMps).count();
        HintSummary {
            tracks_checked: check.tracks_checked,
            speed_rederived,
            heading_rederived: check.verdicts.len() - speed_rederived,
            median_speed_ratio: hints::median(&mut check.speed_ratios.clone()),
        }
    }
}

/// What ingest received, repaired and kept.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
pub struct IngestReport {
    /// Whether repair was asked for (hints are checked either way).
    pub repair: bool,
    /// The gap that splits a track, seconds (with repair).
    pub gap_limit_s: Option<f64>,
    /// What came in.
    pub received: Counts,
    /// What was kept.
    pub kept: Counts,
    /// One entry per repair kind, in a fixed order, zero counts included.
    pub repairs: Vec<RepairTally>,
    /// The speed and heading check.
    pub hints: HintSummary,
}

impl IngestReport {
    /// The tally of `kind`.
    pub fn tally(&self, kind: RepairKind) -> &RepairTally {
        self.repairs.iter().find(|t| t.kind == kind).expect("every kind has a tally")
    }

    fn note(&mut self, kind: RepairKind, track_id: &str, row: Option<usize>, detail: String) {
        let tally = self.repairs.iter_mut().find(|t| t.kind == kind).expect("every kind has a tally");
        tally.count += 1;
        if tally.examples.len() < MAX_EXAMPLES {
            tally.examples.push(RepairExample { track_id: track_id.to_string(), row, detail });
        }
    }
}

/// Checks (strict) or repairs `recording`, then checks its hints; `source` names it in errors.
///
/// The returned recording passes [`Recording::validate`]. Strict, its first violation is the
/// error; with repair, only what repair does not touch can still fail (duplicate track ids,
/// signal logs).
pub fn ingest(mut recording: Recording, source: &str, repair: Option<RepairConfig>) -> Result<(Recording, IngestReport), ImportError> {
    let mut report = IngestReport {
        repair: repair.is_some(),
        gap_limit_s: repair.map(|r| r.gap_limit_s),
        received: Counts::of(&recording.tracks),
        kept: Counts { tracks: 0, samples: 0 },
        repairs: Vec::from(RepairKind::ALL.map(|kind| RepairTally { kind, count: 0, examples: Vec::new() })),
        hints: HintSummary::default(),
    };
    if let Some(cfg) = repair {
        recording.tracks = repair_tracks(std::mem::take(&mut recording.tracks), &cfg, &mut report);
    }
    recording.validate(source)?;
    let check = hints::check_tracks(&mut recording.tracks, &HintTolerance::default());
    for v in &check.verdicts {
        let kind = match v.field {
            HintField::SpeedMps => RepairKind::SpeedRederived,
            HintField::HeadingRad => RepairKind::HeadingRederived,
        };
        report.note(kind, &v.track_id, None, v.message());
    }
    report.hints = HintSummary::of(&check);
    report.kept = Counts::of(&recording.tracks);
    Ok((recording, report))
}

fn finite(s: &Sample) -> bool {
    [Some(s.t_s), Some(s.x_m), Some(s.y_m), s.heading_rad, s.speed_mps].into_iter().flatten().all(f64::is_finite)
}

/// Drops bad samples, splits at gaps and removes emptied tracks, noting each repair.
fn repair_tracks(tracks: Vec<Track>, cfg: &RepairConfig, report: &mut IngestReport) -> Vec<Track> {
    let mut ids: HashSet<String> = tracks.iter().map(|t| t.id.clone()).collect();
    let mut out = Vec::with_capacity(tracks.len());
    for track in tracks {
        let mut pieces: Vec<Vec<Sample>> = vec![Vec::new()];
        for (row, s) in track.samples.iter().enumerate() {
            let id = track.id.as_str();
            if !finite(s) {
                report.note(RepairKind::NonFinite, id, Some(row), format!("non-finite value at t = {} s", s.t_s));
                continue;
            }
            let current = pieces.last_mut().expect("a piece");
            if let Some(last) = current.last() {
                if s.t_s == last.t_s {
                    report.note(RepairKind::RepeatedTime, id, Some(row), format!("time {} s repeats", s.t_s));
                    continue;
                }
                if s.t_s < last.t_s {
                    report.note(
                        RepairKind::DecreasingTime,
                        id,
                        Some(row),
                        format!("time {} s is before the previous sample's {} s", s.t_s, last.t_s),
                    );
                    continue;
                }
                if s.t_s - last.t_s > cfg.gap_limit_s {
                    report.note(RepairKind::GapSplit, id, Some(row), format!("gap of {:.2} s after t = {} s", s.t_s - last.t_s, last.t_s));
                    pieces.push(Vec::new());
                }
            }
            pieces.last_mut().expect("a piece").push(*s);
        }
        if pieces[0].is_empty() {
            report.note(RepairKind::EmptyTrack, &track.id, None, "no valid sample left".to_string());
            continue;
        }
        let mut suffix = 1;
        for (k, samples) in pieces.into_iter().enumerate() {
            let id = if k == 0 {
                track.id.clone()
            } else {
                loop {
                    suffix += 1;
                    let candidate = format!("{}#{suffix}", track.id);
                    if ids.insert(candidate.clone()) {
                        break candidate;
                    }
                }
            };
            out.push(Track { id, class: track.class, samples });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::AgentClass;

    fn sample(t_s: f64, x_m: f64) -> Sample {
        Sample { t_s, x_m, y_m: 0.0, heading_rad: None, speed_mps: None }
    }

    fn recording(samples: Vec<Sample>) -> Recording {
        Recording {
            site_id: "s".into(),
            tracks: vec![Track { id: "a".into(), class: AgentClass::Car, samples }],
            signals: Vec::new(),
            signal_mapping: Default::default(),
        }
    }

    #[test]
    fn strict_ingest_names_the_first_bad_row() {
        let r = recording(vec![sample(0.0, 0.0), sample(0.1, 1.0), sample(0.1, 2.0)]);
        let err = ingest(r, "request", None).unwrap_err();
        assert_eq!(err.location(), &crate::data::Location::row("request", "a", 2));
    }

    #[test]
    fn repair_drops_splits_and_counts() {
        let r = recording(vec![
            sample(0.0, 0.0),
            sample(0.1, 1.0),
            sample(0.1, 1.0),
            sample(f64::NAN, 1.0),
            sample(0.05, 1.0),
            sample(0.2, 2.0),
            sample(3.0, 30.0),
            sample(3.1, 31.0),
        ]);
        let (r, report) = ingest(r, "request", Some(RepairConfig::default())).unwrap();
        let ids: Vec<&str> = r.tracks.iter().map(|t| t.id.as_str()).collect();
        assert_eq!(ids, ["a", "a#2"]);
        assert_eq!(r.tracks[0].samples.len(), 3);
        let count = |k| report.tally(k).count;
        assert_eq!(count(RepairKind::RepeatedTime), 1);
        assert_eq!(count(RepairKind::NonFinite), 1);
        assert_eq!(count(RepairKind::DecreasingTime), 1);
        assert_eq!(count(RepairKind::GapSplit), 1);
        assert_eq!(report.tally(RepairKind::GapSplit).examples[0].row, Some(6));
        assert_eq!(report.tally(RepairKind::RepeatedTime).examples[0].row, Some(2));
        assert_eq!(report.received, Counts { tracks: 1, samples: 8 });
        assert_eq!(report.kept, Counts { tracks: 2, samples: 5 });
    }

    #[test]
    fn examples_stop_at_five_and_emptied_tracks_go() {
        let mut samples = vec![sample(0.0, 0.0)];
        samples.extend((0..9).map(|_| sample(0.0, 0.0)));
        let mut r = recording(samples);
        r.tracks.push(Track { id: "b".into(), class: AgentClass::Car, samples: vec![sample(f64::INFINITY, 0.0)] });
        let (r, report) = ingest(r, "request", Some(RepairConfig::default())).unwrap();
        let repeated = report.tally(RepairKind::RepeatedTime);
        assert_eq!((repeated.count, repeated.examples.len()), (9, MAX_EXAMPLES));
        assert_eq!(report.tally(RepairKind::EmptyTrack).count, 1);
        assert_eq!(r.tracks.len(), 1);
    }
}
