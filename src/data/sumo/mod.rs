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
//!   character of `state` is one signal link. Each link index becomes one
//!   [`SignalLog`](super::SignalLog) whose raw states are SUMO's letters
//!   ([`SignalMapping::sumo_letters`]).
//!
//! The class of a road user comes from a caller-supplied vehicle/person type → [`AgentClass`]
//! map; an unknown type is an error. SUMO's angle (degrees, clockwise from north) becomes a
//! counter-clockwise heading in radians from +x. Every problem returns an [`ImportError`] naming
//! the file, the track and the row; nothing is dropped silently.

mod fcd_parquet;
mod fcd_xml;
mod net;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use super::{AgentClass, ImportError, Location, Recording, Sample, SignalMapping, Track};

pub(super) use fcd_parquet::StrCol;
pub use fcd_parquet::{read_fcd_parquet, read_fcd_parquet_data};
pub use fcd_xml::{read_fcd_xml, read_fcd_xml_data};
pub use net::{NetLocation, read_location, read_tls_states};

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
mod tests;
