//! The paper's two non-learned longitudinal baselines (Appendix "Least-Squares and IDM
//! Baselines"), both rolled out from the ego's logged state at the anchor and both constrained
//! to the ego's movement polyline.
//!
//! # Public API
//!
//! ```text
//! baselines::Scene::new(&recording, &geometry, &harmonizer, track, anchor) -> Result<Scene, SceneError>
//! baselines::Scene::from_past(&recording, &geometry, &harmonizer, track, anchor) -> Result<Scene, SceneError>
//! baselines::cv::predict(&scene, horizon_steps) -> Vec<Pose>
//! baselines::idm::predict(&scene, &IdmParams, horizon_steps) -> Vec<Pose>
//! baselines::calibrate::calibrate(&train_recording, &geometry, &CalibrationConfig)
//!     -> Result<Calibration, CalibrationError>     // Calibration { posterior_mean: IdmParams, posterior_draws, diagnostics, .. }
//! baselines::sampled::sample(&scene, PhysicsModel, horizon_steps, samples, &mut rng)
//!     -> SampledRollout                           // N trajectories with step densities and log-likelihoods
//! ```
//!
//! `harmonizer` must be `Harmonizer::new(&recording, &SceneMap::from_geometry(&geometry, _), _)`:
//! the scene reads the canonical state of each geometry stop line from
//! [`Harmonizer::stop_line_states`], which is in the map's (= the geometry's) stop-line order.
//! `track` indexes `recording.tracks`, `anchor` is the index of the last history sample in that
//! track (a [`Window`](crate::data::windows::Window)'s `track` and `anchor`). Both predictors
//! return `horizon_steps` poses, for the steps `anchor + 1 ..= anchor + horizon_steps`, in the
//! site frame. [`IdmParams`](idm::IdmParams) and [`Calibration`](calibrate::Calibration) are
//! serde-serialisable.
//!
//! # What a scene holds
//!
//! A [`Scene`] is everything either baseline needs, gathered once per scenario: the ego's
//! [`HISTORY_STEPS`] observed poses and speeds, its movement's [`Lane`] (the polyline with its
//! arc length), the arc position of the movement's stop line and that line's canonical signal
//! state at every future step, and the logged vehicles present at every future step (replayed,
//! as in the learned model's rollout). The context covers [`SCENE_CONTEXT_STEPS`] future steps
//! (the longest evaluation horizon); a rollout longer than that sees no replayed vehicles and the
//! last signal state beyond it, exactly as if the log ended there.
//!
//! # The ego's movement
//!
//! The paper uses the track's movement cluster. A scene assigns the track to the movement whose
//! polyline best matches the *whole* track (history and future, as the cluster is built from
//! complete tracks): the mean distance from the track, resampled to [`MATCH_POINTS`] points by
//! arc length, to the polyline, among movements the track runs along in driving order (its last
//! point projects further along the polyline than its first). A track farther than
//! [`MAX_MATCH_DISTANCE_M`] on average from every movement has no movement and no scene.
//!
//! That knows where the ego will go, so only the IDM calibration, which fits on training
//! windows, reads it. Wherever a baseline predicts (evaluation scenarios, served physics
//! candidates and the evidence that routes to them), [`Scene::from_past`] assigns the movement
//! from the ego's history samples only.
//!
//! # Projection
//!
//! The anchor position is projected onto the nearest point of the polyline. Both predictors then
//! advance the ego by the distance it travels in a step *along* the polyline, so every predicted
//! position is its own nearest point on the polyline and the heading is the lane tangent there.
//! Past the polyline's last vertex the lane continues straight along its last segment.

pub mod calibrate;
pub mod cv;
pub mod idm;
mod mcmc;
pub mod sampled;

use crate::data::windows::HISTORY_STEPS;
use crate::data::{CanonicalSignal, DT_S, Recording, Sample, kinematics};
use crate::geometry::path::{self, P};
use crate::geometry::stop_lines::half_length_m;
use crate::geometry::{SiteGeometry, stop_lines};
use crate::harmonize::{Harmonizer, Pose};

