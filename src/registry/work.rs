//! What each job kind does: plain async functions over the registry and the library, run by the
//! [`JobRunner`](super::jobs::JobRunner)'s workers. Heavy computation goes to blocking threads.

use std::sync::Arc;

use serde::Deserialize;

use super::jobs::{JobBody, JobContext, JobKind, JobOutcome, JobRecord};
use super::{Registry, RoutingPolicy, SiteStatus};
use crate::geometry::{InduceConfig, SiteGeometry};

/// Shared by every job.
#[derive(Debug, Clone)]
pub struct Work {
    /// The registry.
    pub registry: Registry,
    /// The routing policy for re-routing.
    pub policy: RoutingPolicy,
}

/// Parameters of `induce_geometry` and `reroute`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SiteParams {
    /// The site.
    pub site_id: String,
}

/// Parameters of `evaluate`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvaluateParams {
    /// The site whose registered tracks are scored.
    pub site_id: String,
    /// Checkpoints to evaluate; empty: the site's routing candidates.
    #[serde(default)]
    pub checkpoint_ids: Vec<String>,
    /// Horizons, steps (1–100); empty: the routing policy's.
    #[serde(default)]
    pub horizons_steps: Vec<u32>,
    /// Most windows per horizon (default 64).
    #[serde(default = "default_max_windows")]
    pub max_windows: usize,
}

fn default_max_windows() -> usize {
    64
}

/// Parameters of `fine_tune`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FineTuneParams {
    /// The site to specialise for (ready, registered with tracks).
    pub site_id: String,
    /// The backbone to start from; default: the site's newest zero-shot checkpoint, else the
    /// newest pooled one.
    #[serde(default)]
    pub from_checkpoint: Option<String>,
    /// Training windows drawn from the site (default 1000, the paper's budget).
    #[serde(default = "default_windows")]
    pub windows: usize,
    /// AdamW steps of 16 windows (default 200).
    #[serde(default = "default_steps")]
    pub steps: usize,
    /// Learning rate (default 1e-3).
    #[serde(default = "default_lr")]
    pub learning_rate: f64,
}

fn default_windows() -> usize {
    1000
}
fn default_steps() -> usize {
    200
}
fn default_lr() -> f64 {
    1e-3
}

/// The kinds this build can run; the others are refused at submission.
pub fn supported(kind: JobKind) -> bool {
    matches!(kind, JobKind::InduceGeometry | JobKind::Reroute | JobKind::Evaluate | JobKind::FineTune)
}

/// The job body dispatching on kind.
pub fn body(work: Arc<Work>) -> JobBody {
    Arc::new(move |job: JobRecord, ctx: JobContext| {
        let work = work.clone();
        Box::pin(async move {
            let result = match job.kind {
                JobKind::InduceGeometry => induce_geometry(&work, &job, ctx).await,
                JobKind::Reroute => reroute(&work, &job).await,
                JobKind::Evaluate => evaluate(&work, &job, ctx).await,
                JobKind::FineTune => fine_tune(&work, &job, ctx).await,
                other => Err(Stop::Failed(format!("job kind {} is not available in this build", other.as_str()))),
            };
            match result {
                Ok(v) => JobOutcome::Done(v),
                Err(Stop::Cancelled) => JobOutcome::Cancelled,
                Err(Stop::Failed(e)) => JobOutcome::Failed(e),
            }
        })
    })
}

/// Why a job body stopped early.
enum Stop {
    Cancelled,
    Failed(String),
}

impl From<String> for Stop {
    fn from(e: String) -> Self {
        Stop::Failed(e)
    }
}

impl From<super::jobs::Cancelled> for Stop {
    fn from(_: super::jobs::Cancelled) -> Self {
        Stop::Cancelled
    }
}

fn params<T: serde::de::DeserializeOwned>(job: &JobRecord) -> Result<T, String> {
    serde_json::from_value(job.params.clone()).map_err(|e| format!("params: {e}"))
}

