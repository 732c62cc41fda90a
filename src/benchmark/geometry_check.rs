//! `phaseshift geometry check`: each benchmark site's induced geometry against its SUMO truth
//! sidecar. Induced movements are matched to truth movements by path distance; lateral error is
//! the distance of induced polyline vertices (inside the field of view) from the movement's truth
//! path, the usage-weighted mean of the SUMO lane paths that serve it; stop-line error is the
//! distance of each truth stop point from the induced stop line of its movement; association
//! accuracy is the share of matched movements whose inferred signal group governs them in truth.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::stats::TARGETS;
use crate::benchmark::truth::{FieldOfView, SiteTruth, TruthMovement};
use crate::data::partition::{PartitionSpec, Split, partition};
use crate::data::{ImportError, Recording, store};
use crate::geometry::SiteGeometry;
use crate::geometry::induce::{InduceConfig, induce};
use crate::geometry::path::{self, P};
use crate::util::quantile;

/// Induced geometry's targets: lateral median (m) of the induced paths from the truth lanes.
pub const LATERAL_MEDIAN_TARGET_M: f64 = 0.5;
/// p95 lateral target.
pub const LATERAL_P95_TARGET_M: f64 = 1.5;
/// Stop-line median target.
pub const STOP_LINE_TARGET_M: f64 = 1.5;
/// Association target.
pub const ASSOCIATION_TARGET: f64 = 0.95;
/// An induced movement further than this (mean distance) from every truth path matches none.
pub const MATCH_MAX_M: f64 = 6.0;

/// One site's row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteCheck {
    /// Site id.
    pub site: String,
    /// Movements in the induced geometry.
    pub movements_induced: usize,
    /// Movements in the truth sidecar.
    pub movements_truth: usize,
    /// Median lateral error over matched movements, metres.
    pub lateral_error_median_m: f64,
    /// 95th-percentile lateral error, metres.
    pub lateral_error_p95_m: f64,
    /// Median stop-line error over truth stop points of matched movements, metres.
    pub stop_line_error_median_m: f64,
    /// Share of matched movements whose inferred signal group governs them in truth, or shows
    /// the same canonical state as a group that does at least 99 % of the interval (groups the
    /// data cannot tell apart). `None` where the recording has no signal log: there is nothing
    /// to associate, and the target does not apply.
    pub signal_association_accuracy: Option<f64>,
    /// Share of matched movements whose inferred group label is exactly one that governs them
    /// (`None` without a signal log).
    pub signal_association_exact: Option<f64>,
    /// Median signed stop-line error along the movement (positive: the induced line lies beyond
    /// the truth stop point in the driving direction), metres.
    pub stop_line_signed_median_m: f64,
    /// Induced movements matched to a truth movement.
    pub movements_matched: usize,
    /// Matched movements whose turn type agrees with the truth.
    pub turn_accuracy: f64,
    /// Truth movements with no induced movement, as `id (n complete tracks)`.
    pub missing: Vec<String>,
    /// Truth movements with at least the minimum support of complete tracks in the interval.
    pub movements_truth_supported: usize,
    /// Of those, how many were induced.
    pub movements_supported_recovered: usize,
    /// Induced movements matching no truth movement.
    pub spurious: Vec<String>,
    /// Matched movements whose inferred group is neither one that governs them nor one showing
    /// the same states, as `induced id (truth id): inferred group, governed by groups`.
    #[serde(default)]
    pub association_misses: Vec<String>,
    /// Truth stop points of matched movements with no induced stop line.
    pub stop_points_without_line: usize,
    /// Targets this site misses, by field name.
    pub misses: Vec<String>,
}

/// The report `geometry check --json` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckReport {
    /// One row per site.
    pub sites: Vec<SiteCheck>,
}

impl CheckReport {
    /// As a Markdown table.
    pub fn to_markdown(&self) -> String {
        let mut out = String::from(
            "| site | movements induced / truth | lateral median (m) | lateral p95 (m) | stop line median (m) | association | targets |\n\
             | --- | ---: | ---: | ---: | ---: | ---: | --- |\n",
        );
        for s in &self.sites {
            out.push_str(&format!(
                "| {} | {} / {} | {:.2} | {:.2} | {:.2} | {} | {} |\n",
                s.site,
                s.movements_induced,
                s.movements_truth,
                s.lateral_error_median_m,
                s.lateral_error_p95_m,
                s.stop_line_error_median_m,
                s.signal_association_accuracy.map_or("– (no signal log)".to_string(), |a| format!("{:.1} %", 100.0 * a)),
                if s.misses.is_empty() { "met".to_string() } else { format!("missed: {}", s.misses.join(", ")) }
            ));
        }
        out
    }
}

