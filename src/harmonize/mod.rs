//! The harmonization operator h_m: one (recording, time, ego) → [`SceneTokens`] in the ego's
//! frame, free of the site's coordinates, orientation, ids and controller labels.
//!
//! Every token is an ego-relative pose (Δx, Δy, sin Δψ, cos Δψ) plus a type-specific
//! descriptor; positions are divided by [`HarmonizeConfig::position_scale_m`] and speeds by
//! [`HarmonizeConfig::speed_scale_mps`] (paper: 20 m/s). A missing observation removes a token
//! (its mask is false and its features are zero); nothing is imputed. Signal states reach the
//! model only as canonical states attached to stop lines.

pub mod map;
mod nearest;
mod scene;

use crate::data::{AgentClass, CanonicalSignal, DT_S, Recording, kinematics};
use map::{SceneMap, TURN_CLASSES, VECTORS_PER_POLYLINE};
use scene::write_agent_descriptor;

/// Pose features of every token: Δx, Δy (scaled), sin Δψ, cos Δψ.
pub const POSE_FEATURES: usize = 4;
/// Agent descriptor: class one-hot (6), speed, yaw rate, speed valid, yaw rate valid.
pub const AGENT_FEATURES: usize = AgentClass::ALL.len() + 4;
/// Neighbour / pedestrian token width: pose + agent descriptor.
pub const NEIGHBOR_TOKEN: usize = POSE_FEATURES + AGENT_FEATURES;
/// Lane segment token width: pose + length + turn one-hot.
pub const LANE_TOKEN: usize = POSE_FEATURES + 1 + TURN_CLASSES;
/// Canonical signal states, in one-hot order.
pub const SIGNAL_STATES: [CanonicalSignal; 5] = [
    CanonicalSignal::Red,
    CanonicalSignal::Yellow,
    CanonicalSignal::ProtectedGreen,
    CanonicalSignal::PermissiveGreen,
    CanonicalSignal::Unknown,
];
/// Stop-line token width: pose + line length + signal one-hot.
pub const STOP_TOKEN: usize = POSE_FEATURES + 1 + SIGNAL_STATES.len();

/// Maximum neighbours (paper: 10).
pub const MAX_NEIGHBORS: usize = 10;
/// Maximum pedestrians kept as context tokens.
pub const MAX_PEDESTRIANS: usize = 4;
/// Maximum lane polylines (paper: 10).
pub const MAX_POLYLINES: usize = 10;
/// Maximum stop-line tokens.
pub const MAX_STOP_LINES: usize = 4;

/// Radii and scales of the harmonizer (the paper's hyper-parameter table).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HarmonizeConfig {
    /// Neighbour and pedestrian radius, metres (paper: 15).
    pub neighbor_radius_m: f64,
    /// Map and signal radius, metres (paper: 15).
    pub map_radius_m: f64,
    /// Divides every relative position and length.
    pub position_scale_m: f64,
    /// Divides every speed (paper: 20 m/s).
    pub speed_scale_mps: f64,
}

impl Default for HarmonizeConfig {
    fn default() -> Self {
        HarmonizeConfig { neighbor_radius_m: 15.0, map_radius_m: 15.0, position_scale_m: 15.0, speed_scale_mps: 20.0 }
    }
}

/// The tokens of one scene-step for one ego. Fixed-size, so a batch is one allocation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneTokens {
    /// The ego's own descriptor (no pose: the ego is the frame).
    pub ego: [f32; AGENT_FEATURES],
    /// Neighbouring vehicles, nearest first.
    pub neighbors: [[f32; NEIGHBOR_TOKEN]; MAX_NEIGHBORS],
    /// Which neighbour slots hold a token.
    pub neighbor_mask: [bool; MAX_NEIGHBORS],
    /// Pedestrians, nearest first (context only).
    pub pedestrians: [[f32; NEIGHBOR_TOKEN]; MAX_PEDESTRIANS],
    /// Which pedestrian slots hold a token.
    pub pedestrian_mask: [bool; MAX_PEDESTRIANS],
    /// Lane polylines of directed segments, nearest first.
    pub lanes: [[[f32; LANE_TOKEN]; VECTORS_PER_POLYLINE]; MAX_POLYLINES],
    /// Which segments hold a token.
    pub lane_mask: [[bool; VECTORS_PER_POLYLINE]; MAX_POLYLINES],
    /// Stop lines with their canonical signal state, nearest first.
    pub stop_lines: [[f32; STOP_TOKEN]; MAX_STOP_LINES],
    /// Which stop-line slots hold a token.
    pub stop_line_mask: [bool; MAX_STOP_LINES],
}

