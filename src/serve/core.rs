//! The serving core: which checkpoint answers a prediction at a site and horizon, the caches of
//! loaded models (each behind its batching queue) and built scene maps, and one prediction from
//! a parsed request to its answer. It knows no HTTP: the REST routes, the Open Inference
//! Protocol, gRPC, the prediction streams and the live-outcome scorer all call
//! [`Core::predict`], and map a [`ServeError`] to their own status codes.

use std::num::NonZeroUsize;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use lru::LruCache;
use serde::Serialize;
use utoipa::ToSchema;

use super::batcher::{BatchConfig, BatchError, Batcher};
use super::outcomes::{LiveConfig, Outcomes};
use super::predict::{self, PredictRequest, Prepared, TargetOutput};
use crate::data::hints::HintWarning;
use crate::data::windows::HISTORY_STEPS;
use crate::harmonize::HarmonizeConfig;
use crate::harmonize::map::SceneMap;
use crate::registry::admission::Refused;
use crate::registry::{self, CheckpointRecord, Regime, Registry, RegistryError, RoutingPolicy, SiteRecord};

/// Most checkpoints whose model a replica keeps loaded (a `cpu`-preset model is about 0.6 MB,
/// a `paper` one about 25 MB).
pub const MODEL_CACHE_CAPACITY: NonZeroUsize = nonzero(32);
/// Most sites whose scene map a replica keeps built (a few hundred kilobytes each).
pub const MAP_CACHE_CAPACITY: NonZeroUsize = nonzero(256);

/// `n` as a cache capacity, evaluated at compile time (0 would become 1).
const fn nonzero(n: usize) -> NonZeroUsize {
    match NonZeroUsize::new(n) {
        Some(n) => n,
        None => NonZeroUsize::MIN,
    }
}

/// Why a prediction was not answered.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// A field of the request breaks a rule (the field's JSON path).
    #[error("{field}: {message}")]
    Invalid {
        /// The offending field.
        field: String,
        /// What is wrong with it.
        message: String,
    },
    /// Not now: a full queue, a passed deadline, a checkpoint that does not load, no
    /// checkpoint for the site. Worth retrying after `retry_after_s`.
    #[error("{message}")]
    Unavailable {
        /// A stable machine-readable code (`queue_full`, `deadline_exceeded`, ...).
        code: &'static str,
        /// What happened.
        message: String,
        /// Seconds after which a retry may succeed.
        retry_after_s: u32,
    },
    /// A registry rule refused the request (an unknown or unready site, an outcome for an
    /// unknown or closed prediction).
    #[error(transparent)]
    Refused(#[from] Refused),
    /// The registry failed.
    #[error(transparent)]
    Registry(#[from] RegistryError),
    /// A broken invariant (a ready site without geometry, a lost inference thread).
    #[error("{0}")]
    Internal(String),
}

/// What went wrong, as a client is told: the body of every API error and the data of a
/// stream's `error` event.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Machine-readable code (`invalid_field`, `not_found`, `unauthorized`, ...).
    pub code: String,
    /// Human-readable explanation.
    pub message: String,
    /// JSON path of the offending field, when one is to blame.
    pub field: Option<String>,
}

impl ServeError {
    pub(super) fn internal(e: impl std::fmt::Display) -> Self {
        ServeError::Internal(e.to_string())
    }

    /// Whether it is the server's fault (logged; the client learns only that it happened).
    pub fn is_internal(&self) -> bool {
        match self {
            ServeError::Internal(_) => true,
            ServeError::Registry(e) | ServeError::Refused(Refused::Registry(e)) => !e.is_unavailable(),
            _ => false,
        }
    }

    /// Seconds after which a retry may succeed, for a "not now".
    pub fn retry_after_s(&self) -> Option<u32> {
        match self {
            ServeError::Unavailable { retry_after_s, .. } => Some(*retry_after_s),
            ServeError::Registry(e) | ServeError::Refused(Refused::Registry(e)) if e.is_unavailable() => Some(5),
            _ => None,
        }
    }