/// Site directories under `dir` (holding a recording and a truth sidecar), benchmark order
/// first, then by name.
pub fn site_dirs(dir: &Path) -> Result<Vec<PathBuf>, ImportError> {
    let name = dir.display().to_string();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| ImportError::unreadable(&name, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(store::META_FILE).exists())
        .collect();
    dirs.sort_by_key(|p| {
        let id = p.file_name().and_then(|n| n.to_str()).unwrap_or("").to_string();
        (TARGETS.iter().position(|t| t.site == id).unwrap_or(TARGETS.len()), id)
    });
    Ok(dirs)
}

/// The geometry-building interval of a recording.
pub fn geometry_interval(recording: &Recording) -> Recording {
    partition(recording, &PartitionSpec::default()).get(Split::Geometry).recording.clone()
}

/// Which part of a recording a check induces from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InductionSpan {
    /// The geometry-building interval (15 %): induction from little data.
    GeometryInterval,
    /// Everything before the validation split, as a site prepared for training and
    /// evaluation induces it ([`crate::dataset::SiteData::new`]).
    BeforeValidation,
    /// The first minutes of the recording, as a site registered after that long would have
    /// them (tracks still under way at the end are cut there).
    FirstMinutes(f64),
}

impl InductionSpan {
    /// The part of `recording` this span names.
    pub fn of(self, recording: &Recording) -> Recording {
        match self {
            InductionSpan::GeometryInterval => geometry_interval(recording),
            InductionSpan::BeforeValidation => {
                crate::dataset::before_validation(recording, &partition(recording, &PartitionSpec::default()))
            }
            InductionSpan::FirstMinutes(minutes) => {
                let start_s = recording.time_span_s().map_or(0.0, |(t0, _)| t0);
                recording.clone().window(start_s, start_s + 60.0 * minutes)
            }
        }
    }
}

/// Checks every site under `dir`, inducing from `span` of each recording.
pub fn check_dir(dir: &Path, cfg: &InduceConfig, span: InductionSpan) -> Result<CheckReport, ImportError> {
    let sites = site_dirs(dir)?
        .iter()
        .map(|d| {
            let recording = store::read_dir(d)?;
            let truth = SiteTruth::read(d)?;
            let part = span.of(&recording);
            let geometry = induce(&part, cfg);
            Ok(check_site_with(&part, &geometry, &truth, cfg.min_support))
        })
        .collect::<Result<Vec<_>, ImportError>>()?;
    Ok(CheckReport { sites })
}

/// A truth movement's path: the most used lane path clipped to the field of view (plus 5 m),
/// each of its 1-m points moved to the usage-weighted mean of the nearest points of all the
/// movement's lane paths.
pub fn truth_path(m: &TruthMovement, fov: &FieldOfView) -> Vec<P> {
    let lanes: Vec<&crate::benchmark::truth::TruthLanePath> = m.lanes.iter().filter(|l| l.shape.len() >= 2).collect();
    let Some(reference) = lanes.iter().max_by_key(|l| l.vehicles) else { return Vec::new() };
    let inside = |p: &P| path::dist(*p, fov.center) <= fov.radius_m + 5.0;
    let Some(dense) = path::resample(&reference.shape, 1.0) else { return reference.shape.clone() };
    let (Some(a), Some(b)) = (dense.iter().position(inside), dense.iter().rposition(inside)) else {
        return Vec::new();
    };
    let clipped = &dense[a..=b];
    let total: f64 = lanes.iter().map(|l| l.vehicles as f64).sum();
    let weight = |l: &crate::benchmark::truth::TruthLanePath| {
        if total > 0.0 { l.vehicles as f64 / total } else { 1.0 / lanes.len() as f64 }
    };
    let cums: Vec<Vec<f64>> = lanes.iter().map(|l| path::cumulative(&l.shape)).collect();
    clipped
        .iter()
        .map(|p| {
            let (mut x, mut y) = (0.0, 0.0);
            for (l, cum) in lanes.iter().zip(&cums) {
                let (s, _, _) = path::project(&l.shape, cum, *p);
                let q = path::point_at(&l.shape, cum, s);
                let w = weight(l);
                x += w * q[0];
                y += w * q[1];
            }
            [x, y]
        })
        .collect()
}

