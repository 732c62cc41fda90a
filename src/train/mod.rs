//! Training (paper §"Pretraining and Deployment Regimes" and the Appendix tables): Adam with the
//! transformer warmup–decay schedule, teacher forcing, early stopping on validation NLL with a
//! patience, selection of the lowest-validation-NLL weights, fine-tuning with the fine-tune
//! table, resumable runs; then the regimes and the composition sweep ([`regimes`]).
//!
//! Which validation NLL selects is [`TrainConfig::selection`]: the teacher-forced NLL of the
//! 2-s validation windows (the `cpu` and `paper` budgets, the registry's fine-tune job, the
//! `tiny` tests), or the paper's NLL — "calculated by feeding the sampled state and averaging
//! over the N samples and the prediction horizon" — of rollouts on validation scenarios at the
//! longest evaluated horizon ([`Selection::RolloutNll`], `experiment --select-on-rollout`),
//! scored by the code the evaluation uses ([`RolloutValidation`]). The rollout criterion
//! favours blurrier weights, whose sampled states stray less far from the truth's likelihood,
//! over the sharper later epochs that roll out with lower minADE. Both NLLs are recorded every
//! epoch when rollout scenarios are given.
//!
//! * [`crate::dataset`]: sites, partitions and tokenized windows (the room below this one);
//! * [`adam`]: Adam with saveable moments;
//! * [`clean_future`]: windows whose targets follow a simulated site's clean track;
//! * [`regimes`]: Local, Pooled, Zero-Shot, Fine-Tuned, the matched scratch control and the
//!   fixed-budget site mixtures.
//!
//! A run is deterministic for its seed: each epoch's window order and dropout masks come from
//! generators seeded by (seed, epoch), so a resumed run repeats the uninterrupted one.

pub mod adam;
pub mod clean_future;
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

use crate::dataset::{self, TokenWindow};
use adam::Adam;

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
    /// Seed of the window order and dropout (and of the selection's scenarios and rollouts).
    pub seed: u64,
    /// What selects the kept weights and drives early stopping (absent in older records:
    /// teacher-forced).
    #[serde(default)]
    pub selection: Selection,
}

/// The validation criterion of checkpoint selection and early stopping; lower is better.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "criterion")]
pub enum Selection {
    /// Teacher-forced NLL of the validation windows (the training objective's 2-s futures).
    #[default]
    TeacherForcedNll,
    /// The paper's rollout NLL (sampled state fed back, averaged over the samples and the
    /// horizon) on `scenarios_per_site` validation scenarios per validation site (equal counts
    /// per site) at `rollout_nll_at_horizon_steps`, as [`crate::eval::validation_metrics`]
    /// scores it.
    RolloutNll {
        /// Rolled-out steps (100: the 10-s horizon).
        rollout_nll_at_horizon_steps: usize,
        /// Validation scenarios per site.
        scenarios_per_site: usize,
    },
}

impl Selection {
    /// The rollout criterion at `horizon_steps` over `scenarios_per_site` scenarios per site.
    pub fn rollout(horizon_steps: usize, scenarios_per_site: usize) -> Self {
        Selection::RolloutNll { rollout_nll_at_horizon_steps: horizon_steps, scenarios_per_site }
    }

    /// A short name for logs and reports.
    pub fn label(&self) -> String {
        match self {
            Selection::TeacherForcedNll => "teacher-forced NLL".into(),
            Selection::RolloutNll { rollout_nll_at_horizon_steps: h, scenarios_per_site: n } => {
                format!("rollout NLL @ {h} steps, {n}/site")
            }
        }
    }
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
            selection: Selection::TeacherForcedNll,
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
    /// Teacher-forced validation NLL after the epoch, nats.
    pub val_nll: f64,
    /// The rollout validation metrics after the epoch (rollout selection only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_rollout: Option<RolloutScore>,
    /// The selection criterion's value after the epoch (older records: none, read as `val_nll`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection_value: Option<f64>,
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
    /// Their teacher-forced validation NLL.
    pub best_val_nll: f64,
    /// Teacher-forced validation NLL of the initial weights.
    pub initial_val_nll: f64,
    /// The criterion that selected (older records: teacher-forced).
    #[serde(default)]
    pub selection: Selection,
    /// The criterion's value of the selected weights (older records: none, read as
    /// `best_val_nll`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_selection_value: Option<f64>,
    /// Rollout validation metrics of the initial weights (rollout selection only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_rollout: Option<RolloutScore>,
    /// Updates applied.
    pub steps: usize,
    /// Whether patience ran out before `max_epochs`.
    pub stopped_early: bool,
    /// Whether the observer cancelled the run.
    pub cancelled: bool,
}