async fn induce_geometry(work: &Work, job: &JobRecord, ctx: JobContext) -> Result<serde_json::Value, Stop> {
    let p: SiteParams = params(job)?;
    let registry = &work.registry;
    let site = registry.site(&p.site_id).await.map_err(|e| e.to_string())?.ok_or_else(|| format!("site {} is not registered", p.site_id))?;
    if site.status == SiteStatus::Ready && site.geometry.is_some() {
        return Ok(serde_json::json!({ "site_id": p.site_id, "already_ready": true }));
    }
    let recording = registry.site_recording(&site).map_err(|e| e.to_string())?.ok_or_else(|| "the site has no stored tracks".to_string())?;
    ctx.set_progress(0.1);
    ctx.check()?;
    let geometry = tokio::task::spawn_blocking(move || -> Result<SiteGeometry, String> {
        let mut g = crate::geometry::induce(&recording, &InduceConfig::default());
        g.site_id = recording.site_id.clone();
        g.signal_mapping = recording.signal_mapping.clone();
        g.validate().map_err(|e| format!("the induced geometry is unusable: {e}"))?;
        Ok(g)
    })
    .await
    .map_err(|e| format!("induction panicked: {e}"))?;
    let geometry = match geometry {
        Ok(g) => g,
        Err(e) => {
            registry.fail_site(&p.site_id, &e).await.map_err(|e| e.to_string())?;
            return Err(e.into());
        }
    };
    ctx.set_progress(0.8);
    ctx.check()?;
    registry.put_site_geometry(&geometry, "induced").await.map_err(|e| e.to_string())?;
    let decisions = registry.reroute(&p.site_id, &work.policy).await.map_err(|e| e.to_string())?;
    Ok(serde_json::json!({
        "site_id": p.site_id,
        "movements": geometry.movements.len(),
        "stop_lines": geometry.stop_lines.len(),
        "routing": decisions,
    }))
}

async fn reroute(work: &Work, job: &JobRecord) -> Result<serde_json::Value, Stop> {
    let p: SiteParams = params(job)?;
    if work.registry.site(&p.site_id).await.map_err(|e| e.to_string())?.is_none() {
        return Err(format!("site {} is not registered", p.site_id).into());
    }
    let decisions = work.registry.reroute(&p.site_id, &work.policy).await.map_err(|e| e.to_string())?;
    Ok(serde_json::json!({ "site_id": p.site_id, "routing": decisions }))
}

async fn evaluate(work: &Work, job: &JobRecord, ctx: JobContext) -> Result<serde_json::Value, Stop> {
    let p: EvaluateParams = params(job)?;
    let registry = &work.registry;
    let site = registry.site(&p.site_id).await.map_err(|e| e.to_string())?.ok_or_else(|| format!("site {} is not registered", p.site_id))?;
    let geometry = site.geometry.clone().ok_or_else(|| format!("site {} has no geometry yet", p.site_id))?;
    let recording = registry.site_recording(&site).map_err(|e| e.to_string())?.ok_or_else(|| "the site has no stored tracks to evaluate on".to_string())?;
    let all = registry.checkpoints().await.map_err(|e| e.to_string())?;
    let checkpoints: Vec<_> = if p.checkpoint_ids.is_empty() {
        let decision = super::routing::decide(&p.site_id, 20, &all, &[], &work.policy, 0);
        let ids: Vec<String> = decision.map(|d| d.candidates.into_iter().map(|c| c.checkpoint_id).collect()).unwrap_or_default();
        all.into_iter().filter(|c| ids.contains(&c.id)).collect()
    } else {
        p.checkpoint_ids.iter().map(|id| all.iter().find(|c| &c.id == id).cloned().ok_or_else(|| format!("no checkpoint {id}"))).collect::<Result<_, _>>()?
    };
    let horizons: Vec<u32> = if p.horizons_steps.is_empty() { work.policy.horizons_steps.clone() } else { p.horizons_steps.clone() };
    let map = std::sync::Arc::new(crate::harmonize::map::SceneMap::from_geometry(&geometry, crate::harmonize::HarmonizeConfig::default().map_radius_m));
    let recording = std::sync::Arc::new(recording);
    let total = (checkpoints.len() * horizons.len()).max(1);
    let mut stored = Vec::new();
    for (ci, checkpoint) in checkpoints.iter().enumerate() {
        let (base, map, recording, horizons, ctx2) = (registry.checkpoint_base(checkpoint), map.clone(), recording.clone(), horizons.clone(), ctx.clone());
        let max_windows = p.max_windows;
        let scores = tokio::task::spawn_blocking(move || -> Result<Vec<(u32, Option<(f64, usize)>)>, Stop> {
            let model = crate::predict::load_model(&base).map_err(|e| format!("loading the checkpoint: {e}"))?;
            let mut out = Vec::new();
            for (hi, &h) in horizons.iter().enumerate() {
                ctx2.check()?;
                let score = crate::predict::validation_nll(&model, &recording, &map, h as usize, max_windows).map_err(|e| e.to_string())?;
                out.push((h, score));
                ctx2.set_progress((ci * horizons.len() + hi + 1) as f64 / total as f64 * 0.95);
            }
            Ok(out)
        })
        .await
        .map_err(|e| format!("evaluation panicked: {e}"))??;
        for (h, score) in scores {
            let Some((nll, windows)) = score else { continue };
            let evaluation = super::Evaluation {
                checkpoint_id: checkpoint.id.clone(),
                site_id: p.site_id.clone(),
                horizon_steps: h,
                metrics: [("nll".to_string(), nll)].into(),
                windows: windows as u64,
                source: "evaluate_job".into(),
                evaluated_unix_s: super::now_unix_s(),
            };
            registry.put_evaluation(&evaluation).await.map_err(|e| e.to_string())?;
            stored.push(evaluation);
        }
    }
    ctx.check()?;
    let decisions = registry.reroute(&p.site_id, &work.policy).await.map_err(|e| e.to_string())?;
    Ok(serde_json::json!({ "site_id": p.site_id, "evaluations": stored, "routing": decisions }))
}

