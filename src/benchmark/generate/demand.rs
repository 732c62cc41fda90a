//! The demand: each region's road-user types, a site's population, and the routes file of its flows.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use super::{BenchError, io_err};
use crate::benchmark::sites::{DriverRegion, SiteSpec};
use crate::data::AgentClass;
use crate::data::sumo::ClassMap;

/// One simulated vehicle or pedestrian type: SUMO id, class, body length (m, `None` for
/// pedestrians, whose SUMO position is their centre) and the remaining SUMO attributes.
struct VType {
    id: &'static str,
    class: AgentClass,
    length_m: Option<f64>,
    attrs: &'static str,
}

/// The demand's road-user types of a region, each class once (so a sensed track's class names
/// its body length), and the vehicle mix.
fn vtype_table(region: DriverRegion) -> (&'static [VType], &'static str) {
    use AgentClass::*;
    match region {
        DriverRegion::R1 => (
            &[
                VType {
                    id: "r1_car",
                    class: Car,
                    length_m: Some(4.6),
                    attrs: r#"vClass="passenger" carFollowModel="Krauss" accel="2.6" decel="4.5" emergencyDecel="9" sigma="0.5" tau="1.0" minGap="2.5" speedFactor="normc(1.0,0.1,0.6,1.5)" jmTimegapMinor="1.2" impatience="0.2" lcStrategic="1.0" lcCooperative="1.0""#,
                },
                VType {
                    id: "r1_truck",
                    class: Truck,
                    length_m: Some(10.5),
                    attrs: r#"vClass="truck" carFollowModel="Krauss" accel="1.3" decel="4.0" emergencyDecel="7" sigma="0.5" tau="1.4" minGap="3.0" speedFactor="normc(0.9,0.05,0.6,1.2)" jmTimegapMinor="1.8" impatience="0.1""#,
                },
                VType {
                    id: "r1_bus",
                    class: Bus,
                    length_m: Some(12.0),
                    attrs: r#"vClass="bus" carFollowModel="Krauss" accel="1.2" decel="4.0" emergencyDecel="7" sigma="0.4" tau="1.5" minGap="3.0" speedFactor="normc(0.9,0.05,0.6,1.2)" jmTimegapMinor="1.8""#,
                },
                VType {
                    id: "r1_moto",
                    class: Motorcycle,
                    length_m: Some(2.2),
                    attrs: r#"vClass="motorcycle" carFollowModel="Krauss" accel="4.0" decel="6.0" emergencyDecel="9" sigma="0.6" tau="0.8" minGap="1.5" speedFactor="normc(1.05,0.1,0.6,1.5)" jmTimegapMinor="0.9" impatience="0.4""#,
                },
                VType {
                    id: "r1_ped",
                    class: Pedestrian,
                    length_m: None,
                    attrs: r#"vClass="pedestrian" speedFactor="normc(1.0,0.12,0.6,1.5)""#,
                },
            ],
            r#"<vTypeDistribution id="r1_mix" vTypes="r1_car r1_truck r1_bus r1_moto" probabilities="0.90 0.05 0.02 0.03"/>"#,
        ),
        DriverRegion::R2 => (
            &[
                VType {
                    id: "r2_car",
                    class: Car,
                    length_m: Some(4.8),
                    attrs: r#"vClass="passenger" carFollowModel="W99" cc1="0.9" cc2="6.0" cc3="-8.0" cc4="-0.35" cc5="0.35" cc6="11.44" cc7="0.25" cc8="3.0" cc9="1.5" accel="3.0" decel="5.0" emergencyDecel="9" minGap="2.0" speedFactor="normc(1.12,0.12,0.6,1.6)" jmTimegapMinor="0.7" impatience="0.6" lcAssertive="1.5" lcSpeedGain="1.5""#,
                },
                VType {
                    id: "r2_truck",
                    class: Truck,
                    length_m: Some(12.0),
                    attrs: r#"vClass="truck" carFollowModel="W99" cc1="1.4" cc2="8.0" accel="1.4" decel="4.0" emergencyDecel="7" minGap="3.0" speedFactor="normc(0.95,0.06,0.6,1.2)" jmTimegapMinor="1.4" impatience="0.3""#,
                },
                VType {
                    id: "r2_bus",
                    class: Bus,
                    length_m: Some(12.5),
                    attrs: r#"vClass="bus" carFollowModel="W99" cc1="1.5" cc2="8.0" accel="1.2" decel="4.0" emergencyDecel="7" minGap="3.0" speedFactor="normc(0.9,0.05,0.6,1.2)" jmTimegapMinor="1.5""#,
                },
                VType {
                    id: "r2_moto",
                    class: Motorcycle,
                    length_m: Some(2.2),
                    attrs: r#"vClass="motorcycle" carFollowModel="W99" cc1="0.7" cc2="4.0" accel="4.5" decel="6.5" emergencyDecel="9" minGap="1.5" speedFactor="normc(1.2,0.12,0.6,1.7)" jmTimegapMinor="0.6" impatience="0.7""#,
                },
                VType {
                    id: "r2_ped",
                    class: Pedestrian,
                    length_m: None,
                    attrs: r#"vClass="pedestrian" speedFactor="normc(1.05,0.15,0.6,1.6)""#,
                },
            ],
            r#"<vTypeDistribution id="r2_mix" vTypes="r2_car r2_truck r2_bus r2_moto" probabilities="0.84 0.09 0.03 0.04"/>"#,
        ),
    }
}

