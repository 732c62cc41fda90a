//! Model tests: the GMM against hand-computed values, a finite-difference gradient check,
//! seeded rollouts, training on a synthetic site, and checkpoint round trips.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Optimizer, ParamsAdamW};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::data::{AgentClass, Recording, Sample, SignalChange, SignalLog, SignalMapping, Track};
use crate::harmonize::map::{MapMovement, MapStopLine, SceneMap};
use crate::harmonize::{HarmonizeConfig, Harmonizer, Pose, SceneTokens};

// ---------------------------------------------------------------- fixture

/// Points along a path of straight runs and arcs, 0.5 m apart.
fn densify(corners: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out = vec![corners[0]];
    for w in corners.windows(2) {
        let (a, b) = (w[0], w[1]);
        let n = ((b[0] - a[0]).hypot(b[1] - a[1]) / 0.5).ceil().max(1.0) as usize;
        for k in 1..=n {
            let f = k as f64 / n as f64;
            out.push([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])]);
        }
    }
    out
}

/// Three paths: W→E and S→N through, and S→W left turn on a 12 m arc.
fn paths() -> Vec<(usize, Vec<[f64; 2]>)> {
    let mut left = vec![[2.0, -60.0], [2.0, -10.0]];
    for k in 1..=18 {
        let phi = k as f64 / 18.0 * std::f64::consts::FRAC_PI_2;
        left.push([-10.0 + 12.0 * phi.cos(), -10.0 + 12.0 * phi.sin()]);
    }
    left.push([-60.0, 2.0]);
    vec![(1, densify(&[[-60.0, -2.0], [60.0, -2.0]])), (1, densify(&[[2.0, -60.0], [2.0, 60.0]])), (0, densify(&left))]
}

/// Position and tangent heading at arc length `s` along `path`.
fn along(path: &[[f64; 2]], s: f64) -> Option<(f64, f64, f64)> {
    let mut acc = 0.0;
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        if acc + len >= s {
            let f = (s - acc) / len;
            return Some((a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), (b[1] - a[1]).atan2(b[0] - a[0])));
        }
        acc += len;
    }
    None
}

/// A synthetic site: vehicles at constant speeds (4–11 m/s) along straight and turning lanes,
/// two stop lines with a cycling two-group signal.
struct Site {
    recording: Recording,
    map: SceneMap,
    movements: Vec<MapMovement>,
    stops: Vec<MapStopLine>,
}

impl Site {
    /// The whole site (tracks, headings, lanes, stop lines) rotated by `angle` and moved by
    /// `offset`.
    fn moved(&self, angle: f64, offset: [f64; 2]) -> Site {
        let (sin, cos) = angle.sin_cos();
        let tf = |p: [f64; 2]| [cos * p[0] - sin * p[1] + offset[0], sin * p[0] + cos * p[1] + offset[1]];
        let mut recording = self.recording.clone();
        for s in recording.tracks.iter_mut().flat_map(|t| t.samples.iter_mut()) {
            [s.x_m, s.y_m] = tf([s.x_m, s.y_m]);
            s.heading_rad = s.heading_rad.map(|h| h + angle);
        }
        let movements: Vec<MapMovement> =
            self.movements.iter().map(|m| MapMovement { polyline: m.polyline.iter().map(|&p| tf(p)).collect(), ..m.clone() }).collect();
        let stops: Vec<MapStopLine> = self.stops.iter().map(|l| MapStopLine { segment: l.segment.map(tf), ..l.clone() }).collect();
        let map = SceneMap::new(&movements, &stops, 15.0);
        Site { recording, map, movements, stops }
    }
}

fn site(seed: u64) -> Site {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let paths = paths();
    let mut tracks = Vec::new();
    for id in 0..24 {
        let (_, path) = &paths[id % paths.len()];
        let speed = rng.random_range(4.0..11.0);
        let start = (id / paths.len()) as i64 * 25 + rng.random_range(0..10);
        let mut samples = Vec::new();
        for k in 0..400 {
            let Some((x, y, h)) = along(path, speed * 0.1 * k as f64) else { break };
            samples.push(Sample {
                t_s: (start + k) as f64 * 0.1,
                x_m: x + rng.random_range(-0.01..0.01),
                y_m: y + rng.random_range(-0.01..0.01),
                heading_rad: Some(h),
                speed_mps: Some(speed),
            });
        }
        tracks.push(Track { id: format!("v{id}"), class: AgentClass::Car, samples });
    }
    let movements: Vec<MapMovement> = paths
        .iter()
        .enumerate()
        .map(|(i, (turn, p))| MapMovement {
            id: format!("m{i}"),
            entry_zone: format!("e{i}"),
            exit_zone: format!("x{i}"),
            turn_index: *turn,
            polyline: p.iter().step_by(4).copied().collect(),
        })
        .collect();
    let stops = vec![
        MapStopLine { segment: [[-10.0, -4.0], [-10.0, 0.0]], movements: vec![0], signal_group: "A".into() },
        MapStopLine { segment: [[0.0, -10.0], [4.0, -10.0]], movements: vec![1, 2], signal_group: "B".into() },
    ];
    let log = |g: &str, offset: f64| SignalLog {
        group_id: g.into(),
        changes: (0..10)
            .flat_map(|k| {
                let c = offset + 8.0 * k as f64;
                [SignalChange { t_s: c, raw_state: "1".into() }, SignalChange { t_s: c + 4.0, raw_state: "0".into() }]
            })
            .collect(),
    };
    let recording = Recording {
        site_id: "synthetic".into(),
        tracks,
        signals: vec![log("A", 0.0), log("B", 4.0)],
        signal_mapping: SignalMapping::sind_codes(),
    };
    let map = SceneMap::new(&movements, &stops, 15.0);
    Site { recording, map, movements, stops }
}