impl Default for SceneTokens {
    fn default() -> Self {
        SceneTokens {
            ego: [0.0; AGENT_FEATURES],
            neighbors: [[0.0; NEIGHBOR_TOKEN]; MAX_NEIGHBORS],
            neighbor_mask: [false; MAX_NEIGHBORS],
            pedestrians: [[0.0; NEIGHBOR_TOKEN]; MAX_PEDESTRIANS],
            pedestrian_mask: [false; MAX_PEDESTRIANS],
            lanes: [[[0.0; LANE_TOKEN]; VECTORS_PER_POLYLINE]; MAX_POLYLINES],
            lane_mask: [[false; VECTORS_PER_POLYLINE]; MAX_POLYLINES],
            stop_lines: [[0.0; STOP_TOKEN]; MAX_STOP_LINES],
            stop_line_mask: [false; MAX_STOP_LINES],
        }
    }
}

/// An ego pose in the site frame: position, metres, and heading, radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// x, metres.
    pub x_m: f64,
    /// y, metres.
    pub y_m: f64,
    /// Counter-clockwise heading, radians.
    pub heading_rad: f64,
}

impl Pose {
    /// `p` in this pose's frame, metres.
    pub fn to_local(&self, x: f64, y: f64) -> (f64, f64) {
        EgoFrame::new(*self).to_local(x, y)
    }
}

/// A pose with its heading's sine and cosine computed once, for the per-token transforms.
#[derive(Debug, Clone, Copy)]
struct EgoFrame {
    x_m: f64,
    y_m: f64,
    sin: f64,
    cos: f64,
}

impl EgoFrame {
    fn new(pose: Pose) -> Self {
        let (sin, cos) = pose.heading_rad.sin_cos();
        EgoFrame { x_m: pose.x_m, y_m: pose.y_m, sin, cos }
    }

    /// A point in the ego frame, metres.
    #[inline]
    fn to_local(self, x: f64, y: f64) -> (f64, f64) {
        let (dx, dy) = (x - self.x_m, y - self.y_m);
        (self.cos * dx + self.sin * dy, -self.sin * dx + self.cos * dy)
    }

    /// (sin, cos) of the angle of the unit vector `u` relative to the ego heading.
    #[inline]
    fn relative_direction(&self, u: [f64; 2]) -> (f64, f64) {
        (u[1] * self.cos - u[0] * self.sin, u[0] * self.cos + u[1] * self.sin)
    }
}

/// How a site's greens become protected or permissive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GreenResolution {
    /// The controller's labels already say (SUMO `G`/`g`, NEMA green vs flashing yellow).
    FromLabels,
    /// The labels cannot tell (a SinD `1`): a green is protected unless a group it must yield
    /// to — one with a conflicting movement of equal or higher priority — is green too.
    FromProgram,
}

/// Kinematics of one sample, derived once per recording.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Kinematics {
    heading_rad: f64,
    /// (cos, sin) of the heading.
    heading_unit: [f64; 2],
    heading_valid: bool,
    speed_mps: f64,
    speed_valid: bool,
    yaw_rate_rps: f64,
    yaw_rate_valid: bool,
}

