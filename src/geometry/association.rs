//! Signal-group ↔ movement association inferred from data: a movement belongs to the group
//! whose red holds its queue at the stop line and whose green (or yellow) its vehicles cross the
//! line under.

use super::path;
use super::stop_lines::{NEAR_LINE_M, StopEstimate};
use super::tracks::{Grouping, spread};
use super::{Movement, Turn, movements_conflict};
use crate::data::{CanonicalSignal, Recording};
use std::collections::BTreeSet;

/// How well `group` explains a movement: the share of the movement's evidence that agrees
/// with the group. Each line crossing is one piece (under green or yellow), and each queue head
/// held at the line two (the share of its stopped time under red, and whether a green onset
/// released it), so a movement seen crossing twenty times and held once is judged mostly by
/// its crossings.
fn score(recording: &Recording, group: &str, passes: &[f64], held: &[(f64, f64)]) -> f64 {
    let pieces = passes.len() + 2 * held.len();
    if pieces == 0 {
        return 0.0;
    }
    let crossed = passes.iter().filter(|&&t| recording.signal_at(group, t).lets_traffic_go()).count() as f64;
    let red_held: f64 = held.iter().map(|&(t0, t1)| red_share(recording, group, t0, t1)).sum();
    // A held queue is released by its own group's green: the head moves off within a few
    // seconds of a green onset.
    let released = held.iter().filter(|&&(_, t1)| green_onset_near(recording, group, t1)).count() as f64;
    (crossed + red_held + released) / pieces as f64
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

/// Share of the logged time during which `group` lets traffic go (green or yellow), from its
/// first change to its last.
fn open_share(recording: &Recording, group: &str) -> f64 {
    let Some(log) = recording.signals.iter().find(|l| l.group_id == group) else { return 0.0 };
    let (Some(first), Some(last)) = (log.changes.first(), log.changes.last()) else { return 0.0 };
    let span_s = last.t_s - first.t_s;
    if span_s <= 0.0 {
        return 0.0;
    }
    let open_s: f64 = log
        .changes
        .windows(2)
        .filter(|w| recording.signal_mapping.canonical(group, &w[0].raw_state).lets_traffic_go())
        .map(|w| w[1].t_s - w[0].t_s)
        .sum();
    open_s / span_s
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

/// Which approach a group already serves, in increasing preference for a movement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Ownership {
    OtherApproach,
    Free,
    ThisApproach,
}

/// Each group's tie-break priors, computed once per recording.
struct Priors {
    /// Percent of the logged time open, so that groups of one timing compare equal.
    open_pct: Vec<i64>,
    /// Tenths of the green changes that are protected.
    protected_tenths: Vec<i64>,
}

impl Priors {
    fn of(recording: &Recording, groups: &[&str]) -> Self {
        Priors {
            open_pct: groups.iter().map(|g| (open_share(recording, g) * 100.0).round() as i64).collect(),
            protected_tenths: groups.iter().map(|g| (protected_share(recording, g) * 10.0).round() as i64).collect(),
        }
    }

    /// Group `g`'s rank among tied groups (higher is preferred): approach ownership first, then
    /// the shorter open time, then a protected green (a permissive one where the approach yields).
    fn rank(&self, g: usize, own: Ownership, permissive: bool) -> (Ownership, i64, i64) {
        let prot = if permissive { -self.protected_tenths[g] } else { self.protected_tenths[g] };
        (own, -self.open_pct[g], prot)
    }
}

/// Scores (shares of a movement's evidence, 0 to 1) closer than this to a movement's best are
/// ties: groups the data cannot tell apart.
const TIE: f64 = 0.02;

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
/// timing tie, and so do groups whose greens all contain the movement's crossings; ties are
/// broken by three priors: a signal head faces one approach (a group already holding movements
/// of another entry zone is avoided, one holding this zone's is preferred); of two groups that
/// both explain the crossings, the one open for less of the time explains them more closely
/// (crossings spread over a group's green are likelier under the shorter one); and an approach
/// with a movement that must yield to a conflicting movement green at the same time
/// (`permissive_zones`) is served by a permissive green, any other by a protected one.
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
    let priors = Priors::of(recording, &groups);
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
                        Some(z) if z == zone => Ownership::ThisApproach,
                        None => Ownership::Free,
                        Some(_) => Ownership::OtherApproach,
                    };
                    priors.rank(g, own, permissive)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{SignalChange, SignalLog, SignalMapping};

    /// Two groups over five 100-s cycles: `a` green 0–40 s of each cycle, `b` green 50–90 s.
    fn two_phase() -> Recording {
        let log = |id: &str, green_from_s: f64| SignalLog {
            group_id: id.into(),
            changes: (0..5)
                .flat_map(|k| {
                    let c = 100.0 * k as f64 + green_from_s;
                    [(c, "G"), (c + 40.0, "r")]
                })
                .map(|(t_s, s)| SignalChange { t_s, raw_state: s.into() })
                .collect(),
        };
        Recording {
            site_id: "x".into(),
            tracks: Vec::new(),
            signals: vec![log("a", 0.0), log("b", 50.0)],
            signal_mapping: SignalMapping::sumo_letters(),
        }
    }

    #[test]
    fn a_movement_is_judged_by_all_its_evidence_not_by_one_held_head() {
        // As at r11-002: ten crossings, all under `a`'s green, and one head that stood under
        // `b`'s red (a turn waiting in `a`'s green behind something else).
        let rec = two_phase();
        let passes: Vec<f64> = (0..10).map(|k| 100.0 * (k / 2) as f64 + 5.0 + 10.0 * (k % 2) as f64).collect();
        let held = [(20.0, 30.0)];
        let (a, b) = (score(&rec, "a", &passes, &held), score(&rec, "b", &passes, &held));
        assert!(a > b + TIE, "a {a:.2} b {b:.2}");
        // Held heads released by their group's green still decide where crossings are few.
        let held: Vec<(f64, f64)> = (0..4).map(|k| (100.0 * k as f64 + 42.0, 100.0 * k as f64 + 50.5)).collect();
        let (a, b) = (score(&rec, "a", &[55.0], &held), score(&rec, "b", &[55.0], &held));
        assert!(b > a + TIE, "a {a:.2} b {b:.2}");
    }

    #[test]
    fn crossings_inside_two_greens_tie_and_the_shorter_green_is_open_less() {
        // As at r11-010: `wide` opens 17 s before `narrow` and both close together; a movement
        // crossing only while both are green scores them alike, and the tie-break prefers the
        // group open for less of the time (the second prior).
        let log = |id: &str, green_from_s: f64| SignalLog {
            group_id: id.into(),
            changes: (0..5)
                .flat_map(|k| {
                    let c = 100.0 * k as f64;
                    [(c + green_from_s, "G"), (c + 60.0, "r")]
                })
                .map(|(t_s, s)| SignalChange { t_s, raw_state: s.into() })
                .collect(),
        };
        let rec = Recording {
            site_id: "x".into(),
            tracks: Vec::new(),
            signals: vec![log("wide", 0.0), log("narrow", 17.0)],
            signal_mapping: SignalMapping::sumo_letters(),
        };
        let passes: Vec<f64> = (0..4).map(|k| 100.0 * k as f64 + 30.0).collect();
        assert_eq!(score(&rec, "wide", &passes, &[]), score(&rec, "narrow", &passes, &[]));
        let (wide, narrow) = (open_share(&rec, "wide"), open_share(&rec, "narrow"));
        assert!((wide - 300.0 / 460.0).abs() < 1e-9 && (narrow - 215.0 / 443.0).abs() < 1e-9, "{wide} {narrow}");
        let priors = Priors::of(&rec, &["wide", "narrow"]);
        for permissive in [false, true] {
            assert!(priors.rank(1, Ownership::Free, permissive) > priors.rank(0, Ownership::Free, permissive));
        }
        // A group already serving this approach still goes first.
        assert!(priors.rank(0, Ownership::ThisApproach, false) > priors.rank(1, Ownership::Free, false));
    }
}
