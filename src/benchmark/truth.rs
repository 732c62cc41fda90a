//! The ground-truth sidecar written beside each benchmark recording (`truth.json`).
//!
//! It holds what SUMO knows and a roadside camera does not: the lane shapes that serve each
//! movement, the true signal-group ↔ movement mapping, the true vehicle ids behind the sensed
//! track ids, and the field of view. Beside it, `truth_tracks.parquet` ([`CLEAN_TRACKS_FILE`])
//! holds every sensed track's clean positions, so that a metric can be read against the clean
//! future as well as the recorded one. Both are for checks (geometry accuracy, association
//! accuracy, stats, noise floors), never for training. All coordinates are in the site's own
//! (recording) frame.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

pub use crate::geometry::Turn;

use crate::data::ImportError;
use crate::data::Location;

/// File name of the sidecar inside a site directory.
pub const TRUTH_FILE: &str = "truth.json";

/// File of the clean tracks inside a site directory: for every sensed track, SUMO's own
/// position of the point the camera reports (box centre, or front bumper where a randomized
/// site's camera reports that), SUMO's heading and speed, at exactly the sensed track's
/// timestamps and under its id, in the site frame. Same layout as `tracks.parquet`.
pub const CLEAN_TRACKS_FILE: &str = "truth_tracks.parquet";

/// Writes the clean tracks of a site to `dir/truth_tracks.parquet` atomically.
pub fn write_clean_tracks(dir: &Path, tracks: &[crate::data::Track]) -> Result<(), ImportError> {
    crate::data::store::write_tracks(&dir.join(CLEAN_TRACKS_FILE), tracks)
}

/// Reads `dir/truth_tracks.parquet`.
pub fn read_clean_tracks(dir: &Path) -> Result<Vec<crate::data::Track>, ImportError> {
    crate::data::store::read_tracks(&dir.join(CLEAN_TRACKS_FILE))
}

/// The clean tracks of each of `sites` that has them under `dir` (`dir/<site id>/`), by site
/// id: what [`crate::train::regimes::Corpus::draw`] puts training targets on.
pub fn clean_tracks_of(dir: &Path, sites: &[crate::dataset::SiteData]) -> Result<BTreeMap<String, Vec<crate::data::Track>>, ImportError> {
    let mut out = BTreeMap::new();
    for site in sites {
        let site_dir = dir.join(&site.site_id);
        if site_dir.join(CLEAN_TRACKS_FILE).exists() {
            out.insert(site.site_id.clone(), read_clean_tracks(&site_dir)?);
        }
    }
    Ok(out)
}

/// One SUMO lane path (incoming lane → junction-internal lane(s) → outgoing lane) serving a
/// movement, with how many simulated vehicles drove it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthLanePath {
    /// SUMO lane ids along the path.
    pub lane_ids: Vec<String>,
    /// The concatenated lane shapes, metres, in the site frame.
    pub shape: Vec<[f64; 2]>,
    /// Vehicles that used this path over the whole simulation.
    pub vehicles: usize,
}

/// A movement (entry leg → exit leg) as SUMO simulated it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthMovement {
    /// Stable id, e.g. `N-S` for entering from the north leg and leaving by the south leg.
    pub id: String,
    /// The leg the movement enters from.
    pub entry_leg: String,
    /// The leg the movement leaves by.
    pub exit_leg: String,
    /// Turn type.
    pub turn: Turn,
    /// The lane paths that served it.
    pub lanes: Vec<TruthLanePath>,
    /// Where its vehicles stop on red: the stop-line centre, metres, site frame (one per
    /// incoming lane that serves the movement).
    pub stop_points: Vec<[f64; 2]>,
}

/// The circular field of view of the simulated roadside camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FieldOfView {
    /// Centre, metres, site frame.
    pub center: [f64; 2],
    /// Radius, metres.
    pub radius_m: f64,
}

/// Everything the checks may compare against.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SiteTruth {
    /// The site.
    pub site_id: String,
    /// Region of the driver population (`R1`, `R2`; `random` for a randomized site).
    pub region: String,
    /// Field of view of the sensing layer.
    pub field_of_view: FieldOfView,
    /// Movements with demand, as simulated.
    pub movements: Vec<TruthMovement>,
    /// Controller signal group → the movement ids it governs.
    pub signal_groups: BTreeMap<String, Vec<String>>,
    /// Sensed track id → SUMO vehicle or person id (a fragmented vehicle has several sensed ids).
    pub track_ids: BTreeMap<String, String>,
    /// Nominal cycle length of the signal plan, seconds.
    pub nominal_cycle_s: f64,
    /// The sensed rotation applied to SUMO's frame, radians, and the offset, metres.
    pub frame_rotation_rad: f64,
    /// Offset added after the rotation, metres.
    pub frame_offset_m: [f64; 2],
}

impl SiteTruth {
    /// Writes the sidecar to `dir/truth.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<(), ImportError> {
        let bytes = serde_json::to_vec_pretty(self).expect("truth serialises");
        crate::data::store::write_atomically(&dir.join(TRUTH_FILE), |file| {
            use std::io::Write;
            file.write_all(&bytes).map_err(|e| e.to_string())
        })
    }

    /// Reads `dir/truth.json`.
    pub fn read(dir: &Path) -> Result<SiteTruth, ImportError> {
        let path = dir.join(TRUTH_FILE);
        let name = path.display().to_string();
        let bytes = std::fs::read(&path).map_err(|e| ImportError::unreadable(&name, e))?;
        serde_json::from_slice(&bytes).map_err(|e| ImportError::invalid(Location::file(&name), e.to_string()))
    }
}
