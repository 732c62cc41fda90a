//! `fine_tune`: a site specialist trained by [`crate::train::fit`] with the paper's fine-tune
//! table from a zero-shot (else pooled) backbone, on the first 80 % of the site's registered
//! recording and selected on the last 20 % ([`split`]), registered with its validation metrics
//! at every routing horizon, then the site is re-routed.
//!
//! The training run lives in `jobs/<job id>/` under the data directory (the backbone's id, the
//! run's per-epoch state): after a crash the re-queued job resumes from its last completed epoch
//! with the same windows (their draw is seeded). On a shared (PostgreSQL) registry the run is
//! also mirrored in the object store after every epoch ([`super::mirror`]), so the replica that
//! takes the job over from a dead one resumes it the same way. Cancellation is honoured after
//! every update. The directory and the mirror are removed once the job ends.

use std::path::Path;

use serde::Deserialize;
use utoipa::ToSchema;

use super::mirror::RunMirror;
use super::{Stop, Work, params, site_with_tracks, split};
use crate::checkpoint::{CheckpointMeta, load_checkpoint, save_checkpoint};
use crate::data::partition::Split;
use crate::eval::{ScenarioSet, validation_metrics};
use crate::registry::jobs::{JobContext, JobRecord};
use crate::registry::{Backend, CheckpointRecord, Regime, Registry, SCENARIOS_METRIC, write_file_atomically};
use crate::train::regimes::{Corpus, RunSpec, run_metadata};
use crate::train::{FitOutcome, TrainConfig, fit};

/// Parameters of `fine_tune`; omitted optimisation fields take the paper's fine-tune table
/// ([`TrainConfig::fine_tune`]).
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FineTuneParams {
    /// The site to specialise for (ready, registered with tracks).
    pub site_id: String,
    /// The backbone to start from; default: the site's newest zero-shot checkpoint, else the
    /// newest pooled one.
    #[serde(default)]
    pub from_checkpoint: Option<String>,
    /// Training windows drawn from the site's training interval (default 1,000, the paper's
    /// budget; fewer when the interval has fewer).
    #[serde(default = "default_windows")]
    #[schema(minimum = 16, maximum = 100000)]
    pub windows: usize,
    /// Validation windows that select the epoch (default 200).
    #[serde(default = "default_validation_windows")]
    #[schema(minimum = 1, maximum = 12000)]
    pub validation_windows: usize,
    /// Upper bound on epochs (table: 100).
    #[serde(default)]
    #[schema(minimum = 1, maximum = 1000)]
    pub max_epochs: Option<usize>,
    /// Epochs without a lower validation NLL before stopping (table: 10).
    #[serde(default)]
    #[schema(minimum = 1, maximum = 1000)]
    pub patience_epochs: Option<usize>,
    /// Peak learning rate (table: 1e-5).
    #[serde(default)]
    #[schema(exclusive_minimum = 0.0, maximum = 1.0)]
    pub learning_rate: Option<f64>,
}

fn default_windows() -> usize {
    1000
}
fn default_validation_windows() -> usize {
    200
}

impl FineTuneParams {
    /// The optimisation: the fine-tune table with the given overrides.
    pub fn train_config(&self) -> TrainConfig {
        let table = TrainConfig::fine_tune();
        TrainConfig {
            max_epochs: self.max_epochs.unwrap_or(table.max_epochs),
            patience_epochs: self.patience_epochs.unwrap_or(table.patience_epochs),
            learning_rate: self.learning_rate.unwrap_or(table.learning_rate),
            ..table
        }
    }
}

