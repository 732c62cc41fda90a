//! Trajectory-induced movement geometry (paper §IV "Trajectory-induced geometry", Appendix
//! "Data Preprocessing"): entry/exit zones found from where tracks cross the edge of the observed
//! region, one representative polyline per movement summarised with dynamic time warping, stop
//! lines from stopped queues, and the signal-group ↔ movement association inferred from data.
//!
//! [`SiteGeometry`] is the contract `/sites` stores: it is either induced from a geometry-building
//! interval ([`induce()`]) or uploaded ([`SiteGeometry::from_json`], which validates it and names
//! the offending field).

pub mod association;
pub mod geo;
pub mod induce;
pub mod maps;
pub mod path;
pub mod stop_lines;
pub mod tracks;
pub mod zones;

use std::collections::HashSet;

use serde::{Deserialize, Serialize};

use crate::data::SignalMapping;

pub use induce::{InduceConfig, induce};

/// Turn type of a movement, from the heading change along its path (counter-clockwise positive:
/// a left turn turns counter-clockwise).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Turn {
    Left,
    Through,
    Right,
    UTurn,
}

impl Turn {
    /// The snake-case name used in files.
    pub fn as_str(self) -> &'static str {
        match self {
            Turn::Left => "left",
            Turn::Through => "through",
            Turn::Right => "right",
            Turn::UTurn => "u_turn",
        }
    }

    /// Right of way when two movements conflict: a through movement outranks a right turn,
    /// which outranks a left turn, which outranks a U-turn.
    pub fn priority(self) -> u8 {
        match self {
            Turn::Through => 3,
            Turn::Right => 2,
            Turn::Left => 1,
            Turn::UTurn => 0,
        }
    }

    /// Classifies a heading change (radians, counter-clockwise positive, in (-π, π]).
    pub fn from_heading_change(delta_rad: f64, same_leg: bool) -> Turn {
        let deg = delta_rad.to_degrees();
        if same_leg || deg.abs() >= 150.0 {
            Turn::UTurn
        } else if deg >= 35.0 {
            Turn::Left
        } else if deg <= -35.0 {
            Turn::Right
        } else {
            Turn::Through
        }
    }
}

/// Whether two movements, given as (entry zone, exit zone, path), conflict: movements from the
/// same entry zone diverge and do not; movements to the same exit zone merge and do; others do
/// where their paths cross.
pub fn movements_conflict(a: (&str, &str, &[[f64; 2]]), b: (&str, &str, &[[f64; 2]])) -> bool {
    if a.0 == b.0 {
        return false;
    }
    if a.1 == b.1 {
        return true;
    }
    paths_cross(a.2, b.2)
}

/// Whether two paths cross properly (touching, as at a shared end, does not count).
pub fn paths_cross(a: &[[f64; 2]], b: &[[f64; 2]]) -> bool {
    a.windows(2).any(|s| b.windows(2).any(|t| path::segments_cross(s[0], s[1], t[0], t[1])))
}

/// Whether a zone is where tracks enter or leave the observed region.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ZoneKind {
    Entry,
    Exit,
}

/// An entry or exit zone: a polygon (site frame) in which complete tracks start or end.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Zone {
    /// Stable id, e.g. `L0.in`.
    pub id: String,
    /// Entry or exit.
    pub kind: ZoneKind,
    /// The leg (approach) this zone belongs to, e.g. `L0`.
    pub leg: String,
    /// Polygon corners, metres, site frame (at least three).
    pub polygon: Vec<[f64; 2]>,
}

impl Zone {
    /// Whether `p` lies inside the polygon (even-odd rule).
    pub fn contains(&self, p: [f64; 2]) -> bool {
        path::point_in_polygon(p, &self.polygon)
    }
}

/// One movement: an (entry zone, exit zone) pair with its representative path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Movement {
    /// Stable id, `<entry leg>-<exit leg>`.
    pub id: String,
    /// Entry zone id.
    pub entry_zone: String,
    /// Exit zone id.
    pub exit_zone: String,
    /// Turn type.
    pub turn: Turn,
    /// Representative path in driving order, metres, site frame; consecutive vertices are the
    /// short directed segments the encoder consumes.
    pub polyline: Vec<[f64; 2]>,
    /// Tracks that supported it.
    pub support: usize,
}

impl Movement {
    /// The directed segments `(from, to)` of the polyline.
    pub fn segments(&self) -> impl Iterator<Item = ([f64; 2], [f64; 2])> + '_ {
        self.polyline.windows(2).map(|w| (w[0], w[1]))
    }
}

/// A stop line across one approach lane group.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StopLine {
    /// The line's two ends, metres, site frame.
    pub segment: [[f64; 2]; 2],
    /// Movements that stop at it.
    pub movement_ids: Vec<String>,
    /// The controller signal group (its own label) that governs it, when known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub signal_group: Option<String>,
}

