//! The signal program: each stage's link states, the per-cycle durations and the `tlLogic` SUMO and netconvert read.

use std::fmt::Write as _;

use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::BenchError;
use super::net::{LinkKind, Net};
use crate::benchmark::sites::{Release, SiteSpec};
use crate::benchmark::truth::Turn;
use crate::data::{SignalChange, SignalLog};

fn turn_rank(t: Turn) -> u8 {
    match t {
        Turn::Through => 3,
        Turn::Right => 2,
        Turn::Left => 1,
        Turn::UTurn => 0,
    }
}

/// The link states ('G', 'g', 'r') of every stage; protected links that conflict with a green
/// crossing or a higher-ranked protected link become permissive.
pub(super) fn stage_states(spec: &SiteSpec, net: &Net) -> Result<Vec<Vec<u8>>, BenchError> {
    let n = net.links.len();
    let mut out = Vec::new();
    for stage in &spec.stages {
        let mut state = vec![b'r'; n];
        for (&i, link) in &net.links {
            match link {
                LinkKind::Vehicle { entry, exit, .. } => {
                    if let Some(m) = stage.movements.iter().find(|m| m.0 == entry && m.1 == exit) {
                        state[i] = if m.2 == Release::Protected { b'G' } else { b'g' };
                    }
                }
                LinkKind::Crossing { leg } => {
                    if stage.crossings.contains(&leg.as_str()) {
                        state[i] = b'G';
                    }
                }
            }
        }
        let mut result = state.clone();
        for (&i, link) in &net.links {
            let LinkKind::Vehicle { turn, .. } = link else { continue };
            if state[i] != b'G' {
                continue;
            }
            let yields = (0..n).any(|j| {
                j != i
                    && net.foes[i][j]
                    && state[j] != b'r'
                    && match &net.links[&j] {
                        LinkKind::Crossing { .. } => true,
                        LinkKind::Vehicle { turn: tj, .. } => {
                            state[j] == b'G' && (turn_rank(*tj) > turn_rank(*turn) || (turn_rank(*tj) == turn_rank(*turn) && j < i))
                        }
                    }
            });
            if yields {
                result[i] = b'g';
            }
        }
        out.push(result);
    }
    // every movement with demand must be served by some link
    for &(a, b, _) in &spec.demand {
        let served = net.links.values().any(|l| matches!(l, LinkKind::Vehicle { entry, exit, .. } if entry == a && exit == b));
        if !served {
            return Err(BenchError::Network {
                site: spec.id.to_string(),
                message: format!("movement {a}-{b} has demand but no connection"),
            });
        }
    }
    Ok(out)
}

/// One phase: duration (s) and state.
type Phase = (f64, Vec<u8>);

/// Seconds of pedestrian clearance at the end of a stage's green (crossings red, vehicles on).
const PED_CLEARANCE_S: f64 = 6.0;
/// Shortest stage green, s.
pub(super) const MIN_GREEN_S: f64 = 5.0;

/// Draws the per-cycle lengths: the site's plan changes every `plan_block` cycles; block
/// deviations are standardised so their mean is 0 and their standard deviation 1, then scaled.
pub(super) fn cycle_deviations(spec: &SiteSpec, n_cycles: usize, rng: &mut ChaCha8Rng) -> Vec<f64> {
    let blocks = n_cycles.div_ceil(spec.plan_block.max(1));
    let normal = Normal::new(0.0, 1.0).expect("valid normal");
    let mut z: Vec<f64> = (0..blocks)
        .map(|_| {
            let v: f64 = normal.sample(rng);
            v.clamp(-2.0, 2.0)
        })
        .collect();
    let mean = z.iter().sum::<f64>() / blocks as f64;
    let std = (z.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / blocks as f64).sqrt();
    for v in z.iter_mut() {
        *v = if std > 1e-9 { (*v - mean) / std } else { 0.0 };
    }
    (0..n_cycles).map(|k| z[k / spec.plan_block.max(1)]).collect()
}

