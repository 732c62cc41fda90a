//! The harmonization operator h_m: one (recording, time, ego) → [`SceneTokens`] in the ego's
//! frame, free of the site's coordinates, orientation, ids and controller labels.
//!
//! Every token is an ego-relative pose (Δx, Δy, sin Δψ, cos Δψ) plus a type-specific
//! descriptor; positions are divided by [`HarmonizeConfig::position_scale_m`] and speeds by
//! [`HarmonizeConfig::speed_scale_mps`] (paper: 20 m/s). A missing observation removes a token
//! (its mask is false and its features are zero); nothing is imputed. Signal states reach the
//! model only as canonical states attached to stop lines.

pub mod map;

use crate::data::{AgentClass, CanonicalSignal, DT_S, Recording, kinematics};
use map::{SceneMap, TURN_CLASSES, VECTORS_PER_POLYLINE};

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

    fn write_scene(&self, out: &mut SceneTokens, pose: Pose, step: i64, t_s: f64, ego: Option<usize>) {
        let frame = EgoFrame::new(pose);
        self.write_agents(out, frame, step, ego);
        self.write_lanes(out, frame);
        self.write_stop_lines(out, frame, t_s);
    }

    /// The members of step `step` and their positions, sorted by x.
    fn frame(&self, step: i64) -> (&[(u32, u32)], &[[f64; 2]]) {
        let k = step - self.first_step;
        if k < 0 || k as usize + 1 >= self.frame_offsets.len() {
            return (&[], &[]);
        }
        let (a, b) = (self.frame_offsets[k as usize] as usize, self.frame_offsets[k as usize + 1] as usize);
        (&self.frame_members[a..b], &self.frame_xy[a..b])
    }

    fn write_agents(&self, out: &mut SceneTokens, pose: EgoFrame, step: i64, ego: Option<usize>) {
        let radius = self.config.neighbor_radius_m;
        let r2 = radius.powi(2);
        let mut vehicles = Nearest::<MAX_NEIGHBORS>::new();
        let mut pedestrians = Nearest::<MAX_PEDESTRIANS>::new();
        let (members, xy) = self.frame(step);
        // The x-window is a millimetre wider than the radius, so rounding at its edges can only
        // let in members that the exact distance test below then decides on.
        let (x_lo, x_hi) = (pose.x_m - radius - 1e-3, pose.x_m + radius + 1e-3);
        let first = xy.partition_point(|p| p[0] < x_lo);
        // Items are (track, member index): a track is in a step once, so ties still order by
        // track, and the member index finds the position again without the sample.
        for (k, (&(ti, _), p)) in members.iter().zip(xy).enumerate().skip(first) {
            if p[0] > x_hi {
                break;
            }
            if Some(ti as usize) == ego {
                continue;
            }
            let d2 = (p[0] - pose.x_m).powi(2) + (p[1] - pose.y_m).powi(2);
            if d2 > r2 {
                continue;
            }
            if self.recording.tracks[ti as usize].class.is_vehicle() {
                vehicles.offer(d2, (ti, k as u32));
            } else {
                pedestrians.offer(d2, (ti, k as u32));
            }
        }
        for (slot, &(ti, k)) in vehicles.sorted().iter().enumerate() {
            let (sample, p) = (members[k as usize].1 as usize, xy[k as usize]);
            self.write_agent(&mut out.neighbors[slot], pose, ti as usize, sample, p);
            out.neighbor_mask[slot] = true;
        }
        for (slot, &(ti, k)) in pedestrians.sorted().iter().enumerate() {
            let (sample, p) = (members[k as usize].1 as usize, xy[k as usize]);
            self.write_agent(&mut out.pedestrians[slot], pose, ti as usize, sample, p);
            out.pedestrian_mask[slot] = true;
        }
    }

    /// The token of `track` at `sample`, whose position is `p`.
    fn write_agent(&self, token: &mut [f32; NEIGHBOR_TOKEN], pose: EgoFrame, track: usize, sample: usize, p: [f64; 2]) {
        let k = self.kinematics[track][sample];
        let (lx, ly) = pose.to_local(p[0], p[1]);
        let scale = self.config.position_scale_m;
        let (sin, cos) = if k.heading_valid { pose.relative_direction(k.heading_unit) } else { (0.0, 0.0) };
        token[..POSE_FEATURES].copy_from_slice(&[(lx / scale) as f32, (ly / scale) as f32, sin as f32, cos as f32]);
        let descriptor: &mut [f32; AGENT_FEATURES] = (&mut token[POSE_FEATURES..]).try_into().expect("descriptor width");
        write_agent_descriptor(descriptor, self.recording.tracks[track].class, &k, &self.config);
    }

    fn write_lanes(&self, out: &mut SceneTokens, pose: EgoFrame) {
        let radius = self.config.map_radius_m;
        let r2 = radius * radius;
        let here = [pose.x_m, pose.y_m];
        let mut nearest = Nearest::<MAX_POLYLINES>::new();
        debug_assert!(radius <= self.map.radius_m, "the map's grid was built for a smaller radius");
        for item in self.map.grid.candidates(here) {
            let ci = item.chunk;
            let (cx, cy) = (item.center[0] - pose.x_m, item.center[1] - pose.y_m);
            let c2 = cx * cx + cy * cy;
            let (outer, inner) = (radius + item.reach_m, radius - item.reach_m);
            if c2 > outer * outer || nearest.rejects(c2, (ci, 0)) {
                continue;
            }
            // Wholly inside the radius needs no segment distances; straddling it does.
            let chunk = &self.map.chunks[ci as usize];
            let inside = (inner > 0.0 && c2 <= inner * inner)
                || (0..chunk.segments).any(|k| map::dist2_to_segment(here, chunk.points[k], chunk.points[k + 1]) <= r2);
            // Rank by distance to the chunk's centre: the nearest-point distance ties exactly
            // between consecutive chunks that share an end point, and a tie would let rounding
            // decide the token order.
            if inside {
                nearest.offer(c2, (ci, 0));
            }
        }
        let scale = self.config.position_scale_m;
        for (slot, &(ci, _)) in nearest.sorted().iter().enumerate() {
            let chunk = &self.map.chunks[ci as usize];
            for k in 0..chunk.segments {
                let a = chunk.points[k];
                let (lx, ly) = pose.to_local(a[0], a[1]);
                let (sin, cos) = pose.relative_direction(chunk.directions[k]);
                let token = &mut out.lanes[slot][k];
                token[..5].copy_from_slice(&[
                    (lx / scale) as f32,
                    (ly / scale) as f32,
                    sin as f32,
                    cos as f32,
                    (chunk.lengths_m[k] / scale) as f32,
                ]);
                token[5 + chunk.turn_index] = 1.0;
                out.lane_mask[slot][k] = true;
            }
        }
    }

    fn write_stop_lines(&self, out: &mut SceneTokens, pose: EgoFrame, t_s: f64) {
        let r2 = self.config.map_radius_m.powi(2);
        let mut nearest = Nearest::<MAX_STOP_LINES>::new();
        for (li, line) in self.map.stop_lines.iter().enumerate() {
            let d2 = (line.center[0] - pose.x_m).powi(2) + (line.center[1] - pose.y_m).powi(2);
            if d2 <= r2 {
                nearest.offer(d2, (li as u32, 0));
            }
        }
        let scale = self.config.position_scale_m;
        for (slot, &(li, _)) in nearest.sorted().iter().enumerate() {
            let line = &self.map.stop_lines[li as usize];
            let (lx, ly) = pose.to_local(line.center[0], line.center[1]);
            let (sin, cos) = pose.relative_direction(line.direction);
            let state = self.signal_state(line, t_s);
            let token = &mut out.stop_lines[slot];
            token[..5].copy_from_slice(&[(lx / scale) as f32, (ly / scale) as f32, sin as f32, cos as f32, (line.length_m / scale) as f32]);
            let idx = SIGNAL_STATES.iter().position(|s| *s == state).expect("state listed");
            token[5 + idx] = 1.0;
            out.stop_line_mask[slot] = true;
        }
    }

    /// The canonical state of `group` (a map group index) at `t_s`, as labelled.
    #[inline]
    fn labelled_state(&self, group: usize, t_s: f64) -> CanonicalSignal {
        let timeline = &self.timelines[group];
        match timeline.partition_point(|(t, _)| *t <= t_s) {
            0 => CanonicalSignal::Unknown,
            i => timeline[i - 1].1,
        }
    }

    fn signal_state(&self, line: &map::PreparedStopLine, t_s: f64) -> CanonicalSignal {
        let state = self.labelled_state(line.group, t_s);
        match (self.green, state.is_green()) {
            (GreenResolution::FromProgram, true) => {
                if line.yields_to.iter().any(|&g| self.labelled_state(g, t_s).is_green()) {
                    CanonicalSignal::PermissiveGreen
                } else {
                    CanonicalSignal::ProtectedGreen
                }
            }
            _ => state,
        }
    }

    /// The canonical signal state at `t_s` of every stop line of the map, in map order.
    pub fn stop_line_states(&self, t_s: f64) -> Vec<CanonicalSignal> {
        self.map.stop_lines.iter().map(|l| self.signal_state(l, t_s)).collect()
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

fn write_agent_descriptor(out: &mut [f32; AGENT_FEATURES], class: AgentClass, k: &Kinematics, config: &HarmonizeConfig) {
    let classes = AgentClass::ALL.len();
    let class_index = AgentClass::ALL.iter().position(|c| *c == class).expect("class listed");
    out.fill(0.0);
    out[class_index] = 1.0;
    if k.speed_valid {
        out[classes] = (k.speed_mps / config.speed_scale_mps) as f32;
        out[classes + 2] = 1.0;
    }
    if k.yaw_rate_valid {
        out[classes + 1] = k.yaw_rate_rps as f32;
        out[classes + 3] = 1.0;
    }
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
            let d = wrap_angle(out[i].heading_rad - out[i - 1].heading_rad);
            out[i].yaw_rate_rps = d / DT_S;
            out[i].yaw_rate_valid = true;
        }
    }
    out
}

