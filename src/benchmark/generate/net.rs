//! The network as netconvert wrote it: the centre junction's signal links, their conflicts and lane shapes.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use quick_xml::events::Event;

use super::{BenchError, io_err};
use crate::benchmark::truth::Turn;

/// A signal link of the centre junction.
#[derive(Debug, Clone)]
pub(super) enum LinkKind {
    Vehicle { entry: String, exit: String, turn: Turn, lanes: Vec<String> },
    Crossing { leg: String },
}

#[derive(Debug, Default)]
pub(super) struct Net {
    pub(super) lane_shapes: HashMap<String, Vec<[f64; 2]>>,
    crossing_edges: HashMap<String, Vec<String>>,
    pub(super) center: Option<[f64; 2]>,
    /// foes[i][j]: links i and j conflict.
    pub(super) foes: Vec<Vec<bool>>,
    pub(super) links: BTreeMap<usize, LinkKind>,
    /// A turn-bay leg's approach lane by the leg's lane it feeds straight on (`L1_in_1` →
    /// `[L1_up_1, :bL1_0_0]`): the lanes a vehicle drives before it reaches the bay.
    pub(super) approach: HashMap<String, Vec<String>>,
}

fn leg_of(edge: &str) -> Option<&str> {
    edge.strip_suffix("_in").or_else(|| edge.strip_suffix("_out"))
}

fn parse_shape(s: &str) -> Vec<[f64; 2]> {
    s.split_whitespace()
        .filter_map(|p| {
            let mut it = p.split(',');
            Some([it.next()?.parse().ok()?, it.next()?.parse().ok()?])
        })
        .collect()
}

pub(super) fn read_net(path: &Path, site: &str) -> Result<Net, BenchError> {
    let file = File::open(path).map_err(|e| io_err(path, e))?;
    let mut reader = quick_xml::Reader::from_reader(BufReader::new(file));
    let mut buf = Vec::new();
    let mut net = Net::default();
    let mut junction: Option<String> = None;
    let mut foe_rows: BTreeMap<usize, String> = BTreeMap::new();
    // internal lane → (next internal lane or None, outgoing normal lane)
    let mut internal: HashMap<String, (Option<String>, String)> = HashMap::new();
    let mut tl_links: Vec<(usize, String, String, String, String, String)> = Vec::new();
    let net_err = |m: String| BenchError::Network { site: site.to_string(), message: m };
    loop {
        let ev = reader.read_event_into(&mut buf).map_err(|e| net_err(format!("{}: malformed XML: {e}", path.display())))?;
        match ev {
            Event::Start(ref e) | Event::Empty(ref e) => {
                let mut attrs: HashMap<String, String> = HashMap::new();
                for a in e.attributes().flatten() {
                    attrs.insert(
                        String::from_utf8_lossy(a.key.as_ref()).into_owned(),
                        a.unescape_value().map(|v| v.into_owned()).unwrap_or_default(),
                    );
                }
                let get = |k: &str| attrs.get(k).cloned().unwrap_or_default();
                match e.name().as_ref() {
                    b"edge" if get("function") == "crossing" => {
                        net.crossing_edges.insert(get("id"), get("crossingEdges").split_whitespace().map(String::from).collect());
                    }
                    b"lane" => {
                        net.lane_shapes.insert(get("id"), parse_shape(&get("shape")));
                    }
                    b"junction" => {
                        junction = Some(get("id"));
                        if get("id") == "C" {
                            let x: f64 = get("x").parse().unwrap_or(0.0);
                            let y: f64 = get("y").parse().unwrap_or(0.0);
                            net.center = Some([x, y]);
                        }
                    }
                    b"request" if junction.as_deref() == Some("C") => {
                        if let Ok(i) = get("index").parse::<usize>() {
                            foe_rows.insert(i, get("foes"));
                        }
                    }
                    b"connection" => {
                        let (from, to) = (get("from"), get("to"));
                        let (fl, tl_lane) = (get("fromLane"), get("toLane"));
                        if from.starts_with(':') {
                            let via = attrs.get("via").cloned();
                            internal.insert(format!("{from}_{fl}"), (via, format!("{to}_{tl_lane}")));
                        } else if from.ends_with("_up") && get("dir") == "s" {
                            let to_lane = format!("{to}_{tl_lane}");
                            let lanes = [format!("{from}_{fl}"), get("via")].into_iter().filter(|l| !l.is_empty()).collect();
                            net.approach.entry(to_lane).or_insert(lanes);
                        } else if get("tl") == "C" {
                            let idx: usize =
                                get("linkIndex").parse().map_err(|_| net_err(format!("connection {from}→{to} without linkIndex")))?;
                            tl_links.push((idx, from.clone(), to.clone(), format!("{from}_{fl}"), get("via"), get("dir")));
                        }
                        // walking-area → crossing links carry tl too
                        if from.starts_with(":C_w")
                            && get("tl") == "C"
                            && let Ok(idx) = get("linkIndex").parse::<usize>()
                        {
                            tl_links.push((idx, from, to, String::new(), String::new(), "crossing".into()));
                        }
                    }
                    _ => {}
                }
            }
            Event::End(ref e) if e.name().as_ref() == b"junction" => junction = None,
            Event::Eof => break,
            _ => {}
        }
        buf.clear();
    }
    if net.center.is_none() {
        return Err(net_err("no junction C".into()));
    }
    for (idx, from, to, from_lane, via, dir) in tl_links {
        let kind = if dir == "crossing" {
            let crossed = net.crossing_edges.get(&to).ok_or_else(|| net_err(format!("crossing link {idx} to unknown crossing {to}")))?;
            let leg = crossed.iter().find_map(|e| leg_of(e)).ok_or_else(|| net_err(format!("crossing {to} crosses no leg")))?;
            LinkKind::Crossing { leg: leg.to_string() }
        } else {
            let entry = leg_of(&from).ok_or_else(|| net_err(format!("edge {from} is not a leg")))?;
            let exit = leg_of(&to).ok_or_else(|| net_err(format!("edge {to} is not a leg")))?;
            let turn = match dir.as_str() {
                "s" => Turn::Through,
                "l" | "L" => Turn::Left,
                "r" | "R" => Turn::Right,
                "t" => Turn::UTurn,
                other => return Err(net_err(format!("link {idx}: unknown direction {other:?}"))),
            };
            let mut lanes = vec![from_lane];
            let mut cur = Some(via);
            let mut guard = 0;
            while let Some(lane) = cur {
                lanes.push(lane.clone());
                guard += 1;
                match internal.get(&lane) {
                    Some((next, out)) if guard < 8 => match next {
                        Some(n) => cur = Some(n.clone()),
                        None => {
                            lanes.push(out.clone());
                            cur = None;
                        }
                    },
                    _ => return Err(net_err(format!("link {idx}: internal lane {lane} leads nowhere"))),
                }
            }
            LinkKind::Vehicle { entry: entry.into(), exit: exit.into(), turn, lanes }
        };
        net.links.insert(idx, kind);
    }
    let n = net.links.len();
    if net.links.keys().copied().ne(0..n) {
        return Err(net_err("signal link indices are not 0..n".into()));
    }
    net.foes = (0..n)
        .map(|i| {
            let row = foe_rows.get(&i).map(String::as_bytes).unwrap_or(&[]);
            // SUMO writes link 0 as the rightmost character.
            (0..n).map(|j| row.len() == n && row[n - 1 - j] == b'1').collect()
        })
        .collect();
    Ok(net)
}
