//! The paper's site table, measured from generated recordings (`phaseshift bench stats`).
//!
//! Every figure is computed from what a roadside camera would deliver (the sensed recording and
//! its signal log); only the movement count and the field of view come from the truth sidecar,
//! until geometry induction replaces them.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::random::DECLARATION_FILE;
use super::random_stats::{self, RandomSiteStats};
use super::truth::{FieldOfView, SiteTruth};
use crate::data::partition::{PartitionSpec, Split, partition};
use crate::data::windows::{TRAIN_FUTURE_STEPS, count_eligible_windows};
use crate::data::{ImportError, Recording, SignalLog, SignalMapping, store};

/// A track counts towards flow when both its ends lie this close to the field-of-view edge:
/// the paper counts only vehicles whose start and end boxes place them on a movement.
pub const COMPLETE_TRACK_EDGE_M: f64 = 10.0;

/// One row of the site table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteStats {
    /// Site id.
    pub site: String,
    /// Duration of the training interval, minutes.
    pub train_minutes: f64,
    /// Complete vehicle tracks per hour of recording.
    pub flow_veh_per_h: f64,
    /// Movement count (the truth sidecar's, until geometry induction exists).
    pub movements: usize,
    /// Mean signal cycle, seconds.
    pub cycle_s: f64,
    /// Coefficient of variation of the cycle length.
    pub cycle_cov: f64,
    /// Mean green fraction of a cycle over signal groups, in [0, 1].
    pub mean_green_split: f64,
    /// Eligible training windows (20 history + 20 future) in the training interval.
    pub eligible_windows: usize,
}

/// The table `bench stats` prints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteTable {
    /// One row per site, in directory order of the benchmark.
    pub sites: Vec<SiteStats>,
    /// The randomized sites (those with a `site.json`), declared against measured.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub randomized: Vec<RandomSiteStats>,
}

/// A benchmark site's target characteristics (`docs/benchmark.md`, "The sites").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SiteTarget {
    /// Site id.
    pub site: &'static str,
    /// Movement count (± [`MOVEMENT_TOLERANCE`]).
    pub movements: usize,
    /// Flow, veh/h.
    pub flow_veh_per_h: f64,
    /// Cycle, s.
    pub cycle_s: f64,
    /// Cycle CoV.
    pub cycle_cov: f64,
    /// Mean green split, fraction.
    pub mean_green_split: f64,
}

/// Relative tolerance on every continuous target.
pub const RELATIVE_TOLERANCE: f64 = 0.15;
/// Absolute tolerance on the movement count.
pub const MOVEMENT_TOLERANCE: usize = 2;
/// Absolute tolerance on a zero CoV target (a fixed-time plan).
pub const ZERO_COV_TOLERANCE: f64 = 0.02;

/// The target characteristics of the paper's five sites.
pub const TARGETS: [SiteTarget; 5] = [
    SiteTarget { site: "s7", movements: 16, flow_veh_per_h: 2670.0, cycle_s: 150.0, cycle_cov: 0.1, mean_green_split: 0.20 },
    SiteTarget { site: "s8", movements: 11, flow_veh_per_h: 1130.0, cycle_s: 131.0, cycle_cov: 0.3, mean_green_split: 0.28 },
    SiteTarget { site: "s9", movements: 8, flow_veh_per_h: 985.0, cycle_s: 120.0, cycle_cov: 0.3, mean_green_split: 0.46 },
    SiteTarget { site: "s10", movements: 14, flow_veh_per_h: 1330.0, cycle_s: 117.0, cycle_cov: 0.3, mean_green_split: 0.28 },
    SiteTarget { site: "s22", movements: 24, flow_veh_per_h: 5060.0, cycle_s: 179.0, cycle_cov: 0.0, mean_green_split: 0.24 },
];

