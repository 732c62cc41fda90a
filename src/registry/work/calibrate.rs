//! `calibrate_idm`: the per-site Bayesian IDM calibration ([`crate::baselines::calibrate`]) on
//! the training part of the site's registered recording; the posterior means and diagnostics
//! are the job's result and the site's stored IDM parameters. The sampler reports no progress
//! of its own: the job reports its start and end, and honours cancellation before sampling.

use serde::Deserialize;
use utoipa::ToSchema;

use super::{Stop, Work, params, site_with_tracks, split};
use crate::baselines::calibrate::{CalibrationConfig, calibrate};
use crate::data::partition::{Split, partition};
use crate::registry::jobs::{JobContext, JobRecord};

/// Parameters of `calibrate_idm`; omitted sizes take the calibrator's defaults.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrateParams {
    /// The site (ready, registered with tracks).
    pub site_id: String,
    /// Seed of the window subsample and the chains.
    #[serde(default)]
    pub seed: Option<u64>,
    /// Training windows simulated.
    #[serde(default)]
    #[schema(minimum = 1, maximum = 1000)]
    pub windows: Option<usize>,
    /// Adaptation iterations per chain.
    #[serde(default)]
    #[schema(minimum = 100, maximum = 20000)]
    pub warmup_iterations: Option<usize>,
    /// Kept iterations per chain.
    #[serde(default)]
    #[schema(minimum = 10, maximum = 20000)]
    pub sample_iterations: Option<usize>,
}

impl CalibrateParams {
    /// The calibrator's configuration: its defaults overridden by the given sizes.
    pub fn config(&self) -> CalibrationConfig {
        let d = CalibrationConfig::default();
        CalibrationConfig {
            seed: self.seed.unwrap_or(d.seed),
            windows: self.windows.unwrap_or(d.windows),
            warmup_iterations: self.warmup_iterations.unwrap_or(d.warmup_iterations),
            sample_iterations: self.sample_iterations.unwrap_or(d.sample_iterations),
            ..d
        }
    }
}

/// Runs a `calibrate_idm` job.
pub(super) async fn run(work: &Work, job: &JobRecord, ctx: JobContext) -> Result<serde_json::Value, Stop> {
    let p: CalibrateParams = params(job)?;
    p.validate().map_err(|e| e.to_string())?;
    let (geometry, recording) = site_with_tracks(&work.registry, &p.site_id).await?;
    ctx.set_progress(0.05);
    ctx.check()?;
    let config = p.config();
    let calibration = tokio::task::spawn_blocking(move || {
        let parts = partition(&recording, &split::SERVICE_SPLIT);
        calibrate(&parts.get(Split::Train).recording, &geometry, &config).map_err(|e| e.to_string())
    })
    .await
    .map_err(|e| format!("calibration panicked: {e}"))??;
    ctx.set_progress(0.95);
    ctx.check()?;
    let summary = work.registry.put_idm_calibration(&calibration, &job.id).await.map_err(|e| e.to_string())?;
    Ok(serde_json::json!({ "site_id": p.site_id, "idm": summary, "calibration": calibration }))
}
