//! Baseline behaviour on small synthetic worlds: a straight or curved lane, one signalised stop
//! line, and tracks written sample by sample.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::calibrate::{CalibrationConfig, calibrate};
use super::idm::{self, IdmParams, Leader};
use super::*;
use crate::data::{AgentClass, SignalChange, SignalLog, SignalMapping, Track};
use crate::geometry::{Movement, StopLine, Turn};
use crate::harmonize::HarmonizeConfig;
use crate::harmonize::map::SceneMap;

/// Half a car's length: gaps are measured from centres.
const CAR_HALF_M: f64 = 2.5;

fn movement(id: &str, polyline: Vec<P>) -> Movement {
    Movement { id: id.into(), entry_zone: format!("{id}.in"), exit_zone: format!("{id}.out"), turn: Turn::Through, polyline, support: 10 }
}

/// A site with the given movements and, optionally, a stop line across x = `stop_x` held by
/// signal group "1" for the first movement.
fn geometry(movements: Vec<Movement>, stop_x: Option<f64>) -> SiteGeometry {
    let stop_lines = stop_x
        .map(|x| StopLine { segment: [[x, -4.0], [x, 4.0]], movement_ids: vec![movements[0].id.clone()], signal_group: Some("1".into()) })
        .into_iter()
        .collect();
    SiteGeometry { site_id: "synthetic".into(), zones: vec![], movements, stop_lines, signal_mapping: SignalMapping::sumo_letters() }
}

fn straight_site(stop_x: Option<f64>) -> SiteGeometry {
    geometry(vec![movement("W-E", vec![[-400.0, 0.0], [0.0, 0.0], [400.0, 0.0]])], stop_x)
}

/// A car observed at steps `first_step..first_step + positions.len()` at `(x, y)` with the
/// given speeds, heading along its displacement.
fn car(id: &str, first_step: i64, positions: &[P], speeds_mps: &[f64]) -> Track {
    let samples = positions
        .iter()
        .zip(speeds_mps)
        .enumerate()
        .map(|(i, (p, v))| {
            let (a, b) = if i + 1 < positions.len() { (*p, positions[i + 1]) } else { (positions[i - 1], *p) };
            Sample {
                t_s: (first_step + i as i64) as f64 * DT_S,
                x_m: p[0],
                y_m: p[1],
                heading_rad: Some(path::heading(a, b)),
                speed_mps: Some(*v),
            }
        })
        .collect();
    Track { id: id.into(), class: AgentClass::Car, samples }
}

/// A car driving along +x: position `x_at(t)` and speed `v_at(t)` at steps `0..steps`.
fn car_along_x(id: &str, steps: usize, x_at: impl Fn(f64) -> f64, v_at: impl Fn(f64) -> f64) -> Track {
    let t = |i: usize| i as f64 * DT_S;
    let positions: Vec<P> = (0..steps).map(|i| [x_at(t(i)), 0.0]).collect();
    let speeds: Vec<f64> = (0..steps).map(|i| v_at(t(i))).collect();
    car(id, 0, &positions, &speeds)
}

fn signal(changes: &[(f64, &str)]) -> Vec<SignalLog> {
    vec![SignalLog {
        group_id: "1".into(),
        changes: changes.iter().map(|(t, s)| SignalChange { t_s: *t, raw_state: s.to_string() }).collect(),
    }]
}

fn recording(tracks: Vec<Track>, signals: Vec<SignalLog>) -> Recording {
    Recording { site_id: "synthetic".into(), tracks, signals, signal_mapping: SignalMapping::sumo_letters() }
}

/// The scene of track 0 anchored at its sample 19, with `context_steps` of context.
fn scene(recording: &Recording, geometry: &SiteGeometry, context_steps: usize) -> Scene {
    let map = SceneMap::from_geometry(geometry, 15.0);
    let harmonizer = Harmonizer::new(recording, &map, HarmonizeConfig::default());
    Scene::with_context_steps(recording, geometry, &harmonizer, 0, HISTORY_STEPS - 1, context_steps).expect("scene builds")
}

