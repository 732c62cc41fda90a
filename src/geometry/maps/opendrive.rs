//! OpenDRIVE maps (`.xodr`), read by the `xodr` crate into a lane graph.
//!
//! **The junction.** A site is one intersection: the OpenDRIVE junction with the most drivable
//! connecting lanes (the dead-end "junctions" exporters such as netconvert write at the far ends
//! of the legs have one or two). Its lanes are the lanes of the roads whose `junction` attribute
//! names it.
//!
//! **Movements.** Every chain of the junction's drivable lanes from a lane outside the junction
//! (the entry) to a lane outside it (the exit) is a movement, as the junction's `<connection>`s
//! and `<laneLink>`s join them. Its path is up to [`APPROACH_M`] of the entry lane and the lanes
//! before it, the connecting lanes, and up to [`APPROACH_M`] of the exit lane and the lanes after
//! it, in the direction of travel. Lanes are named `<road id>:<lane id>` (with `@<section>` for a
//! road's second and later lane sections); the leg of a lane is its road.
//!
//! **Stop lines and signal groups.** A dynamic signal (`dynamic="yes"`) valid for a movement's
//! entry lane stops it where the signal takes effect, across the lane, as wide as the lane. When
//! several dynamic signals are valid for one lane, a turn arrow (`type` 1000011, `subtype` 10
//! left, 20 right, 30 straight, 40 straight or left, 50 straight or right) that matches the
//! movement's turn wins over a plain light (`type` 1000001, else any other dynamic signal but a
//! pedestrian's, 1000002, or a cyclist's, 1000007); a U-turn takes the plain light. The signal group is
//! the signal's `id` (netconvert writes `<traffic light>_<link index>`, one per SUMO link).
//! Controllers group signals that switch together, but exporters put a whole intersection in
//! one, so they are reported in the notes, not used as groups.
//!
//! **Georeference.** With a `<geoReference>` PROJ string (a projected frame) and the header's
//! `<offset>` (map frame → PROJ frame: turn by `hdg`, then add `x`, `y`), every vertex is taken
//! to WGS84 and onto the east-north plane at the map's own (0, 0), which becomes the site's
//! origin; an origin given by the caller is an error, as for a J2735 MAP. Without a
//! `<geoReference>` the map's own metres are the site frame, with no origin unless the caller
//! gives one.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use xodr::{Direction, LaneId, Layer, RoadNetwork, Signal};

use super::{MapError, MapImport, MapOptions, MapPath, MapStop, assemble};
use crate::data::SignalMapping;
use crate::geometry::Turn;
use crate::geometry::geo::{GeoOrigin, ProjectedFrame};
use crate::geometry::path;

/// How far a movement's path reaches back along its entry lanes and on along its exit lanes,
/// metres.
pub const APPROACH_M: f64 = 50.0;
/// OpenDRIVE's catalogue type of a turn-arrow traffic light.
const ARROW_LIGHT: &str = "1000011";
/// Its type of a plain three-light vehicle signal.
const VEHICLE_LIGHT: &str = "1000001";
/// Its types of lights for pedestrians and cyclists, which govern no vehicle movement.
const NON_VEHICLE_LIGHTS: [&str; 2] = ["1000002", "1000007"];

/// A drivable lane's travel-order centreline (site frame) and what the importer needs of it.
struct LaneInfo {
    name: String,
    leg: String,
    in_junction: bool,
    centre: Vec<[f64; 2]>,
    width_m: f64,
}