impl FitOutcome {
    /// The selection criterion's value of the kept weights.
    pub fn best_selection(&self) -> f64 {
        self.best_selection_value.unwrap_or(self.best_val_nll)
    }

    /// The rollout metrics of the kept weights (rollout selection only).
    pub fn best_rollout(&self) -> Option<&RolloutScore> {
        match self.best_epoch {
            0 => self.initial_rollout.as_ref(),
            e => self.history.get(e - 1).and_then(|h| h.val_rollout.as_ref()),
        }
    }
}

impl EpochLog {
    /// The selection criterion's value after this epoch.
    pub fn selection(&self) -> f64 {
        self.selection_value.unwrap_or(self.val_nll)
    }
}

/// Rollout validation metrics of one set of weights: the paper's metrics over the validation
/// scenarios of every validation site together (equal counts per site).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RolloutScore {
    /// Rolled-out steps.
    pub horizon_steps: usize,
    /// Scenarios scored (all sites).
    pub scenarios: usize,
    /// Rollout NLL, nats.
    pub nll: f64,
    /// minADE over the samples, metres.
    pub min_ade_m: f64,
    /// minFDE over the samples, metres.
    pub min_fde_m: f64,
}

/// The fixed validation scenarios a rollout criterion scores on: per validation site, the first
/// scenarios of its validation split at the horizon (the prefix of the set the experiment's
/// routing evidence uses), truncated to the smallest site's count, each site with the rollout
/// seed the evaluation gives it, so every epoch is scored on the same scenarios and samples.
pub struct RolloutValidation<'a> {
    /// Per site: the scenarios and the rollout seed.
    pub sets: Vec<(crate::eval::ScenarioSet<'a>, u64)>,
    /// Rolled-out steps.
    pub horizon_steps: usize,
}