impl SiteTarget {
    /// The target of `site`, if it is a benchmark site.
    pub fn of(site: &str) -> Option<&'static SiteTarget> {
        TARGETS.iter().find(|t| t.site == site)
    }

    /// The columns of `stats` that miss this target, by name.
    pub fn misses(&self, stats: &SiteStats) -> Vec<&'static str> {
        let near = |got: f64, want: f64| (got - want).abs() <= RELATIVE_TOLERANCE * want;
        let mut missed = Vec::new();
        if stats.movements.abs_diff(self.movements) > MOVEMENT_TOLERANCE {
            missed.push("movements");
        }
        if !near(stats.flow_veh_per_h, self.flow_veh_per_h) {
            missed.push("flow_veh_per_h");
        }
        if !near(stats.cycle_s, self.cycle_s) {
            missed.push("cycle_s");
        }
        let cov_ok = if self.cycle_cov == 0.0 { stats.cycle_cov <= ZERO_COV_TOLERANCE } else { near(stats.cycle_cov, self.cycle_cov) };
        if !cov_ok {
            missed.push("cycle_cov");
        }
        if !near(stats.mean_green_split, self.mean_green_split) {
            missed.push("mean_green_split");
        }
        missed
    }
}

impl SiteTable {
    /// The table as Markdown, with a last column naming any target the site misses.
    pub fn to_markdown(&self) -> String {
        let mut out = String::from(
            "| site | train (min) | flow (veh/h) | movements | cycle (s) | cycle CoV | mean green split | eligible windows | within tolerance |\n\
             | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n",
        );
        for s in &self.sites {
            let verdict = match SiteTarget::of(&s.site) {
                None => "no target".to_string(),
                Some(t) => match t.misses(s) {
                    m if m.is_empty() => "yes".to_string(),
                    m => format!("no: {}", m.join(", ")),
                },
            };
            out.push_str(&format!(
                "| {} | {:.1} | {:.0} | {} | {:.1} | {:.2} | {:.1} % | {} | {} |\n",
                s.site,
                s.train_minutes,
                s.flow_veh_per_h,
                s.movements,
                s.cycle_s,
                s.cycle_cov,
                100.0 * s.mean_green_split,
                s.eligible_windows,
                verdict
            ));
        }
        if !self.randomized.is_empty() {
            out.push_str("\nRandomized sites, declared (site.json) against measured:\n\n");
            out.push_str(&random_stats::to_markdown(&self.randomized));
        }
        out
    }
}

/// Measures every site directory under `dir` (each holding a recording and `truth.json`), in
/// the benchmark's site order, then any other site directories by name.
pub fn measure_dir(dir: &Path) -> Result<SiteTable, ImportError> {
    let name = dir.display().to_string();
    let mut site_dirs: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| ImportError::unreadable(&name, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.join(store::META_FILE).exists())
        .collect();
    let rank = |p: &std::path::PathBuf| {
        let id = p.file_name().and_then(|n| n.to_str()).unwrap_or("").to_string();
        let order = TARGETS.iter().position(|t| t.site == id).unwrap_or(TARGETS.len());
        (order, id)
    };
    site_dirs.sort_by_key(rank);
    let mut randomized = Vec::new();
    let sites = site_dirs
        .iter()
        .map(|site_dir| {
            let recording = store::read_dir(site_dir)?;
            let truth = SiteTruth::read(site_dir)?;
            if site_dir.join(DECLARATION_FILE).exists() {
                randomized.push(random_stats::measure(site_dir, &recording, &truth)?);
            }
            Ok(measure_site(&recording, &truth))
        })
        .collect::<Result<Vec<_>, ImportError>>()?;
    Ok(SiteTable { sites, randomized })
}

/// One site's row.
pub fn measure_site(recording: &Recording, truth: &SiteTruth) -> SiteStats {
    let parts = partition(recording, &PartitionSpec::default());
    let train = parts.get(Split::Train);
    let hours = recording.time_span_s().map(|(a, b)| (b - a) / 3600.0).unwrap_or(0.0);
    let complete = complete_vehicle_tracks(recording, &truth.field_of_view);
    let cycles = signal_cycles(&recording.signals, &recording.signal_mapping);
    SiteStats {
        site: recording.site_id.clone(),
        train_minutes: train.interval.duration_s() / 60.0,
        flow_veh_per_h: if hours > 0.0 { complete as f64 / hours } else { 0.0 },
        movements: truth.movements.len(),
        cycle_s: cycles.mean_s,
        cycle_cov: cycles.cov,
        mean_green_split: cycles.mean_green_split,
        eligible_windows: count_eligible_windows(&train.recording, TRAIN_FUTURE_STEPS),
    }
}