#[test]
fn idm_stops_behind_a_red_line_and_goes_on_green() {
    let geometry = straight_site(Some(0.0));
    let ego = car_along_x("ego", 20, |t| -80.0 + 12.0 * t, |_| 12.0);
    let params = IdmParams::default();

    let red = recording(vec![ego.clone()], signal(&[(0.0, "r")]));
    let s = scene(&red, &geometry, 300);
    assert_eq!(s.signal(0), Some(CanonicalSignal::Red));
    let poses = idm::predict(&s, &params, 300);
    for p in &poses {
        assert!(p.x_m + CAR_HALF_M <= 0.0, "front crossed the red line at x = {}", p.x_m);
    }
    let last = poses[poses.len() - 1];
    let before = poses[poses.len() - 2];
    assert!((last.x_m - before.x_m).abs() < 1e-3, "still moving after 30 s");
    let gap_m = -(last.x_m + CAR_HALF_M);
    assert!(gap_m > 0.5 && gap_m < params.s0_m + 1.0, "rests {gap_m} m before the line");

    // Red until 12 s, then green: the same car waits, then crosses.
    let turns_green = recording(vec![ego], signal(&[(0.0, "r"), (12.0, "G")]));
    let s = scene(&turns_green, &geometry, 300);
    let poses = idm::predict(&s, &params, 300);
    let crossing = poses.iter().position(|p| p.x_m + CAR_HALF_M > 0.0).expect("crosses on green");
    let crossing_t_s = (s.anchor_step + 1 + crossing as i64) as f64 * DT_S;
    assert!(crossing_t_s > 12.0, "crossed at {crossing_t_s} s, before the green");
}

#[test]
fn idm_follows_a_leader_at_a_positive_gap_and_matches_its_speed() {
    let geometry = straight_site(None);
    let ego = car_along_x("ego", 20, |t| -60.0 + 12.0 * t, |_| 12.0);
    let leader = car_along_x("leader", 420, |t| -30.0 + 8.0 * t, |_| 8.0);
    let rec = recording(vec![ego, leader.clone()], vec![]);
    let s = scene(&rec, &geometry, 400);
    let params = IdmParams::default();
    let poses = idm::predict(&s, &params, 400);
    for (k, p) in poses.iter().enumerate() {
        let lead_x = leader.samples[s.anchor + 1 + k].x_m;
        let gap_m = lead_x - p.x_m - 2.0 * CAR_HALF_M;
        assert!(gap_m > 0.5, "gap {gap_m} m at step {k}");
    }
    let n = poses.len();
    let speed_mps = (poses[n - 1].x_m - poses[n - 2].x_m) / DT_S;
    assert!((speed_mps - 8.0).abs() < 0.1, "speed {speed_mps} m/s after 40 s");
    let gap_m = leader.samples[s.anchor + n].x_m - poses[n - 1].x_m - 2.0 * CAR_HALF_M;
    let equilibrium_m = params.s0_m + 8.0 * params.t_headway_s;
    assert!((gap_m - equilibrium_m).abs() < 1.5, "gap {gap_m} m, equilibrium {equilibrium_m} m");
}

#[test]
fn idm_leader_is_the_nearer_of_cone_vehicle_and_red_line_and_ignores_oncoming_traffic() {
    let geometry = straight_site(Some(0.0));
    let ego = car_along_x("ego", 20, |t| -60.0 + 10.0 * t, |_| 10.0);
    // Ahead in the lane at x ≈ -20, an oncoming car at 1 m offset, and one outside the cone.
    let ahead = car("ahead", 0, &vec![[-20.0, 0.0]; 40], &[0.0; 40]);
    let oncoming: Vec<P> = (0..40).map(|i| [-35.0 - 0.5 * i as f64, 1.0]).collect();
    let oncoming = car("oncoming", 0, &oncoming, &[5.0; 40]);
    let beside = car("beside", 0, &vec![[-30.0, 15.0]; 40], &[0.0; 40]);
    let rec = recording(vec![ego, ahead, oncoming, beside], signal(&[(0.0, "G"), (1.95, "r")]));
    let s = scene(&rec, &geometry, 20);
    let at = s.current().pose;
    let ego_s = s.start_s_m;
    let l = idm::leader(&s, 0, ego_s, &at).expect("a leader");
    let expected_gap = (-20.0 - at.x_m) - 2.0 * CAR_HALF_M;
    assert!((l.gap_m - expected_gap).abs() < 1e-9 && l.speed_mps == 0.0, "{l:?}");
    // Without the stopped car, the red line (nearer than nothing) binds.
    let rec = recording(vec![rec.tracks[0].clone(), rec.tracks[2].clone(), rec.tracks[3].clone()], signal(&[(0.0, "r")]));
    let s = scene(&rec, &geometry, 20);
    let l = idm::leader(&s, 0, ego_s, &at).expect("the red line");
    assert!((l.gap_m - (0.0 - at.x_m - CAR_HALF_M)).abs() < 1e-9, "{l:?}");
    // On green nothing binds: the oncoming car and the car beside are not leaders.
    let rec = recording(rec.tracks.clone(), signal(&[(0.0, "G")]));
    let s = scene(&rec, &geometry, 20);
    assert_eq!(idm::leader(&s, 0, ego_s, &at), None);
    let free = idm::acceleration(&IdmParams::default(), 10.0, None);
    let behind = idm::acceleration(&IdmParams::default(), 10.0, Some(Leader { gap_m: 5.0, speed_mps: 0.0 }));
    assert!(free > 0.0 && behind == -idm::MAX_DECELERATION_MPS2, "{free} {behind}");
}