/// Mean distance of `poly`'s vertices inside the view from `truth`, or infinity when `poly`
/// runs against the truth direction.
pub fn match_cost(poly: &[P], truth: &[P], fov: &FieldOfView) -> f64 {
    if truth.len() < 2 || poly.len() < 2 {
        return f64::INFINITY;
    }
    let cum = path::cumulative(truth);
    let s0 = path::project(truth, &cum, poly[0]).0;
    let s1 = path::project(truth, &cum, *poly.last().unwrap()).0;
    if s1 <= s0 {
        return f64::INFINITY;
    }
    let errs = lateral_errors(poly, truth, fov);
    if errs.is_empty() {
        return f64::INFINITY;
    }
    // Symmetric: the truth path inside the view must be covered too.
    let inner: Vec<P> = truth.iter().copied().filter(|p| path::dist(*p, fov.center) <= fov.radius_m - 5.0).collect();
    let back = if inner.is_empty() { 0.0 } else { inner.iter().map(|p| path::distance_to(poly, *p)).sum::<f64>() / inner.len() as f64 };
    0.5 * (errs.iter().sum::<f64>() / errs.len() as f64 + back)
}

/// Distances of `poly`'s vertices inside the field of view from `truth`.
pub fn lateral_errors(poly: &[P], truth: &[P], fov: &FieldOfView) -> Vec<f64> {
    poly.iter().filter(|p| path::dist(**p, fov.center) <= fov.radius_m).map(|p| path::distance_to(truth, *p)).collect()
}

/// Greedy one-to-one matching of induced to truth movements by [`match_cost`]: (induced
/// index, truth index).
pub fn match_movements(geometry: &SiteGeometry, truth: &SiteTruth, paths: &[Vec<P>]) -> Vec<(usize, usize)> {
    let mut costs = Vec::new();
    for (i, m) in geometry.movements.iter().enumerate() {
        for (t, p) in paths.iter().enumerate() {
            let c = match_cost(&m.polyline, p, &truth.field_of_view);
            if c < MATCH_MAX_M {
                costs.push((c, i, t));
            }
        }
    }
    costs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut used_i, mut used_t) = (vec![false; geometry.movements.len()], vec![false; paths.len()]);
    let mut pairs = Vec::new();
    for (_, i, t) in costs {
        if !used_i[i] && !used_t[t] {
            used_i[i] = true;
            used_t[t] = true;
            pairs.push((i, t));
        }
    }
    pairs
}

/// Compares one site's induced geometry (from `recording`, its geometry interval) to its truth.
pub fn check_site(recording: &Recording, geometry: &SiteGeometry, truth: &SiteTruth) -> SiteCheck {
    check_site_with(recording, geometry, truth, InduceConfig::default().min_support)
}

