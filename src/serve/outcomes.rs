//! Scoring from live outcomes: every routed prediction gets an id and stays *open* on the
//! replica that answered it for [`LiveConfig::open_ttl`]; what happened next arrives either from
//! the client (`POST /v1/predictions/{id}/outcome`) or from a later `/v1/predict` request at the
//! same site whose history covers the earlier prediction's horizon for the same target. The
//! outcome is stored durably ([`crate::registry::live`]) and a background scorer, off the
//! request path and held to [`LiveConfig::cpu_share`] of one core, scores every candidate the
//! site has on it (the serving checkpoint from the samples it answered with, the others in
//! shadow on the same request and seed), then lets routing re-decide on the live evidence.
//!
//! Open predictions are bounded by count and by the samples they hold; scored evidence by age
//! and count per site ([`LiveRetention`]); the pending backlog by [`LiveConfig::max_backlog`].

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::core::{Core, ServeError, checkpoint_history_steps};
use super::predict::{self, PredictRequest, TargetOutput};
use crate::data::{DT_S, Sample};
use crate::registry::admission::Refused;
use crate::registry::live::{LiveOutcome, LiveRetention, OutcomeState};
use crate::registry::now_unix_s;

mod scorer;

/// How live outcomes are kept and scored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LiveConfig {
    /// Most predictions a replica keeps open for an outcome.
    pub open_capacity: usize,
    /// Most samples (history, context and answered) the open predictions hold together.
    pub open_max_samples: usize,
    /// How long a prediction stays open for its outcome.
    pub open_ttl: Duration,
    /// Share of one core the scorer may use on average, (0, 1].
    pub cpu_share: f64,
    /// Most outcomes waiting to be scored before new ones are refused (503).
    pub max_backlog: u64,
    /// Whether a later `/v1/predict` request that covers an open prediction's horizon is taken
    /// as its outcome.
    pub outcomes_from_requests: bool,
    /// How long scored evidence is kept.
    pub retention: LiveRetention,
    /// How long a scorer's claim on an outcome holds before another may take it over.
    pub claim: Duration,
}

impl Default for LiveConfig {
    fn default() -> Self {
        LiveConfig {
            open_capacity: 4096,
            open_max_samples: 4_000_000,
            open_ttl: Duration::from_secs(300),
            cpu_share: 0.25,
            max_backlog: 1000,
            outcomes_from_requests: true,
            retention: LiveRetention::default(),
            claim: Duration::from_secs(120),
        }
    }
}

/// A routed prediction waiting for its outcome.
#[derive(Debug, Clone)]
pub struct OpenPrediction {
    /// Its id.
    pub id: String,
    /// Its site.
    pub site_id: String,
    /// The horizon of the decision that served it, steps.
    pub routed_horizon_steps: u32,
    /// The checkpoint that served it.
    pub serving_checkpoint: String,
    /// The request, with the seed it was answered with.
    pub request: PredictRequest,
    /// The answer per target.
    pub answer: Vec<TargetOutput>,
    /// When it was answered, seconds since the Unix epoch.
    pub predicted_unix_s: i64,
}

impl OpenPrediction {
    /// Samples it holds (histories, context tracks, answered poses): its share of the bound.
    fn samples_held(&self) -> usize {
        let r = &self.request;
        let answered: usize = self.answer.iter().flat_map(|t| &t.samples).map(|s| s.trajectory.len()).sum();
        r.targets.iter().map(|t| t.history.len()).sum::<usize>()
            + r.context.tracks.iter().map(|t| t.samples.len()).sum::<usize>()
            + answered
    }
}

struct OpenEntry {
    prediction: Arc<OpenPrediction>,
    opened: Instant,
    samples: usize,
}

#[derive(Default)]
struct OpenInner {
    order: VecDeque<String>,
    entries: HashMap<String, OpenEntry>,
    samples: usize,
}

/// This replica's open predictions, oldest evicted first when over a bound or expired.
pub struct OpenPredictions {
    inner: Mutex<OpenInner>,
    config: LiveConfig,
}

