//! Drawing a site from its seed: legs, streets and their turn policies, stages, timing, demand, heads and the declaration.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::population::draw_population;
use super::{ControlDecl, LegDecl, MovementDecl, RandomSite, SiteDeclaration, StageDecl, TurnPolicy, crossing_turn, relative_deg, site_id};
use crate::benchmark::camera::CameraConfig;
use crate::benchmark::sites::{Head, IdStyle, Labels, Release, SiteSpec, Stage, ped_ring};
use crate::geometry::Turn;

/// Leg names, in order of angle.
const LEG_NAMES: [&str; 5] = ["L1", "L2", "L3", "L4", "L5"];
/// Signal-group labels for the SinD and NEMA conventions.
const GROUP_NAMES: [&str; 10] = ["1", "2", "3", "4", "5", "6", "7", "8", "9", "10"];
/// Shortest stage green of a randomized plan, s: above twice the generator's pedestrian
/// clearance, so that the minimum, nominal and maximum programs of an actuated plan have the
/// same phases.
const MIN_STAGE_GREEN_S: f64 = 13.0;
/// Saturation flow per lane, veh/h of green.
const SATURATION_VEH_PER_H: f64 = 1800.0;

struct Leg {
    name: &'static str,
    angle_deg: f64,
    lanes_in: usize,
    bay: bool,
    lanes_out: usize,
    speed_mps: f64,
}

/// The exits of `entry` from the kerb side inwards, with their turns.
fn exits(legs: &[Leg], entry: usize, lefthand: bool) -> Vec<(usize, Turn)> {
    let mut out: Vec<(usize, f64)> =
        (0..legs.len()).filter(|&j| j != entry).map(|j| (j, relative_deg(legs[entry].angle_deg, legs[j].angle_deg))).collect();
    out.sort_by(|a, b| if lefthand { b.1.total_cmp(&a.1) } else { a.1.total_cmp(&b.1) });
    let through = out.iter().filter(|e| e.1.abs() < 40.0).min_by(|a, b| a.1.abs().total_cmp(&b.1.abs())).map(|e| e.0);
    out.into_iter()
        .map(|(j, rel)| {
            let turn = if Some(j) == through {
                Turn::Through
            } else if rel > 0.0 {
                Turn::Left
            } else {
                Turn::Right
            };
            (j, turn)
        })
        .collect()
}

