//! Signal-group ↔ movement association inferred from data: a movement belongs to the group
//! whose red holds its queue at the stop line and whose green (or yellow) its vehicles cross the
//! line under.

use super::induce::{Grouping, spread};
use super::path;
use super::stop_lines::StopEstimate;
use super::Movement;
use crate::data::{CanonicalSignal, Recording};

/// Heads within this distance of a movement's stop line count as held by it, metres.
const NEAR_LINE_M: f64 = 3.0;

/// How well `group` explains a movement: the share of line crossings under green or yellow
/// plus the mean share of its queue heads' stopped time under red.
fn score(recording: &Recording, group: &str, passes: &[f64], held: &[(f64, f64)]) -> f64 {
    let ok = passes
        .iter()
        .filter(|&&t| {
            matches!(
                recording.signal_at(group, t),
                CanonicalSignal::ProtectedGreen | CanonicalSignal::PermissiveGreen | CanonicalSignal::Yellow
            )
        })
        .count();
    let pass = if passes.is_empty() { 0.0 } else { ok as f64 / passes.len() as f64 };
    let hold = if held.is_empty() {
        0.0
    } else {
        held.iter().map(|&(t0, t1)| red_share(recording, group, t0, t1)).sum::<f64>() / held.len() as f64
    };
    pass + hold
}

/// Share of `[t0, t1]` during which `group` shows red, sampled every 0.5 s.
fn red_share(recording: &Recording, group: &str, t0: f64, t1: f64) -> f64 {
    let n = (((t1 - t0) / 0.5).floor() as usize).max(1);
    let red = (0..=n)
        .filter(|k| {
            let t = t0 + (t1 - t0) * *k as f64 / n as f64;
            recording.signal_at(group, t) == CanonicalSignal::Red
        })
        .count();
    red as f64 / (n + 1) as f64
}

/// Infers each movement's signal group (`None` without a stop estimate or without signals) and
/// refines each stop estimate to the queue heads that its group's red held.
pub fn associate(
    recording: &Recording,
    grouping: &Grouping,
    movements: &[Movement],
    members: &[Vec<usize>],
    stops: &mut [Option<StopEstimate>],
) -> Vec<Option<String>> {
    let groups: Vec<&str> = recording.signals.iter().map(|l| l.group_id.as_str()).collect();
    movements
        .iter()
        .zip(members)
        .zip(stops.iter_mut())
        .map(|((m, idx), stop)| {
            let stop = stop.as_mut()?;
            if groups.is_empty() {
                return None;
            }
            let cum = path::cumulative(&m.polyline);
            let passes: Vec<f64> = spread(idx, 80)
                .iter()
                .filter_map(|&i| {
                    let p = &grouping.prepared[i];
                    let mut prev: Option<(f64, f64)> = None;
                    for (k, q) in p.pts.iter().enumerate() {
                        let (s, _, d) = path::project(&m.polyline, &cum, *q);
                        if d < 4.0 && s >= stop.s {
                            return Some(match prev {
                                Some((s0, t0)) if s > s0 => t0 + (p.t[k] - t0) * (stop.s - s0) / (s - s0),
                                _ => p.t[k],
                            });
                        }
                        prev = Some((s, p.t[k]));
                    }
                    None
                })
                .collect();
            let held: Vec<(f64, f64)> = stop
                .heads
                .iter()
                .filter(|h| (h.s - stop.s).abs() <= NEAR_LINE_M)
                .map(|h| (h.t0, h.t1))
                .collect();
            let best = groups
                .iter()
                .map(|g| (score(recording, g, &passes, &held), *g))
                .max_by(|a, b| a.0.total_cmp(&b.0).then_with(|| b.1.cmp(a.1)))?;
            let group = best.1.to_string();
            let mut red_held: Vec<f64> = stop
                .heads
                .iter()
                .filter(|h| (h.s - stop.s).abs() <= 6.0 && red_share(recording, &group, h.t0, h.t1) >= 0.5)
                .map(|h| h.s)
                .collect();
            if !red_held.is_empty() {
                red_held.sort_by(f64::total_cmp);
                stop.s = red_held[red_held.len() / 2];
            }
            Some(group)
        })
        .collect()
}
