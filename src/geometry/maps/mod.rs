//! Geometry from maps: a J2735 MAP message (JSON), a Lanelet2 OSM map or an OpenDRIVE file
//! becomes the same [`SiteGeometry`] that induction from tracks gives — movements with entry and
//! exit zones, turn, polyline and support (0: no track has confirmed them yet), stop lines with
//! their movements and signal group, and the signal mapping — plus the site's WGS84 origin when
//! the map carries one. One module per format parses its file into [`MapPath`]s and
//! [`MapStop`]s; [`assemble`] turns those into the validated geometry.

pub mod j2735;
pub mod lanelet2;
pub mod opendrive;

use std::collections::{BTreeMap, BTreeSet};

use serde::{Deserialize, Serialize};

use super::geo::GeoOrigin;
use super::{Movement, SiteGeometry, StopLine, Turn, Zone, ZoneKind, path};
use crate::data::SignalMapping;

/// The map formats a site can be registered from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MapFormat {
    /// SAE J2735 MAP message, ODE JSON or the ODE converter's ProcessedMap GeoJSON.
    J2735Map,
    /// Lanelet2 map in OSM XML.
    Lanelet2,
    /// ASAM OpenDRIVE (`.xodr`).
    OpenDrive,
}

impl MapFormat {
    /// Every format with its name in forms and files.
    pub const ALL: [(MapFormat, &'static str); 3] =
        [(MapFormat::J2735Map, "j2735_map"), (MapFormat::Lanelet2, "lanelet2"), (MapFormat::OpenDrive, "opendrive")];

    /// The format named `name`, if any.
    pub fn parse(name: &str) -> Option<MapFormat> {
        MapFormat::ALL.iter().find(|(_, n)| *n == name).map(|(f, _)| *f)
    }

    /// The names, comma-separated (for error messages).
    pub fn names() -> String {
        MapFormat::ALL.iter().map(|(_, n)| *n).collect::<Vec<_>>().join(", ")
    }
}

/// A map that could not be read: the file, the element (a JSON path, an OSM relation, ...) and
/// what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{file}: {element}: {message}")]
pub struct MapError {
    /// The file (or upload) name.
    pub file: String,
    /// The offending element.
    pub element: String,
    /// What is wrong.
    pub message: String,
}

impl MapError {
    /// An error at `element` of `file`.
    pub fn new(file: &str, element: impl Into<String>, message: impl Into<String>) -> MapError {
        MapError { file: file.to_string(), element: element.into(), message: message.into() }
    }
}

/// What the caller knows beyond the file.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MapOptions {
    /// The origin of the site frame (Lanelet2: the tangent plane node lat/lon are projected
    /// onto; default: the map's own, see [`lanelet2`]).
    pub origin: Option<GeoOrigin>,
}

/// A map read into the site's contract.
#[derive(Debug, Clone, PartialEq)]
pub struct MapImport {
    /// The geometry, validated.
    pub geometry: SiteGeometry,
    /// The WGS84 origin of its frame, when the map is georeferenced.
    pub origin: Option<GeoOrigin>,
    /// What the importer left out and why (e.g. a stop line no movement crosses).
    pub notes: Vec<String>,
}

/// Reads `bytes` (the file `file`) in `format` as site `site_id`'s geometry. A J2735 MAP carries
/// its own origin (`refPoint`), and so does a georeferenced OpenDRIVE map: giving another is an
/// error.
pub fn import(format: MapFormat, site_id: &str, file: &str, bytes: &[u8], options: MapOptions) -> Result<MapImport, MapError> {
    match format {
        MapFormat::J2735Map if options.origin.is_some() => {
            Err(MapError::new(file, "origin", "a J2735 MAP carries its own origin (refPoint); give no other"))
        }
        MapFormat::J2735Map => j2735::import(site_id, file, bytes),
        MapFormat::Lanelet2 => lanelet2::import(site_id, file, bytes, options),
        MapFormat::OpenDrive => opendrive::import(site_id, file, bytes, options),
    }
}

/// One path through the site a format found: from an entry lane to an exit lane, in driving
/// order, site frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MapPath {
    /// The entry lane's id in the map (becomes the entry zone `<id>.in`).
    pub entry_lane: String,
    /// The exit lane's id in the map (becomes the exit zone `<id>.out`).
    pub exit_lane: String,
    /// The approach (leg) of the entry lane, e.g. a J2735 ingress approach.
    pub entry_leg: String,
    /// The leg of the exit lane.
    pub exit_leg: String,
    /// Vertices in driving order, metres.
    pub polyline: Vec<[f64; 2]>,
}