/// The harmonizer of one recording: an index of who is where at every step, precomputed
/// kinematics, and the site map.
pub struct Harmonizer<'a> {
    recording: &'a Recording,
    map: &'a SceneMap,
    config: HarmonizeConfig,
    green: GreenResolution,
    /// `kinematics[track][sample]`.
    kinematics: Vec<Vec<Kinematics>>,
    /// First step of the frame index.
    first_step: i64,
    /// `frame_offsets[k]..frame_offsets[k+1]` indexes `frame_members` for step `first_step + k`.
    frame_offsets: Vec<u32>,
    /// (track, sample) pairs present at each step; within a step, sorted by x so that a radius
    /// query scans only its x-window.
    frame_members: Vec<(u32, u32)>,
    /// Site-frame position of each frame member (parallel to `frame_members`), metres: the
    /// radius test reads this contiguous array instead of every member's sample.
    frame_xy: Vec<[f64; 2]>,
    /// `timelines[g]`: the labelled canonical states of map group `g`, as (from time, state)
    /// in increasing time; empty when the group is not logged.
    timelines: Vec<Vec<(f64, CanonicalSignal)>>,
}

impl<'a> Harmonizer<'a> {
    /// Indexes `recording` for scene queries over `map`.
    pub fn new(recording: &'a Recording, map: &'a SceneMap, config: HarmonizeConfig) -> Self {
        let kinematics = recording.tracks.iter().map(track_kinematics).collect();
        let steps = || recording.tracks.iter().flat_map(|t| t.samples.iter().map(|s| s.step()));
        let first_step = steps().min().unwrap_or(0);
        let last_step = steps().max().unwrap_or(0);
        let frames = (last_step - first_step + 1) as usize;
        let mut counts = vec![0u32; frames + 1];
        for s in steps() {
            counts[(s - first_step) as usize + 1] += 1;
        }
        for k in 1..counts.len() {
            counts[k] += counts[k - 1];
        }
        let mut cursor = counts.clone();
        let mut frame_members = vec![(0u32, 0u32); *counts.last().unwrap_or(&0) as usize];
        for (ti, track) in recording.tracks.iter().enumerate() {
            for (si, s) in track.samples.iter().enumerate() {
                let k = (s.step() - first_step) as usize;
                frame_members[cursor[k] as usize] = (ti as u32, si as u32);
                cursor[k] += 1;
            }
        }
        let xy = |&(ti, si): &(u32, u32)| {
            let s = &recording.tracks[ti as usize].samples[si as usize];
            [s.x_m, s.y_m]
        };
        for k in 0..frames {
            let members = &mut frame_members[counts[k] as usize..counts[k + 1] as usize];
            members.sort_unstable_by(|a, b| xy(a)[0].total_cmp(&xy(b)[0]).then(a.cmp(b)));
        }
        let frame_xy = frame_members.iter().map(xy).collect();
        let timelines = map
            .groups
            .iter()
            .map(|g| match recording.signals.iter().find(|log| &log.group_id == g) {
                None => Vec::new(),
                Some(log) => log.changes.iter().map(|c| (c.t_s, recording.signal_mapping.canonical(g, &c.raw_state))).collect(),
            })
            .collect();
        let green = if distinguishes_greens(recording) { GreenResolution::FromLabels } else { GreenResolution::FromProgram };
        Harmonizer { recording, map, config, green, kinematics, first_step, frame_offsets: counts, frame_members, frame_xy, timelines }
    }

    /// How this site's greens are resolved.
    pub fn green_resolution(&self) -> GreenResolution {
        self.green
    }

    /// The ego pose of `track` at `sample`, if its heading is known.
    pub fn pose(&self, track: usize, sample: usize) -> Option<Pose> {
        let s = self.recording.tracks.get(track)?.samples.get(sample)?;
        let k = self.kinematics[track][sample];
        k.heading_valid.then_some(Pose { x_m: s.x_m, y_m: s.y_m, heading_rad: k.heading_rad })
    }

