//! Model tests of training and checkpoints: the tiny model learns the synthetic site, checkpoints round-trip.

use candle_core::{DType, Device};
use candle_nn::{Optimizer, ParamsAdamW};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::checkpoint::{CheckpointMeta, load_checkpoint, save_checkpoint};
use crate::harmonize::{HarmonizeConfig, Harmonizer};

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
        let picked: Vec<WindowView> = order[cursor..cursor + batch_size].iter().map(|&i| train[i].view()).collect();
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

/// Wall time of the pieces of one `cpu`-preset training update, batch 64 windows of 40 steps
/// (not a test of behaviour: run with `--ignored --nocapture`, and with RAYON_NUM_THREADS=2
/// CANDLE_NUM_THREADS=1 as `main` sets them).
#[test]
#[ignore]
fn cpu_train_step_timing() {
    crate::model::split_gemm_across_threads(false);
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