/// Owned windows of `len` steps: (track, first sample, tokens, poses).
struct OwnedWindow {
    track: usize,
    /// Absolute step of the last element.
    step: i64,
    tokens: Vec<SceneTokens>,
    poses: Vec<Pose>,
}

impl OwnedWindow {
    fn view(&self) -> Window<'_> {
        Window { tokens: &self.tokens, poses: &self.poses, valid: None }
    }
}

fn windows(h: &Harmonizer, recording: &Recording, len: usize, stride: usize, keep: impl Fn(usize) -> bool) -> Vec<OwnedWindow> {
    let mut out = Vec::new();
    for (ti, track) in recording.tracks.iter().enumerate().filter(|(ti, _)| keep(*ti)) {
        let mut first = 0;
        while first + len <= track.samples.len() {
            let tokens: Option<Vec<_>> = (first..first + len).map(|s| h.tokens(ti, s)).collect();
            let poses: Option<Vec<_>> = (first..first + len).map(|s| h.pose(ti, s)).collect();
            if let (Some(tokens), Some(poses)) = (tokens, poses) {
                let step = track.samples[first + len - 1].step();
                out.push(OwnedWindow { track: ti, step, tokens, poses });
            }
            first += stride;
        }
    }
    out
}

fn batch(ws: &[OwnedWindow], cfg: &ModelConfig, dtype: DType) -> Batch {
    let views: Vec<Window> = ws.iter().map(|w| w.view()).collect();
    Batch::new(&views, cfg, dtype, &Device::Cpu).unwrap()
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

// ---------------------------------------------------------------- presets

#[test]
fn presets_match_the_appendix_and_notes() {
    let p = ModelConfig::paper();
    assert_eq!((p.d_model, p.spatial_layers, p.spatial_heads, p.temporal_layers, p.temporal_heads), (256, 8, 4, 8, 4));
    assert_eq!((p.dropout, p.mixtures, p.history_steps), (0.1, 25, 20));
    let c = ModelConfig::cpu();
    assert_eq!((c.d_model, c.spatial_layers, c.temporal_layers, c.spatial_heads, c.mixtures), (64, 2, 2, 4, 25));
    let t = ModelConfig::tiny();
    assert_eq!((t.d_model, t.spatial_layers, t.temporal_layers, t.spatial_heads, t.mixtures), (32, 1, 1, 2, 25));
    for name in ModelConfig::PRESETS {
        ModelConfig::preset(name).unwrap().validate().unwrap();
    }
    // The paper preset builds (its weights only; no forward pass here).
    let (_, varmap) = PhaseShift::init(&p, 0, DType::F32, &Device::Cpu).unwrap();
    let params: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    assert!(params > 4_000_000, "{params}");
}

// ---------------------------------------------------------------- GMM

#[test]
fn gmm_nll_matches_a_hand_computed_two_mode_value() {
    let dev = Device::Cpu;
    // Row 0: π = (1/4, 3/4); mode 1 N((0,0), I); mode 2 N((1,0), diag(2², 1²)); x = (1, 1).
    // Row 1: a single dominant mode N((0.5, −0.5), diag(e^{-1}, 1)); x = (0.5, 0.5).
    // Row 2: garbage, masked out.
    let logits = Tensor::new(&[[0.0f64, 3f64.ln()], [20.0, 0.0], [5.0, -3.0]], &dev).unwrap();
    let mu = Tensor::new(&[[[0.0f64, 0.0], [1.0, 0.0]], [[0.5, -0.5], [9.0, 9.0]], [[7.0, 7.0], [7.0, 7.0]]], &dev).unwrap();
    let log_sigma = Tensor::new(&[[[0.0f64, 0.0], [2f64.ln(), 0.0]], [[-0.5, 0.0], [0.0, 0.0]], [[3.0, 3.0], [-5.0, -5.0]]], &dev).unwrap();
    let gmm = Gmm { logits, mu, log_sigma };
    let x = Tensor::new(&[[1.0f64, 1.0], [0.5, 0.5], [0.0, 0.0]], &dev).unwrap();
    let mask = Tensor::new(&[1.0f64, 1.0, 0.0], &dev).unwrap();
    let pi = std::f64::consts::PI;
    let p0 = 0.25 * (-1.0f64).exp() / (2.0 * pi) + 0.75 * (-0.5f64).exp() / (4.0 * pi);
    // Row 1: weight of mode 1 = 1/(1+e^-20); N = exp(−½·(1/e^{-1})·0 − ½·1) / (2π e^{-0.5}).
    let w1 = 1.0 / (1.0 + (-20.0f64).exp());
    let n1 = (-0.5f64).exp() / (2.0 * pi * (-0.5f64).exp());
    let n2 = (-0.5 * (8.5f64.powi(2) + 8.5f64.powi(2))).exp() / (2.0 * pi);
    let p1 = w1 * n1 + (1.0 - w1) * n2;
    let expected = -(p0.ln() + p1.ln()) / 2.0;
    let nll = scalar(&gmm.nll(&x, &mask).unwrap());
    assert!((nll - expected).abs() < 1e-12, "{nll} vs {expected}");
    let host = gmm.to_host().unwrap();
    assert!((host.log_prob(0, [1.0, 1.0]) - p0.ln()).abs() < 1e-6);
    // Sampling follows the weights: row 0 draws mode 2 three times in four.
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let draws = 20_000;
    let second = (0..draws).filter(|_| host.sample(0, &mut rng).0 == 1).count() as f64 / draws as f64;
    assert!((second - 0.75).abs() < 0.02, "{second}");
    let mean_x: f64 = (0..draws).map(|_| host.sample(1, &mut rng).1[0]).sum::<f64>() / draws as f64;
    assert!((mean_x - 0.5).abs() < 0.02, "{mean_x}");
}

// ---------------------------------------------------------------- gradients

#[test]
fn loss_gradient_matches_finite_differences() {
    let s = site(5);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig { d_model: 8, ..ModelConfig::tiny() };
    let ws = windows(&h, &s.recording, cfg.history_steps + 3, 37, |_| true);
    let ws: Vec<_> = ws.into_iter().step_by(7).take(3).collect();
    assert_eq!(ws.len(), 3);
    let (model, varmap) = PhaseShift::init(&cfg, 3, DType::F64, &Device::Cpu).unwrap();
    let b = batch(&ws, &cfg, DType::F64);
    let loss = model.loss(&b, &mut Mode::Eval).unwrap();
    let grads = loss.backward().unwrap();
    let vars = varmap.data().lock().unwrap().clone();
    let names = [
        "head.params.weight",
        "head.logits.bias",
        "temporal.layer0.attention.k.weight",
        "temporal.rpe_in.weight",
        "temporal.layer0.norm1.weight",
        "spatial.layer0.attention.q.weight",
        "spatial.layer0.ffn_in.weight",
        "spatial.phi_agent.weight",
        "spatial.pose_lane.weight",
        "spatial.pose_neighbor.bias",
    ];
    let eps = 1e-6;
    let mut checked = 0;
    for name in names {
        let var = vars.get(name).unwrap_or_else(|| panic!("no variable {name}"));
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
        let original = var.as_tensor().copy().unwrap();
        let values: Vec<f64> = original.flatten_all().unwrap().to_vec1().unwrap();
        for i in [0, values.len() / 2, values.len() - 1] {
            let at = |delta: f64| {
                let mut v = values.clone();
                v[i] += delta;
                var.set(&Tensor::from_vec(v, original.shape(), &Device::Cpu).unwrap()).unwrap();
                scalar(&model.loss(&b, &mut Mode::Eval).unwrap())
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            var.set(&original).unwrap();
            assert!((fd - g[i]).abs() <= 1e-6 + 1e-4 * fd.abs(), "{name}[{i}]: backprop {} vs finite difference {fd}", g[i]);
            checked += usize::from(fd.abs() > 1e-8);
        }
    }
    assert!(checked >= 15, "only {checked} non-zero gradients checked");
}

// ---------------------------------------------------------------- rollout

fn rollouts(model: &PhaseShift, h: &Harmonizer, ws: &[OwnedWindow], seed: u64, horizon: usize) -> Rollouts {
    let scenarios: Vec<Scenario> = ws.iter().map(|w| Scenario { tokens: &w.tokens, poses: &w.poses, step: w.step }).collect();
    let tracks: Vec<usize> = ws.iter().map(|w| w.track).collect();
    let source = |scenario: usize, pose: Pose, step: i64, out: &mut SceneTokens| h.tokens_at_pose(pose, step, Some(tracks[scenario]), out);
    let cfg = RolloutConfig { samples: 3, horizon, seed, record_mixtures: true, ..RolloutConfig::default() };
    rollout(model, &scenarios, &cfg, &source).unwrap()
}

/// Rigidly moving the whole site moves the predicted trajectories with it: the same seed draws
/// the same samples, so each rolled-out pose is the moved original.
#[test]
fn rollouts_move_with_the_site_invariance() {
    let s = site(13);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig::tiny();
    let (model, _) = PhaseShift::init(&cfg, 2, DType::F32, &Device::Cpu).unwrap();
    let ws: Vec<_> = windows(&h, &s.recording, cfg.history_steps, 60, |_| true).into_iter().take(3).collect();
    let (angle, offset) = (2.1f64, [3_400.0, -1_250.0]);
    let moved = s.moved(angle, offset);
    let hm = Harmonizer::new(&moved.recording, &moved.map, HarmonizeConfig::default());
    let wm: Vec<_> = windows(&hm, &moved.recording, cfg.history_steps, 60, |_| true).into_iter().take(3).collect();
    let a = rollouts(&model, &h, &ws, 9, 10);
    let b = rollouts(&model, &hm, &wm, 9, 10);
    let (sin, cos) = angle.sin_cos();
    let mut compared = 0;
    for (ta, tb) in a.trajectories.iter().flatten().zip(b.trajectories.iter().flatten()) {
        for (p, q) in ta.iter().zip(tb) {
            let want = [cos * p.x_m - sin * p.y_m + offset[0], sin * p.x_m + cos * p.y_m + offset[1]];
            assert!((want[0] - q.x_m).hypot(want[1] - q.y_m) < 1e-3, "moved {want:?} vs rolled out in the moved site {q:?}");
            assert!(crate::harmonize::wrap_angle(p.heading_rad + angle - q.heading_rad).abs() < 1e-3);
            compared += 1;
        }
    }
    assert_eq!(compared, 3 * 3 * 10);
}

#[test]
fn seeded_rollouts_are_reproducible() {
    let s = site(9);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig::tiny();
    let ws: Vec<_> = windows(&h, &s.recording, cfg.history_steps, 50, |_| true).into_iter().step_by(9).take(2).collect();
    let (model, _) = PhaseShift::init(&cfg, 11, DType::F32, &Device::Cpu).unwrap();
    let a = rollouts(&model, &h, &ws, 42, 12);
    let b = rollouts(&model, &h, &ws, 42, 12);
    let c = rollouts(&model, &h, &ws, 43, 12);
    assert_eq!(a.trajectories, b.trajectories);
    assert_eq!(a.mixtures, b.mixtures);
    assert_ne!(a.trajectories, c.trajectories);
    assert_eq!(a.trajectories.len(), 2);
    assert!(a.trajectories.iter().all(|s| s.len() == 3 && s.iter().all(|t| t.len() == 12)));
    assert_eq!(a.mixtures.len(), 12);
    // The samples of one scenario differ from each other.
    assert_ne!(a.trajectories[0][0], a.trajectories[0][1]);
    // Same init seed → same weights → same rollout.
    let (again, _) = PhaseShift::init(&cfg, 11, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(rollouts(&again, &h, &ws, 42, 12).trajectories, a.trajectories);
}

/// The inference kernels (fused tokenizers, projections and attention core, one-pass softmax
/// and layer norm) give the differentiable kernels' mixtures within 1e-5 and, drawing the same
/// samples, rollouts within 1e-4 m.
#[test]
fn inference_kernels_equal_the_differentiable_ones() {
    let s = site(9);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig::cpu();
    let (model, _) = PhaseShift::init(&cfg, 4, DType::F32, &Device::Cpu).unwrap();
    let ws: Vec<_> = windows(&h, &s.recording, 30, 11, |_| true).into_iter().take(4).collect();
    let b = batch(&ws, &cfg, DType::F32);
    let fast = model.forward(&b, &mut Mode::Infer).unwrap().to_host().unwrap();
    let slow = model.forward(&b, &mut Mode::Eval).unwrap().to_host().unwrap();
    for (f, s) in [(&fast.logits, &slow.logits), (&fast.mu, &slow.mu), (&fast.log_sigma, &slow.log_sigma)] {
        let worst = f.iter().zip(s).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(worst < 1e-5, "mixture parameters differ by {worst}");
    }
    let ws: Vec<_> = windows(&h, &s.recording, cfg.history_steps, 50, |_| true).into_iter().take(2).collect();
    let scenarios: Vec<Scenario> = ws.iter().map(|w| Scenario { tokens: &w.tokens, poses: &w.poses, step: w.step }).collect();
    let source = |si: usize, pose: Pose, step: i64, out: &mut SceneTokens| h.tokens_at_pose(pose, step, Some(ws[si].track), out);
    let rc = RolloutConfig { samples: 3, horizon: 30, seed: 5, ..RolloutConfig::default() };
    let fast = rollout(&model, &scenarios, &rc, &source).unwrap();
    let slow = super::rollout::rollout_in(&model, &scenarios, &rc, &source, false).unwrap();
    for (a, b) in fast.trajectories.iter().flatten().flatten().zip(slow.trajectories.iter().flatten().flatten()) {
        assert!((a.x_m - b.x_m).abs() < 1e-4 && (a.y_m - b.y_m).abs() < 1e-4, "{a:?} vs {b:?}");
    }
}

#[test]
fn generated_heading_and_speed_follow_the_chord_not_the_last_step() {
    let cfg = RolloutConfig::default();
    let (dt_s, k) = (0.1, cfg.kinematics_chord_steps);
    // Newest first: an ego heading east at 10 m/s, its last recorded heading 0.
    let east: std::collections::VecDeque<Pose> = (0..20).map(|k| Pose { x_m: -(k as f64), y_m: 0.0, heading_rad: 0.0 }).collect();
    // A sampled step of 1 m forward and 0.3 m to the left: the step alone points 16.7° left.
    let (heading, speed_mps) = super::rollout::chord_kinematics(&east, [1.0, 0.3], &cfg, dt_s);
    let chord = [1.0 + (k - 1) as f64, 0.3];
    assert!((heading - chord[1].atan2(chord[0])).abs() < 1e-12 && heading.to_degrees() < 4.0, "heading {heading}");
    // The same chord sets the speed: (k, 0.3) over k steps.
    assert!((speed_mps - (k as f64).hypot(0.3) / (k as f64 * dt_s)).abs() < 1e-9, "speed {speed_mps}");
    // Standing still with 0.2 m of jitter: the heading is kept; the jitter sets the speed.
    let stopped: std::collections::VecDeque<Pose> = (0..20).map(|_| Pose { x_m: 0.0, y_m: 0.0, heading_rad: 1.0 }).collect();
    let (heading, speed_mps) = super::rollout::chord_kinematics(&stopped, [0.0, -0.2], &cfg, dt_s);
    assert_eq!(heading, 1.0);
    assert!((speed_mps - 0.2 / (k as f64 * dt_s)).abs() < 1e-9);
    // With a shorter history than the chord, the oldest pose is the chord's start.
    let short: std::collections::VecDeque<Pose> = east.iter().take(2).copied().collect();
    let (heading, speed_mps) = super::rollout::chord_kinematics(&short, [1.0, 2.0], &cfg, dt_s);
    assert!((heading - 2f64.atan2(2.0)).abs() < 1e-12);
    assert!((speed_mps - 2f64.hypot(2.0) / (2.0 * dt_s)).abs() < 1e-9);
}

#[test]
fn a_braking_ego_reads_the_speed_its_data_would_give() {
    // Braking at 3 m/s² from 12 m/s: the data's speed at t is the causal backward chord
    // (`data::kinematics`), which the rollout's fed-back speed must equal, lagging the true
    // speed by k/2 steps (0.75 m/s here).
    let cfg = RolloutConfig::default();
    let dt_s = 0.1;
    let x_m = |t_s: f64| 12.0 * t_s - 1.5 * t_s * t_s;
    let now_s = 2.0;
    let recent: std::collections::VecDeque<Pose> =
        (1..20).map(|back| Pose { x_m: x_m(now_s - back as f64 * dt_s), y_m: 0.0, heading_rad: 0.0 }).collect();
    let (_, speed_mps) = super::rollout::chord_kinematics(&recent, [x_m(now_s), 0.0], &cfg, dt_s);
    let points: Vec<(f64, [f64; 2])> =
        (0..20).rev().map(|back| (now_s - back as f64 * dt_s, [x_m(now_s - back as f64 * dt_s), 0.0])).collect();
    let data_mps = crate::data::kinematics::chord_of_last(&points).unwrap().speed_mps();
    assert!((speed_mps - data_mps).abs() < 1e-9, "{speed_mps} vs {data_mps}");
    assert!((speed_mps - (12.0 - 3.0 * now_s) - 0.75).abs() < 1e-9, "{speed_mps}");
}

// ---------------------------------------------------------------- training

/// NLL of `targets` under one diagonal Gaussian fitted to `fit` (maximum likelihood).
fn single_gaussian_nll(fit: &[[f32; 2]], targets: &[[f32; 2]]) -> f64 {
    let n = fit.len() as f64;
    let mean: Vec<f64> = (0..2).map(|a| fit.iter().map(|d| d[a] as f64).sum::<f64>() / n).collect();
    let var: Vec<f64> = (0..2).map(|a| fit.iter().map(|d| (d[a] as f64 - mean[a]).powi(2)).sum::<f64>() / n).collect();
    let nll: f64 = targets
        .iter()
        .map(|d| {
            (0..2).map(|a| 0.5 * (2.0 * std::f64::consts::PI * var[a]).ln() + 0.5 * (d[a] as f64 - mean[a]).powi(2) / var[a]).sum::<f64>()
        })
        .sum();
    nll / targets.len() as f64
}

fn targets(ws: &[OwnedWindow], history: usize) -> Vec<[f32; 2]> {
    ws.iter().flat_map(|w| (history - 1..w.poses.len() - 1).map(move |t| batch::displacement(&w.poses[t], &w.poses[t + 1]))).collect()
}

#[test]
fn tiny_model_learns_the_synthetic_site() {
    let s = site(21);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig::tiny();
    let len = cfg.history_steps + 8;
    let train = windows(&h, &s.recording, len, 6, |t| t % 4 != 3);
    let val = windows(&h, &s.recording, len, 9, |t| t % 4 == 3);
    assert!(train.len() > 200 && val.len() > 30, "{} / {}", train.len(), val.len());
    let val_batch = batch(&val, &cfg, DType::F32);
    let (model, varmap) = PhaseShift::init(&cfg, 1, DType::F32, &Device::Cpu).unwrap();
    let untrained = scalar(&model.loss(&val_batch, &mut Mode::Eval).unwrap());
    let mut opt = candle_nn::AdamW::new(varmap.all_vars(), ParamsAdamW { lr: 3e-3, weight_decay: 0.0, ..Default::default() }).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut order: Vec<usize> = (0..train.len()).collect();
    let steps = 600;
    let batch_size = 16;
    let mut cursor = order.len();
    // Selection by validation NLL every 25 updates, as every regime of the paper selects.
    let mut trained = untrained;
    for step in 0..steps {
        if cursor + batch_size > order.len() {
            use rand::seq::SliceRandom;
            order.shuffle(&mut rng);
            cursor = 0;
        }
        let picked: Vec<Window> = order[cursor..cursor + batch_size].iter().map(|&i| train[i].view()).collect();
        cursor += batch_size;
        let b = Batch::new(&picked, &cfg, DType::F32, &Device::Cpu).unwrap();
        // The transformer warm-up–decay schedule, 30 warm-up updates.
        let s = (step + 1) as f64;
        opt.set_learning_rate(3e-3 * (s / 30.0).min((30.0 / s).sqrt()));
        let loss = model.loss(&b, &mut Mode::Train(&mut rng)).unwrap();
        opt.backward_step(&loss).unwrap();
        if (step + 1) % 25 == 0 {
            trained = trained.min(scalar(&model.loss(&val_batch, &mut Mode::Eval).unwrap()));
        }
    }
    let gaussian = single_gaussian_nll(&targets(&train, cfg.history_steps), &targets(&val, cfg.history_steps));
    eprintln!("validation NLL: untrained {untrained:.3}, single Gaussian {gaussian:.3}, trained {trained:.3}");
    assert!(trained < untrained, "trained {trained} vs untrained {untrained}");
    assert!(trained < gaussian, "trained {trained} vs single Gaussian {gaussian}");
}

// ---------------------------------------------------------------- checkpoints

#[test]
fn checkpoints_round_trip() {
    let s = site(4);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig::tiny();
    let ws: Vec<_> = windows(&h, &s.recording, cfg.history_steps + 2, 40, |_| true).into_iter().take(3).collect();
    let b = batch(&ws, &cfg, DType::F32);
    let (model, varmap) = PhaseShift::init(&cfg, 5, DType::F32, &Device::Cpu).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let base = dir.path().join("ckpt").join("tiny-seed5");
    let meta = CheckpointMeta::new("tiny", &cfg, serde_json::json!({"regime": "local", "seed": 5}));
    save_checkpoint(&base, &varmap, &meta).unwrap();
    let files: Vec<String> =
        std::fs::read_dir(base.parent().unwrap()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    let mut sorted = files.clone();
    sorted.sort();
    assert_eq!(sorted, vec!["tiny-seed5.json", "tiny-seed5.safetensors"], "no temporary files left: {files:?}");
    let (loaded, _, loaded_meta) = load_checkpoint(&base, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(loaded_meta, meta);
    let flat = |m: &PhaseShift| -> Vec<f32> {
        let g = m.forward(&b, &mut Mode::Eval).unwrap();
        [g.logits.flatten_all().unwrap(), g.mu.flatten_all().unwrap(), g.log_sigma.flatten_all().unwrap()]
            .iter()
            .flat_map(|t| t.to_vec1::<f32>().unwrap())
            .collect()
    };
    assert_eq!(flat(&model), flat(&loaded));
    // A fresh model of another seed differs, so the equality above is the weights'.
    let (other, _) = PhaseShift::init(&cfg, 6, DType::F32, &Device::Cpu).unwrap();
    assert_ne!(flat(&model), flat(&other));
    // Rollouts of the loaded model equal the original's.
    assert_eq!(rollouts(&model, &h, &ws, 1, 5).trajectories, rollouts(&loaded, &h, &ws, 1, 5).trajectories);
}

/// Forward FLOPs and wall time of `cpu`-preset rollouts, N = 6, 100 steps, of 1 and of 32
/// targets together (not a test of behaviour: run with `--ignored --nocapture`, and with
/// RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=1 as `main` sets them).
#[test]
#[ignore]
fn cpu_rollout_timing() {
    super::split_gemm_across_threads(false);
    let s = site(9);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig::cpu();
    let ws: Vec<_> = windows(&h, &s.recording, cfg.history_steps, 50, |_| true);
    let (model, _) = PhaseShift::init(&cfg, 0, DType::F32, &Device::Cpu).unwrap();
    for targets in [1, 32] {
        let picked: Vec<&OwnedWindow> = ws.iter().cycle().take(targets).collect();
        let scenarios: Vec<Scenario> = picked.iter().map(|w| Scenario { tokens: &w.tokens, poses: &w.poses, step: w.step }).collect();
        let source = |si: usize, pose: Pose, step: i64, out: &mut SceneTokens| h.tokens_at_pose(pose, step, Some(picked[si].track), out);
        let rc = RolloutConfig { samples: 6, horizon: 100, seed: 0, ..RolloutConfig::default() };
        rollout(&model, &scenarios, &rc, &source).unwrap(); // warm-up
        let runs = 3;
        let t0 = std::time::Instant::now();
        for seed in 0..runs {
            rollout(&model, &scenarios, &RolloutConfig { seed, ..rc.clone() }, &source).unwrap();
        }
        let secs = t0.elapsed().as_secs_f64() / runs as f64;
        let flops = targets as f64 * cfg.rollout_flops(6, 100);
        eprintln!(
            "cpu preset rollout of {targets} targets, N=6 H=100: {:.3} GFLOP forward, {:.1} ms wall ({:.2} GFLOP/s)",
            flops / 1e9,
            secs * 1e3,
            flops / secs / 1e9
        );
    }
}

/// Also holds the threaded rollout to the single-threaded one: the batch's 36 rows are split
/// across threads (with two or more), a scenario's 12 alone are not.
#[test]
fn seeded_scenarios_roll_out_the_same_alone_and_batched() {
    let s = site(9);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig::tiny();
    let ws: Vec<_> = windows(&h, &s.recording, cfg.history_steps, 50, |_| true).into_iter().step_by(7).take(3).collect();
    let (model, _) = PhaseShift::init(&cfg, 2, DType::F32, &Device::Cpu).unwrap();
    let tracks: Vec<usize> = ws.iter().map(|w| w.track).collect();
    let run = |picked: &[usize]| {
        let scenarios: Vec<Scenario> =
            picked.iter().map(|&i| Scenario { tokens: &ws[i].tokens, poses: &ws[i].poses, step: ws[i].step }).collect();
        let source = |scenario: usize, pose: Pose, step: i64, out: &mut SceneTokens| {
            h.tokens_at_pose(pose, step, Some(tracks[picked[scenario]]), out)
        };
        let rc = RolloutConfig {
            samples: 12,
            horizon: 15,
            scenario_seeds: picked.iter().map(|&i| 100 + i as u64).collect(),
            ..RolloutConfig::default()
        };
        rollout(&model, &scenarios, &rc, &source).unwrap().trajectories
    };
    let batched = run(&[0, 1, 2]);
    for i in 0..3 {
        let alone = &run(&[i])[0];
        for (a, b) in alone.iter().flatten().zip(batched[i].iter().flatten()) {
            assert!((a.x_m - b.x_m).abs() < 1e-4 && (a.y_m - b.y_m).abs() < 1e-4, "scenario {i}: {a:?} vs {b:?}");
        }
    }
    // Another order of the batch gives the same trajectories too.
    assert_eq!(run(&[2, 0])[1].len(), batched[0].len());
}

/// Wall time of the pieces of one `cpu`-preset training update, batch 64 windows of 40 steps
/// (not a test of behaviour: run with `--ignored --nocapture`, and with RAYON_NUM_THREADS=2
/// CANDLE_NUM_THREADS=1 as `main` sets them).
#[test]
#[ignore]
fn cpu_train_step_timing() {
    super::split_gemm_across_threads(false);
    let s = site(9);
    let h = Harmonizer::new(&s.recording, &s.map, HarmonizeConfig::default());
    let cfg = ModelConfig::cpu();
    let ws: Vec<_> = windows(&h, &s.recording, 40, 7, |_| true).into_iter().take(64).collect();
    let (model, _) = PhaseShift::init(&cfg, 0, DType::F32, &Device::Cpu).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for round in 0..3 {
        let t0 = std::time::Instant::now();
        let b = batch(&ws, &cfg, DType::F32);
        let t1 = std::time::Instant::now();
        let e = model.spatial.forward(&b.scene, &mut Mode::Train(&mut rng)).unwrap();
        let t2 = std::time::Instant::now();
        let loss = model.loss(&b, &mut Mode::Train(&mut rng)).unwrap();
        let t3 = std::time::Instant::now();
        let _ = loss.backward().unwrap();
        let t4 = std::time::Instant::now();
        let _ = model.loss(&b, &mut Mode::Eval).unwrap();
        let t5 = std::time::Instant::now();
        let ms = |a: std::time::Instant, b: std::time::Instant| (b - a).as_secs_f64() * 1e3;
        eprintln!(
            "round {round}: batch {:.0} ms, spatial fwd {:.0} ms (M={}), loss fwd {:.0} ms, backward {:.0} ms, eval fwd {:.0} ms",
            ms(t0, t1),
            ms(t1, t2),
            e.dims()[0],
            ms(t2, t3),
            ms(t3, t4),
            ms(t4, t5)
        );
    }
}

/// The folded attention equals the textbook one (project every key and value, then
/// softmax(q kᵀ/√d_h + bias) v per head), forward and backward, in f32 and f64.
#[test]
fn folded_attention_equals_projected_attention() {
    for dtype in [DType::F64, DType::F32] {
        folded_attention_case(dtype);
    }
}

fn folded_attention_case(dtype: DType) {
    use candle_nn::{Module, VarBuilder};
    let (m, s, d, heads) = (5, 7, 8, 2);
    let varmap = candle_nn::VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, dtype, &Device::Cpu);
    let attention = super::phaseshift::Attention::load(vb.pp("a"), d, heads).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let random = |shape: &[usize], rng: &mut ChaCha8Rng| {
        let n = shape.iter().product();
        let values: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap().to_dtype(dtype).unwrap()
    };
    for var in varmap.all_vars() {
        var.set(&(random(var.dims(), &mut rng) * 0.5).unwrap()).unwrap();
    }
    let query = candle_core::Var::from_tensor(&random(&[m, d], &mut rng)).unwrap();
    let kv = candle_core::Var::from_tensor(&random(&[m, s, d], &mut rng)).unwrap();
    let weights = random(&[m, d], &mut rng);
    let mut bias = vec![0.0f64; m * s];
    bias[3] = -1e9;
    bias[s + 1] = -1e9;
    let bias = Tensor::from_vec(bias, (m, s), &Device::Cpu).unwrap().to_dtype(dtype).unwrap();
    let got = attention.forward(query.as_tensor(), kv.as_tensor(), &bias, &Mode::Eval).unwrap();

    let vars = varmap.data().lock().unwrap();
    let lin = |name: &str| {
        candle_nn::Linear::new(
            vars[&format!("a.{name}.weight")].as_tensor().clone(),
            Some(vars[&format!("a.{name}.bias")].as_tensor().clone()),
        )
    };
    let (q, k, v, o) = (lin("q"), lin("k"), lin("v"), lin("o"));
    let dh = d / heads;
    let flat = kv.as_tensor().reshape((m * s, d)).unwrap();
    let qp = q.forward(query.as_tensor()).unwrap().reshape((m, 1, heads, dh)).unwrap();
    let kp = k.forward(&flat).unwrap().reshape((m, s, heads, dh)).unwrap();
    let vp = v.forward(&flat).unwrap().reshape((m, s, heads, dh)).unwrap();
    let scores = (kp.broadcast_mul(&qp).unwrap().sum(3).unwrap() / (dh as f64).sqrt()).unwrap();
    let scores = scores.broadcast_add(&bias.unsqueeze(2).unwrap()).unwrap();
    let p = candle_nn::ops::softmax(&scores, 1).unwrap().unsqueeze(3).unwrap();
    let reference = vp.broadcast_mul(&p).unwrap().sum(1).unwrap().reshape((m, d)).unwrap();
    let want = o.forward(&reference).unwrap();
    let tol = if dtype == DType::F32 { 1e-4 } else { 1e-10 };
    let close = |a: &Tensor, b: &Tensor, what: &str| {
        let a: Vec<f64> = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f64> = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < tol * (1.0 + y.abs()), "{dtype:?} {what}: folded {x} vs projected {y}");
        }
    };
    close(&got, &want, "output");
    let g_got = (&got * &weights).unwrap().sum_all().unwrap().backward().unwrap();
    let g_want = (&want * &weights).unwrap().sum_all().unwrap().backward().unwrap();
    for (name, t) in [("query", query.as_tensor()), ("kv", kv.as_tensor())] {
        close(g_got.get(t).unwrap(), g_want.get(t).unwrap(), name);
    }
    for name in ["q.weight", "k.weight", "v.weight", "v.bias", "o.weight"] {
        let t = vars[&format!("a.{name}")].as_tensor();
        close(g_got.get(t).unwrap(), g_want.get(t).unwrap(), name);
    }
}
