//! Evaluations and routing decisions in the database: the evidence routing decides on, and what it decided.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use sqlx::Row;
use utoipa::ToSchema;

use super::{Decision, Registry, RegistryError, RoutingPolicy, now_unix_s, routing};

/// Stored validation metrics of one checkpoint at one site and horizon.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Evaluation {
    /// The checkpoint.
    pub checkpoint_id: String,
    /// The site.
    pub site_id: String,
    /// Horizon, steps at 10 Hz.
    pub horizon_steps: u32,
    /// Metric name → value (`nll`, `min_ade_m`, `min_fde_m`, ...).
    pub metrics: BTreeMap<String, f64>,
    /// Validation windows behind the metrics.
    pub windows: u64,
    /// `checkpoint_meta` (the checkpoint's own validation) or `evaluate_job`.
    pub source: String,
    /// When, seconds since the Unix epoch.
    pub evaluated_unix_s: i64,
}

impl Registry {
    // ------------------------------------------------------------------ evaluations

    /// Stores (replacing) an evaluation.
    pub async fn put_evaluation(&self, evaluation: &Evaluation) -> Result<(), RegistryError> {
        insert_evaluation(self.pool(), evaluation).await
    }

    /// Every evaluation at `site`.
    pub async fn evaluations(&self, site: &str) -> Result<Vec<Evaluation>, RegistryError> {
        let rows = sqlx::query("SELECT * FROM evaluations WHERE site_id = $1 ORDER BY checkpoint_id, horizon_steps")
            .bind(site)
            .fetch_all(self.pool())
            .await?;
        rows.iter()
            .map(|r| {
                Ok(Evaluation {
                    checkpoint_id: r.get("checkpoint_id"),
                    site_id: r.get("site_id"),
                    horizon_steps: r.get::<i64, _>("horizon_steps") as u32,
                    metrics: serde_json::from_str(r.get("metrics_json")).map_err(|e| RegistryError::Corrupt(e.to_string()))?,
                    windows: r.get::<i64, _>("windows") as u64,
                    source: r.get("source"),
                    evaluated_unix_s: r.get("evaluated_unix_s"),
                })
            })
            .collect()
    }

    // ------------------------------------------------------------------ routing

