//! `phaseshift bench perf`: rollout latency and throughput, training throughput, FLOPs and the
//! machine's own GEMM rate, per preset, on synthetic scenes.
//!
//! The network's cost depends on the token slots, not on their values, so the scenes are
//! synthetic (every slot present, features drawn from a seed) and replayed by a source that
//! ignores the generated pose: the figures time the model, not the harmonizer (which `bench
//! harmonize` times). Weights are a fresh initialisation of the preset. When PyTorch imports,
//! the reference (`reference/phaseshift_ref.py`) is timed in the same run on the same weights,
//! written to a temporary checkpoint.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::checkpoint::{CheckpointMeta, save_checkpoint};
use crate::harmonize::{Pose, SceneTokens};
use crate::model::{Batch, Mode, ModelConfig, PhaseShift, RolloutConfig, Scenario, WindowView, rollout};
use crate::train::adam::Adam;
use crate::util::quantile;

/// Samples N per target of the timed rollouts.
pub const SAMPLES: usize = 6;
/// Generated steps of the timed rollouts (10 s at 10 Hz).
pub const HORIZON_STEPS: usize = 100;
/// Targets of the throughput rollout.
pub const BATCH_TARGETS: usize = 32;
/// Timed batch-32 rollouts per preset, the best one reported.
pub const BATCH32_RUNS: usize = 3;
/// Windows per timed training update (the `cpu` budget's batch).
pub const TRAIN_WINDOWS: usize = 32;
/// Poses per training window (20 observed + 20 future steps).
pub const TRAIN_WINDOW_STEPS: usize = 40;

/// The figures of one preset.
#[derive(Debug, Clone, Serialize)]
pub struct PresetFigures {
    /// Preset name.
    pub preset: String,
    /// Median latency of one target's rollout (N samples, H steps), milliseconds.
    pub rollout_batch1_p50_ms: f64,
    /// 95th-percentile latency of the same, milliseconds.
    pub rollout_batch1_p95_ms: f64,
    /// Wall time of one rollout of [`BATCH_TARGETS`] targets together, milliseconds: the best
    /// of [`BATCH32_RUNS`] (of one for the `paper` preset).
    pub rollout_batch32_ms: f64,
    /// Targets rolled out per second at batch 32.
    pub rollout_batch32_targets_per_s: f64,
    /// Forward FLOPs of one target's rollout as executed (folded attention), GFLOP.
    pub rollout_gflop: f64,
    /// Achieved rate of the batch-32 rollout, GFLOP/s.
    pub rollout_gflops: f64,
    /// Achieved rate as a share of this preset's [`PresetFigures::gemm_peak_gflops`].
    pub rollout_share_of_gemm_peak: f64,
    /// Training windows per second (forward, backward and Adam update of
    /// [`TRAIN_WINDOWS`]-window batches).
    pub train_windows_per_s: f64,
    /// The machine's measured single-precision GEMM rate, GFLOP/s: the better of
    /// [`Figures::gemm_peak_gflops`] and a measurement right after this preset's batch-32
    /// rollouts (the shared machine's speed drifts; the higher rate gives the lower share).
    pub gemm_peak_gflops: f64,
    /// Peak resident memory of the process after this preset, MiB.
    pub peak_rss_mib: f64,
    /// The PyTorch reference's figures on the same weights, when torch imports.
    pub torch: Option<TorchFigures>,
    /// PyTorch eager batch-1 p50 latency over ours (> 1: we are faster).
    pub torch_speedup_batch1: Option<f64>,
    /// PyTorch eager batch-32 wall time over ours.
    pub torch_speedup_batch32: Option<f64>,
}