pub(super) fn build_program(spec: &SiteSpec, states: &[Vec<u8>], net: &Net, cycles: &[f64]) -> Vec<Phase> {
    let transition = spec.yellow_s + spec.all_red_s;
    let lost = transition * spec.stages.len() as f64;
    let total_w: f64 = spec.stages.iter().map(|s| s.weight).sum();
    let is_crossing: Vec<bool> = (0..states[0].len()).map(|i| matches!(net.links[&i], LinkKind::Crossing { .. })).collect();
    let round = |v: f64| (v * 10.0).round() / 10.0;
    let mut phases = Vec::new();
    for &cycle in cycles {
        for (s, stage) in spec.stages.iter().enumerate() {
            let green = round(((cycle - lost) * stage.weight / total_w).max(MIN_GREEN_S));
            let cur = &states[s];
            let next = &states[(s + 1) % states.len()];
            let has_crossing = cur.iter().zip(&is_crossing).any(|(&c, &x)| x && c != b'r');
            if has_crossing && green > 2.0 * PED_CLEARANCE_S {
                phases.push((round(green - PED_CLEARANCE_S), cur.clone()));
                let clear: Vec<u8> = cur.iter().zip(&is_crossing).map(|(&c, &x)| if x { b'r' } else { c }).collect();
                phases.push((PED_CLEARANCE_S, clear));
            } else {
                phases.push((green, cur.clone()));
            }
            let keep = |i: usize| cur[i] != b'r' && next[i] != b'r' && !is_crossing[i];
            let yellow: Vec<u8> = (0..cur.len())
                .map(|i| {
                    if keep(i) {
                        cur[i]
                    } else if cur[i] != b'r' && !is_crossing[i] {
                        b'y'
                    } else {
                        b'r'
                    }
                })
                .collect();
            let red: Vec<u8> = (0..cur.len()).map(|i| if keep(i) { cur[i] } else { b'r' }).collect();
            phases.push((spec.yellow_s, yellow));
            phases.push((spec.all_red_s, red));
        }
    }
    phases
}

/// The program as a `tlLogic` (inside `<additional>`, with the switch-state output, for SUMO;
/// inside `<tlLogics>` for netconvert). With `bounds` (the same program at its minimum and
/// maximum greens) it is SUMO `actuated`: each phase runs between the two, gapping out on the
/// detectors SUMO places itself.
pub(super) fn tl_logic_xml(program: &[Phase], program_id: &str, for_sumo: bool, bounds: Option<(&[Phase], &[Phase])>) -> String {
    let root = if for_sumo { "additional" } else { "tlLogics" };
    let kind = if bounds.is_some() { "actuated" } else { "static" };
    let mut x = format!("<{root}>\n    <tlLogic id=\"C\" type=\"{kind}\" programID=\"{program_id}\" offset=\"0\">\n");
    for (k, (dur, state)) in program.iter().enumerate() {
        let range = bounds.map(|(lo, hi)| format!(" minDur=\"{:.1}\" maxDur=\"{:.1}\"", lo[k].0, hi[k].0)).unwrap_or_default();
        let _ = writeln!(x, "        <phase duration=\"{dur:.1}\"{range} state=\"{}\"/>", String::from_utf8_lossy(state));
    }
    x.push_str("    </tlLogic>\n");
    if for_sumo {
        x.push_str("    <timedEvent type=\"SaveTLSSwitchStates\" source=\"C\" dest=\"tls.xml\"/>\n");
    }
    let _ = writeln!(x, "</{root}>");
    x
}

/// Per-link change logs (sim time) of a program, like SUMO's switch-state output.
pub(super) fn program_link_logs(phases: &[Phase]) -> Vec<SignalLog> {
    let n = phases.first().map(|p| p.1.len()).unwrap_or(0);
    let mut logs: Vec<SignalLog> = (0..n).map(|i| SignalLog { group_id: i.to_string(), changes: Vec::new() }).collect();
    let mut t = 0.0f64;
    for (dur, state) in phases {
        for (log, &c) in logs.iter_mut().zip(state) {
            let letter = (c as char).to_string();
            if log.changes.last().map(|l| l.raw_state != letter).unwrap_or(true) {
                log.changes.push(SignalChange { t_s: (t * 10.0).round() / 10.0, raw_state: letter });
            }
        }
        t += dur;
    }
    logs
}
