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

mod drawing;
mod network;
mod population;

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::camera::CameraConfig;
use super::generate::Population;
use super::sites::SiteSpec;
use crate::data::{ImportError, Location};
use crate::geometry::Turn;
pub use drawing::draw;

/// File of the declared parameters inside a randomized site's directory.
pub const DECLARATION_FILE: &str = "site.json";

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

/// Relative angle of the exit heading to the entry heading, degrees in (-180, 180]; > 0 turns
/// counter-clockwise (left).
fn relative_deg(entry_deg: f64, exit_deg: f64) -> f64 {
    let r = (exit_deg - (entry_deg + 180.0)).rem_euclid(360.0);
    if r > 180.0 { r - 360.0 } else { r }
}

/// The turn that crosses opposing traffic.
fn crossing_turn(lefthand: bool) -> Turn {
    if lefthand { Turn::Right } else { Turn::Left }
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