/// What `phaseshift_ref.py bench` prints: PyTorch eager on CPU, same shapes and weights.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct TorchFigures {
    /// torch.__version__.
    pub torch_version: String,
    /// torch.get_num_threads().
    pub threads: usize,
    /// Median latency of one target's rollout, milliseconds.
    pub rollout_batch1_p50_ms: f64,
    /// 95th-percentile latency of the same, milliseconds.
    pub rollout_batch1_p95_ms: f64,
    /// Wall time of one rollout of 32 targets together, milliseconds.
    pub rollout_batch32_ms: f64,
}

/// Everything `bench perf` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Figures {
    /// Best rate of a 1024³ f32 matrix product through candle, every core, GFLOP/s.
    pub gemm_peak_gflops: f64,
    /// The same on one thread, GFLOP/s.
    pub gemm_single_thread_gflops: f64,
    /// Per preset, in the order asked.
    pub presets: Vec<PresetFigures>,
}

/// Best rate of `reps` products of two `n`×`n` f32 matrices, GFLOP/s.
fn gemm_gflops(n: usize, reps: usize, device: &Device) -> Result<f64> {
    let a = Tensor::randn(0f32, 1.0, (n, n), device)?;
    let b = Tensor::randn(0f32, 1.0, (n, n), device)?;
    a.matmul(&b)?;
    device.synchronize()?;
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let t0 = Instant::now();
        a.matmul(&b)?;
        device.synchronize()?;
        best = best.min(t0.elapsed().as_secs_f64());
    }
    Ok(2.0 * (n as f64).powi(3) / best / 1e9)
}

/// [`gemm_gflops`] of 1024³ products split across every core (the model's own products run
/// unsplit again afterwards).
fn gemm_every_core_gflops(device: &Device) -> Result<f64> {
    crate::model::split_gemm_across_threads(true);
    let rate = gemm_gflops(1024, 5, device);
    crate::model::split_gemm_across_threads(false);
    rate
}

/// Peak resident set of this process (VmHWM), MiB; 0 where /proc is unavailable.
pub fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        .map_or(0.0, |kb| kb / 1024.0)
}

/// A scene with every slot present and features in [−1, 1).
fn synthetic_scene(rng: &mut ChaCha8Rng) -> SceneTokens {
    let mut s = SceneTokens::default();
    let mut fill = |xs: &mut [f32]| xs.iter_mut().for_each(|x| *x = rng.random_range(-1.0..1.0));
    fill(&mut s.ego);
    s.neighbors.iter_mut().for_each(|t| fill(t));
    s.pedestrians.iter_mut().for_each(|t| fill(t));
    s.lanes.iter_mut().flatten().for_each(|t| fill(t));
    s.stop_lines.iter_mut().for_each(|t| fill(t));
    s.neighbor_mask.fill(true);
    s.pedestrian_mask.fill(true);
    s.lane_mask.iter_mut().for_each(|m| m.fill(true));
    s.stop_line_mask.fill(true);
    s
}

/// `steps` synthetic scenes (every slot present, features in [−1, 1) from `seed`) and the poses
/// of an ego driving a gentle arc at 10 m/s: the inputs of `bench perf` and of the reference
/// parity test.
pub fn synthetic_track(steps: usize, seed: u64) -> (Vec<SceneTokens>, Vec<Pose>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let tokens = (0..steps).map(|_| synthetic_scene(&mut rng)).collect();
    let mut pose = Pose { x_m: 0.0, y_m: 0.0, heading_rad: rng.random_range(-3.0..3.0) };
    let poses = (0..steps)
        .map(|_| {
            let now = pose;
            pose.x_m += pose.heading_rad.cos();
            pose.y_m += pose.heading_rad.sin();
            pose.heading_rad += 0.02;
            now
        })
        .collect();
    (tokens, poses)
}

