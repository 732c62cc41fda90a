//! gRPC beside REST, from the same binary on its own port, over the same [`AppState`] (registry,
//! job pool, batching queues, API keys, limits): the Open Inference Protocol's
//! `inference.GRPCInferenceService` (`inference.rs`), PhaseShift's `phaseshift.v1.PhaseShift`
//! mirroring `/v1` (`v1.rs`), and `grpc.health.v1` (tonic-health) following `/ready`.
//!
//! The protos are committed under `proto/` and compiled by `build.rs`; the generated messages,
//! servers and clients are [`proto`]. Errors are the shared core's, as gRPC statuses whose
//! message starts with the offending field ([`code_of`]).

mod inference;
mod v1;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::http::StatusCode;
use tonic::server::NamedService;
use tonic::transport::Server;
use tonic::transport::server::TcpIncoming;
use tonic::{Code, Status};

use super::AppState;
use super::error::ApiError;
use super::oip::OipError;
use super::routes::{self, PREDICT_BODY_LIMIT, SITES_BODY_LIMIT};
use proto::inference::grpc_inference_service_server::GrpcInferenceServiceServer;
use proto::phaseshift_v1::phase_shift_server::PhaseShiftServer;

/// The code `build.rs` generates from `proto/`: messages, servers and clients.
pub mod proto {
    /// `inference`: the Open Inference Protocol (`proto/inference/open_inference_grpc.proto`).
    #[allow(missing_docs, clippy::all)]
    pub mod inference {
        tonic::include_proto!("inference");
    }
    /// `phaseshift.v1`: PhaseShift's `/v1` (`proto/phaseshift/v1/phaseshift.proto`).
    #[allow(missing_docs, clippy::all)]
    pub mod phaseshift_v1 {
        tonic::include_proto!("phaseshift.v1");
    }
}

/// How often `grpc.health.v1` re-reads readiness (the checks of `/ready`).
const HEALTH_REFRESH: Duration = Duration::from_secs(5);

/// The gRPC code of an HTTP status the shared core answers with: bad input (400, 415, 422)
/// `InvalidArgument`, 401 `Unauthenticated`, 403 `PermissionDenied`, 404 `NotFound`, 409
/// `FailedPrecondition`, 413 `ResourceExhausted`, 408 `DeadlineExceeded`, 503 (queue full,
/// deadline passed, model or registry unavailable) `Unavailable`, 500 `Internal`.
pub fn code_of(status: StatusCode) -> Code {
    match status.as_u16() {
        400 | 415 | 422 => Code::InvalidArgument,
        401 => Code::Unauthenticated,
        403 => Code::PermissionDenied,
        404 => Code::NotFound,
        408 => Code::DeadlineExceeded,
        409 => Code::FailedPrecondition,
        413 => Code::ResourceExhausted,
        500 => Code::Internal,
        503 => Code::Unavailable,
        _ => Code::Unknown,
    }
}

/// A status with `message`, and the `retry-after` (seconds) metadata of a 503.
fn status(http: StatusCode, message: String, retry_after_s: Option<u32>) -> Status {
    let mut status = Status::new(code_of(http), message);
    if let Some(s) = retry_after_s {
        status.metadata_mut().insert("retry-after", s.into());
    }
    status
}

impl From<ApiError> for Status {
    /// `<field>: <message>` (the field in the JSON body's path) with the mapped code.
    fn from(e: ApiError) -> Self {
        let message = match e.field {
            Some(f) => format!("{f}: {}", e.message),
            None => e.message,
        };
        status(e.status, message, e.retry_after_s)
    }
}

impl From<OipError> for Status {
    /// The protocol's `<field>: <message>` with the mapped code.
    fn from(e: OipError) -> Self {
        status(e.status, e.message, e.retry_after_s)
    }
}

/// Serves gRPC on `listener` until `shutdown` resolves, with `request_timeout` on every call
/// (a stream's own life excepted) and the REST routes' body limits as message limits.
pub async fn serve(
    listener: tokio::net::TcpListener,
    state: Arc<AppState>,
    request_timeout: Duration,
    shutdown: impl Future<Output = ()>,
) -> anyhow::Result<()> {
    let (reporter, health) = tonic_health::server::health_reporter();
    mirror_readiness(&reporter, &state).await;
    let refresh = (reporter, state.clone());
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(HEALTH_REFRESH).await;
            mirror_readiness(&refresh.0, &refresh.1).await;
        }
    });
    tracing::info!(addr = %listener.local_addr()?, "serving gRPC");
    Server::builder()
        .timeout(request_timeout)
        .add_service(health)
        .add_service(
            GrpcInferenceServiceServer::new(inference::Inference::new(state.clone())).max_decoding_message_size(PREDICT_BODY_LIMIT),
        )
        .add_service(PhaseShiftServer::new(v1::PhaseShift::new(state)).max_decoding_message_size(SITES_BODY_LIMIT))
        .serve_with_incoming_shutdown(TcpIncoming::from(listener), shutdown)
        .await?;
    Ok(())
}

/// Sets the health of the server (`""`) and of both services to what `/ready` says.
async fn mirror_readiness(reporter: &tonic_health::server::HealthReporter, state: &AppState) {
    let ready = routes::readiness(state).await.ready;
    let status = if ready { tonic_health::ServingStatus::Serving } else { tonic_health::ServingStatus::NotServing };
    for name in [
        "",
        <GrpcInferenceServiceServer<inference::Inference> as NamedService>::NAME,
        <PhaseShiftServer<v1::PhaseShift> as NamedService>::NAME,
    ] {
        reporter.set_service_status(name, status).await;
    }
}