/// Future steps of context a [`Scene::new`] gathers: the longest evaluation horizon (10 s).
pub const SCENE_CONTEXT_STEPS: usize = 100;
/// Points of the track compared with each movement polyline when assigning the movement.
pub const MATCH_POINTS: usize = 24;
/// A track whose mean distance to every movement polyline exceeds this has no movement, metres.
pub const MAX_MATCH_DISTANCE_M: f64 = 6.0;
/// The movement id of a [`Scene::from_past`] scene whose track lies on no movement.
pub const STRAIGHT_AHEAD: &str = "straight_ahead";
/// Length of the straight-ahead lane, metres (farther than 10 s at any urban speed).
pub const STRAIGHT_AHEAD_LENGTH_M: f64 = 1000.0;

/// Why a scene could not be built for a (track, anchor).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SceneError {
    /// `track` is not an index into the recording's tracks.
    #[error("track: index {track} out of range ({tracks} tracks)")]
    TrackOutOfRange { track: usize, tracks: usize },
    /// `anchor` leaves fewer than [`HISTORY_STEPS`] samples of history, or is past the track.
    #[error("anchor: sample {anchor} of track {track_id} needs {HISTORY_STEPS} history samples within its {samples}")]
    AnchorOutOfRange { track_id: String, anchor: usize, samples: usize },
    /// The history is not [`HISTORY_STEPS`] consecutive 10-Hz steps.
    #[error("anchor: the history of track {track_id} before sample {anchor} has a gap")]
    HistoryGap { track_id: String, anchor: usize },
    /// The ego's heading is unknown at a history step (no pose can be built).
    #[error("anchor: track {track_id} has no heading at sample {sample}")]
    NoHeading { track_id: String, sample: usize },
    /// The track matches no movement polyline of the geometry.
    #[error("track: track {track_id} matches no movement of the geometry")]
    NoMovement { track_id: String },
    /// The harmonizer was built over a different map than `geometry`.
    #[error("harmonizer: its map has {map} stop lines, the geometry {geometry}")]
    MapMismatch { map: usize, geometry: usize },
}

/// A movement polyline with its cumulative arc length: the lane both baselines drive along.
#[derive(Debug, Clone, PartialEq)]
pub struct Lane {
    points: Vec<P>,
    cum_m: Vec<f64>,
    /// Unit direction of each segment.
    units: Vec<P>,
    /// Heading of each segment, radians.
    headings_rad: Vec<f64>,
}

impl Lane {
    /// The lane along `polyline`; `None` for fewer than two points or zero length.
    pub fn new(polyline: &[P]) -> Option<Lane> {
        let cum_m = path::cumulative(polyline);
        if polyline.len() < 2 || *cum_m.last()? <= 0.0 {
            return None;
        }
        let units = polyline
            .windows(2)
            .map(|w| {
                let d = path::dist(w[0], w[1]).max(1e-12);
                [(w[1][0] - w[0][0]) / d, (w[1][1] - w[0][1]) / d]
            })
            .collect();
        let headings_rad = polyline.windows(2).map(|w| path::heading(w[0], w[1])).collect();
        Some(Lane { points: polyline.to_vec(), cum_m, units, headings_rad })
    }

    /// The polyline's vertices, metres, site frame.
    pub fn points(&self) -> &[P] {
        &self.points
    }

    /// Total arc length, metres.
    pub fn length_m(&self) -> f64 {
        *self.cum_m.last().expect("a lane has two points")
    }

    /// The nearest point of the polyline to `p`: (arc length, distance), metres.
    pub fn project(&self, p: P) -> (f64, f64) {
        let (s, _, d) = path::project(&self.points, &self.cum_m, p);
        (s, d)
    }

    /// The pose at arc length `s_m`: the polyline point and the tangent of its segment. Past the
    /// last vertex (or before the first) the lane continues straight along its end segment.
    pub fn pose_at(&self, s_m: f64) -> Pose {
        self.pose_and_unit_at(s_m).0
    }

    /// [`Lane::pose_at`] with the unit vector of the heading.
    pub(crate) fn pose_and_unit_at(&self, s_m: f64) -> (Pose, P) {
        let n = self.points.len();
        let i = self.cum_m.partition_point(|&c| c <= s_m).clamp(1, n - 1);
        let a = self.points[i - 1];
        let u = self.units[i - 1];
        let along_m = s_m - self.cum_m[i - 1];
        let pose = Pose { x_m: a[0] + along_m * u[0], y_m: a[1] + along_m * u[1], heading_rad: self.headings_rad[i - 1] };
        (pose, u)
    }
}

