//! SUMO's output made into the site's recording: clean pieces, signal-log outages, track ids and the truth sidecar.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::heads::HeadDef;
use super::net::{LinkKind, Net};
use crate::benchmark::camera;
use crate::benchmark::sensing::{SensingParams, TruthSample};
use crate::benchmark::sites::{IdStyle, Labels, SiteSpec};
use crate::benchmark::truth::{FieldOfView, SiteTruth, TruthLanePath, TruthMovement, Turn};
use crate::data::{AgentClass, DT_S, Sample, SignalChange, SignalLog};

/// The clean counterpart of a sensed piece: for each sensed sample, SUMO's reference point
/// (`truth`, SUMO frame) at the same step, SUMO's heading and speed (`fcd`), in the site frame.
pub(super) fn clean_piece(piece: &[Sample], truth: &[TruthSample], fcd: &[&Sample], params: &SensingParams) -> Vec<Sample> {
    let step = |t: f64| (t / DT_S).round() as i64;
    piece
        .iter()
        .filter_map(|s| {
            let i = truth.partition_point(|tr| step(tr.t_s) < step(s.t_s));
            let tr = truth.get(i).filter(|tr| step(tr.t_s) == step(s.t_s))?;
            let p = params.to_site(tr.p);
            Some(Sample {
                t_s: s.t_s,
                x_m: p[0],
                y_m: p[1],
                heading_rad: fcd[i].heading_rad.map(|h| camera::rotate_heading(h, params.rotation_rad)),
                speed_mps: fcd[i].speed_mps,
            })
        })
        .collect()
}

/// The label a site's convention shows while its signal log has an outage.
pub(super) fn dark_label(labels: Labels) -> &'static str {
    match labels {
        Labels::SumoLetters => "o",
        Labels::SindCodes => "-1",
        Labels::Nema => "DARK",
    }
}

/// `log` with every change inside an outage window removed: the dark label from the window's
/// start, the state in force at its end from its end.
pub(super) fn with_outages(log: &SignalLog, windows: &[(f64, f64)], dark: &str) -> SignalLog {
    let inside = |t: f64| windows.iter().any(|&(a, b)| t >= a && t < b);
    let mut events: Vec<SignalChange> = log.changes.iter().filter(|c| !inside(c.t_s)).cloned().collect();
    for &(a, b) in windows {
        events.push(SignalChange { t_s: a, raw_state: dark.to_string() });
        if !inside(b)
            && let Some(state) = log.raw_state_at(b)
            && !log.changes.iter().any(|c| c.t_s == b)
        {
            events.push(SignalChange { t_s: b, raw_state: state.to_string() });
        }
    }
    events.sort_by(|x, y| x.t_s.total_cmp(&y.t_s));
    events.dedup_by(|later, earlier| later.t_s == earlier.t_s || later.raw_state == earlier.raw_state);
    SignalLog { group_id: log.group_id.clone(), changes: events }
}

pub(super) fn track_ids(
    style: IdStyle,
    pieces: &[(f64, String, AgentClass, Vec<Sample>, Vec<Sample>)],
    rng: &mut ChaCha8Rng,
) -> Vec<String> {
    let base: u64 = rng.random_range(100..9000);
    let mut used = BTreeSet::new();
    pieces
        .iter()
        .enumerate()
        .map(|(n, p)| match style {
            IdStyle::Integer => (base + n as u64).to_string(),
            IdStyle::Prefixed => format!("trk_{:06}", n + 1),
            IdStyle::ClassSuffixed => {
                format!("T-{:05}-{}", n + 1, if p.2.is_vehicle() { "v" } else { "p" })
            }
            IdStyle::Hex => loop {
                let id = format!("{:08x}", rng.random::<u32>());
                if used.insert(id.clone()) {
                    break id;
                }
            },
        })
        .collect()
}

