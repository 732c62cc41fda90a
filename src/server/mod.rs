//! The HTTP service: a thin axum adapter over the library (the serving core [`crate::serve`],
//! the registry with its routing and jobs).
//!
//! * [`routes`]: the handlers, utoipa-annotated; [`openapi`]: the spec and the docs page;
//! * [`error`]: the `{error: {code, message, field}}` shape and the strict JSON extractor;
//! * [`auth`]: API keys on every mutating route (401 missing, 403 wrong);
//! * [`oip`]: the Open Inference Protocol v2 over REST (`/v2`), on the same prediction core;
//! * [`grpc`]: the same core over gRPC on its own port (the protocol's `GRPCInferenceService`,
//!   `phaseshift.v1`, `grpc.health.v1`);
//! * [`viewer`]: the built-in browser viewer at `/viewer`, a client of `/v1`;
//! * [`stream`]: live feeds a dashboard posts to and the server-sent prediction streams it
//!   subscribes to (the buffers and tasks are [`crate::serve::stream`]'s).
//!
//! Prediction ids, the outcomes reported after them and their background scoring are the
//! serving core's ([`crate::serve::outcomes`]).

pub mod auth;
pub mod error;
pub mod geojson;
pub mod grpc;
pub mod oip;
pub mod openapi;
pub mod routes;
pub mod stream;
pub mod upload;
pub mod viewer;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use axum::Router;
use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::Response;
use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};
use serde::Serialize;
use utoipa::ToSchema;

use crate::registry::jobs::{JobRunner, JobStore, QueueConfig};
use crate::registry::work::{self, Work};
use crate::registry::{Registry, RoutingPolicy};
use crate::serve::Core;
use crate::serve::batcher::BatchConfig;
use crate::serve::stream::Streams;

/// Everything `serve` is configured with.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Address to listen on.
    pub addr: SocketAddr,
    /// Address gRPC listens on; none serves REST only.
    pub grpc_addr: Option<SocketAddr>,
    /// This replica's data directory (the SQLite registry and objects by default; the cache of a
    /// remote store and fine-tune runs always).
    pub data_dir: PathBuf,
    /// The registry database (`sqlite://…` or `postgres://…`); default SQLite in `data_dir`.
    pub database_url: Option<String>,
    /// The checkpoint and recording store (`file:///…` or `s3://bucket/prefix`); default `data_dir`.
    pub object_store_url: Option<String>,
    /// How this replica takes part in the shared job queue.
    pub queue: QueueConfig,
    /// Shipped checkpoints and site geometries imported on start.
    pub models_dir: PathBuf,
    /// Accepted API keys for mutating routes; none disables mutations.
    pub api_keys: Vec<String>,
    /// The batching queue.
    pub batch: BatchConfig,
    /// The routing policy.
    pub policy: RoutingPolicy,
    /// Job workers.
    pub job_workers: usize,
    /// Deadline of one prediction, queue wait included.
    pub predict_deadline: Duration,
    /// Limit of any request.
    pub request_timeout: Duration,
    /// Live outcomes: open predictions, scoring share, retention.
    pub live: crate::serve::outcomes::LiveConfig,
    /// Prediction streams' queues and keep-alives.
    pub stream: crate::serve::stream::StreamConfig,
}

impl ServeConfig {
    /// Defaults for `addr` and `data_dir` (models under `models/`, no keys, no gRPC).
    pub fn new(addr: SocketAddr, data_dir: PathBuf) -> Self {
        ServeConfig {
            addr,
            grpc_addr: None,
            data_dir,
            database_url: None,
            object_store_url: None,
            queue: QueueConfig::new(),
            models_dir: PathBuf::from("models"),
            api_keys: Vec::new(),
            batch: BatchConfig::default(),
            policy: RoutingPolicy::default(),
            job_workers: 1,
            predict_deadline: Duration::from_secs(10),
            request_timeout: Duration::from_secs(30),
            live: crate::serve::outcomes::LiveConfig::default(),
            stream: crate::serve::stream::StreamConfig::default(),
        }
    }
}

/// Liveness answer of `GET /health`.
#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// Always `"ok"` while the process serves requests.
    pub status: &'static str,
    /// The crate version that is serving.
    pub version: &'static str,
}

/// The shared state of the handlers.
pub struct AppState {
    /// The registry.
    pub registry: Registry,
    /// The job pool.
    pub jobs: JobRunner,
    /// Accepted API keys.
    pub api_keys: Vec<String>,
    /// The serving core: routing, the loaded models behind their batching queues, the maps,
    /// the predictions open for their outcome.
    pub core: Arc<Core>,
    /// Prediction deadline.
    pub predict_deadline: Duration,
    /// The Prometheus recorder.
    pub metrics: PrometheusHandle,
    /// Live buffers and prediction streams.
    pub streams: Arc<Streams>,
}

/// The process-wide Prometheus recorder (installed once).
pub fn metrics_handle() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let seconds = [0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0];
            let builder = PrometheusBuilder::new().set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &seconds).and_then(|b| {
                b.set_buckets_for_metric(Matcher::Prefix("phaseshift_predict_batch".into()), &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0])
            });
            match builder.and_then(|b| b.install_recorder()) {
                Ok(handle) => handle,
                Err(e) => {
                    tracing::warn!(error = %e, "metrics recorder not installed; /metrics is local only");
                    PrometheusBuilder::new().build_recorder().handle()
                }
            }
        })
        .clone()
}

