//! Training (paper §"Pretraining and Deployment Regimes" and the Appendix tables): Adam with the
//! transformer warmup–decay schedule, teacher forcing, early stopping on validation NLL with a
//! patience, selection of the lowest-validation-NLL weights, fine-tuning with the fine-tune
//! table, resumable runs; then the regimes and the composition sweep ([`regimes`]).
//!
//! * [`dataset`]: sites, partitions and tokenized windows;
//! * [`adam`]: Adam with saveable moments;
//! * [`regimes`]: Local, Pooled, Zero-Shot, Fine-Tuned, the matched scratch control and the
//!   fixed-budget site mixtures.
//!
//! A run is deterministic for its seed: each epoch's window order and dropout masks come from
//! generators seeded by (seed, epoch), so a resumed run repeats the uninterrupted one.

pub mod adam;
pub mod dataset;
pub mod regimes;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Tensor};
use candle_nn::VarMap;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::model::{Batch, Mode, PhaseShift};

use adam::Adam;
use dataset::TokenWindow;

/// Optimisation hyper-parameters of one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// Peak learning rate of the warmup–decay schedule.
    pub learning_rate: f64,
    /// Windows per update.
    pub batch_size: usize,
    /// Linear warm-up updates; afterwards the rate decays as 1/√step.
    pub warmup_steps: usize,
    /// Upper bound on epochs (passes over the training windows).
    pub max_epochs: usize,
    /// Stop after this many epochs without a lower validation NLL.
    pub patience_epochs: usize,
    /// Seed of the window order and dropout.
    pub seed: u64,
}

impl TrainConfig {
    /// The paper's pre-training table: Adam 1e-3, batch 256, 4,000 warm-up steps, 100 epochs,
    /// patience 10.
    pub fn pretrain() -> Self {
        TrainConfig {
            learning_rate: 1e-3,
            batch_size: 256,
            warmup_steps: 4000,
            max_epochs: 100,
            patience_epochs: 10,
            seed: 0,
        }
    }

    /// The paper's fine-tuning table: 1e-5, batch 64, 20 warm-up steps; the rest inherited.
    pub fn fine_tune() -> Self {
        TrainConfig { learning_rate: 1e-5, batch_size: 64, warmup_steps: 20, ..Self::pretrain() }
    }

    /// The learning rate of update `step` (1-based): `lr · min(step / warmup, √(warmup / step))`,
    /// the transformer schedule normalised to peak at `lr` when warm-up ends.
    pub fn learning_rate_at(&self, step: usize) -> f64 {
        let (s, w) = (step.max(1) as f64, self.warmup_steps.max(1) as f64);
        self.learning_rate * (s / w).min((w / s).sqrt())
    }
}

/// One epoch's record.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean training NLL over the epoch's updates, nats.
    pub train_nll: f64,
    /// Validation NLL after the epoch, nats.
    pub val_nll: f64,
    /// Learning rate of the epoch's last update.
    pub learning_rate: f64,
    /// Training windows per second.
    pub windows_per_s: f64,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitOutcome {
    /// Every epoch so far.
    pub history: Vec<EpochLog>,
    /// The epoch whose weights were kept (0: the initial weights were never beaten).
    pub best_epoch: usize,
    /// Their validation NLL.
    pub best_val_nll: f64,
    /// Validation NLL of the initial weights.
    pub initial_val_nll: f64,
    /// Updates applied.
    pub steps: usize,
    /// Whether patience ran out before `max_epochs`.
    pub stopped_early: bool,
    /// Whether the observer cancelled the run.
    pub cancelled: bool,
}

/// A progress report, handed to the observer after every update and epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Progress {
    /// Current epoch, 1-based.
    pub epoch: usize,
    /// Updates applied.
    pub step: usize,
    /// Upper bound on updates (`max_epochs` full epochs).
    pub max_steps: usize,
    /// Loss of the last update.
    pub loss: f64,
}