/// The geometry of one site: what `/sites` stores.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteGeometry {
    /// The site.
    pub site_id: String,
    /// Entry and exit zones (induced or uploaded).
    #[serde(default)]
    pub zones: Vec<Zone>,
    /// Movements with enough support.
    pub movements: Vec<Movement>,
    /// Stop lines.
    #[serde(default)]
    pub stop_lines: Vec<StopLine>,
    /// The site's raw signal label → canonical state mapping.
    #[serde(default)]
    pub signal_mapping: SignalMapping,
}

/// A geometry that failed validation: the offending field (a JSON path such as
/// `movements[2].polyline`) and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct GeometryError {
    /// JSON path of the offending field.
    pub field: String,
    /// What is wrong.
    pub message: String,
}

impl GeometryError {
    fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        GeometryError { field: field.into(), message: message.into() }
    }
}

fn check_points(field: &str, points: &[[f64; 2]], min_len: usize) -> Result<(), GeometryError> {
    if points.len() < min_len {
        return Err(GeometryError::new(
            field,
            if points.is_empty() { "is empty".to_string() } else { format!("needs at least {min_len} points, has {}", points.len()) },
        ));
    }
    for (i, p) in points.iter().enumerate() {
        if !p[0].is_finite() || !p[1].is_finite() {
            return Err(GeometryError::new(format!("{field}[{i}]"), format!("coordinate is not finite ({}, {})", p[0], p[1])));
        }
    }
    Ok(())
}

impl SiteGeometry {
    /// Parses and validates an uploaded geometry; a parse error names the JSON position, a
    /// validation error the field.
    pub fn from_json(bytes: &[u8]) -> Result<SiteGeometry, GeometryError> {
        let geometry: SiteGeometry = serde_json::from_slice(bytes)
            .map_err(|e| GeometryError::new(format!("line {} column {}", e.line(), e.column()), e.to_string()))?;
        geometry.validate()?;
        Ok(geometry)
    }

    /// Checks the invariants: non-empty site id, unique non-empty ids, polylines of at least
    /// two finite points with no zero-length segment, zones of at least three finite corners,
    /// movement zones that exist, stop lines of two distinct finite ends that reference at least
    /// one existing movement, finite non-negative support.
    pub fn validate(&self) -> Result<(), GeometryError> {
        if self.site_id.trim().is_empty() {
            return Err(GeometryError::new("site_id", "is empty"));
        }
        let mut zone_ids = HashSet::new();
        for (i, zone) in self.zones.iter().enumerate() {
            let field = format!("zones[{i}]");
            if zone.id.trim().is_empty() {
                return Err(GeometryError::new(format!("{field}.id"), "is empty"));
            }
            if !zone_ids.insert(zone.id.as_str()) {
                return Err(GeometryError::new(format!("{field}.id"), format!("duplicate zone id {:?}", zone.id)));
            }
            check_points(&format!("{field}.polygon"), &zone.polygon, 3)?;
        }
        if self.movements.is_empty() {
            return Err(GeometryError::new("movements", "is empty"));
        }
        let mut movement_ids = HashSet::new();
        for (i, m) in self.movements.iter().enumerate() {
            let field = format!("movements[{i}]");
            if m.id.trim().is_empty() {
                return Err(GeometryError::new(format!("{field}.id"), "is empty"));
            }
            if !movement_ids.insert(m.id.as_str()) {
                return Err(GeometryError::new(format!("{field}.id"), format!("duplicate movement id {:?}", m.id)));
            }
            for (name, zone) in [("entry_zone", &m.entry_zone), ("exit_zone", &m.exit_zone)] {
                if zone.trim().is_empty() {
                    return Err(GeometryError::new(format!("{field}.{name}"), "is empty"));
                }
                if !self.zones.is_empty() && !zone_ids.contains(zone.as_str()) {
                    return Err(GeometryError::new(format!("{field}.{name}"), format!("references no zone ({zone:?})")));
                }
            }
            check_points(&format!("{field}.polyline"), &m.polyline, 2)?;
            for (k, w) in m.polyline.windows(2).enumerate() {
                if path::dist(w[0], w[1]) <= 1e-9 {
                    return Err(GeometryError::new(
                        format!("{field}.polyline[{}]", k + 1),
                        "repeats the previous point (zero-length segment)",
                    ));
                }
            }
        }
        for (i, line) in self.stop_lines.iter().enumerate() {
            let field = format!("stop_lines[{i}]");
            check_points(&format!("{field}.segment"), &line.segment, 2)?;
            if path::dist(line.segment[0], line.segment[1]) <= 1e-9 {
                return Err(GeometryError::new(format!("{field}.segment"), "has zero length"));
            }
            if line.movement_ids.is_empty() {
                return Err(GeometryError::new(format!("{field}.movement_ids"), "references no movement (empty)"));
            }
            for (k, id) in line.movement_ids.iter().enumerate() {
                if !movement_ids.contains(id.as_str()) {
                    return Err(GeometryError::new(format!("{field}.movement_ids[{k}]"), format!("references no movement ({id:?})")));
                }
            }
            if let Some(group) = &line.signal_group
                && group.trim().is_empty()
            {
                return Err(GeometryError::new(format!("{field}.signal_group"), "is empty"));
            }
        }
        Ok(())
    }

