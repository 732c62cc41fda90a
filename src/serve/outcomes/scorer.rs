//! The background scorer of live outcomes: claims stored outcomes one at a time, scores every
//! routing candidate of the site on each (the serving one on its answered samples, the others in
//! shadow through the prediction core), re-decides routing and prunes, within a CPU share.

use std::sync::Arc;
use std::time::{Duration, Instant};

use super::super::core::{Core, ServeError, Serving};
use super::super::predict::{PredictRequest, TargetOutput};
use crate::eval::ScenarioResult;
use crate::harmonize::Pose;
use crate::registry::live::{LiveOutcome, LiveScore};
use crate::registry::{self, CheckpointRecord, SiteRecord};

/// Why an outcome was not scored now.
enum ScoreError {
    /// A queue was full or a deadline passed: hand it back and try later.
    Retry(String),
    /// It cannot be scored.
    Fail(String),
}

impl Core {
    /// Starts the scorer: claims stored outcomes one at a time, scores them, re-decides routing
    /// and prunes, sleeping after each so that it uses at most `cpu_share` of one core; and the
    /// task that checks and stores the outcomes found in later requests.
    pub fn spawn_scorer(self: &Arc<Self>) {
        if let Some(found) = self.outcomes.found_rx.lock().unwrap_or_else(|e| e.into_inner()).take() {
            let core = self.clone();
            tokio::spawn(async move { core.store_found(found).await });
        }
        let core = self.clone();
        tokio::spawn(async move { core.score_forever().await });
    }

    async fn score_forever(&self) {
        let share = self.outcomes.config.cpu_share.clamp(0.01, 1.0);
        loop {
            let claimed = self.registry.claim_live_outcome(&self.outcomes.replica, self.outcomes.config.claim).await;
            let outcome = match claimed {
                Ok(Some(outcome)) => outcome,
                Ok(None) => {
                    let _ = tokio::time::timeout(Duration::from_secs(5), self.outcomes.wake.notified()).await;
                    continue;
                }
                Err(e) => {
                    tracing::warn!(error = %e, "live scorer: claiming failed");
                    tokio::time::sleep(Duration::from_secs(5)).await;
                    continue;
                }
            };
            let started = Instant::now();
            let result = self.score(&outcome).await;
            let busy = started.elapsed();
            metrics::histogram!("phaseshift_live_scoring_seconds").record(busy.as_secs_f64());
            if let Err(e) = self.finish(&outcome, result).await {
                tracing::warn!(prediction = %outcome.id, error = %e, "live scorer: storing the scores failed; the outcome goes back to the queue");
                let _ = self.registry.release_live_outcome(&outcome.id).await;
            }
            tokio::time::sleep(busy.mul_f64(1.0 / share - 1.0)).await;
        }
    }

    /// Stores `result` for `outcome`, re-decides its site and horizon, and prunes the site.
    async fn finish(&self, outcome: &LiveOutcome, result: Result<Vec<LiveScore>, ScoreError>) -> Result<(), registry::RegistryError> {
        let label = match result {
            Err(ScoreError::Retry(why)) => {
                tracing::debug!(prediction = %outcome.id, %why, "live scorer: retrying later");
                self.registry.release_live_outcome(&outcome.id).await?;
                tokio::time::sleep(Duration::from_secs(1)).await;
                "retry"
            }
            Err(ScoreError::Fail(why)) => {
                tracing::warn!(prediction = %outcome.id, %why, "live scorer: outcome cannot be scored");
                self.registry.finish_live_outcome(outcome, &[], Some(&why)).await?;
                "failed"
            }
            Ok(scores) => {
                self.registry.finish_live_outcome(outcome, &scores, None).await?;
                if let Some((decision, true)) =
                    self.registry.reroute_on_live(&outcome.site_id, outcome.routed_horizon_steps, &self.policy).await?
                {
                    tracing::info!(site = %decision.site_id, horizon_steps = decision.horizon_steps, checkpoint = %decision.checkpoint_id,
                        basis = decision.basis.as_str(), reason = %decision.reason, "routing changed on live evidence");
                    metrics::counter!("phaseshift_live_reroutes_total").increment(1);
                }
                self.registry.prune_live(&outcome.site_id, self.outcomes.config.retention).await?;
                "scored"
            }
        };
        metrics::counter!("phaseshift_live_scored_total", "result" => label).increment(1);
        Ok(())
    }

