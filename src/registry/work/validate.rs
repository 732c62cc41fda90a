//! A job's parameters checked by one rule set, when it is submitted (`POST /v1/jobs`, gRPC
//! `SubmitJob`) and again when a worker starts it: ranges, the checkpoints it names, and the
//! state its site must be in.

use super::{CalibrateParams, EvaluateParams, FineTuneParams, SiteParams};
use crate::data::windows::MAX_HORIZON_STEPS;
use crate::registry::admission::Refused;
use crate::registry::{JobKind, Registry, SiteStatus};

/// Checks each `(field, value, lo, hi)` lies in `lo..=hi`.
fn in_ranges(ranges: &[(&str, usize, usize, usize)]) -> Result<(), Refused> {
    match ranges.iter().find(|(_, value, lo, hi)| !(lo..=hi).contains(&value)) {
        Some((field, _, lo, hi)) => Err(Refused::invalid(*field, format!("must be {lo}–{hi}"))),
        None => Ok(()),
    }
}

impl EvaluateParams {
    /// Horizons 1–[`MAX_HORIZON_STEPS`], `max_windows` 1–1000.
    pub fn validate(&self) -> Result<(), Refused> {
        if let Some(i) = self.horizons_steps.iter().position(|&h| h == 0 || h > MAX_HORIZON_STEPS) {
            return Err(Refused::invalid(format!("params.horizons_steps[{i}]"), format!("must be 1–{MAX_HORIZON_STEPS}")));
        }
        in_ranges(&[("params.max_windows", self.max_windows, 1, 1000)])
    }
}

impl FineTuneParams {
    /// Window counts, epochs and patience within their ranges; a learning rate in (0, 1].
    pub fn validate(&self) -> Result<(), Refused> {
        let cfg = self.train_config();
        in_ranges(&[
            ("params.windows", self.windows, 16, 100_000),
            ("params.validation_windows", self.validation_windows, 1, 12_000),
            ("params.max_epochs", cfg.max_epochs, 1, 1000),
            ("params.patience_epochs", cfg.patience_epochs, 1, 1000),
        ])?;
        if !(cfg.learning_rate.is_finite() && cfg.learning_rate > 0.0 && cfg.learning_rate <= 1.0) {
            return Err(Refused::invalid("params.learning_rate", "must be in (0, 1]"));
        }
        Ok(())
    }
}

impl CalibrateParams {
    /// Windows and sampler iterations within their ranges.
    pub fn validate(&self) -> Result<(), Refused> {
        let cfg = self.config();
        in_ranges(&[
            ("params.windows", cfg.windows, 1, 1000),
            ("params.warmup_iterations", cfg.warmup_iterations, 100, 20_000),
            ("params.sample_iterations", cfg.sample_iterations, 10, 20_000),
        ])
    }
}

/// A job's parameters, parsed for its kind.
#[derive(Debug, Clone)]
pub enum JobParams {
    /// `induce_geometry`.
    InduceGeometry(SiteParams),
    /// `reroute`.
    Reroute(SiteParams),
    /// `evaluate`.
    Evaluate(EvaluateParams),
    /// `fine_tune`.
    FineTune(FineTuneParams),
    /// `calibrate_idm`.
    CalibrateIdm(CalibrateParams),
}

impl JobParams {
    /// The kind of job they are for.
    pub fn kind(&self) -> JobKind {
        match self {
            JobParams::InduceGeometry(_) => JobKind::InduceGeometry,
            JobParams::Reroute(_) => JobKind::Reroute,
            JobParams::Evaluate(_) => JobKind::Evaluate,
            JobParams::FineTune(_) => JobKind::FineTune,
            JobParams::CalibrateIdm(_) => JobKind::CalibrateIdm,
        }
    }