    /// The movement with `id`.
    pub fn movement(&self, id: &str) -> Option<&Movement> {
        self.movements.iter().find(|m| m.id == id)
    }

    /// The signal group inferred or registered for movement `id` (from its stop line).
    pub fn signal_group_of(&self, id: &str) -> Option<&str> {
        self.stop_lines.iter().find(|l| l.movement_ids.iter().any(|m| m == id)).and_then(|l| l.signal_group.as_deref())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> SiteGeometry {
        SiteGeometry {
            site_id: "s".into(),
            zones: vec![
                Zone { id: "L0.in".into(), kind: ZoneKind::Entry, leg: "L0".into(), polygon: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]] },
                Zone { id: "L1.out".into(), kind: ZoneKind::Exit, leg: "L1".into(), polygon: vec![[5.0, 0.0], [6.0, 0.0], [6.0, 1.0]] },
            ],
            movements: vec![Movement {
                id: "L0-L1".into(),
                entry_zone: "L0.in".into(),
                exit_zone: "L1.out".into(),
                turn: Turn::Through,
                polyline: vec![[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]],
                support: 4,
            }],
            stop_lines: vec![StopLine {
                segment: [[1.0, -2.0], [1.0, 2.0]],
                movement_ids: vec!["L0-L1".into()],
                signal_group: Some("1".into()),
            }],
            signal_mapping: SignalMapping::sumo_letters(),
        }
    }

    fn rejected(json: serde_json::Value) -> GeometryError {
        SiteGeometry::from_json(json.to_string().as_bytes()).expect_err("must be rejected")
    }

    #[test]
    fn valid_geometry_round_trips() {
        let g = sample();
        let json = serde_json::to_vec(&g).unwrap();
        assert_eq!(SiteGeometry::from_json(&json).unwrap(), g);
    }

    #[test]
    fn malformed_geometry_uploads_are_rejected_with_the_field_named() {
        let base = serde_json::to_value(sample()).unwrap();

        let mut v = base.clone();
        v["movements"][0]["polyline"] = serde_json::json!([]);
        let e = rejected(v);
        assert_eq!(e.field, "movements[0].polyline", "{e}");
        assert!(e.message.contains("empty"), "{e}");

        // JSON has no NaN; an out-of-range literal is refused by the parser.
        let text = serde_json::to_string(&base).unwrap().replacen("2.0,0.0", "1e999,0.0", 1);
        assert!(SiteGeometry::from_json(text.as_bytes()).is_err());
        let mut g = sample();
        g.movements[0].polyline[2][1] = f64::NAN;
        let e = g.validate().expect_err("NaN coordinate");
        assert_eq!(e.field, "movements[0].polyline[2]", "{e}");
        let mut g = sample();
        g.stop_lines[0].segment[0][0] = f64::NAN;
        assert_eq!(g.validate().unwrap_err().field, "stop_lines[0].segment[0]");

        let mut v = base.clone();
        v["stop_lines"][0]["movement_ids"] = serde_json::json!(["nope"]);
        let e = rejected(v);
        assert_eq!(e.field, "stop_lines[0].movement_ids[0]", "{e}");
        assert!(e.message.contains("references no movement"), "{e}");

        let mut v = base.clone();
        v["stop_lines"][0]["movement_ids"] = serde_json::json!([]);
        assert_eq!(rejected(v).field, "stop_lines[0].movement_ids");

        let mut v = base.clone();
        v["movements"][0]["entry_zone"] = serde_json::json!("L9.in");
        assert_eq!(rejected(v).field, "movements[0].entry_zone");

        let mut v = base.clone();
        v["zones"][0]["polygon"] = serde_json::json!([[0.0, 0.0]]);
        assert_eq!(rejected(v).field, "zones[0].polygon");

        let mut v = base.clone();
        v["movements"] = serde_json::json!([]);
        assert_eq!(rejected(v).field, "movements");

        let mut v = base;
        v["movements"][0]["turn"] = serde_json::json!("sideways");
        let e = rejected(v);
        assert!(e.message.contains("sideways"), "{e}");
    }
}