/// Masked mean NLL of `windows` under `model` (teacher forcing, no dropout), nats per target;
/// batches of `batch_size`.
pub fn mean_nll(model: &PhaseShift, windows: &[&TokenWindow], batch_size: usize) -> candle_core::Result<f64> {
    let (mut total, mut count) = (0.0, 0.0);
    for chunk in windows.chunks(batch_size.max(1)) {
        let views: Vec<_> = chunk.iter().map(|w| w.view()).collect();
        let batch = Batch::new(&views, &model.config, model.dtype(), model.device())?;
        let n = scalar(&batch.target_mask.sum_all()?)?;
        total += scalar(&model.loss(&batch, &mut Mode::Infer)?)? * n;
        count += n;
    }
    Ok(if count > 0.0 { total / count } else { f64::NAN })
}

fn scalar(t: &Tensor) -> candle_core::Result<f64> {
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}

/// Files of a resumable run under its directory.
struct RunFiles {
    state: PathBuf,
    weights: PathBuf,
    best: PathBuf,
    adam: PathBuf,
}

impl RunFiles {
    fn new(dir: &Path) -> Self {
        RunFiles {
            state: dir.join("state.json"),
            weights: dir.join("last.safetensors"),
            best: dir.join("best.safetensors"),
            adam: dir.join("adam.safetensors"),
        }
    }
}