/// Opens the registry, imports the shipped models, recovers and starts the job pool: the state
/// the router serves.
pub async fn build_state(config: &ServeConfig) -> anyhow::Result<Arc<AppState>> {
    let registry = Registry::connect(&config.data_dir, config.database_url.as_deref(), config.object_store_url.as_deref()).await?;
    let imported = registry.import_shipped(&config.models_dir).await?;
    if !imported.checkpoints.is_empty() || !imported.sites.is_empty() {
        tracing::info!(checkpoints = ?imported.checkpoints, sites = ?imported.sites, "imported shipped models");
        for site in &imported.sites {
            registry.reroute(site, &config.policy).await?;
        }
    }
    let recovered = registry.recover_live_claims().await?;
    if recovered > 0 {
        tracing::info!(outcomes = recovered, "live outcomes interrupted while scoring are pending again");
    }
    let work = Arc::new(Work { registry: registry.clone(), policy: config.policy.clone() });
    let jobs = JobRunner::start(JobStore::new(registry.clone()), config.job_workers, work::body(work), config.queue.clone()).await?;
    tracing::info!(replica = %config.queue.replica_id, backend = ?registry.backend(), objects = %registry.blobs().url(), "registry open");
    if config.api_keys.is_empty() {
        tracing::warn!("no API keys configured (PHASESHIFT_API_KEYS): mutating routes answer 401");
    }
    let core = Arc::new(Core::new(registry.clone(), config.policy.clone(), config.batch, config.live, &config.queue.replica_id));
    core.spawn_scorer();
    let state = Arc::new(AppState {
        streams: Arc::new(Streams::new(core.clone(), config.stream, config.predict_deadline)),
        core,
        registry,
        jobs,
        api_keys: config.api_keys.clone(),
        predict_deadline: config.predict_deadline,
        metrics: metrics_handle(),
    });
    Ok(state)
}

/// Counts and times every request by matched route and status.
async fn track_metrics(req: Request, next: Next) -> Response {
    let route = req.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string()).unwrap_or_else(|| "unmatched".into());
    let method = req.method().to_string();
    let started = Instant::now();
    let response = next.run(req).await;
    let status = response.status().as_u16().to_string();
    metrics::counter!("phaseshift_http_requests_total", "route" => route.clone(), "method" => method.clone(), "status" => status)
        .increment(1);
    metrics::histogram!("phaseshift_http_request_duration_seconds", "route" => route, "method" => method)
        .record(started.elapsed().as_secs_f64());
    response
}

/// The service's routes over `state`, with limits, timeouts and metrics.
pub fn router(state: Arc<AppState>, request_timeout: Duration) -> Router {
    routes::routes()
        .merge(stream::routes())
        .merge(oip::routes())
        .merge(viewer::routes())
        .merge(openapi::docs())
        .fallback(routes::not_found)
        .layer(axum::middleware::from_fn(track_metrics))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(axum::http::StatusCode::REQUEST_TIMEOUT, request_timeout))
        .with_state(state)
}

/// Serves the service on `config.addr` (and gRPC on `config.grpc_addr`) until SIGINT or
/// SIGTERM, then drains in-flight requests of both.
pub async fn serve(config: ServeConfig) -> anyhow::Result<()> {
    use anyhow::Context;
    let state = build_state(&config).await?;
    let listener = tokio::net::TcpListener::bind(config.addr).await.with_context(|| format!("binding {}", config.addr))?;
    let grpc_listener = match config.grpc_addr {
        Some(addr) => Some(tokio::net::TcpListener::bind(addr).await.with_context(|| format!("binding gRPC on {addr}"))?),
        None => None,
    };
    tracing::info!(addr = %listener.local_addr()?, data_dir = %config.data_dir.display(), "serving");
    let (stop, stopped) = tokio::sync::watch::channel(false);
    let for_streams = state.clone();
    tokio::spawn(async move {
        shutdown_signal().await;
        // Streams never end by themselves: end them, or the drain below would wait for ever.
        for_streams.streams.close();
        let _ = stop.send(true);
    });
    let until_stopped = |mut stopped: tokio::sync::watch::Receiver<bool>| async move {
        let _ = stopped.wait_for(|s| *s).await;
    };
    let http = axum::serve(listener, router(state.clone(), config.request_timeout)).with_graceful_shutdown(until_stopped(stopped.clone()));
    let grpc = async {
        match grpc_listener {
            Some(l) => grpc::serve(l, state.clone(), config.request_timeout, until_stopped(stopped.clone())).await,
            None => Ok(()),
        }
    };
    tokio::try_join!(async { http.await.context("serving HTTP") }, grpc)?;
    Ok(())
}

/// Gauges of job states, refreshed on each scrape.
async fn refresh_job_gauges(State(state): State<Arc<AppState>>) {
    if let Ok(counts) = state.jobs.store().counts().await {
        for s in crate::registry::JobState::ALL {
            metrics::gauge!("phaseshift_jobs", "state" => s.as_str()).set(*counts.get(&s).unwrap_or(&0) as f64);
        }
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = terminate => {},
    }
    tracing::info!("shutting down: draining in-flight requests");
}
