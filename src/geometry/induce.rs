//! Geometry induction from a geometry-building interval: (i) movement grouping of complete
//! vehicle tracks by entry and exit zone, (ii) arc-length resampling, (iii) one representative
//! path per movement by DTW barycentre averaging from the DTW medoid, cut into short directed
//! segments, (iv) support filtering; then stop lines and the signal association.

use std::collections::BTreeMap;

use super::path::{self, P};
pub use super::tracks::{Grouping, InduceConfig, SmoothedTrack, group, is_lane_vehicle, prepare, spread};
use super::{Movement, SiteGeometry, Turn, Zone, association, stop_lines};
use crate::data::Recording;

/// The representative path of a cluster: arc-length-resampled tracks, their DTW medoid refined
/// by DTW barycentre averaging, lightly smoothed and cut into `segment_length_m` segments.
pub fn representative(tracks: &[&SmoothedTrack], cfg: &InduceConfig) -> Option<Vec<P>> {
    let paths: Vec<Vec<P>> = tracks.iter().filter_map(|t| t.path(cfg.resample_m)).collect();
    if paths.is_empty() {
        return None;
    }
    let paths = spread(&paths, cfg.max_tracks_per_movement.max(1));
    let avg = if paths.len() == 1 {
        path::smooth(&paths[0], 2)
    } else {
        let medoid = path::dtw_medoid(&paths);
        path::dba(&paths, &paths[medoid], cfg.dba_iterations)
    };
    // Drop the vertices that DTW piled onto one place, then even out the spacing.
    let mut kept: Vec<P> = Vec::with_capacity(avg.len());
    for p in avg {
        if kept.last().is_none_or(|q| path::dist(*q, p) >= 0.25 * cfg.resample_m) {
            kept.push(p);
        }
    }
    let even = path::resample(&kept, cfg.resample_m)?;
    let smooth = path::smooth(&even, 1);
    path::resample(&smooth, cfg.segment_length_m)
}

/// A U-turn's path turns round by at least this much, radians.
const MIN_U_TURN_RAD: f64 = std::f64::consts::FRAC_PI_2;

/// Induces a site's geometry from `recording` (pass the geometry-building interval, e.g.
/// `partition(&rec, &PartitionSpec::default()).get(Split::Geometry).recording`).
pub fn induce(recording: &Recording, cfg: &InduceConfig) -> SiteGeometry {
    let grouping = group(recording, cfg);
    let leg_of: BTreeMap<&str, &str> = grouping.zones.iter().map(|z| (z.id.as_str(), leg_name(z))).collect();
    let mut movements = Vec::new();
    let mut members = Vec::new();
    for ((entry, exit), idx) in &grouping.groups {
        if idx.len() < cfg.min_support.max(1) {
            continue;
        }
        let tracks: Vec<&SmoothedTrack> = idx.iter().map(|&i| &grouping.prepared[i]).collect();
        let Some(polyline) = representative(&tracks, cfg) else { continue };
        let (le, lx) = (leg_of[entry.as_str()], leg_of[exit.as_str()]);
        let heading_change_rad = path::heading_change(&polyline, 10.0);
        // From a leg's entry zone to its exit zone without turning round is no U-turn: those
        // are pieces of tracks that pass both zones (a track that starts on the outbound lanes
        // inside the entry zone, after a detection gap).
        if le == lx && heading_change_rad.abs() < MIN_U_TURN_RAD {
            continue;
        }
        let turn = Turn::from_heading_change(heading_change_rad, le == lx);
        movements.push(Movement {
            id: format!("{le}-{lx}"),
            entry_zone: entry.clone(),
            exit_zone: exit.clone(),
            turn,
            polyline,
            support: idx.len(),
        });
        members.push(idx.clone());
    }
    dedupe_ids(&mut movements);
    let mut stops = stop_lines::stop_estimates(&grouping, &movements, &members, cfg);
    stop_lines::align_to_approaches(&movements, &mut stops);
    let groups = association::associate(recording, &grouping, &movements, &members, &mut stops);
    let stop_lines = stop_lines::build(&movements, &stops, &groups);
    SiteGeometry {
        site_id: recording.site_id.clone(),
        zones: grouping.zones,
        movements,
        stop_lines,
        signal_mapping: recording.signal_mapping.clone(),
    }
}

fn leg_name(z: &Zone) -> &str {
    if z.leg.is_empty() { &z.id } else { &z.leg }
}