/// One observed ego state of the history.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoState {
    /// Time, seconds since the recording's epoch.
    pub t_s: f64,
    /// Logged pose (site frame).
    pub pose: Pose,
    /// Logged speed, or the backward chord's ([`crate::data::kinematics`]).
    pub speed_mps: f64,
}

/// A replayed vehicle at one future step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbor {
    /// Position (centre), metres, site frame.
    pub x_m: f64,
    /// Position (centre), metres, site frame.
    pub y_m: f64,
    /// Heading, radians.
    pub heading_rad: f64,
    /// Unit vector of the heading (cos, sin).
    pub heading_unit: [f64; 2],
    /// Speed, metres per second.
    pub speed_mps: f64,
    /// Half its nominal length (from its class), metres.
    pub half_length_m: f64,
}

/// Everything a baseline needs about one scenario (see the module documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// Index of the ego track in the recording.
    pub track: usize,
    /// Index of the anchor (last history) sample in the track.
    pub anchor: usize,
    /// The 10-Hz step of the anchor.
    pub anchor_step: i64,
    /// The ego's observed history, oldest first; the last element is the anchor.
    pub history: Vec<EgoState>,
    /// Half the ego's nominal length (from its class), metres: positions are vehicle centres.
    pub ego_half_length_m: f64,
    /// The movement the track was assigned to.
    pub movement_id: String,
    /// That movement's polyline.
    pub lane: Lane,
    /// Arc length of the anchor position's projection onto the lane, metres.
    pub start_s_m: f64,
    /// Arc length where the movement's stop line crosses the lane, if it has one.
    pub stop_line_s_m: Option<f64>,
    /// Canonical state of the movement's stop line at steps `anchor_step + k`, `k` in
    /// `0..=context_steps` (empty without a stop line).
    signal_by_step: Vec<CanonicalSignal>,
    /// Future steps of context gathered.
    context_steps: usize,
    /// `neighbors[offsets[k]..offsets[k + 1]]` are the vehicles logged at step `anchor_step + k`.
    neighbor_offsets: Vec<usize>,
    neighbors: Vec<Neighbor>,
    /// The neighbours' positions relative to the anchor position, metres, as `f32`: the only
    /// field the cone test reads for every vehicle, kept compact so IDM's inner loop (run
    /// thousands of times per window by the calibration) streams 8 bytes a vehicle, not 40.
    neighbor_offsets_m: Vec<[f32; 2]>,
}

impl Scene {
    /// The scene of `track` anchored at sample `anchor`, with [`SCENE_CONTEXT_STEPS`] future
    /// steps of replayed context and the paper's movement, matched to the whole track (see
    /// the module's "The ego's movement"); predictions use [`Scene::from_past`].
    pub fn new(
        recording: &Recording,
        geometry: &SiteGeometry,
        harmonizer: &Harmonizer<'_>,
        track: usize,
        anchor: usize,
    ) -> Result<Scene, SceneError> {
        Scene::with_context_steps(recording, geometry, harmonizer, track, anchor, SCENE_CONTEXT_STEPS)
    }

    /// The scene a served physics candidate sees: [`Scene::new`], but the movement is assigned
    /// from the ego's [`HISTORY_STEPS`] history samples only, never from before them or after
    /// the anchor (a request holds no more than that for certain). A history that moved at
    /// least a heading chord ([`kinematics::min_heading_chord_m`]) takes the movement it runs
    /// along in driving order; one that did not (a queued car) takes the movement whose
    /// polyline passes nearest its anchor, within 2 m; a track on none drives along
    /// [`STRAIGHT_AHEAD`], a straight lane along its anchor heading with no stop line.
    /// Every evaluation scenario ([`crate::eval::ScenarioSet`]) is built with it too, so the
    /// baselines' scores and the physics candidates' routing evidence are what serving would do
    /// with the same 20 samples.
    pub fn from_past(
        recording: &Recording,
        geometry: &SiteGeometry,
        harmonizer: &Harmonizer<'_>,
        track: usize,
        anchor: usize,
    ) -> Result<Scene, SceneError> {
        Scene::build(recording, geometry, harmonizer, track, anchor, SCENE_CONTEXT_STEPS, true)
    }

    /// [`Scene::new`] with `context_steps` future steps of replayed context (calibration, which
    /// simulates only a few seconds, gathers less).
    pub fn with_context_steps(
        recording: &Recording,
        geometry: &SiteGeometry,
        harmonizer: &Harmonizer<'_>,
        track: usize,
        anchor: usize,
        context_steps: usize,
    ) -> Result<Scene, SceneError> {
        Scene::build(recording, geometry, harmonizer, track, anchor, context_steps, false)
    }

