//! The randomized sites' roadside camera: a configurable sensor and online tracker.
//!
//! Each randomized site draws a [`CameraConfig`]: the camera's frame rate (10, 12.5, 25 or
//! 30 Hz), position noise (AR(1), σ from 0 to 0.3 m), missed frames, the reference point it
//! reports (box centre or front bumper, chosen by the generator before sensing), whether a
//! tracker smooths the positions (a constant-velocity or constant-acceleration Kalman filter
//! run forward) and what the speed field holds. Frames are resampled to the recording's 10-Hz
//! grid causally: the sample at `t` is the tracker's state predicted from its last update at or
//! before `t` (without a tracker, the last frame at or before `t`), and speed and heading come
//! from the filter's velocity or, without a tracker, from a backward chord over frames at or
//! before `t`. Nothing here looks ahead of `t`.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::sensing::{SensingParams, TruthSample};
use crate::data::{AgentClass, DT_S, Sample, kinematics};

/// The online tracker between the detector and the recording.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Tracker {
    /// Raw detections: the last frame's position, speed from a backward chord.
    None,
    /// Constant-velocity Kalman filter (white-noise acceleration).
    ConstantVelocity,
    /// Constant-acceleration Kalman filter (white-noise jerk).
    ConstantAcceleration,
}

/// The point of the road user's box that the camera reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reference {
    /// The box centre.
    BoxCentre,
    /// The middle of the front bumper (SUMO's own position).
    FrontBumper,
}

/// What the recording's speed field holds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum SpeedField {
    /// The tracker's speed.
    Present,
    /// No speed.
    Absent,
    /// The tracker's speed times `factor`: inconsistent with the positions.
    Scaled {
        /// Factor on the true speed estimate.
        factor: f64,
    },
}

/// How complete the site's signal log is.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum SignalLogMode {
    /// Every change.
    Complete,
    /// `outages` intervals in which every head reads the convention's dark label (canonical
    /// `Unknown`).
    Gaps {
        /// Number of outages.
        outages: usize,
        /// Length of each outage, s.
        outage_s: f64,
    },
    /// No signal log at all.
    Absent,
}

/// One randomized site's sensing configuration (declared in its `site.json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraConfig {
    /// Camera frame rate, Hz (10, 12.5, 25 or 30).
    pub source_hz: f64,
    /// Position noise σ for vehicles, m (pedestrians get 60 %).
    pub noise_sigma_m: f64,
    /// Correlation time of the noise, s.
    pub noise_tau_s: f64,
    /// The tracker.
    pub tracker: Tracker,
    /// The reported point.
    pub reference: Reference,
    /// Probability per frame of starting a run of missed frames.
    pub miss_rate: f64,
    /// Longest run of missed frames.
    pub max_miss_frames: usize,
    /// Probability that a track is picked up late.
    pub late_start_prob: f64,
    /// Probability that a track is lost early.
    pub early_end_prob: f64,
    /// Probability that a vehicle track is split into two ids.
    pub fragment_prob: f64,
    /// Field-of-view radius, m.
    pub fov_radius_m: f64,
    /// What the speed field holds.
    pub speed: SpeedField,
    /// How complete the signal log is.
    pub signal_log: SignalLogMode,
}

impl CameraConfig {
    /// Draws a configuration over the ranges of docs/randomized-benchmark.md.
    pub fn draw(rng: &mut ChaCha8Rng) -> CameraConfig {
        let source_hz = [10.0, 12.5, 25.0, 30.0][rng.random_range(0..4usize)];
        let noise_sigma_m = if rng.random_bool(0.15) { 0.0 } else { (rng.random_range(0.02..0.3f64) * 100.0).round() / 100.0 };
        let tracker = [Tracker::None, Tracker::ConstantVelocity, Tracker::ConstantAcceleration][rng.random_range(0..3usize)];
        let reference = if rng.random_bool(0.5) { Reference::BoxCentre } else { Reference::FrontBumper };
        let speed = match rng.random_range(0..4u8) {
            0 | 1 => SpeedField::Present,
            2 => SpeedField::Absent,
            _ => {
                let f: f64 = if rng.random_bool(0.5) { rng.random_range(0.5..0.85) } else { rng.random_range(1.2..1.9) };
                SpeedField::Scaled { factor: (f * 100.0).round() / 100.0 }
            }
        };
        let signal_log = match rng.random_range(0..5u8) {
            0..=2 => SignalLogMode::Complete,
            3 => SignalLogMode::Gaps { outages: rng.random_range(1..4usize), outage_s: rng.random_range(20..90u32) as f64 },
            _ => SignalLogMode::Absent,
        };
        CameraConfig {
            source_hz,
            noise_sigma_m,
            noise_tau_s: (rng.random_range(0.2..1.2f64) * 10.0).round() / 10.0,
            tracker,
            reference,
            miss_rate: (rng.random_range(0.0..0.01f64) * 1e4).round() / 1e4,
            max_miss_frames: rng.random_range(2..15usize),
            late_start_prob: (rng.random_range(0.0..0.08f64) * 100.0).round() / 100.0,
            early_end_prob: (rng.random_range(0.0..0.08f64) * 100.0).round() / 100.0,
            fragment_prob: (rng.random_range(0.0..0.06f64) * 100.0).round() / 100.0,
            fov_radius_m: rng.random_range(35..90u32) as f64,
            speed,
            signal_log,
        }
    }
}

