//! Importers for Eclipse SUMO output: floating-car data (FCD) as parquet or XML, and the
//! traffic-light state log.
//!
//! * FCD parquet (SUMO ≥ 1.20, `--fcd-output x.parquet`): flat columns `timestep_time`,
//!   `vehicle_id`, `vehicle_x`, `vehicle_y`, `vehicle_angle`, `vehicle_type`, `vehicle_speed`
//!   (and `vehicle_lane`, `vehicle_edge`, ...). Persons appear in the same `vehicle_*` columns
//!   with their person type; a time step without anybody is one row whose `vehicle_id` is null.
//! * FCD XML: `<fcd-export><timestep time=".."><vehicle id x y angle type speed/>
//!   <person .../></timestep>...`.
//! * Signal states: `<timedEvent type="SaveTLSSwitchStates" source="<tls>" dest="tls.xml"/>`
//!   (or `SaveTLSStates`) writes `<tlsStates><tlsState time id programID phase state/>`; every
//!   character of `state` is one signal link. Each link index becomes one [`SignalLog`] whose raw
//!   states are SUMO's letters ([`SignalMapping::sumo_letters`]).
//!
//! The class of a road user comes from a caller-supplied vehicle/person type → [`AgentClass`]
//! map; an unknown type is an error. SUMO's angle (degrees, clockwise from north) becomes a
//! counter-clockwise heading in radians from +x. Every problem returns an [`ImportError`] naming
//! the file, the track and the row; nothing is dropped silently.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, UInt32Type};
use arrow_array::{Array, ArrayRef};
use arrow_schema::DataType;
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use quick_xml::events::{BytesStart, Event};

use super::{AgentClass, ImportError, Location, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track};

/// SUMO vehicle/person type id → road-user class.
pub type ClassMap = BTreeMap<String, AgentClass>;

/// Converts SUMO's angle (degrees clockwise from north) into a counter-clockwise heading from
/// the +x axis, radians, in (-π, π].
pub fn sumo_angle_to_heading(angle_deg: f64) -> f64 {
    let mut h = (90.0 - angle_deg).to_radians();
    while h > std::f64::consts::PI {
        h -= std::f64::consts::TAU;
    }
    while h <= -std::f64::consts::PI {
        h += std::f64::consts::TAU;
    }
    h
}

/// Whether a row came from a `<vehicle>` or a `<person>` element (parquet cannot tell; both are
/// `Unknown` there and the class decides).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Vehicle,
    Person,
    Unknown,
}

/// One FCD row before it joins a track.
struct Row<'a> {
    t: f64,
    id: &'a str,
    x: f64,
    y: f64,
    angle: Option<f64>,
    speed: Option<f64>,
    vtype: &'a str,
    lane: Option<&'a str>,
    kind: Kind,
}

/// What an FCD import produced: the tracks, and for each track the junction-internal lanes
/// (SUMO lane ids starting with `:`) it drove through, in order, without repeats.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FcdData {
    /// Tracks in order of first appearance.
    pub tracks: Vec<Track>,
    /// Track id → internal lanes visited (only when the source names lanes).
    pub internal_lanes: HashMap<String, Vec<String>>,
}

/// Accumulates rows into tracks, enforcing the importer rules.
struct TrackBuilder<'c> {
    source: String,
    classes: &'c ClassMap,
    tracks: Vec<Track>,
    kinds: Vec<Kind>,
    types: Vec<String>,
    index: HashMap<String, usize>,
    internal_lanes: HashMap<String, Vec<String>>,
}

impl<'c> TrackBuilder<'c> {
    fn new(source: &str, classes: &'c ClassMap) -> Self {
        TrackBuilder {
            source: source.to_string(),
            classes,
            tracks: Vec::new(),
            kinds: Vec::new(),
            types: Vec::new(),
            index: HashMap::new(),
            internal_lanes: HashMap::new(),
        }
    }

