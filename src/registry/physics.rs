//! The physics candidates: the least-squares constant-velocity/acceleration baseline and the
//! site's calibrated IDM, sampled to N trajectories ([`crate::baselines::sampled`]), registered
//! as checkpoints of regime `physics` without weights so that evaluations, routing decisions
//! and `/v1/checkpoints` treat them as every other candidate.
//!
//! There is one record of each, shared by every site: what is per site is the evidence (an
//! `evaluate` job scores them on the site's scenarios) and, for IDM, the site's calibration,
//! which [`sampler`] reads when scoring or serving. A site without a calibration (with posterior
//! draws) has only [`CV_ID`] as a physics candidate.

use std::collections::BTreeMap;

use crate::baselines::calibrate::Calibration;
use crate::baselines::sampled::PhysicsModel;

use super::{CheckpointRecord, Regime, Registry, RegistryError};

/// The sampled least-squares constant-acceleration baseline ("constant velocity" when the
/// fitted acceleration is nil).
pub const CV_ID: &str = "physics-cv";
/// The sampled IDM with the site's calibrated posterior.
pub const IDM_ID: &str = "physics-idm";
/// The preset name the physics records carry.
pub const PRESET: &str = "physics";

/// What each physics record's metadata says about it.
fn description(id: &str) -> serde_json::Value {
    let (model, noise) = if id == CV_ID {
        (
            "least-squares line through the history's speeds, extrapolated along the movement polyline",
            "per-step Gaussian displacement; along: the history's step residuals about the fit, \
             OLS prediction variance over the horizon; across: the history's lateral step sd",
        )
    } else {
        (
            "IDM along the movement polyline, one parameter set per sample from the site's posterior draws",
            "per-step Gaussian displacement; along: the draw's residual sd over sqrt(mean observed step); \
             across: the history's lateral step sd",
        )
    };
    serde_json::json!({ "physics": id, "model": model, "noise_model": noise, "needs_idm_calibration": id == IDM_ID })
}

/// The record of physics candidate `id` (one of [`CV_ID`], [`IDM_ID`]).
pub(super) fn record(id: &str, meta: serde_json::Value) -> CheckpointRecord {
    CheckpointRecord {
        id: id.to_string(),
        preset: PRESET.to_string(),
        regime: Regime::Physics,
        target_site: None,
        source_sites: Vec::new(),
        window_counts: BTreeMap::new(),
        val_nll: None,
        val_metrics: BTreeMap::new(),
        code_version: env!("CARGO_PKG_VERSION").to_string(),
        created_unix_s: 0,
        meta,
        weights_sha256: String::new(),
        base_path: String::new(),
    }
}

/// The sampler of physics candidate `id` at a site with `calibration`, or why there is none.
pub fn sampler<'a>(id: &str, calibration: Option<&'a Calibration>) -> Result<PhysicsModel<'a>, String> {
    match id {
        CV_ID => Ok(PhysicsModel::ConstantAcceleration),
        IDM_ID => calibration
            .and_then(PhysicsModel::idm)
            .ok_or_else(|| format!("{IDM_ID} needs the site's IDM calibration with posterior draws: run a calibrate_idm job first")),
        other => Err(format!("{other} is not a physics candidate ({CV_ID}, {IDM_ID})")),
    }
}

impl Registry {
    /// Registers the physics records if they are missing (every start; idempotent).
    pub(super) async fn register_physics(&self) -> Result<(), RegistryError> {
        for id in [CV_ID, IDM_ID] {
            let meta = description(id).to_string();
            sqlx::query(
                "INSERT INTO checkpoints (id, preset, regime, target_site, meta_json, base_path, created_unix_s, weights_sha256)
                 VALUES ($1, $2, $3, NULL, $4, '', 0, '') ON CONFLICT (id) DO NOTHING",
            )
            .bind(id)
            .bind(PRESET)
            .bind(Regime::Physics.as_str())
            .bind(meta)
            .execute(self.pool())
            .await?;
        }
        Ok(())
    }

    /// Site `site`'s stored IDM calibration, with its posterior draws, if it has one.
    pub async fn idm_calibration(&self, site: &str) -> Result<Option<Calibration>, RegistryError> {
        use sqlx::Row;
        let row =
            sqlx::query("SELECT calibration_json FROM idm_calibrations WHERE site_id = $1").bind(site).fetch_optional(self.pool()).await?;
        row.map(|r| {
            serde_json::from_str(r.get("calibration_json"))
                .map_err(|e| RegistryError::Corrupt(format!("site {site}: IDM calibration: {e}")))
        })
        .transpose()
    }
}