/// Reads an OpenDRIVE map as site `site_id`'s geometry and origin.
pub fn import(site_id: &str, file: &str, bytes: &[u8], options: MapOptions) -> Result<MapImport, MapError> {
    let text = std::str::from_utf8(bytes).map_err(|e| MapError::new(file, "document", format!("not UTF-8: {e}")))?;
    let (net, provenance) = xodr::load_str_with_provenance(text).map_err(|e| MapError::new(file, "document", e.to_string()))?;
    let mut notes: Vec<String> = provenance.warnings.iter().take(5).map(|w| format!("xodr: {w:?}")).collect();
    let (origin, to_site) = frame(&net, file, options)?;
    let lane_names: HashMap<LaneId, String> = provenance
        .lanes
        .iter()
        .map(|p| {
            (p.lane, if p.section == 0 { format!("{}:{}", p.road_id, p.od_id) } else { format!("{}:{}@{}", p.road_id, p.od_id, p.section) })
        })
        .collect();
    let mut lanes: HashMap<LaneId, LaneInfo> = HashMap::new();
    let mut junction_lanes: BTreeMap<String, Vec<LaneId>> = BTreeMap::new();
    for lane in net.lanes().iter().filter(|l| l.kind.is_drivable() && l.layer == Layer::Permanent) {
        let road = net.road_lane(lane.id).and_then(|rl| net.road(rl.road));
        let (Some(road), Some(name)) = (road, lane_names.get(&lane.id)) else { continue };
        let mut centre: Vec<[f64; 2]> = lane.center.points().iter().map(|p| to_site([f64::from(p.x), f64::from(p.y)])).collect();
        if lane.direction == Direction::Backward {
            centre.reverse();
        }
        if let Some(j) = road.junction() {
            junction_lanes.entry(j.to_string()).or_default().push(lane.id);
        }
        let info = LaneInfo {
            name: name.clone(),
            leg: road.od_id().to_string(),
            in_junction: road.junction().is_some(),
            centre,
            width_m: f64::from(lane.width),
        };
        lanes.insert(lane.id, info);
    }
    let Some((junction, _)) = junction_lanes.iter().max_by_key(|(id, l)| (l.len(), std::cmp::Reverse(id.as_str()))) else {
        return Err(MapError::new(file, "junctions", "the map has no junction with a drivable connecting lane"));
    };
    let junction = junction.clone();
    let paths = movements(&net, &lanes, &junction);
    if paths.is_empty() {
        return Err(MapError::new(
            file,
            format!("junction {junction}"),
            "no connecting lane joins a lane before the junction to one after it",
        ));
    }
    let controllers: Vec<String> = provenance.controllers.iter().map(|c| c.od_id.clone()).collect();
    if !controllers.is_empty() {
        notes.push(format!("controllers {} group signals; the signal ids are the groups", controllers.join(", ")));
    }
    let signal_ids: HashMap<xodr::SignalId, String> = provenance.signals.iter().map(|s| (s.signal, s.od_id.clone())).collect();
    let stops = stop_lines(&net, &lanes, &paths, &signal_ids, &to_site, &mut notes);
    let map_paths: Vec<MapPath> = paths.into_iter().map(|p| p.path).collect();
    let geometry = assemble(site_id, file, &map_paths, &stops, SignalMapping::default())?;
    Ok(MapImport { geometry, origin, notes })
}

/// The site's origin and the map → site frame conversion (see the module doc).
fn frame(net: &RoadNetwork, file: &str, options: MapOptions) -> Result<(Option<GeoOrigin>, Box<dyn Fn([f64; 2]) -> [f64; 2]>), MapError> {
    let geo = net.geo_reference();
    let Some(proj) = geo.proj.as_deref().map(str::trim).filter(|p| !p.is_empty()) else {
        return Ok((options.origin, Box::new(|p| p)));
    };
    if options.origin.is_some() {
        return Err(MapError::new(file, "origin", "the map is georeferenced (<geoReference>); give no other origin"));
    }
    let (offset_m, hdg_rad) = geo.offset.map_or(([0.0, 0.0], 0.0), |o| ([o.x, o.y], o.hdg));
    let frame = ProjectedFrame::new(proj, offset_m, hdg_rad).map_err(|e| MapError::new(file, "header.geoReference", e))?;
    let (origin, to_plane) = frame.tangent_plane().map_err(|e| MapError::new(file, "header.geoReference", e))?;
    Ok((Some(origin), Box::new(to_plane)))
}

/// A movement's path with the lane it enters the junction from and its turn.
struct FoundPath {
    path: MapPath,
    entry: LaneId,
    turn: Turn,
}