    /// Adds one row; `file_row` is the data row in the file (used when the track is unknown).
    fn push(&mut self, row: Row<'_>, file_row: usize) -> Result<(), ImportError> {
        let src = self.source.as_str();
        if row.id.is_empty() {
            return Err(ImportError::invalid(Location::file_row(src, file_row), "empty id"));
        }
        let slot = match self.index.get(row.id) {
            Some(&slot) => slot,
            None => {
                let class = *self.classes.get(row.vtype).ok_or_else(|| {
                    ImportError::invalid(Location::row(src, row.id, 0), format!("unknown vehicle type {:?} (no class mapped)", row.vtype))
                })?;
                self.tracks.push(Track { id: row.id.to_string(), class, samples: Vec::new() });
                self.kinds.push(row.kind);
                self.types.push(row.vtype.to_string());
                self.index.insert(row.id.to_string(), self.tracks.len() - 1);
                self.tracks.len() - 1
            }
        };
        let sample_row = self.tracks[slot].samples.len();
        let at = || Location::row(src, row.id, sample_row);
        if self.kinds[slot] != row.kind {
            return Err(ImportError::invalid(at(), "duplicate id: used by both a vehicle and a person"));
        }
        if self.types[slot] != row.vtype {
            return Err(ImportError::invalid(
                at(),
                format!("duplicate id: type changes from {:?} to {:?} within one track", self.types[slot], row.vtype),
            ));
        }
        for (name, v) in
            [("time", Some(row.t)), ("x", Some(row.x)), ("y", Some(row.y))].into_iter().chain([("angle", row.angle), ("speed", row.speed)])
        {
            if let Some(v) = v
                && !v.is_finite()
            {
                return Err(ImportError::invalid(at(), format!("{name} is not finite ({v})")));
            }
        }
        if let Some(last) = self.tracks[slot].samples.last()
            && row.t <= last.t_s
        {
            return Err(ImportError::invalid(
                at(),
                format!("time {} s does not increase (previous {} s): non-increasing time or a duplicate id", row.t, last.t_s),
            ));
        }
        self.tracks[slot].samples.push(Sample {
            t_s: row.t,
            x_m: row.x,
            y_m: row.y,
            heading_rad: row.angle.map(sumo_angle_to_heading),
            speed_mps: row.speed,
        });
        if let Some(lane) = row.lane
            && lane.starts_with(':')
        {
            let lanes = self.internal_lanes.entry(row.id.to_string()).or_default();
            if lanes.last().map(String::as_str) != Some(lane) {
                lanes.push(lane.to_string());
            }
        }
        Ok(())
    }

    fn finish(self) -> FcdData {
        FcdData { tracks: self.tracks, internal_lanes: self.internal_lanes }
    }
}

/// A parquet column read as optional floats (float32 or float64).
enum FloatCol {
    F64(arrow_array::Float64Array),
    F32(arrow_array::Float32Array),
}

impl FloatCol {
    fn new(array: &ArrayRef) -> Option<Self> {
        match array.data_type() {
            DataType::Float64 => Some(FloatCol::F64(array.as_primitive::<Float64Type>().clone())),
            DataType::Float32 => Some(FloatCol::F32(array.as_primitive::<Float32Type>().clone())),
            _ => None,
        }
    }

    fn get(&self, i: usize) -> Option<f64> {
        match self {
            FloatCol::F64(a) => (!a.is_null(i)).then(|| a.value(i)),
            FloatCol::F32(a) => (!a.is_null(i)).then(|| a.value(i) as f64),
        }
    }
}

/// A parquet column read as optional strings (plain, large, view or dictionary-encoded).
pub(super) enum StrCol {
    Utf8(arrow_array::StringArray),
    Large(arrow_array::LargeStringArray),
    View(arrow_array::StringViewArray),
    DictI32(arrow_array::DictionaryArray<Int32Type>, arrow_array::StringArray),
    DictU32(arrow_array::DictionaryArray<UInt32Type>, arrow_array::StringArray),
}

impl StrCol {
    pub(super) fn new(array: &ArrayRef) -> Option<Self> {
        match array.data_type() {
            DataType::Utf8 => Some(StrCol::Utf8(array.as_string::<i32>().clone())),
            DataType::LargeUtf8 => Some(StrCol::Large(array.as_string::<i64>().clone())),
            DataType::Utf8View => Some(StrCol::View(array.as_string_view().clone())),
            DataType::Dictionary(key, value) if **value == DataType::Utf8 => match **key {
                DataType::Int32 => {
                    let d = array.as_dictionary::<Int32Type>().clone();
                    let v = d.values().as_string::<i32>().clone();
                    Some(StrCol::DictI32(d, v))
                }
                DataType::UInt32 => {
                    let d = array.as_dictionary::<UInt32Type>().clone();
                    let v = d.values().as_string::<i32>().clone();
                    Some(StrCol::DictU32(d, v))
                }
                _ => None,
            },
            _ => None,
        }
    }

