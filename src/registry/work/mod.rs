//! What each job kind does: plain async functions over the registry and the library, run by the
//! [`JobRunner`](super::jobs::JobRunner)'s workers. Heavy computation goes to blocking threads.
//!
//! * here: `induce_geometry` and `reroute`;
//! * [`evaluate`]: checkpoints × horizons on a site's validation interval → stored evaluations;
//! * [`fine_tune`]: a specialist trained with [`crate::train::fit`], resumable after a crash;
//! * [`calibrate`]: the site's Bayesian IDM calibration, stored in the registry;
//! * [`mirror`]: a fine-tune's run copied to the object store, for a replica taking it over;
//! * [`split`]: the chronological train/validation split they share;
//! * [`validate`]: the parameter rules checked at submission and again before a job runs.

pub mod calibrate;
pub mod evaluate;
pub mod fine_tune;
pub mod mirror;
pub mod split;
pub mod validate;

use std::sync::Arc;

use serde::Deserialize;
use utoipa::ToSchema;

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
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SiteParams {
    /// The site.
    pub site_id: String,
}

pub use calibrate::CalibrateParams;
pub use evaluate::EvaluateParams;
pub use fine_tune::FineTuneParams;
pub use validate::JobParams;

/// The job body dispatching on kind.
pub fn body(work: Arc<Work>) -> JobBody {
    Arc::new(move |job: JobRecord, ctx: JobContext| {
        let work = work.clone();
        Box::pin(async move {
            let result = match job.kind {
                JobKind::InduceGeometry => induce_geometry(&work, &job, ctx).await,
                JobKind::Reroute => reroute(&work, &job).await,
                JobKind::Evaluate => evaluate::run(&work, &job, ctx).await,
                JobKind::FineTune => fine_tune::run(&work, &job, ctx).await,
                JobKind::CalibrateIdm => calibrate::run(&work, &job, ctx).await,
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
pub(crate) enum Stop {
    /// A client cancelled it.
    Cancelled,
    /// It failed, with the reason.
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

pub(crate) fn params<T: serde::de::DeserializeOwned>(job: &JobRecord) -> Result<T, String> {
    serde_json::from_value(job.params.clone()).map_err(|e| format!("params: {e}"))
}

async fn induce_geometry(work: &Work, job: &JobRecord, ctx: JobContext) -> Result<serde_json::Value, Stop> {
    let p: SiteParams = params(job)?;
    let registry = &work.registry;
    let site =
        registry.site(&p.site_id).await.map_err(|e| e.to_string())?.ok_or_else(|| format!("site {} is not registered", p.site_id))?;
    if site.status == SiteStatus::Ready && site.geometry.is_some() {
        return Ok(serde_json::json!({ "site_id": p.site_id, "already_ready": true }));
    }
    let recording =
        registry.site_recording(&site).await.map_err(|e| e.to_string())?.ok_or_else(|| "the site has no stored tracks".to_string())?;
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

/// Site `id`'s geometry and registered recording, or why a job cannot use them.
async fn site_with_tracks(registry: &Registry, id: &str) -> Result<(SiteGeometry, crate::data::Recording), Stop> {
    let site = registry.site(id).await.map_err(|e| e.to_string())?.ok_or_else(|| format!("site {id} is not registered"))?;
    let geometry = site.geometry.clone().ok_or_else(|| format!("site {id} has no geometry yet"))?;
    let recording =
        registry.site_recording(&site).await.map_err(|e| e.to_string())?.ok_or_else(|| format!("site {id} has no stored tracks"))?;
    Ok((geometry, recording))
}