pub(super) fn site_truth(
    spec: &SiteSpec,
    net: &Net,
    internal_lanes: &HashMap<String, Vec<String>>,
    heads: &[HeadDef],
    params: &SensingParams,
    track_ids: BTreeMap<String, String>,
    randomized: bool,
) -> SiteTruth {
    // vehicles per link, by the first junction-internal lane they drove
    let mut via_to_link: HashMap<&str, usize> = HashMap::new();
    for (&i, l) in &net.links {
        if let LinkKind::Vehicle { lanes, .. } = l {
            via_to_link.insert(lanes[1].as_str(), i);
        }
    }
    let mut counts: HashMap<usize, usize> = HashMap::new();
    for lanes in internal_lanes.values() {
        if let Some(i) = lanes.iter().find_map(|l| via_to_link.get(l.as_str())) {
            *counts.entry(*i).or_default() += 1;
        }
    }
    let to_site = |p: [f64; 2]| {
        let q = params.to_site(p);
        [(q[0] * 1000.0).round() / 1000.0, (q[1] * 1000.0).round() / 1000.0]
    };
    let mut movements = Vec::new();
    for &(a, b, _) in &spec.demand {
        let mut lanes = Vec::new();
        let mut stops: Vec<[f64; 2]> = Vec::new();
        let mut turn = Turn::Through;
        for (&i, l) in &net.links {
            let LinkKind::Vehicle { entry, exit, turn: t, lanes: ids } = l else { continue };
            if entry != a || exit != b {
                continue;
            }
            turn = *t;
            // A turn bay's lane starts at the bay: the path begins on the approach lane before it.
            let path_ids: Vec<String> = net.approach.get(&ids[0]).into_iter().flatten().chain(ids).cloned().collect();
            let shape: Vec<[f64; 2]> =
                path_ids.iter().flat_map(|lane| net.lane_shapes.get(lane).cloned().unwrap_or_default()).map(to_site).collect();
            if let Some(stop) = net.lane_shapes.get(&ids[0]).and_then(|s| s.last()).copied().map(to_site)
                && !stops.contains(&stop)
            {
                stops.push(stop);
            }
            lanes.push(TruthLanePath { lane_ids: path_ids, shape, vehicles: counts.get(&i).copied().unwrap_or(0) });
        }
        movements.push(TruthMovement {
            id: format!("{a}-{b}"),
            entry_leg: a.to_string(),
            exit_leg: b.to_string(),
            turn,
            lanes,
            stop_points: stops,
        });
    }
    let signal_groups = heads
        .iter()
        .map(|h| {
            let mut ms: Vec<String> = h
                .links
                .iter()
                .filter_map(|i| match &net.links[i] {
                    LinkKind::Vehicle { entry, exit, .. } => Some(format!("{entry}-{exit}")),
                    _ => None,
                })
                .collect();
            ms.sort();
            ms.dedup();
            (h.group.clone(), ms)
        })
        .collect();
    SiteTruth {
        site_id: spec.id.to_string(),
        region: match (randomized, spec.region) {
            (false, Some(region)) => region.as_str().to_string(),
            _ => "random".to_string(),
        },
        field_of_view: FieldOfView { center: params.to_site(params.center), radius_m: params.radius_m },
        movements,
        signal_groups,
        track_ids,
        nominal_cycle_s: spec.cycle_s,
        frame_rotation_rad: params.rotation_rad,
        frame_offset_m: params.offset_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn outages_replace_changes_with_the_dark_label_and_restore_the_state() {
        let log = SignalLog {
            group_id: "1".into(),
            changes: [(0.0, "G"), (30.0, "y"), (34.0, "r"), (80.0, "G"), (110.0, "y")]
                .iter()
                .map(|&(t, s)| SignalChange { t_s: t, raw_state: s.into() })
                .collect(),
        };
        let out = with_outages(&log, &[(20.0, 50.0), (100.0, 105.0)], "o");
        let got: Vec<(f64, &str)> = out.changes.iter().map(|c| (c.t_s, c.raw_state.as_str())).collect();
        assert_eq!(got, vec![(0.0, "G"), (20.0, "o"), (50.0, "r"), (80.0, "G"), (100.0, "o"), (105.0, "G"), (110.0, "y")]);
    }
}
