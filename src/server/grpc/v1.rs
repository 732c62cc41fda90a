//! `phaseshift.v1.PhaseShift`: `/v1` over gRPC. The bodies are the REST routes' JSON documents,
//! parsed and answered by the same functions ([`routes::predict_answer`],
//! [`routes::register_json`], [`routes::submit_job`]) with the same limits and API keys;
//! `WatchJob` streams a job's record whenever its state or progress changes, until it ends.

use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::State;
use axum::http::StatusCode;
use futures_util::Stream;
use serde::de::DeserializeOwned;
use serde_json::Value;
use tonic::{Request, Response, Status};

use super::super::AppState;
use super::super::auth::{self, ApiKey};
use super::super::error::{ApiError, JsonBody, parse_json};
use super::super::routes::{self, JOBS_BODY_LIMIT, PREDICT_BODY_LIMIT, SITES_BODY_LIMIT};
use super::proto::phaseshift_v1 as pb;
use super::proto::phaseshift_v1::phase_shift_server;
use crate::registry::jobs::JobStore;
use crate::registry::{JobRecord, JobState};

/// How often `WatchJob` reads the job (it may run on another replica).
const WATCH_POLL: Duration = Duration::from_millis(200);

/// The service over the shared state.
pub struct PhaseShift {
    state: Arc<AppState>,
}

impl PhaseShift {
    /// The service over `state`.
    pub fn new(state: Arc<AppState>) -> Self {
        PhaseShift { state }
    }

    /// The API key in the call's metadata, as REST checks its headers.
    fn key<T>(&self, request: &Request<T>) -> Result<ApiKey, Status> {
        Ok(auth::check(request.metadata().as_ref(), &self.state.api_keys)?)
    }
}

/// `bytes` (the message's `field`) as `T`: 413 over `limit`, else as the REST body is parsed
/// (its path named under `field`).
fn json_of<T: DeserializeOwned>(bytes: &[u8], limit: usize, field: &str) -> Result<T, ApiError> {
    if bytes.len() > limit {
        return Err(ApiError {
            field: Some(field.into()),
            ..ApiError::new(StatusCode::PAYLOAD_TOO_LARGE, "body_too_large", format!("is {} bytes, over the limit of {limit}", bytes.len()))
        });
    }
    parse_json(bytes).map_err(|e| ApiError {
        field: Some(match e.field.as_deref() {
            None | Some("body") => field.to_string(),
            Some(f) => f.to_string(),
        }),
        ..e
    })
}

/// The JSON body of a REST answer.
async fn body_of(response: axum::response::Response) -> Result<Vec<u8>, Status> {
    let bytes = axum::body::to_bytes(response.into_body(), usize::MAX).await.map_err(ApiError::internal)?;
    Ok(bytes.to_vec())
}

/// The string at `v` ("" when absent).
fn text(v: &Value) -> String {
    v.as_str().unwrap_or_default().to_string()
}

/// A job record's JSON (a REST answer's body) as the message.
fn job_message(json: Vec<u8>) -> Result<pb::Job, Status> {
    let job: Value = serde_json::from_slice(&json).map_err(ApiError::internal)?;
    Ok(pb::Job {
        id: text(&job["id"]),
        kind: text(&job["kind"]),
        state: text(&job["state"]),
        progress: job["progress"].as_f64().unwrap_or(0.0),
        error: job["error"].as_str().map(str::to_string),
        json,
    })
}

/// The job's record once its state or progress differs from `state`, `progress`.
async fn next_change(store: &JobStore, id: &str, state: JobState, progress: f64) -> Result<JobRecord, Status> {
    loop {
        tokio::time::sleep(WATCH_POLL).await;
        let job = store.get(id).await.map_err(ApiError::from)?.ok_or_else(|| ApiError::not_found("job_id", format!("no job {id:?}")))?;
        if job.state != state || job.progress != progress {
            return Ok(job);
        }
    }
}

/// Where a `WatchJob` stream is.
enum Watch {
    /// This record is to be sent.
    Send(JobRecord),
    /// The last record sent had this state and progress.
    Sent(JobState, f64),
    /// The job ended (or the watch failed).
    Done,
}

/// The stream of a job's records.
type JobStream = Pin<Box<dyn Stream<Item = Result<pb::Job, Status>> + Send>>;

#[tonic::async_trait]
impl phase_shift_server::PhaseShift for PhaseShift {
    async fn predict(&self, request: Request<pb::PredictRequest>) -> Result<Response<pb::PredictResponse>, Status> {
        let deadline = Instant::now() + self.state.predict_deadline;
        let body = json_of(&request.get_ref().json, PREDICT_BODY_LIMIT, "json")?;
        let answer = routes::predict_answer(&self.state, body, false, deadline).await?;
        Ok(Response::new(pb::PredictResponse { json: body_of(answer).await? }))
    }

    async fn register_site(&self, request: Request<pb::RegisterSiteRequest>) -> Result<Response<pb::RegisterSiteResponse>, Status> {
        self.key(&request)?;
        let body = json_of(&request.get_ref().json, SITES_BODY_LIMIT, "json")?;
        let json = body_of(routes::register_json(&self.state, body).await?).await?;
        let registered: Value = serde_json::from_slice(&json).map_err(ApiError::internal)?;
        Ok(Response::new(pb::RegisterSiteResponse {
            site_id: text(&registered["site"]["id"]),
            status: text(&registered["site"]["status"]),
            job_id: registered["job"]["id"].as_str().map(str::to_string),
            json,
        }))
    }

    async fn submit_job(&self, request: Request<pb::SubmitJobRequest>) -> Result<Response<pb::Job>, Status> {
        let key = self.key(&request)?;
        let r = request.into_inner();
        let params: Value = if r.params_json.is_empty() {
            Value::Object(Default::default())
        } else {
            json_of(&r.params_json, JOBS_BODY_LIMIT, "params_json")?
        };
        let body = serde_json::to_vec(&serde_json::json!({"kind": r.kind, "params": params})).map_err(ApiError::internal)?;
        let body = json_of(&body, JOBS_BODY_LIMIT, "params_json")?;
        let answer = routes::submit_job(State(self.state.clone()), key, JsonBody(body)).await?;
        Ok(Response::new(job_message(body_of(answer).await?)?))
    }

    type WatchJobStream = JobStream;

    async fn watch_job(&self, request: Request<pb::WatchJobRequest>) -> Result<Response<JobStream>, Status> {
        let id = request.into_inner().job_id;
        let store = self.state.jobs.store().clone();
        let first = store.get(&id).await.map_err(ApiError::from)?.ok_or_else(|| ApiError::not_found("job_id", format!("no job {id:?}")))?;
        let stream = futures_util::stream::unfold(Watch::Send(first), move |watch| {
            let (store, id) = (store.clone(), id.clone());
            async move {
                let job = match watch {
                    Watch::Done => return None,
                    Watch::Send(job) => job,
                    Watch::Sent(state, progress) => match next_change(&store, &id, state, progress).await {
                        Ok(job) => job,
                        Err(status) => return Some((Err(status), Watch::Done)),
                    },
                };
                let next = if job.state.is_final() { Watch::Done } else { Watch::Sent(job.state, job.progress) };
                Some((serde_json::to_vec(&job).map_err(|e| ApiError::internal(e).into()).and_then(job_message), next))
            }
        });
        Ok(Response::new(Box::pin(stream)))
    }
}
