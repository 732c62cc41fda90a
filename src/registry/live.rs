//! Live outcomes in the registry: a prediction whose observed future a client sent is stored
//! durably as *pending*, claimed by one replica's scorer, and scored for every candidate the
//! site has; the per-target scores aggregate into evaluations with source [`LIVE_SOURCE`], the
//! evidence routing can switch on ([`super::routing`]).
//!
//! Nothing grows without bound: scored outcomes are pruned by age and by count per site
//! ([`LiveRetention`]), a scored outcome keeps only its scores (its request and answer are
//! emptied), and the pending backlog is capped where outcomes are accepted.

use std::collections::BTreeMap;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sqlx::Row;
use utoipa::ToSchema;

use super::{Evaluation, Registry, RegistryError, now_unix_ms, now_unix_s};

/// The `source` of an evaluation aggregated from live outcomes.
pub const LIVE_SOURCE: &str = "live";

/// How long scored live evidence is kept, and how much of it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LiveRetention {
    /// Outcomes received longer ago than this are deleted with their scores, seconds.
    pub max_age_s: i64,
    /// Most outcomes (predictions) kept per site; the oldest go first.
    pub max_outcomes_per_site: u64,
}

impl Default for LiveRetention {
    fn default() -> Self {
        LiveRetention { max_age_s: 7 * 24 * 3600, max_outcomes_per_site: 5000 }
    }
}

/// A prediction with the observed future of one or more of its targets, as accepted.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveOutcome {
    /// The prediction's id.
    pub id: String,
    /// Its site.
    pub site_id: String,
    /// The horizon of the routing decision that served it, steps.
    pub routed_horizon_steps: u32,
    /// The checkpoint that served it.
    pub serving_checkpoint: String,
    /// The prediction request, seed fixed, with each scored target's `observed_future`.
    pub request: serde_json::Value,
    /// The served answer of every target (its samples).
    pub answer: serde_json::Value,
    /// When the prediction was answered, seconds since the Unix epoch.
    pub predicted_unix_s: i64,
}

/// Where an outcome is in its scoring.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum OutcomeState {
    /// Received, waiting for a scorer.
    Pending,
    /// A scorer holds it.
    Scoring,
    /// Every candidate that could be scored has its scores.
    Scored,
    /// Scoring failed; `error` says why.
    Failed,
}

impl OutcomeState {
    fn parse(s: &str) -> Result<OutcomeState, RegistryError> {
        Ok(match s {
            "pending" => OutcomeState::Pending,
            "scoring" => OutcomeState::Scoring,
            "scored" => OutcomeState::Scored,
            "failed" => OutcomeState::Failed,
            other => return Err(RegistryError::Corrupt(format!("unknown live outcome state {other:?}"))),
        })
    }
}

/// One candidate's score on one target's observed future.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct LiveScore {
    /// The target.
    pub target_id: String,
    /// The candidate checkpoint.
    pub checkpoint_id: String,
    /// Whether it served the prediction (scored from the samples it answered with).
    pub serving: bool,
    /// minADE over its samples, metres.
    pub min_ade_m: f64,
    /// minFDE over its samples, metres.
    pub min_fde_m: f64,
    /// Teacher-forced mean per-step NLL of the observed future, nats.
    pub nll: Option<f64>,
    /// Observed future steps scored.
    pub future_steps: u32,
}

/// An outcome's state and scores (`GET /v1/predictions/{id}/outcome`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct OutcomeView {
    /// The prediction's id.
    pub prediction_id: String,
    /// Its site.
    pub site_id: String,
    /// The routing horizon its scores count for, steps.
    pub routed_horizon_steps: u32,
    /// The checkpoint that served it.
    pub serving_checkpoint: String,
    /// Where its scoring is.
    pub state: OutcomeState,
    /// Why scoring failed.
    pub error: Option<String>,
    /// When the outcome was received, seconds since the Unix epoch.
    pub received_unix_s: i64,
    /// When it was scored.
    pub scored_unix_s: Option<i64>,
    /// Every candidate's score per target.
    pub scores: Vec<LiveScore>,
}

fn parse_json(id: &str, text: &str) -> Result<serde_json::Value, RegistryError> {
    serde_json::from_str(text).map_err(|e| RegistryError::Corrupt(format!("live outcome {id}: {e}")))
}

impl Registry {
    /// Stores `outcome` as pending; `false` when the prediction already has one.
    pub async fn put_live_outcome(&self, outcome: &LiveOutcome) -> Result<bool, RegistryError> {
        let done = sqlx::query(
            "INSERT INTO live_outcomes (id, site_id, routed_horizon_steps, serving_checkpoint, request_json, answer_json, state,
               predicted_unix_s, received_unix_s)
             VALUES ($1, $2, $3, $4, $5, $6, 'pending', $7, $8) ON CONFLICT(id) DO NOTHING",
        )
        .bind(&outcome.id)
        .bind(&outcome.site_id)
        .bind(outcome.routed_horizon_steps as i64)
        .bind(&outcome.serving_checkpoint)
        .bind(outcome.request.to_string())
        .bind(outcome.answer.to_string())
        .bind(outcome.predicted_unix_s)
        .bind(now_unix_s())
        .execute(self.pool())
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Whether the prediction `id` has an outcome stored (pending, scored or failed).
    pub async fn has_live_outcome(&self, id: &str) -> Result<bool, RegistryError> {
        Ok(sqlx::query("SELECT 1 FROM live_outcomes WHERE id = $1").bind(id).fetch_optional(self.pool()).await?.is_some())
    }

