//! SAE J2735 MAP (intersection geometry) in JSON: the USDOT ODE encoding
//! (`payload.data.intersections.intersectionGeometry[0]`) or the ODE GeoJSON converter's
//! ProcessedMap (`mapFeatureCollection.features`).
//!
//! Each lane is a node list: in the ODE form offsets in centimetres (`nodeXY1`…`nodeXY6`), the
//! first from the intersection's `refPoint`, each next from the previous node, or absolute
//! `nodeLatLon` degrees; in the processed form WGS84 positions. The site frame is the east-north
//! plane at `refPoint`, which is also the site's origin. An ingress lane's nodes run from its stop
//! line outward and an egress lane's from the intersection outward, so a movement's path is the
//! ingress lane reversed followed by the egress lane it `connectsTo`. The ingress lane's first
//! node carries the stop line (across the lane, `laneWidth` long), associated with the
//! connection's `signalGroup` (0, "not available", means none). Only vehicle lanes make
//! movements; `connectsTo` of egress lanes (encoders fill it with placeholders) is ignored.

use std::collections::BTreeMap;

use serde_json::Value;

use super::{MapError, MapImport, MapPath, MapStop, assemble, stop_across};
use crate::data::{CanonicalSignal, SignalMapping};
use crate::geometry::geo::GeoOrigin;

/// Lane width when the message gives none, metres (12 ft).
const DEFAULT_LANE_WIDTH_M: f64 = 3.66;

/// J2735 MovementPhaseState names (SPaT `eventState`, upper snake case as the ODE writes them)
/// and their numeric codes, mapped to canonical states. `PRE_MOVEMENT` (red-amber) is red; a
/// flashing caution is yellow; dark and unavailable are unknown.
pub fn phase_state_mapping() -> SignalMapping {
    use CanonicalSignal::*;
    let states = [
        ("UNAVAILABLE", Unknown),
        ("DARK", Unknown),
        ("STOP_THEN_PROCEED", Red),
        ("STOP_AND_REMAIN", Red),
        ("PRE_MOVEMENT", Red),
        ("PERMISSIVE_MOVEMENT_ALLOWED", PermissiveGreen),
        ("PROTECTED_MOVEMENT_ALLOWED", ProtectedGreen),
        ("PERMISSIVE_CLEARANCE", Yellow),
        ("PROTECTED_CLEARANCE", Yellow),
        ("CAUTION_CONFLICTING_TRAFFIC", Yellow),
    ];
    let default =
        states.iter().enumerate().flat_map(|(code, &(name, state))| [(name.to_string(), state), (code.to_string(), state)]).collect();
    SignalMapping { default, groups: BTreeMap::new() }
}

struct Connection {
    to_lane: u64,
    signal_group: Option<String>,
    element: String,
}

struct Lane {
    id: u64,
    element: String,
    vehicle: bool,
    ingress: bool,
    egress: bool,
    ingress_approach: Option<u64>,
    egress_approach: Option<u64>,
    points: Vec<[f64; 2]>,
    connections: Vec<Connection>,
}

struct Reader<'a> {
    file: &'a str,
}

