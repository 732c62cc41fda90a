//! Domain-randomized sites (`bench generate --random N`): intersections unlike the paper's
//! five, for pretraining on many layouts and zero-shot evaluation on held-out ones.
//!
//! A site is drawn from its own seed: 3–5 legs at random angles (at least 50° apart), 1–3
//! lanes per approach plus an optional turn bay for the turn that crosses opposing traffic,
//! speed limits 30–70 km/h, right- or left-hand traffic, a stage plan built from the legs
//! (opposite legs pair into streets; each street runs permissive, protected, protected-permissive
//! or split-phased turns), fixed-time or SUMO-actuated control, demand from light to saturated,
//! a driver mix of SUMO car-following models (Krauss with varied σ, EIDM, ACC, W99; never
//! plain IDM) and a camera ([`CameraConfig`]). Everything it declares goes to `site.json` beside
//! the recording ([`SiteDeclaration`]), so that `bench stats` can be checked against it.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::camera::CameraConfig;
use super::generate::{BenchError, Population, io_err};
use super::sites::{Head, IdStyle, Labels, Release, SiteSpec, Stage, ped_ring};
use crate::data::sumo::ClassMap;
use crate::data::{AgentClass, ImportError, Location};
use crate::geometry::Turn;

/// File of the declared parameters inside a randomized site's directory.
pub const DECLARATION_FILE: &str = "site.json";

/// Leg names, in order of angle.
const LEG_NAMES: [&str; 5] = ["L1", "L2", "L3", "L4", "L5"];
/// Signal-group labels for the SinD and NEMA conventions.
const GROUP_NAMES: [&str; 10] = ["1", "2", "3", "4", "5", "6", "7", "8", "9", "10"];
/// Length of every leg from the centre, m.
const LEG_LENGTH_M: f64 = 200.0;
/// Where a turn bay starts, m from the centre.
const BAY_LENGTH_M: f64 = 60.0;
/// Shortest stage green of a randomized plan, s: above twice the generator's pedestrian
/// clearance, so that the minimum, nominal and maximum programs of an actuated plan have the
/// same phases.
const MIN_STAGE_GREEN_S: f64 = 13.0;
/// Saturation flow per lane, veh/h of green.
const SATURATION_VEH_PER_H: f64 = 1800.0;

/// One leg as declared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LegDecl {
    /// Leg name (`L1` ...).
    pub name: String,
    /// Direction of the leg from the centre, degrees counter-clockwise from +x (SUMO frame).
    pub angle_deg: f64,
    /// Lanes upstream of the bay (approach lanes without the bay).
    pub lanes_in: usize,
    /// Whether the approach widens by a bay for the turn across opposing traffic.
    pub turn_bay: bool,
    /// Exit lanes.
    pub lanes_out: usize,
    /// Speed limit, km/h.
    pub speed_limit_kmh: f64,
}

/// One movement as declared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MovementDecl {
    /// `entry-exit`.
    pub id: String,
    /// Turn by the legs' angles (SUMO's own classification is in `truth.json`).
    pub turn: Turn,
    /// Demand, veh/h.
    pub demand_veh_per_h: f64,
}

/// How a street (a pair of opposite legs, or a leg alone) releases its turns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TurnPolicy {
    /// Both legs together; the crossing turn yields.
    Permissive,
    /// A crossing-turn stage, then the rest without the crossing turn.
    Protected,
    /// A crossing-turn stage, then everything with the crossing turn yielding.
    ProtectedPermissive,
    /// One stage per leg.
    Split,
}

/// The control as declared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum ControlDecl {
    /// One fixed plan.
    FixedTime {
        /// Cycle, s.
        cycle_s: f64,
    },
    /// SUMO `actuated` (gap-out on its own detectors) between minimum and maximum greens.
    Actuated {
        /// The cycle with every green at its minimum, s.
        cycle_min_s: f64,
        /// Nominal cycle (initial durations), s.
        cycle_s: f64,
        /// The cycle with every green at its maximum, s.
        cycle_max_s: f64,
    },
}

