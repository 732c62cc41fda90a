//! The netconvert inputs of a randomized site: nodes, edges with turn bays and sidewalks, and lane connections.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use super::{LegDecl, RandomSite, crossing_turn, relative_deg};
use crate::benchmark::generate::{BenchError, io_err};
use crate::geometry::Turn;

/// Length of every leg from the centre, m.
const LEG_LENGTH_M: f64 = 200.0;
/// Where a turn bay starts, m from the centre.
const BAY_LENGTH_M: f64 = 60.0;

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