impl Reader<'_> {
    fn err(&self, element: impl Into<String>, message: impl Into<String>) -> MapError {
        MapError::new(self.file, element, message)
    }

    fn field<'v>(&self, v: &'v Value, at: &str, key: &str) -> Result<&'v Value, MapError> {
        v.get(key).filter(|x| !x.is_null()).ok_or_else(|| self.err(format!("{at}.{key}"), "is missing"))
    }

    fn f64(&self, v: &Value, at: &str, key: &str) -> Result<f64, MapError> {
        self.field(v, at, key)?.as_f64().filter(|x| x.is_finite()).ok_or_else(|| self.err(format!("{at}.{key}"), "is not a finite number"))
    }

    fn opt_u64(&self, v: &Value, at: &str, key: &str) -> Result<Option<u64>, MapError> {
        match v.get(key) {
            None | Some(Value::Null) => Ok(None),
            Some(x) => x.as_u64().map(Some).ok_or_else(|| self.err(format!("{at}.{key}"), format!("is not a non-negative integer ({x})"))),
        }
    }

    fn flag(&self, v: &Value, at: &str, key: &str) -> Result<bool, MapError> {
        match v.get(key) {
            None | Some(Value::Null) => Ok(false),
            Some(x) => x.as_bool().ok_or_else(|| self.err(format!("{at}.{key}"), format!("is not a boolean ({x})"))),
        }
    }

    fn array<'v>(&self, v: &'v Value, at: &str, key: &str) -> Result<&'v Vec<Value>, MapError> {
        self.field(v, at, key)?.as_array().ok_or_else(|| self.err(format!("{at}.{key}"), "is not an array"))
    }

    fn origin(&self, ref_point: &Value, at: &str) -> Result<GeoOrigin, MapError> {
        let (lat, lon) = (self.f64(ref_point, at, "latitude")?, self.f64(ref_point, at, "longitude")?);
        GeoOrigin::new(lat, lon, at).map_err(|e| self.err(e.field, e.message))
    }

    /// The `connectsTo` entries of a lane (the ODE wraps the list in a `connectsTo` object).
    fn connections(&self, lane: &Value, at: &str) -> Result<Vec<Connection>, MapError> {
        let (list, at) = match lane.get("connectsTo") {
            None | Some(Value::Null) => return Ok(Vec::new()),
            Some(Value::Object(o)) => (o.get("connectsTo"), format!("{at}.connectsTo.connectsTo")),
            Some(other) => (Some(other), format!("{at}.connectsTo")),
        };
        let Some(list) = list.filter(|l| !l.is_null()) else { return Ok(Vec::new()) };
        let list = list.as_array().ok_or_else(|| self.err(&at, "is not an array"))?;
        list.iter()
            .enumerate()
            .map(|(j, c)| {
                let at = format!("{at}[{j}]");
                let lane = self.field(c, &at, "connectingLane")?;
                let to_lane = self
                    .opt_u64(lane, &format!("{at}.connectingLane"), "lane")?
                    .ok_or_else(|| self.err(format!("{at}.connectingLane.lane"), "is missing"))?;
                let remote = c.get("remoteIntersection").is_some_and(|r| !r.is_null());
                if remote {
                    return Err(self.err(
                        format!("{at}.remoteIntersection"),
                        "connections to another intersection are not supported; register each intersection alone",
                    ));
                }
                let signal_group = self.opt_u64(c, &at, "signalGroup")?.filter(|&g| g != 0).map(|g| g.to_string());
                Ok(Connection { to_lane, signal_group, element: at })
            })
            .collect()
    }

    /// A lane of the ODE form: its nodes as local points.
    fn ode_lane(&self, lane: &Value, at: &str, origin: &GeoOrigin) -> Result<Lane, MapError> {
        let id = self.opt_u64(lane, at, "laneID")?.ok_or_else(|| self.err(format!("{at}.laneID"), "is missing"))?;
        let attrs_at = format!("{at}.laneAttributes");
        let attrs = self.field(lane, at, "laneAttributes")?;
        let dir = self.field(attrs, &attrs_at, "directionalUse")?;
        let dir_at = format!("{attrs_at}.directionalUse");
        let types = self
            .field(attrs, &attrs_at, "laneType")?
            .as_object()
            .ok_or_else(|| self.err(format!("{attrs_at}.laneType"), "is not an object"))?;
        const TYPES: [&str; 8] = ["vehicle", "crosswalk", "bikeLane", "sidewalk", "median", "striping", "trackedVehicle", "parking"];
        let mut kind = None;
        for (k, _) in types.iter().filter(|(_, v)| !v.is_null()) {
            if !TYPES.contains(&k.as_str()) {
                return Err(self.err(format!("{attrs_at}.laneType.{k}"), format!("unknown lane type (known: {})", TYPES.join(", "))));
            }
            kind = Some(k.as_str());
        }
        let kind = kind.ok_or_else(|| self.err(format!("{attrs_at}.laneType"), "names no lane type"))?;
        let list_at = format!("{at}.nodeList");
        let list = self.field(lane, at, "nodeList")?;
        if list.get("computed").is_some_and(|c| !c.is_null()) {
            return Err(self.err(format!("{list_at}.computed"), "computed lanes are not supported; give the lane's nodes"));
        }
        let mut points = Vec::new();
        let mut at_cm = [0.0f64; 2];
        for (k, node) in self.array(list, &list_at, "nodes")?.iter().enumerate() {
            let node_at = format!("{list_at}.nodes[{k}].delta");
            let delta = self
                .field(node, &format!("{list_at}.nodes[{k}]"), "delta")?
                .as_object()
                .ok_or_else(|| self.err(&node_at, "is not an object"))?;
            let mut set = delta.iter().filter(|(_, v)| !v.is_null());
            let (Some((key, value)), None) = (set.next(), set.next()) else {
                return Err(self.err(&node_at, "must give exactly one of nodeXY1…nodeXY6, nodeLatLon"));
            };
            let value_at = format!("{node_at}.{key}");
            match key.as_str() {
                "nodeXY1" | "nodeXY2" | "nodeXY3" | "nodeXY4" | "nodeXY5" | "nodeXY6" => {
                    at_cm[0] += self.f64(value, &value_at, "x")?;
                    at_cm[1] += self.f64(value, &value_at, "y")?;
                    points.push([at_cm[0] / 100.0, at_cm[1] / 100.0]);
                }
                "nodeLatLon" => {
                    let p = origin.to_local(self.f64(value, &value_at, "lat")?, self.f64(value, &value_at, "lon")?);
                    at_cm = [p[0] * 100.0, p[1] * 100.0];
                    points.push(p);
                }
                other => return Err(self.err(&value_at, format!("unknown node offset {other:?} (nodeXY1…nodeXY6, nodeLatLon)"))),
            }
        }
        Ok(Lane {
            id,
            element: at.to_string(),
            vehicle: kind == "vehicle",
            ingress: self.flag(dir, &dir_at, "ingressPath")?,
            egress: self.flag(dir, &dir_at, "egressPath")?,
            ingress_approach: self.opt_u64(lane, at, "ingressApproach")?,
            egress_approach: self.opt_u64(lane, at, "egressApproach")?,
            points,
            connections: self.connections(lane, at)?,
        })
    }

    /// A lane feature of the processed form: its WGS84 positions as local points.
    fn processed_lane(&self, feature: &Value, at: &str, origin: &GeoOrigin) -> Result<Lane, MapError> {
        let props_at = format!("{at}.properties");
        let props = self.field(feature, at, "properties")?;
        let coords_at = format!("{at}.geometry.coordinates");
        let geometry = self.field(feature, at, "geometry")?;
        let points = self
            .array(geometry, &format!("{at}.geometry"), "coordinates")?
            .iter()
            .enumerate()
            .map(|(k, c)| match c.as_array().map(|a| a.iter().map(Value::as_f64).collect::<Vec<_>>()).as_deref() {
                Some([Some(lon), Some(lat), ..]) if lon.is_finite() && lat.is_finite() => Ok(origin.to_local(*lat, *lon)),
                _ => Err(self.err(format!("{coords_at}[{k}]"), "is not a [longitude, latitude] position")),
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Lane {
            id: self.opt_u64(props, &props_at, "laneId")?.ok_or_else(|| self.err(format!("{props_at}.laneId"), "is missing"))?,
            element: at.to_string(),
            vehicle: true,
            ingress: self.flag(props, &props_at, "ingressPath")?,
            egress: self.flag(props, &props_at, "egressPath")?,
            ingress_approach: self.opt_u64(props, &props_at, "ingressApproach")?.filter(|&a| a != 0),
            egress_approach: self.opt_u64(props, &props_at, "egressApproach")?.filter(|&a| a != 0),
            points,
            connections: self.connections(props, &props_at)?,
        })
    }

    /// The lanes, the origin and the lane width of either form.
    fn lanes(&self, doc: &Value) -> Result<(Vec<Lane>, GeoOrigin, f64), MapError> {
        if let Some(collection) = doc.get("mapFeatureCollection") {
            let features = self.array(collection, "mapFeatureCollection", "features")?;
            let first = features.first().ok_or_else(|| self.err("mapFeatureCollection.features", "is empty"))?;
            let props_at = "mapFeatureCollection.features[0].properties";
            let props = self.field(first, "mapFeatureCollection.features[0]", "properties")?;
            let origin = self.origin(self.field(props, props_at, "refPoint")?, &format!("{props_at}.refPoint"))?;
            let width = props.get("laneWidth").and_then(Value::as_f64).map_or(DEFAULT_LANE_WIDTH_M, |cm| cm / 100.0);
            let lanes = features
                .iter()
                .enumerate()
                .map(|(i, f)| self.processed_lane(f, &format!("mapFeatureCollection.features[{i}]"), &origin))
                .collect::<Result<_, _>>()?;
            return Ok((lanes, origin, width));
        }
        let at = "payload.data.intersections.intersectionGeometry";
        let list = doc
            .pointer("/payload/data/intersections/intersectionGeometry")
            .and_then(Value::as_array)
            .ok_or_else(|| self.err(at, "is missing: neither an ODE MAP message nor a ProcessedMap (mapFeatureCollection)"))?;
        let [intersection] = list.as_slice() else {
            return Err(self.err(at, format!("holds {} intersections; register one site per intersection", list.len())));
        };
        let at = format!("{at}[0]");
        let origin = self.origin(self.field(intersection, &at, "refPoint")?, &format!("{at}.refPoint"))?;
        let width = intersection.get("laneWidth").and_then(Value::as_f64).map_or(DEFAULT_LANE_WIDTH_M, |cm| cm / 100.0);
        let lane_set = self.field(intersection, &at, "laneSet")?;
        let lanes_at = format!("{at}.laneSet.GenericLane");
        let lanes = self
            .array(lane_set, &format!("{at}.laneSet"), "GenericLane")?
            .iter()
            .enumerate()
            .map(|(i, l)| self.ode_lane(l, &format!("{lanes_at}[{i}]"), &origin))
            .collect::<Result<_, _>>()?;
        Ok((lanes, origin, width))
    }
}

