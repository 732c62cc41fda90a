//! Readers for a SUMO network's georeference (`<location>`) and its traffic-light state output.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use quick_xml::events::Event;

use super::fcd_xml::{attr_map, parse_num};
use crate::data::{ImportError, Location, SignalChange, SignalLog};

/// A SUMO network's georeference, from its `<location>` element: a network point is its
/// projected point plus `net_offset_m`.
#[derive(Debug, Clone, PartialEq)]
pub struct NetLocation {
    /// `netOffset`, metres.
    pub net_offset_m: [f64; 2],
    /// `projParameter` as a PROJ string; `None` for `!` (the network is not georeferenced).
    pub proj: Option<String>,
}

/// Reads the `<location>` element of a SUMO network file (`.net.xml`), stopping there.
pub fn read_location(path: &Path) -> Result<NetLocation, ImportError> {
    let name = path.display().to_string();
    let file = File::open(path).map_err(|e| ImportError::unreadable(&name, e))?;
    let mut reader = quick_xml::Reader::from_reader(BufReader::new(file));
    let mut buf = Vec::new();
    loop {
        let event = reader
            .read_event_into(&mut buf)
            .map_err(|e| ImportError::invalid(Location::file(&name), format!("malformed XML at byte {}: {e}", reader.buffer_position())))?;
        match event {
            Event::Start(ref e) | Event::Empty(ref e) if e.name().as_ref() == b"location" => {
                let attrs = attr_map(e, &name, 0)?;
                let at = || Location::file(&name);
                let offset = attrs.get("netOffset").ok_or_else(|| ImportError::invalid(at(), "<location> has no netOffset"))?;
                let parts: Vec<f64> = offset
                    .split(',')
                    .map(|v| v.trim().parse::<f64>())
                    .collect::<Result<_, _>>()
                    .map_err(|e| ImportError::invalid(at(), format!("<location> netOffset {offset:?}: {e}")))?;
                let [x, y] = parts[..] else {
                    return Err(ImportError::invalid(at(), format!("<location> netOffset {offset:?} is not x,y")));
                };
                if !(x.is_finite() && y.is_finite()) {
                    return Err(ImportError::invalid(at(), format!("<location> netOffset {offset:?} is not finite")));
                }
                let proj = attrs.get("projParameter").map(|p| p.trim().to_string()).filter(|p| !p.is_empty() && p != "!");
                return Ok(NetLocation { net_offset_m: [x, y], proj });
            }
            Event::Eof => return Err(ImportError::invalid(Location::file(&name), "no <location> element: not a SUMO network")),
            _ => {}
        }
        buf.clear();
    }
}

/// Reads SUMO's traffic-light state output (`SaveTLSSwitchStates` or `SaveTLSStates`) for one
/// traffic light (`tls_id`, or the only one in the file when `None`) into one [`SignalLog`] per
/// link index (group id = the index as text, raw state = SUMO's letter). Only changes are kept.
pub fn read_tls_states(path: &Path, tls_id: Option<&str>) -> Result<Vec<SignalLog>, ImportError> {
    let name = path.display().to_string();
    let file = File::open(path).map_err(|e| ImportError::unreadable(&name, e))?;
    let mut reader = quick_xml::Reader::from_reader(BufReader::new(file));
    let mut buf = Vec::new();
    let mut logs: Vec<SignalLog> = Vec::new();
    let mut seen_id: Option<String> = None;
    let mut last_t = f64::NEG_INFINITY;
    let mut row = 0usize;
    let mut saw_root = false;
    loop {
        let event = reader.read_event_into(&mut buf).map_err(|e| {
            ImportError::invalid(Location::file_row(&name, row), format!("malformed XML at byte {}: {e}", reader.buffer_position()))
        })?;
        match event {
            Event::Start(ref e) | Event::Empty(ref e) => match e.name().as_ref() {
                b"tlsStates" | b"tlsSwitchStates" => saw_root = true,
                b"tlsState" => {
                    let attrs = attr_map(e, &name, row)?;
                    let id = attrs.get("id").cloned().unwrap_or_default();
                    let at = || Location::row(&name, &id, row);
                    if let Some(want) = tls_id
                        && want != id
                    {
                        row += 1;
                        continue;
                    }
                    match &seen_id {
                        None => seen_id = Some(id.clone()),
                        Some(s) if *s != id => {
                            return Err(ImportError::invalid(
                                at(),
                                format!("several traffic lights ({s}, {id}) in one file: name the one to read"),
                            ));
                        }
                        _ => {}
                    }
                    let t =
                        parse_num(attrs.get("time").ok_or_else(|| ImportError::invalid(at(), "missing attribute time"))?, "time", at())?;
                    if !t.is_finite() {
                        return Err(ImportError::invalid(at(), format!("time is not finite ({t})")));
                    }
                    if t < last_t {
                        return Err(ImportError::invalid(at(), format!("time {t} s decreases (previous {last_t} s)")));
                    }
                    let state = attrs.get("state").ok_or_else(|| ImportError::invalid(at(), "missing attribute state"))?;
                    if logs.is_empty() {
                        logs = (0..state.len()).map(|i| SignalLog { group_id: i.to_string(), changes: Vec::new() }).collect();
                    }
                    if state.len() != logs.len() || !state.is_ascii() {
                        return Err(ImportError::invalid(
                            at(),
                            format!("state {state:?} has {} links, expected {}", state.len(), logs.len()),
                        ));
                    }
                    for (log, ch) in logs.iter_mut().zip(state.chars()) {
                        let letter = ch.to_string();
                        match log.changes.last_mut() {
                            Some(last) if last.raw_state == letter => {}
                            // Two switches at the same instant: the later one wins.
                            Some(last) if last.t_s == t => last.raw_state = letter,
                            _ => log.changes.push(SignalChange { t_s: t, raw_state: letter }),
                        }
                    }
                    last_t = t;
                    row += 1;
                }
                _ => {}
            },
            Event::Eof => break,
            _ => {}
        }
        buf.clear();
    }
    if !saw_root {
        return Err(ImportError::invalid(Location::file(&name), "no <tlsStates> element: not SUMO TLS state output"));
    }
    Ok(logs)
}
