//! Lanelet2 maps in OSM XML.
//!
//! A lanelet (relation `type=lanelet`) is a lane piece between a `left` and a `right` bound (ways);
//! its centreline is the mean of the two bounds resampled to the same number of points, in the
//! direction of the left bound (a right bound drawn the other way is turned round, as Lanelet2's
//! loader does; `one_way=no` adds the reverse direction). Lanelet B succeeds A where both of A's
//! bounds end where B's begin (within 5 cm), Lanelet2's own rule. A movement is the shortest
//! lanelet chain from a lanelet without predecessor to each lanelet without successor it reaches.
//! Only vehicle lanelets (subtype `road`, the default, `highway`, `play_street`, `bus_lane`,
//! `emergency_lane`) make movements; walkways, crosswalks, stairs and bicycle lanes are skipped.
//!
//! A `traffic_light` regulatory element gives a stop line — its `ref_line`, or else the end of
//! each lanelet that refers to it — stopping the movements through those lanelets, with the
//! element's relation id as the signal group. A `stop_line` way no traffic light claims stops the
//! movements whose path crosses it, with no signal group.
//!
//! Positions: the nodes' `local_x`/`local_y` tags (metres) when every node has them; otherwise
//! their lat/lon on the east-north plane at the origin: the caller's, else the mean of the nodes.
//! Maps drawn around (0°, 0°) — SinD and INTERACTION store local metres that way — are projected
//! at (0°, 0°) and carry no real georeference, so the site gets no origin.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};

use quick_xml::events::{BytesStart, Event};

use super::{MapError, MapImport, MapOptions, MapPath, MapStop, assemble, dedup_points};
use crate::data::SignalMapping;
use crate::geometry::geo::GeoOrigin;
use crate::geometry::path;

/// Bounds whose ends lie closer than this join two lanelets, metres.
const JOIN_TOLERANCE_M: f64 = 0.05;
/// Nodes within this of (0°, 0°) mark a map of local metres stored as lat/lon, degrees.
const NULL_ISLAND_DEG: f64 = 0.01;
/// Most lanelet chains explored before the map is refused as too branched.
const MAX_CHAINS: usize = 100_000;

const VEHICLE_SUBTYPES: [&str; 5] = ["road", "highway", "play_street", "bus_lane", "emergency_lane"];
/// `bikelane` is how the TAF-BW maps spell `bicycle_lane`.
const OTHER_SUBTYPES: [&str; 7] = ["walkway", "shared_walkway", "crosswalk", "stairs", "bicycle_lane", "bikelane", "exit"];

#[derive(Default)]
struct Osm {
    nodes: HashMap<String, (Option<[f64; 2]>, Option<[f64; 2]>)>,
    ways: HashMap<String, (Vec<String>, BTreeMap<String, String>)>,
    /// id → (members (type, ref, role), tags), in file order.
    relations: Vec<(String, Vec<(String, String, String)>, BTreeMap<String, String>)>,
}

fn attrs(e: &BytesStart<'_>, file: &str, at: &str) -> Result<HashMap<String, String>, MapError> {
    e.attributes()
        .map(|a| {
            let a = a.map_err(|err| MapError::new(file, at, format!("bad XML attribute: {err}")))?;
            let value = a.unescape_value().map_err(|err| MapError::new(file, at, format!("bad XML attribute value: {err}")))?;
            Ok((String::from_utf8_lossy(a.key.as_ref()).into_owned(), value.into_owned()))
        })
        .collect()
}

fn number(v: Option<&String>, file: &str, at: &str, what: &str) -> Result<Option<f64>, MapError> {
    v.map(|s| {
        s.trim()
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| MapError::new(file, at, format!("{what} {s:?} is not a finite number")))
    })
    .transpose()
}