/// Vehicle tracks that start and end at the edge of the field of view.
pub fn complete_vehicle_tracks(recording: &Recording, fov: &FieldOfView) -> usize {
    let at_edge = |x: f64, y: f64| {
        let r = (x - fov.center[0]).hypot(y - fov.center[1]);
        r >= fov.radius_m - COMPLETE_TRACK_EDGE_M
    };
    recording
        .tracks
        .iter()
        .filter(|t| t.class.is_vehicle())
        .filter(|t| match (t.samples.first(), t.samples.last()) {
            (Some(a), Some(b)) => at_edge(a.x_m, a.y_m) && at_edge(b.x_m, b.y_m),
            _ => false,
        })
        .count()
}

/// Cycle and split figures of a signal log.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CycleStats {
    /// Mean cycle length, seconds (0 when fewer than two cycles were seen).
    pub mean_s: f64,
    /// Median cycle length, seconds: the middle length, the upper of the two middle ones for an
    /// even count (the element at index n/2 of the sorted lengths).
    pub median_s: f64,
    /// Coefficient of variation of the cycle length.
    pub cov: f64,
    /// Mean green fraction per group and cycle.
    pub mean_green_split: f64,
    /// Complete cycles measured.
    pub cycles: usize,
}

/// Green intervals `[start, end)` of one group, from its canonical states.
fn green_intervals(log: &SignalLog, mapping: &SignalMapping) -> Vec<(f64, f64)> {
    let mut intervals = Vec::new();
    let mut open: Option<f64> = None;
    for change in &log.changes {
        let green = mapping.canonical(&log.group_id, &change.raw_state).is_green();
        match (green, open) {
            (true, None) => open = Some(change.t_s),
            (false, Some(start)) => {
                intervals.push((start, change.t_s));
                open = None;
            }
            _ => {}
        }
    }
    if let (Some(start), Some(last)) = (open, log.changes.last()) {
        intervals.push((start, last.t_s.max(start)));
    }
    intervals
}

/// The element at index n/2 of the sorted values (the upper median for an even length).
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Intervals `[start, end)` in which a group's state is unknown (a log outage); the last one
/// runs to the end of time.
fn unknown_intervals(log: &SignalLog, mapping: &SignalMapping) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let mut open: Option<f64> = None;
    for change in &log.changes {
        let unknown = mapping.canonical(&log.group_id, &change.raw_state) == crate::data::CanonicalSignal::Unknown;
        match (unknown, open) {
            (true, None) => open = Some(change.t_s),
            (false, Some(start)) => {
                out.push((start, change.t_s));
                open = None;
            }
            _ => {}
        }
    }
    if let Some(start) = open {
        out.push((start, f64::INFINITY));
    }
    out
}

