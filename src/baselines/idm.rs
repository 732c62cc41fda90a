//! The Intelligent Driver Model baseline (δ = 4), rolled out along the ego's movement polyline.
//!
//! At every step the binding leader is the nearer, by bumper-to-bumper gap, of
//! (i) the closest replayed vehicle inside a 30° forward cone (±[`CONE_HALF_ANGLE_DEG`]°) around
//! the ego heading, and (ii) a virtual stopped leader at the movement's stop line while its
//! signal is red or yellow and the ego's front has not passed the line. Without a leader the ego
//! is in free flow.
//!
//! Choices where the paper is silent, all stated here:
//! - cone candidates are vehicles (pedestrians are context only) travelling within 90° of the
//!   ego heading, up to [`CONE_RANGE_M`] away (an oncoming car in the next lane falls inside a
//!   30° cone at range but is not a leader); the leader's speed is its velocity component along
//!   the ego heading;
//! - gaps are bumper to bumper from vehicle centres and each class's nominal half length
//!   ([`half_length_m`](crate::geometry::stop_lines::half_length_m));
//! - an `unknown` signal state (an unlogged group, or before the first logged change) raises no
//!   virtual leader: nothing says the line is closed;
//! - the deceleration is capped at [`MAX_DECELERATION_MPS2`] (IDM's is unbounded as the gap
//!   closes) and the speed never goes negative;
//! - the state advances with the step's acceleration held constant (the ballistic scheme),
//!   stopping exactly when the speed reaches zero inside a step.

use serde::{Deserialize, Serialize};

use crate::data::{CanonicalSignal, DT_S};
use crate::harmonize::Pose;

use super::{Scene, travel};

/// IDM's acceleration exponent δ.
pub const DELTA: i32 = 4;
/// Half the aperture of the forward cone in which a leader is searched, degrees (30° cone).
pub const CONE_HALF_ANGLE_DEG: f64 = 15.0;
/// Farthest a cone leader may be, metres (beyond, its interaction term is negligible).
pub const CONE_RANGE_M: f64 = 100.0;
/// The strongest deceleration the model may apply, metres per second squared.
pub const MAX_DECELERATION_MPS2: f64 = 9.0;
/// Smallest gap used in the interaction term, metres (a closed gap means "stop now").
const MIN_GAP_M: f64 = 0.1;

/// The five IDM parameters (v0, s0, T, a, b).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IdmParams {
    /// Desired speed v0, metres per second.
    pub v0_mps: f64,
    /// Standstill gap s0, metres.
    pub s0_m: f64,
    /// Desired time headway T, seconds.
    pub t_headway_s: f64,
    /// Maximum acceleration a, metres per second squared.
    pub a_mps2: f64,
    /// Comfortable deceleration b, metres per second squared.
    pub b_mps2: f64,
}

impl Default for IdmParams {
    /// Treiber's urban values: 50 km/h, 2 m, 1.5 s, 1 m/s², 1.5 m/s².
    fn default() -> Self {
        IdmParams { v0_mps: 13.9, s0_m: 2.0, t_headway_s: 1.5, a_mps2: 1.0, b_mps2: 1.5 }
    }
}

/// An IDM parameter that is not a finite positive number.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: must be a finite positive number (got {value})")]
pub struct ParamError {
    /// The offending field, e.g. `v0_mps`.
    pub field: &'static str,
    /// Its value.
    pub value: f64,
}

impl IdmParams {
    /// The parameters as an array in (v0, s0, T, a, b) order.
    pub fn to_array(&self) -> [f64; 5] {
        [self.v0_mps, self.s0_m, self.t_headway_s, self.a_mps2, self.b_mps2]
    }

    /// The parameters from an array in (v0, s0, T, a, b) order.
    pub fn from_array(v: [f64; 5]) -> Self {
        IdmParams { v0_mps: v[0], s0_m: v[1], t_headway_s: v[2], a_mps2: v[3], b_mps2: v[4] }
    }

    /// Field names in array order.
    pub const NAMES: [&'static str; 5] = ["v0_mps", "s0_m", "t_headway_s", "a_mps2", "b_mps2"];

    /// Rejects a non-finite or non-positive parameter, naming it.
    pub fn validate(&self) -> Result<(), ParamError> {
        for (field, value) in Self::NAMES.into_iter().zip(self.to_array()) {
            if !(value.is_finite() && value > 0.0) {
                return Err(ParamError { field, value });
            }
        }
        Ok(())
    }
}

/// The binding leader at one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Leader {
    /// Bumper-to-bumper gap, metres (may be negative when the vehicles overlap).
    pub gap_m: f64,
    /// The leader's speed along the ego heading, metres per second.
    pub speed_mps: f64,
}

