//! The physics baselines as samplers: N trajectories per scene, each with a log-likelihood
//! under the same definition as the learned model's, so routing can compare them by NLL.
//!
//! # Noise model
//!
//! A sample moves by one displacement per 10-Hz step, drawn in the frame of its previous pose
//! (the frame [`displacement`](crate::model::batch::displacement) measures in) from an
//! independent Gaussian per axis, along (x) and across (y) the heading:
//!
//! ```text
//! d_k ~ N(μ_k, diag(σ_long,k², σ_lat²)),   k = 1..H
//! ```
//!
//! * **Mean** μ_k: the step of the deterministic baseline, which advances along the ego's
//!   movement polyline to arc lengths s_1..s_H ([`cv::fit`] + `travel`, or
//!   [`idm::rollout_arc`]). The step from s_{k−1} to s_k on the lane (world vector) is applied
//!   from where the sample is, so the mean trajectory is the baseline's lane path translated to
//!   start at the observed anchor position rather than jumping onto the centreline at the first
//!   step (a deterministic jump would have no density). A sample's heading is the lane tangent
//!   at s_k; at step 1 the frame is the observed anchor pose.
//! * **Unmodelled acceleration**: the fit says nothing about a car that will brake or start, and
//!   a smooth (real, tracked) history makes its residuals tiny. Each step therefore also carries
//!   the displacement error of an unknown acceleration a ~ N(0, σ_a²) held since the anchor,
//!   a·τ_k·dt at the step midpoint's lead time τ_k = (k − ½)·dt: variance (σ_a·τ_k·dt)², with
//!   σ_a = [`LONGITUDINAL_ACCELERATION_SD_MPS2`] along the heading and
//!   [`LATERAL_ACCELERATION_SD_MPS2`] across it (chosen, not fitted: urban longitudinal
//!   accelerations mostly lie within ±2 m/s²; drift off the lane path is smaller).
//! * **Lateral** σ_lat,k² = s_lat² + (σ_a,lat·τ_k·dt)², s_lat the standard deviation of the
//!   history's 19 step displacements across their previous pose's heading.
//! * **Longitudinal, constant acceleration** σ_long,k: the history's along-heading step
//!   displacements have residuals r_i about the fitted line's step, dt·(v̂ + â·τ_i) at the step
//!   midpoints τ_i; with σ_r² = Σ r_i² / (m − 2) over the m = 19 steps, the OLS prediction
//!   variance carries it over the horizon, plus the unmodelled acceleration:
//!   σ_long,k² = σ_r² · (1 + 1/m + (τ_k − τ̄)² / Σ(τ_i − τ̄)²) + (σ_a,long·τ_k·dt)².
//! * **Longitudinal, IDM** σ_long: each sample draws one parameter set (v0, s0, T, a, b, σ)
//!   from the site's stored posterior draws. σ is the sd of the calibration's along-lane
//!   position residuals observed at steps j·stride up to its horizon; read as a random walk of
//!   per-step sd q (position error variance q²·k at step k), its mean square is q²·k̄, so
//!   q = σ / √k̄ (k̄ = 17.5 for the default 5, 10, …, 30).
//! * Every sd is at least [`MIN_STEP_SD_M`].
//!
//! Step displacements are independent of the sample's past under this model, so the density
//! of step k given the sample's state is N(μ_k, Σ_k) in that state's frame: a sample's
//! log-likelihood is Σ_k log N(d_k; μ_k, Σ_k), and the NLL of an observed future is the mean
//! over samples and steps of −log N(d*_k; μ_k, Σ_k), d*_k the observed step in the frame of the
//! observed previous pose: the definitions [`crate::eval`] applies to the learned model.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

use crate::data::DT_S;
use crate::harmonize::Pose;

use super::calibrate::{Calibration, DIM};
use super::idm::{self, IdmParams};
use super::{Scene, cv, travel};

/// Smallest per-step sd of either axis, metres: positions are sensed to about a centimetre,
/// and a noise-free history must not give a density without bound.
pub const MIN_STEP_SD_M: f64 = 0.01;

/// σ_a along the heading, m/s²: the sd of the acceleration the constant-acceleration fit cannot
/// see coming (see the module documentation).
pub const LONGITUDINAL_ACCELERATION_SD_MPS2: f64 = 1.0;

/// σ_a across the heading, m/s²: the sd of an unmodelled drift off the lane path.
pub const LATERAL_ACCELERATION_SD_MPS2: f64 = 0.5;

/// (σ_a·τ_k·dt)² for step k (1-based): the variance an unknown acceleration adds to its displacement.
fn acceleration_variance_m2(sd_mps2: f64, k: usize) -> f64 {
    (sd_mps2 * (k as f64 - 0.5) * DT_S * DT_S).powi(2)
}

