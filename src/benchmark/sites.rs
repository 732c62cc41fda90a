//! The five benchmark site definitions (`docs/benchmark.md`, "The sites").
//!
//! The road layouts live in the repository as netconvert inputs under `bench/sites/<site>/`
//! (written by `bench/sites/make_defs.py`); this module holds everything else a site needs:
//! region (driver population), demand per movement, pedestrian flows, the stage plan of the
//! signal controller, the signal heads the "camera" logs and how it labels them, the field of
//! view, and the sensing conventions. Legs are named by compass letter (`N`, `E`, `S`, `W`, and
//! `X` for the fifth leg of s22); a movement is an (entry leg, exit leg) pair.

use std::path::{Path, PathBuf};

/// The benchmark's site ids, in the paper's order.
pub const SITE_IDS: [&str; 5] = ["s7", "s8", "s9", "s10", "s22"];

/// Driver population.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriverRegion {
    /// Gainesville-like: Krauss car following, moderate speed factor, 1.0–1.5 s headways.
    R1,
    /// South-Florida-like: Wiedemann 99 car following, faster, shorter headways, bolder gaps.
    R2,
}

impl DriverRegion {
    /// `R1` / `R2`.
    pub fn as_str(self) -> &'static str {
        match self {
            DriverRegion::R1 => "R1",
            DriverRegion::R2 => "R2",
        }
    }
}

/// How the site's controller labels its signal heads in the recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Labels {
    /// SUMO link-state letters per head (`G`, `g`, `y`, `r`); group id = the head's first
    /// SUMO link index.
    SumoLetters,
    /// SinD-like integer codes per head (0 red, 1 green, 3 yellow); group ids `1`, `2`, ...
    SindCodes,
    /// NEMA phase numbers as group ids; states `R`, `Y`, `G`, `FYA` (flashing yellow arrow:
    /// permissive left).
    Nema,
}

/// How the site's tracker names its tracks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IdStyle {
    /// Consecutive integers from a random start (`4711`).
    Integer,
    /// `trk_000123`.
    Prefixed,
    /// `T-00123-v` / `T-00124-p` (class suffix).
    ClassSuffixed,
    /// Eight random hex digits.
    Hex,
}

/// Whether a movement is released protected (`G`) or permissive (`g`, yields) in a stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Release {
    Protected,
    Permissive,
}

/// One stage of the signal plan.
#[derive(Debug, Clone)]
pub struct Stage {
    /// Share of the cycle's green time.
    pub weight: f64,
    /// Movements released, as (entry leg, exit leg, release).
    pub movements: Vec<(&'static str, &'static str, Release)>,
    /// Legs whose pedestrian crossing is green in this stage.
    pub crossings: Vec<&'static str>,
}

/// A signal head the camera logs: the movements it shows.
#[derive(Debug, Clone)]
pub struct Head {
    /// Group id in the recording (ignored for [`Labels::SumoLetters`], where the first link
    /// index names the head).
    pub group: &'static str,
    /// Movements (entry, exit) the head governs.
    pub movements: Vec<(&'static str, &'static str)>,
    /// Whether the head's green is a protected green (for integer codes, which cannot say).
    pub protected: bool,
    /// NEMA: whether a permissive green of this head is shown as a flashing yellow arrow.
    pub fya: bool,
}

/// Everything the generator needs about one site besides its road layout.
#[derive(Debug, Clone)]
pub struct SiteSpec {
    /// Site id (`s7`, ...; `r7-001` for a randomized site).
    pub id: String,
    /// Driver population; `None` for a randomized site, whose population is drawn per site
    /// ([`super::random`]).
    pub region: Option<DriverRegion>,
    /// Demand, veh/h per (entry leg, exit leg).
    pub demand: Vec<(&'static str, &'static str, f64)>,
    /// Factor on `demand` that compensates what the sensing layer loses (fragmented, late and
    /// truncated tracks do not count as complete).
    pub demand_scale: f64,
    /// Pedestrian flows, persons/h per (from leg, to leg).
    pub pedestrians: Vec<(&'static str, &'static str, f64)>,
    /// Nominal cycle, s.
    pub cycle_s: f64,
    /// Coefficient of variation of the cycle (0 = fixed plan).
    pub cycle_cov: f64,
    /// Cycles that share one plan before the plan changes (varying-plan operation).
    pub plan_block: usize,
    /// Yellow, s.
    pub yellow_s: f64,
    /// All-red, s.
    pub all_red_s: f64,
    /// Stages in cycle order.
    pub stages: Vec<Stage>,
    /// Logged signal heads.
    pub heads: Vec<Head>,
    /// Labelling convention.
    pub labels: Labels,
    /// Field-of-view radius around the junction centre, m.
    pub fov_radius_m: f64,
    /// Position noise σ, m (vehicles; pedestrians get 60 %).
    pub noise_sigma_m: f64,
    /// Whether the tracker reports a speed.
    pub reports_speed: bool,
    /// Track-id convention.
    pub id_style: IdStyle,
}

