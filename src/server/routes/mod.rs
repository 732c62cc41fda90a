//! The handlers: parse and check the request, call the library, shape the answer. One file per
//! resource; here the router, the probes and what the handlers share.

mod checkpoints;
mod jobs;
mod prediction;
mod sites;

pub use checkpoints::*;
pub use jobs::*;
pub use prediction::*;
pub use sites::*;

use std::sync::Arc;
use std::time::Instant;

use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::auth::ApiKey;
use super::error::{ApiError, ErrorBody, JsonBody, parse_json};
use super::geojson;
use super::{AppState, Health};
use crate::data::repair::{self, IngestReport, RepairConfig};
use crate::data::{CanonicalSignal, ImportError, Recording, Track};
use crate::geometry::SiteGeometry;
use crate::geometry::geo::GeoOrigin;
use crate::registry::live::OutcomeView;
use crate::registry::work::JobParams;
use crate::registry::{self, CheckpointRecord, Decision, JobKind, JobRecord, JobState, Objective, Regime, SiteRecord};
use crate::serve::outcomes::{OutcomeAccepted, OutcomeRequest};
use crate::serve::predict::{self, PredictRequest};
use crate::serve::{PredictResponse, Serving};

/// Body limits per route.
pub const PREDICT_BODY_LIMIT: usize = 4 << 20;
/// Site registration in JSON carries its tracks in the body, parsed in memory.
pub const SITES_BODY_LIMIT: usize = 64 << 20;
/// Site registration as a multipart form (SUMO, SinD files): streamed to disk, so larger.
pub const UPLOAD_BODY_LIMIT: usize = 1 << 30;
/// Job submissions are small.
pub const JOBS_BODY_LIMIT: usize = 64 << 10;

type AppResult<T> = Result<T, ApiError>;
type St = State<Arc<AppState>>;

/// The `/health`, `/ready`, `/metrics` and `/v1` routes.
#[allow(deprecated)] // `DELETE /v1/jobs/{id}` is still served.
pub fn routes() -> Router<Arc<AppState>> {
    use axum::extract::DefaultBodyLimit;
    Router::new()
        .route("/health", get(health))
        .route("/ready", get(ready))
        .route("/metrics", get(metrics_text))
        .route("/v1/sites", post(register_site).get(list_sites).layer(DefaultBodyLimit::max(UPLOAD_BODY_LIMIT)))
        .route("/v1/sites/{id}", get(get_site))
        .route("/v1/sites/{id}/tracks", post(add_site_tracks).layer(DefaultBodyLimit::max(UPLOAD_BODY_LIMIT)))
        .route("/v1/sites/{id}/routing", get(get_routing))
        .route("/v1/sites/{id}/recording", get(get_recording))
        .route("/v1/predict", post(predict_route).layer(DefaultBodyLimit::max(PREDICT_BODY_LIMIT)))
        .route("/v1/predictions/{id}/outcome", post(post_outcome).get(get_outcome).layer(DefaultBodyLimit::max(PREDICT_BODY_LIMIT)))
        .route("/v1/checkpoints", get(list_checkpoints))
        .route("/v1/checkpoints/{id}", get(get_checkpoint))
        .route("/v1/jobs", post(submit_job).get(list_jobs).layer(DefaultBodyLimit::max(JOBS_BODY_LIMIT)))
        .route("/v1/jobs/{id}", get(get_job).delete(cancel_job_deprecated))
        .route("/v1/jobs/{id}/cancel", post(cancel_job))
}

/// JSON 404 for every unknown path.
pub async fn not_found(req: Request) -> ApiError {
    ApiError { field: Some("path".into()), ..ApiError::new(StatusCode::NOT_FOUND, "not_found", format!("no route {}", req.uri().path())) }
}

/// Liveness.
#[utoipa::path(get, path = "/health", tag = "operations", responses((status = 200, body = Health)))]
pub async fn health() -> Json<Health> {
    Json(Health { status: "ok", version: env!("CARGO_PKG_VERSION") })
}

/// Readiness answer.
#[derive(Debug, Serialize, ToSchema)]
pub struct Readiness {
    /// Whether predictions can be served.
    pub ready: bool,
    /// The registry answers.
    pub registry: bool,
    /// Registered checkpoints.
    pub checkpoints: usize,
    /// Checkpoints loaded for serving.
    pub loaded_models: usize,
    /// What is missing, when not ready.
    pub reasons: Vec<String>,
}

/// Readiness: the registry answers and a model is loaded (the newest pooled checkpoint is
/// loaded on the first readiness check).
#[utoipa::path(get, path = "/ready", tag = "operations", responses((status = 200, body = Readiness), (status = 503, body = Readiness)))]
pub async fn ready(State(state): St) -> Response {
    let readiness = readiness(&state).await;
    let status = if readiness.ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    (status, Json(readiness)).into_response()
}

/// Whether predictions can be served: the registry answers and a model is loaded (the newest
/// pooled checkpoint is loaded on the first check). Shared by `/ready` and `/v2/health/ready`.
pub(crate) async fn readiness(state: &AppState) -> Readiness {
    // A probe must answer fast: a registry that does not answer within 2 s is not ready.
    let registry_ok = tokio::time::timeout(std::time::Duration::from_secs(2), state.registry.ping()).await.unwrap_or(false);
    let mut checkpoints = if registry_ok { state.registry.checkpoints().await.unwrap_or_default() } else { Vec::new() };
    checkpoints.retain(|c| c.regime != Regime::Physics);
    let mut reasons = Vec::new();
    if !registry_ok {
        reasons.push("the registry (database or object store) does not answer".to_string());
    } else if checkpoints.is_empty() {
        reasons.push("no checkpoint is registered (ship one under models/)".to_string());
    } else if state.core.loaded_models().await == 0 {
        let default = checkpoints.iter().rev().find(|c| c.regime == Regime::Pooled).unwrap_or(&checkpoints[checkpoints.len() - 1]);
        if let Err(e) = state.core.batcher(default).await {
            reasons.push(e.to_string());
        }
    }
    let loaded_models = state.core.loaded_models().await;
    let ready = reasons.is_empty() && loaded_models > 0;
    Readiness { ready, registry: registry_ok, checkpoints: checkpoints.len(), loaded_models, reasons }
}

/// Prometheus metrics.
#[utoipa::path(get, path = "/metrics", tag = "operations", responses((status = 200, description = "Prometheus text format", content_type = "text/plain")))]
pub async fn metrics_text(state: St) -> Response {
    let handle = state.0.metrics.clone();
    super::refresh_job_gauges(state).await;
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], handle.render()).into_response()
}

impl<T: serde::de::DeserializeOwned> JsonBody<T> {
    /// The body parsed as axum would, for a handler that has already read the request's headers.
    async fn from_request_checked(req: Request, state: &Arc<AppState>) -> AppResult<Self> {
        <Self as axum::extract::FromRequest<Arc<AppState>>>::from_request(req, state).await
    }
}
