//! The least-squares constant-acceleration baseline ("LS-20"): an ordinary-least-squares line
//! fitted to the ego's speed over its [`HISTORY_STEPS`](crate::data::windows::HISTORY_STEPS)
//! history steps, extrapolated forward. The fitted slope is the (constant) acceleration and the
//! line's value at the anchor the starting speed; the speed stops at zero and never goes
//! negative. The ego advances along its movement polyline (see the module documentation of
//! [`baselines`](super)).

use crate::data::DT_S;
use crate::harmonize::Pose;

use super::{Scene, travel};

/// The OLS line through the history's (time, speed) points: (speed at the anchor, m/s;
/// acceleration, m/s²).
pub fn fit(scene: &Scene) -> (f64, f64) {
    let t_anchor = scene.current().t_s;
    let n = scene.history.len() as f64;
    let t: Vec<f64> = scene.history.iter().map(|h| h.t_s - t_anchor).collect();
    let t_mean = t.iter().sum::<f64>() / n;
    let v_mean = scene.history.iter().map(|h| h.speed_mps).sum::<f64>() / n;
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for (ti, h) in t.iter().zip(&scene.history) {
        sxy += (ti - t_mean) * (h.speed_mps - v_mean);
        sxx += (ti - t_mean).powi(2);
    }
    let accel_mps2 = if sxx > 0.0 { sxy / sxx } else { 0.0 };
    (v_mean - accel_mps2 * t_mean, accel_mps2)
}

/// The ego's poses at the `horizon_steps` steps after the anchor.
pub fn predict(scene: &Scene, horizon_steps: usize) -> Vec<Pose> {
    let (speed_mps, accel_mps2) = fit(scene);
    scene.poses_along((1..=horizon_steps).map(|k| scene.start_s_m + travel(speed_mps, accel_mps2, k as f64 * DT_S).0))
}