impl ControlDecl {
    /// Nominal cycle, s.
    pub fn cycle_s(&self) -> f64 {
        match *self {
            ControlDecl::FixedTime { cycle_s } | ControlDecl::Actuated { cycle_s, .. } => cycle_s,
        }
    }
}

/// One stage as declared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageDecl {
    /// Share of the green time (relative weight).
    pub weight: f64,
    /// Movements released, `entry-exit`, with `(p)` when released permissive by plan.
    pub movements: Vec<String>,
    /// Legs whose pedestrian crossing is green.
    pub crossings: Vec<String>,
}

/// One driver type of the mix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriverDecl {
    /// SUMO vType id.
    pub id: String,
    /// SUMO car-following model.
    pub model: String,
    /// Share of the vehicle mix.
    pub share: f64,
    /// The SUMO vType attributes.
    pub attributes: String,
}

/// Everything a randomized site declares (`site.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteDeclaration {
    /// Site id.
    pub site_id: String,
    /// The site's seed.
    pub seed: u64,
    /// Left-hand traffic (netconvert `--lefthand`).
    pub lefthand: bool,
    /// Legs in order of angle.
    pub legs: Vec<LegDecl>,
    /// Movements with demand.
    pub movements: Vec<MovementDecl>,
    /// Streets (legs) and their turn policy.
    pub streets: Vec<(Vec<String>, TurnPolicy)>,
    /// Control.
    pub control: ControlDecl,
    /// Yellow, s.
    pub yellow_s: f64,
    /// All-red, s.
    pub all_red_s: f64,
    /// Stages in cycle order.
    pub stages: Vec<StageDecl>,
    /// Degree of saturation the demand was drawn for (demand / capacity of the green).
    pub demand_level: f64,
    /// Total vehicle demand, veh/h.
    pub demand_veh_per_h: f64,
    /// Pedestrian demand, persons/h.
    pub pedestrians_per_h: f64,
    /// Vehicle mix; trucks are `truck`, the rest passenger cars.
    pub drivers: Vec<DriverDecl>,
    /// Signal labelling convention (`sumo_letters`, `sind_codes`, `nema`).
    pub labels: String,
    /// Sensing.
    pub sensing: CameraConfig,
}

impl SiteDeclaration {
    /// Reads `dir/site.json`.
    pub fn read(dir: &Path) -> Result<SiteDeclaration, ImportError> {
        let path = dir.join(DECLARATION_FILE);
        let name = path.display().to_string();
        let bytes = std::fs::read(&path).map_err(|e| ImportError::unreadable(&name, e))?;
        serde_json::from_slice(&bytes).map_err(|e| ImportError::invalid(Location::file(&name), e.to_string()))
    }

    /// The highest speed limit of any leg, m/s.
    pub fn max_speed_limit_mps(&self) -> f64 {
        self.legs.iter().map(|l| l.speed_limit_kmh / 3.6).fold(0.0, f64::max)
    }
}

/// A drawn site: the spec the generator runs, its network, population and declaration.
pub struct RandomSite {
    /// The generator's spec (stages, heads, demand, labels).
    pub spec: SiteSpec,
    /// Actuated control (minimum and maximum cycles) or fixed time.
    pub control: ControlDecl,
    /// SUMO types and mix.
    pub population: Population,
    /// What `site.json` holds.
    pub declaration: SiteDeclaration,
}

/// The id of the `index`-th randomized site of `seed` (1-based index).
pub fn site_id(seed: u64, index: usize) -> String {
    format!("r{seed}-{index:03}")
}

struct Leg {
    name: &'static str,
    angle_deg: f64,
    lanes_in: usize,
    bay: bool,
    lanes_out: usize,
    speed_mps: f64,
}

/// Relative angle of the exit heading to the entry heading, degrees in (-180, 180]; > 0 turns
/// counter-clockwise (left).
fn relative_deg(entry_deg: f64, exit_deg: f64) -> f64 {
    let r = (exit_deg - (entry_deg + 180.0)).rem_euclid(360.0);
    if r > 180.0 { r - 360.0 } else { r }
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

/// The turn that crosses opposing traffic.
fn crossing_turn(lefthand: bool) -> Turn {
    if lefthand { Turn::Right } else { Turn::Left }
}

/// Draws site `index` of `seed`.
pub fn draw(seed: u64, index: usize) -> RandomSite {
    let id = site_id(seed, index);
    let site_seed = super::generate::site_seed(&id, seed);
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
        reports_speed: camera.speed != super::camera::SpeedField::Absent,
        id_style,
    };
    let site = RandomSite { spec, control, population, declaration };
    debug_assert!(site.spec.stages.iter().all(|s| !s.movements.is_empty()));
    site
}

