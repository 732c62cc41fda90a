//! Reading SUMO FCD XML (`<fcd-export>`) into tracks, and the XML attribute helpers the other readers share.

use std::collections::HashMap;
use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use quick_xml::events::{BytesStart, Event};

use super::{ClassMap, FcdData, Kind, Row, TrackBuilder};
use crate::data::{ImportError, Location, Track};

pub(super) fn attr_map(e: &BytesStart<'_>, source: &str, file_row: usize) -> Result<HashMap<String, String>, ImportError> {
    let mut out = HashMap::new();
    for a in e.attributes() {
        let a = a.map_err(|err| ImportError::invalid(Location::file_row(source, file_row), format!("bad XML attribute: {err}")))?;
        let key = String::from_utf8_lossy(a.key.as_ref()).into_owned();
        let value = a
            .unescape_value()
            .map_err(|err| ImportError::invalid(Location::file_row(source, file_row), format!("bad XML attribute value: {err}")))?
            .into_owned();
        out.insert(key, value);
    }
    Ok(out)
}

pub(super) fn parse_num(value: &str, what: &str, at: Location) -> Result<f64, ImportError> {
    value.trim().parse::<f64>().map_err(|_| ImportError::invalid(at, format!("{what} {value:?} is not a number")))
}

/// Reads SUMO FCD XML into tracks.
pub fn read_fcd_xml(path: &Path, classes: &ClassMap) -> Result<Vec<Track>, ImportError> {
    Ok(read_fcd_xml_data(path, classes)?.tracks)
}

/// Reads SUMO FCD XML into tracks plus the junction-internal lanes each track used.
pub fn read_fcd_xml_data(path: &Path, classes: &ClassMap) -> Result<FcdData, ImportError> {
    let name = path.display().to_string();
    let file = File::open(path).map_err(|e| ImportError::unreadable(&name, e))?;
    let mut reader = quick_xml::Reader::from_reader(BufReader::new(file));
    let mut buf = Vec::new();
    let mut tracks = TrackBuilder::new(&name, classes);
    let mut time: Option<f64> = None;
    let mut file_row = 0usize;
    let mut saw_root = false;
    loop {
        let event = reader.read_event_into(&mut buf).map_err(|e| {
            ImportError::invalid(Location::file_row(&name, file_row), format!("malformed XML at byte {}: {e}", reader.buffer_position()))
        })?;
        match event {
            Event::Start(ref e) | Event::Empty(ref e) => {
                let tag = e.name().as_ref().to_vec();
                match tag.as_slice() {
                    b"fcd-export" => saw_root = true,
                    b"timestep" => {
                        let attrs = attr_map(e, &name, file_row)?;
                        let t = attrs
                            .get("time")
                            .ok_or_else(|| ImportError::invalid(Location::file_row(&name, file_row), "timestep without time"))?;
                        let t = parse_num(t, "time", Location::file_row(&name, file_row))?;
                        if !t.is_finite() {
                            return Err(ImportError::invalid(
                                Location::file_row(&name, file_row),
                                format!("timestep time is not finite ({t})"),
                            ));
                        }
                        time = Some(t);
                    }
                    b"vehicle" | b"person" => {
                        let kind = if tag.as_slice() == b"vehicle" { Kind::Vehicle } else { Kind::Person };
                        let attrs = attr_map(e, &name, file_row)?;
                        let id = attrs.get("id").map(String::as_str).unwrap_or("");
                        let at = || {
                            if id.is_empty() { Location::file_row(&name, file_row) } else { Location::row(&name, id, file_row) }
                        };
                        let t = time.ok_or_else(|| ImportError::invalid(at(), "road user outside a timestep"))?;
                        let num = |k: &str, required: bool| -> Result<Option<f64>, ImportError> {
                            match attrs.get(k) {
                                Some(v) => parse_num(v, k, at()).map(Some),
                                None if required => Err(ImportError::invalid(at(), format!("missing attribute {k}"))),
                                None => Ok(None),
                            }
                        };
                        let row = Row {
                            t,
                            id,
                            x: num("x", true)?.unwrap_or_default(),
                            y: num("y", true)?.unwrap_or_default(),
                            angle: num("angle", false)?,
                            speed: num("speed", false)?,
                            vtype: attrs
                                .get("type")
                                .map(String::as_str)
                                .ok_or_else(|| ImportError::invalid(at(), "missing attribute type"))?,
                            lane: attrs.get("lane").map(String::as_str),
                            kind,
                        };
                        // Remap the per-track row so the error names the sample index.
                        tracks.push(row, file_row)?;
                        file_row += 1;
                    }
                    _ => {}
                }
            }
            Event::End(ref e) if e.name().as_ref() == b"timestep" => time = None,
            Event::Eof => break,
            _ => {}
        }
        buf.clear();
    }
    if !saw_root {
        return Err(ImportError::invalid(Location::file(&name), "no <fcd-export> element: not SUMO FCD XML"));
    }
    Ok(tracks.finish())
}