/// Minimum tracker speed for a heading, m/s (below it the last heading is held).
const HEADING_MIN_SPEED_MPS: f64 = 0.5;

/// One piece of truth (10-Hz samples, reference point, SUMO frame) as the camera and its
/// tracker deliver it: 10-Hz samples in the site frame, possibly with gaps.
pub fn observe(
    class: AgentClass,
    piece: &[TruthSample],
    params: &SensingParams,
    camera: &CameraConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<Sample> {
    let frames = detect(class, piece, params, camera, rng);
    let (sigma_a, sigma_j) = if class.is_vehicle() { (2.0, 4.0) } else { (0.6, 1.5) };
    let r = params.noise_sigma_m.max(0.03);
    let mut filters: Option<[Filter; 2]> = None;
    let mut last_update = f64::NEG_INFINITY;
    let mut next = 0usize;
    let mut heading: Option<f64> = None;
    let mut out = Vec::with_capacity(piece.len());
    for truth in piece {
        let t = truth.t_s;
        // Every frame at or before t enters the tracker.
        while next < frames.len() && frames[next].0 <= t + 1e-9 {
            let (tf, z) = frames[next];
            filters = Some(match filters {
                None => [0, 1].map(|k| Filter::start(camera.tracker, z[k], r)),
                Some(mut f) => {
                    for (k, fk) in f.iter_mut().enumerate() {
                        fk.predict(tf - last_update, sigma_a, sigma_j);
                        fk.update(z[k], r);
                    }
                    f
                }
            });
            last_update = tf;
            next += 1;
        }
        // A 10-Hz sample exists where a frame was detected in (t - 0.1 s, t].
        if next == 0 || frames[next - 1].0 <= t - DT_S + 1e-9 {
            continue;
        }
        let Some(f) = filters else { continue };
        let (p, v) = match camera.tracker {
            Tracker::None => (frames[next - 1].1, kinematics::chord_of_last(&frames[..next]).map(|c| c.velocity_mps())),
            _ => {
                let dt = t - last_update;
                let [(px, vx), (py, vy)] = f.map(|fk| fk.predicted(dt));
                ([px, py], Some([vx, vy]))
            }
        };
        let speed = v.map(|v| v[0].hypot(v[1]));
        if let (Some(v), Some(s)) = (v, speed)
            && s >= HEADING_MIN_SPEED_MPS
        {
            heading = Some(v[1].atan2(v[0]));
        }
        let q = params.to_site(p);
        out.push(Sample {
            t_s: t,
            x_m: q[0],
            y_m: q[1],
            heading_rad: heading.map(|h| rotate_heading(h, params.rotation_rad)),
            speed_mps: match camera.speed {
                SpeedField::Present => speed,
                SpeedField::Absent => None,
                SpeedField::Scaled { factor } => speed.map(|s| s * factor),
            },
        });
    }
    // No back-fill: a track that starts standing has no heading until it moves.
    out
}

/// A heading in SUMO's frame turned into the site frame, wrapped to (-π, π].
pub fn rotate_heading(h: f64, rotation_rad: f64) -> f64 {
    let a = h + rotation_rad;
    a.sin().atan2(a.cos())
}

/// The camera's detections: frames at `source_hz` over the piece (truth linearly interpolated
/// between SUMO's 0.1-s steps), AR(1) noise, missed frames. Positions stay in SUMO's frame.
fn detect(
    class: AgentClass,
    piece: &[TruthSample],
    params: &SensingParams,
    camera: &CameraConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<(f64, [f64; 2])> {
    let (t0, t1) = (piece[0].t_s, piece[piece.len() - 1].t_s);
    let frame_dt = 1.0 / camera.source_hz;
    let sigma = if class.is_vehicle() { params.noise_sigma_m } else { 0.6 * params.noise_sigma_m };
    let rho = (-frame_dt / params.noise_tau_s.max(1e-3)).exp();
    let std_normal = Normal::new(0.0, 1.0).expect("valid normal");
    let innovation = sigma * (1.0 - rho * rho).sqrt();
    let mut e = [sigma * std_normal.sample(rng), sigma * std_normal.sample(rng)];
    let mut frames = Vec::new();
    let mut miss_left = 0usize;
    let mut k = 0usize;
    loop {
        let tf = t0 + k as f64 * frame_dt;
        if tf > t1 + 1e-9 {
            break;
        }
        k += 1;
        e[0] = rho * e[0] + innovation * std_normal.sample(rng);
        e[1] = rho * e[1] + innovation * std_normal.sample(rng);
        if !frames.is_empty() {
            if miss_left > 0 {
                miss_left -= 1;
                continue;
            }
            if rng.random_bool(params.miss_rate) {
                miss_left = rng.random_range(1..=params.max_miss_len.max(1)) - 1;
                continue;
            }
        }
        let u = (tf - t0) / DT_S;
        let i = (u.floor() as usize).min(piece.len() - 1);
        let j = (i + 1).min(piece.len() - 1);
        let w = (u - i as f64).clamp(0.0, 1.0);
        let (a, b) = (piece[i].p, piece[j].p);
        let p = [a[0] + w * (b[0] - a[0]) + e[0], a[1] + w * (b[1] - a[1]) + e[1]];
        frames.push((tf, p));
    }
    frames
}

/// A one-axis Kalman filter: position and velocity, and acceleration for the
/// constant-acceleration model (state length 3; the third entry stays 0 otherwise).
#[derive(Debug, Clone, Copy)]
struct Filter {
    model: Tracker,
    x: [f64; 3],
    p: [[f64; 3]; 3],
}

impl Filter {
    fn start(model: Tracker, z: f64, r: f64) -> Filter {
        let mut p = [[0.0; 3]; 3];
        p[0][0] = r * r;
        p[1][1] = 100.0;
        p[2][2] = if model == Tracker::ConstantAcceleration { 4.0 } else { 0.0 };
        Filter { model, x: [z, 0.0, 0.0], p }
    }

    fn n(&self) -> usize {
        if self.model == Tracker::ConstantAcceleration { 3 } else { 2 }
    }

    fn transition(&self, dt: f64) -> [[f64; 3]; 3] {
        let ca = if self.n() == 3 { 1.0 } else { 0.0 };
        [[1.0, dt, ca * 0.5 * dt * dt], [0.0, 1.0, ca * dt], [0.0, 0.0, ca]]
    }

    /// Position and velocity predicted `dt` ahead, without changing the filter.
    fn predicted(&self, dt: f64) -> (f64, f64) {
        let f = self.transition(dt);
        let x = mat_vec(&f, &self.x);
        (x[0], x[1])
    }

    fn predict(&mut self, dt: f64, sigma_a: f64, sigma_j: f64) {
        if self.model == Tracker::None || dt <= 0.0 {
            return;
        }
        let f = self.transition(dt);
        self.x = mat_vec(&f, &self.x);
        // Discrete white-noise process: Q = σ² G Gᵀ with G the noise gain of the last state.
        let (g, s2) = if self.n() == 3 {
            ([dt.powi(3) / 6.0, dt * dt / 2.0, dt], sigma_j * sigma_j)
        } else {
            ([dt * dt / 2.0, dt, 0.0], sigma_a * sigma_a)
        };
        let fp = mat_mul(&f, &self.p);
        let mut p = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                p[i][j] = (0..3).map(|k| fp[i][k] * f[j][k]).sum::<f64>() + s2 * g[i] * g[j];
            }
        }
        self.p = p;
    }

    fn update(&mut self, z: f64, r: f64) {
        if self.model == Tracker::None {
            self.x[0] = z;
            return;
        }
        let s = self.p[0][0] + r * r;
        let k: [f64; 3] = [self.p[0][0] / s, self.p[1][0] / s, self.p[2][0] / s];
        let innovation = z - self.x[0];
        for i in 0..3 {
            self.x[i] += k[i] * innovation;
        }
        let row0 = self.p[0];
        for i in 0..3 {
            for j in 0..3 {
                self.p[i][j] -= k[i] * row0[j];
            }
        }
    }
}

