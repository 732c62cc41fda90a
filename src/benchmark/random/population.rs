//! The driver mix of a randomized site: its car-following models and their SUMO vType attributes.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::DriverDecl;
use crate::benchmark::generate::Population;
use crate::data::AgentClass;
use crate::data::sumo::ClassMap;

/// The driver mix: 1–3 car-following models for cars, one for trucks (4 % of vehicles).
pub(super) fn draw_population(id: &str, rng: &mut ChaCha8Rng) -> (Population, Vec<DriverDecl>) {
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