impl OpenPredictions {
    /// An empty store bounded by `config`.
    pub fn new(config: LiveConfig) -> Self {
        OpenPredictions { inner: Mutex::new(OpenInner::default()), config }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, OpenInner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Opens `prediction`, evicting the oldest ones over the bounds.
    pub fn insert(&self, prediction: OpenPrediction) {
        let samples = prediction.samples_held();
        let mut inner = self.lock();
        inner.samples += samples;
        inner.order.push_back(prediction.id.clone());
        inner.entries.insert(prediction.id.clone(), OpenEntry { prediction: Arc::new(prediction), opened: Instant::now(), samples });
        self.evict(&mut inner);
        metrics::gauge!("phaseshift_live_open_predictions").set(inner.entries.len() as f64);
    }

    fn evict(&self, inner: &mut OpenInner) {
        while let Some(id) = inner.order.front().cloned() {
            let over = inner.entries.len() > self.config.open_capacity || inner.samples > self.config.open_max_samples;
            let expired = inner.entries.get(&id).is_none_or(|e| e.opened.elapsed() > self.config.open_ttl);
            if !over && !expired {
                break;
            }
            inner.order.pop_front();
            if let Some(e) = inner.entries.remove(&id) {
                inner.samples -= e.samples;
            }
        }
    }

    /// The open prediction `id`, unless unknown here or expired.
    pub fn get(&self, id: &str) -> Option<Arc<OpenPrediction>> {
        let mut inner = self.lock();
        self.evict(&mut inner);
        inner.entries.get(id).filter(|e| e.opened.elapsed() <= self.config.open_ttl).map(|e| e.prediction.clone())
    }

    /// Closes `id` (its outcome arrived).
    pub fn remove(&self, id: &str) {
        let mut inner = self.lock();
        if let Some(e) = inner.entries.remove(id) {
            inner.samples -= e.samples;
            inner.order.retain(|o| o != id);
        }
        metrics::gauge!("phaseshift_live_open_predictions").set(inner.entries.len() as f64);
    }

    /// The open predictions at `site`.
    fn at_site(&self, site: &str) -> Vec<Arc<OpenPrediction>> {
        let mut inner = self.lock();
        self.evict(&mut inner);
        inner.entries.values().filter(|e| e.prediction.site_id == site).map(|e| e.prediction.clone()).collect()
    }
}

/// Outcomes found in later requests (an open prediction and its futures: outcome index, target
/// index, samples), on their way to be checked and stored.
type Found = (Arc<OpenPrediction>, Vec<(usize, usize, Vec<Sample>)>);

/// Most outcomes found in requests waiting to be checked and stored; more are dropped (counted).
const FOUND_QUEUE: usize = 256;

/// The live-outcome state of a replica: its open predictions, the scorer's wake-up and config.
pub struct Outcomes {
    /// Predictions waiting for their outcome.
    pub open: OpenPredictions,
    /// Wakes the scorer when an outcome arrives.
    wake: tokio::sync::Notify,
    /// The configuration.
    pub config: LiveConfig,
    /// This replica's name in the outcomes it claims.
    replica: String,
    found: tokio::sync::mpsc::Sender<Found>,
    found_rx: Mutex<Option<tokio::sync::mpsc::Receiver<Found>>>,
}

impl Outcomes {
    /// The live state for `replica` under `config`.
    pub fn new(config: LiveConfig, replica: &str) -> Self {
        let (found, found_rx) = tokio::sync::mpsc::channel(FOUND_QUEUE);
        Outcomes {
            open: OpenPredictions::new(config),
            wake: tokio::sync::Notify::new(),
            config,
            replica: replica.to_string(),
            found,
            found_rx: Mutex::new(Some(found_rx)),
        }
    }

    /// Opens the routed prediction `answer` of `request` (seed as answered) for its outcome,
    /// after taking as outcomes the open predictions at its site that `request`'s tracks cover.
    /// Returns its id.
    fn open_prediction(
        &self,
        mut request: PredictRequest,
        routed_horizon_steps: u32,
        serving: &str,
        answer: &[TargetOutput],
        seed: u64,
    ) -> String {
        if self.config.outcomes_from_requests {
            self.outcomes_from_request(&request);
        }
        request.seed = Some(seed);
        request.format = None;
        for t in &mut request.targets {
            t.observed_future = None;
        }
        let id = new_prediction_id();
        self.open.insert(OpenPrediction {
            id: id.clone(),
            site_id: request.site_id.clone(),
            routed_horizon_steps,
            serving_checkpoint: serving.to_string(),
            answer: answer.to_vec(),
            request,
            predicted_unix_s: now_unix_s(),
        });
        id
    }