#[test]
fn cv_extrapolates_a_constant_acceleration_exactly_on_a_straight_lane() {
    let geometry = straight_site(None);
    // v(t) = 3.15 + 1.5 t over the history, so 6 m/s at the anchor (t = 1.9 s).
    let x = |t: f64| -50.0 + 3.15 * t + 0.75 * t * t;
    let ego = car_along_x("ego", 20, x, |t| 3.15 + 1.5 * t);
    let rec = recording(vec![ego], vec![]);
    let s = scene(&rec, &geometry, 0);
    let (speed, accel) = cv::fit(&s);
    assert!((speed - 6.0).abs() < 1e-9 && (accel - 1.5).abs() < 1e-9, "{speed} {accel}");
    let poses = cv::predict(&s, 50);
    assert_eq!(poses.len(), 50);
    for (k, p) in poses.iter().enumerate() {
        let t = 1.9 + (k + 1) as f64 * DT_S;
        assert!((p.x_m - x(t)).abs() < 1e-9, "step {k}: {} vs {}", p.x_m, x(t));
        assert!(p.y_m.abs() < 1e-12 && p.heading_rad.abs() < 1e-12);
    }

    // Decelerating at 2 m/s² from 5 m/s: it stops after 6.25 m and never backs up.
    let ego = car_along_x("ego", 20, |t| -50.0 + 8.8 * t - t * t, |t| 8.8 - 2.0 * t);
    let rec = recording(vec![ego], vec![]);
    let s = scene(&rec, &geometry, 0);
    let start = s.current().pose.x_m;
    let poses = cv::predict(&s, 50);
    assert!(poses.windows(2).all(|w| w[1].x_m >= w[0].x_m), "moved backwards");
    assert!((poses[49].x_m - (start + 6.25)).abs() < 1e-9, "{}", poses[49].x_m - start);
}

#[test]
fn predictions_stay_on_the_movement_polyline_with_the_lane_heading() {
    // A quarter circle of radius 30 m (counter-clockwise), then straight on.
    let mut arc: Vec<P> = (0..=30)
        .map(|i| {
            let a = -std::f64::consts::FRAC_PI_2 + std::f64::consts::FRAC_PI_2 * i as f64 / 30.0;
            [30.0 * a.cos(), 30.0 + 30.0 * a.sin()]
        })
        .collect();
    arc.insert(0, [-60.0, 0.0]);
    arc.push([30.0, 120.0]);
    let geometry = geometry(vec![movement("S-N", arc)], Some(-10.0));
    // The ego drives 1.5 m right of the path at 10 m/s on the straight approach.
    let ego = car_along_x("ego", 20, |t| -40.0 + 10.0 * t, |_| 10.0);
    let ego = Track { samples: ego.samples.into_iter().map(|s| Sample { y_m: -1.5, ..s }).collect(), ..ego };
    let rec = recording(vec![ego], signal(&[(0.0, "G")]));
    let s = scene(&rec, &geometry, 100);
    let predictions = [cv::predict(&s, 100), idm::predict(&s, &IdmParams::default(), 100)];
    for poses in predictions {
        assert_eq!(poses.len(), 100);
        assert!(poses.last().unwrap().y_m > 10.0, "went round the bend");
        for p in &poses {
            let (s_m, dist_m) = s.lane.project([p.x_m, p.y_m]);
            assert!(dist_m < 1e-9, "{dist_m} m off the polyline");
            // The heading is the direction of a segment at that arc length.
            let tangent = s.lane.pose_at(s_m).heading_rad;
            let d = crate::util::wrap_angle(p.heading_rad - tangent).abs();
            assert!(d < std::f64::consts::PI / 30.0 + 1e-9, "heading off the lane by {d} rad");
        }
    }
}

