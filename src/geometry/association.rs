//! Signal-group ↔ movement association inferred from data: a movement belongs to the group
//! whose red holds its queue at the stop line (or, for a turn that yields, whose permissive
//! green it waits under) and whose green (or yellow) its vehicles cross the line under.

use super::path;
use super::stop_lines::{NEAR_LINE_M, StopEstimate};
use super::tracks::{Grouping, spread};
use super::{Movement, Turn, movements_conflict, paths_cross};
use crate::data::{CanonicalSignal, Recording};
use std::collections::BTreeSet;

/// How well `group` explains a movement: the share of the movement's evidence that agrees
/// with the group. Each line crossing is one piece (under green or yellow), and each queue head
/// held at the line two (the share of its stopped time under red, or under red or a permissive
/// green for a turn that `yields` to through traffic and waits for gaps at the line, and
/// whether a green onset released it), so a movement seen crossing twenty times and held once
/// is judged mostly by its crossings.
fn score(recording: &Recording, group: &str, passes: &[f64], held: &[(f64, f64)], yields: bool) -> f64 {
    let pieces = passes.len() + 2 * held.len();
    if pieces == 0 {
        return 0.0;
    }
    let crossed = passes.iter().filter(|&&t| recording.signal_at(group, t).lets_traffic_go()).count() as f64;
    let holding = |state: CanonicalSignal| state == CanonicalSignal::Red || (yields && state == CanonicalSignal::PermissiveGreen);
    let held_share: f64 = held.iter().map(|&(t0, t1)| share_of_time(recording, group, t0, t1, holding)).sum();
    // A held queue is released by its own group's green: the head moves off within a few
    // seconds of a green onset.
    let released = held.iter().filter(|&&(_, t1)| green_onset_near(recording, group, t1)).count() as f64;
    (crossed + held_share + released) / pieces as f64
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

/// Share of `[t0, t1]` during which `group` shows a state that `counts`, sampled every 0.5 s.
fn share_of_time(recording: &Recording, group: &str, t0: f64, t1: f64, counts: impl Fn(CanonicalSignal) -> bool) -> f64 {
    let n = (((t1 - t0) / 0.5).floor() as usize).max(1);
    let hits = (0..=n).filter(|k| counts(recording.signal_at(group, t0 + (t1 - t0) * *k as f64 / n as f64))).count();
    hits as f64 / (n + 1) as f64
}

/// Share of `[t0, t1]` during which `group` shows red.
fn red_share(recording: &Recording, group: &str, t0: f64, t1: f64) -> f64 {
    share_of_time(recording, group, t0, t1, |state| state == CanonicalSignal::Red)
}

/// Share of the logged time during which `group` lets traffic go (green or yellow), from its
/// first change to `end_s`, the last change of any group (its last state lasts until then, so
/// two groups of one timing cut at the same moment compare equal).
fn open_share(recording: &Recording, group: &str, end_s: f64) -> f64 {
    let Some(log) = recording.signals.iter().find(|l| l.group_id == group) else { return 0.0 };
    let Some(first) = log.changes.first() else { return 0.0 };
    let span_s = end_s - first.t_s;
    if span_s <= 0.0 {
        return 0.0;
    }
    let open_s: f64 = log
        .changes
        .iter()
        .enumerate()
        .filter(|(_, c)| recording.signal_mapping.canonical(group, &c.raw_state).lets_traffic_go())
        .map(|(i, c)| log.changes.get(i + 1).map_or(end_s, |next| next.t_s) - c.t_s)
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
    /// The groups' names.
    names: Vec<String>,
    /// Share of the logged time open.
    open: Vec<f64>,
    /// Tenths of the green changes that are protected.
    protected_tenths: Vec<i64>,
}

/// Open shares closer than this are one timing (the same seconds summed in different pieces
/// differ by rounding).
const SAME_OPEN: f64 = 0.005;

/// Keeps the candidates whose `key` is largest.
fn keep_max<K: Ord>(candidates: &mut Vec<usize>, key: impl Fn(usize) -> K) {
    if let Some(best) = candidates.iter().map(|&g| key(g)).max() {
        candidates.retain(|&g| key(g) == best);
    }
}

impl Priors {
    fn of(recording: &Recording, groups: &[&str]) -> Self {
        let end_s = recording.signals.iter().filter_map(|l| l.changes.last()).map(|c| c.t_s).fold(f64::NEG_INFINITY, f64::max);
        Priors {
            names: groups.iter().map(|g| g.to_string()).collect(),
            open: groups.iter().map(|g| open_share(recording, g, end_s)).collect(),
            protected_tenths: groups.iter().map(|g| (protected_share(recording, g) * 10.0).round() as i64).collect(),
        }
    }

    /// Of the groups a movement's evidence ties, the one the priors prefer, each applied to
    /// what the ones before left: a group not serving another approach; the kind of green that
    /// fits the movement's crossings best (`kind_fit`, per group); the shortest open time
    /// (within [`SAME_OPEN`]); a group serving this approach before a free one; a protected
    /// green (a permissive one where the approach yields). What is still tied goes to the
    /// higher score, then to the first group by name.
    fn choose(
        &self,
        tied: impl Iterator<Item = usize>,
        own: impl Fn(usize) -> Ownership,
        kind_fit: &[i64],
        permissive: bool,
        scores: &[f64],
    ) -> usize {
        let mut candidates: Vec<usize> = tied.collect();
        keep_max(&mut candidates, |g| own(g) != Ownership::OtherApproach);
        keep_max(&mut candidates, |g| kind_fit[g]);
        let shortest = candidates.iter().map(|&g| self.open[g]).fold(f64::INFINITY, f64::min);
        candidates.retain(|&g| self.open[g] <= shortest + SAME_OPEN);
        keep_max(&mut candidates, &own);
        keep_max(&mut candidates, |g| if permissive { -self.protected_tenths[g] } else { self.protected_tenths[g] });
        candidates
            .into_iter()
            .max_by(|&a, &b| scores[a].total_cmp(&scores[b]).then_with(|| self.names[b].cmp(&self.names[a])))
            .expect("a movement ties at least its best group")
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

/// A movement's scores, where they tell some groups apart (not where every group ties).
fn informative(sc: &Option<Vec<f64>>) -> Option<&Vec<f64>> {
    sc.as_ref().filter(|sc| tied(sc).count() < sc.len())
}

/// For each turn (left or right), whether a through movement of another approach whose path it
/// crosses was open at each of its crossings (every group that movement's evidence ties let
/// traffic go): the turn yielded there. `None` for other movements and for turns that never
/// crossed with such traffic open. Through movements are left out: a group holding a through
/// may be labelled permissive for its pedestrians.
fn yielding_crossings(
    recording: &Recording,
    groups: &[&str],
    movements: &[Movement],
    passes: &[Option<&[f64]>],
    scores: &[Option<Vec<f64>>],
) -> Vec<Option<Vec<bool>>> {
    // Each through movement's tied groups, where its scores tell some apart.
    let through_groups: Vec<Option<Vec<usize>>> = movements
        .iter()
        .zip(scores)
        .map(|(o, sc)| informative(sc).filter(|_| o.turn == Turn::Through).map(|sc| tied(sc).collect()))
        .collect();
    movements
        .iter()
        .zip(passes)
        .map(|(m, passes)| {
            let passes = passes.filter(|_| matches!(m.turn, Turn::Left | Turn::Right))?;
            let rivals: Vec<&Vec<usize>> = movements
                .iter()
                .zip(&through_groups)
                .filter(|(o, _)| o.entry_zone != m.entry_zone && paths_cross(&m.polyline, &o.polyline))
                .filter_map(|(_, tied_groups)| tied_groups.as_ref())
                .collect();
            let rival_open = |t: f64| rivals.iter().any(|r| r.iter().all(|&g| recording.signal_at(groups[g], t).lets_traffic_go()));
            let yields: Vec<bool> = passes.iter().map(|&t| rival_open(t)).collect();
            yields.contains(&true).then_some(yields)
        })
        .collect()
}

/// How well each group's kind of green fits a yielding turn's crossings, in tenths of them: a
/// permissive green where it yielded, a protected green where it crossed alone. A signal never
/// gives a protected green across open through traffic, and a turn's own arrow shows protected
/// while the through is held. Zero for every group where the movement does not yield.
fn green_kind_fit(recording: &Recording, groups: &[&str], passes: &[Option<&[f64]>], yields: &[Option<Vec<bool>>]) -> Vec<Vec<i64>> {
    passes
        .iter()
        .zip(yields)
        .map(|(passes, yields)| {
            let (Some(passes), Some(yields)) = (passes, yields) else { return vec![0; groups.len()] };
            groups
                .iter()
                .map(|g| {
                    let fitting = passes
                        .iter()
                        .zip(yields)
                        .filter(|&(&t, &yielding)| match recording.signal_at(g, t) {
                            CanonicalSignal::PermissiveGreen => yielding,
                            CanonicalSignal::ProtectedGreen => !yielding,
                            _ => false,
                        })
                        .count();
                    // `yields` holds one entry per crossing and at least one crossing.
                    (10.0 * fitting as f64 / yields.len() as f64).round() as i64
                })
                .collect()
        })
        .collect()
}

/// Entry zones whose green must be permissive: a movement of the zone conflicts with one of
/// another zone that outranks it and is green at the same time (their best groups overlap).
/// U-turns are left out: they yield to everything wherever they are allowed, under protected
/// and permissive greens alike. So are movements whose scores tie every group (no evidence of
/// when they are green).
fn permissive_zones<'m>(movements: &'m [Movement], scores: &[Option<Vec<f64>>]) -> BTreeSet<&'m str> {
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
/// Each movement scores every group from its own queue and crossings (a turn that yields to
/// through traffic, `yielding_crossings`, is scored again with its heads held under a
/// permissive green agreeing, as under red). Groups with identical timing tie, and so do
/// groups whose greens all contain the movement's crossings; ties are broken by priors, in
/// this order ([`Priors::choose`]): a signal head faces one approach (a group already holding
/// movements of another entry zone is avoided); a turn that crossed while a through movement
/// of another approach that it crosses was open takes the group whose green is permissive
/// where it yielded and protected where it crossed alone (`green_kind_fit`); of two groups
/// that both explain the crossings, the one open for less of the time explains them more
/// closely (crossings spread over a group's green are likelier under the shorter one); a group
/// holding this zone's movements is preferred to a free one; and an approach with a movement
/// that must yield to a conflicting movement green at the same time (`permissive_zones`) is
/// served by a permissive green, any other by a protected one. Movements are assigned the
/// most decided first: those the kind of green leaves fewest groups, then the best supported,
/// so that an approach's undecided movements follow its decided ones.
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
    // Line crossings and held heads per movement (None without a stop estimate).
    let evidence: Vec<Option<(Vec<f64>, Vec<(f64, f64)>)>> = movements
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
            Some((passes, held))
        })
        .collect();
    let score_one = |(passes, held): &(Vec<f64>, Vec<(f64, f64)>), yields: bool| -> Vec<f64> {
        groups.iter().map(|g| score(recording, g, passes, held, yields)).collect()
    };
    // Which turns yield is judged from the through movements' scores (every head held to red);
    // those turns are then scored again, their heads held under a permissive green agreeing.
    let mut scores: Vec<Option<Vec<f64>>> = evidence.iter().map(|e| e.as_ref().map(|e| score_one(e, false))).collect();
    let passes: Vec<Option<&[f64]>> = evidence.iter().map(|e| e.as_ref().map(|(passes, _)| passes.as_slice())).collect();
    let yields = yielding_crossings(recording, &groups, movements, &passes, &scores);
    for (i, e) in evidence.iter().enumerate() {
        if let (Some(e), Some(_)) = (e, &yields[i]) {
            scores[i] = Some(score_one(e, true));
        }
    }
    let kind_fit = green_kind_fit(recording, &groups, &passes, &yields);
    let yielding = permissive_zones(movements, &scores);
    // Most decided movements first: fewest tied groups left with the best kind of green, then
    // largest support.
    let undecided = |i: usize| {
        let tied_groups: Vec<usize> = scores[i].as_deref().map(|sc| tied(sc).collect()).unwrap_or_default();
        let best = tied_groups.iter().map(|&g| kind_fit[i][g]).max();
        tied_groups.iter().filter(|&&g| Some(kind_fit[i][g]) == best).count()
    };
    let mut order: Vec<usize> = (0..movements.len()).filter(|&i| scores[i].is_some()).collect();
    order.sort_by_cached_key(|&i| (undecided(i), std::cmp::Reverse(movements[i].support)));
    let mut owner: Vec<Option<String>> = vec![None; groups.len()];
    let mut out: Vec<Option<String>> = vec![None; movements.len()];
    for i in order {
        let sc = scores[i].as_ref().unwrap();
        let zone = &movements[i].entry_zone;
        let permissive = yielding.contains(zone.as_str());
        let own = |g: usize| match &owner[g] {
            Some(z) if z == zone => Ownership::ThisApproach,
            None => Ownership::Free,
            Some(_) => Ownership::OtherApproach,
        };
        let pick = priors.choose(tied(sc), own, &kind_fit[i], permissive, sc);
        if tracing::enabled!(tracing::Level::DEBUG) {
            let list: Vec<String> = groups.iter().zip(sc).enumerate().map(|(k, (g, v))| format!("{g}:{v:.2}/{}", kind_fit[i][k])).collect();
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
        let (a, b) = (score(&rec, "a", &passes, &held, false), score(&rec, "b", &passes, &held, false));
        assert!(a > b + TIE, "a {a:.2} b {b:.2}");
        // Held heads released by their group's green still decide where crossings are few.
        let held: Vec<(f64, f64)> = (0..4).map(|k| (100.0 * k as f64 + 42.0, 100.0 * k as f64 + 50.5)).collect();
        let (a, b) = (score(&rec, "a", &[55.0], &held, false), score(&rec, "b", &[55.0], &held, false));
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
        assert_eq!(score(&rec, "wide", &passes, &[], false), score(&rec, "narrow", &passes, &[], false));
        let (wide, narrow) = (open_share(&rec, "wide", 460.0), open_share(&rec, "narrow", 460.0));
        assert!((wide - 300.0 / 460.0).abs() < 1e-9 && (narrow - 215.0 / 443.0).abs() < 1e-9, "{wide} {narrow}");
        let priors = Priors::of(&rec, &["wide", "narrow"]);
        let equal = [1.0, 1.0];
        for permissive in [false, true] {
            assert_eq!(priors.choose(0..2, |_| Ownership::Free, &[0, 0], permissive, &equal), 1);
        }
        // The shorter green goes before the group that already serves this approach (at
        // r11-002 a turn's wider group would otherwise take the approach's through)...
        assert_eq!(priors.choose(0..2, |g| if g == 0 { Ownership::ThisApproach } else { Ownership::Free }, &[0, 0], false, &equal), 1);
        // ...but not before a group that serves another approach,
        assert_eq!(priors.choose(0..2, |g| if g == 1 { Ownership::OtherApproach } else { Ownership::Free }, &[0, 0], false, &equal), 0);
        // and a kind of green that fits the crossings goes first.
        assert_eq!(priors.choose(0..2, |_| Ownership::Free, &[10, 5], false, &equal), 0);
    }

    #[test]
    fn a_green_still_open_at_the_logs_end_counts_until_its_last_change() {
        // As at r11-010 cut at 15 minutes: `lead` and `perm` open together at 40 s, and `lead`
        // changes from protected to permissive 17 s later, the log's last change. `perm`'s
        // last change is earlier (40 s), and its green must still count until 57 s.
        let log = |id: &str, changes: &[(f64, &str)]| SignalLog {
            group_id: id.into(),
            changes: changes.iter().map(|&(t_s, raw)| SignalChange { t_s, raw_state: raw.into() }).collect(),
        };
        let rec = Recording {
            site_id: "x".into(),
            tracks: Vec::new(),
            signals: vec![log("lead", &[(0.0, "r"), (40.0, "G"), (57.0, "g")]), log("perm", &[(0.0, "r"), (40.0, "g")])],
            signal_mapping: SignalMapping::sumo_letters(),
        };
        let priors = Priors::of(&rec, &["lead", "perm"]);
        for open in &priors.open {
            assert!((open - 17.0 / 57.0).abs() < 1e-12, "{:?}", priors.open);
        }
    }

    /// A movement for the kind-of-green tests: a straight path from `a` to `b`.
    fn movement(id: &str, entry: &str, turn: Turn, a: [f64; 2], b: [f64; 2]) -> Movement {
        Movement { id: id.into(), entry_zone: entry.into(), exit_zone: format!("{id}.out"), turn, polyline: vec![a, b], support: 10 }
    }

    #[test]
    fn a_turn_takes_the_group_whose_green_is_protected_where_it_crossed_alone_and_permissive_where_it_yielded() {
        // As at r11-010 and r11-002, over five 100-s cycles: the opposing through's group `thru`
        // is green 50–90 s; `lead` gives the turn a protected green 40–50 s and a permissive
        // one 50–90 s; `perm` is permissive 40–90 s (the same open time); `cross` serves the
        // cross street, 0–35 s. A turn that crossed at 45 s (alone) and at 60 s (across the open
        // through) fits `lead` at both, `perm` only at 60 s, and `thru` (protected across open
        // traffic) at neither.
        let log = |id: &str, changes: &[(f64, &str)]| SignalLog {
            group_id: id.into(),
            changes: (0..5)
                .flat_map(|k| changes.iter().map(move |&(t, raw)| SignalChange { t_s: 100.0 * k as f64 + t, raw_state: raw.into() }))
                .collect(),
        };
        let rec = Recording {
            site_id: "x".into(),
            tracks: Vec::new(),
            signals: vec![
                log("thru", &[(50.0, "G"), (90.0, "r")]),
                log("lead", &[(40.0, "G"), (50.0, "g"), (90.0, "r")]),
                log("perm", &[(40.0, "g"), (90.0, "r")]),
                log("cross", &[(0.0, "G"), (35.0, "r")]),
            ],
            signal_mapping: SignalMapping::sumo_letters(),
        };
        let groups = ["thru", "lead", "perm", "cross"];
        let movements = [
            movement("S-N", "S", Turn::Through, [0.0, -50.0], [0.0, 50.0]),
            movement("N-W", "N", Turn::Left, [5.0, 50.0], [-50.0, -5.0]),
            movement("W-E", "W", Turn::Through, [-50.0, 20.0], [50.0, 20.0]),
        ];
        let scored = |passes: &[Option<&[f64]>]| -> Vec<Option<Vec<f64>>> {
            passes.iter().map(|p| p.map(|p| groups.iter().map(|g| score(&rec, g, p, &[], false)).collect())).collect()
        };
        // The cross street's through also crosses while `thru` is green (it would yield, were
        // throughs judged).
        let through_passes: Vec<f64> = (0..5).map(|k| 100.0 * k as f64 + 60.0).collect();
        let passes: [Option<&[f64]>; 3] = [Some(&through_passes), Some(&[45.0, 160.0, 245.0, 360.0]), Some(&[60.0, 160.0])];
        let scores = scored(&passes);
        let yields = yielding_crossings(&rec, &groups, &movements, &passes, &scores);
        assert_eq!(yields, vec![None, Some(vec![false, true, false, true]), None]);
        let fit = green_kind_fit(&rec, &groups, &passes, &yields);
        assert_eq!(fit[1], vec![0, 10, 5, 0], "the turn");
        // Through movements are not judged by their kind of green: a through group may be
        // labelled permissive for its pedestrians.
        assert_eq!(fit[0], vec![0; 4]);
        assert_eq!(fit[2], vec![0; 4]);
        // A turn that never crossed with through traffic open is not judged either.
        let alone: [Option<&[f64]>; 3] = [Some(&through_passes), Some(&[45.0, 145.0]), Some(&[10.0, 110.0])];
        assert_eq!(yielding_crossings(&rec, &groups, &movements, &alone, &scored(&alone))[1], None);
        // A yielding turn's head held under its own permissive green agrees with that group;
        // any other movement's does not.
        let held = [(60.0, 70.0)];
        assert_eq!(score(&rec, "perm", &[], &held, true), 0.5);
        assert_eq!(score(&rec, "perm", &[], &held, false), 0.0);
    }
}