/// Wall seconds of each of `runs` rollouts of `targets` targets.
fn time_rollouts(model: &PhaseShift, targets: usize, runs: usize) -> Result<Vec<f64>> {
    let w = model.config.history_steps;
    let tracks: Vec<_> = (0..targets).map(|i| synthetic_track(w, i as u64)).collect();
    let replay: Vec<SceneTokens> = tracks.iter().map(|(t, _)| t[w - 1]).collect();
    let scenarios: Vec<Scenario> = tracks.iter().map(|(tokens, poses)| Scenario { tokens, poses, step: 0 }).collect();
    let source = |si: usize, _: Pose, _: i64, out: &mut SceneTokens| *out = replay[si];
    let cfg = RolloutConfig { samples: SAMPLES, horizon: HORIZON_STEPS, ..RolloutConfig::default() };
    rollout(model, &scenarios, &RolloutConfig { horizon: 2, ..cfg.clone() }, &source)?; // warm-up
    (0..runs)
        .map(|seed| {
            let t0 = Instant::now();
            rollout(model, &scenarios, &RolloutConfig { seed: seed as u64, ..cfg.clone() }, &source)?;
            Ok(t0.elapsed().as_secs_f64())
        })
        .collect()
}

/// Training windows per second over `updates` timed updates (after one untimed).
fn train_windows_per_s(cfg: &ModelConfig, updates: usize, device: &Device) -> Result<f64> {
    let (model, varmap) = PhaseShift::init(cfg, 0, DType::F32, device)?;
    let mut adam = Adam::new(&varmap)?;
    let tracks: Vec<_> = (0..TRAIN_WINDOWS).map(|i| synthetic_track(TRAIN_WINDOW_STEPS, 1000 + i as u64)).collect();
    let windows: Vec<WindowView> =
        tracks.iter().map(|(tokens, poses)| WindowView { tokens: &tokens[..TRAIN_WINDOW_STEPS - 1], poses, valid: None }).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut step = || -> Result<()> {
        let batch = Batch::new(&windows, cfg, DType::F32, device)?;
        let loss = model.loss(&batch, &mut Mode::Train(&mut rng))?;
        adam.update(&loss.backward()?, 1e-4)
    };
    step()?;
    let t0 = Instant::now();
    for _ in 0..updates {
        step()?;
    }
    Ok((updates * TRAIN_WINDOWS) as f64 / t0.elapsed().as_secs_f64())
}