#[test]
fn tracks_take_the_movement_they_follow_and_bad_anchors_are_named() {
    let through = movement("W-E", vec![[-100.0, 0.0], [100.0, 0.0]]);
    let right = movement("W-S", vec![[-100.0, 0.0], [0.0, 0.0], [0.0, -100.0]]);
    let geometry = geometry(vec![through, right], None);
    let right_turner: Vec<P> = (0..150).map(|i| if i < 80 { [-80.0 + i as f64, 0.3] } else { [0.3, -(i as f64 - 80.0)] }).collect();
    let rec = recording(vec![car("r", 0, &right_turner, &[10.0; 150])], vec![]);
    assert_eq!(scene(&rec, &geometry, 10).movement_id, "W-S");
    let straight: Vec<P> = (0..150).map(|i| [-80.0 + i as f64, -0.4]).collect();
    let rec = recording(vec![car("t", 0, &straight, &[10.0; 150])], vec![]);
    assert_eq!(scene(&rec, &geometry, 10).movement_id, "W-E");

    let map = SceneMap::from_geometry(&geometry, 15.0);
    let backwards: Vec<P> = straight.iter().rev().copied().collect();
    let rec = recording(vec![car("b", 0, &backwards, &[10.0; 150])], vec![]);
    let h = Harmonizer::new(&rec, &map, HarmonizeConfig::default());
    let err = Scene::new(&rec, &geometry, &h, 0, 30).unwrap_err();
    assert!(matches!(err, SceneError::NoMovement { .. }), "{err}");
    let err = Scene::new(&rec, &geometry, &h, 0, 5).unwrap_err();
    assert!(err.to_string().starts_with("anchor:"), "{err}");
    let err = Scene::new(&rec, &geometry, &h, 3, 30).unwrap_err();
    assert!(err.to_string().starts_with("track:"), "{err}");
    let mut gappy = rec.tracks[0].clone();
    gappy.samples.remove(20);
    let rec = recording(vec![gappy], vec![]);
    let h = Harmonizer::new(&rec, &map, HarmonizeConfig::default());
    assert!(matches!(Scene::new(&rec, &geometry, &h, 0, 30), Err(SceneError::HistoryGap { .. })));
}

/// A single-lane approach to a signal (30 s green, 3 s yellow, 27 s red) driven for `minutes`
/// by cars that follow IDM with `truth` — the same leader rule as the baseline: the nearest car
/// ahead within the cone range, or the stop line while it is not green. Positions are logged
/// with `noise_m` of Gaussian noise.
fn idm_world(truth: &IdmParams, minutes: f64, noise_m: f64, seed: u64) -> (Recording, SiteGeometry) {
    let geometry = geometry(vec![movement("W-E", vec![[-250.0, 0.0], [0.0, 0.0], [250.0, 0.0]])], Some(0.0));
    let cycle = |t: f64| match t % 60.0 {
        x if x < 30.0 => "G",
        x if x < 33.0 => "y",
        _ => "r",
    };
    let changes: Vec<(f64, &str)> = (0..(minutes as usize))
        .flat_map(|m| [(60.0 * m as f64, "G"), (60.0 * m as f64 + 30.0, "y"), (60.0 * m as f64 + 33.0, "r")])
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let noise = Normal::new(0.0, noise_m).expect("noise");
    // (id, x, speed, samples)
    let mut active: Vec<(usize, f64, f64, Vec<Sample>)> = Vec::new();
    let mut done: Vec<Track> = Vec::new();
    let mut next_spawn_step = 0i64;
    let mut spawned = 0;
    let steps = (minutes * 60.0 / DT_S) as i64;
    for step in 0..steps {
        let t_s = step as f64 * DT_S;
        if step >= next_spawn_step && active.last().is_none_or(|c| c.1 > -250.0 + 25.0) {
            active.push((spawned, -250.0, rng.random_range(7.0..13.0), Vec::new()));
            spawned += 1;
            next_spawn_step = step + rng.random_range(30..120);
        }
        let red = cycle(t_s) != "G";
        let accels: Vec<f64> = (0..active.len())
            .map(|i| {
                let (x, v) = (active[i].1, active[i].2);
                let car_gap = active
                    .iter()
                    .filter(|c| c.1 > x && c.1 - x <= idm::CONE_RANGE_M)
                    .map(|c| (c.1 - x - 2.0 * CAR_HALF_M, c.2))
                    .min_by(|a, b| a.0.total_cmp(&b.0));
                let line_gap = (red && x + CAR_HALF_M < 0.0).then_some((-(x + CAR_HALF_M), 0.0));
                let leader = [car_gap, line_gap]
                    .into_iter()
                    .flatten()
                    .min_by(|a, b| a.0.total_cmp(&b.0))
                    .map(|(gap_m, speed_mps)| Leader { gap_m, speed_mps });
                idm::acceleration(truth, v, leader)
            })
            .collect();
        for (c, accel) in active.iter_mut().zip(accels) {
            c.3.push(Sample { t_s, x_m: c.1 + noise.sample(&mut rng), y_m: 0.0, heading_rad: Some(0.0), speed_mps: Some(c.2) });
            let (ds, v) = travel(c.2, accel, DT_S);
            c.1 += ds;
            c.2 = v;
        }
        let (gone, kept): (Vec<_>, Vec<_>) = active.into_iter().partition(|c| c.1 > 250.0);
        active = kept;
        done.extend(gone.into_iter().map(|c| Track { id: c.0.to_string(), class: AgentClass::Car, samples: c.3 }));
    }
    done.extend(active.into_iter().map(|c| Track { id: c.0.to_string(), class: AgentClass::Car, samples: c.3 }));
    (recording(done, signal(&changes)), geometry)
}