    /// Its stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            ServeError::Invalid { .. } | ServeError::Refused(Refused::Invalid { .. }) => "invalid_field",
            ServeError::Refused(Refused::NotFound { .. }) => "not_found",
            ServeError::Refused(Refused::Conflict { .. }) => "conflict",
            ServeError::Unavailable { code, .. } => code,
            _ if self.retry_after_s().is_some() => "registry_unavailable",
            _ => "internal",
        }
    }

    /// What the client is told: the code, the message (none of an internal error's detail) and
    /// the offending field.
    pub fn detail(&self) -> ErrorDetail {
        let field = match self {
            ServeError::Invalid { field, .. }
            | ServeError::Refused(Refused::Invalid { field, .. } | Refused::NotFound { field, .. } | Refused::Conflict { field, .. }) => {
                Some(field.clone())
            }
            _ => None,
        };
        let message = match self {
            ServeError::Invalid { message, .. }
            | ServeError::Unavailable { message, .. }
            | ServeError::Refused(
                Refused::Invalid { message, .. } | Refused::NotFound { message, .. } | Refused::Conflict { message, .. },
            ) => message.clone(),
            _ if self.is_internal() => "internal error (logged)".to_string(),
            _ => "the registry database does not answer; retry shortly".to_string(),
        };
        ErrorDetail { code: self.code().to_string(), message, field }
    }

    fn model_unavailable(checkpoint: &CheckpointRecord, e: impl std::fmt::Display) -> Self {
        ServeError::Unavailable {
            code: "model_unavailable",
            message: format!("checkpoint {} does not load: {e}", checkpoint.id),
            retry_after_s: 30,
        }
    }
}

impl From<predict::FieldError> for ServeError {
    fn from(e: predict::FieldError) -> Self {
        ServeError::Invalid { field: e.field, message: e.message }
    }
}

/// How a prediction's checkpoint is chosen.
pub enum Serving {
    /// The site's routing decision for the request's horizon (`/v1/predict`, OIP `site-{id}`),
    /// the prediction to be kept open for its outcome.
    Routed,
    /// The site's routing decision, for a stream update: not kept open (a stream at 10 Hz would
    /// crowd clients' own predictions out of the bounded open store).
    Streamed,
    /// This checkpoint, whatever routing says (OIP models named by checkpoint, shadow scoring).
    Named(CheckpointRecord),
}

/// Which checkpoint served a prediction, and why.
#[derive(Debug, Serialize, ToSchema)]
pub struct ServedBy {
    /// The checkpoint.
    pub checkpoint_id: String,
    /// Its regime.
    pub regime: Regime,
    /// The routing horizon the decision was made for (the smallest evaluated horizon ≥ the
    /// request's).
    pub routed_horizon_steps: u32,
    /// The routing decision's reason.
    pub reason: String,
}

/// `POST /v1/predict`'s answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct PredictResponse {
    /// The site.
    pub site_id: String,
    /// Generated steps.
    pub horizon_steps: u32,
    /// Samples per target.
    pub samples: u32,
    /// The request's seed (drawn when it gave none).
    pub seed: u64,
    /// Which checkpoint served, and why.
    pub served_by: ServedBy,
    /// The prediction's id, for reporting what happened (`POST /v1/predictions/{id}/outcome`);
    /// routed predictions only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub prediction_id: Option<String>,
    /// One entry per target, in request order.
    pub targets: Vec<TargetOutput>,
    /// Speed or heading hints that disagreed with their track's positions and were ignored
    /// (derived from positions instead); absent when none.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<HintWarning>,
}

/// The serving core of one replica.
pub struct Core {
    pub(super) registry: Registry,
    pub(super) policy: RoutingPolicy,
    batch: BatchConfig,
    models: tokio::sync::Mutex<LruCache<String, Arc<Batcher>>>,
    maps: Mutex<LruCache<String, (i64, Arc<SceneMap>)>>,
    pub(super) outcomes: Outcomes,
}

/// The routing horizon of a request for `horizon_steps`: the smallest horizon the policy
/// evaluates at or above it, else the longest one.
pub fn routed_horizon(policy: &RoutingPolicy, horizon_steps: u32) -> u32 {
    let mut hs = policy.horizons_steps.clone();
    hs.sort_unstable();
    hs.iter().copied().find(|&h| h >= horizon_steps).or_else(|| hs.last().copied()).unwrap_or(horizon_steps)
}