/// [`check_site`] with the support threshold used to judge which truth movements were
/// recoverable.
pub fn check_site_with(recording: &Recording, geometry: &SiteGeometry, truth: &SiteTruth, min_support: usize) -> SiteCheck {
    let fov = &truth.field_of_view;
    let paths: Vec<Vec<P>> = truth.movements.iter().map(|m| truth_path(m, fov)).collect();
    let support = truth_support(recording, truth, &paths);
    let pairs = match_movements(geometry, truth, &paths);
    let mut lateral = Vec::new();
    let mut stop_errors = Vec::new();
    let mut without_line = 0;
    let mut assoc_ok = 0;
    let mut assoc_exact = 0;
    let mut association_misses = Vec::new();
    let mut signed = Vec::new();
    let mut turn_ok = 0;
    let has_signals = !recording.signals.is_empty();
    let mut truth_groups: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for (g, ids) in &truth.signal_groups {
        for id in ids {
            truth_groups.entry(id.as_str()).or_default().push(g.as_str());
        }
    }
    for &(i, t) in &pairs {
        let m = &geometry.movements[i];
        let tm = &truth.movements[t];
        lateral.extend(lateral_errors(&m.polyline, &paths[t], fov));
        if m.turn.as_str() == serde_json::to_value(tm.turn).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default() {
            turn_ok += 1;
        }
        let line = geometry.stop_lines.iter().find(|l| l.movement_ids.contains(&m.id));
        for sp in &tm.stop_points {
            match line {
                Some(l) => {
                    stop_errors.push(path::segment_distance(*sp, l.segment[0], l.segment[1]));
                    let cum = path::cumulative(&m.polyline);
                    let mid = [(l.segment[0][0] + l.segment[1][0]) / 2.0, (l.segment[0][1] + l.segment[1][1]) / 2.0];
                    let s_line = path::project(&m.polyline, &cum, mid).0;
                    let s_truth = path::project(&m.polyline, &cum, *sp).0;
                    signed.push(s_line - s_truth);
                }
                None => without_line += 1,
            }
        }
        let inferred = geometry.signal_group_of(&m.id);
        let governs = truth_groups.get(tm.id.as_str());
        let exact = match (inferred, governs) {
            (Some(g), Some(gs)) => gs.contains(&g),
            (None, None) => true,
            _ => false,
        };
        let equivalent = match (inferred, governs) {
            (Some(g), Some(gs)) => gs.iter().any(|t| same_states(recording, g, t)),
            _ => false,
        };
        if exact {
            assoc_exact += 1;
        }
        if exact || equivalent {
            assoc_ok += 1;
        } else if has_signals {
            let governed = governs.map_or("none".to_string(), |gs| gs.join(", "));
            association_misses.push(format!("{} ({}): {}, governed by {governed}", m.id, tm.id, inferred.unwrap_or("none")));
        }
    }
    let matched_t: Vec<usize> = pairs.iter().map(|p| p.1).collect();
    let matched_i: Vec<usize> = pairs.iter().map(|p| p.0).collect();
    let share = |n: usize| if pairs.is_empty() { 0.0 } else { n as f64 / pairs.len() as f64 };
    let mut row = SiteCheck {
        site: truth.site_id.clone(),
        movements_induced: geometry.movements.len(),
        movements_truth: truth.movements.len(),
        lateral_error_median_m: quantile(&lateral, 0.5),
        lateral_error_p95_m: quantile(&lateral, 0.95),
        stop_line_error_median_m: quantile(&stop_errors, 0.5),
        signal_association_accuracy: has_signals.then(|| share(assoc_ok)),
        signal_association_exact: has_signals.then(|| share(assoc_exact)),
        stop_line_signed_median_m: quantile(&signed, 0.5),
        movements_matched: pairs.len(),
        turn_accuracy: share(turn_ok),
        missing: (0..truth.movements.len())
            .filter(|t| !matched_t.contains(t))
            .map(|t| format!("{} ({} complete tracks)", truth.movements[t].id, support[t]))
            .collect(),
        movements_truth_supported: support.iter().filter(|&&n| n >= min_support).count(),
        movements_supported_recovered: (0..truth.movements.len()).filter(|&t| support[t] >= min_support && matched_t.contains(&t)).count(),
        spurious: (0..geometry.movements.len()).filter(|i| !matched_i.contains(i)).map(|i| geometry.movements[i].id.clone()).collect(),
        association_misses,
        stop_points_without_line: without_line,
        misses: Vec::new(),
    };
    row.misses = misses(&row);
    row
}

/// Whether groups `a` and `b` show the same canonical state for at least 99 % of the
/// recording (sampled every second).
pub fn same_states(recording: &Recording, a: &str, b: &str) -> bool {
    if a == b {
        return true;
    }
    let Some((t0, t1)) = recording.time_span_s() else { return false };
    let n = ((t1 - t0).max(0.0) as usize).max(1);
    let agree = (0..n).filter(|k| {
        let t = t0 + *k as f64;
        recording.signal_at(a, t) == recording.signal_at(b, t)
    });
    agree.count() as f64 >= 0.99 * n as f64
}

/// The targets a row misses.
pub fn misses(row: &SiteCheck) -> Vec<String> {
    let mut out = Vec::new();
    if row.movements_induced != row.movements_truth || row.movements_matched != row.movements_truth {
        out.push("movements".to_string());
    }
    let bad = |v: f64, target: f64| !(v <= target);
    if bad(row.lateral_error_median_m, LATERAL_MEDIAN_TARGET_M) {
        out.push("lateral_error_median_m".into());
    }
    if bad(row.lateral_error_p95_m, LATERAL_P95_TARGET_M) {
        out.push("lateral_error_p95_m".into());
    }
    if bad(row.stop_line_error_median_m, STOP_LINE_TARGET_M) {
        out.push("stop_line_error_median_m".into());
    }
    if row.signal_association_accuracy.is_some_and(|a| !(a >= ASSOCIATION_TARGET)) {
        out.push("signal_association_accuracy".into());
    }
    out
}

