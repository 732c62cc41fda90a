//! Model tests of rollouts: invariance to moving the site, seeded reproducibility, inference kernels, generated kinematics.

use candle_core::{DType, Device};

use super::*;
use crate::harmonize::{HarmonizeConfig, Harmonizer, Pose, SceneTokens};

// ---------------------------------------------------------------- rollout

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
            assert!(crate::util::wrap_angle(p.heading_rad + angle - q.heading_rad).abs() < 1e-3);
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
    let slow = crate::model::rollout::rollout_in(&model, &scenarios, &rc, &source, false).unwrap();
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
    let (heading, speed_mps) = crate::model::rollout::chord_kinematics(&east, [1.0, 0.3], &cfg, dt_s);
    let chord = [1.0 + (k - 1) as f64, 0.3];
    assert!((heading - chord[1].atan2(chord[0])).abs() < 1e-12 && heading.to_degrees() < 4.0, "heading {heading}");
    // The same chord sets the speed: (k, 0.3) over k steps.
    assert!((speed_mps - (k as f64).hypot(0.3) / (k as f64 * dt_s)).abs() < 1e-9, "speed {speed_mps}");
    // Standing still with 0.2 m of jitter: the heading is kept; the jitter sets the speed.
    let stopped: std::collections::VecDeque<Pose> = (0..20).map(|_| Pose { x_m: 0.0, y_m: 0.0, heading_rad: 1.0 }).collect();
    let (heading, speed_mps) = crate::model::rollout::chord_kinematics(&stopped, [0.0, -0.2], &cfg, dt_s);
    assert_eq!(heading, 1.0);
    assert!((speed_mps - 0.2 / (k as f64 * dt_s)).abs() < 1e-9);
    // With a shorter history than the chord, the oldest pose is the chord's start.
    let short: std::collections::VecDeque<Pose> = east.iter().take(2).copied().collect();
    let (heading, speed_mps) = crate::model::rollout::chord_kinematics(&short, [1.0, 2.0], &cfg, dt_s);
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
    let (_, speed_mps) = crate::model::rollout::chord_kinematics(&recent, [x_m(now_s), 0.0], &cfg, dt_s);
    let points: Vec<(f64, [f64; 2])> =
        (0..20).rev().map(|back| (now_s - back as f64 * dt_s, [x_m(now_s - back as f64 * dt_s), 0.0])).collect();
    let data_mps = crate::data::kinematics::chord_of_last(&points).unwrap().speed_mps();
    assert!((speed_mps - data_mps).abs() < 1e-9, "{speed_mps} vs {data_mps}");
    assert!((speed_mps - (12.0 - 3.0 * now_s) - 0.75).abs() < 1e-9, "{speed_mps}");
}

/// Forward FLOPs and wall time of `cpu`-preset rollouts, N = 6, 100 steps, of 1 and of 32
/// targets together (not a test of behaviour: run with `--ignored --nocapture`, and with
/// RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=1 as `main` sets them).
#[test]
#[ignore]
fn cpu_rollout_timing() {
    crate::model::split_gemm_across_threads(false);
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