/// Times the PyTorch reference under `python` on `model`'s weights; `None` (with a note on
/// stderr) when torch does not import there.
fn torch_figures(
    python: &str,
    preset: &str,
    model: &PhaseShift,
    varmap: &candle_nn::VarMap,
    runs: usize,
) -> anyhow::Result<Option<TorchFigures>> {
    let imports = Command::new(python).args(["-c", "import torch, safetensors"]).output();
    if !imports.is_ok_and(|o| o.status.success()) {
        eprintln!("bench perf: torch does not import under {python}; skipping the PyTorch reference");
        return Ok(None);
    }
    let dir = std::env::temp_dir().join(format!("phaseshift-perf-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let base = dir.join(preset);
    save_checkpoint(&base, varmap, &CheckpointMeta::new(preset, &model.config, serde_json::json!({})))?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("reference/phaseshift_ref.py");
    let out = Command::new(python).arg(&script).args(["bench", &base.display().to_string(), "--runs", &runs.to_string()]).output()?;
    std::fs::remove_dir_all(&dir)?;
    anyhow::ensure!(out.status.success(), "{} bench failed: {}", script.display(), String::from_utf8_lossy(&out.stderr));
    Ok(Some(serde_json::from_slice(&out.stdout)?))
}

/// Measures `presets` (names of [`ModelConfig::preset`]) on `device` with `runs` batch-1
/// rollouts each, and the PyTorch reference under `python` when given and torch imports.
pub fn measure(presets: &[String], runs: usize, device: &Device, python: Option<&str>) -> anyhow::Result<Figures> {
    let gemm_peak_gflops = gemm_every_core_gflops(device)?;
    let gemm_single_thread_gflops = gemm_gflops(1024, 3, device)?;
    let mut rows = Vec::new();
    for name in presets {
        let cfg = ModelConfig::preset(name).ok_or_else(|| anyhow::anyhow!("unknown preset {name}"))?;
        let (model, varmap) = PhaseShift::init(&cfg, 0, DType::F32, device)?;
        let big = cfg.d_model >= 256;
        let batch1 = time_rollouts(&model, 1, if big { runs.div_ceil(5) } else { runs }.max(1))?;
        let batch32 = time_rollouts(&model, BATCH_TARGETS, if big { 1 } else { BATCH32_RUNS })?.into_iter().fold(f64::INFINITY, f64::min);
        // The GEMM rate again right after, on the machine as the rollouts found it; the share
        // is taken against the better of the two.
        let gemm_now = gemm_every_core_gflops(device)?.max(gemm_peak_gflops);
        let flops = cfg.rollout_flops(SAMPLES, HORIZON_STEPS);
        let rollout_gflops = BATCH_TARGETS as f64 * flops / batch32 / 1e9;
        let p50 = quantile(&batch1, 0.5);
        let torch = match python {
            Some(python) => torch_figures(python, name, &model, &varmap, batch1.len())?,
            None => None,
        };
        rows.push(PresetFigures {
            preset: name.clone(),
            rollout_batch1_p50_ms: p50 * 1e3,
            rollout_batch1_p95_ms: quantile(&batch1, 0.95) * 1e3,
            rollout_batch32_ms: batch32 * 1e3,
            rollout_batch32_targets_per_s: BATCH_TARGETS as f64 / batch32,
            rollout_gflop: flops / 1e9,
            rollout_gflops,
            rollout_share_of_gemm_peak: rollout_gflops / gemm_now,
            train_windows_per_s: train_windows_per_s(&cfg, if big { 1 } else { 5 }, device)?,
            gemm_peak_gflops: gemm_now,
            peak_rss_mib: peak_rss_mib(),
            torch_speedup_batch1: torch.as_ref().map(|t| t.rollout_batch1_p50_ms / (p50 * 1e3)),
            torch_speedup_batch32: torch.as_ref().map(|t| t.rollout_batch32_ms / (batch32 * 1e3)),
            torch,
        });
    }
    Ok(Figures { gemm_peak_gflops, gemm_single_thread_gflops, presets: rows })
}

impl Figures {
    /// The figures as a Markdown table.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "GEMM 1024³ f32: {:.1} GFLOP/s on every core, {:.1} on one thread\n\n",
            self.gemm_peak_gflops, self.gemm_single_thread_gflops
        );
        s.push_str("| preset | rollout batch 1 p50 / p95 ms | batch 32 ms | targets/s | GFLOP per rollout | GFLOP/s at batch 32 | share of GEMM peak (GFLOP/s) | training windows/s | peak RSS MiB | PyTorch eager batch 1 p50 / batch 32 ms | speed-up over PyTorch batch 1 / 32 |\n");
        s.push_str("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n");
        for r in &self.presets {
            let torch = match (&r.torch, r.torch_speedup_batch1, r.torch_speedup_batch32) {
                (Some(t), Some(b1), Some(b32)) => {
                    format!("{:.1} / {:.0} | {b1:.2}× / {b32:.2}×", t.rollout_batch1_p50_ms, t.rollout_batch32_ms)
                }
                _ => "– | –".to_string(),
            };
            s.push_str(&format!(
                "| {} | {:.1} / {:.1} | {:.0} | {:.1} | {:.3} | {:.1} | {:.0} % of {:.0} | {:.1} | {:.0} | {torch} |\n",
                r.preset,
                r.rollout_batch1_p50_ms,
                r.rollout_batch1_p95_ms,
                r.rollout_batch32_ms,
                r.rollout_batch32_targets_per_s,
                r.rollout_gflop,
                r.rollout_gflops,
                100.0 * r.rollout_share_of_gemm_peak,
                r.gemm_peak_gflops,
                r.train_windows_per_s,
                r.peak_rss_mib
            ));
        }
        s
    }
}