/// `a` wrapped into (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let two_pi = std::f64::consts::TAU;
    let w = a.rem_euclid(two_pi);
    if w > std::f64::consts::PI { w - two_pi } else { w }
}

/// The `N` smallest keys offered, without allocating.
struct Nearest<const N: usize> {
    keys: [f64; N],
    items: [(u32, u32); N],
    len: usize,
}

impl<const N: usize> Nearest<N> {
    fn new() -> Self {
        Nearest { keys: [f64::INFINITY; N], items: [(0, 0); N], len: 0 }
    }

    /// Offers `item` at distance `key`. Keys are compared on a 1 µm (or 1e-12 m²) grid so
    /// that entities at the same distance up to rounding — the shared approach of two movements
    /// — are ordered by index, not by floating-point noise. The kept set is the `N` smallest
    /// (key, item) pairs whatever the order of the offers.
    #[inline]
    fn offer(&mut self, key: f64, item: (u32, u32)) {
        if self.rejects(key, item) {
            return;
        }
        let key = round_key(key * 1e6);
        let mut i = if self.len < N { self.len } else { N - 1 };
        while i > 0 && (self.keys[i - 1] > key || (self.keys[i - 1] == key && self.items[i - 1] > item)) {
            self.keys[i] = self.keys[i - 1];
            self.items[i] = self.items[i - 1];
            i -= 1;
        }
        self.keys[i] = key;
        self.items[i] = item;
        self.len = (self.len + 1).min(N);
    }