const LOG_2PI: f64 = 1.837_877_066_409_345_5;

/// One step's displacement density in the frame of the previous pose: independent Gaussians
/// along and across the heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepGaussian {
    /// Mean (along, across), metres.
    pub mean_m: [f64; 2],
    /// Standard deviation (along, across), metres.
    pub sd_m: [f64; 2],
}

impl StepGaussian {
    /// log p(`d_m`), nats (a density per square metre, as the learned model's).
    pub fn log_prob(&self, d_m: [f64; 2]) -> f64 {
        let mut lp = -LOG_2PI;
        for a in 0..2 {
            let z = (d_m[a] - self.mean_m[a]) / self.sd_m[a];
            lp += -0.5 * z * z - self.sd_m[a].ln();
        }
        lp
    }
}

/// Which physics model samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PhysicsModel<'a> {
    /// Least-squares constant acceleration ([`cv`]) with its residual noise.
    ConstantAcceleration,
    /// IDM with parameter sets drawn from a calibration's posterior draws; build it with
    /// [`PhysicsModel::idm`].
    Idm {
        /// The posterior draws (v0, s0, T, a, b, σ), natural units; not empty.
        draws: &'a [[f64; DIM]],
        /// 1 / √k̄ of the calibration's observation steps.
        step_scale: f64,
    },
}

