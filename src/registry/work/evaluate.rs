//! `evaluate`: scores checkpoints on a site's validation interval at each horizon with the
//! paper's metrics ([`validation_metrics`]; the physics candidates with
//! [`physics_validation_metrics`] on the same scenarios), stores one evaluation per (checkpoint,
//! horizon) and re-routes the site.

use serde::Deserialize;
use utoipa::ToSchema;

use super::{Stop, Work, params, site_with_tracks, split};
use crate::data::partition::Split;
use crate::eval::{ScenarioSet, physics_validation_metrics, validation_metrics};
use crate::registry::jobs::{JobContext, JobRecord};
use crate::registry::{Evaluation, Regime, now_unix_s, physics, routing};

/// Parameters of `evaluate`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EvaluateParams {
    /// The site whose registered tracks are scored (their validation interval).
    pub site_id: String,
    /// Checkpoints to evaluate; empty: the site's routing candidates.
    #[serde(default)]
    pub checkpoint_ids: Vec<String>,
    /// Horizons, steps (1–100); empty: the routing policy's.
    #[serde(default)]
    #[schema(inline, value_type = Vec<HorizonSteps>)]
    pub horizons_steps: Vec<u32>,
    /// Most validation scenarios per horizon, 1–1000 (default 64).
    // The default is `split::DEFAULT_SCENARIOS`.
    #[serde(default = "default_max_windows")]
    #[schema(minimum = 1, maximum = 1000)]
    pub max_windows: usize,
}

/// A horizon to evaluate, steps (1–100).
// The item schema of `horizons_steps` in the OpenAPI document.
#[derive(ToSchema)]
#[schema(minimum = 1, maximum = 100)]
#[allow(dead_code)]
struct HorizonSteps(u32);

fn default_max_windows() -> usize {
    split::DEFAULT_SCENARIOS
}

/// Runs an `evaluate` job.
pub(super) async fn run(work: &Work, job: &JobRecord, ctx: JobContext) -> Result<serde_json::Value, Stop> {
    let p: EvaluateParams = params(job)?;
    p.validate().map_err(|e| e.to_string())?;
    let registry = &work.registry;
    let (geometry, recording) = site_with_tracks(registry, &p.site_id).await?;
    let all = registry.checkpoints().await.map_err(|e| e.to_string())?;
    let calibration = registry.idm_calibration(&p.site_id).await.map_err(|e| e.to_string())?;
    let idm = calibration.as_ref().is_some_and(|c| !c.posterior_draws.is_empty());
    let checkpoints: Vec<_> = if p.checkpoint_ids.is_empty() {
        let decision = routing::decide(&p.site_id, 20, &all, &[], idm, &work.policy, 0);
        let ids: Vec<String> = decision.map(|d| d.candidates.into_iter().map(|c| c.checkpoint_id).collect()).unwrap_or_default();
        all.into_iter().filter(|c| ids.contains(&c.id)).collect()
    } else {
        p.checkpoint_ids
            .iter()
            .map(|id| all.iter().find(|c| &c.id == id).cloned().ok_or_else(|| format!("no checkpoint {id}")))
            .collect::<Result<_, _>>()?
    };
    let horizons: Vec<u32> = if p.horizons_steps.is_empty() { work.policy.horizons_steps.clone() } else { p.horizons_steps.clone() };
    // A learned checkpoint's weights, or None for a physics candidate (checked to have a sampler here).
    let mut bases = Vec::with_capacity(checkpoints.len());
    for c in &checkpoints {
        if c.regime == Regime::Physics {
            physics::sampler(&c.id, calibration.as_ref())?;
            bases.push(None);
        } else {
            bases.push(Some(registry.checkpoint_files(c).await.map_err(|e| format!("checkpoint {}: {e}", c.id))?));
        }
    }
    let ids: Vec<String> = checkpoints.iter().map(|c| c.id.clone()).collect();
    let (max_windows, horizons2, ctx2) = (p.max_windows, horizons.clone(), ctx.clone());
    // One blocking pass: each horizon's scenarios are drawn once and every checkpoint scored on them.
    let scores = tokio::task::spawn_blocking(move || -> Result<Vec<(usize, u32, Option<_>)>, Stop> {
        let site = split::service_site(&recording, geometry);
        let sets: Vec<ScenarioSet> =
            horizons2.iter().map(|&h| ScenarioSet::draw(&site, Split::Validation, h as usize, max_windows, split::SCENARIO_SEED)).collect();
        let total = (bases.len() * sets.len()).max(1);
        let mut out = Vec::new();
        for (ci, base) in bases.iter().enumerate() {
            let model = match base {
                Some(base) => Some(crate::checkpoint::load_for_serving(base).map_err(|e| format!("loading the checkpoint: {e}"))?),
                None => None,
            };
            for (hi, (set, &h)) in sets.iter().zip(&horizons2).enumerate() {
                ctx2.check()?;
                let score = match &model {
                    Some(model) => validation_metrics(model, set, split::SCENARIO_SEED).map_err(|e| e.to_string())?,
                    None => physics_validation_metrics(physics::sampler(&ids[ci], calibration.as_ref())?, set, split::SCENARIO_SEED),
                };
                out.push((ci, h, score));
                ctx2.set_progress((ci * sets.len() + hi + 1) as f64 / total as f64 * 0.95);
            }
        }
        Ok(out)
    })
    .await
    .map_err(|e| format!("evaluation panicked: {e}"))??;
    let mut stored = Vec::new();
    for (ci, h, score) in scores {
        let Some((metrics, windows)) = score else { continue };
        let evaluation = Evaluation {
            checkpoint_id: checkpoints[ci].id.clone(),
            site_id: p.site_id.clone(),
            horizon_steps: h,
            metrics,
            windows: windows as u64,
            source: "evaluate_job".into(),
            evaluated_unix_s: now_unix_s(),
        };
        registry.put_evaluation(&evaluation).await.map_err(|e| e.to_string())?;
        stored.push(evaluation);
    }
    ctx.check()?;
    let decisions = registry.reroute(&p.site_id, &work.policy).await.map_err(|e| e.to_string())?;
    Ok(serde_json::json!({ "site_id": p.site_id, "evaluations": stored, "routing": decisions }))
}