/// IDM's acceleration at `speed_mps` behind `leader` (free flow without one), capped below at
/// −[`MAX_DECELERATION_MPS2`].
pub fn acceleration(params: &IdmParams, speed_mps: f64, leader: Option<Leader>) -> f64 {
    let free = 1.0 - (speed_mps / params.v0_mps).powi(DELTA);
    let interaction = leader.map_or(0.0, |l| {
        let approach_mps = speed_mps - l.speed_mps;
        let desired_m = params.s0_m
            + (speed_mps * params.t_headway_s + speed_mps * approach_mps / (2.0 * (params.a_mps2 * params.b_mps2).sqrt())).max(0.0);
        (desired_m / l.gap_m.max(MIN_GAP_M)).powi(2)
    });
    (params.a_mps2 * (free - interaction)).max(-MAX_DECELERATION_MPS2)
}

/// The binding leader of the ego at arc length `s_m` (pose `pose`), `k` steps after the anchor.
pub fn leader(scene: &Scene, k: usize, s_m: f64, pose: &Pose) -> Option<Leader> {
    let (sin, cos) = pose.heading_rad.sin_cos();
    leader_along(scene, k, s_m, pose, [cos, sin])
}

/// [`leader`] with the unit vector `unit` of the ego heading given.
fn leader_along(scene: &Scene, k: usize, s_m: f64, pose: &Pose, unit: [f64; 2]) -> Option<Leader> {
    let front_m = s_m + scene.ego_half_length_m;
    let stop = match (scene.stop_line_s_m, scene.signal(k)) {
        (Some(line_m), Some(CanonicalSignal::Red | CanonicalSignal::Yellow)) if front_m < line_m => {
            Some(Leader { gap_m: line_m - front_m, speed_mps: 0.0 })
        }
        _ => None,
    };
    let [cos, sin] = unit;
    let cos2_cone = CONE_HALF_ANGLE_DEG.to_radians().cos().powi(2);
    let origin = scene.current().pose;
    let (ex, ey) = ((pose.x_m - origin.x_m) as f32, (pose.y_m - origin.y_m) as f32);
    let (sin32, cos32, cos2_cone32) = (sin as f32, cos as f32, cos2_cone as f32);
    let range2 = (CONE_RANGE_M * CONE_RANGE_M) as f32;
    let (neighbors, offsets) = scene.neighbors_relative(k);
    let mut best = stop;
    for (n, o) in neighbors.iter().zip(offsets) {
        let (dx, dy) = (o[0] - ex, o[1] - ey);
        let dist2 = dx * dx + dy * dy;
        let ahead_m = dx * cos32 + dy * sin32;
        // Inside the cone: ahead, and the angle to the heading at most the half aperture.
        if dist2 > range2 || ahead_m <= 0.0 || ahead_m * ahead_m < cos2_cone32 * dist2 {
            continue;
        }
        let along = n.heading_unit[0] * cos + n.heading_unit[1] * sin;
        if along <= 0.0 {
            continue;
        }
        let (gx, gy) = (n.x_m - pose.x_m, n.y_m - pose.y_m);
        let gap_m = (gx * gx + gy * gy).sqrt() - scene.ego_half_length_m - n.half_length_m;
        if best.is_none_or(|b| gap_m < b.gap_m) {
            best = Some(Leader { gap_m, speed_mps: n.speed_mps * along });
        }
    }
    best
}

/// The arc lengths the ego reaches at steps `1..=horizon_steps` after the anchor, into `out`
/// (cleared first), starting from its logged speed at the anchor.
pub fn rollout_arc(scene: &Scene, params: &IdmParams, horizon_steps: usize, out: &mut Vec<f64>) {
    out.clear();
    let mut s_m = scene.start_s_m;
    let mut speed_mps = scene.current().speed_mps.max(0.0);
    for k in 0..horizon_steps {
        let (pose, unit) = scene.lane.pose_and_unit_at(s_m);
        let accel = acceleration(params, speed_mps, leader_along(scene, k, s_m, &pose, unit));
        let (ds_m, next_mps) = travel(speed_mps, accel, DT_S);
        s_m += ds_m;
        speed_mps = next_mps;
        out.push(s_m);
    }
}

/// The ego's poses at the `horizon_steps` steps after the anchor.
pub fn predict(scene: &Scene, params: &IdmParams, horizon_steps: usize) -> Vec<Pose> {
    let mut arc = Vec::with_capacity(horizon_steps);
    rollout_arc(scene, params, horizon_steps, &mut arc);
    scene.poses_along(arc)
}