impl SiteSpec {
    /// Total nominal demand, veh/h (before `demand_scale`).
    pub fn total_demand(&self) -> f64 {
        self.demand.iter().map(|d| d.2).sum()
    }

    /// Directory of the site's netconvert inputs inside the repository.
    pub fn definition_dir(&self) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("bench/sites").join(&self.id)
    }
}

use Release::{Permissive as P, Protected as G};

fn stage(weight: f64, movements: &[(&'static str, &'static str, Release)], crossings: &[&'static str]) -> Stage {
    Stage { weight, movements: movements.to_vec(), crossings: crossings.to_vec() }
}

fn head(group: &'static str, movements: &[(&'static str, &'static str)], protected: bool) -> Head {
    Head { group, movements: movements.to_vec(), protected, fya: false }
}

/// The spec of `id`, if it is one of [`SITE_IDS`].
pub fn site(id: &str) -> Option<SiteSpec> {
    Some(match id {
        // 4-leg arterial × arterial, left-turn bays, protected lefts; 12 + 4 U-turns.
        "s7" => SiteSpec {
            id: "s7".into(),
            region: Some(DriverRegion::R1),
            demand: four_leg(&[
                // entry: (through, right, left, u-turn)
                ("N", 470.0, 120.0, 115.0, 18.0),
                ("S", 450.0, 110.0, 120.0, 16.0),
                ("E", 420.0, 105.0, 100.0, 14.0),
                ("W", 430.0, 100.0, 105.0, 14.0),
            ]),
            demand_scale: 1.053,
            pedestrians: ped_ring(&["N", "E", "S", "W"], 45.0),
            cycle_s: 150.0,
            cycle_cov: 0.1,
            plan_block: 2,
            yellow_s: 4.0,
            all_red_s: 2.0,
            stages: vec![
                stage(22.0, &[("N", "E", G), ("N", "N", G), ("S", "W", G), ("S", "S", G)], &[]),
                stage(43.0, &[("N", "S", G), ("N", "W", G), ("S", "N", G), ("S", "E", G)], &["E", "W"]),
                stage(20.0, &[("E", "S", G), ("E", "E", G), ("W", "N", G), ("W", "W", G)], &[]),
                stage(41.0, &[("E", "W", G), ("E", "N", G), ("W", "E", G), ("W", "S", G)], &["N", "S"]),
            ],
            heads: ["N", "S", "E", "W"]
                .iter()
                .flat_map(|&l| {
                    let (th, r, le) = legs4(l);
                    [head("", &[(l, le), (l, l)], true), head("", &[(l, th), (l, r)], true)]
                })
                .collect(),
            labels: Labels::SumoLetters,
            fov_radius_m: 62.0,
            noise_sigma_m: 0.25,
            reports_speed: true,
            id_style: IdStyle::Integer,
        },
        // 4-leg, permissive lefts on the E–W street, split phasing N/S, S→W banned; 11 movements.
        "s8" => SiteSpec {
            id: "s8".into(),
            region: Some(DriverRegion::R1),
            demand: four_leg(&[
                ("N", 190.0, 55.0, 50.0, 0.0),
                ("S", 215.0, 70.0, 0.0, 0.0),
                ("E", 200.0, 60.0, 55.0, 0.0),
                ("W", 200.0, 55.0, 60.0, 0.0),
            ]),
            demand_scale: 0.984,
            pedestrians: ped_ring(&["N", "E", "S", "W"], 30.0),
            cycle_s: 131.0,
            cycle_cov: 0.3,
            plan_block: 2,
            yellow_s: 4.0,
            all_red_s: 2.0,
            stages: vec![
                stage(40.0, &[("N", "S", G), ("N", "W", G), ("N", "E", G)], &["E"]),
                stage(39.0, &[("S", "N", G), ("S", "E", G)], &["W"]),
                stage(34.0, &[("E", "W", G), ("E", "N", G), ("E", "S", P), ("W", "E", G), ("W", "S", G), ("W", "N", P)], &["N", "S"]),
            ],
            heads: vec![
                head("1", &[("N", "S"), ("N", "W"), ("N", "E")], true),
                head("2", &[("S", "N"), ("S", "E")], true),
                head("3", &[("E", "W"), ("E", "N"), ("E", "S")], false),
                head("4", &[("W", "E"), ("W", "S"), ("W", "N")], false),
            ],
            labels: Labels::SindCodes,
            fov_radius_m: 50.0,
            noise_sigma_m: 0.3,
            reports_speed: true,
            id_style: IdStyle::Prefixed,
        },
        // T junction: main road W–E (permissive left E→S), minor road S; 6 + 2 U-turns.
        "s9" => SiteSpec {
            id: "s9".into(),
            region: Some(DriverRegion::R1),
            demand: vec![
                ("W", "E", 345.0),
                ("W", "S", 85.0),
                ("W", "W", 15.0),
                ("E", "W", 335.0),
                ("E", "S", 90.0),
                ("E", "E", 15.0),
                ("S", "E", 100.0),
                ("S", "W", 95.0),
            ],
            demand_scale: 0.962,
            pedestrians: vec![("W", "E", 40.0), ("E", "W", 40.0), ("S", "E", 20.0), ("W", "S", 20.0)],
            cycle_s: 120.0,
            cycle_cov: 0.3,
            plan_block: 2,
            yellow_s: 4.0,
            all_red_s: 2.0,
            stages: vec![
                stage(66.0, &[("W", "E", G), ("W", "S", G), ("W", "W", G), ("E", "W", G), ("E", "S", P), ("E", "E", G)], &["S"]),
                stage(42.0, &[("S", "E", G), ("S", "W", G)], &["W", "E"]),
            ],
            heads: vec![
                head("1", &[("W", "E"), ("W", "S"), ("W", "W")], true),
                head("2", &[("E", "W"), ("E", "S"), ("E", "E")], false),
                head("3", &[("S", "E"), ("S", "W")], true),
            ],
            labels: Labels::SindCodes,
            fov_radius_m: 42.0,
            noise_sigma_m: 0.3,
            reports_speed: false,
            id_style: IdStyle::ClassSuffixed,
        },
        // 4-leg, main street W–E with a protected WB left (NEMA 1), a protected-permissive EB
        // left (NEMA 5, flashing yellow arrow), split-phased side street; 12 + 2 U-turns.
        "s10" => SiteSpec {
            id: "s10".into(),
            region: Some(DriverRegion::R1),
            demand: four_leg(&[
                ("W", 330.0, 60.0, 90.0, 12.0),
                ("E", 320.0, 55.0, 85.0, 12.0),
                ("N", 150.0, 50.0, 50.0, 0.0),
                ("S", 155.0, 45.0, 55.0, 0.0),
            ]),
            demand_scale: 1.011,
            pedestrians: ped_ring(&["N", "E", "S", "W"], 30.0),
            cycle_s: 117.0,
            cycle_cov: 0.3,
            plan_block: 2,
            yellow_s: 4.0,
            all_red_s: 2.0,
            stages: vec![
                stage(14.0, &[("W", "N", G), ("W", "W", G), ("E", "S", G), ("E", "E", G)], &[]),
                stage(40.0, &[("W", "E", G), ("W", "S", G), ("W", "N", P), ("W", "W", P), ("E", "W", G), ("E", "N", G)], &["N", "S"]),
                stage(20.0, &[("N", "S", G), ("N", "W", G), ("N", "E", G)], &["E"]),
                stage(19.0, &[("S", "N", G), ("S", "E", G), ("S", "W", G)], &["W"]),
            ],
            heads: vec![
                head("1", &[("E", "S"), ("E", "E")], true),
                head("2", &[("W", "E"), ("W", "S")], true),
                head("4", &[("N", "S"), ("N", "W"), ("N", "E")], true),
                Head { group: "5", movements: vec![("W", "N"), ("W", "W")], protected: true, fya: true },
                head("6", &[("E", "W"), ("E", "N")], true),
                head("8", &[("S", "N"), ("S", "E"), ("S", "W")], true),
            ],
            labels: Labels::Nema,
            fov_radius_m: 55.0,
            noise_sigma_m: 0.25,
            reports_speed: true,
            id_style: IdStyle::Hex,
        },
        // 5-leg high-volume arterial junction, dual lefts, fixed-time; 25 − 1 movements.
        "s22" => SiteSpec {
            id: "s22".into(),
            region: Some(DriverRegion::R2),
            demand: vec![
                ("N", "S", 1180.0),
                ("N", "W", 150.0),
                ("N", "E", 300.0),
                ("N", "X", 55.0),
                ("N", "N", 25.0),
                ("S", "N", 1160.0),
                ("S", "E", 150.0),
                ("S", "W", 290.0),
                ("S", "X", 55.0),
                ("S", "S", 25.0),
                ("E", "W", 560.0),
                ("E", "N", 120.0),
                ("E", "S", 190.0),
                ("E", "X", 40.0),
                ("E", "E", 20.0),
                ("W", "E", 560.0),
                ("W", "S", 120.0),
                ("W", "N", 190.0),
                ("W", "X", 40.0),
                ("W", "W", 20.0),
                ("X", "E", 20.0),
                ("X", "N", 20.0),
                ("X", "W", 20.0),
                ("X", "S", 20.0),
            ],
            demand_scale: 1.15,
            pedestrians: ped_ring(&["N", "E", "S", "W"], 35.0),
            cycle_s: 179.0,
            cycle_cov: 0.0,
            plan_block: 1,
            yellow_s: 4.0,
            all_red_s: 2.0,
            stages: vec![
                stage(28.0, &[("N", "E", G), ("N", "N", G), ("S", "W", G), ("S", "S", G)], &["X"]),
                stage(55.0, &[("N", "S", G), ("N", "W", G), ("N", "X", G), ("S", "N", G), ("S", "E", G), ("S", "X", G)], &["E", "W"]),
                stage(25.0, &[("E", "S", G), ("E", "X", G), ("E", "E", G), ("W", "N", G), ("W", "W", G)], &[]),
                stage(
                    47.0,
                    &[
                        ("E", "W", G),
                        ("E", "N", G),
                        ("W", "E", G),
                        ("W", "S", G),
                        ("W", "X", G),
                        ("X", "E", P),
                        ("X", "N", P),
                        ("X", "W", P),
                        ("X", "S", P),
                    ],
                    &["N", "S"],
                ),
            ],
            heads: vec![
                head("", &[("N", "E"), ("N", "N")], true),
                head("", &[("N", "S"), ("N", "W"), ("N", "X")], true),
                head("", &[("S", "W"), ("S", "S")], true),
                head("", &[("S", "N"), ("S", "E"), ("S", "X")], true),
                head("", &[("E", "S"), ("E", "X"), ("E", "E")], true),
                head("", &[("E", "W"), ("E", "N")], true),
                head("", &[("W", "N"), ("W", "W")], true),
                head("", &[("W", "E"), ("W", "S"), ("W", "X")], true),
                head("", &[("X", "E"), ("X", "N"), ("X", "W"), ("X", "S")], false),
            ],
            labels: Labels::SumoLetters,
            fov_radius_m: 80.0,
            noise_sigma_m: 0.35,
            reports_speed: true,
            id_style: IdStyle::Integer,
        },
        _ => return None,
    })
}

/// (through, right, left) exit legs of a 4-leg approach.
fn legs4(entry: &'static str) -> (&'static str, &'static str, &'static str) {
    match entry {
        "N" => ("S", "W", "E"),
        "S" => ("N", "E", "W"),
        "E" => ("W", "N", "S"),
        _ => ("E", "S", "N"),
    }
}

fn four_leg(rows: &[(&'static str, f64, f64, f64, f64)]) -> Vec<(&'static str, &'static str, f64)> {
    let mut out = Vec::new();
    for &(entry, through, right, left, uturn) in rows {
        let (th, r, l) = legs4(entry);
        for (exit, flow) in [(th, through), (r, right), (l, left), (entry, uturn)] {
            if flow > 0.0 {
                out.push((entry, exit, flow));
            }
        }
    }
    out
}

/// Pedestrians between neighbouring legs around the junction, both directions.
pub(super) fn ped_ring(legs: &[&'static str], per_pair: f64) -> Vec<(&'static str, &'static str, f64)> {
    let mut out = Vec::new();
    for i in 0..legs.len() {
        let (a, b) = (legs[i], legs[(i + 1) % legs.len()]);
        out.push((a, b, per_pair / 2.0));
        out.push((b, a, per_pair / 2.0));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_site_has_a_spec_and_definitions() {
        for id in SITE_IDS {
            let s = site(id).unwrap();
            assert!(s.definition_dir().join(format!("{id}.nod.xml")).exists());
            // every movement with demand is released in some stage and shown by exactly one head
            for &(a, b, _) in &s.demand {
                assert!(s.stages.iter().any(|st| st.movements.iter().any(|m| (m.0, m.1) == (a, b))), "{id} {a}-{b}");
                let heads = s.heads.iter().filter(|h| h.movements.contains(&(a, b))).count();
                assert_eq!(heads, 1, "{id} {a}-{b}");
            }
        }
        assert!(site("s99").is_none());
    }
}