fn mat_vec(m: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| (0..3).map(|k| m[i][k] * v[k]).sum())
}

fn mat_mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    [0, 1, 2].map(|i| [0, 1, 2].map(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn params(noise: f64) -> SensingParams {
        SensingParams {
            center: [0.0, 0.0],
            radius_m: 60.0,
            noise_sigma_m: noise,
            noise_tau_s: 0.5,
            miss_rate: 0.0,
            max_miss_len: 4,
            late_start_prob: 0.0,
            early_end_prob: 0.0,
            fragment_prob: 0.0,
            reports_speed: true,
            rotation_rad: 0.0,
            offset_m: [0.0, 0.0],
        }
    }

    fn camera(hz: f64, tracker: Tracker) -> CameraConfig {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        CameraConfig { source_hz: hz, tracker, speed: SpeedField::Present, miss_rate: 0.0, ..CameraConfig::draw(&mut rng) }
    }

    /// 12 m/s along +x for 3 s, then braking at 4 m/s² to a stop.
    fn drive() -> Vec<TruthSample> {
        let mut out = Vec::new();
        let (mut x, mut v) = (-40.0, 12.0);
        for i in 0..100 {
            out.push(TruthSample { t_s: i as f64 * DT_S, p: [x, 2.0] });
            let a = if i >= 30 { -4.0 } else { 0.0 };
            x += v * DT_S + 0.5 * a * DT_S * DT_S;
            v = (v + a * DT_S).max(0.0);
        }
        out
    }

    #[test]
    fn every_rate_and_tracker_resamples_to_the_10_hz_grid_and_tracks_speed() {
        let truth = drive();
        for hz in [10.0, 12.5, 25.0, 30.0] {
            for tracker in [Tracker::None, Tracker::ConstantVelocity, Tracker::ConstantAcceleration] {
                let mut rng = ChaCha8Rng::seed_from_u64(3);
                let out = observe(AgentClass::Car, &truth, &params(0.0), &camera(hz, tracker), &mut rng);
                assert_eq!(out.len(), truth.len(), "{hz} Hz {tracker:?}");
                for (s, tr) in out.iter().zip(&truth) {
                    assert!((s.t_s - tr.t_s).abs() < 1e-9);
                    // noise-free: at most one frame (≤ 0.1 s at 12 m/s) behind, never ahead
                    assert!(s.x_m <= tr.p[0] + 0.15 && s.x_m >= tr.p[0] - 1.3, "{hz} {tracker:?} {} vs {}", s.x_m, tr.p[0]);
                }
                // cruising at 12 m/s: after the filter settled the speed is right
                let v = out[25].speed_mps.unwrap();
                assert!((v - 12.0).abs() < 0.8, "{hz} Hz {tracker:?}: {v}");
                assert!(out[25].heading_rad.unwrap().abs() < 0.05);
            }
        }
    }

    #[test]
    fn output_at_t_does_not_depend_on_the_future() {
        // Two truths identical up to 4.0 s, different afterwards: identical samples up to 4.0 s.
        let a = drive();
        let mut b = a.clone();
        for s in b.iter_mut().skip(41) {
            s.p[1] += 5.0;
        }
        for tracker in [Tracker::None, Tracker::ConstantVelocity, Tracker::ConstantAcceleration] {
            for hz in [12.5, 30.0] {
                let cam = camera(hz, tracker);
                let oa = observe(AgentClass::Car, &a, &params(0.2), &cam, &mut ChaCha8Rng::seed_from_u64(9));
                let ob = observe(AgentClass::Car, &b, &params(0.2), &cam, &mut ChaCha8Rng::seed_from_u64(9));
                for (sa, sb) in oa.iter().zip(&ob).take_while(|(s, _)| s.t_s <= 4.0 + 1e-9) {
                    assert_eq!(sa, sb, "{tracker:?} {hz} Hz at {}", sa.t_s);
                }
                assert_ne!(oa.last(), ob.last());
            }
        }
    }

    /// The steady-state error (truth − estimate) of a filter's velocity on a target braking at
    /// `a_mps2`, from the filter's own noise settings: its gain K after the covariance has
    /// settled (the Riccati recursion run by the filter itself, 10-Hz frames), then the fixed
    /// point of the error recursion e' = (I − K H)(F e + u), u the part of the truth's step that
    /// the model's transition F leaves out: (a T²/2, a T) for the constant-velocity model (a
    /// lag), nothing for the constant-acceleration one, whose state holds the deceleration.
    fn steady_state_velocity_error(tracker: Tracker, r: f64, sigma_a: f64, sigma_j: f64, a_mps2: f64) -> f64 {
        let mut f = Filter::start(tracker, 0.0, r);
        for _ in 0..2000 {
            f.predict(DT_S, sigma_a, sigma_j);
            f.update(0.0, r);
        }
        f.predict(DT_S, sigma_a, sigma_j);
        let s = f.p[0][0] + r * r;
        let k = [f.p[0][0] / s, f.p[1][0] / s, f.p[2][0] / s];
        let tr = Filter { model: tracker, x: [0.0; 3], p: [[0.0; 3]; 3] }.transition(DT_S);
        let u = match tracker {
            Tracker::ConstantAcceleration => [0.0; 3],
            _ => [0.5 * a_mps2 * DT_S * DT_S, a_mps2 * DT_S, 0.0],
        };
        let mut e = [0.0; 3];
        // The error recursion is a contraction (a stable filter): iterate it to its fixed point.
        for _ in 0..20_000 {
            let fe = mat_vec(&tr, &e);
            let pre: [f64; 3] = [0, 1, 2].map(|i| fe[i] + u[i]);
            e = [0, 1, 2].map(|i| pre[i] - k[i] * pre[0]);
        }
        e[1]
    }

    #[test]
    fn a_braking_car_s_tracked_speed_lags_by_what_the_filter_implies_and_no_more() {
        // 15 m/s, braking at 2 m/s² from 1 s on, observed at 10 Hz. The noise is a constant
        // offset (correlation time of days): it sets the filter's measurement σ (0.3 m) without
        // adding velocity noise, so the speed error is the filter's lag alone.
        let a = -2.0;
        let v_true = |t: f64| if t < 1.0 { 15.0 } else { 15.0 + a * (t - 1.0) };
        let mut x = 0.0;
        let truth: Vec<TruthSample> = (0..70)
            .map(|i| {
                let t = i as f64 * DT_S;
                let s = TruthSample { t_s: t, p: [x, 0.0] };
                x += 0.5 * (v_true(t) + v_true(t + DT_S)) * DT_S;
                s
            })
            .collect();
        let mut p = params(0.3);
        p.noise_tau_s = 1e9;
        for tracker in [Tracker::ConstantVelocity, Tracker::ConstantAcceleration] {
            let out = observe(AgentClass::Car, &truth, &p, &camera(10.0, tracker), &mut ChaCha8Rng::seed_from_u64(4));
            // Vehicles' filter settings in `observe`: σ_a 2 m/s², σ_j 4 m/s³, r = the noise σ.
            let expected = steady_state_velocity_error(tracker, 0.3, 2.0, 4.0, a);
            // After 3.5 s of braking the filter has settled (its time constant is under 1 s).
            for s in out.iter().filter(|s| s.t_s >= 4.5) {
                let error = v_true(s.t_s) - s.speed_mps.unwrap();
                assert!(
                    (error - expected).abs() < 0.05,
                    "{tracker:?} at {:.1} s: speed error {error:.3} m/s, the filter implies {expected:.3}",
                    s.t_s
                );
            }
            if tracker == Tracker::ConstantVelocity {
                // The CV filter reads 1.0 m/s fast while braking at 2 m/s²: a 0.5-s lag.
                assert!((expected + 1.0).abs() < 0.01, "{expected}");
            }
        }
    }

    #[test]
    fn tracker_smooths_noise_and_speed_field_follows_config() {
        let truth = drive();
        let err = |tracker| {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut p = params(0.3);
            p.noise_tau_s = 0.01;
            let out = observe(AgentClass::Car, &truth, &p, &camera(30.0, tracker), &mut rng);
            out.iter().zip(&truth).skip(10).take(20).map(|(s, t)| (s.y_m - t.p[1]).abs()).sum::<f64>() / 20.0
        };
        assert!(err(Tracker::ConstantVelocity) < 0.7 * err(Tracker::None), "{} vs {}", err(Tracker::ConstantVelocity), err(Tracker::None));
        let mut cam = camera(10.0, Tracker::ConstantVelocity);
        cam.speed = SpeedField::Absent;
        let out = observe(AgentClass::Car, &truth, &params(0.0), &cam, &mut ChaCha8Rng::seed_from_u64(1));
        assert!(out.iter().all(|s| s.speed_mps.is_none()));
        cam.speed = SpeedField::Scaled { factor: 1.5 };
        let out = observe(AgentClass::Car, &truth, &params(0.0), &cam, &mut ChaCha8Rng::seed_from_u64(1));
        assert!((out[25].speed_mps.unwrap() - 18.0).abs() < 1.2);
    }
}