/// The history length T_h a checkpoint was trained with ([`HISTORY_STEPS`] when its metadata
/// is silent).
pub fn checkpoint_history_steps(checkpoint: &CheckpointRecord) -> usize {
    checkpoint.meta.pointer("/config/history_steps").and_then(|v| v.as_u64()).map_or(HISTORY_STEPS, |h| h as usize)
}

impl Core {
    /// A core of `replica` over `registry` with empty caches of [`MODEL_CACHE_CAPACITY`] models
    /// and [`MAP_CACHE_CAPACITY`] maps, and no open prediction; its live-outcome scorer starts
    /// with [`Core::spawn_scorer`].
    pub fn new(registry: Registry, policy: RoutingPolicy, batch: BatchConfig, live: LiveConfig, replica: &str) -> Self {
        Core {
            registry,
            policy,
            batch,
            models: tokio::sync::Mutex::new(LruCache::new(MODEL_CACHE_CAPACITY)),
            maps: Mutex::new(LruCache::new(MAP_CACHE_CAPACITY)),
            outcomes: Outcomes::new(live, replica),
        }
    }

    /// The registry it serves from.
    pub fn registry(&self) -> &Registry {
        &self.registry
    }

    /// The live-outcome configuration it keeps predictions open under.
    pub fn live_config(&self) -> &LiveConfig {
        &self.outcomes.config
    }

    /// The routing policy it serves under.
    pub fn policy(&self) -> &RoutingPolicy {
        &self.policy
    }

    /// How many checkpoints have their model loaded.
    pub async fn loaded_models(&self) -> usize {
        self.models.lock().await.len()
    }

    /// The scene map of the ready `site`, built on a blocking thread when its geometry changed.
    pub async fn scene_map(&self, site: &SiteRecord) -> Result<Arc<SceneMap>, ServeError> {
        if let Some((updated, map)) = self.maps.lock().expect("map cache").get(&site.id)
            && *updated == site.updated_unix_s
        {
            return Ok(map.clone());
        }
        let geometry = site.geometry.clone().ok_or_else(|| ServeError::internal("ready site without geometry"))?;
        let map =
            tokio::task::spawn_blocking(move || Arc::new(SceneMap::from_geometry(&geometry, HarmonizeConfig::default().map_radius_m)))
                .await
                .map_err(ServeError::internal)?;
        self.maps.lock().expect("map cache").put(site.id.clone(), (site.updated_unix_s, map.clone()));
        Ok(map)
    }

    /// The queue of `checkpoint`, its model loaded on a blocking thread the first time.
    pub async fn batcher(&self, checkpoint: &CheckpointRecord) -> Result<Arc<Batcher>, ServeError> {
        let mut models = self.models.lock().await;
        if let Some(b) = models.get(&checkpoint.id) {
            return Ok(b.clone());
        }
        let base = self.registry.checkpoint_files(checkpoint).await.map_err(|e| ServeError::model_unavailable(checkpoint, e))?;
        let model = tokio::task::spawn_blocking(move || crate::checkpoint::load_for_serving(&base))
            .await
            .map_err(ServeError::internal)?
            .map_err(|e| ServeError::model_unavailable(checkpoint, e))?;
        let batcher = Arc::new(Batcher::start(&checkpoint.id, model, self.batch).map_err(ServeError::internal)?);
        models.put(checkpoint.id.clone(), batcher.clone());
        Ok(batcher)
    }

    /// The checkpoint routing picks for `site` at `routed` steps, with the decision's reason;
    /// a site with no decision yet is routed first.
    async fn routed_checkpoint(&self, site: &SiteRecord, routed: u32) -> Result<(CheckpointRecord, String), ServeError> {
        let decision =
            match self.registry.decisions(&site.id).await?.into_iter().find(|d| d.horizon_steps == routed) {
                Some(d) => d,
                None => self.registry.reroute(&site.id, &self.policy).await?.into_iter().find(|d| d.horizon_steps == routed).ok_or_else(
                    || ServeError::Unavailable {
                        code: "no_checkpoint",
                        message: "no checkpoint is registered to serve this site".into(),
                        retry_after_s: 60,
                    },
                )?,
            };
        let checkpoint = self
            .registry
            .checkpoint(&decision.checkpoint_id)
            .await?
            .ok_or_else(|| ServeError::Internal(format!("routing names unknown checkpoint {}", decision.checkpoint_id)))?;
        Ok((checkpoint, decision.reason))
    }