/// Measures cycles from green onsets: the reference group is the one whose median interval
/// between green onsets is longest (a group that greens twice per cycle has a shorter one);
/// its onset-to-onset intervals are the cycles, and each group's green time inside each cycle,
/// divided by the cycle length, averages to the mean green split. A cycle that overlaps or
/// starts at the end of an outage of any group (a state the log does not know) is left out.
pub fn signal_cycles(signals: &[SignalLog], mapping: &SignalMapping) -> CycleStats {
    let greens: Vec<Vec<(f64, f64)>> = signals.iter().map(|log| green_intervals(log, mapping)).filter(|g| !g.is_empty()).collect();
    let reference = greens.iter().filter(|g| g.len() >= 3).max_by(|a, b| {
        let gap = |g: &Vec<(f64, f64)>| median(&mut g.windows(2).map(|w| w[1].0 - w[0].0).collect::<Vec<_>>());
        gap(a).total_cmp(&gap(b))
    });
    let Some(reference) = reference else { return CycleStats::default() };
    let outages: Vec<(f64, f64)> = signals.iter().flat_map(|log| unknown_intervals(log, mapping)).collect();
    let cycles: Vec<(f64, f64)> =
        reference.windows(2).map(|w| (w[0].0, w[1].0)).filter(|&(a, b)| !outages.iter().any(|&(u0, u1)| u0 < b && u1 >= a)).collect();
    if cycles.is_empty() {
        return CycleStats::default();
    }
    let mut lengths: Vec<f64> = cycles.iter().map(|(a, b)| b - a).collect();
    let mean = lengths.iter().sum::<f64>() / lengths.len() as f64;
    let var = lengths.iter().map(|l| (l - mean).powi(2)).sum::<f64>() / lengths.len() as f64;

    let mut split_sum = 0.0;
    let mut split_n = 0usize;
    for group in &greens {
        for &(c0, c1) in &cycles {
            let green: f64 = group.iter().map(|&(g0, g1)| (g1.min(c1) - g0.max(c0)).max(0.0)).sum();
            split_sum += green / (c1 - c0);
            split_n += 1;
        }
    }
    CycleStats {
        mean_s: mean,
        median_s: median(&mut lengths),
        cov: var.sqrt() / mean,
        mean_green_split: split_sum / split_n as f64,
        cycles: cycles.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::SignalChange;

    fn log(id: &str, changes: &[(f64, &str)]) -> SignalLog {
        SignalLog {
            group_id: id.into(),
            changes: changes.iter().map(|(t, s)| SignalChange { t_s: *t, raw_state: s.to_string() }).collect(),
        }
    }

    #[test]
    fn two_phase_plan_measures_cycle_and_split() {
        // 100-s cycle: group A green 0–40, group B green 50–90, yellows after each.
        let mut a = Vec::new();
        let mut b = Vec::new();
        for k in 0..5 {
            let c = 100.0 * k as f64;
            a.extend([(c, "G"), (c + 40.0, "y"), (c + 44.0, "r")]);
            b.extend([(c + 1.0, "r"), (c + 50.0, "G"), (c + 90.0, "y"), (c + 94.0, "r")]);
        }
        let stats = signal_cycles(&[log("A", &a), log("B", &b)], &SignalMapping::sumo_letters());
        assert_eq!(stats.cycles, 4);
        assert!((stats.mean_s - 100.0).abs() < 1e-9);
        assert!(stats.cov.abs() < 1e-9);
        assert!((stats.mean_green_split - 0.4).abs() < 1e-9, "{}", stats.mean_green_split);
    }

    #[test]
    fn cycles_across_an_outage_are_left_out() {
        // 100-s cycles; the log is dark ("o": unknown) from 250 s to 330 s.
        let a = [
            (0.0, "G"),
            (40.0, "r"),
            (100.0, "G"),
            (140.0, "r"),
            (200.0, "G"),
            (240.0, "r"),
            (250.0, "o"),
            (330.0, "G"),
            (340.0, "r"),
            (400.0, "G"),
            (440.0, "r"),
            (500.0, "G"),
            (540.0, "r"),
        ];
        let stats = signal_cycles(&[log("A", &a)], &SignalMapping::sumo_letters());
        assert_eq!(stats.cycles, 3);
        assert!((stats.mean_s - 100.0).abs() < 1e-9 && stats.cov.abs() < 1e-9, "{stats:?}");
    }

    #[test]
    fn variable_cycles_give_their_cov() {
        let starts = [0.0, 80.0, 200.0, 280.0, 400.0];
        let a: Vec<(f64, &str)> = starts.iter().flat_map(|&c| [(c, "G"), (c + 30.0, "r")]).collect();
        let stats = signal_cycles(&[log("A", &a)], &SignalMapping::sumo_letters());
        // lengths 80, 120, 80, 120: mean 100, upper median 120, std 20.
        assert!((stats.mean_s - 100.0).abs() < 1e-9);
        assert!((stats.median_s - 120.0).abs() < 1e-9);
        assert!((stats.cov - 0.2).abs() < 1e-9);
    }

    #[test]
    fn targets_flag_misses_by_column() {
        let t = SiteTarget::of("s9").unwrap();
        let mut s = SiteStats {
            site: "s9".into(),
            train_minutes: 60.0,
            flow_veh_per_h: 990.0,
            movements: 8,
            cycle_s: 121.0,
            cycle_cov: 0.29,
            mean_green_split: 0.45,
            eligible_windows: 1,
        };
        assert!(t.misses(&s).is_empty());
        s.cycle_cov = 0.1;
        s.movements = 11;
        assert_eq!(t.misses(&s), vec!["movements", "cycle_cov"]);
    }
}