fn leg(approach: Option<u64>, lane: u64) -> String {
    approach.map_or_else(|| format!("lane{lane}"), |a| format!("A{a}"))
}

/// Reads a J2735 MAP message (JSON) as site `site_id`'s geometry and origin.
pub fn import(site_id: &str, file: &str, bytes: &[u8]) -> Result<MapImport, MapError> {
    let r = Reader { file };
    let doc: Value =
        serde_json::from_slice(bytes).map_err(|e| r.err(format!("line {} column {}", e.line(), e.column()), format!("not JSON: {e}")))?;
    let (lanes, origin, width_m) = r.lanes(&doc)?;
    let mut by_id: BTreeMap<u64, &Lane> = BTreeMap::new();
    for lane in &lanes {
        if lane.points.len() < 2 {
            return Err(r.err(&lane.element, format!("lane {} has {} node(s); a lane needs at least two", lane.id, lane.points.len())));
        }
        if by_id.insert(lane.id, lane).is_some() {
            return Err(r.err(format!("{}.laneID", lane.element), format!("duplicate lane id {}", lane.id)));
        }
    }
    let (mut paths, mut stops) = (Vec::new(), Vec::new());
    let mut notes = Vec::new();
    for lane in lanes.iter().filter(|l| l.ingress && l.vehicle) {
        // One stop line per (ingress lane, signal group).
        let mut groups: BTreeMap<Option<String>, Vec<usize>> = BTreeMap::new();
        for c in &lane.connections {
            let exit = by_id.get(&c.to_lane).ok_or_else(|| {
                r.err(
                    format!("{}.connectingLane.lane", c.element),
                    format!("lane {} connects to lane {}, which the map does not describe", lane.id, c.to_lane),
                )
            })?;
            if !exit.vehicle || !exit.egress {
                return Err(r.err(
                    format!("{}.connectingLane.lane", c.element),
                    format!("lane {} connects to lane {}, which is not a vehicle egress lane", lane.id, c.to_lane),
                ));
            }
            groups.entry(c.signal_group.clone()).or_default().push(paths.len());
            paths.push(MapPath {
                entry_lane: lane.id.to_string(),
                exit_lane: exit.id.to_string(),
                entry_leg: leg(lane.ingress_approach, lane.id),
                exit_leg: leg(exit.egress_approach, exit.id),
                polyline: lane.points.iter().rev().chain(exit.points.iter()).copied().collect(),
            });
        }
        if lane.connections.is_empty() {
            notes.push(format!("{}: ingress lane {} connects to no lane; no movement", lane.element, lane.id));
        }
        let (stop, next) = (lane.points[0], lane.points[1]);
        for (signal_group, ids) in groups {
            let segment = stop_across(stop, [stop[0] - next[0], stop[1] - next[1]], width_m);
            stops.push(MapStop { segment, paths: ids, signal_group });
        }
    }
    if paths.is_empty() {
        return Err(r.err("lanes", "no vehicle ingress lane connects to an egress lane: the map describes no movement"));
    }
    let geometry = assemble(site_id, file, &paths, &stops, phase_state_mapping())?;
    Ok(MapImport { geometry, origin: Some(origin), notes })
}