    /// Takes every open prediction at `request`'s site whose horizon `request`'s tracks now
    /// cover for at least one of its targets as its outcome, to be checked and stored.
    fn outcomes_from_request(&self, request: &PredictRequest) {
        let observed: HashMap<&str, &[Sample]> = request
            .targets
            .iter()
            .map(|t| (t.id.as_str(), t.history.as_slice()))
            .chain(request.context.tracks.iter().map(|t| (t.id.as_str(), t.samples.as_slice())))
            .collect();
        for open in self.open.at_site(&request.site_id) {
            let futures: Vec<(usize, usize, Vec<Sample>)> = open
                .request
                .targets
                .iter()
                .enumerate()
                .filter_map(|(j, t)| {
                    let last = t.history.last()?;
                    let samples = observed.get(t.id.as_str())?;
                    covered_future(samples, last.t_s, open.request.horizon_steps as usize).map(|f| (j, j, f))
                })
                .collect();
            if futures.is_empty() {
                continue;
            }
            self.open.remove(&open.id);
            if self.found.try_send((open, futures)).is_err() {
                metrics::counter!("phaseshift_live_outcomes_total", "source" => "request", "result" => "queue_full").increment(1);
            }
        }
    }
}

/// A fresh prediction id.
pub fn new_prediction_id() -> String {
    format!("pr-{:016x}", rand::random::<u64>())
}

/// One target's observed future.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetOutcome {
    /// A target id of the prediction.
    pub id: String,
    /// What it did: exactly the prediction's `horizon_steps` consecutive 10 Hz samples, from one
    /// step after its last history sample.
    #[schema(min_items = 1, max_items = 100)]
    pub observed_future: Vec<Sample>,
}

/// `POST /v1/predictions/{id}/outcome`'s body.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct OutcomeRequest {
    /// The observed futures of one or more of the prediction's targets (1–16, distinct ids).
    #[schema(min_items = 1, max_items = 16)]
    pub targets: Vec<TargetOutcome>,
}

/// `POST /v1/predictions/{id}/outcome`'s answer.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct OutcomeAccepted {
    /// The prediction.
    pub prediction_id: String,
    /// `pending`: stored, to be scored.
    pub state: OutcomeState,
    /// Targets whose futures will be scored.
    pub targets: usize,
}

impl Core {
    /// Opens the routed prediction `answer` of `request` for its outcome (after taking as
    /// outcomes the open predictions its tracks cover) and returns its id.
    pub(super) fn open_for_outcome(&self, request: PredictRequest, answer: &super::PredictResponse) -> String {
        let by = &answer.served_by;
        self.outcomes.open_prediction(request, by.routed_horizon_steps, &by.checkpoint_id, &answer.targets, answer.seed)
    }

    /// Stores what one or more targets of the open prediction `id` did, to be scored in the
    /// background against every candidate the site has: 404 for a prediction unknown here or
    /// expired, 409 for one that has its outcome, 422 naming the field of a future that is not
    /// the prediction's target or horizon, 503 while the scoring backlog is full.
    pub async fn report_outcome(&self, id: &str, outcome: OutcomeRequest) -> Result<OutcomeAccepted, ServeError> {
        let already = || Refused::conflict("id", format!("prediction {id} already has an outcome"));
        let Some(open) = self.outcomes.open.get(id) else {
            if self.registry.has_live_outcome(id).await? {
                return Err(already().into());
            }
            return Err(Refused::NotFound {
                field: "id".into(),
                message: format!(
                    "unknown prediction {id:?}: ids stay open for {} s on the replica that answered them",
                    self.outcomes.config.open_ttl.as_secs()
                ),
            }
            .into());
        };
        let invalid = |field: String, message: String| ServeError::Invalid { field, message };
        if outcome.targets.is_empty() || outcome.targets.len() > predict::MAX_TARGETS {
            return Err(invalid("targets".into(), format!("needs 1–{} targets", predict::MAX_TARGETS)));
        }
        let horizon = open.request.horizon_steps as usize;
        let mut futures = Vec::with_capacity(outcome.targets.len());
        let mut seen = HashSet::new();
        for (i, t) in outcome.targets.into_iter().enumerate() {
            let Some(j) = open.request.targets.iter().position(|p| p.id == t.id) else {
                return Err(invalid(format!("targets[{i}].id"), format!("{:?} is no target of prediction {id}", t.id)));
            };
            if !seen.insert(j) {
                return Err(invalid(format!("targets[{i}].id"), format!("duplicate target {:?}", t.id)));
            }
            if t.observed_future.len() != horizon {
                return Err(invalid(
                    format!("targets[{i}].observed_future"),
                    format!("needs exactly {horizon} samples, the prediction's horizon (got {})", t.observed_future.len()),
                ));
            }
            futures.push((i, j, t.observed_future));
        }
        if self.registry.live_backlog().await? >= self.outcomes.config.max_backlog {
            metrics::counter!("phaseshift_live_outcomes_refused_total", "reason" => "backlog_full").increment(1);
            return Err(ServeError::Unavailable {
                code: "live_backlog_full",
                message: "too many outcomes wait to be scored; retry later".into(),
                retry_after_s: 10,
            });
        }
        let stored = self.checked_outcome(&open, &futures).await?;
        if !self.registry.put_live_outcome(&stored).await? {
            return Err(already().into());
        }
        self.outcomes.open.remove(id);
        self.outcomes.wake.notify_one();
        metrics::counter!("phaseshift_live_outcomes_total", "source" => "client", "result" => "stored").increment(1);
        Ok(OutcomeAccepted { prediction_id: id.to_string(), state: OutcomeState::Pending, targets: futures.len() })
    }