fn read_osm(file: &str, bytes: &[u8]) -> Result<Osm, MapError> {
    let mut reader = quick_xml::Reader::from_reader(bytes);
    let mut buf = Vec::new();
    let mut osm = Osm::default();
    // The element being read: ("node" | "way" | "relation", id).
    let mut open: Option<(String, String)> = None;
    let (mut refs, mut members, mut tags) = (Vec::new(), Vec::new(), BTreeMap::new());
    let mut node_pos: (Option<[f64; 2]>, Option<[f64; 2]>) = (None, None);
    let mut saw_root = false;
    loop {
        let at_byte = reader.buffer_position();
        let event =
            reader.read_event_into(&mut buf).map_err(|e| MapError::new(file, format!("byte {at_byte}"), format!("malformed XML: {e}")))?;
        let (e, empty) = match &event {
            Event::Start(e) => (e, false),
            Event::Empty(e) => (e, true),
            Event::End(e) => {
                if let Some((kind, id)) = open.take_if(|(kind, _)| kind.as_bytes() == e.name().as_ref()) {
                    finish(&mut osm, kind, id, &mut refs, &mut members, &mut tags, &mut node_pos);
                }
                buf.clear();
                continue;
            }
            Event::Eof => break,
            _ => {
                buf.clear();
                continue;
            }
        };
        let name = String::from_utf8_lossy(e.name().as_ref()).into_owned();
        let here = open.as_ref().map_or_else(|| format!("byte {at_byte}"), |(k, id)| format!("{k} {id}"));
        let a = attrs(e, file, &here)?;
        match name.as_str() {
            "osm" => saw_root = true,
            "node" | "way" | "relation" => {
                let id =
                    a.get("id").cloned().ok_or_else(|| MapError::new(file, format!("byte {at_byte}"), format!("<{name}> has no id")))?;
                let at = format!("{name} {id}");
                if name == "node" {
                    let lat = number(a.get("lat"), file, &at, "lat")?;
                    let lon = number(a.get("lon"), file, &at, "lon")?;
                    node_pos = (lat.zip(lon).map(|(la, lo)| [la, lo]), None);
                }
                if empty {
                    finish(&mut osm, name, id, &mut refs, &mut members, &mut tags, &mut node_pos);
                } else {
                    open = Some((name, id));
                }
            }
            "nd" => refs.push(a.get("ref").cloned().ok_or_else(|| MapError::new(file, &here, "<nd> has no ref"))?),
            "member" => {
                let get = |k: &str| a.get(k).cloned().ok_or_else(|| MapError::new(file, &here, format!("<member> has no {k}")));
                members.push((get("type")?, get("ref")?, a.get("role").cloned().unwrap_or_default()));
            }
            "tag" => {
                let (Some(k), Some(v)) = (a.get("k"), a.get("v")) else {
                    return Err(MapError::new(file, &here, "<tag> needs k and v"));
                };
                if open.as_ref().is_some_and(|(kind, _)| kind == "node") && (k == "local_x" || k == "local_y") {
                    let x = number(Some(v), file, &here, k)?.unwrap_or(0.0);
                    let local = node_pos.1.get_or_insert([f64::NAN; 2]);
                    local[usize::from(k == "local_y")] = x;
                }
                tags.insert(k.clone(), v.clone());
            }
            _ => {}
        }
        buf.clear();
    }
    if !saw_root {
        return Err(MapError::new(file, "document", "is not an OSM file (no <osm> root)"));
    }
    Ok(osm)
}

fn finish(
    osm: &mut Osm,
    kind: String,
    id: String,
    refs: &mut Vec<String>,
    members: &mut Vec<(String, String, String)>,
    tags: &mut BTreeMap<String, String>,
    node_pos: &mut (Option<[f64; 2]>, Option<[f64; 2]>),
) {
    let tags = std::mem::take(tags);
    match kind.as_str() {
        "node" => {
            osm.nodes.insert(id, std::mem::take(node_pos));
        }
        "way" => {
            osm.ways.insert(id, (std::mem::take(refs), tags));
        }
        _ => osm.relations.push((id, std::mem::take(members), tags)),
    }
}

