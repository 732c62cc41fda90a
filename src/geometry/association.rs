//! Signal-group ↔ movement association inferred from data: a movement belongs to the group
//! whose red holds its queue at the stop line and whose green (or yellow) its vehicles cross the
//! line under.

use super::path;
use super::stop_lines::{NEAR_LINE_M, StopEstimate};
use super::tracks::{Grouping, spread};
use super::{Movement, Turn, movements_conflict};
use crate::data::{CanonicalSignal, Recording};
use std::collections::BTreeSet;

/// How well `group` explains a movement: the share of line crossings under green or yellow
/// plus the mean share of its queue heads' stopped time under red, plus the share of heads
/// released by a green onset.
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
    // A held queue is released by its own group's green: the head moves off within a few
    // seconds of a green onset.
    let release = if held.is_empty() {
        0.0
    } else {
        held.iter().filter(|&&(_, t1)| green_onset_near(recording, group, t1)).count() as f64 / held.len() as f64
    };
    pass + hold + release
}

/// Whether `group` turned green in `[t - 6 s, t + 1 s]`.
fn green_onset_near(recording: &Recording, group: &str, t: f64) -> bool {
    let Some(log) = recording.signals.iter().find(|l| l.group_id == group) else { return false };
    let mapping = &recording.signal_mapping;
    let lo = log.changes.partition_point(|c| c.t_s < t - 6.0);
    (lo..log.changes.len()).take_while(|&i| log.changes[i].t_s <= t + 1.0).any(|i| {
        let now = mapping.canonical(group, &log.changes[i].raw_state).is_green();
        let before = i > 0 && mapping.canonical(group, &log.changes[i - 1].raw_state).is_green();
        now && !before
    })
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

/// Share of `group`'s green changes that are protected greens.
fn protected_share(recording: &Recording, group: &str) -> f64 {
    let Some(log) = recording.signals.iter().find(|l| l.group_id == group) else { return 0.0 };
    let states: Vec<CanonicalSignal> = log.changes.iter().map(|c| recording.signal_mapping.canonical(group, &c.raw_state)).collect();
    let greens = states.iter().filter(|s| s.is_green()).count();
    if greens == 0 {
        return 0.0;
    }
    states.iter().filter(|s| **s == CanonicalSignal::ProtectedGreen).count() as f64 / greens as f64
}

/// Scores closer than this to a movement's best are ties: groups the data cannot tell apart.
const TIE: f64 = 0.05;

/// The groups a movement's scores cannot tell apart from its best.
fn tied(scores: &[f64]) -> impl Iterator<Item = usize> + '_ {
    let best = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (0..scores.len()).filter(move |&g| scores[g] >= best - TIE)
}

/// Entry zones whose green must be permissive: a movement of the zone conflicts with one of
/// another zone that outranks it and is green at the same time (their best groups overlap).
/// U-turns are left out: they yield to everything wherever they are allowed, under protected
/// and permissive greens alike. So are movements whose scores tie every group (no evidence of
/// when they are green).
fn permissive_zones<'m>(movements: &'m [Movement], scores: &[Option<Vec<f64>>]) -> BTreeSet<&'m str> {
    fn informative(sc: &Option<Vec<f64>>) -> Option<&Vec<f64>> {
        sc.as_ref().filter(|sc| tied(sc).count() < sc.len())
    }
    let mut out = BTreeSet::new();
    for (i, m) in movements.iter().enumerate() {
        let Some(mine) = informative(&scores[i]) else { continue };
        if m.turn == Turn::UTurn {
            continue;
        }
        let my_groups: Vec<usize> = tied(mine).collect();
        let yields = movements.iter().zip(scores).any(|(o, theirs)| {
            let Some(theirs) = informative(theirs) else { return false };
            o.turn.priority() > m.turn.priority()
                && tied(theirs).any(|g| my_groups.contains(&g))
                && movements_conflict((&m.entry_zone, &m.exit_zone, &m.polyline), (&o.entry_zone, &o.exit_zone, &o.polyline))
        });
        if yields {
            out.insert(m.entry_zone.as_str());
        }
    }
    out
}