/// The backbone: the one recorded in `job_dir` by an earlier attempt, else the requested or
/// default one, which is then recorded so that a resumed run keeps its architecture.
async fn backbone(registry: &Registry, p: &FineTuneParams, job_dir: &Path) -> Result<CheckpointRecord, Stop> {
    let recorded = job_dir.join("backbone");
    let wanted = match std::fs::read_to_string(&recorded) {
        Ok(id) => Some(id),
        Err(_) => p.from_checkpoint.clone(),
    };
    let all = registry.checkpoints().await.map_err(|e| e.to_string())?;
    let newest = |regime: Regime, target: Option<&str>| {
        all.iter()
            .filter(|c| c.regime == regime && c.target_site.as_deref() == target)
            .max_by_key(|c| (c.created_unix_s, c.id.clone()))
            .cloned()
    };
    let base = match wanted {
        Some(id) => all.iter().find(|c| c.id == id).cloned().ok_or_else(|| format!("no checkpoint {id}"))?,
        None => newest(Regime::ZeroShot, Some(&p.site_id))
            .or_else(|| newest(Regime::Pooled, None))
            .ok_or_else(|| "no zero-shot or pooled checkpoint to fine-tune from".to_string())?,
    };
    write_file_atomically(&recorded, base.id.as_bytes()).map_err(|e| e.to_string())?;
    Ok(base)
}

/// What the blocking part hands back: the new checkpoint's metadata and weights file, the run.
struct Trained {
    meta: CheckpointMeta,
    weights: std::path::PathBuf,
    outcome: FitOutcome,
    resumed_from_epoch: usize,
    train_windows: usize,
    validation_windows: usize,
}

/// Runs a `fine_tune` job.
pub(super) async fn run(work: &Work, job: &JobRecord, ctx: JobContext) -> Result<serde_json::Value, Stop> {
    let job_dir = work.registry.dir().join("jobs").join(&job.id);
    let shared = work.registry.backend() == Backend::Postgres;
    let mirror = shared.then(|| RunMirror::new(work.registry.blobs().clone(), &job.id, &job_dir));
    let result = tune(work, job, ctx.clone(), &job_dir, mirror.clone()).await;
    let _ = std::fs::remove_dir_all(&job_dir);
    // A replica that lost the job to another leaves the mirror to the new owner.
    if let (Some(mut mirror), false) = (mirror, ctx.lease_lost())
        && let Err(e) = mirror.remove().await
    {
        tracing::warn!(job = %job.id, error = %e, "removing the mirrored run failed");
    }
    result
}