    pub(super) fn get(&self, i: usize) -> Option<&str> {
        match self {
            StrCol::Utf8(a) => (!a.is_null(i)).then(|| a.value(i)),
            StrCol::Large(a) => (!a.is_null(i)).then(|| a.value(i)),
            StrCol::View(a) => (!a.is_null(i)).then(|| a.value(i)),
            StrCol::DictI32(d, v) => (!d.is_null(i)).then(|| v.value(d.keys().value(i) as usize)),
            StrCol::DictU32(d, v) => (!d.is_null(i)).then(|| v.value(d.keys().value(i) as usize)),
        }
    }
}

/// Reads SUMO FCD parquet into tracks.
pub fn read_fcd_parquet(path: &Path, classes: &ClassMap) -> Result<Vec<Track>, ImportError> {
    Ok(read_fcd_parquet_data(path, classes)?.tracks)
}

/// Reads SUMO FCD parquet into tracks plus the junction-internal lanes each track used.
pub fn read_fcd_parquet_data(path: &Path, classes: &ClassMap) -> Result<FcdData, ImportError> {
    let name = path.display().to_string();
    let file = File::open(path).map_err(|e| ImportError::unreadable(&name, e))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| ImportError::unreadable(&name, e))?;
    // SUMO names the flat columns after the first element it wrote: `vehicle_*` normally,
    // `person_*` when a person came first; either way every road user is in them.
    let schema = builder.parquet_schema();
    let names: Vec<String> = schema.columns().iter().map(|c| c.path().string()).collect();
    let prefix = ["vehicle", "person"].into_iter().find(|p| names.iter().any(|n| *n == format!("{p}_id"))).ok_or_else(|| {
        ImportError::invalid(Location::file(&name), "missing column vehicle_id (or person_id): is this SUMO FCD parquet output?")
    })?;
    let col_name = |field: &str| {
        if field == "timestep_time" { field.to_string() } else { format!("{prefix}_{field}") }
    };
    let wanted = ["timestep_time", "id", "x", "y", "angle", "type", "speed", "lane"].map(col_name);
    let mut leaves = Vec::new();
    for (i, n) in names.iter().enumerate() {
        if wanted.contains(n) {
            leaves.push(i);
        }
    }
    for r in &wanted[..6] {
        if !names.contains(r) {
            return Err(ImportError::invalid(Location::file(&name), format!("missing column {r} (is this SUMO FCD parquet output?)")));
        }
    }
    let mask = ProjectionMask::leaves(schema, leaves);
    let reader = builder.with_projection(mask).with_batch_size(65_536).build().map_err(|e| ImportError::unreadable(&name, e))?;
    let mut tracks = TrackBuilder::new(&name, classes);
    let mut row_base = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| ImportError::unreadable(&name, e))?;
        let col = |n: &str| batch.column_by_name(n);
        let float = |n: &str| -> Result<Option<FloatCol>, ImportError> {
            match col(n) {
                None => Ok(None),
                Some(a) => FloatCol::new(a)
                    .map(Some)
                    .ok_or_else(|| ImportError::invalid(Location::file(&name), format!("column {n} is not a float"))),
            }
        };
        let text = |n: &str| -> Result<Option<StrCol>, ImportError> {
            match col(n) {
                None => Ok(None),
                Some(a) => {
                    StrCol::new(a).map(Some).ok_or_else(|| ImportError::invalid(Location::file(&name), format!("column {n} is not text")))
                }
            }
        };
        let missing = |n: &str| ImportError::invalid(Location::file(&name), format!("missing column {n}"));
        let [c_t, c_id, c_x, c_y, c_angle, c_type, c_speed, c_lane] = &wanted;
        let t = float(c_t)?.ok_or_else(|| missing(c_t))?;
        let ids = text(c_id)?.ok_or_else(|| missing(c_id))?;
        let x = float(c_x)?.ok_or_else(|| missing(c_x))?;
        let y = float(c_y)?.ok_or_else(|| missing(c_y))?;
        let angle = float(c_angle)?.ok_or_else(|| missing(c_angle))?;
        let types = text(c_type)?.ok_or_else(|| missing(c_type))?;
        let speed = float(c_speed)?;
        let lane = text(c_lane)?;
        for i in 0..batch.num_rows() {
            let file_row = row_base + i;
            // A time step without road users is one row with a null id.
            let Some(id) = ids.get(i) else { continue };
            let at = || Location::row(&name, id, file_row);
            let need = |v: Option<f64>, what: &str| v.ok_or_else(|| ImportError::invalid(at(), format!("{what} is missing")));
            let row = Row {
                t: need(t.get(i), "time")?,
                id,
                x: need(x.get(i), "x")?,
                y: need(y.get(i), "y")?,
                angle: angle.get(i),
                speed: speed.as_ref().and_then(|s| s.get(i)),
                vtype: types.get(i).ok_or_else(|| ImportError::invalid(at(), "type is missing"))?,
                lane: lane.as_ref().and_then(|l| l.get(i)),
                kind: Kind::Unknown,
            };
            tracks.push(row, file_row)?;
        }
        row_base += batch.num_rows();
    }
    Ok(tracks.finish())
}