    fn build(
        recording: &Recording,
        geometry: &SiteGeometry,
        harmonizer: &Harmonizer<'_>,
        track: usize,
        anchor: usize,
        context_steps: usize,
        from_past: bool,
    ) -> Result<Scene, SceneError> {
        let ego = recording.tracks.get(track).ok_or(SceneError::TrackOutOfRange { track, tracks: recording.tracks.len() })?;
        let samples = &ego.samples;
        if anchor + 1 < HISTORY_STEPS || anchor >= samples.len() {
            return Err(SceneError::AnchorOutOfRange { track_id: ego.id.clone(), anchor, samples: samples.len() });
        }
        let first = anchor + 1 - HISTORY_STEPS;
        if samples[anchor].step() - samples[first].step() != (HISTORY_STEPS - 1) as i64 {
            return Err(SceneError::HistoryGap { track_id: ego.id.clone(), anchor });
        }
        let history = (first..=anchor)
            .map(|i| {
                let pose = harmonizer.pose(track, i).ok_or_else(|| SceneError::NoHeading { track_id: ego.id.clone(), sample: i })?;
                Ok(EgoState { t_s: samples[i].t_s, pose, speed_mps: speed_mps(samples, i).unwrap_or(0.0) })
            })
            .collect::<Result<Vec<_>, SceneError>>()?;
        let anchor_pose = history.last().expect("a history of HISTORY_STEPS states").pose;

        let at = [samples[anchor].x_m, samples[anchor].y_m];
        let assigned = if from_past {
            movement_from_history(geometry, &samples[first..=anchor], kinematics::min_heading_chord_m(ego.class))
        } else {
            assign_movement(geometry, samples)
        };
        let (movement_id, lane) = match assigned {
            Some(m) => (m.id.clone(), Lane::new(&m.polyline).expect("validated geometry has lanes of two points")),
            None if from_past => {
                let heading = anchor_pose.heading_rad;
                let ahead = [at[0] + STRAIGHT_AHEAD_LENGTH_M * heading.cos(), at[1] + STRAIGHT_AHEAD_LENGTH_M * heading.sin()];
                (STRAIGHT_AHEAD.to_string(), Lane::new(&[at, ahead]).expect("a lane of positive length"))
            }
            None => return Err(SceneError::NoMovement { track_id: ego.id.clone() }),
        };
        let start_s_m = lane.project(at).0;
        let anchor_step = samples[anchor].step();

        let line = geometry.stop_lines.iter().position(|l| l.movement_ids.iter().any(|m| m == &movement_id));
        let stop_line_s_m = line.map(|i| stop_line_arc_m(&lane, geometry.stop_lines[i].segment));
        let mut signal_by_step = Vec::new();
        if let Some(i) = line {
            for k in 0..=context_steps {
                let states = harmonizer.stop_line_states((anchor_step + k as i64) as f64 * DT_S);
                if states.len() != geometry.stop_lines.len() {
                    return Err(SceneError::MapMismatch { map: states.len(), geometry: geometry.stop_lines.len() });
                }
                signal_by_step.push(states[i]);
            }
        }

        let (neighbor_offsets, neighbors) = replayed_vehicles(recording, track, anchor_step, context_steps);
        let neighbor_offsets_m = neighbors.iter().map(|n| [(n.x_m - anchor_pose.x_m) as f32, (n.y_m - anchor_pose.y_m) as f32]).collect();
        Ok(Scene {
            track,
            anchor,
            anchor_step,
            history,
            ego_half_length_m: half_length_m(ego.class),
            movement_id,
            lane,
            start_s_m,
            stop_line_s_m,
            signal_by_step,
            context_steps,
            neighbor_offsets,
            neighbors,
            neighbor_offsets_m,
        })
    }

    /// Future steps of replayed context this scene holds.
    pub fn context_steps(&self) -> usize {
        self.context_steps
    }

    /// The ego's state at the anchor.
    pub fn current(&self) -> &EgoState {
        self.history.last().expect("a scene has a history")
    }

    /// The canonical state of the ego's stop line `k` steps after the anchor (`None` without a
    /// stop line); past the context, the last state gathered.
    pub fn signal(&self, k: usize) -> Option<CanonicalSignal> {
        self.signal_by_step.get(k.min(self.signal_by_step.len().saturating_sub(1))).copied()
    }