    /// Outcomes waiting for a scorer or held by one.
    pub async fn live_backlog(&self) -> Result<u64, RegistryError> {
        let row =
            sqlx::query("SELECT COUNT(*) AS n FROM live_outcomes WHERE state IN ('pending', 'scoring')").fetch_one(self.pool()).await?;
        Ok(row.get::<i64, _>("n") as u64)
    }

    /// Claims the oldest pending outcome (or one whose scorer's claim lapsed) for `replica`
    /// for `claim`.
    pub async fn claim_live_outcome(&self, replica: &str, claim: Duration) -> Result<Option<LiveOutcome>, RegistryError> {
        let now_ms = now_unix_ms();
        let sql = format!(
            "UPDATE live_outcomes SET state = 'scoring', worker_id = $1, claim_expires_unix_ms = $2
             WHERE id = (SELECT id FROM live_outcomes WHERE state = 'pending' OR (state = 'scoring' AND claim_expires_unix_ms < $3)
                         ORDER BY received_unix_s, id LIMIT 1{})
               AND (state = 'pending' OR (state = 'scoring' AND claim_expires_unix_ms < $3))
             RETURNING *",
            self.backend().skip_locked()
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(replica)
            .bind(now_ms + claim.as_millis() as i64)
            .bind(now_ms)
            .fetch_optional(self.pool())
            .await?;
        row.map(|r| {
            let id: String = r.get("id");
            Ok(LiveOutcome {
                request: parse_json(&id, r.get("request_json"))?,
                answer: parse_json(&id, r.get("answer_json"))?,
                site_id: r.get("site_id"),
                routed_horizon_steps: r.get::<i64, _>("routed_horizon_steps") as u32,
                serving_checkpoint: r.get("serving_checkpoint"),
                predicted_unix_s: r.get("predicted_unix_s"),
                id,
            })
        })
        .transpose()
    }

    /// On SQLite (one process owns the database) hands back every claim a previous run of the
    /// process held when it stopped; on PostgreSQL claims lapse by themselves. Returns how many.
    pub async fn recover_live_claims(&self) -> Result<u64, RegistryError> {
        if self.backend() != super::Backend::Sqlite {
            return Ok(0);
        }
        let done = sqlx::query(
            "UPDATE live_outcomes SET state = 'pending', worker_id = NULL, claim_expires_unix_ms = NULL WHERE state = 'scoring'",
        )
        .execute(self.pool())
        .await?;
        Ok(done.rows_affected())
    }

    /// Hands a claimed outcome back to the queue (its scoring could not run now).
    pub async fn release_live_outcome(&self, id: &str) -> Result<(), RegistryError> {
        sqlx::query("UPDATE live_outcomes SET state = 'pending', worker_id = NULL, claim_expires_unix_ms = NULL WHERE id = $1 AND state = 'scoring'")
            .bind(id)
            .execute(self.pool())
            .await?;
        Ok(())
    }

    /// Stores the scores of claimed `outcome` (its routing horizon's evidence) and marks it
    /// scored, or failed with `error` when nothing could be scored; its request and answer are
    /// emptied either way. The transaction writes first, so that on SQLite it takes the write
    /// lock (waiting for it) instead of failing to upgrade a read.
    pub async fn finish_live_outcome(&self, outcome: &LiveOutcome, scores: &[LiveScore], error: Option<&str>) -> Result<(), RegistryError> {
        let mut tx = self.pool().begin().await?;
        let now = now_unix_s();
        sqlx::query(
            "UPDATE live_outcomes SET state = $1, error = $2, scored_unix_s = $3, request_json = '{}', answer_json = '[]',
               worker_id = NULL, claim_expires_unix_ms = NULL WHERE id = $4",
        )
        .bind(if error.is_some() { "failed" } else { "scored" })
        .bind(error)
        .bind(now)
        .bind(&outcome.id)
        .execute(&mut *tx)
        .await?;
        for s in scores {
            sqlx::query(
                "INSERT INTO live_scores (prediction_id, target_id, checkpoint_id, site_id, horizon_steps, serving, min_ade_m, min_fde_m,
                   nll, future_steps, scored_unix_s)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11) ON CONFLICT(prediction_id, target_id, checkpoint_id) DO NOTHING",
            )
            .bind(&outcome.id)
            .bind(&s.target_id)
            .bind(&s.checkpoint_id)
            .bind(&outcome.site_id)
            .bind(outcome.routed_horizon_steps as i64)
            .bind(i64::from(s.serving))
            .bind(s.min_ade_m)
            .bind(s.min_fde_m)
            .bind(s.nll)
            .bind(i64::from(s.future_steps))
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// The outcome of prediction `id` with its scores, if one was received.
    pub async fn live_outcome(&self, id: &str) -> Result<Option<OutcomeView>, RegistryError> {
        let Some(row) = sqlx::query("SELECT * FROM live_outcomes WHERE id = $1").bind(id).fetch_optional(self.pool()).await? else {
            return Ok(None);
        };
        let scores = sqlx::query("SELECT * FROM live_scores WHERE prediction_id = $1 ORDER BY target_id, checkpoint_id")
            .bind(id)
            .fetch_all(self.pool())
            .await?
            .iter()
            .map(|r| LiveScore {
                target_id: r.get("target_id"),
                checkpoint_id: r.get("checkpoint_id"),
                serving: r.get::<i64, _>("serving") != 0,
                min_ade_m: r.get("min_ade_m"),
                min_fde_m: r.get("min_fde_m"),
                nll: r.get("nll"),
                future_steps: r.get::<i64, _>("future_steps") as u32,
            })
            .collect();
        Ok(Some(OutcomeView {
            prediction_id: row.get("id"),
            site_id: row.get("site_id"),
            routed_horizon_steps: row.get::<i64, _>("routed_horizon_steps") as u32,
            serving_checkpoint: row.get("serving_checkpoint"),
            state: OutcomeState::parse(row.get("state"))?,
            error: row.get("error"),
            received_unix_s: row.get("received_unix_s"),
            scored_unix_s: row.get("scored_unix_s"),
            scores,
        }))
    }

    /// The live evidence at `site`: per checkpoint and routing horizon, the mean of its scores
    /// (`nll` only where every score has one), with the number of scored target outcomes as
    /// `windows` and [`LIVE_SOURCE`] as source.
    pub async fn live_evaluations(&self, site: &str) -> Result<Vec<Evaluation>, RegistryError> {
        let rows = sqlx::query(
            "SELECT checkpoint_id, horizon_steps, COUNT(*) AS n, AVG(min_ade_m) AS ade, AVG(min_fde_m) AS fde, AVG(nll) AS nll,
               COUNT(nll) AS n_nll, MAX(scored_unix_s) AS last
             FROM live_scores WHERE site_id = $1 GROUP BY checkpoint_id, horizon_steps ORDER BY checkpoint_id, horizon_steps",
        )
        .bind(site)
        .fetch_all(self.pool())
        .await?;
        Ok(rows
            .iter()
            .map(|r| {
                let n = r.get::<i64, _>("n");
                let mut metrics = BTreeMap::from([("min_ade_m".to_string(), r.get("ade")), ("min_fde_m".to_string(), r.get("fde"))]);
                if r.get::<i64, _>("n_nll") == n
                    && let Some(nll) = r.get::<Option<f64>, _>("nll")
                {
                    metrics.insert("nll".to_string(), nll);
                }
                Evaluation {
                    checkpoint_id: r.get("checkpoint_id"),
                    site_id: site.to_string(),
                    horizon_steps: r.get::<i64, _>("horizon_steps") as u32,
                    metrics,
                    windows: n as u64,
                    source: LIVE_SOURCE.to_string(),
                    evaluated_unix_s: r.get("last"),
                }
            })
            .collect())
    }

    /// Deletes `site`'s outcomes (with their scores) older than the retention's age or beyond
    /// its count, oldest first; returns how many outcomes went.
    pub async fn prune_live(&self, site: &str, retention: LiveRetention) -> Result<u64, RegistryError> {
        let oldest_kept_s = now_unix_s() - retention.max_age_s;
        let cutoff = sqlx::query(
            "SELECT received_unix_s, id FROM live_outcomes WHERE site_id = $1 ORDER BY received_unix_s DESC, id DESC LIMIT 1 OFFSET $2",
        )
        .bind(site)
        .bind(retention.max_outcomes_per_site as i64)
        .fetch_optional(self.pool())
        .await?;
        let (cut_s, cut_id) = cutoff.map_or((i64::MIN, String::new()), |r| (r.get("received_unix_s"), r.get("id")));
        let doomed = "SELECT id FROM live_outcomes WHERE site_id = $1 AND state IN ('scored', 'failed')
                        AND (received_unix_s < $2 OR received_unix_s < $3 OR (received_unix_s = $3 AND id <= $4))";
        let mut tx = self.pool().begin().await?;
        let mut gone = 0;
        for table in ["live_scores WHERE prediction_id", "live_outcomes WHERE id"] {
            gone = sqlx::query(sqlx::AssertSqlSafe(format!("DELETE FROM {table} IN ({doomed})")))
                .bind(site)
                .bind(oldest_kept_s)
                .bind(cut_s)
                .bind(&cut_id)
                .execute(&mut *tx)
                .await?
                .rows_affected();
        }
        tx.commit().await?;
        Ok(gone)
    }
}