/// Every entry → connecting lanes → exit chain through `junction`.
fn movements(net: &RoadNetwork, lanes: &HashMap<LaneId, LaneInfo>, junction: &str) -> Vec<FoundPath> {
    let in_this = |id: &LaneId| {
        lanes.get(id).is_some_and(|l| l.in_junction)
            && net.road_lane(*id).and_then(|r| net.road(r.road)).and_then(|r| r.junction()) == Some(junction)
    };
    let outside = |id: &LaneId| lanes.get(id).is_some_and(|l| !l.in_junction);
    let mut found = Vec::new();
    let mut entries: Vec<(LaneId, LaneId)> = Vec::new();
    for (&id, _) in lanes.iter().filter(|(id, _)| in_this(id)) {
        for pred in net.lane(id).map(|l| l.predecessors.clone()).unwrap_or_default() {
            if outside(&pred) {
                entries.push((pred, id));
            }
        }
    }
    entries.sort_by(|a, b| (&lanes[&a.0].name, &lanes[&a.1].name).cmp(&(&lanes[&b.0].name, &lanes[&b.1].name)));
    for (entry, first) in entries {
        let approach = reach(net, lanes, entry, false);
        // Depth-first along the junction's lanes; a chain ends at the first lane outside it.
        let mut stack = vec![vec![first]];
        while let Some(chain) = stack.pop() {
            let last = *chain.last().unwrap();
            for next in net.lane(last).map(|l| l.successors.clone()).unwrap_or_default() {
                if outside(&next) {
                    let onward = reach(net, lanes, next, true);
                    let polyline: Vec<[f64; 2]> =
                        approach.iter().chain(&chain).chain(&onward).flat_map(|id| lanes[id].centre.iter().copied()).collect();
                    let polyline = trim(polyline, &lanes[&entry].centre, &lanes[&next].centre);
                    let path = MapPath {
                        entry_lane: lanes[&entry].name.clone(),
                        exit_lane: lanes[&next].name.clone(),
                        entry_leg: lanes[&entry].leg.clone(),
                        exit_leg: lanes[&next].leg.clone(),
                        polyline,
                    };
                    let turn = path.turn();
                    found.push(FoundPath { path, entry, turn });
                } else if in_this(&next) && !chain.contains(&next) {
                    let mut longer = chain.clone();
                    longer.push(next);
                    stack.push(longer);
                }
            }
        }
    }
    found
}

/// The lanes outside any junction that lead to `from` (`forward = false`, ending with `from`) or
/// on from it (`forward = true`, starting with it), until [`APPROACH_M`] is covered.
fn reach(net: &RoadNetwork, lanes: &HashMap<LaneId, LaneInfo>, from: LaneId, forward: bool) -> Vec<LaneId> {
    let mut out = vec![from];
    let mut covered = path::length(&lanes[&from].centre);
    let mut at = from;
    while covered < APPROACH_M {
        let Some(lane) = net.lane(at) else { break };
        let links = if forward { &lane.successors } else { &lane.predecessors };
        let Some(&next) = links.iter().find(|id| lanes.get(id).is_some_and(|l| !l.in_junction) && !out.contains(id)) else { break };
        covered += path::length(&lanes[&next].centre);
        out.push(next);
        at = next;
    }
    if !forward {
        out.reverse();
    }
    out
}

/// `polyline` with the part of the approach before the last [`APPROACH_M`] of the entry side and
/// the part after the first [`APPROACH_M`] of the exit side cut off.
fn trim(polyline: Vec<[f64; 2]>, entry: &[[f64; 2]], exit: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let polyline = super::dedup_points(polyline);
    let cum = path::cumulative(&polyline);
    let total = *cum.last().unwrap_or(&0.0);
    let (Some(&entry_end), Some(&exit_start)) = (entry.last(), exit.first()) else { return polyline };
    let start = (path::project(&polyline, &cum, entry_end).0 - APPROACH_M).max(0.0);
    let end = (path::project(&polyline, &cum, exit_start).0 + APPROACH_M).min(total);
    let mut out = vec![path::point_at(&polyline, &cum, start)];
    out.extend(polyline.iter().zip(&cum).filter(|(_, s)| **s > start && **s < end).map(|(p, _)| *p));
    out.push(path::point_at(&polyline, &cum, end));
    out
}

/// Whether a turn arrow of `subtype` shows the way of `turn`.
fn arrow_matches(subtype: &str, turn: Turn) -> bool {
    match subtype.trim() {
        "10" => turn == Turn::Left,
        "20" => turn == Turn::Right,
        "30" => turn == Turn::Through,
        "40" => matches!(turn, Turn::Through | Turn::Left),
        "50" => matches!(turn, Turn::Through | Turn::Right),
        _ => false,
    }
}