    /// The vehicles logged `k` steps after the anchor, ego excluded; empty past the context.
    pub fn neighbors(&self, k: usize) -> &[Neighbor] {
        match (self.neighbor_offsets.get(k), self.neighbor_offsets.get(k + 1)) {
            (Some(&a), Some(&b)) => &self.neighbors[a..b],
            _ => &[],
        }
    }

    /// The vehicles logged `k` steps after the anchor with their positions relative to the
    /// anchor position (`f32`, metres); empty past the context.
    pub(crate) fn neighbors_relative(&self, k: usize) -> (&[Neighbor], &[[f32; 2]]) {
        match (self.neighbor_offsets.get(k), self.neighbor_offsets.get(k + 1)) {
            (Some(&a), Some(&b)) => (&self.neighbors[a..b], &self.neighbor_offsets_m[a..b]),
            _ => (&[], &[]),
        }
    }

    /// The poses of a rollout that reached arc lengths `s_m` (one per future step).
    pub(crate) fn poses_along(&self, s_m: impl IntoIterator<Item = f64>) -> Vec<Pose> {
        s_m.into_iter().map(|s| self.lane.pose_at(s)).collect()
    }
}

/// The logged speed of sample `i`, or its backward chord's ([`crate::data::kinematics`]); none
/// at the start of a gap-free run.
fn speed_mps(samples: &[Sample], i: usize) -> Option<f64> {
    samples[i].speed_mps.or_else(|| kinematics::sample_chord(samples, i).map(|c| c.speed_mps()))
}

/// The logged heading of sample `i`, or the direction of its backward chord (however short:
/// a baseline needs every replayed vehicle's direction); none at the start of a gap-free run.
fn heading_rad(samples: &[Sample], i: usize) -> Option<f64> {
    samples[i].heading_rad.or_else(|| kinematics::sample_chord(samples, i)?.heading_rad(0.0))
}

/// The movement whose polyline best matches the whole track (see the module documentation).
pub fn assign_movement<'g>(geometry: &'g SiteGeometry, samples: &[Sample]) -> Option<&'g crate::geometry::Movement> {
    let points: Vec<P> = samples.iter().map(|s| [s.x_m, s.y_m]).collect();
    let probe = path::resample_n(&points, MATCH_POINTS);
    let (first, last) = (probe[0], *probe.last()?);
    nearest_movement(geometry, |lane| {
        if lane.project(last).0 <= lane.project(first).0 {
            return None;
        }
        let mean_m = probe.iter().map(|&p| lane.project(p).1).sum::<f64>() / probe.len() as f64;
        (mean_m <= MAX_MATCH_DISTANCE_M).then_some(mean_m)
    })
}

/// The movement with the smallest `distance_m` to its lane (the first of equals); a movement
/// whose `distance_m` is `None` does not qualify.
fn nearest_movement(geometry: &SiteGeometry, distance_m: impl Fn(&Lane) -> Option<f64>) -> Option<&crate::geometry::Movement> {
    geometry
        .movements
        .iter()
        .filter_map(|m| Some((distance_m(&Lane::new(&m.polyline)?)?, m)))
        .min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, m)| m)
}

/// A [`Scene::from_past`] anchor farther than this from every movement polyline lies on none,
/// metres (about half a lane either side of a movement's path).
const POSE_MATCH_DISTANCE_M: f64 = 2.0;
/// Largest angle between a moving history's direction and a movement's tangent under its
/// anchor for [`movement_under`], radians (45°).
const POSE_MATCH_HEADING_RAD: f64 = std::f64::consts::FRAC_PI_4;

/// The movement a served history (the [`HISTORY_STEPS`] samples a request gives, nothing
/// before them) runs along. A history that moved at least `min_progress_m` from its first
/// sample to its last takes [`assign_movement`]'s match, else the movement under its anchor in
/// its direction of travel. One that moved less (a queued car, whose positions are noise: a
/// centimetre backwards would match the oncoming lane) takes the movement under its anchor
/// whatever its heading, which positions that stand still cannot tell.
fn movement_from_history<'g>(geometry: &'g SiteGeometry, history: &[Sample], min_progress_m: f64) -> Option<&'g crate::geometry::Movement> {
    let (first, last) = (history.first()?, history.last()?);
    let at = [last.x_m, last.y_m];
    let (dx_m, dy_m) = (last.x_m - first.x_m, last.y_m - first.y_m);
    if dx_m.hypot(dy_m) >= min_progress_m {
        assign_movement(geometry, history).or_else(|| movement_under(geometry, at, Some(dy_m.atan2(dx_m))))
    } else {
        movement_under(geometry, at, None)
    }
}