/// A site's road users as SUMO types: the vType XML (with a vehicle distribution and a
/// pedestrian type), the type → class map and the class → body length.
pub struct Population {
    /// `<vType>` and `<vTypeDistribution>` elements.
    pub xml: String,
    /// Id of the vehicle distribution.
    pub mix_id: String,
    /// Id of the pedestrian type.
    pub ped_id: String,
    /// SUMO type → class.
    pub classes: ClassMap,
    /// Class → body length, m.
    pub lengths: BTreeMap<AgentClass, f64>,
}

/// The population of one of the paper's regions.
pub(super) fn vtypes(region: DriverRegion) -> Population {
    let (table, mix) = vtype_table(region);
    let mut xml = String::new();
    for v in table {
        let length = v.length_m.map(|l| format!(r#" length="{l}""#)).unwrap_or_default();
        let _ = writeln!(xml, r#"    <vType id="{}" {}{length}/>"#, v.id, v.attrs);
    }
    let _ = writeln!(xml, "    {mix}");
    let classes = table.iter().map(|v| (v.id.to_string(), v.class)).collect();
    let lengths = table.iter().filter_map(|v| Some((v.class, v.length_m?))).collect();
    let prefix = if region == DriverRegion::R1 { "r1" } else { "r2" };
    Population { xml, mix_id: format!("{prefix}_mix"), ped_id: format!("{prefix}_ped"), classes, lengths }
}

/// The demand file of a site.
pub(super) fn routes_xml(spec: &SiteSpec, end_s: f64, def_dir: &Path, population: &Population) -> Result<String, BenchError> {
    let edg_path = def_dir.join(format!("{}.edg.xml", spec.id));
    let edges = std::fs::read_to_string(&edg_path).map_err(|e| io_err(&edg_path, e))?;
    let entry_edge = |leg: &str| {
        if edges.contains(&format!("id=\"{leg}_up\"")) { format!("{leg}_up") } else { format!("{leg}_in") }
    };
    let (mix, ped) = (&population.mix_id, &population.ped_id);
    let mut x = String::from("<routes>\n");
    x.push_str(&population.xml);
    for &(a, b, flow) in &spec.demand {
        let rate = flow * spec.demand_scale / 3600.0;
        let _ = writeln!(
            x,
            r#"    <flow id="{a}-{b}" type="{mix}" begin="0" end="{end_s:.1}" period="exp({rate:.6})" from="{}" to="{b}_out" departLane="best" departSpeed="desired"/>"#,
            entry_edge(a)
        );
    }
    for &(a, b, flow) in &spec.pedestrians {
        let rate = flow / 3600.0;
        let _ = writeln!(
            x,
            r#"    <personFlow id="p{a}-{b}" type="{ped}" begin="0" end="{end_s:.1}" period="exp({rate:.6})" departPos="random"><walk from="{a}_out" to="{b}_out" arrivalPos="random"/></personFlow>"#
        );
    }
    x.push_str("</routes>\n");
    Ok(x)
}