/// The driver mix: 1–3 car-following models for cars, one for trucks (4 % of vehicles).
fn draw_population(id: &str, rng: &mut ChaCha8Rng) -> (Population, Vec<DriverDecl>) {
    let car_length = (rng.random_range(4.3..5.0f64) * 10.0).round() / 10.0;
    let mut models = vec!["Krauss", "EIDM", "ACC", "W99"];
    let k = rng.random_range(1..=3usize);
    let mut chosen = Vec::new();
    for _ in 0..k {
        chosen.push(models.remove(rng.random_range(0..models.len())));
    }
    let raw: Vec<f64> = chosen.iter().map(|_| rng.random_range(0.5..1.5)).collect();
    let sum: f64 = raw.iter().sum();
    let mut drivers = Vec::new();
    for (i, (model, w)) in chosen.iter().zip(&raw).enumerate() {
        let share = ((0.96 * w / sum) * 1000.0).round() / 1000.0;
        drivers.push(DriverDecl { id: format!("car{i}"), model: model.to_string(), share, attributes: car_attributes(model, rng) });
    }
    let truck_model = chosen[rng.random_range(0..chosen.len())];
    let truck = format!(
        r#"vClass="truck" carFollowModel="{truck_model}"{} accel="1.3" decel="4.0" emergencyDecel="7" minGap="3.0" tau="1.5" speedFactor="normc(0.9,0.05,0.7,1.1)""#,
        model_params(truck_model, rng)
    );
    drivers.push(DriverDecl { id: "truck".into(), model: truck_model.into(), share: 0.04, attributes: truck });

    let prefix = id.replace('-', "_");
    let mut xml = String::new();
    let mut classes = ClassMap::new();
    let mut lengths = BTreeMap::new();
    for d in &drivers {
        let class = if d.id == "truck" { AgentClass::Truck } else { AgentClass::Car };
        let length = if class == AgentClass::Truck { 11.0 } else { car_length };
        let _ = writeln!(xml, r#"    <vType id="{prefix}_{}" {} length="{length}"/>"#, d.id, d.attributes);
        classes.insert(format!("{prefix}_{}", d.id), class);
        lengths.insert(class, length);
    }
    let _ = writeln!(xml, r#"    <vType id="{prefix}_ped" vClass="pedestrian" speedFactor="normc(1.0,0.12,0.6,1.5)"/>"#);
    classes.insert(format!("{prefix}_ped"), AgentClass::Pedestrian);
    let ids: Vec<String> = drivers.iter().map(|d| format!("{prefix}_{}", d.id)).collect();
    let probs: Vec<String> = drivers.iter().map(|d| format!("{:.3}", d.share)).collect();
    let _ = writeln!(xml, r#"    <vTypeDistribution id="{prefix}_mix" vTypes="{}" probabilities="{}"/>"#, ids.join(" "), probs.join(" "));
    let population = Population { xml, mix_id: format!("{prefix}_mix"), ped_id: format!("{prefix}_ped"), classes, lengths };
    (population, drivers)
}

/// The model-specific attributes (Krauss σ, W99 cc1/cc2; EIDM and ACC use their defaults).
fn model_params(model: &str, rng: &mut ChaCha8Rng) -> String {
    match model {
        "Krauss" => format!(r#" sigma="{:.2}""#, rng.random_range(0.1..0.9f64)),
        "W99" => format!(r#" cc1="{:.2}" cc2="{:.1}""#, rng.random_range(0.7..1.5f64), rng.random_range(4.0..8.0f64)),
        _ => String::new(),
    }
}

fn car_attributes(model: &str, rng: &mut ChaCha8Rng) -> String {
    let params = model_params(model, rng);
    format!(
        r#"vClass="passenger" carFollowModel="{model}"{params} accel="{:.1}" decel="{:.1}" emergencyDecel="9" tau="{:.2}" minGap="{:.1}" speedFactor="normc({:.2},{:.2},0.7,1.2)" jmTimegapMinor="{:.1}" impatience="{:.1}""#,
        rng.random_range(2.0..3.4f64),
        rng.random_range(3.8..5.0f64),
        rng.random_range(0.8..1.6f64),
        rng.random_range(1.5..3.0f64),
        rng.random_range(0.95..1.1f64),
        rng.random_range(0.05..0.12f64),
        rng.random_range(0.6..1.8f64),
        rng.random_range(0.0..0.6f64),
    )
}

impl RandomSite {
    /// Writes the netconvert inputs (`<id>.nod.xml`, `.edg.xml`, `.con.xml`) into `dir`: a
    /// centre node `C`, per leg a far node `f<leg>`, a bay node `b<leg>` where the approach
    /// widens, edges `<leg>_up` (far → bay), `<leg>_in` (→ centre), `<leg>_out`; lane 0 is the
    /// sidewalk, vehicle lanes count from the kerb.
    pub fn write_definitions(&self, dir: &Path) -> Result<(), BenchError> {
        let d = &self.declaration;
        let id = &d.site_id;
        let mut nodes = String::from("<nodes>\n    <node id=\"C\" x=\"0.00\" y=\"0.00\" type=\"traffic_light\" tl=\"C\"/>\n");
        let mut edges = String::from("<edges>\n");
        let mut cons = String::from("<connections>\n");
        let cross = crossing_turn(d.lefthand);
        let by_name: BTreeMap<&str, &LegDecl> = d.legs.iter().map(|l| (l.name.as_str(), l)).collect();
        for leg in &d.legs {
            let a = leg.angle_deg.to_radians();
            let at = |r: f64| (r * a.cos(), r * a.sin());
            let name = &leg.name;
            let speed = leg.speed_limit_kmh / 3.6;
            let far = at(LEG_LENGTH_M);
            let sw = r#"sidewalkWidth="2.5""#;
            let _ = writeln!(nodes, r#"    <node id="f{name}" x="{:.2}" y="{:.2}" type="priority"/>"#, far.0, far.1);
            let approach = leg.lanes_in + leg.turn_bay as usize;
            if leg.turn_bay {
                let bay = at(BAY_LENGTH_M);
                let _ = writeln!(nodes, r#"    <node id="b{name}" x="{:.2}" y="{:.2}" type="priority"/>"#, bay.0, bay.1);
                let _ = writeln!(
                    edges,
                    r#"    <edge id="{name}_up" from="f{name}" to="b{name}" numLanes="{}" speed="{speed:.2}" {sw}/>"#,
                    leg.lanes_in
                );
                let _ =
                    writeln!(edges, r#"    <edge id="{name}_in" from="b{name}" to="C" numLanes="{approach}" speed="{speed:.2}" {sw}/>"#);
            } else {
                let _ =
                    writeln!(edges, r#"    <edge id="{name}_in" from="f{name}" to="C" numLanes="{approach}" speed="{speed:.2}" {sw}/>"#);
            }
            let _ = writeln!(
                edges,
                r#"    <edge id="{name}_out" from="C" to="f{name}" numLanes="{}" speed="{speed:.2}" {sw}/>"#,
                leg.lanes_out
            );
            // Exits of this approach from the kerb inwards, as declared.
            let mut exits: Vec<(&str, Turn, f64)> = d
                .movements
                .iter()
                .filter_map(|m| {
                    let (entry, exit) = m.id.split_once('-')?;
                    (entry == name).then(|| (exit, m.turn, relative_deg(leg.angle_deg, by_name[exit].angle_deg)))
                })
                .collect();
            exits.sort_by(|x, y| if d.lefthand { y.2.total_cmp(&x.2) } else { x.2.total_cmp(&y.2) });
            // Lanes from the kerb (1) inwards; the bay lane serves only the innermost exit.
            let (shared_lanes, shared_exits) = if leg.turn_bay && exits.len() > 1 {
                let bay_exit = exits[exits.len() - 1].0;
                let _ = writeln!(cons, "{}", connection_lane(name, bay_exit, approach, true, by_name[bay_exit].lanes_out, 0));
                (approach - 1, &exits[..exits.len() - 1])
            } else {
                (approach, &exits[..])
            };
            let m = shared_exits.len();
            for lane in 0..shared_lanes {
                let lo = lane * m / shared_lanes;
                let hi = ((lane + 1) * m).div_ceil(shared_lanes);
                for e in &shared_exits[lo..hi] {
                    let inner = e.1 == cross;
                    let rank = if inner { shared_lanes - 1 - lane } else { lane };
                    let _ = writeln!(cons, "{}", connection_lane(name, e.0, lane + 1, inner, by_name[e.0].lanes_out, rank));
                }
            }
        }
        nodes.push_str("</nodes>\n");
        edges.push_str("</edges>\n");
        cons.push_str("</connections>\n");
        for (ext, text) in [("nod", nodes), ("edg", edges), ("con", cons)] {
            let path = dir.join(format!("{id}.{ext}.xml"));
            std::fs::write(&path, text).map_err(|e| io_err(&path, e))?;
        }
        Ok(())
    }
}

/// Approach lane `from_lane` onto exit lane: inner turns use the innermost exit lanes, the
/// others the kerb-side ones, `rank` lanes in from that side.
fn connection_lane(entry: &str, exit: &str, from_lane: usize, inner: bool, lanes_out: usize, rank: usize) -> String {
    let rank = rank.min(lanes_out - 1);
    let to_lane = if inner { lanes_out - rank } else { 1 + rank };
    format!(r#"    <connection from="{entry}_in" to="{exit}_out" fromLane="{from_lane}" toLane="{to_lane}"/>"#)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drawn_sites_are_deterministic_varied_and_consistent() {
        let a = draw(3, 1).declaration;
        assert_eq!(a, draw(3, 1).declaration);
        assert_ne!(a, draw(4, 1).declaration);
        let sites: Vec<RandomSite> = (1..=40).map(|i| draw(11, i)).collect();
        let decls: Vec<&SiteDeclaration> = sites.iter().map(|s| &s.declaration).collect();
        for n in 3..=5 {
            assert!(decls.iter().any(|d| d.legs.len() == n), "no {n}-leg site");
        }
        assert!(decls.iter().any(|d| d.lefthand) && decls.iter().any(|d| !d.lefthand));
        assert!(decls.iter().any(|d| matches!(d.control, ControlDecl::Actuated { .. })));
        assert!(decls.iter().any(|d| matches!(d.control, ControlDecl::FixedTime { .. })));
        for s in &sites {
            let d = &s.declaration;
            // legs at least 50° apart, limits within 30–70 km/h, lanes 1–3
            let mut angles: Vec<f64> = d.legs.iter().map(|l| l.angle_deg).collect();
            angles.sort_by(f64::total_cmp);
            for (i, a) in angles.iter().enumerate() {
                let next = if i + 1 < angles.len() { angles[i + 1] } else { angles[0] + 360.0 };
                assert!(next - a >= 49.9, "{}: legs {a} and {next}", d.site_id);
            }
            assert!(d.legs.iter().all(|l| (30.0..=70.0).contains(&l.speed_limit_kmh) && (1..=3).contains(&l.lanes_in)));
            // every movement is released by some stage, shown by exactly one head
            for &(a, b, _) in &s.spec.demand {
                assert!(s.spec.stages.iter().any(|st| st.movements.iter().any(|m| (m.0, m.1) == (a, b))));
                assert_eq!(s.spec.heads.iter().filter(|h| h.movements.contains(&(a, b))).count(), 1);
            }
            // every crossing is green in some stage
            for l in &d.legs {
                assert!(d.stages.iter().any(|st| st.crossings.contains(&l.name)), "{}: crossing {}", d.site_id, l.name);
            }
            assert!(d.drivers.iter().all(|dr| dr.model != "IDM"));
            assert_eq!(d.movements.len(), d.legs.len() * (d.legs.len() - 1));
        }
    }
}