    /// Whether [`Nearest::offer`] would leave the set unchanged: it is full and (key, item)
    /// is not below its largest pair. Most far entities are turned away before rounding.
    #[inline]
    fn rejects(&self, key: f64, item: (u32, u32)) -> bool {
        if self.len < N {
            return false;
        }
        let scaled = key * 1e6;
        // Keys are whole numbers: above `last + 0.5`, `scaled` rounds to more than `last`.
        let last = self.keys[N - 1];
        scaled > last + 0.5 || (round_key(scaled), item) >= (last, self.items[N - 1])
    }

    fn sorted(&self) -> &[(u32, u32)] {
        &self.items[..self.len]
    }
}

/// `x.round()` (half away from zero), without the library call for the keys `Nearest` sees:
/// positive and below 2^52, where truncation through `i64` and the fraction are exact.
#[inline]
fn round_key(x: f64) -> f64 {
    if x.is_sign_positive() && x < 4.5e15 {
        let t = (x as i64) as f64;
        if x - t >= 0.5 { t + 1.0 } else { t }
    } else {
        x.round()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_keeps_smallest_in_order() {
        let mut n = Nearest::<3>::new();
        for (k, v) in [(5.0, 5), (1.0, 1), (4.0, 4), (2.0, 2), (3.0, 3)] {
            n.offer(k, (v, 0));
        }
        assert_eq!(n.sorted(), &[(1, 0), (2, 0), (3, 0)]);
    }

    #[test]
    fn nearest_keeps_the_smallest_pairs_whatever_the_offer_order() {
        // Equal keys are ordered by item, also when the equal key arrives at a full set.
        let offers = [(2.0, 7), (1.0, 1), (2.0, 3), (2.0, 5), (3.0, 0)];
        let mut forward = Nearest::<3>::new();
        let mut backward = Nearest::<3>::new();
        for &(k, v) in &offers {
            forward.offer(k, (v, 0));
        }
        for &(k, v) in offers.iter().rev() {
            backward.offer(k, (v, 0));
        }
        assert_eq!(forward.sorted(), &[(1, 0), (3, 0), (5, 0)]);
        assert_eq!(backward.sorted(), forward.sorted());
    }

    #[test]
    fn round_key_is_round() {
        let xs = [0.0, 0.49999999999999994, 0.5, 1.5, 2.5, 1e6 + 0.5, 123456789.4999, 4.4e15 + 0.5, 5e15, -0.0, -0.5, -2.5, f64::NAN];
        for x in xs {
            assert_eq!(round_key(x).to_bits(), x.round().to_bits(), "{x}");
        }
        let mut rng = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..100_000 {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            let x = (rng >> 11) as f64 / (1u64 << 53) as f64 * 3e8;
            assert_eq!(round_key(x).to_bits(), x.round().to_bits(), "{x}");
        }
    }

    #[test]
    fn wrap_angle_stays_in_range() {
        assert!((wrap_angle(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-12);
    }
}