    /// The tokens for the ego `track` as observed at `sample`. `None` when the ego's heading is
    /// unknown there (no frame can be built).
    pub fn tokens(&self, track: usize, sample: usize) -> Option<SceneTokens> {
        let mut out = SceneTokens::default();
        self.tokens_into(track, sample, &mut out).then_some(out)
    }

    /// [`Harmonizer::tokens`] into a caller's buffer (reused across steps: no allocation).
    /// Returns false, leaving `out` unspecified, when the ego's heading is unknown.
    pub fn tokens_into(&self, track: usize, sample: usize, out: &mut SceneTokens) -> bool {
        let Some(pose) = self.pose(track, sample) else { return false };
        let sample_ref = &self.recording.tracks[track].samples[sample];
        *out = SceneTokens::default();
        let k = self.kinematics[track][sample];
        write_agent_descriptor(&mut out.ego, self.recording.tracks[track].class, &k, &self.config);
        self.write_scene(out, pose, sample_ref.step(), sample_ref.t_s, Some(track));
        true
    }

    /// The tokens around an arbitrary ego `pose` at `step` (as in a rollout, where the ego's
    /// state is generated): replayed agents, map and signals. `exclude_track` removes the ego's
    /// own logged track from the neighbours.
    pub fn tokens_at_pose(&self, pose: Pose, step: i64, exclude_track: Option<usize>, out: &mut SceneTokens) {
        *out = SceneTokens { ego: out.ego, ..SceneTokens::default() };
        self.write_scene(out, pose, step, step as f64 * DT_S, exclude_track);
    }
}

/// Whether the site's labels can tell protected from permissive green on their own.
fn distinguishes_greens(recording: &Recording) -> bool {
    let mapping = &recording.signal_mapping;
    let mut seen = [false; 2];
    for log in &recording.signals {
        for change in &log.changes {
            match mapping.canonical(&log.group_id, &change.raw_state) {
                CanonicalSignal::ProtectedGreen => seen[0] = true,
                CanonicalSignal::PermissiveGreen => seen[1] = true,
                _ => {}
            }
        }
    }
    seen[0] && seen[1]
}

/// Heading, speed and yaw rate per sample: the source's values where given, otherwise derived
/// by the one causal rule ([`crate::data::kinematics`]: the backward chord over 0.5 s within the
/// same gap-free run, its heading by [`kinematics::heading_rad`]). A track's first sample, or
/// the first after a gap, has no past position: what the source did not give there is invalid
/// (its `*_valid` flag is false), not guessed from the next sample, so nothing the model sees at
/// a step depends on positions after it.
fn track_kinematics(track: &crate::data::Track) -> Vec<Kinematics> {
    let samples = &track.samples;
    let adjacent = |i: usize, j: usize| samples[j].step() - samples[i].step() == 1;
    let min_chord_m = kinematics::min_heading_chord_m(track.class);
    let mut derived_heading: Option<f64> = None;
    let mut out: Vec<Kinematics> = Vec::with_capacity(samples.len());
    for (i, s) in samples.iter().enumerate() {
        let chord = kinematics::sample_chord(samples, i);
        derived_heading = kinematics::heading_rad(chord, derived_heading, min_chord_m);
        let heading = s.heading_rad.or(derived_heading);
        let speed = s.speed_mps.or(chord.map(|c| c.speed_mps()));
        let h = heading.unwrap_or(0.0);
        out.push(Kinematics {
            heading_rad: h,
            heading_unit: [h.cos(), h.sin()],
            heading_valid: heading.is_some(),
            speed_mps: speed.unwrap_or(0.0),
            speed_valid: speed.is_some(),
            yaw_rate_rps: 0.0,
            yaw_rate_valid: false,
        });
    }
    for i in 1..out.len() {
        if adjacent(i - 1, i) && out[i].heading_valid && out[i - 1].heading_valid {
            let d = crate::util::wrap_angle(out[i].heading_rad - out[i - 1].heading_rad);
            out[i].yaw_rate_rps = d / DT_S;
            out[i].yaw_rate_valid = true;
        }
    }
    out
}