    /// Scores every candidate of the outcome's site on each target's observed future.
    async fn score(&self, outcome: &LiveOutcome) -> Result<Vec<LiveScore>, ScoreError> {
        let fail = |what: &str, e: &dyn std::fmt::Display| ScoreError::Fail(format!("{what}: {e}"));
        let mut request: PredictRequest = serde_json::from_value(outcome.request.clone()).map_err(|e| fail("stored request", &e))?;
        request.format = None;
        let served: Vec<TargetOutput> = serde_json::from_value(outcome.answer.clone()).map_err(|e| fail("stored answer", &e))?;
        let site = self.registry.site(&outcome.site_id).await.map_err(|e| ScoreError::Retry(e.to_string()))?;
        let Some(site) = site.filter(|s| s.geometry.is_some()) else {
            return Err(ScoreError::Fail(format!("site {} is gone or has no geometry", outcome.site_id)));
        };
        let checkpoints = self.registry.checkpoints().await.map_err(|e| ScoreError::Retry(e.to_string()))?;
        let idm = self.registry.idm_calibration(&site.id).await.map_err(|e| ScoreError::Retry(e.to_string()))?;
        let idm_calibrated = idm.is_some_and(|c| !c.posterior_draws.is_empty());
        let truths: Vec<(String, Vec<Pose>)> = request
            .targets
            .iter()
            .filter_map(|t| {
                Some((
                    t.id.clone(),
                    t.observed_future.as_ref()?.iter().map(|s| Pose { x_m: s.x_m, y_m: s.y_m, heading_rad: 0.0 }).collect(),
                ))
            })
            .collect();
        let mut scores = Vec::new();
        let mut skipped = Vec::new();
        for candidate in registry::routing::candidate_checkpoints(&site.id, &checkpoints, idm_calibrated) {
            let serving = candidate.id == outcome.serving_checkpoint;
            // The serving checkpoint's samples are the ones it answered with; only its NLL is
            // recomputed (teacher forcing needs no samples, so one is drawn).
            let run = PredictRequest { samples: if serving { 1 } else { request.samples }, ..request.clone() };
            let answer = match self.shadow(&site, candidate, run).await {
                Ok(answer) => answer,
                Err(e) if matches!(e.code(), "queue_full" | "deadline_exceeded" | "registry_unavailable") => {
                    return Err(ScoreError::Retry(e.detail().message));
                }
                Err(e) => {
                    skipped.push(format!("{}: {}", candidate.id, e.detail().message));
                    continue;
                }
            };
            for (target_id, truth) in &truths {
                let Some(ran) = answer.iter().find(|t| &t.id == target_id) else { continue };
                let sampled = if serving { served.iter().find(|t| &t.id == target_id).unwrap_or(ran) } else { ran };
                let trajectories: Vec<Vec<Pose>> = sampled
                    .samples
                    .iter()
                    .map(|s| s.trajectory.iter().map(|p| Pose { x_m: p.x_m, y_m: p.y_m, heading_rad: p.heading_rad }).collect())
                    .collect();
                let result = ScenarioResult::from_trajectories(&trajectories, truth);
                scores.push(LiveScore {
                    target_id: target_id.clone(),
                    checkpoint_id: candidate.id.clone(),
                    serving,
                    min_ade_m: result.min_ade(),
                    min_fde_m: result.min_fde(),
                    nll: ran.observed_future_nll.filter(|v| v.is_finite()),
                    future_steps: truth.len() as u32,
                });
            }
        }
        if !skipped.is_empty() {
            tracing::warn!(prediction = %outcome.id, skipped = ?skipped, "live scorer: candidates not scored");
        }
        if scores.is_empty() {
            return Err(ScoreError::Fail(format!("no candidate could be scored ({})", skipped.join("; "))));
        }
        Ok(scores)
    }

    /// `request` answered by `candidate` through the prediction core.
    async fn shadow(
        &self,
        site: &SiteRecord,
        candidate: &CheckpointRecord,
        request: PredictRequest,
    ) -> Result<Vec<TargetOutput>, ServeError> {
        let deadline = Instant::now() + Duration::from_secs(60);
        let answer = self.predict(site.clone(), request, Serving::Named(candidate.clone()), deadline).await?;
        Ok(answer.targets)
    }
}