    /// The site the job works on.
    pub fn site_id(&self) -> &str {
        match self {
            JobParams::InduceGeometry(p) | JobParams::Reroute(p) => &p.site_id,
            JobParams::Evaluate(p) => &p.site_id,
            JobParams::FineTune(p) => &p.site_id,
            JobParams::CalibrateIdm(p) => &p.site_id,
        }
    }

    /// The range rules of its kind.
    pub fn validate(&self) -> Result<(), Refused> {
        match self {
            JobParams::InduceGeometry(_) | JobParams::Reroute(_) => Ok(()),
            JobParams::Evaluate(p) => p.validate(),
            JobParams::FineTune(p) => p.validate(),
            JobParams::CalibrateIdm(p) => p.validate(),
        }
    }

    /// Every rule, against `registry`: the ranges, the checkpoints named, the site known and
    /// registered with tracks, and ready for the jobs that read its recording.
    pub async fn check(&self, registry: &Registry) -> Result<(), Refused> {
        let named: Vec<(String, &String)> = match self {
            JobParams::Evaluate(p) => {
                p.checkpoint_ids.iter().enumerate().map(|(i, id)| (format!("params.checkpoint_ids[{i}]"), id)).collect()
            }
            JobParams::FineTune(p) => p.from_checkpoint.iter().map(|id| ("params.from_checkpoint".to_string(), id)).collect(),
            _ => Vec::new(),
        };
        for (field, id) in named {
            if registry.checkpoint(id).await?.is_none() {
                return Err(Refused::NotFound { field, message: format!("no checkpoint {id:?}") });
            }
        }
        self.validate()?;
        let site_id = self.site_id();
        let site = registry.site_or_not_found(site_id, "params.site_id").await?;
        let conflict = |message: &str| Err(Refused::conflict("params.site_id", message));
        match self {
            JobParams::InduceGeometry(_) if site.recording_path.is_none() => {
                conflict("the site was registered without tracks: nothing to induce from")
            }
            JobParams::Evaluate(_) | JobParams::FineTune(_) | JobParams::CalibrateIdm(_)
                if site.recording_path.is_none() || site.status != SiteStatus::Ready =>
            {
                conflict("this job needs a ready site registered with tracks")
            }
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params<T: serde::de::DeserializeOwned>(value: serde_json::Value) -> T {
        serde_json::from_value(value).unwrap()
    }

    fn invalid_field(result: Result<(), Refused>) -> String {
        match result {
            Err(Refused::Invalid { field, .. }) => field,
            other => panic!("expected an invalid field, got {other:?}"),
        }
    }

    #[test]
    fn each_kind_refuses_what_is_out_of_range_and_names_the_field() {
        let ok: EvaluateParams = params(serde_json::json!({"site_id": "s", "horizons_steps": [20, 100]}));
        assert!(ok.validate().is_ok());
        let horizon: EvaluateParams = params(serde_json::json!({"site_id": "s", "horizons_steps": [20, 101]}));
        assert_eq!(invalid_field(horizon.validate()), "params.horizons_steps[1]");
        let windows: EvaluateParams = params(serde_json::json!({"site_id": "s", "max_windows": 0}));
        assert_eq!(invalid_field(windows.validate()), "params.max_windows");

        let ok: FineTuneParams = params(serde_json::json!({"site_id": "s"}));
        assert!(ok.validate().is_ok());
        let rate: FineTuneParams = params(serde_json::json!({"site_id": "s", "learning_rate": -1.0}));
        assert_eq!(invalid_field(JobParams::FineTune(rate).validate()), "params.learning_rate");

        let ok: CalibrateParams = params(serde_json::json!({"site_id": "s"}));
        assert!(ok.validate().is_ok());
        let warmup: CalibrateParams = params(serde_json::json!({"site_id": "s", "warmup_iterations": 99}));
        assert_eq!(invalid_field(JobParams::CalibrateIdm(warmup).validate()), "params.warmup_iterations");

        assert!(JobParams::Reroute(params(serde_json::json!({"site_id": "s"}))).validate().is_ok());
    }
}