/// Infers each movement's signal group (`None` without a stop estimate or without signals) and
/// refines each stop estimate to the queue heads that its group's red held.
///
/// Each movement scores every group from its own queue and crossings. Groups with identical
/// timing tie; ties are broken by two priors: a signal head faces one approach (a group already
/// holding movements of another entry zone is avoided, one holding this zone's is preferred),
/// and an approach with a movement that must yield to a conflicting movement green at the same
/// time (`permissive_zones`) is served by a permissive green, any other by a protected one.
pub fn associate(
    recording: &Recording,
    grouping: &Grouping,
    movements: &[Movement],
    members: &[Vec<usize>],
    stops: &mut [Option<StopEstimate>],
) -> Vec<Option<String>> {
    let groups: Vec<&str> = recording.signals.iter().map(|l| l.group_id.as_str()).collect();
    if groups.is_empty() {
        return vec![None; movements.len()];
    }
    let protected: Vec<f64> = groups.iter().map(|g| protected_share(recording, g)).collect();
    // Scores per movement (None without a stop estimate).
    let scores: Vec<Option<Vec<f64>>> = movements
        .iter()
        .zip(members)
        .zip(stops.iter())
        .map(|((m, idx), stop)| {
            let stop = stop.as_ref()?;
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
            let held: Vec<(f64, f64)> = stop.heads.iter().filter(|h| (h.s - stop.s).abs() <= NEAR_LINE_M).map(|h| (h.t0, h.t1)).collect();
            Some(groups.iter().map(|g| score(recording, g, &passes, &held)).collect())
        })
        .collect();
    let yielding = permissive_zones(movements, &scores);
    // Most decisive movements first (largest support).
    let mut order: Vec<usize> = (0..movements.len()).filter(|&i| scores[i].is_some()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(movements[i].support));
    let mut owner: Vec<Option<String>> = vec![None; groups.len()];
    let mut out: Vec<Option<String>> = vec![None; movements.len()];
    for i in order {
        let sc = scores[i].as_ref().unwrap();
        let zone = &movements[i].entry_zone;
        let permissive = yielding.contains(zone.as_str());
        let pick = tied(sc)
            .max_by(|&a, &b| {
                let rank = |g: usize| {
                    let own = match &owner[g] {
                        Some(z) if z == zone => 2,
                        None => 1,
                        Some(_) => 0,
                    };
                    let share = (protected[g] * 10.0).round() as i64;
                    let prot = if permissive { -share } else { share };
                    (own, prot)
                };
                rank(a).cmp(&rank(b)).then_with(|| sc[a].total_cmp(&sc[b])).then_with(|| groups[b].cmp(groups[a]))
            })
            .unwrap();
        if tracing::enabled!(tracing::Level::DEBUG) {
            let list: Vec<String> = groups.iter().zip(sc).map(|(g, v)| format!("{g}:{v:.2}")).collect();
            tracing::debug!("association {} ({zone}) -> {} | {}", movements[i].id, groups[pick], list.join(" "));
        }
        owner[pick].get_or_insert_with(|| zone.clone());
        out[i] = Some(groups[pick].to_string());
    }
    for (i, stop) in stops.iter_mut().enumerate() {
        let (Some(stop), Some(group)) = (stop.as_mut(), out[i].as_deref()) else { continue };
        let mut red_held: Vec<f64> = stop
            .heads
            .iter()
            .filter(|h| (h.s - stop.s).abs() <= 6.0 && red_share(recording, group, h.t0, h.t1) >= 0.5)
            .map(|h| h.s)
            .collect();
        if !red_held.is_empty() {
            red_held.sort_by(f64::total_cmp);
            stop.s = red_held[red_held.len() / 2];
        }
    }
    out
}