    /// Stores a routing decision.
    pub async fn put_decision(&self, decision: &Decision) -> Result<(), RegistryError> {
        let evidence = serde_json::to_string(&decision.candidates).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
        sqlx::query(
            "INSERT INTO routing_decisions (site_id, horizon_steps, checkpoint_id, objective, reason, domain_flag, evidence_json, decided_unix_s,
               basis, live_min_outcomes)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)",
        )
        .bind(&decision.site_id)
        .bind(decision.horizon_steps as i64)
        .bind(&decision.checkpoint_id)
        .bind(decision.objective.as_str())
        .bind(&decision.reason)
        .bind(i64::from(decision.domain_flag))
        .bind(evidence)
        .bind(decision.decided_unix_s)
        .bind(decision.basis.as_str())
        .bind(decision.live_min_outcomes as i64)
        .execute(self.pool())
        .await?;
        Ok(())
    }

    /// The latest stored decision of `site` per horizon.
    pub async fn decisions(&self, site: &str) -> Result<Vec<Decision>, RegistryError> {
        let rows = sqlx::query(
            "SELECT d.* FROM routing_decisions d JOIN
               (SELECT horizon_steps, MAX(id) AS id FROM routing_decisions WHERE site_id = $1 GROUP BY horizon_steps) latest
             ON d.id = latest.id ORDER BY d.horizon_steps",
        )
        .bind(site)
        .fetch_all(self.pool())
        .await?;
        rows.iter()
            .map(|r| {
                Ok(Decision::with_residual(Decision {
                    site_id: r.get("site_id"),
                    horizon_steps: r.get::<i64, _>("horizon_steps") as u32,
                    checkpoint_id: r.get("checkpoint_id"),
                    objective: r.get::<String, _>("objective").parse().map_err(RegistryError::Corrupt)?,
                    basis: r.get::<String, _>("basis").parse().map_err(RegistryError::Corrupt)?,
                    live_min_outcomes: r.get::<i64, _>("live_min_outcomes") as u64,
                    reason: r.get("reason"),
                    domain_flag: r.get::<i64, _>("domain_flag") != 0,
                    residual: None,
                    candidates: serde_json::from_str(r.get("evidence_json")).map_err(|e| RegistryError::Corrupt(e.to_string()))?,
                    decided_unix_s: r.get("decided_unix_s"),
                }))
            })
            .collect()
    }

    /// Recomputes `site`'s routing at every horizon of `policy` from the registered checkpoints
    /// (the physics candidates among them, IDM only where the site's calibration kept posterior
    /// draws) and stored evaluations, stores the decisions and returns them.
    pub async fn reroute(&self, site: &str, policy: &RoutingPolicy) -> Result<Vec<Decision>, RegistryError> {
        let mut out = Vec::new();
        for &h in &policy.horizons_steps {
            if let Some(decision) = self.decide(site, h, policy).await? {
                self.put_decision(&decision).await?;
                out.push(decision);
            }
        }
        Ok(out)
    }

    /// Decides `site` at `horizon_steps` on its validation and live evidence, without storing.
    async fn decide(&self, site: &str, horizon_steps: u32, policy: &RoutingPolicy) -> Result<Option<Decision>, RegistryError> {
        let checkpoints = self.checkpoints().await?;
        let mut evaluations = self.evaluations(site).await?;
        evaluations.extend(self.live_evaluations(site).await?);
        let idm = self.idm_calibration(site).await?.is_some_and(|c| !c.posterior_draws.is_empty());
        Ok(routing::decide(site, horizon_steps, &checkpoints, &evaluations, idm, policy, now_unix_s()))
    }

    /// Re-decides `site` at `horizon_steps` after new live evidence: a decision that keeps the
    /// serving checkpoint and basis refreshes the latest stored one in place (its evidence and
    /// reason), a changed one is stored as new, so the history holds changes, not every outcome.
    /// Returns the decision and whether it changed.
    pub async fn reroute_on_live(
        &self,
        site: &str,
        horizon_steps: u32,
        policy: &RoutingPolicy,
    ) -> Result<Option<(Decision, bool)>, RegistryError> {
        let Some(decision) = self.decide(site, horizon_steps, policy).await? else { return Ok(None) };
        let latest = self.decisions(site).await?.into_iter().find(|d| d.horizon_steps == horizon_steps);
        let same = latest.as_ref().is_some_and(|l| l.checkpoint_id == decision.checkpoint_id && l.basis == decision.basis);
        if same {
            let evidence = serde_json::to_string(&decision.candidates).map_err(|e| RegistryError::Corrupt(e.to_string()))?;
            sqlx::query(
                "UPDATE routing_decisions SET reason = $1, domain_flag = $2, evidence_json = $3, decided_unix_s = $4, live_min_outcomes = $5
                 WHERE id = (SELECT MAX(id) FROM routing_decisions WHERE site_id = $6 AND horizon_steps = $7)",
            )
            .bind(&decision.reason)
            .bind(i64::from(decision.domain_flag))
            .bind(evidence)
            .bind(decision.decided_unix_s)
            .bind(decision.live_min_outcomes as i64)
            .bind(site)
            .bind(horizon_steps as i64)
            .execute(self.pool())
            .await?;
        } else {
            self.put_decision(&decision).await?;
        }
        Ok(Some((decision, !same)))
    }
}

pub(super) async fn insert_evaluation<'e, E: sqlx::Executor<'e, Database = sqlx::Any>>(
    executor: E,
    e: &Evaluation,
) -> Result<(), RegistryError> {
    sqlx::query(
        "INSERT INTO evaluations (checkpoint_id, site_id, horizon_steps, metrics_json, windows, source, evaluated_unix_s)
         VALUES ($1, $2, $3, $4, $5, $6, $7)
         ON CONFLICT(checkpoint_id, site_id, horizon_steps) DO UPDATE SET metrics_json = excluded.metrics_json,
         windows = excluded.windows, source = excluded.source, evaluated_unix_s = excluded.evaluated_unix_s",
    )
    .bind(&e.checkpoint_id)
    .bind(&e.site_id)
    .bind(e.horizon_steps as i64)
    .bind(serde_json::to_string(&e.metrics).map_err(|e| RegistryError::Corrupt(e.to_string()))?)
    .bind(e.windows as i64)
    .bind(&e.source)
    .bind(e.evaluated_unix_s)
    .execute(executor)
    .await?;
    Ok(())
}
