//! The randomized sites' rows of `bench stats`: what a site measures beside what its
//! `site.json` declares, and which declared parameters it misses by the stated tolerances.

use std::collections::BTreeSet;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::random::{ControlDecl, SiteDeclaration};
use super::stats::signal_cycles;
use super::truth::{SiteTruth, read_clean_tracks};
use crate::data::{ImportError, Recording};

/// Fixed time: the measured mean cycle lies this close to the declared cycle, s.
pub const FIXED_CYCLE_TOLERANCE_S: f64 = 1.0;
/// Fixed time: the measured cycle CoV is at most this.
pub const FIXED_COV_TOLERANCE: f64 = 0.02;
/// Actuated: the measured mean cycle lies inside the declared [min, max] widened by this, s.
pub const ACTUATED_CYCLE_MARGIN_S: f64 = 1.0;
/// No clean vehicle speed exceeds the fastest leg's limit times this (SUMO's speed factors of
/// the drawn populations are capped at 1.2) ...
pub const SPEED_FACTOR_CAP: f64 = 1.2;
/// ... plus this, m/s.
pub const SPEED_MARGIN_MPS: f64 = 0.3;
/// Served vehicles per hour over declared demand lies in this range (order of magnitude: a
/// saturated site serves less than its demand, a short run is noisy).
pub const THROUGHPUT_RATIO_RANGE: (f64, f64) = (0.3, 1.5);
/// At least this share of the declared movements has a SUMO vehicle on it.
pub const DRIVEN_MOVEMENT_SHARE: f64 = 0.5;

/// One randomized site: declared and measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RandomSiteStats {
    /// Site id.
    pub site: String,
    /// Legs declared.
    pub legs_declared: usize,
    /// Legs with at least one SUMO vehicle entering from them.
    pub legs_driven: usize,
    /// Movements declared.
    pub movements_declared: usize,
    /// Movements with at least one SUMO vehicle on them.
    pub movements_driven: usize,
    /// Declared demand, veh/h.
    pub demand_veh_per_h: f64,
    /// Distinct simulated vehicles sensed per hour of recording.
    pub throughput_veh_per_h: f64,
    /// `fixed_time` or `actuated`.
    pub control: String,
    /// Declared nominal cycle, s.
    pub cycle_declared_s: f64,
    /// Declared shortest and longest cycle, s (both the cycle for fixed time).
    pub cycle_range_declared_s: (f64, f64),
    /// Measured mean cycle, s (0 without a signal log).
    pub cycle_s: f64,
    /// Measured cycle CoV.
    pub cycle_cov: f64,
    /// Measured mean green split.
    pub mean_green_split: f64,
    /// Cycles measured.
    pub cycles: usize,
    /// Highest declared speed limit, km/h.
    pub speed_limit_max_kmh: f64,
    /// Median clean speed of moving vehicles (above 1 m/s), m/s.
    pub speed_p50_mps: f64,
    /// Highest clean vehicle speed, m/s.
    pub speed_max_mps: f64,
    /// Declared parameters missed, by name.
    pub misses: Vec<String>,
}

/// Measures a randomized site directory (recording, `truth.json`, `truth_tracks.parquet`).
pub fn measure(dir: &Path, recording: &Recording, truth: &SiteTruth) -> Result<RandomSiteStats, ImportError> {
    let decl = SiteDeclaration::read(dir)?;
    let clean = read_clean_tracks(dir)?;
    let hours = recording.time_span_s().map(|(a, b)| (b - a) / 3600.0).unwrap_or(0.0);
    let vehicles: BTreeSet<&str> =
        recording.tracks.iter().filter(|t| t.class.is_vehicle()).filter_map(|t| truth.track_ids.get(&t.id).map(String::as_str)).collect();
    let driven: Vec<&str> =
        truth.movements.iter().filter(|m| m.lanes.iter().any(|l| l.vehicles > 0)).map(|m| m.entry_leg.as_str()).collect();
    let mut speeds: Vec<f64> =
        clean.iter().filter(|t| t.class.is_vehicle()).flat_map(|t| t.samples.iter().filter_map(|s| s.speed_mps)).collect();
    speeds.sort_by(f64::total_cmp);
    let moving: Vec<f64> = speeds.iter().copied().filter(|&v| v > 1.0).collect();
    let cycles = signal_cycles(&recording.signals, &recording.signal_mapping);
    let (control, range) = match decl.control {
        ControlDecl::FixedTime { cycle_s } => ("fixed_time", (cycle_s, cycle_s)),
        ControlDecl::Actuated { cycle_min_s, cycle_max_s, .. } => ("actuated", (cycle_min_s, cycle_max_s)),
    };
    let mut stats = RandomSiteStats {
        site: decl.site_id.clone(),
        legs_declared: decl.legs.len(),
        legs_driven: driven.iter().collect::<BTreeSet<_>>().len(),
        movements_declared: decl.movements.len(),
        movements_driven: driven.len(),
        demand_veh_per_h: decl.demand_veh_per_h,
        throughput_veh_per_h: if hours > 0.0 { vehicles.len() as f64 / hours } else { 0.0 },
        control: control.into(),
        cycle_declared_s: decl.control.cycle_s(),
        cycle_range_declared_s: range,
        cycle_s: cycles.mean_s,
        cycle_cov: cycles.cov,
        mean_green_split: cycles.mean_green_split,
        cycles: cycles.cycles,
        speed_limit_max_kmh: decl.max_speed_limit_mps() * 3.6,
        speed_p50_mps: moving.get(moving.len() / 2).copied().unwrap_or(0.0),
        speed_max_mps: speeds.last().copied().unwrap_or(0.0),
        misses: Vec::new(),
    };
    stats.misses = misses(&stats, &decl).into_iter().map(String::from).collect();
    Ok(stats)
}