/// The dynamic signal that governs a movement entering by a lane valid for `candidates`.
fn governing<'a>(candidates: &[&'a Signal], turn: Turn) -> Option<&'a Signal> {
    fn kind<'s>(s: &&&'s Signal) -> &'s str {
        s.kind.trim()
    }
    let arrow = candidates.iter().find(|s| kind(s) == ARROW_LIGHT && arrow_matches(&s.subtype, turn));
    let vehicle = candidates.iter().find(|s| kind(s) == VEHICLE_LIGHT);
    let other = candidates.iter().find(|s| kind(s) != ARROW_LIGHT && !NON_VEHICLE_LIGHTS.contains(&kind(s)));
    arrow.or(vehicle).or(other).copied()
}

/// One stop line per (entry lane, governing signal), across the lane where the signal takes effect.
fn stop_lines(
    net: &RoadNetwork,
    lanes: &HashMap<LaneId, LaneInfo>,
    paths: &[FoundPath],
    signal_ids: &HashMap<xodr::SignalId, String>,
    to_site: &dyn Fn([f64; 2]) -> [f64; 2],
    notes: &mut Vec<String>,
) -> Vec<MapStop> {
    let dynamic: Vec<&Signal> = net.signals().iter().filter(|s| s.dynamic).collect();
    let mut stops: BTreeMap<(String, String), MapStop> = BTreeMap::new();
    let mut unsignalled = BTreeSet::new();
    for (k, p) in paths.iter().enumerate() {
        let on_lane: Vec<&Signal> = dynamic.iter().copied().filter(|s| s.lanes.contains(&p.entry)).collect();
        let Some(signal) = governing(&on_lane, p.turn) else {
            if on_lane.iter().any(|s| !NON_VEHICLE_LIGHTS.contains(&s.kind.trim())) {
                unsignalled.insert(p.path.id());
            }
            continue;
        };
        let group = signal_ids.get(&signal.id).cloned().unwrap_or_default();
        let key = (lanes[&p.entry].name.clone(), group.clone());
        let entry = stops.entry(key).or_insert_with(|| {
            let lane = &lanes[&p.entry];
            let cum = path::cumulative(&lane.centre);
            // Where the signal takes effect, on the entry lane; its end when the map gives no point.
            let s_m = signal
                .applies_at
                .first()
                .map_or(*cum.last().unwrap_or(&0.0), |a| path::project(&lane.centre, &cum, to_site([f64::from(a.x), f64::from(a.y)])).0);
            let at = path::point_at(&lane.centre, &cum, s_m);
            let direction = path::tangent_at(&lane.centre, &cum, s_m, 1.0);
            let segment = super::stop_across(at, direction, lane.width_m);
            MapStop { segment, paths: Vec::new(), signal_group: Some(group).filter(|g| !g.is_empty()) }
        });
        entry.paths.push(k);
    }
    if !unsignalled.is_empty() {
        notes.push(format!(
            "no signal of their entry lane matches the turn of {}; left without a stop line",
            unsignalled.into_iter().collect::<Vec<_>>().join(", ")
        ));
    }
    stops.into_values().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> Vec<u8> {
        std::fs::read(format!("{}/tests/fixtures/opendrive/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
    }

    /// SUMO's own link table of the same network: link index → direction letter.
    fn sumo_links(net: &str) -> BTreeMap<String, String> {
        let text = String::from_utf8(fixture(net)).unwrap();
        let attr = |line: &str, k: &str| line.split(&format!(" {k}=\"")).nth(1).map(|r| r.split('"').next().unwrap().to_string());
        text.lines()
            .filter(|l| l.trim_start().starts_with("<connection") && l.contains("tl=\"C\""))
            .map(|l| (format!("C_{}", attr(l, "linkIndex").unwrap()), attr(l, "dir").unwrap()))
            .collect()
    }

    #[test]
    fn netconvert_junction_gives_every_sumo_link_with_its_own_signal() {
        let m = import("od", "local.xodr", &fixture("local.xodr"), MapOptions::default()).unwrap();
        let g = &m.geometry;
        let links = sumo_links("local.net.xml");
        assert_eq!(links.len(), 20);
        // One movement per SUMO link through the signalised junction, none through the dead ends.
        assert_eq!(g.movements.len(), 20, "{:?}", g.movements.iter().map(|m| &m.id).collect::<Vec<_>>());
        let mut groups = BTreeSet::new();
        for stop in &g.stop_lines {
            let group = stop.signal_group.clone().unwrap();
            for id in &stop.movement_ids {
                let turn = g.movement(id).unwrap().turn;
                let letter = match turn {
                    Turn::Right => "r",
                    Turn::Through => "s",
                    Turn::Left => "l",
                    Turn::UTurn => "t",
                };
                assert_eq!(links[&group], letter, "movement {id} ({turn:?}) has signal {group}");
                assert!(groups.insert(group.clone()), "{group} governs two movements");
            }
        }
        assert_eq!(groups.len(), 20);
        // Stop lines sit at the end of the approach (netconvert puts its signals there), 3.2 m wide.
        for stop in &g.stop_lines {
            let w = path::dist(stop.segment[0], stop.segment[1]);
            assert!((w - 3.2).abs() < 0.01, "{w}");
            let mid = [(stop.segment[0][0] + stop.segment[1][0]) / 2.0, (stop.segment[0][1] + stop.segment[1][1]) / 2.0];
            let from_centre = path::dist(mid, [200.0, 200.0]);
            assert!((9.0..16.0).contains(&from_centre), "{from_centre}");
        }
        // Paths reach APPROACH_M before and after the junction.
        for mv in &g.movements {
            let len = path::length(&mv.polyline);
            assert!(len > 2.0 * APPROACH_M && len < 2.0 * APPROACH_M + 60.0, "{}: {len}", mv.id);
        }
        assert_eq!(m.origin, None);
    }

    #[test]
    fn a_georeferenced_map_is_on_the_east_north_plane_at_its_origin() {
        let m = import("od", "geo.xodr", &fixture("geo.xodr"), MapOptions::default()).unwrap();
        let origin = m.origin.unwrap();
        // The map's (0, 0) is netconvert's corner of the nodes' bounding box in UTM: within 2 m of
        // the south-west node's latitude and the west node's longitude (49.0098° N, 8.4359° E).
        assert!((origin.lat_deg - 49.0098).abs() < 2e-5 && (origin.lon_deg - 8.4359).abs() < 3e-5, "{origin:?}");
        // The junction node C is at 49.0116° N, 8.4386° E: every stop line lies within 16 m of it.
        let c = origin.to_local(49.0116, 8.4386);
        for stop in &m.geometry.stop_lines {
            assert!(path::dist(stop.segment[0], c) < 16.0, "{:?} vs {c:?}", stop.segment);
        }
        assert_eq!(m.geometry.movements.len(), 20);
        let given = MapOptions { origin: Some(origin) };
        assert_eq!(import("od", "geo.xodr", &fixture("geo.xodr"), given).unwrap_err().element, "origin");
    }

    #[test]
    fn a_hand_modelled_real_junction_gives_its_turns_and_its_one_signalised_approach() {
        // Fabriksgatan (esmini): 4 legs of one lane each way, 12 connecting roads; a vehicle light
        // (id 1) and two pedestrian lights (2, 3) on road 3 only.
        let m =
            import("fab", "fabriksgatan_traffic_lights.xodr", &fixture("fabriksgatan_traffic_lights.xodr"), MapOptions::default()).unwrap();
        let g = &m.geometry;
        assert_eq!(g.movements.len(), 12, "{:?}", g.movements.iter().map(|m| &m.id).collect::<Vec<_>>());
        let turns = |t: Turn| g.movements.iter().filter(|m| m.turn == t).count();
        assert_eq!((turns(Turn::Left), turns(Turn::Through), turns(Turn::Right), turns(Turn::UTurn)), (4, 4, 4, 0));
        assert_eq!(g.stop_lines.len(), 1);
        let stop = &g.stop_lines[0];
        assert_eq!(stop.signal_group.as_deref(), Some("1"));
        assert_eq!(stop.movement_ids.len(), 3);
        assert!(stop.movement_ids.iter().all(|id| id.starts_with("3:")), "{:?}", stop.movement_ids);
        assert_eq!(m.origin, None);
    }

    #[test]
    fn bad_maps_name_file_and_element() {
        let e = import("od", "x.xodr", b"<OpenDRIVE><road", MapOptions::default()).unwrap_err();
        assert_eq!((e.file.as_str(), e.element.as_str()), ("x.xodr", "document"));
        let text = String::from_utf8(fixture("geo.xodr")).unwrap();
        let bad = text.replacen("+proj=utm", "+proj=nonsense", 1);
        let e = import("od", "x.xodr", bad.as_bytes(), MapOptions::default()).unwrap_err();
        assert_eq!(e.element, "header.geoReference");
        let e = import("od", "x.xodr", &[0xff, 0xfe], MapOptions::default()).unwrap_err();
        assert!(e.message.contains("UTF-8"), "{e}");
    }
}