/// Node id → site-frame position, and the origin to store.
fn positions(osm: &Osm, file: &str, options: MapOptions) -> Result<(HashMap<String, [f64; 2]>, Option<GeoOrigin>, Vec<String>), MapError> {
    let mut notes = Vec::new();
    let local = osm.nodes.values().all(|(_, l)| l.is_some_and(|p| p[0].is_finite() && p[1].is_finite()));
    if local && !osm.nodes.is_empty() {
        notes.push("positions from the nodes' local_x/local_y tags".into());
        return Ok((osm.nodes.iter().map(|(id, (_, l))| (id.clone(), l.unwrap_or_default())).collect(), options.origin, notes));
    }
    let mut latlon = HashMap::with_capacity(osm.nodes.len());
    for (id, (ll, _)) in &osm.nodes {
        let p = ll.ok_or_else(|| MapError::new(file, format!("node {id}"), "has neither lat/lon nor local_x/local_y"))?;
        latlon.insert(id.clone(), p);
    }
    let near_null = latlon.values().all(|p| p[0].abs() < NULL_ISLAND_DEG && p[1].abs() < NULL_ISLAND_DEG);
    let (centre, stored) = match options.origin {
        Some(o) => (o, Some(o)),
        None if near_null => {
            notes.push(
                "nodes lie around (0°, 0°): local metres stored as lat/lon, projected at (0°, 0°); the site has no georeference".into(),
            );
            (GeoOrigin { lat_deg: 0.0, lon_deg: 0.0 }, None)
        }
        None => {
            let n = latlon.len().max(1) as f64;
            let round = |x: f64| (x * 1e7).round() / 1e7;
            let o = GeoOrigin {
                lat_deg: round(latlon.values().map(|p| p[0]).sum::<f64>() / n),
                lon_deg: round(latlon.values().map(|p| p[1]).sum::<f64>() / n),
            };
            notes.push(format!("origin: the mean of the nodes ({}, {})", o.lat_deg, o.lon_deg));
            (o, Some(o))
        }
    };
    let xy = latlon.into_iter().map(|(id, p)| (id, centre.to_local(p[0], p[1]))).collect();
    Ok((xy, stored, notes))
}

/// One driving direction of a lanelet.
struct Lanelet {
    id: String,
    /// The relation id (shared by both directions of a two-way lanelet).
    relation: String,
    left: Vec<[f64; 2]>,
    right: Vec<[f64; 2]>,
    centre: Vec<[f64; 2]>,
    /// Regulatory elements it refers to.
    regulatory: Vec<String>,
}

