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

/// The kinds this build can run; the others are refused at submission.
pub fn supported(kind: JobKind) -> bool {
    matches!(kind, JobKind::InduceGeometry | JobKind::Reroute | JobKind::Evaluate)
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