/// The movement whose polyline passes nearest `at` (within [`POSE_MATCH_DISTANCE_M`], before
/// the polyline's end, and, given a `heading_rad`, its tangent there within
/// [`POSE_MATCH_HEADING_RAD`] of it).
fn movement_under(geometry: &SiteGeometry, at: P, heading_rad: Option<f64>) -> Option<&crate::geometry::Movement> {
    nearest_movement(geometry, |lane| {
        let (s_m, distance_m) = lane.project(at);
        let aligned = heading_rad.is_none_or(|h| path::wrap(lane.pose_at(s_m).heading_rad - h).abs() <= POSE_MATCH_HEADING_RAD);
        (distance_m <= POSE_MATCH_DISTANCE_M && s_m < lane.length_m() && aligned).then_some(distance_m)
    })
}

/// Arc length at which the stop line `segment` crosses the lane; the projection of its centre
/// when the two do not intersect.
fn stop_line_arc_m(lane: &Lane, segment: [P; 2]) -> f64 {
    let pts = lane.points();
    for (i, w) in pts.windows(2).enumerate() {
        if let Some(q) = stop_lines::intersect(w[0], w[1], segment[0], segment[1]) {
            return lane.cum_m[i] + path::dist(w[0], q);
        }
    }
    let c = [(segment[0][0] + segment[1][0]) / 2.0, (segment[0][1] + segment[1][1]) / 2.0];
    lane.project(c).0
}

/// The vehicles (not pedestrians, not the ego) logged at each step `anchor_step + k`,
/// `k` in `0..=context_steps`, as per-step offsets into one flat list.
fn replayed_vehicles(recording: &Recording, ego: usize, anchor_step: i64, context_steps: usize) -> (Vec<usize>, Vec<Neighbor>) {
    let last_step = anchor_step + context_steps as i64;
    let mut by_step: Vec<Vec<Neighbor>> = vec![Vec::new(); context_steps + 1];
    for (ti, track) in recording.tracks.iter().enumerate() {
        let (Some(a), Some(b)) = (track.samples.first(), track.samples.last()) else { continue };
        if ti == ego || !track.class.is_vehicle() || b.step() < anchor_step || a.step() > last_step {
            continue;
        }
        let start = track.samples.partition_point(|s| s.step() < anchor_step);
        for i in start..track.samples.len() {
            let s = &track.samples[i];
            let k = s.step() - anchor_step;
            if k > context_steps as i64 {
                break;
            }
            let Some(heading) = heading_rad(&track.samples, i) else { continue };
            by_step[k as usize].push(Neighbor {
                x_m: s.x_m,
                y_m: s.y_m,
                heading_rad: heading,
                heading_unit: [heading.cos(), heading.sin()],
                speed_mps: speed_mps(&track.samples, i).unwrap_or(0.0),
                half_length_m: half_length_m(track.class),
            });
        }
    }
    let mut offsets = Vec::with_capacity(context_steps + 2);
    offsets.push(0);
    let mut flat = Vec::new();
    for step in by_step {
        flat.extend(step);
        offsets.push(flat.len());
    }
    (offsets, flat)
}

/// Distance travelled in `t_s` from speed `speed_mps` under constant acceleration `accel_mps2`,
/// with the speed held at zero once it reaches it (vehicles never reverse); returns the distance
/// and the speed at `t_s`.
pub(crate) fn travel(speed_mps: f64, accel_mps2: f64, t_s: f64) -> (f64, f64) {
    let end = speed_mps + accel_mps2 * t_s;
    if speed_mps >= 0.0 && end >= 0.0 {
        return (0.5 * (speed_mps + end) * t_s, end);
    }
    if speed_mps <= 0.0 && end <= 0.0 {
        return (0.0, 0.0);
    }
    // The speed crosses zero at t0 inside the interval.
    let t0 = -speed_mps / accel_mps2;
    if speed_mps > 0.0 { (0.5 * speed_mps * t0, 0.0) } else { (0.5 * end * (t_s - t0), end) }
}

#[cfg(test)]
mod tests;