/// Saves the varmap to `path` atomically.
fn save_varmap(varmap: &VarMap, path: &Path) -> anyhow::Result<()> {
    let tmp = path.with_extension("safetensors.tmp");
    varmap.save(&tmp)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Trains `model` (whose weights are `varmap`) on `train`, selecting by NLL on `validation`;
/// on return `varmap` holds the selected weights.
///
/// With `run_dir`, the run's state (last and best weights, optimiser moments, epoch log) is
/// written after every epoch; with `resume` and a state present there, the run continues from
/// its last completed epoch. `observer` sees every update; returning `false` cancels (the best
/// weights so far are kept).
pub fn fit(
    model: &PhaseShift,
    varmap: &VarMap,
    train: &[&TokenWindow],
    validation: &[&TokenWindow],
    cfg: &TrainConfig,
    run_dir: Option<&Path>,
    resume: bool,
    observer: &mut dyn FnMut(&Progress) -> bool,
) -> anyhow::Result<FitOutcome> {
    if train.is_empty() || validation.is_empty() {
        anyhow::bail!("training needs windows: {} train, {} validation", train.len(), validation.len());
    }
    let eval_batch = 256;
    let files = run_dir.map(RunFiles::new);
    let mut adam = Adam::new(varmap)?;
    let mut outcome = None;
    if let (Some(f), true) = (&files, resume) {
        if f.state.exists() {
            let state: FitOutcome = serde_json::from_slice(&std::fs::read(&f.state)?)
                .with_context(|| format!("reading {}", f.state.display()))?;
            let mut vm = varmap.clone();
            vm.load(&f.weights)?;
            adam.load(&f.adam, state.steps)?;
            tracing::info!(epoch = state.history.len(), "resuming run");
            outcome = Some(state);
        }
    }
    let mut outcome = match outcome {
        Some(o) => o,
        None => {
            let initial = mean_nll(model, validation, eval_batch)?;
            FitOutcome {
                history: Vec::new(),
                best_epoch: 0,
                best_val_nll: initial,
                initial_val_nll: initial,
                steps: 0,
                stopped_early: false,
                cancelled: false,
            }
        }
    };
    if let Some(f) = &files {
        std::fs::create_dir_all(f.state.parent().expect("run files live in a directory"))?;
        if outcome.history.is_empty() {
            save_varmap(varmap, &f.best)?;
        }
    }
    // The best weights in memory (a run without a directory cannot reload them from disk).
    let snapshot = |vm: &VarMap| -> candle_core::Result<Vec<(String, Tensor)>> {
        let data = vm.data().lock().expect("varmap lock");
        data.iter().map(|(n, v)| Ok((n.clone(), v.as_tensor().copy()?))).collect()
    };
    let mut best = snapshot(varmap)?;
    if let (Some(f), false) = (&files, outcome.history.is_empty()) {
        let mut vm = VarMap::new();
        for (n, t) in &best {
            vm.data().lock().expect("varmap lock").insert(n.clone(), candle_core::Var::from_tensor(t)?);
        }
        vm.load(&f.best)?;
        best = snapshot(&vm)?;
    }

    let per_epoch = train.len().div_ceil(cfg.batch_size);
    let max_steps = per_epoch * cfg.max_epochs;
    let bar = ProgressBar::with_draw_target(Some(max_steps as u64), ProgressDrawTarget::stderr());
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_position(outcome.steps as u64);
    let mut order: Vec<usize> = (0..train.len()).collect();
    let mut since_best = outcome.history.len() - outcome.best_epoch.min(outcome.history.len());
    while outcome.history.len() < cfg.max_epochs && since_best < cfg.patience_epochs {
        let epoch = outcome.history.len() + 1;
        let mut epoch_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
        order.sort_unstable();
        order.shuffle(&mut epoch_rng);
        let started = Instant::now();
        let (mut loss_sum, mut updates) = (0.0, 0usize);
        let mut lr = 0.0;
        for chunk in order.chunks(cfg.batch_size) {
            let views: Vec<_> = chunk.iter().map(|&i| train[i].view()).collect();
            let batch = Batch::new(&views, &model.config, model.dtype(), model.device())?;
            let loss = model.loss(&batch, &mut Mode::Train(&mut epoch_rng))?;
            let value = scalar(&loss)?;
            lr = cfg.learning_rate_at(outcome.steps + 1);
            if value.is_finite() {
                adam.update(&loss.backward()?, lr)?;
                loss_sum += value;
                updates += 1;
            } else {
                tracing::warn!(step = outcome.steps, "skipping an update with a non-finite loss");
            }
            outcome.steps += 1;
            bar.inc(1);
            bar.set_message(format!("epoch {epoch} loss {value:.3}"));
            if !observer(&Progress { epoch, step: outcome.steps, max_steps, loss: value }) {
                outcome.cancelled = true;
                break;
            }
        }
        if outcome.cancelled {
            break;
        }
        let seconds = started.elapsed().as_secs_f64();
        let val_nll = mean_nll(model, validation, eval_batch)?;
        outcome.history.push(EpochLog {
            epoch,
            train_nll: loss_sum / updates.max(1) as f64,
            val_nll,
            learning_rate: lr,
            windows_per_s: train.len() as f64 / seconds.max(1e-9),
        });
        if val_nll < outcome.best_val_nll {
            outcome.best_val_nll = val_nll;
            outcome.best_epoch = epoch;
            best = snapshot(varmap)?;
            since_best = 0;
            if let Some(f) = &files {
                save_varmap(varmap, &f.best)?;
            }
        } else {
            since_best += 1;
        }
        tracing::debug!(epoch, val_nll, best = outcome.best_val_nll, "epoch done");
        if let Some(f) = &files {
            save_varmap(varmap, &f.weights)?;
            adam.save(&f.adam)?;
            let tmp = f.state.with_extension("json.tmp");
            std::fs::write(&tmp, serde_json::to_vec_pretty(&outcome)?)?;
            std::fs::rename(&tmp, &f.state)?;
        }
    }
    bar.finish_and_clear();
    outcome.stopped_early = !outcome.cancelled && outcome.history.len() < cfg.max_epochs;
    let data = varmap.data().lock().expect("varmap lock");
    for (name, tensor) in &best {
        data[name].set(tensor)?;
    }
    Ok(outcome)
}

#[cfg(test)]
mod tests;