impl<'a> RolloutValidation<'a> {
    /// Draws `scenarios_per_site` validation scenarios at `horizon_steps` for each of `sites`
    /// under `seed`.
    pub fn draw(sites: &[&'a dataset::SiteData], horizon_steps: usize, scenarios_per_site: usize, seed: u64) -> Self {
        use crate::data::partition::Split;
        let mut sets: Vec<_> = sites
            .iter()
            .map(|s| {
                let set = crate::eval::ScenarioSet::draw(s, Split::Validation, horizon_steps, scenarios_per_site, seed);
                (set, crate::eval::rollout_seed(seed, &s.site_id, horizon_steps))
            })
            .collect();
        let n = sets.iter().map(|(s, _)| s.windows.len()).min().unwrap_or(0);
        for (set, _) in &mut sets {
            set.windows.truncate(n);
            set.scenes.truncate(n);
        }
        RolloutValidation { sets, horizon_steps }
    }

    /// The scenarios `selection` scores on at `sites` (none for teacher-forced selection).
    pub fn for_selection(selection: Selection, sites: &[&'a dataset::SiteData], seed: u64) -> Option<Self> {
        match selection {
            Selection::TeacherForcedNll => None,
            Selection::RolloutNll { rollout_nll_at_horizon_steps: h, scenarios_per_site: n } => Some(Self::draw(sites, h, n, seed)),
        }
    }

    /// Scenarios per site.
    pub fn scenarios_per_site(&self) -> usize {
        self.sets.first().map_or(0, |(s, _)| s.windows.len())
    }

    /// The metrics of `model` over every site's scenarios.
    pub fn score(&self, model: &PhaseShift) -> candle_core::Result<RolloutScore> {
        let mut results = Vec::new();
        for (set, seed) in &self.sets {
            results.extend(crate::eval::evaluate_model(model, set, crate::eval::SAMPLES, *seed, crate::eval::VALIDATION_CHUNK)?);
        }
        let cell = crate::eval::summarize(&results, None, 0);
        Ok(RolloutScore {
            horizon_steps: self.horizon_steps,
            scenarios: cell.scenarios,
            nll: cell.nll.unwrap_or(f64::NAN),
            min_ade_m: cell.min_ade,
            min_fde_m: cell.min_fde,
        })
    }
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
    crate::util::atomic::replace_via_path(path, |tmp| Ok(varmap.save(tmp)?))
}

/// Trains `model` (whose weights are `varmap`) on `train`, selecting by teacher-forced NLL on
/// `validation`; on return `varmap` holds the selected weights. `cfg.selection` must be
/// [`Selection::TeacherForcedNll`]: a rollout criterion needs its scenarios, see
/// [`fit_selecting`].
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
    fit_selecting(model, varmap, train, validation, None, cfg, run_dir, resume, observer)
}

/// [`fit`] with the rollout validation scenarios `rollout`: required when `cfg.selection` is
/// [`Selection::RolloutNll`] (and then drawn at its horizon and count, see
/// [`RolloutValidation::for_selection`]); given with teacher-forced selection, the rollout
/// metrics are recorded each epoch but do not select. The initial weights are scored too
/// (epoch 0), so a run that only degrades the criterion keeps them.
#[allow(clippy::too_many_arguments)]
pub fn fit_selecting(
    model: &PhaseShift,
    varmap: &VarMap,
    train: &[&TokenWindow],
    validation: &[&TokenWindow],
    rollout: Option<&RolloutValidation<'_>>,
    cfg: &TrainConfig,
    run_dir: Option<&Path>,
    resume: bool,
    observer: &mut dyn FnMut(&Progress) -> bool,
) -> anyhow::Result<FitOutcome> {
    if train.is_empty() || validation.is_empty() {
        anyhow::bail!("training needs windows: {} train, {} validation", train.len(), validation.len());
    }
    if let Selection::RolloutNll { rollout_nll_at_horizon_steps: h, scenarios_per_site: n } = cfg.selection {
        let Some(r) = rollout else {
            anyhow::bail!("selection by {} needs validation scenarios", cfg.selection.label());
        };
        if r.horizon_steps != h || r.scenarios_per_site() == 0 || r.scenarios_per_site() > n {
            anyhow::bail!(
                "selection by {}: {} scenarios per site at {} steps given",
                cfg.selection.label(),
                r.scenarios_per_site(),
                r.horizon_steps
            );
        }
    }
    let eval_batch = 256;
    // Teacher-forced NLL, rollout metrics (when scenarios are given) and the criterion's value.
    let score = |model: &PhaseShift| -> anyhow::Result<(f64, Option<RolloutScore>, f64)> {
        let nll = mean_nll(model, validation, eval_batch)?;
        let rolled = rollout.map(|r| r.score(model)).transpose()?;
        let value = match (cfg.selection, &rolled) {
            (Selection::RolloutNll { .. }, Some(r)) => r.nll,
            _ => nll,
        };
        Ok((nll, rolled, value))
    };
    let files = run_dir.map(RunFiles::new);
    let mut adam = Adam::new(varmap)?;
    let mut outcome = None;
    if let (Some(f), true) = (&files, resume)
        && f.state.exists()
    {
        let state: FitOutcome =
            serde_json::from_slice(&std::fs::read(&f.state)?).with_context(|| format!("reading {}", f.state.display()))?;
        if state.selection != cfg.selection {
            anyhow::bail!(
                "{} was selected by {}, not {}: resume it with the same criterion",
                f.state.display(),
                state.selection.label(),
                cfg.selection.label()
            );
        }
        let mut vm = varmap.clone();
        vm.load(&f.weights)?;
        adam.load(&f.adam, state.steps)?;
        tracing::info!(epoch = state.history.len(), "resuming run");
        outcome = Some(state);
    }
    let mut outcome = match outcome {
        Some(o) => o,
        None => {
            let (initial, initial_rollout, value) = score(model)?;
            tracing::info!(val_nll = initial, selection = value, rollout = ?initial_rollout, "initial weights scored");
            FitOutcome {
                history: Vec::new(),
                best_epoch: 0,
                best_val_nll: initial,
                initial_val_nll: initial,
                selection: cfg.selection,
                best_selection_value: Some(value),
                initial_rollout,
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
    bar.set_style(ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").unwrap_or_else(|_| ProgressStyle::default_bar()));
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
        let (val_nll, val_rollout, value) = score(model)?;
        outcome.history.push(EpochLog {
            epoch,
            train_nll: loss_sum / updates.max(1) as f64,
            val_nll,
            val_rollout: val_rollout.clone(),
            selection_value: Some(value),
            learning_rate: lr,
            windows_per_s: train.len() as f64 / seconds.max(1e-9),
        });
        if value < outcome.best_selection() {
            outcome.best_val_nll = val_nll;
            outcome.best_selection_value = Some(value);
            outcome.best_epoch = epoch;
            best = snapshot(varmap)?;
            since_best = 0;
            if let Some(f) = &files {
                save_varmap(varmap, &f.best)?;
            }
        } else {
            since_best += 1;
        }
        tracing::info!(epoch, val_nll, selection = value, rollout = ?val_rollout, best_epoch = outcome.best_epoch, "epoch done");
        if let Some(f) = &files {
            save_varmap(varmap, &f.weights)?;
            adam.save(&f.adam)?;
            crate::util::atomic::replace_bytes(&f.state, &serde_json::to_vec_pretty(&outcome)?)?;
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