/// Draws site `index` of `seed`.
pub fn draw(seed: u64, index: usize) -> RandomSite {
    let id = site_id(seed, index);
    let site_seed = crate::benchmark::generate::site_seed(&id, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(site_seed ^ 0x005e_ed0f_da7a);
    let lefthand = rng.random_bool(0.3);
    let n = rng.random_range(3..=5usize);
    let spacing = 360.0 / n as f64;
    let jitter = (spacing - 50.0) / 2.0;
    let rotation = rng.random_range(0.0..360.0f64);
    let legs: Vec<Leg> = (0..n)
        .map(|i| {
            let lanes_in = rng.random_range(1..=3usize);
            Leg {
                name: LEG_NAMES[i],
                angle_deg: ((rotation + i as f64 * spacing + rng.random_range(-jitter..=jitter)).rem_euclid(360.0) * 10.0).round() / 10.0,
                lanes_in,
                bay: rng.random_bool(0.5),
                lanes_out: rng.random_range(1..=3usize).max(lanes_in.saturating_sub(1)),
                speed_mps: rng.random_range(6..=14u32) as f64 * 5.0 / 3.6,
            }
        })
        .collect();
    let mut legs = legs;
    legs.sort_by(|a, b| a.angle_deg.total_cmp(&b.angle_deg));
    for (i, l) in legs.iter_mut().enumerate() {
        l.name = LEG_NAMES[i];
    }
    let exits_of: Vec<Vec<(usize, Turn)>> = (0..n).map(|i| exits(&legs, i, lefthand)).collect();
    let cross = crossing_turn(lefthand);
    // A bay only where there is a crossing turn to serve.
    for (i, l) in legs.iter_mut().enumerate() {
        l.bay &= exits_of[i].last().is_some_and(|e| e.1 == cross);
    }

    // Streets: opposite legs (180° ± 45°) pair, closest first; the rest stand alone.
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            let d = (legs[j].angle_deg - legs[i].angle_deg - 180.0).abs();
            if d <= 45.0 {
                pairs.push((d, i, j));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut used = vec![false; n];
    let mut streets: Vec<(Vec<usize>, TurnPolicy)> = Vec::new();
    for (_, i, j) in pairs {
        if !used[i] && !used[j] {
            used[i] = true;
            used[j] = true;
            let policy = [TurnPolicy::Permissive, TurnPolicy::Protected, TurnPolicy::ProtectedPermissive, TurnPolicy::Split]
                [rng.random_range(0..4usize)];
            streets.push((vec![i, j], policy));
        }
    }
    for i in 0..n {
        if !used[i] {
            streets.push((vec![i], TurnPolicy::Split));
        }
    }
    streets.sort_by_key(|s| s.0[0]);

    // Stages: (weight, movements (entry, exit, release)).
    let mv = |a: usize, b: usize, r: Release| (legs[a].name, legs[b].name, r);
    let mut stages: Vec<Stage> = Vec::new();
    let mut turn_stage: Vec<bool> = Vec::new();
    for (street_legs, policy) in &streets {
        let all = |legs_: &[usize], skip_cross: bool| -> Vec<(&'static str, &'static str, Release)> {
            legs_
                .iter()
                .flat_map(|&a| {
                    exits_of[a].iter().filter(move |e| !(skip_cross && e.1 == cross)).map(move |e| mv(a, e.0, Release::Protected))
                })
                .collect()
        };
        let crossing_turns: Vec<_> = street_legs
            .iter()
            .flat_map(|&a| exits_of[a].iter().filter(|e| e.1 == cross).map(move |e| mv(a, e.0, Release::Protected)))
            .collect();
        let mut push = |weight: f64, movements: Vec<(&'static str, &'static str, Release)>, turn_only: bool| {
            if !movements.is_empty() {
                stages.push(Stage { weight, movements, crossings: Vec::new() });
                turn_stage.push(turn_only);
            }
        };
        match policy {
            TurnPolicy::Permissive => push(rng.random_range(0.7..1.3), all(street_legs, false), false),
            TurnPolicy::Protected | TurnPolicy::ProtectedPermissive => {
                let has_turns = !crossing_turns.is_empty();
                push(rng.random_range(0.25..0.45), crossing_turns, true);
                let rest = all(street_legs, *policy == TurnPolicy::Protected && has_turns);
                push(rng.random_range(0.7..1.3), rest, false);
            }
            TurnPolicy::Split => {
                for &a in street_legs {
                    push(rng.random_range(0.6..1.1), all(&[a], false), false);
                }
            }
        }
    }
    for (stage, &turn_only) in stages.iter_mut().zip(&turn_stage) {
        if !turn_only {
            stage.crossings = legs.iter().map(|l| l.name).filter(|name| !stage.movements.iter().any(|m| m.0 == *name)).collect();
        }
        stage.weight = (stage.weight * 100.0).round() / 100.0;
    }

    // Timing.
    let yellow_s = [3.0, 3.5, 4.0, 4.5][rng.random_range(0..4usize)];
    let all_red_s = [1.0, 1.5, 2.0, 2.5][rng.random_range(0..4usize)];
    let lost = (yellow_s + all_red_s) * stages.len() as f64;
    let total_w: f64 = stages.iter().map(|s| s.weight).sum();
    let min_w = stages.iter().map(|s| s.weight).fold(f64::INFINITY, f64::min);
    // The shortest cycle whose every green clears the minimum (with margin).
    let floor = |c: f64| c.max(lost + MIN_STAGE_GREEN_S * total_w / min_w).ceil();
    let actuated = rng.random_bool(0.5);
    let control = if actuated {
        let cycle_s = floor(rng.random_range(60..=140u32) as f64);
        let cycle_min_s = floor((lost + 0.5 * (cycle_s - lost)).round());
        let cycle_max_s = (lost + 1.6 * (cycle_s - lost)).round().max(cycle_s);
        ControlDecl::Actuated { cycle_min_s, cycle_s: cycle_s.max(cycle_min_s), cycle_max_s: cycle_max_s.max(cycle_min_s) }
    } else {
        ControlDecl::FixedTime { cycle_s: floor(rng.random_range(60..=150u32) as f64) }
    };
    let cycle_s = control.cycle_s();

    // Demand: each approach gets a share of its green capacity.
    let demand_level = (rng.random_range(0.15..1.0f64) * 100.0).round() / 100.0;
    let mut demand: Vec<(&'static str, &'static str, f64)> = Vec::new();
    let mut movements = Vec::new();
    for (a, leg) in legs.iter().enumerate() {
        let green_w: f64 = stages.iter().filter(|s| s.movements.iter().any(|m| m.0 == leg.name)).map(|s| s.weight).sum();
        let green_share = green_w / total_w * (cycle_s - lost) / cycle_s;
        let capacity = SATURATION_VEH_PER_H * leg.lanes_in as f64 * green_share;
        let q = demand_level * capacity * rng.random_range(0.7..1.3);
        let weights: Vec<f64> = exits_of[a]
            .iter()
            .map(|e| if e.1 == Turn::Through { rng.random_range(3.0..6.0) } else { rng.random_range(0.6..1.6) })
            .collect();
        let sum: f64 = weights.iter().sum();
        for (e, w) in exits_of[a].iter().zip(weights) {
            let flow = (q * w / sum).round().max(5.0);
            demand.push((leg.name, legs[e.0].name, flow));
            movements.push(MovementDecl { id: format!("{}-{}", leg.name, legs[e.0].name), turn: e.1, demand_veh_per_h: flow });
        }
    }

    // Heads: per approach, the crossing turn on its own where a street protects it.
    let mut heads: Vec<Head> = Vec::new();
    let labels = [Labels::SumoLetters, Labels::SindCodes, Labels::Nema][rng.random_range(0..3usize)];
    for (street_legs, policy) in &streets {
        for &a in street_legs {
            let ms = |f: &dyn Fn(Turn) -> bool| -> Vec<(&'static str, &'static str)> {
                exits_of[a].iter().filter(|e| f(e.1)).map(|e| (legs[a].name, legs[e.0].name)).collect()
            };
            let separate =
                matches!(policy, TurnPolicy::Protected | TurnPolicy::ProtectedPermissive) && exits_of[a].iter().any(|e| e.1 == cross);
            let group = GROUP_NAMES[heads.len()];
            if separate {
                heads.push(Head {
                    group,
                    movements: ms(&|t| t == cross),
                    protected: true,
                    fya: *policy == TurnPolicy::ProtectedPermissive && labels == Labels::Nema,
                });
                let group = GROUP_NAMES[heads.len()];
                heads.push(Head { group, movements: ms(&|t| t != cross), protected: true, fya: false });
            } else {
                heads.push(Head { group, movements: ms(&|_| true), protected: *policy == TurnPolicy::Split, fya: false });
            }
        }
    }

    let camera = CameraConfig::draw(&mut rng);
    let names: Vec<&'static str> = legs.iter().map(|l| l.name).collect();
    let pedestrians = ped_ring(&names, rng.random_range(10..50u32) as f64);
    let id_style = [IdStyle::Integer, IdStyle::Prefixed, IdStyle::ClassSuffixed, IdStyle::Hex][rng.random_range(0..4usize)];
    let (population, drivers) = draw_population(&id, &mut rng);

    let declaration = SiteDeclaration {
        site_id: id.clone(),
        seed: site_seed,
        lefthand,
        legs: legs
            .iter()
            .map(|l| LegDecl {
                name: l.name.into(),
                angle_deg: l.angle_deg,
                lanes_in: l.lanes_in,
                turn_bay: l.bay,
                lanes_out: l.lanes_out,
                speed_limit_kmh: (l.speed_mps * 3.6).round(),
            })
            .collect(),
        movements,
        streets: streets.iter().map(|(ls, p)| (ls.iter().map(|&i| legs[i].name.to_string()).collect(), *p)).collect(),
        control: control.clone(),
        yellow_s,
        all_red_s,
        stages: stages
            .iter()
            .map(|s| StageDecl {
                weight: s.weight,
                movements: s.movements.iter().map(|m| format!("{}-{}", m.0, m.1)).collect(),
                crossings: s.crossings.iter().map(|c| c.to_string()).collect(),
            })
            .collect(),
        demand_level,
        demand_veh_per_h: demand.iter().map(|d| d.2).sum(),
        pedestrians_per_h: pedestrians.iter().map(|p| p.2).sum(),
        drivers,
        labels: match labels {
            Labels::SumoLetters => "sumo_letters",
            Labels::SindCodes => "sind_codes",
            Labels::Nema => "nema",
        }
        .into(),
        sensing: camera,
    };
    let spec = SiteSpec {
        id,
        region: None,
        demand,
        demand_scale: 1.0,
        pedestrians,
        cycle_s,
        cycle_cov: 0.0,
        plan_block: 1,
        yellow_s,
        all_red_s,
        stages,
        heads,
        labels,
        fov_radius_m: camera.fov_radius_m,
        noise_sigma_m: camera.noise_sigma_m,
        reports_speed: camera.speed != crate::benchmark::camera::SpeedField::Absent,
        id_style,
    };
    let site = RandomSite { spec, control, population, declaration };
    debug_assert!(site.spec.stages.iter().all(|s| !s.movements.is_empty()));
    site
}