    /// Validates the observed futures `futures` (outcome index, target index, samples) of `open`
    /// the way `/v1/predict` validates an observed future, and builds the outcome to store.
    async fn checked_outcome(&self, open: &OpenPrediction, futures: &[(usize, usize, Vec<Sample>)]) -> Result<LiveOutcome, ServeError> {
        let site = self.registry.ready_site(&open.site_id, "id").await?;
        let serving = self.registry.checkpoint(&open.serving_checkpoint).await?;
        let history_steps = serving.as_ref().map_or(crate::data::windows::HISTORY_STEPS, checkpoint_history_steps);
        let mut request = open.request.clone();
        for (_, j, samples) in futures {
            request.targets[*j].observed_future = Some(samples.clone());
        }
        let map = self.scene_map(&site).await?;
        let mapping = site.geometry.as_ref().map(|g| g.signal_mapping.clone()).unwrap_or_default();
        let checked = request.clone();
        let index: Vec<(usize, usize)> = futures.iter().map(|(i, j, _)| (*i, *j)).collect();
        tokio::task::spawn_blocking(move || predict::prepare(checked, map, &mapping, history_steps, 0))
            .await
            .map_err(ServeError::internal)?
            .map_err(|e| ServeError::Invalid { field: outcome_field(&e.field, &index), message: e.message })?;
        let answer: Vec<&TargetOutput> = futures.iter().map(|(_, j, _)| &open.answer[*j]).collect();
        Ok(LiveOutcome {
            id: open.id.clone(),
            site_id: open.site_id.clone(),
            routed_horizon_steps: open.routed_horizon_steps,
            serving_checkpoint: open.serving_checkpoint.clone(),
            request: serde_json::to_value(&request).map_err(ServeError::internal)?,
            answer: serde_json::to_value(answer).map_err(ServeError::internal)?,
            predicted_unix_s: open.predicted_unix_s,
        })
    }

    /// Checks and stores the outcomes found in later requests, one at a time.
    async fn store_found(&self, mut found: tokio::sync::mpsc::Receiver<Found>) {
        while let Some((open, futures)) = found.recv().await {
            let stored = async {
                let outcome = self.checked_outcome(&open, &futures).await?;
                if self.registry.live_backlog().await? >= self.outcomes.config.max_backlog {
                    return Ok::<_, ServeError>("backlog_full");
                }
                Ok(if self.registry.put_live_outcome(&outcome).await? { "stored" } else { "duplicate" })
            };
            let result = stored.await.unwrap_or_else(|e| {
                tracing::debug!(prediction = %open.id, error = %e, "a later request's track is no usable outcome");
                "invalid"
            });
            metrics::counter!("phaseshift_live_outcomes_total", "source" => "request", "result" => result).increment(1);
            if result == "stored" {
                self.outcomes.wake.notify_one();
            }
        }
    }
}

/// `targets[j].observed_future…` of the prediction as the outcome body's `targets[i].observed_future…`.
fn outcome_field(field: &str, index: &[(usize, usize)]) -> String {
    for &(i, j) in index {
        if let Some(rest) = field.strip_prefix(&format!("targets[{j}].observed_future")) {
            return format!("targets[{i}].observed_future{rest}");
        }
    }
    field.to_string()
}

/// The `horizon_steps` samples of `samples` on consecutive 10 Hz steps after `last_t_s`, if all
/// are there.
fn covered_future(samples: &[Sample], last_t_s: f64, horizon_steps: usize) -> Option<Vec<Sample>> {
    let start = samples.iter().position(|s| (s.t_s - last_t_s - DT_S).abs() <= 0.01 * DT_S)?;
    let future = samples.get(start..start + horizon_steps)?;
    let consecutive = future.windows(2).all(|w| (w[1].t_s - w[0].t_s - DT_S).abs() <= 0.01 * DT_S);
    consecutive.then(|| future.to_vec())
}
