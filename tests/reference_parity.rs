//! Parity of the PyTorch reference (`reference/phaseshift_ref.py`) with the Rust backbone: on
//! the same weights and harmonized inputs the GMM parameters agree within 1e-4, and with the
//! same noise the rollouts agree. Runs the script under $PHASESHIFT_PYTHON (default `python3`)
//! and skips, loudly, only when torch does not import there.

use std::collections::HashMap;
use std::path::Path;
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use phaseshift::checkpoint::{CheckpointMeta, save_checkpoint};
use phaseshift::harmonize::{Pose, SceneTokens};
use phaseshift::model::{Batch, Mode, ModelConfig, PhaseShift, RolloutConfig, Scenario, SceneTensors, WindowView, rollout};
use phaseshift::perf::model::synthetic_track;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// The Python to run the reference with, or `None` (after a loud note) when torch is missing.
fn python() -> Option<String> {
    let python = std::env::var("PHASESHIFT_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&python).args(["-c", "import torch, safetensors"]).output().is_ok_and(|o| o.status.success());
    if !ok {
        // CI installs the reference, so there a missing torch is a failure, not a skip.
        assert!(
            std::env::var_os("PHASESHIFT_REQUIRE_REFERENCE").is_none(),
            "PHASESHIFT_REQUIRE_REFERENCE is set but torch and safetensors do not import under {python}"
        );
        // Straight to the stream, past the test harness's capture, so that the skip shows.
        let note = format!(
            "\n*** SKIPPED: torch and safetensors do not import under {python}; install reference/requirements.txt or set PHASESHIFT_PYTHON ***\n"
        );
        let _ = std::io::Write::write_all(&mut std::io::stderr(), note.as_bytes());
    }
    ok.then_some(python)
}

fn run(python: &str, args: &[&Path]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("reference/phaseshift_ref.py");
    let out = Command::new(python).arg(script).args(args).output().expect("run the reference");
    assert!(out.status.success(), "reference failed: {}", String::from_utf8_lossy(&out.stderr));
}

/// A fresh `cpu`-preset model written as a checkpoint under `dir`.
fn model(dir: &Path) -> (PhaseShift, std::path::PathBuf) {
    let cfg = ModelConfig::cpu();
    let (model, varmap) = PhaseShift::init(&cfg, 3, DType::F32, &Device::Cpu).unwrap();
    let base = dir.join("model");
    save_checkpoint(&base, &varmap, &CheckpointMeta::new("cpu", &cfg, serde_json::json!({}))).unwrap();
    (model, base)
}

fn scene_fields(prefix: &str, scene: &SceneTensors, out: &mut HashMap<String, Tensor>) {
    let fields = [
        ("ego", &scene.ego),
        ("neighbors", &scene.neighbors),
        ("pedestrians", &scene.pedestrians),
        ("lanes", &scene.lanes),
        ("stop_lines", &scene.stop_lines),
        ("key_bias", &scene.key_bias),
    ];
    for (name, t) in fields {
        out.insert(format!("{prefix}{name}"), t.clone());
    }
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn reference_mixtures_match_within_1e_4() {
    let Some(python) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (model, base) = model(dir.path());
    let tracks: Vec<_> = (0..3).map(|i| synthetic_track(40, 10 + i)).collect();
    let windows: Vec<WindowView> = tracks.iter().map(|(tokens, poses)| WindowView { tokens: &tokens[..39], poses, valid: None }).collect();
    let batch = Batch::new(&windows, &model.config, DType::F32, &Device::Cpu).unwrap();
    let mut inputs = HashMap::new();
    scene_fields("", &batch.scene, &mut inputs);
    inputs.insert("query_index".into(), batch.query_index.to_dtype(DType::I64).unwrap());
    inputs.insert("key_index".into(), batch.key_index.to_dtype(DType::I64).unwrap());
    inputs.insert("relative".into(), batch.relative.clone());
    inputs.insert("bias".into(), batch.key_bias.clone());
    let (input_path, output_path) = (dir.path().join("inputs.safetensors"), dir.path().join("out.safetensors"));
    candle_core::safetensors::save(&inputs, &input_path).unwrap();
    run(&python, &[Path::new("forward"), &base, &input_path, &output_path]);
    let theirs = candle_core::safetensors::load(&output_path, &Device::Cpu).unwrap();
    let ours = model.forward(&batch, &mut Mode::Infer).unwrap();
    for (name, t) in [("logits", &ours.logits), ("mu", &ours.mu), ("log_sigma", &ours.log_sigma)] {
        let diff = max_abs_diff(t, &theirs[name]);
        assert!(diff < 1e-4, "{name} differs by {diff}");
    }
}

#[test]
fn reference_rollouts_match_with_shared_noise() {
    let Some(python) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (model, base) = model(dir.path());
    let w = model.config.history_steps;
    let (samples, horizon, seed) = (3, 10, 7u64);
    let tracks: Vec<_> = (0..2).map(|i| synthetic_track(w, 20 + i)).collect();
    let replay: Vec<SceneTokens> = tracks.iter().map(|(t, _)| t[w - 1]).collect();
    let scenarios: Vec<Scenario> = tracks.iter().map(|(tokens, poses)| Scenario { tokens, poses, step: 0 }).collect();
    let source = |si: usize, _: Pose, _: i64, out: &mut SceneTokens| *out = replay[si];
    let cfg = RolloutConfig { samples, horizon, seed, ..RolloutConfig::default() };
    let ours = rollout(&model, &scenarios, &cfg, &source).unwrap();

    // The draws the rollout made: per step, per row, a uniform and two normals from the
    // row's scenario stream of `seed`.
    let rows = tracks.len() * samples;
    let mut rngs: Vec<ChaCha8Rng> = (0..tracks.len())
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(i as u64);
            rng
        })
        .collect();
    let mut noise = Vec::with_capacity(horizon * rows * 3);
    for _ in 0..horizon {
        for r in 0..rows {
            let rng = &mut rngs[r / samples];
            noise.push(rng.random::<f64>());
            noise.push(rng.sample::<f64, _>(StandardNormal));
            noise.push(rng.sample::<f64, _>(StandardNormal));
        }
    }
    let mut inputs = HashMap::new();
    let observed: Vec<&SceneTokens> = tracks.iter().flat_map(|(t, _)| t.iter()).collect();
    let history = SceneTensors::new(observed.into_iter(), DType::F32, &Device::Cpu).unwrap();
    scene_fields("history.", &history, &mut inputs);
    scene_fields("replay.", &SceneTensors::new(replay.iter(), DType::F32, &Device::Cpu).unwrap(), &mut inputs);
    let poses: Vec<f64> = tracks.iter().flat_map(|(_, p)| p.iter().flat_map(|p| [p.x_m, p.y_m, p.heading_rad])).collect();
    inputs.insert("poses".into(), Tensor::from_vec(poses, (tracks.len(), w, 3), &Device::Cpu).unwrap());
    inputs.insert("noise".into(), Tensor::from_vec(noise, (horizon, rows, 3), &Device::Cpu).unwrap());
    inputs.insert("samples".into(), Tensor::new(&[samples as f32], &Device::Cpu).unwrap());
    let (input_path, output_path) = (dir.path().join("inputs.safetensors"), dir.path().join("out.safetensors"));
    candle_core::safetensors::save(&inputs, &input_path).unwrap();
    run(&python, &[Path::new("rollout"), &base, &input_path, &output_path]);
    let theirs = candle_core::safetensors::load(&output_path, &Device::Cpu).unwrap()["trajectories"]
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec3::<f64>()
        .unwrap();
    for (r, theirs) in theirs.iter().enumerate() {
        for (k, p) in theirs.iter().enumerate() {
            let q = ours.trajectories[r / samples][r % samples][k];
            assert!((p[0] - q.x_m).hypot(p[1] - q.y_m) < 1e-3, "row {r} step {k}: reference {p:?} vs ours {q:?}");
        }
    }
}