    /// Picks the checkpoint, validates and prepares `request` at the ready `site`, and samples
    /// it on the checkpoint's batching queue (or the physics sampler) before `deadline`; a
    /// [`Serving::Routed`] prediction is kept open for its outcome ([`super::outcomes`]) and
    /// answered with its id.
    pub async fn predict(
        &self,
        site: SiteRecord,
        request: PredictRequest,
        serving: Serving,
        deadline: Instant,
    ) -> Result<PredictResponse, ServeError> {
        let routed = routed_horizon(&self.policy, request.horizon_steps);
        let routed_request = matches!(serving, Serving::Routed).then(|| request.clone());
        let (checkpoint, reason) = match serving {
            Serving::Named(checkpoint) => (checkpoint, "named in the request".to_string()),
            Serving::Routed | Serving::Streamed => self.routed_checkpoint(&site, routed).await?,
        };
        let batcher = if checkpoint.regime == Regime::Physics { None } else { Some(self.batcher(&checkpoint).await?) };
        let map = self.scene_map(&site).await?;
        let mapping = site.geometry.as_ref().map(|g| g.signal_mapping.clone()).unwrap_or_default();
        let history_steps = checkpoint_history_steps(&checkpoint);
        let drawn: u64 = rand::random();
        let (horizon_steps, samples) = (request.horizon_steps, request.samples);
        let prepared = tokio::task::spawn_blocking(move || predict::prepare(request, map, &mapping, history_steps, drawn))
            .await
            .map_err(ServeError::internal)??;
        let (seed, warnings) = (prepared.seed, prepared.warnings.clone());
        let targets = match batcher {
            None => self.predict_physics(&site, &checkpoint.id, prepared).await?,
            Some(batcher) => batcher.predict(prepared, deadline).await.map_err(|e| match e {
                BatchError::QueueFull => ServeError::Unavailable { code: "queue_full", message: e.to_string(), retry_after_s: 1 },
                BatchError::DeadlineExceeded => {
                    ServeError::Unavailable { code: "deadline_exceeded", message: e.to_string(), retry_after_s: 1 }
                }
                BatchError::Inference(_) | BatchError::Stopped => ServeError::internal(e),
            })?,
        };
        let served_by = ServedBy { checkpoint_id: checkpoint.id, regime: checkpoint.regime, routed_horizon_steps: routed, reason };
        let mut answer =
            PredictResponse { site_id: site.id, horizon_steps, samples, seed, served_by, prediction_id: None, targets, warnings };
        if let Some(request) = routed_request {
            answer.prediction_id = Some(self.open_for_outcome(request, &answer));
        }
        Ok(answer)
    }

    /// Samples `prepared` with physics candidate `id` at `site` (its IDM calibration read when needed).
    async fn predict_physics(&self, site: &SiteRecord, id: &str, prepared: Prepared) -> Result<Vec<TargetOutput>, ServeError> {
        let calibration = if id == registry::physics::IDM_ID { self.registry.idm_calibration(&site.id).await? } else { None };
        let geometry = site.geometry.clone().ok_or_else(|| ServeError::internal("ready site without geometry"))?;
        let id = id.to_string();
        tokio::task::spawn_blocking(move || {
            let model = registry::physics::sampler(&id, calibration.as_ref()).map_err(ServeError::internal)?;
            super::physics::run(&prepared, &geometry, model).map_err(ServeError::from)
        })
        .await
        .map_err(ServeError::internal)?
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_request_is_routed_at_the_smallest_evaluated_horizon_that_covers_it() {
        let policy = RoutingPolicy { horizons_steps: vec![100, 20, 50], ..RoutingPolicy::default() };
        assert_eq!([1, 20, 21, 50, 99, 100, 120].map(|h| routed_horizon(&policy, h)), [20, 20, 50, 50, 100, 100, 100]);
    }
}