async fn tune(
    work: &Work,
    job: &JobRecord,
    job_ctx: JobContext,
    job_dir: &Path,
    mut mirror: Option<RunMirror>,
) -> Result<serde_json::Value, Stop> {
    let p: FineTuneParams = params(job)?;
    p.validate().map_err(|e| e.to_string())?;
    let registry = &work.registry;
    let (geometry, recording) = site_with_tracks(registry, &p.site_id).await?;
    if let Some(m) = mirror.as_mut()
        && let Some(epoch) = m.restore().await.map_err(|e| format!("restoring the mirrored run: {e}"))?
    {
        tracing::info!(job = %job.id, epoch, "restored the run another replica mirrored");
    }
    let base = backbone(registry, &p, job_dir).await?;
    let base_path = registry.checkpoint_files(&base).await.map_err(|e| format!("checkpoint {}: {e}", base.id))?;
    let (dir, horizons) = (job_dir.to_path_buf(), work.policy.horizons_steps.clone());
    let (p2, base_id, ctx) = (p.clone(), base.id.clone(), job_ctx.clone());
    let runtime = tokio::runtime::Handle::current();
    let trained = tokio::task::spawn_blocking(move || -> Result<Trained, Stop> {
        let (model, varmap, meta) = load_checkpoint(&base_path, candle_core::DType::F32, &candle_core::Device::Cpu)
            .map_err(|e| format!("loading {}: {e}", base_path.display()))?;
        let site = split::service_site(&recording, geometry);
        let cfg = p2.train_config();
        let corpus = Corpus::draw(std::slice::from_ref(&site), std::slice::from_ref(&p2.site_id), p2.windows, p2.validation_windows, cfg.seed, &Default::default())
            .map_err(|e| format!("drawing windows: {e}"))?;
        let windows = &corpus.sites[0];
        let (train, validation): (Vec<_>, Vec<_>) = (windows.train.iter().collect(), windows.validation.iter().collect());
        if train.len() < 16 {
            return Err(format!("only {} training windows in the site's training interval (need 16)", train.len()).into());
        }
        if validation.is_empty() {
            return Err("no validation window in the site's validation interval (its last 20 %)".to_string().into());
        }
        let run_dir = dir.join("run");
        let resumed_from_epoch = std::fs::read(run_dir.join("state.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<FitOutcome>(&b).ok())
            .map_or(0, |o| o.history.len());
        let mut mirrored = resumed_from_epoch;
        let mut observer = |progress: &crate::train::Progress| {
            // The first update of an epoch follows the saved state of the one before it.
            if let Some(m) = mirror.as_mut()
                && progress.epoch > mirrored + 1
            {
                mirrored = progress.epoch - 1;
                if let Err(e) = runtime.block_on(m.save(mirrored)) {
                    tracing::warn!(epoch = mirrored, error = %e, "mirroring the run failed; a takeover would start over");
                }
            }
            ctx.set_progress(progress.step as f64 / progress.max_steps.max(1) as f64 * 0.85);
            ctx.check().is_ok()
        };
        let outcome = fit(&model, &varmap, &train, &validation, &cfg, Some(&run_dir), true, &mut observer).map_err(|e| format!("training: {e}"))?;
        if outcome.cancelled {
            return Err(Stop::Cancelled);
        }
        ctx.set_progress(0.85);
        let mut val_metrics = serde_json::Map::new();
        for (i, &h) in horizons.iter().enumerate() {
            ctx.check()?;
            let set = ScenarioSet::draw(&site, Split::Validation, h as usize, split::DEFAULT_SCENARIOS, split::SCENARIO_SEED);
            if let Some((mut metrics, scenarios)) = validation_metrics(&model, &set, split::SCENARIO_SEED).map_err(|e| e.to_string())? {
                metrics.insert(SCENARIOS_METRIC.into(), scenarios as f64);
                val_metrics.insert(h.to_string(), serde_json::json!(metrics));
            }
            ctx.set_progress(0.85 + 0.1 * (i + 1) as f64 / horizons.len() as f64);
        }
        let spec = RunSpec {
            name: format!("fine_tuned-{}", p2.site_id),
            regime: Regime::FineTuned,
            target_site: Some(p2.site_id.clone()),
            train_counts: [(p2.site_id.clone(), train.len())].into(),
            validation_sites: vec![p2.site_id.clone()],
            init_from: Some(base_id),
            train: cfg,
        };
        let mut extra = run_metadata(&spec, &outcome);
        extra["val_metrics"] = serde_json::Value::Object(val_metrics);
        extra["validation"] = format!("validation windows of the last 20 % of the site's registered recording ({} selecting, up to {} scenarios per horizon scored); training windows from the first 80 %", validation.len(), split::DEFAULT_SCENARIOS).into();
        let new_meta = CheckpointMeta::new(&meta.preset, &meta.config, extra);
        let weights = dir.join("weights");
        save_checkpoint(&weights, &varmap, &new_meta).map_err(|e| e.to_string())?;
        let (train_windows, validation_windows) = (train.len(), validation.len());
        Ok(Trained { meta: new_meta, weights: weights.with_extension("safetensors"), outcome, resumed_from_epoch, train_windows, validation_windows })
    })
    .await
    .map_err(|e| format!("fine-tuning panicked: {e}"))??;
    let id = format!("ft-{}-{}", p.site_id, job.id.rsplit('-').next().unwrap_or("x"));
    // A crash after registration but before the job ended leaves the checkpoint registered.
    let record = match registry.checkpoint(&id).await.map_err(|e| e.to_string())? {
        Some(existing) => existing,
        None => {
            let bytes = std::fs::read(&trained.weights).map_err(|e| format!("{}: {e}", trained.weights.display()))?;
            registry.add_checkpoint(&id, &bytes, &trained.meta).await.map_err(|e| e.to_string())?
        }
    };
    job_ctx.set_progress(0.97);
    let decisions = registry.reroute(&p.site_id, &work.policy).await.map_err(|e| e.to_string())?;
    Ok(serde_json::json!({
        "checkpoint_id": record.id,
        "from_checkpoint": base.id,
        "train_windows": trained.train_windows,
        "validation_windows": trained.validation_windows,
        "resumed_from_epoch": trained.resumed_from_epoch,
        "fit": trained.outcome,
        "val_metrics": record.val_metrics,
        "routing": decisions,
    }))
}