#[test]
fn calibration_recovers_the_parameters_that_simulated_the_trajectories() {
    let truth = IdmParams { v0_mps: 16.0, s0_m: 3.0, t_headway_s: 1.0, a_mps2: 1.1, b_mps2: 2.5 };
    let (rec, geometry) = idm_world(&truth, 20.0, 0.3, 11);
    let config = CalibrationConfig { windows: 120, warmup_iterations: 3000, ..CalibrationConfig::default() };
    let cal = calibrate(&rec, &geometry, &config).expect("calibrates");
    let got = cal.posterior_mean.to_array();
    for ((name, want), got) in IdmParams::NAMES.iter().zip(truth.to_array()).zip(got) {
        assert!((got / want - 1.0).abs() < 0.1, "{name}: posterior mean {got}, truth {want}");
    }
    for p in &cal.diagnostics.parameters {
        assert!(p.r_hat < 1.1 && p.ess > 50.0, "{}: R-hat {}, ESS {}", p.name, p.r_hat, p.ess);
    }
    // The residual carries the noise of the observed position and of the start position.
    let expected_m = 0.3 * std::f64::consts::SQRT_2;
    assert!((cal.noise_sd_m / expected_m - 1.0).abs() < 0.15, "residual scale {} m", cal.noise_sd_m);
}

#[test]
fn seeded_calibration_is_reproducible() {
    let (rec, geometry) = idm_world(&IdmParams::default(), 6.0, 0.1, 5);
    let config = CalibrationConfig { windows: 40, warmup_iterations: 200, sample_iterations: 200, ..CalibrationConfig::default() };
    let a = calibrate(&rec, &geometry, &config).expect("calibrates");
    assert_eq!(calibrate(&rec, &geometry, &config).expect("calibrates"), a);
    let other = calibrate(&rec, &geometry, &CalibrationConfig { seed: 8, ..config }).expect("calibrates");
    assert_ne!(other.posterior_mean, a.posterior_mean);
    let err = calibrate(&rec, &geometry, &CalibrationConfig { chains: 1, ..config }).unwrap_err();
    assert!(err.to_string().starts_with("chains:"), "{err}");
}

// ---------------------------------------------------------------------- sampled baselines

/// A car at 10 m/s along +x whose first 20 positions carry alternating ±`jitter_m` sensing
/// noise (along x) and whose future is exact; its scene at sample 19.
fn jittered_cruise(jitter_m: f64) -> (Recording, SiteGeometry, Scene) {
    let geometry = straight_site(None);
    let positions: Vec<P> = (0..140)
        .map(|i| {
            let e = if i < HISTORY_STEPS { jitter_m * if i % 2 == 0 { 1.0 } else { -1.0 } } else { 0.0 };
            [-60.0 + 1.0 * i as f64 + e, 0.0]
        })
        .collect();
    let rec = recording(vec![car("ego", 0, &positions, &[10.0; 140])], vec![]);
    let s = scene(&rec, &geometry, 100);
    (rec, geometry, s)
}