/// Uploaded zones may put several zones on one leg: keep movement ids unique.
fn dedupe_ids(movements: &mut [Movement]) {
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    for m in movements.iter_mut() {
        let n = seen.entry(m.id.clone()).or_insert(0);
        *n += 1;
        if *n > 1 {
            m.id = format!("{}#{}", m.id, n);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::benchmark::fixture::four_leg;
    use crate::benchmark::geometry_check::check_site;

    #[test]
    fn a_path_from_a_legs_entry_to_its_exit_without_turning_round_is_no_u_turn() {
        use crate::data::{AgentClass, Recording, Sample, Track};
        use crate::geometry::{Zone, ZoneKind};
        // One leg along y: its entry zone left of x = 0, its exit zone right of it, both
        // 12 m long, as at r11-007 where tracks starting on the outbound lanes inside the
        // entry zone ran straight into the exit zone.
        let zone = |id: &str, kind, x0: f64| Zone {
            id: id.into(),
            kind,
            leg: "A".into(),
            polygon: vec![[x0, -10.0], [x0 + 4.0, -10.0], [x0 + 4.0, 2.0], [x0, 2.0]],
        };
        let cfg = InduceConfig {
            zones: Some(vec![zone("A.in", ZoneKind::Entry, -4.0), zone("A.out", ZoneKind::Exit, 0.0)]),
            ..InduceConfig::default()
        };
        let track = |id: usize, path: &dyn Fn(f64) -> [f64; 2], length_m: f64| Track {
            id: format!("v{id}"),
            class: AgentClass::Car,
            samples: (0..=(length_m / 0.5) as usize)
                .map(|k| {
                    let [x_m, y_m] = path(0.5 * k as f64);
                    Sample { t_s: 100.0 * id as f64 + 0.1 * k as f64, x_m, y_m, heading_rad: None, speed_mps: None }
                })
                .collect(),
        };
        // Straight from (-1, 1) to (3, -10), 11.7 m.
        let straight = |s: f64| [-1.0 + 4.0 * s / 11.7, 1.0 - 11.0 * s / 11.7];
        // Up the inbound lane at x = -2, round a 2-m half circle, down the outbound one.
        let round = |s: f64| {
            let half = std::f64::consts::PI * 2.0;
            if s < 30.0 {
                [-2.0, s]
            } else if s < 30.0 + half {
                let a = std::f64::consts::PI - (s - 30.0) / 2.0;
                [2.0 * a.cos(), 30.0 + 2.0 * a.sin()]
            } else {
                [2.0, 30.0 - (s - 30.0 - half)]
            }
        };
        let recording = |path: &dyn Fn(f64) -> [f64; 2], length_m: f64| Recording {
            site_id: "x".into(),
            tracks: (0..5).map(|k| track(k, path, length_m)).collect(),
            signals: Vec::new(),
            signal_mapping: Default::default(),
        };
        let straight = induce(&recording(&straight, 11.7), &cfg);
        assert!(straight.movements.is_empty(), "{:?}", straight.movements.iter().map(|m| &m.id).collect::<Vec<_>>());
        let u_turns = induce(&recording(&round, 30.0 + 2.0 * std::f64::consts::PI + 29.0), &cfg);
        let turns: Vec<Turn> = u_turns.movements.iter().map(|m| m.turn).collect();
        assert_eq!(turns, vec![Turn::UTurn]);
    }

    #[test]
    fn induction_on_a_synthetic_fixture_recovers_every_supported_movement() {
        let fx = four_leg(11, 12.0, 0.7, [3512.0, -1877.0], (3, 0), 2);
        let geometry = induce(&fx.recording, &InduceConfig { min_support: 3, ..InduceConfig::default() });
        geometry.validate().expect("induced geometry is valid");
        let check = check_site(&fx.recording, &geometry, &fx.truth);
        eprintln!("{}", serde_json::to_string_pretty(&check).unwrap());
        let supported = fx.truth.movements.iter().filter(|m| m.lanes[0].vehicles >= 3).count();
        assert_eq!(geometry.movements.len(), supported, "{:?}", check);
        assert_eq!(check.movements_matched, supported);
        assert!(check.spurious.is_empty());
        assert!(check.lateral_error_median_m < 0.3, "{check:?}");
        assert!(check.lateral_error_p95_m < 0.8, "{check:?}");
        assert!(check.stop_line_error_median_m < 1.0, "{check:?}");
        assert!(check.signal_association_accuracy.is_some_and(|a| a >= 0.99), "{check:?}");
        assert!(check.turn_accuracy >= 0.99, "{check:?}");
    }
}
