//! `phaseshift geometry curve`: how much data geometry needs. For each site, movements are
//! grouped over the whole recording with the zones induced from its geometry-building interval;
//! for k tracks per movement (the first k in time) the representative path is rebuilt from those
//! k tracks alone and its lateral error measured against the truth path. Recall is the share of
//! truth movements that reach k complete tracks inside the geometry-building interval, and the
//! equivalent minutes are how long the recording must run until the median movement, and every
//! movement, has k complete tracks.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::geometry_check::{self as check, geometry_interval, lateral_errors, match_cost, site_dirs, truth_path};
use crate::benchmark::truth::SiteTruth;
use crate::data::{ImportError, Recording, store};
use crate::geometry::induce::{self, InduceConfig, SmoothedTrack};
use crate::geometry::path::P;
use crate::util::quantile;

/// Tracks per movement that the curve samples.
pub const TRACKS_PER_MOVEMENT: [usize; 5] = [1, 2, 5, 10, 20];

/// One (site, k) row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    /// Site id.
    pub site: String,
    /// Tracks per movement.
    pub tracks_per_movement: usize,
    /// Movements whose polyline was built from k tracks (those with at least k over the
    /// whole recording).
    pub movements_built: usize,
    /// Truth movements.
    pub movements_truth: usize,
    /// Median lateral error of those polylines, metres.
    pub lateral_error_median_m: f64,
    /// p95 lateral error, metres.
    pub lateral_error_p95_m: f64,
    /// Share of truth movements with at least k complete tracks in the geometry interval.
    pub recall_geometry_interval: f64,
    /// Minutes of recording until the median truth movement has k complete tracks.
    pub minutes_median_movement: Option<f64>,
    /// Minutes until every truth movement has k (`None`: not within the recording).
    pub minutes_all_movements: Option<f64>,
    /// Length of the geometry interval, minutes.
    pub geometry_interval_minutes: f64,
}

/// The curve for every site under `dir`.
pub fn curve_dir(dir: &Path, cfg: &InduceConfig) -> Result<Vec<CurveRow>, ImportError> {
    let mut rows = Vec::new();
    for d in site_dirs(dir)? {
        let recording = store::read_dir(&d)?;
        let truth = SiteTruth::read(&d)?;
        rows.extend(curve_site(&recording, &truth, cfg));
    }
    Ok(rows)
}

/// The curve of one site.
pub fn curve_site(recording: &Recording, truth: &SiteTruth, cfg: &InduceConfig) -> Vec<CurveRow> {
    let part = geometry_interval(recording);
    let (g0, g1) = part.time_span_s().unwrap_or((0.0, 0.0));
    let zones = induce::group(&part, cfg).zones;
    let all_cfg = InduceConfig { zones: Some(zones), ..cfg.clone() };
    let grouping = induce::group(recording, &all_cfg);
    let t_start = recording.time_span_s().map(|s| s.0).unwrap_or(0.0);
    let fov = &truth.field_of_view;
    let paths: Vec<Vec<P>> = truth.movements.iter().map(|m| truth_path(m, fov)).collect();
    // Match each group (by its full-support path) to a truth movement, one to one.
    let mut candidates = Vec::new();
    let groups: Vec<Vec<&SmoothedTrack>> =
        grouping.groups.values().map(|idx| idx.iter().map(|&i| &grouping.prepared[i]).collect()).collect();
    for (gi, tracks) in groups.iter().enumerate() {
        if let Some(poly) = induce::representative(tracks, cfg) {
            for (t, p) in paths.iter().enumerate() {
                let c = match_cost(&poly, p, fov);
                if c < check::MATCH_MAX_M {
                    candidates.push((c, gi, t));
                }
            }
        }
    }
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut of_truth: Vec<Option<usize>> = vec![None; paths.len()];
    let mut used = vec![false; groups.len()];
    for (_, gi, t) in candidates {
        if !used[gi] && of_truth[t].is_none() {
            used[gi] = true;
            of_truth[t] = Some(gi);
        }
    }
    let minutes_until = |k: usize| -> Vec<Option<f64>> {
        of_truth.iter().map(|g| g.and_then(|gi| groups[gi].get(k - 1).map(|p| (p.t.last().unwrap() - t_start) / 60.0))).collect()
    };
    TRACKS_PER_MOVEMENT
        .iter()
        .map(|&k| {
            let mut errors = Vec::new();
            let mut built = 0;
            for (t, g) in of_truth.iter().enumerate() {
                let Some(gi) = *g else { continue };
                if groups[gi].len() < k {
                    continue;
                }
                if let Some(poly) = induce::representative(&groups[gi][..k], cfg) {
                    built += 1;
                    errors.extend(lateral_errors(&poly, &paths[t], fov));
                }
            }
            let in_interval = of_truth
                .iter()
                .filter(|g| g.is_some_and(|gi| groups[gi].iter().filter(|p| p.t[0] >= g0 && *p.t.last().unwrap() <= g1).count() >= k))
                .count();
            let mins = minutes_until(k);
            let mut known: Vec<f64> = mins.iter().flatten().copied().collect();
            known.sort_by(f64::total_cmp);
            let n = paths.len();
            let median = if known.len() * 2 >= n && n > 0 { Some(known[(n - 1) / 2]) } else { None };
            let all = if mins.iter().all(Option::is_some) && n > 0 { known.last().copied() } else { None };
            CurveRow {
                site: truth.site_id.clone(),
                tracks_per_movement: k,
                movements_built: built,
                movements_truth: n,
                lateral_error_median_m: quantile(&errors, 0.5),
                lateral_error_p95_m: quantile(&errors, 0.95),
                recall_geometry_interval: if n > 0 { in_interval as f64 / n as f64 } else { 0.0 },
                minutes_median_movement: median,
                minutes_all_movements: all,
                geometry_interval_minutes: (g1 - g0) / 60.0,
            }
        })
        .collect()
}

/// The curve as a Markdown table.
pub fn to_markdown(rows: &[CurveRow]) -> String {
    let mut out = String::from(
        "| site | tracks / movement | movements built / truth | lateral median (m) | lateral p95 (m) | recall in geometry interval | minutes (median movement) | minutes (all movements) |\n\
         | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    let mins = |m: Option<f64>| m.map(|v| format!("{v:.1}")).unwrap_or_else(|| "not reached".into());
    for r in rows {
        out.push_str(&format!(
            "| {} | {} | {} / {} | {:.2} | {:.2} | {:.0} % (of {:.1} min) | {} | {} |\n",
            r.site,
            r.tracks_per_movement,
            r.movements_built,
            r.movements_truth,
            r.lateral_error_median_m,
            r.lateral_error_p95_m,
            100.0 * r.recall_geometry_interval,
            r.geometry_interval_minutes,
            mins(r.minutes_median_movement),
            mins(r.minutes_all_movements),
        ));
    }
    out
}