/// The scene's logged future poses of track 0 (positions as logged, heading +x).
fn future(rec: &Recording, s: &Scene, horizon: usize) -> Vec<Pose> {
    rec.tracks[0].samples[s.anchor + 1..=s.anchor + horizon].iter().map(|x| Pose { x_m: x.x_m, y_m: x.y_m, heading_rad: 0.0 }).collect()
}

#[test]
fn a_constant_velocity_track_gives_the_truth_a_higher_likelihood_than_a_perturbed_future() {
    use sampled::{PhysicsModel, sample};
    let (rec, _, s) = jittered_cruise(0.03);
    let horizon = 20;
    let rollout = sample(&s, PhysicsModel::ConstantAcceleration, horizon, 6, &mut ChaCha8Rng::seed_from_u64(1));
    let truth = future(&rec, &s, horizon);
    let last = s.current().pose;
    let nll_truth = rollout.nll(&last, &truth);
    // The same start, 12 m/s instead of 10; and the truth drifting 5 cm a step sideways.
    let faster: Vec<Pose> = truth.iter().enumerate().map(|(k, p)| Pose { x_m: p.x_m + 0.2 * (k + 1) as f64, ..*p }).collect();
    let drifting: Vec<Pose> = truth.iter().enumerate().map(|(k, p)| Pose { y_m: 0.05 * (k + 1) as f64, ..*p }).collect();
    assert!(nll_truth.is_finite());
    assert!(nll_truth + 1.0 < rollout.nll(&last, &faster), "truth {nll_truth}, faster {}", rollout.nll(&last, &faster));
    assert!(nll_truth + 1.0 < rollout.nll(&last, &drifting), "truth {nll_truth}, drifting {}", rollout.nll(&last, &drifting));
    // Each sample's log-likelihood is the sum of its own displacements' step log-densities.
    for (traj, (steps, ll)) in rollout.trajectories.iter().zip(rollout.steps.iter().zip(&rollout.log_likelihood)) {
        let mut prev = last;
        let mut sum = 0.0;
        for (pose, step) in traj.iter().zip(steps) {
            let d = crate::model::batch::displacement(&prev, pose);
            sum += step.log_prob([d[0] as f64, d[1] as f64]);
            prev = *pose;
        }
        assert!((sum - ll).abs() < 1e-3 * ll.abs().max(1.0), "{sum} vs {ll}");
    }
    // The mean follows the lane at the fitted speed from where the car is.
    assert!(rollout.steps[0].iter().all(|g| (g.mean_m[0] - 1.0).abs() < 1e-9 && g.mean_m[1].abs() < 1e-9));
}