/// A minimal fine-tuning loop (AdamW over [`PhaseShift::loss`](crate::model::PhaseShift::loss)
/// on balanced site windows) standing in until `train` lands on main; its validation figures
/// are on the site's registered tracks, not a held-out split, and the result says so.
async fn fine_tune(work: &Work, job: &JobRecord, ctx: JobContext) -> Result<serde_json::Value, Stop> {
    use candle_nn::Optimizer;
    let p: FineTuneParams = params(job)?;
    let registry = &work.registry;
    let site = registry.site(&p.site_id).await.map_err(|e| e.to_string())?.ok_or_else(|| format!("site {} is not registered", p.site_id))?;
    let geometry = site.geometry.clone().ok_or_else(|| format!("site {} has no geometry yet", p.site_id))?;
    let recording = registry.site_recording(&site).map_err(|e| e.to_string())?.ok_or_else(|| "the site has no stored tracks".to_string())?;
    let all = registry.checkpoints().await.map_err(|e| e.to_string())?;
    let newest = |regime: super::Regime, target: Option<&str>| {
        all.iter().filter(|c| c.regime == regime && c.target_site.as_deref() == target).max_by_key(|c| (c.created_unix_s, c.id.clone())).cloned()
    };
    let base = match &p.from_checkpoint {
        Some(id) => all.iter().find(|c| &c.id == id).cloned().ok_or_else(|| format!("no checkpoint {id}"))?,
        None => newest(super::Regime::ZeroShot, Some(&p.site_id))
            .or_else(|| newest(super::Regime::Pooled, None))
            .ok_or_else(|| "no zero-shot or pooled checkpoint to fine-tune from".to_string())?,
    };
    let base_path = registry.checkpoint_base(&base);
    let scratch = registry.dir().join("uploads").join(&job.id);
    let (ctx2, site_id, scratch2) = (ctx.clone(), p.site_id.clone(), scratch.clone());
    let p2 = p.clone();
    let trained = tokio::task::spawn_blocking(move || -> Result<(crate::model::CheckpointMeta, usize, f64), Stop> {
        use crate::data::windows::{BalancedPool, TRAIN_FUTURE_STEPS, eligible_windows};
        use crate::harmonize::{HarmonizeConfig, Harmonizer};
        use rand::SeedableRng;
        let (model, varmap, meta) = crate::model::load_checkpoint(&base_path, candle_core::DType::F32, &candle_core::Device::Cpu)
            .map_err(|e| format!("loading {}: {e}", base_path.display()))?;
        let map = crate::harmonize::map::SceneMap::from_geometry(&geometry, HarmonizeConfig::default().map_radius_m);
        let h = Harmonizer::new(&recording, &map, HarmonizeConfig::default());
        let w = model.config.history_steps;
        let pool = BalancedPool::new(&site_id, eligible_windows(&recording, TRAIN_FUTURE_STEPS), 0);
        let mut windows = Vec::new();
        for win in pool.draw(pool.len()).unwrap_or_default() {
            if windows.len() == p2.windows {
                break;
            }
            let Some(first) = (win.anchor as usize + 1).checked_sub(w) else { continue };
            let steps: Option<Vec<_>> = (first..first + w + TRAIN_FUTURE_STEPS).map(|s| h.tokens(win.track as usize, s).zip(h.pose(win.track as usize, s))).collect();
            if let Some(steps) = steps {
                windows.push(steps.into_iter().unzip::<_, _, Vec<_>, Vec<_>>());
            }
        }
        if windows.len() < 16 {
            return Err(format!("only {} training windows at the site (need 16)", windows.len()).into());
        }
        let mut opt = candle_nn::AdamW::new(varmap.all_vars(), candle_nn::ParamsAdamW { lr: p2.learning_rate, weight_decay: 0.0, ..Default::default() })
            .map_err(|e| e.to_string())?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(crate::data::windows::site_seed(&site_id, 1));
        let mut last = f64::NAN;
        for step in 0..p2.steps {
            ctx2.check()?;
            let picked: Vec<crate::model::Window> = (0..16)
                .map(|k| &windows[(step * 16 + k) % windows.len()])
                .map(|(t, q)| crate::model::Window { tokens: t, poses: q, valid: None })
                .collect();
            let batch = crate::model::Batch::new(&picked, &model.config, model.dtype(), model.device()).map_err(|e| e.to_string())?;
            let loss = model.loss(&batch, &mut crate::model::Mode::Train(&mut rng)).map_err(|e| e.to_string())?;
            opt.backward_step(&loss).map_err(|e| e.to_string())?;
            last = loss.to_dtype(candle_core::DType::F64).and_then(|l| l.to_scalar::<f64>()).unwrap_or(f64::NAN);
            ctx2.set_progress((step + 1) as f64 / p2.steps.max(1) as f64 * 0.85);
        }
        let mut val_metrics = serde_json::Map::new();
        for h in crate::data::windows::EVAL_HORIZON_STEPS {
            ctx2.check()?;
            if let Some((nll, _)) = crate::predict::validation_nll(&model, &recording, &map, h, 64).map_err(|e| e.to_string())? {
                val_metrics.insert(h.to_string(), serde_json::json!({ "nll": nll }));
            }
        }
        let mut extra = meta.extra.as_object().cloned().unwrap_or_default();
        extra.insert("regime".into(), "fine_tuned".into());
        extra.insert("target_site".into(), site_id.clone().into());
        extra.insert("window_counts".into(), serde_json::json!({ site_id.clone(): windows.len() }));
        extra.insert("val_metrics".into(), serde_json::Value::Object(val_metrics));
        extra.insert("val_nll".into(), serde_json::Value::Null);
        extra.insert("fine_tuned_from".into(), base_path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default().into());
        extra.insert("validation_note".into(), "validation NLL on the site's registered tracks (no held-out split in this build)".into());
        let new_meta = crate::model::CheckpointMeta::new(&meta.preset, &meta.config, serde_json::Value::Object(extra));
        crate::model::save_checkpoint(&scratch2.join("weights"), &varmap, &new_meta).map_err(|e| e.to_string())?;
        Ok((new_meta, windows.len(), last))
    })
    .await
    .map_err(|e| format!("fine-tuning panicked: {e}"))?;
    let (meta, windows, last_loss) = match trained {
        Ok(t) => t,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&scratch);
            return Err(e);
        }
    };
    let weights = std::fs::read(scratch.join("weights.safetensors")).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(&scratch);
    let id = format!("ft-{}-{}", p.site_id, job.id.rsplit('-').next().unwrap_or("x"));
    let record = registry.add_checkpoint(&id, &weights, &meta).await.map_err(|e| e.to_string())?;
    ctx.set_progress(0.95);
    let decisions = registry.reroute(&p.site_id, &work.policy).await.map_err(|e| e.to_string())?;
    Ok(serde_json::json!({
        "checkpoint_id": record.id, "from_checkpoint": base.id, "windows": windows, "steps": p.steps,
        "last_training_loss": last_loss, "val_metrics": record.val_metrics, "routing": decisions,
    }))
}