fn way_points(osm: &Osm, xy: &HashMap<String, [f64; 2]>, file: &str, relation: &str, way: &str) -> Result<Vec<[f64; 2]>, MapError> {
    let (refs, _) = osm
        .ways
        .get(way)
        .ok_or_else(|| MapError::new(file, format!("relation {relation}"), format!("refers to way {way}, which the map lacks")))?;
    let points = refs
        .iter()
        .map(|n| {
            xy.get(n).copied().ok_or_else(|| MapError::new(file, format!("way {way}"), format!("refers to node {n}, which the map lacks")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let points = dedup_points(points);
    if points.len() < 2 {
        return Err(MapError::new(file, format!("way {way}"), "has fewer than two distinct nodes"));
    }
    Ok(points)
}

fn lanelets(osm: &Osm, xy: &HashMap<String, [f64; 2]>, file: &str) -> Result<Vec<Lanelet>, MapError> {
    let mut out = Vec::new();
    for (id, members, tags) in osm.relations.iter().filter(|(_, _, t)| t.get("type").map(String::as_str) == Some("lanelet")) {
        let at = format!("relation {id}");
        let subtype = tags.get("subtype").map_or("road", String::as_str);
        if OTHER_SUBTYPES.contains(&subtype) {
            continue;
        }
        if !VEHICLE_SUBTYPES.contains(&subtype) {
            return Err(MapError::new(
                file,
                &at,
                format!("unknown lanelet subtype {subtype:?} (known: {}, {})", VEHICLE_SUBTYPES.join(", "), OTHER_SUBTYPES.join(", ")),
            ));
        }
        let two_way = match tags.get("one_way").map(String::as_str) {
            None | Some("yes") => false,
            Some("no") => true,
            Some(other) => return Err(MapError::new(file, &at, format!("one_way {other:?} is neither yes nor no"))),
        };
        let bound = |role: &str| {
            let mut ways = members.iter().filter(|(ty, _, r)| ty == "way" && r == role);
            match (ways.next(), ways.next()) {
                (Some((_, way, _)), None) => way_points(osm, xy, file, id, way),
                _ => Err(MapError::new(file, &at, format!("needs exactly one {role} bound way"))),
            }
        };
        let (left, mut right) = (bound("left")?, bound("right")?);
        let (l0, ln, r0, rn) = (left[0], left[left.len() - 1], right[0], right[right.len() - 1]);
        if path::dist(l0, r0) + path::dist(ln, rn) > path::dist(l0, rn) + path::dist(ln, r0) {
            right.reverse();
        }
        let regulatory: Vec<String> = members.iter().filter(|(_, _, r)| r == "regulatory_element").map(|(_, m, _)| m.clone()).collect();
        let make = |id: String, left: Vec<[f64; 2]>, right: Vec<[f64; 2]>| {
            let n = left.len().max(right.len()).max(2);
            let (l, r) = (path::resample_n(&left, n), path::resample_n(&right, n));
            let centre = dedup_points(l.iter().zip(&r).map(|(a, b)| [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0]));
            Lanelet { id, relation: at.clone(), left, right, centre, regulatory: regulatory.clone() }
        };
        if two_way {
            let (rl, rr): (Vec<_>, Vec<_>) = (right.iter().rev().copied().collect(), left.iter().rev().copied().collect());
            out.push(make(format!("{id}r"), rl, rr));
        }
        out.push(make(id.clone(), left, right));
    }
    for l in &out {
        if l.centre.len() < 2 {
            return Err(MapError::new(file, &l.relation, "has a centreline of zero length"));
        }
    }
    Ok(out)
}

/// successors[i]: the lanelets whose bounds begin where lanelet i's end.
fn successors(lanelets: &[Lanelet]) -> Vec<Vec<usize>> {
    let joins = |a: &Lanelet, b: &Lanelet| {
        path::dist(*a.left.last().unwrap(), b.left[0]) < JOIN_TOLERANCE_M
            && path::dist(*a.right.last().unwrap(), b.right[0]) < JOIN_TOLERANCE_M
    };
    lanelets.iter().map(|a| (0..lanelets.len()).filter(|&j| !std::ptr::eq(a, &lanelets[j]) && joins(a, &lanelets[j])).collect()).collect()
}

/// The shortest chain (by lanelet count, breadth first) from each source to each sink it reaches.
fn chains(succ: &[Vec<usize>], file: &str) -> Result<Vec<Vec<usize>>, MapError> {
    let mut has_pred = vec![false; succ.len()];
    succ.iter().flatten().for_each(|&j| has_pred[j] = true);
    let mut out = Vec::new();
    let mut explored = 0usize;
    for source in (0..succ.len()).filter(|&i| !has_pred[i]) {
        let mut seen = BTreeSet::from([source]);
        let mut queue = VecDeque::from([vec![source]]);
        while let Some(chain) = queue.pop_front() {
            explored += 1;
            if explored > MAX_CHAINS {
                return Err(MapError::new(
                    file,
                    "lanelets",
                    format!("more than {MAX_CHAINS} lanelet chains: the map is too branched for one site"),
                ));
            }
            let last = *chain.last().unwrap();
            if succ[last].is_empty() {
                out.push(chain);
                continue;
            }
            for &next in &succ[last] {
                if seen.insert(next) {
                    let mut longer = chain.clone();
                    longer.push(next);
                    queue.push_back(longer);
                }
            }
        }
    }
    Ok(out)
}

/// Reads a Lanelet2 OSM map as site `site_id`'s geometry and origin.
pub fn import(site_id: &str, file: &str, bytes: &[u8], options: MapOptions) -> Result<MapImport, MapError> {
    let osm = read_osm(file, bytes)?;
    let (xy, origin, mut notes) = positions(&osm, file, options)?;
    let lanelets = lanelets(&osm, &xy, file)?;
    if lanelets.is_empty() {
        return Err(MapError::new(file, "lanelets", "the map has no vehicle lanelet"));
    }
    let chains = chains(&successors(&lanelets), file)?;
    let paths: Vec<MapPath> = chains
        .iter()
        .map(|c| {
            let (first, last) = (&lanelets[c[0]], &lanelets[*c.last().unwrap()]);
            MapPath {
                entry_lane: first.id.clone(),
                exit_lane: last.id.clone(),
                entry_leg: first.id.clone(),
                exit_leg: last.id.clone(),
                polyline: c.iter().flat_map(|&i| lanelets[i].centre.iter().copied()).collect(),
            }
        })
        .collect();
    let through = |lanelet: usize| -> Vec<usize> { (0..chains.len()).filter(|&k| chains[k].contains(&lanelet)).collect() };
    let mut stops = Vec::new();
    let mut claimed_lines = BTreeSet::new();
    for (id, members, tags) in osm.relations.iter().filter(|(_, _, t)| t.get("type").map(String::as_str) == Some("regulatory_element")) {
        if tags.get("subtype").map(String::as_str) != Some("traffic_light") {
            continue;
        }
        let at = format!("relation {id}");
        let users: Vec<usize> = (0..lanelets.len()).filter(|&i| lanelets[i].regulatory.contains(id)).collect();
        if users.is_empty() {
            notes.push(format!("{at}: traffic light no vehicle lanelet refers to; skipped"));
            continue;
        }
        let ref_line = members.iter().find(|(ty, _, role)| ty == "way" && role == "ref_line").map(|(_, w, _)| w);
        match ref_line {
            Some(way) => {
                claimed_lines.insert(way.clone());
                let p = way_points(&osm, &xy, file, id, way)?;
                let stopping = users.iter().flat_map(|&u| through(u)).collect::<BTreeSet<_>>().into_iter().collect();
                stops.push(MapStop { segment: [p[0], p[p.len() - 1]], paths: stopping, signal_group: Some(id.clone()) });
            }
            None => {
                for &u in &users {
                    let l = &lanelets[u];
                    stops.push(MapStop {
                        segment: [*l.left.last().unwrap(), *l.right.last().unwrap()],
                        paths: through(u),
                        signal_group: Some(id.clone()),
                    });
                }
            }
        }
    }
    let mut lines: Vec<(&String, &Vec<String>)> = osm
        .ways
        .iter()
        .filter(|(id, (_, t))| t.get("type").map(String::as_str) == Some("stop_line") && !claimed_lines.contains(*id))
        .map(|(id, (r, _))| (id, r))
        .collect();
    lines.sort();
    for (way, _) in lines {
        let p = way_points(&osm, &xy, file, "stop_line", way)?;
        let (a, b) = (p[0], p[p.len() - 1]);
        let crossing: Vec<usize> =
            (0..paths.len()).filter(|&k| paths[k].polyline.windows(2).any(|s| path::segments_cross(s[0], s[1], a, b))).collect();
        if crossing.is_empty() {
            notes.push(format!("way {way}: stop line no movement crosses; skipped"));
        } else {
            stops.push(MapStop { segment: [a, b], paths: crossing, signal_group: None });
        }
    }
    let geometry = assemble(site_id, file, &paths, &stops, SignalMapping::default())?;
    Ok(MapImport { geometry, origin, notes })
}

#[cfg(test)]
mod tests {
    use super::super::fixture;
    use super::*;
    use crate::geometry::Turn;

    #[test]
    fn traffic_light_gives_the_stop_line_and_signal_of_the_movements_through_its_lanelet() {
        let m = import("j", "junction_traffic_light.osm", &fixture("junction_traffic_light.osm"), MapOptions::default()).unwrap();
        let g = &m.geometry;
        let ids: Vec<&str> = g.movements.iter().map(|m| m.id.as_str()).collect();
        assert_eq!(ids, ["10-30", "10-50"]);
        assert_eq!(g.movement("10-30").unwrap().turn, Turn::Through);
        assert_eq!(g.movement("10-50").unwrap().turn, Turn::Left);
        // Positions come from local_x/local_y: the through path runs from x = -30 to x = 30 on y = 0.
        let through = &g.movement("10-30").unwrap().polyline;
        assert_eq!((through[0], *through.last().unwrap()), ([-30.0, 0.0], [30.0, 0.0]));
        assert_eq!(g.stop_lines.len(), 1);
        assert_eq!(g.stop_lines[0].segment, [[-10.0, -1.8], [-10.0, 1.8]]);
        assert_eq!(g.stop_lines[0].movement_ids, ["10-30", "10-50"]);
        assert_eq!(g.stop_lines[0].signal_group.as_deref(), Some("60"));
        assert_eq!(m.origin, None);
        assert!(m.notes.iter().any(|n| n.contains("way 113")), "{:?}", m.notes);
    }

    #[test]
    fn real_maps_give_their_lanelet_chains() {
        // SinD Xi'an: 52 lanelets (all vehicle), 41 source→sink chains; drawn around (0°, 0°).
        let sind = import("x", "xian_shanglin_lanelet2.osm", &fixture("xian_shanglin_lanelet2.osm"), MapOptions::default()).unwrap();
        assert_eq!(sind.geometry.movements.len(), 41);
        assert_eq!(sind.origin, None);
        // Its four stop_line ways (no traffic-light elements) each stop the chains crossing them.
        let stopping: Vec<usize> = sind.geometry.stop_lines.iter().map(|s| s.movement_ids.len()).collect();
        assert_eq!(stopping, [5, 8, 7, 6]);
        assert!(sind.geometry.stop_lines.iter().all(|s| s.signal_group.is_none()));
        // TAF-BW K729: 32 vehicle lanelets of 69 (walkways, crosswalks, bicycle lanes skipped), 21 chains.
        let origin = GeoOrigin::new(49.01160993928274, 8.43856470258739, "origin").unwrap();
        let taf = import("k", "k729_2022-03-16.osm", &fixture("k729_2022-03-16.osm"), MapOptions { origin: Some(origin) }).unwrap();
        assert_eq!(taf.geometry.movements.len(), 21);
        assert_eq!(taf.origin, Some(origin));
        assert!(taf.geometry.stop_lines.is_empty());
        // Within 100 m of the recording's origin, as the intersection is.
        let far = taf.geometry.movements.iter().flat_map(|m| m.polyline.iter()).map(|p| p[0].hypot(p[1])).fold(0.0, f64::max);
        assert!(far < 100.0, "{far}");
    }

    #[test]
    fn bad_maps_name_file_and_element() {
        let text = String::from_utf8(fixture("junction_traffic_light.osm")).unwrap();
        let bad = text.replacen("<tag k='subtype' v='road' />", "<tag k='subtype' v='hovercraft' />", 1);
        let e = import("j", "j.osm", bad.as_bytes(), MapOptions::default()).unwrap_err();
        assert_eq!((e.file.as_str(), e.element.as_str()), ("j.osm", "relation 10"));
        assert!(e.message.contains("unknown lanelet subtype \"hovercraft\""), "{e}");
        let bad = text.replacen("ref='103' role='left'", "ref='999' role='left'", 1);
        let e = import("j", "j.osm", bad.as_bytes(), MapOptions::default()).unwrap_err();
        assert_eq!(e.element, "relation 20");
        assert!(e.message.contains("way 999"), "{e}");
        let e = import("j", "j.osm", b"<osm><node id='1' lat='x' lon='0'/></osm>", MapOptions::default()).unwrap_err();
        assert_eq!(e.element, "node 1");
        assert!(import("j", "j.osm", b"<osm><way", MapOptions::default()).is_err());
    }
}