#[test]
fn samples_spread_as_the_stated_noise_model() {
    use sampled::{LONGITUDINAL_ACCELERATION_SD_MPS2, MIN_STEP_SD_M, PhysicsModel, constant_acceleration_sd_m, sample};
    let (_, _, s) = jittered_cruise(0.03);
    let horizon = 50;
    let n = 4000;
    let rollout = sample(&s, PhysicsModel::ConstantAcceleration, horizon, n, &mut ChaCha8Rng::seed_from_u64(2));
    let long_sd = constant_acceleration_sd_m(&s, horizon);
    // Alternating ±3 cm makes every history step 1 m ± 6 cm: σ_r = 0.06·√(19/17); the step
    // midpoints −1.85 … −0.05 s have mean −0.95 s and Σ(τ − τ̄)² = 5.7 s², so the first future
    // step (τ = 0.05 s) has the variance σ_r²·(1 + 1/19 + 1/5.7), plus (σ_a·τ·dt)² for the
    // unmodelled acceleration.
    let sigma_r = 0.06 * (19.0f64 / 17.0).sqrt();
    let unmodelled = LONGITUDINAL_ACCELERATION_SD_MPS2 * 0.05 * 0.1;
    let want_first = (sigma_r.powi(2) * (1.0 + 1.0 / 19.0 + 1.0 / 5.7) + unmodelled.powi(2)).sqrt();
    assert!((long_sd[0] / want_first - 1.0).abs() < 1e-6, "{} vs {want_first}", long_sd[0]);
    assert!(long_sd.windows(2).all(|w| w[1] > w[0]), "the prediction variance grows with the lead time");
    let lateral: Vec<f64> = rollout.steps[0].iter().map(|g| g.sd_m[1]).collect();
    assert_eq!(lateral[0], MIN_STEP_SD_M, "a history without lateral motion starts on the floor");
    assert!(lateral.windows(2).all(|w| w[1] >= w[0]) && lateral[horizon - 1] > 10.0 * MIN_STEP_SD_M, "then the unmodelled drift widens it");
    let sd = |v: &[f64]| {
        let m = v.iter().sum::<f64>() / v.len() as f64;
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
    };
    // On a straight lane along +x the steps add up: the final position's spread is the root of
    // the summed step variances, along and across.
    let x_end: Vec<f64> = rollout.trajectories.iter().map(|t| t[horizon - 1].x_m).collect();
    let y_end: Vec<f64> = rollout.trajectories.iter().map(|t| t[horizon - 1].y_m).collect();
    let want_x = long_sd.iter().map(|v| v * v).sum::<f64>().sqrt();
    let want_y = lateral.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!((sd(&x_end) / want_x - 1.0).abs() < 0.05, "x spread {} vs {want_x}", sd(&x_end));
    assert!((sd(&y_end) / want_y - 1.0).abs() < 0.05, "y spread {} vs {want_y}", sd(&y_end));
    // A noise-free history is held at the floor where the unmodelled term is smaller: the
    // density stays finite.
    let (rec, _, exact) = jittered_cruise(0.0);
    let r = sample(&exact, PhysicsModel::ConstantAcceleration, 20, 2, &mut ChaCha8Rng::seed_from_u64(3));
    assert_eq!(r.steps[0][0].sd_m, [MIN_STEP_SD_M, MIN_STEP_SD_M]);
    assert!(r.steps[0].iter().all(|g| g.sd_m[0] >= MIN_STEP_SD_M && g.sd_m[1] >= MIN_STEP_SD_M));
    assert!(r.nll(&exact.current().pose, &future(&rec, &exact, 20)).is_finite());
}

#[test]
fn the_sampled_idm_draws_parameter_sets_from_the_stored_posterior() {
    use calibrate::POSTERIOR_DRAWS_KEPT;
    use sampled::{MIN_STEP_SD_M, PhysicsModel, sample};
    let (rec, geometry) = idm_world(&IdmParams::default(), 6.0, 0.1, 5);
    let config = CalibrationConfig { windows: 40, warmup_iterations: 200, sample_iterations: 200, ..CalibrationConfig::default() };
    let cal = calibrate(&rec, &geometry, &config).expect("calibrates");
    // 4 chains × 200 kept iterations, thinned by 4.
    assert_eq!(cal.posterior_draws.len(), 200);
    assert!(cal.posterior_draws.len() <= POSTERIOR_DRAWS_KEPT);
    let mean_v0 = cal.posterior_draws.iter().map(|d| d[0]).sum::<f64>() / 200.0;
    let v0 = &cal.diagnostics.parameters[0];
    assert!((mean_v0 - v0.mean).abs() < 0.5 * v0.sd.max(1e-3), "draws' v0 {mean_v0} vs posterior {}", v0.mean);
    let model = PhysicsModel::idm(&cal).expect("draws kept");
    let PhysicsModel::Idm { step_scale, .. } = model else { unreachable!("an IDM model") };
    assert!((step_scale - 1.0 / 17.5f64.sqrt()).abs() < 1e-12, "observed at 5, 10, …, 30 steps");
    // A window of the recording: each sample's along-lane sd is one draw's σ over √k̄.
    let map = SceneMap::from_geometry(&geometry, 15.0);
    let h = Harmonizer::new(&rec, &map, HarmonizeConfig::default());
    let s = (0..rec.tracks.len()).find_map(|t| Scene::new(&rec, &geometry, &h, t, 40).ok()).expect("a scene");
    let r = sample(&s, model, 30, 8, &mut ChaCha8Rng::seed_from_u64(4));
    for steps in &r.steps {
        let sd = steps[0].sd_m[0];
        assert!(cal.posterior_draws.iter().any(|d| ((d[5] * step_scale).max(MIN_STEP_SD_M) - sd).abs() < 1e-12), "{sd}");
        assert!(steps.iter().all(|g| g.sd_m[0] == sd));
    }
    assert!(r.log_likelihood.iter().all(|ll| ll.is_finite()));
    // A calibration stored before draws were kept gives no sampled IDM.
    let old = calibrate::Calibration { posterior_draws: vec![], ..cal };
    assert!(PhysicsModel::idm(&old).is_none());
}