/// Complete lane-vehicle tracks per truth movement, assigned by truth path alone (both ends
/// within 10 m of the field-of-view edge, travelling more than 10 m from its start, mean
/// distance from the path under 2.5 m, in its direction): what "enough support" is judged by, independently of the induction.
pub fn truth_support(recording: &Recording, truth: &SiteTruth, paths: &[Vec<P>]) -> Vec<usize> {
    let fov = &truth.field_of_view;
    let cums: Vec<Vec<f64>> = paths.iter().map(|p| path::cumulative(p)).collect();
    let mut counts = vec![0; paths.len()];
    let at_edge = |x: f64, y: f64| path::dist([x, y], fov.center) >= fov.radius_m - 10.0;
    for track in &recording.tracks {
        if !crate::geometry::induce::is_lane_vehicle(track.class) {
            continue;
        }
        let (Some(a), Some(b)) = (track.samples.first(), track.samples.last()) else { continue };
        if !at_edge(a.x_m, a.y_m) || !at_edge(b.x_m, b.y_m) || !path::travels_beyond(track.samples.iter().map(|s| [s.x_m, s.y_m]), 10.0) {
            continue;
        }
        let pts: Vec<P> = track.samples.iter().step_by(5).map(|s| [s.x_m, s.y_m]).collect();
        let best = paths
            .iter()
            .zip(&cums)
            .enumerate()
            .filter(|(_, (p, _))| p.len() >= 2)
            .filter_map(|(t, (p, cum))| {
                let s0 = path::project(p, cum, [a.x_m, a.y_m]).0;
                let s1 = path::project(p, cum, [b.x_m, b.y_m]).0;
                if s1 <= s0 {
                    return None;
                }
                let mean = pts.iter().map(|q| path::distance_to(p, *q)).sum::<f64>() / pts.len() as f64;
                Some((mean, t))
            })
            .min_by(|x, y| x.0.total_cmp(&y.0));
        if let Some((mean, t)) = best
            && mean < 2.5
        {
            counts[t] += 1;
        }
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn association_does_not_apply_without_a_signal_log() {
        let mut fx = crate::benchmark::fixture::four_leg(11, 12.0, 0.7, [3512.0, -1877.0], (3, 0), 2);
        let cfg = InduceConfig { min_support: 3, ..InduceConfig::default() };
        let with_log = check_site(&fx.recording, &induce(&fx.recording, &cfg), &fx.truth);
        assert!(with_log.signal_association_accuracy.is_some_and(|a| a >= 0.99), "{with_log:?}");
        fx.recording.signals.clear();
        let without = check_site(&fx.recording, &induce(&fx.recording, &cfg), &fx.truth);
        assert_eq!((without.signal_association_accuracy, without.signal_association_exact), (None, None), "{without:?}");
        assert!(!without.misses.iter().any(|m| m.contains("association")), "{without:?}");
        let table = CheckReport { sites: vec![without] }.to_markdown();
        assert!(table.contains("– (no signal log)"), "{table}");
    }

    #[test]
    fn the_first_minutes_span_keeps_only_what_was_seen_by_then() {
        let fx = crate::benchmark::fixture::four_leg(11, 12.0, 0.7, [3512.0, -1877.0], (3, 0), 2);
        let (t0, t1) = fx.recording.time_span_s().unwrap();
        let minutes = (t1 - t0) / 120.0;
        let part = InductionSpan::FirstMinutes(minutes).of(&fx.recording);
        let (p0, p1) = part.time_span_s().unwrap();
        assert_eq!(p0, t0);
        assert!(p1 <= t0 + 60.0 * minutes && p1 < t1, "{p1} of {t0}..{t1}");
        assert!(part.tracks.len() < fx.recording.tracks.len(), "later tracks are left out");
        for log in &part.signals {
            assert!(log.changes.iter().all(|c| c.t_s <= t0 + 60.0 * minutes), "{}", log.group_id);
        }
    }

    /// Developer aid: `GEO_DIR=/tmp/bench cargo test --release --lib whole_recording -- --ignored
    /// --nocapture` checks induction on whole recordings (not only their geometry interval).
    #[test]
    #[ignore]
    fn whole_recording_check() {
        let Ok(dir) = std::env::var("GEO_DIR") else { return };
        for d in site_dirs(Path::new(&dir)).unwrap() {
            let rec = store::read_dir(&d).unwrap();
            let truth = SiteTruth::read(&d).unwrap();
            let g = induce(&rec, &InduceConfig::default());
            let row = check_site(&rec, &g, &truth);
            println!("{}", serde_json::to_string_pretty(&row).unwrap());
            for m in &g.movements {
                println!("{} {:?} support {} group {:?}", m.id, m.turn, m.support, g.signal_group_of(&m.id));
            }
            for l in &g.stop_lines {
                println!("stop line {:?} {:?} {:?}", l.segment, l.movement_ids, l.signal_group);
            }
            println!("truth groups {:?}", truth.signal_groups);
        }
    }
}