impl<'a> PhysicsModel<'a> {
    /// The sampled IDM of `calibration`; `None` when it kept no posterior draws.
    pub fn idm(calibration: &'a Calibration) -> Option<PhysicsModel<'a>> {
        let c = &calibration.config;
        let observed: Vec<f64> =
            (1..=c.horizon_steps / c.observation_stride_steps.max(1)).map(|j| (j * c.observation_stride_steps) as f64).collect();
        let mean_k = observed.iter().sum::<f64>() / observed.len().max(1) as f64;
        (!calibration.posterior_draws.is_empty())
            .then(|| PhysicsModel::Idm { draws: &calibration.posterior_draws, step_scale: 1.0 / mean_k.max(1.0).sqrt() })
    }
}

/// N sampled futures of one scene.
#[derive(Debug, Clone, PartialEq)]
pub struct SampledRollout {
    /// Each sample's poses at steps 1..=H.
    pub trajectories: Vec<Vec<Pose>>,
    /// Each sample's step densities (in its own previous pose's frame).
    pub steps: Vec<Vec<StepGaussian>>,
    /// Each sample's log-likelihood of its own displacements, nats.
    pub log_likelihood: Vec<f64>,
}

impl SampledRollout {
    /// Mean per-step NLL of the observed future `truth` (its first `truth.len()` steps, at most
    /// the horizon) after `last_observed`, over samples and steps, nats.
    pub fn nll(&self, last_observed: &Pose, truth: &[Pose]) -> f64 {
        let (mut sum, mut count) = (0.0, 0usize);
        for steps in &self.steps {
            let mut prev = *last_observed;
            for (step, pose) in steps.iter().zip(truth) {
                sum -= step.log_prob(local_step(&prev, pose));
                prev = *pose;
                count += 1;
            }
        }
        sum / count.max(1) as f64
    }
}

/// `to` in the frame of `from`, metres (the learned model's displacement, in f64).
fn local_step(from: &Pose, to: &Pose) -> [f64; 2] {
    let (x, y) = from.to_local(to.x_m, to.y_m);
    [x, y]
}

/// The history's step displacements in their previous pose's frame.
fn history_steps(scene: &Scene) -> Vec<[f64; 2]> {
    scene.history.windows(2).map(|w| local_step(&w[0].pose, &w[1].pose)).collect()
}

/// σ_lat,k for k = 1..=H: the history's step spread across the heading plus the unmodelled
/// lateral acceleration (each at least [`MIN_STEP_SD_M`]).
fn lateral_sd_m(steps: &[[f64; 2]], horizon_steps: usize) -> Vec<f64> {
    let m = steps.len() as f64;
    let mean = steps.iter().map(|d| d[1]).sum::<f64>() / m;
    let var = steps.iter().map(|d| (d[1] - mean).powi(2)).sum::<f64>() / (m - 1.0).max(1.0);
    (1..=horizon_steps).map(|k| (var + acceleration_variance_m2(LATERAL_ACCELERATION_SD_MPS2, k)).sqrt().max(MIN_STEP_SD_M)).collect()
}

/// σ_long,k for k = 1..=H under the constant-acceleration fit (see the module documentation).
pub fn constant_acceleration_sd_m(scene: &Scene, horizon_steps: usize) -> Vec<f64> {
    let (speed_mps, accel_mps2) = cv::fit(scene);
    let t_anchor = scene.current().t_s;
    let steps = history_steps(scene);
    let taus: Vec<f64> = scene.history.windows(2).map(|w| 0.5 * (w[0].t_s + w[1].t_s) - t_anchor).collect();
    let m = steps.len() as f64;
    let sse: f64 = steps.iter().zip(&taus).map(|(d, tau)| (d[0] - DT_S * (speed_mps + accel_mps2 * tau)).powi(2)).sum();
    let var_r = sse / (m - 2.0).max(1.0);
    let tau_mean = taus.iter().sum::<f64>() / m;
    let s_tt = taus.iter().map(|t| (t - tau_mean).powi(2)).sum::<f64>().max(1e-12);
    (1..=horizon_steps)
        .map(|k| {
            let tau = (k as f64 - 0.5) * DT_S;
            let fit = var_r * (1.0 + 1.0 / m + (tau - tau_mean).powi(2) / s_tt);
            (fit + acceleration_variance_m2(LONGITUDINAL_ACCELERATION_SD_MPS2, k)).sqrt().max(MIN_STEP_SD_M)
        })
        .collect()
}

/// Draws `samples` futures of `scene` over `horizon_steps` under `model`.
pub fn sample<R: Rng>(scene: &Scene, model: PhysicsModel<'_>, horizon_steps: usize, samples: usize, rng: &mut R) -> SampledRollout {
    let lateral = lateral_sd_m(&history_steps(scene), horizon_steps);
    let mut out = SampledRollout { trajectories: Vec::new(), steps: Vec::new(), log_likelihood: Vec::new() };
    let mut arc = Vec::with_capacity(horizon_steps);
    for _ in 0..samples {
        let long_sd: Vec<f64> = match model {
            PhysicsModel::ConstantAcceleration => {
                let (speed_mps, accel_mps2) = cv::fit(scene);
                arc.clear();
                arc.extend((1..=horizon_steps).map(|k| scene.start_s_m + travel(speed_mps, accel_mps2, k as f64 * DT_S).0));
                constant_acceleration_sd_m(scene, horizon_steps)
            }
            PhysicsModel::Idm { draws, step_scale } => {
                let theta = draws[rng.random_range(0..draws.len())];
                let params = IdmParams::from_array([theta[0], theta[1], theta[2], theta[3], theta[4]]);
                idm::rollout_arc(scene, &params, horizon_steps, &mut arc);
                vec![(theta[5] * step_scale).max(MIN_STEP_SD_M); horizon_steps]
            }
        };
        let (trajectory, steps, ll) = walk(scene, &arc, &long_sd, &lateral, rng);
        out.trajectories.push(trajectory);
        out.steps.push(steps);
        out.log_likelihood.push(ll);
    }
    out
}

/// One sample along the lane arcs `arc` with the given sds: (poses, step densities, log-lik).
fn walk<R: Rng>(scene: &Scene, arc: &[f64], long_sd_m: &[f64], lateral_sd_m: &[f64], rng: &mut R) -> (Vec<Pose>, Vec<StepGaussian>, f64) {
    let mut prev = scene.current().pose;
    let mut prev_lane = scene.lane.pose_at(scene.start_s_m);
    let (mut poses, mut steps, mut ll) = (Vec::with_capacity(arc.len()), Vec::with_capacity(arc.len()), 0.0);
    for ((&s_m, &sd_long), &sd_lat) in arc.iter().zip(long_sd_m).zip(lateral_sd_m) {
        let lane = scene.lane.pose_at(s_m);
        let (sin, cos) = prev.heading_rad.sin_cos();
        let (wx, wy) = (lane.x_m - prev_lane.x_m, lane.y_m - prev_lane.y_m);
        let step = StepGaussian { mean_m: [cos * wx + sin * wy, -sin * wx + cos * wy], sd_m: [sd_long, sd_lat] };
        let z: [f64; 2] = [StandardNormal.sample(rng), StandardNormal.sample(rng)];
        let d = [step.mean_m[0] + step.sd_m[0] * z[0], step.mean_m[1] + step.sd_m[1] * z[1]];
        ll += step.log_prob(d);
        let pose = Pose { x_m: prev.x_m + cos * d[0] - sin * d[1], y_m: prev.y_m + sin * d[0] + cos * d[1], heading_rad: lane.heading_rad };
        poses.push(pose);
        steps.push(step);
        prev = pose;
        prev_lane = lane;
    }
    (poses, steps, ll)
}