#[test]
fn a_served_scene_takes_its_movement_from_the_past_only() {
    // One approach, two movements: straight on along +x, or a left turn north at x = 0.
    let geometry = geometry(
        vec![
            movement("W-E", vec![[-400.0, 0.0], [0.0, 0.0], [400.0, 0.0]]),
            movement("W-N", vec![[-400.0, 0.6], [0.0, 0.6], [0.0, 400.0]]),
        ],
        Some(0.0),
    );
    let map = SceneMap::from_geometry(&geometry, 15.0);
    let anchor = HISTORY_STEPS - 1;
    // 2 s approaching at 10 m/s (x = -40 → -21 m), then 8 s straight on or turning north.
    let approach: Vec<P> = (0..HISTORY_STEPS).map(|i| [-40.0 + i as f64, 0.0]).collect();
    let ahead: Vec<P> = (1..=80).map(|k| [-21.0 + k as f64, 0.0]).collect();
    let turn: Vec<P> = (1..=80).map(|k| if k <= 21 { [-21.0 + k as f64, 0.0] } else { [0.4, (k - 21) as f64] }).collect();
    let scenes = [ahead, turn].map(|future| {
        let positions: Vec<P> = approach.iter().chain(&future).copied().collect();
        let rec = recording(vec![car("ego", 0, &positions, &vec![10.0; positions.len()])], signal(&[(0.0, "r")]));
        let h = Harmonizer::new(&rec, &map, HarmonizeConfig::default());
        (Scene::new(&rec, &geometry, &h, 0, anchor).unwrap(), Scene::from_past(&rec, &geometry, &h, 0, anchor).unwrap())
    });
    // The evaluation scene reads the whole track and knows the turn; the served one cannot.
    assert_eq!((scenes[0].0.movement_id.as_str(), scenes[1].0.movement_id.as_str()), ("W-E", "W-N"));
    assert_eq!(scenes[0].1, scenes[1].1, "the future changed the served scene");
    assert_eq!(scenes[1].1.movement_id, "W-E");

    // A car standing 8 m before the line, its positions jittering by a centimetre and ending a
    // little behind where its history began, with no stated heading: its past runs backwards
    // along its own lane (forwards along the oncoming one 3.5 m away), so it takes the movement
    // under it, with its red stop line, not the oncoming lane nor a straight lane. The same
    // with or without 3 s of approach before its history: a request holds only the history.
    let oncoming = movement("E-W", vec![[400.0, 3.5], [-400.0, 3.5]]);
    let with_oncoming = SiteGeometry { movements: [geometry.movements.clone(), vec![oncoming]].concat(), ..geometry.clone() };
    let map = SceneMap::from_geometry(&with_oncoming, 15.0);
    let standing = |approach_steps: usize, at: P| {
        let approach = (0..approach_steps).map(|i| [at[0] - 0.3 * (approach_steps - i) as f64, at[1]]);
        let jitter =
            (0..40).map(|i| [at[0] + 0.01 * ((i * 7 % 5) as f64 - 2.0) - 0.0005 * i as f64, at[1] + 0.01 * ((i * 3 % 4) as f64 - 1.5)]);
        let positions: Vec<P> = approach.chain(jitter).collect();
        let mut ego = car("ego", 0, &positions, &vec![0.0; positions.len()]);
        ego.samples.iter_mut().for_each(|s| (s.heading_rad, s.speed_mps) = (None, None));
        let rec = recording(vec![ego], signal(&[(0.0, "r")]));
        let h = Harmonizer::new(&rec, &map, HarmonizeConfig::default());
        Scene::from_past(&rec, &with_oncoming, &h, 0, approach_steps + anchor + 1).unwrap()
    };
    let s = standing(0, [-8.0, 0.1]);
    assert_eq!((s.movement_id.as_str(), s.stop_line_s_m.is_some(), s.signal(0)), ("W-E", true, Some(CanonicalSignal::Red)));
    assert_eq!(standing(30, [-8.0, 0.1]).movement_id, "W-E", "the past before the history chose the movement");
    let held = idm::predict(&s, &IdmParams::default(), 100);
    assert!(held.iter().all(|p| p.x_m + CAR_HALF_M <= 0.0), "IDM drove the standing car through its red line");
    // Standing on no movement: straight ahead, no stop line.
    let s = standing(0, [-8.0, -5.0]);
    assert_eq!((s.movement_id.as_str(), s.stop_line_s_m), (STRAIGHT_AHEAD, None));
}