impl MapPath {
    /// The movement id: `<entry lane>-<exit lane>`.
    pub fn id(&self) -> String {
        format!("{}-{}", self.entry_lane, self.exit_lane)
    }

    /// The turn, from the heading change between the path's first and last `HEADING_SPAN_M`.
    pub fn turn(&self) -> Turn {
        Turn::from_heading_change(path::heading_change(&dedup_points(self.polyline.iter().copied()), HEADING_SPAN_M), false)
    }
}

/// A stop line a format found, with the paths (indices into the [`MapPath`]s) that stop at it.
#[derive(Debug, Clone, PartialEq)]
pub struct MapStop {
    /// The line's two ends, metres.
    pub segment: [[f64; 2]; 2],
    /// Indices of the paths that stop at it.
    pub paths: Vec<usize>,
    /// The controller signal group, when the map names one.
    pub signal_group: Option<String>,
}

/// Half the side of the square zone around a path's first or last vertex, metres.
const ZONE_HALF_M: f64 = 2.0;
/// Vertices closer than this to the previous one are dropped, metres.
const MIN_STEP_M: f64 = 0.01;
/// Arc length over which the start and end headings of a path are measured, metres.
const HEADING_SPAN_M: f64 = 5.0;

fn square(c: [f64; 2]) -> Vec<[f64; 2]> {
    let h = ZONE_HALF_M;
    vec![[c[0] - h, c[1] - h], [c[0] + h, c[1] - h], [c[0] + h, c[1] + h], [c[0] - h, c[1] + h]]
}

/// Drops vertices within `MIN_STEP_M` of the previous kept one.
pub fn dedup_points(points: impl IntoIterator<Item = [f64; 2]>) -> Vec<[f64; 2]> {
    let mut out: Vec<[f64; 2]> = Vec::new();
    for p in points {
        if out.last().is_none_or(|&q| path::dist(p, q) > MIN_STEP_M) {
            out.push(p);
        }
    }
    out
}

/// The site geometry of `paths` and `stops`: one movement per path (turn from its heading
/// change), square entry/exit zones around its ends, stop lines with their movement ids; checked
/// with [`SiteGeometry::validate`] (an error names `file`).
pub fn assemble(
    site_id: &str,
    file: &str,
    paths: &[MapPath],
    stops: &[MapStop],
    signal_mapping: SignalMapping,
) -> Result<SiteGeometry, MapError> {
    let mut zones: BTreeMap<String, Zone> = BTreeMap::new();
    let mut movements = Vec::with_capacity(paths.len());
    for p in paths {
        let polyline = dedup_points(p.polyline.iter().copied());
        let (Some(&first), Some(&last)) = (polyline.first(), polyline.last()) else {
            return Err(MapError::new(file, format!("movement {}", p.id()), "has no vertices"));
        };
        for (id, kind, leg, at) in [
            (format!("{}.in", p.entry_lane), ZoneKind::Entry, &p.entry_leg, first),
            (format!("{}.out", p.exit_lane), ZoneKind::Exit, &p.exit_leg, last),
        ] {
            zones.entry(id.clone()).or_insert_with(|| Zone { id, kind, leg: leg.clone(), polygon: square(at) });
        }
        let turn = p.turn();
        movements.push(Movement {
            id: p.id(),
            entry_zone: format!("{}.in", p.entry_lane),
            exit_zone: format!("{}.out", p.exit_lane),
            turn,
            polyline,
            support: 0,
        });
    }
    let stop_lines = stops
        .iter()
        .map(|s| {
            let ids: BTreeSet<String> = s.paths.iter().map(|&i| paths[i].id()).collect();
            StopLine { segment: s.segment, movement_ids: ids.into_iter().collect(), signal_group: s.signal_group.clone() }
        })
        .collect();
    let geometry =
        SiteGeometry { site_id: site_id.to_string(), zones: zones.into_values().collect(), movements, stop_lines, signal_mapping };
    geometry.validate().map_err(|e| MapError::new(file, e.field, e.message))?;
    Ok(geometry)
}

/// A stop line across the lane at `at`, perpendicular to `direction` (any vector along the
/// lane), `width_m` long.
pub fn stop_across(at: [f64; 2], direction: [f64; 2], width_m: f64) -> [[f64; 2]; 2] {
    let norm = direction[0].hypot(direction[1]).max(1e-12);
    let (nx, ny) = (-direction[1] / norm * width_m / 2.0, direction[0] / norm * width_m / 2.0);
    [[at[0] + nx, at[1] + ny], [at[0] - nx, at[1] - ny]]
}

/// A map of `tests/fixtures/maps/` (the unit tests' samples).
#[cfg(test)]
fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(format!("{}/tests/fixtures/maps/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}