#[cfg(test)]
mod tests {
    use super::super::fixture;
    use super::*;
    use crate::geometry::Turn;

    #[test]
    fn ode_map_gives_one_movement_per_connection_and_a_stop_line_per_signal_group() {
        let m = import("k", "valid.map.json", &fixture("valid.map.json")).unwrap();
        let g = &m.geometry;
        // 17 vehicle ingress lanes (approaches 1, 3, 5, 7), each with one connection.
        assert_eq!(g.movements.len(), 17);
        assert_eq!(g.stop_lines.len(), 17);
        // The four right turns (lanes 1, 8, 14, 21) carry signalGroup 0: not available.
        assert_eq!(g.stop_lines.iter().filter(|s| s.signal_group.is_some()).count(), 13);
        let groups: std::collections::BTreeSet<_> = g.stop_lines.iter().filter_map(|s| s.signal_group.as_deref()).collect();
        assert_eq!(groups.into_iter().collect::<Vec<_>>(), ["1", "2", "3", "4", "5", "6", "7", "8"]);
        assert_eq!(g.signal_group_of("2-19"), Some("4"));
        assert_eq!(g.signal_group_of("1-28"), None);
        // Lane 2 (approach 1, east) goes straight west to lane 19; lane 1 turns right, lane 4 left.
        let turn = |id: &str| g.movement(id).unwrap().turn;
        assert_eq!((turn("2-19"), turn("1-28"), turn("4-12")), (Turn::Through, Turn::Right, Turn::Left));
        let o = m.origin.unwrap();
        assert_eq!((o.lat_deg, o.lon_deg), (39.5952649, -105.0914122));
        // Lane 2's stop-line node is 2225 cm east, 808 cm north of refPoint; the ODE's own
        // converter places it at (-105.09115232580189, 39.59533762007272), 7 cm east of the
        // exact tangent-plane position (it projects on a sphere).
        assert_eq!(g.stop_lines[0].movement_ids, ["2-19"]);
        let seg = g.stop_lines[0].segment;
        assert!((crate::geometry::path::dist(seg[0], seg[1]) - 3.66).abs() < 1e-9, "laneWidth 366 cm");
        let mid = [(seg[0][0] + seg[1][0]) / 2.0, (seg[0][1] + seg[1][1]) / 2.0];
        assert!((mid[0] - 22.25).abs() < 1e-9 && (mid[1] - 8.08).abs() < 1e-9, "{mid:?}");
        let [lon, lat] = o.to_wgs84(mid);
        let converter = o.to_local(39.59533762007272, -105.09115232580189);
        assert!((converter[0] - mid[0]).hypot(converter[1] - mid[1]) < 0.1, "({lon}, {lat}) vs the converter's {converter:?}");
    }