/// The declared parameters `stats` misses. Cycle figures are checked where the log gave a
/// cycle (a site may declare no signal log, or outages that leave none).
pub fn misses(stats: &RandomSiteStats, decl: &SiteDeclaration) -> Vec<&'static str> {
    let mut out = Vec::new();
    if stats.legs_driven != stats.legs_declared {
        out.push("legs");
    }
    if (stats.movements_driven as f64) < DRIVEN_MOVEMENT_SHARE * stats.movements_declared as f64 {
        out.push("movements");
    }
    let ratio = stats.throughput_veh_per_h / stats.demand_veh_per_h.max(1.0);
    if !(THROUGHPUT_RATIO_RANGE.0..=THROUGHPUT_RATIO_RANGE.1).contains(&ratio) {
        out.push("demand");
    }
    if stats.speed_max_mps > SPEED_FACTOR_CAP * decl.max_speed_limit_mps() + SPEED_MARGIN_MPS || stats.speed_p50_mps <= 0.0 {
        out.push("speed_limit");
    }
    if stats.cycles >= 1 {
        let ok = match decl.control {
            ControlDecl::FixedTime { cycle_s } => {
                (stats.cycle_s - cycle_s).abs() <= FIXED_CYCLE_TOLERANCE_S && stats.cycle_cov <= FIXED_COV_TOLERANCE
            }
            ControlDecl::Actuated { cycle_min_s, cycle_max_s, .. } => {
                stats.cycle_s >= cycle_min_s - ACTUATED_CYCLE_MARGIN_S && stats.cycle_s <= cycle_max_s + ACTUATED_CYCLE_MARGIN_S
            }
        };
        if !ok {
            out.push("cycle");
        }
    }
    out
}

/// The rows as Markdown.
pub fn to_markdown(rows: &[RandomSiteStats]) -> String {
    let mut out = String::from(
        "| site | legs (declared/driven) | movements (declared/driven) | demand (veh/h) | served (veh/h) | control | cycle declared (s) | cycle measured (s) | cycle CoV | cycles | mean green split | max limit (km/h) | speed p50 / max (m/s) | within declared |\n\
         | --- | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n",
    );
    for s in rows {
        let (lo, hi) = s.cycle_range_declared_s;
        let declared =
            if lo == hi { format!("{:.0}", s.cycle_declared_s) } else { format!("{:.0} ({lo:.0}–{hi:.0})", s.cycle_declared_s) };
        let verdict = if s.misses.is_empty() { "yes".to_string() } else { format!("no: {}", s.misses.join(", ")) };
        out.push_str(&format!(
            "| {} | {}/{} | {}/{} | {:.0} | {:.0} | {} | {} | {:.1} | {:.2} | {} | {:.1} % | {:.0} | {:.1} / {:.1} | {} |\n",
            s.site,
            s.legs_declared,
            s.legs_driven,
            s.movements_declared,
            s.movements_driven,
            s.demand_veh_per_h,
            s.throughput_veh_per_h,
            s.control,
            declared,
            s.cycle_s,
            s.cycle_cov,
            s.cycles,
            100.0 * s.mean_green_split,
            s.speed_limit_max_kmh,
            s.speed_p50_mps,
            s.speed_max_mps,
            verdict
        ));
    }
    out
}