fn attr_map(e: &BytesStart<'_>, source: &str, file_row: usize) -> Result<HashMap<String, String>, ImportError> {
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

fn parse_num(value: &str, what: &str, at: Location) -> Result<f64, ImportError> {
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

/// Reads a SUMO run (FCD parquet or XML by extension, plus an optional TLS state file) into a
/// validated [`Recording`] with SUMO letter mapping.
pub fn read_recording(site_id: &str, fcd: &Path, tls: Option<&Path>, classes: &ClassMap) -> Result<Recording, ImportError> {
    let is_parquet = fcd.extension().and_then(|e| e.to_str()) == Some("parquet");
    let tracks = if is_parquet { read_fcd_parquet(fcd, classes)? } else { read_fcd_xml(fcd, classes)? };
    let signals = match tls {
        Some(p) => read_tls_states(p, None)?,
        None => Vec::new(),
    };
    let recording = Recording { site_id: site_id.to_string(), tracks, signals, signal_mapping: SignalMapping::sumo_letters() };
    recording.validate(&fcd.display().to_string())?;
    Ok(recording)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::CanonicalSignal;

    fn fixture(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sumo").join(name)
    }

    fn classes() -> ClassMap {
        [("car", AgentClass::Car), ("truck", AgentClass::Truck), ("ped", AgentClass::Pedestrian)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect()
    }

    fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    const FCD_OK: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<fcd-export>
    <timestep time="0.00"/>
    <timestep time="0.10">
        <vehicle id="v1" x="10.00" y="5.00" angle="90.00" type="car" speed="3.00" pos="1.0" lane="a_0"/>
        <person id="p1" x="0.00" y="0.00" angle="0.00" type="ped" speed="1.20" pos="0" edge="a"/>
    </timestep>
    <timestep time="0.20">
        <vehicle id="v1" x="10.30" y="5.00" angle="90.00" type="car" speed="3.00" pos="1.3" lane=":C_0_0"/>
    </timestep>
</fcd-export>
"#;

    #[test]
    fn angle_converts_to_ccw_radians_from_x() {
        use std::f64::consts::{FRAC_PI_2, PI};
        assert!((sumo_angle_to_heading(0.0) - FRAC_PI_2).abs() < 1e-12); // north
        assert!(sumo_angle_to_heading(90.0).abs() < 1e-12); // east
        assert!((sumo_angle_to_heading(180.0) + FRAC_PI_2).abs() < 1e-12); // south
        assert!((sumo_angle_to_heading(270.0) - PI).abs() < 1e-12); // west
    }

    #[test]
    fn small_xml_reads_vehicles_and_persons() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "fcd.xml", FCD_OK);
        let data = read_fcd_xml_data(&p, &classes()).unwrap();
        assert_eq!(data.tracks.len(), 2);
        let v = &data.tracks[0];
        assert_eq!((v.id.as_str(), v.class, v.samples.len()), ("v1", AgentClass::Car, 2));
        assert!(v.samples[0].heading_rad.unwrap().abs() < 1e-9);
        assert_eq!(data.tracks[1].class, AgentClass::Pedestrian);
        assert_eq!(data.internal_lanes["v1"], vec![":C_0_0".to_string()]);
    }

    fn err_of(text: &str) -> ImportError {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "bad.xml", text);
        read_fcd_xml(&p, &classes()).unwrap_err()
    }

    #[test]
    fn bad_xml_inputs_name_file_track_and_row() {
        let nan = FCD_OK.replace(r#"x="10.30""#, r#"x="NaN""#);
        let e = err_of(&nan);
        assert_eq!(e.location().track.as_deref(), Some("v1"));
        assert!(e.location().row.is_some());
        assert!(e.to_string().contains("bad.xml"), "{e}");
        assert!(e.to_string().contains("not finite"), "{e}");

        let inf = FCD_OK.replace(r#"speed="1.20""#, r#"speed="inf""#);
        assert!(err_of(&inf).to_string().contains("p1"));

        let back = FCD_OK.replace(r#"<timestep time="0.20">"#, r#"<timestep time="0.10">"#);
        let e = err_of(&back);
        assert!(e.to_string().contains("does not increase"), "{e}");
        assert_eq!(e.location().track.as_deref(), Some("v1"));

        let dup = FCD_OK.replace(r#"<person id="p1""#, r#"<person id="v1""#);
        let e = err_of(&dup);
        assert!(e.to_string().contains("duplicate id"), "{e}");

        let unknown = FCD_OK.replace(r#"type="ped""#, r#"type="tram""#);
        let e = err_of(&unknown);
        assert!(e.to_string().contains("unknown vehicle type"), "{e}");
        assert_eq!(e.location().track.as_deref(), Some("p1"));

        let missing = FCD_OK.replace(r#" y="5.00""#, "");
        assert!(err_of(&missing).to_string().contains("missing attribute y"));

        let e = err_of("<fcd-export><timestep time=\"0\"><vehicle id=\"a\"");
        assert!(matches!(e, ImportError::Invalid { .. }));

        let e = read_fcd_xml(Path::new("/nonexistent/fcd.xml"), &classes()).unwrap_err();
        assert!(matches!(e, ImportError::Unreadable { .. }));
        assert!(e.to_string().contains("/nonexistent/fcd.xml"));
        let e = read_fcd_parquet(Path::new("/nonexistent/fcd.parquet"), &classes()).unwrap_err();
        assert!(matches!(e, ImportError::Unreadable { .. }));
    }

    #[test]
    fn garbage_parquet_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), "fcd.parquet", "this is not parquet");
        assert!(read_fcd_parquet(&p, &classes()).is_err());
    }

    #[test]
    fn tls_states_become_one_log_per_link() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            dir.path(),
            "tls.xml",
            r#"<tlsStates>
    <tlsState time="0.00" id="C" programID="0" phase="0" state="Grg"/>
    <tlsState time="30.00" id="C" programID="0" phase="1" state="yrg"/>
    <tlsState time="34.00" id="C" programID="0" phase="2" state="rGg"/>
</tlsStates>"#,
        );
        let logs = read_tls_states(&p, None).unwrap();
        assert_eq!(logs.len(), 3);
        assert_eq!(logs[0].changes.len(), 3);
        assert_eq!(logs[2].changes.len(), 1);
        let rec = Recording { site_id: "t".into(), tracks: vec![], signals: logs, signal_mapping: SignalMapping::sumo_letters() };
        assert_eq!(rec.signal_at("0", 31.0), CanonicalSignal::Yellow);
        assert_eq!(rec.signal_at("1", 40.0), CanonicalSignal::ProtectedGreen);
        assert_eq!(rec.signal_at("2", 40.0), CanonicalSignal::PermissiveGreen);

        let bad = write(
            dir.path(),
            "bad_tls.xml",
            r#"<tlsStates><tlsState time="5" id="C" state="Gr"/><tlsState time="4" id="C" state="rG"/></tlsStates>"#,
        );
        let e = read_tls_states(&bad, None).unwrap_err();
        assert_eq!(e.location().track.as_deref(), Some("C"));
        assert_eq!(e.location().row, Some(1));
    }

    /// The committed fixture is one short real SUMO 1.28 run written both as parquet and XML.
    #[test]
    fn parquet_and_xml_fixtures_agree() {
        let classes = fixture_classes();
        let a = read_fcd_parquet_data(&fixture("fcd.parquet"), &classes).unwrap();
        let b = read_fcd_xml_data(&fixture("fcd.xml"), &classes).unwrap();
        assert!(a.tracks.len() > 5);
        assert!(a.tracks.iter().any(|t| t.class == AgentClass::Pedestrian));
        assert!(a.tracks.iter().any(|t| t.class.is_vehicle()));
        assert_eq!(a.tracks.len(), b.tracks.len());
        let by_id: HashMap<_, _> = b.tracks.iter().map(|t| (t.id.as_str(), t)).collect();
        for ta in &a.tracks {
            let tb = by_id[ta.id.as_str()];
            assert_eq!(ta.class, tb.class, "{}", ta.id);
            assert_eq!(ta.samples.len(), tb.samples.len(), "{}", ta.id);
            for (sa, sb) in ta.samples.iter().zip(&tb.samples) {
                // XML rounds to 2 decimals; parquet keeps full precision.
                assert!((sa.t_s - sb.t_s).abs() < 1e-6);
                assert!((sa.x_m - sb.x_m).abs() < 0.006, "{} {sa:?} {sb:?}", ta.id);
                assert!((sa.y_m - sb.y_m).abs() < 0.006, "{} {sa:?} {sb:?}", ta.id);
                let dh = (sa.heading_rad.unwrap() - sb.heading_rad.unwrap()).rem_euclid(std::f64::consts::TAU);
                assert!(dh.min(std::f64::consts::TAU - dh) < 1e-3);
                assert!((sa.speed_mps.unwrap() - sb.speed_mps.unwrap()).abs() < 0.006);
            }
        }
        assert_eq!(a.internal_lanes, b.internal_lanes);
        let rec = read_recording("fx", &fixture("fcd.parquet"), Some(&fixture("tls.xml")), &classes).unwrap();
        assert!(!rec.signals.is_empty());
        assert!(rec.signals.iter().all(|s| !s.changes.is_empty()));
    }

    fn fixture_classes() -> ClassMap {
        [("car", AgentClass::Car), ("truck", AgentClass::Truck), ("ped", AgentClass::Pedestrian)]
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect()
    }

    /// When a person is the first road user SUMO writes, the columns are `person_*`.
    #[test]
    fn person_first_parquet_reads_the_same_way() {
        let data = read_fcd_parquet_data(&fixture("fcd_person_first.parquet"), &fixture_classes()).unwrap();
        assert!(data.tracks.iter().any(|t| t.class == AgentClass::Pedestrian));
        assert!(data.tracks.iter().any(|t| t.class == AgentClass::Car));
    }

    #[test]
    fn unknown_class_in_parquet_is_an_error() {
        let mut classes = fixture_classes();
        classes.remove("ped");
        let e = read_fcd_parquet(&fixture("fcd.parquet"), &classes).unwrap_err();
        assert!(e.to_string().contains("unknown vehicle type"), "{e}");
        assert!(e.location().track.is_some());
    }

    #[test]
    fn missing_column_is_an_error() {
        // The native store's tracks.parquet is parquet but not FCD.
        let dir = tempfile::tempdir().unwrap();
        let rec = Recording {
            site_id: "x".into(),
            tracks: vec![Track {
                id: "a".into(),
                class: AgentClass::Car,
                samples: vec![Sample { t_s: 0.0, x_m: 0.0, y_m: 0.0, heading_rad: None, speed_mps: None }],
            }],
            signals: vec![],
            signal_mapping: SignalMapping::default(),
        };
        crate::data::store::write_dir(&rec, dir.path()).unwrap();
        let e = read_fcd_parquet(&dir.path().join("tracks.parquet"), &classes()).unwrap_err();
        assert!(e.to_string().contains("missing column"), "{e}");
    }
}