    #[test]
    fn processed_map_names_the_lane_it_lacks() {
        let e = import("k", "sample.processed-map.json", &fixture("sample.processed-map.json")).unwrap_err();
        assert_eq!(e.file, "sample.processed-map.json");
        assert_eq!(e.element, "mapFeatureCollection.features[0].properties.connectsTo[0].connectingLane.lane");
        assert!(e.message.contains("lane 19"), "{e}");
    }

    #[test]
    fn bad_messages_name_file_and_element() {
        let mut doc: Value = serde_json::from_slice(&fixture("valid.map.json")).unwrap();
        let lane = "/payload/data/intersections/intersectionGeometry/0/laneSet/GenericLane/0";
        doc.pointer_mut(&format!("{lane}/laneAttributes/laneType")).unwrap()["hovercraft"] = serde_json::json!({});
        let e = import("k", "m.json", doc.to_string().as_bytes()).unwrap_err();
        assert_eq!(
            e.element,
            "payload.data.intersections.intersectionGeometry[0].laneSet.GenericLane[0].laneAttributes.laneType.hovercraft"
        );
        assert!(e.message.contains("unknown lane type"), "{e}");

        let mut doc: Value = serde_json::from_slice(&fixture("valid.map.json")).unwrap();
        doc.pointer_mut(&format!("{lane}/nodeList/nodes/1/delta/nodeXY6")).unwrap()["x"] = serde_json::json!("east");
        let e = import("k", "m.json", doc.to_string().as_bytes()).unwrap_err();
        assert_eq!(
            e.element,
            "payload.data.intersections.intersectionGeometry[0].laneSet.GenericLane[0].nodeList.nodes[1].delta.nodeXY6.x"
        );

        let e = import("k", "m.json", b"{\"payload\": 1").unwrap_err();
        assert!(e.element.starts_with("line 1"), "{e}");
        assert_eq!(e.to_string().split(':').next(), Some("m.json"));
    }
}
