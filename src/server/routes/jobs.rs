//! `/v1/jobs`: submitting, listing, reading and cancelling jobs.

use super::*;

/// `POST /v1/jobs`'s body.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SubmitJob {
    /// What to do.
    pub kind: JobKind,
    /// The kind's parameters: `{"site_id"}` for `reroute` and `induce_geometry`;
    /// `{"site_id", "checkpoint_ids"?, "horizons_steps"?, "max_windows"?}` for `evaluate`;
    /// `{"site_id", "from_checkpoint"?, "windows"?, "validation_windows"?, "max_epochs"?,
    /// "patience_epochs"?, "learning_rate"?}` for `fine_tune`; `{"site_id", "seed"?, "windows"?,
    /// "warmup_iterations"?, "sample_iterations"?}` for `calibrate_idm`.
    #[schema(value_type = Object)]
    pub params: serde_json::Value,
}

/// `POST /v1/jobs`'s body: a job kind and its parameters, each kind with its own schema.
// The document's form of the body; the handler reads `SubmitJob` and checks the same ranges,
// naming the field.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(tag = "kind", content = "params", rename_all = "snake_case", deny_unknown_fields)]
pub enum JobSubmission {
    /// Induce a site's geometry from its registered tracks.
    InduceGeometry(registry::work::SiteParams),
    /// Re-route a site from the evidence held.
    Reroute(registry::work::SiteParams),
    /// Score checkpoints on a site's validation interval.
    Evaluate(registry::work::EvaluateParams),
    /// Fine-tune a specialist for a site.
    FineTune(registry::work::FineTuneParams),
    /// Calibrate the site's IDM.
    CalibrateIdm(registry::work::CalibrateParams),
}

/// Submits a job; it runs on the worker pool.
#[utoipa::path(post, path = "/v1/jobs", tag = "jobs", request_body = JobSubmission, security(("api_key" = [])),
    responses((status = 202, body = JobRecord), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 409, body = ErrorBody, description = "the site lacks the tracks or the readiness the job needs"),
        (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 422, body = ErrorBody, description = "a parameter out of range"),
        (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn submit_job(State(state): St, _key: ApiKey, JsonBody(body): JsonBody<SubmitJob>) -> AppResult<Response> {
    let params = match body.kind {
        JobKind::InduceGeometry => JobParams::InduceGeometry(parse_value("params", &body.params)?),
        JobKind::Reroute => JobParams::Reroute(parse_value("params", &body.params)?),
        JobKind::Evaluate => JobParams::Evaluate(parse_value("params", &body.params)?),
        JobKind::FineTune => JobParams::FineTune(parse_value("params", &body.params)?),
        JobKind::CalibrateIdm => JobParams::CalibrateIdm(parse_value("params", &body.params)?),
    };
    params.check(&state.registry).await?;
    let job = state.jobs.submit(body.kind, body.params).await?;
    Ok((StatusCode::ACCEPTED, Json(job)).into_response())
}

/// Most jobs `GET /v1/jobs` lists.
pub const MAX_JOBS_LISTED: usize = 200;

/// The newest jobs first (50 unless `limit` says, at most 200), optionally of one site and in
/// one state: a dashboard's view of running work with its progress.
#[utoipa::path(get, path = "/v1/jobs", tag = "jobs",
    params(("site" = Option<String>, Query, description = "Only jobs whose parameters name this site", min_length = 1, max_length = 64, pattern = r"^[A-Za-z0-9_\-][A-Za-z0-9_.\-]{0,63}$"),
        ("state" = Option<JobState>, Query, description = "Only jobs in this state"),
        ("limit" = Option<u32>, Query, description = "Most jobs listed (default 50)", minimum = 1, maximum = 200)),
    responses((status = 200, body = Vec<JobRecord>), (status = 400, body = ErrorBody, description = "a malformed query string"),
        (status = 422, body = ErrorBody, description = "a malformed site id, an unknown state, a limit outside 1–200, or an unknown parameter"),
        (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn list_jobs(
    State(state): St,
    query: Result<Query<std::collections::BTreeMap<String, String>>, QueryRejection>,
) -> AppResult<Json<Vec<JobRecord>>> {
    let params = query_params(query, &["site", "state", "limit"])?;
    let site = params.get("site").map(String::as_str);
    if let Some(site) = site {
        check_site_id(site, "site")?;
    }
    let job_state = params
        .get("state")
        .map(|s| {
            serde_json::from_value::<JobState>(serde_json::Value::String(s.clone())).map_err(|_| {
                let states: Vec<&str> = JobState::ALL.iter().map(|s| s.as_str()).collect();
                ApiError::invalid("state", format!("must be one of {}", states.join(", ")))
            })
        })
        .transpose()?;
    let limit = match params.get("limit") {
        None => 50,
        Some(v) => v
            .trim()
            .parse::<usize>()
            .ok()
            .filter(|n| (1..=MAX_JOBS_LISTED).contains(n))
            .ok_or_else(|| ApiError::invalid("limit", format!("must be an integer 1–{MAX_JOBS_LISTED}")))?,
    };
    Ok(Json(state.jobs.store().list(site, job_state, limit).await?))
}

/// A job's state, progress and result.
#[utoipa::path(get, path = "/v1/jobs/{id}", tag = "jobs", params(("id" = String, Path, description = "Job id")),
    responses((status = 200, body = JobRecord), (status = 404, body = ErrorBody), (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn get_job(State(state): St, Path(id): Path<String>) -> AppResult<Json<JobRecord>> {
    state.jobs.store().get(&id).await?.map(Json).ok_or_else(|| ApiError::not_found("id", format!("no job {id:?}")))
}

/// Cancels a job (a running one stops at its next checkpoint of work); the job stays readable
/// with state `cancelled`.
#[utoipa::path(post, path = "/v1/jobs/{id}/cancel", tag = "jobs", params(("id" = String, Path, description = "Job id")), security(("api_key" = [])),
    responses((status = 200, body = JobRecord), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 409, body = ErrorBody), (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn cancel_job(State(state): St, _key: ApiKey, Path(id): Path<String>) -> AppResult<Json<JobRecord>> {
    Ok(Json(state.jobs.cancel(&id).await?))
}

/// The former spelling of [`cancel_job`]: `DELETE` cancels but does not remove the job, which a
/// `DELETE` promises, so the document lists the `POST …/cancel` route and marks this one
/// deprecated.
#[utoipa::path(delete, path = "/v1/jobs/{id}", tag = "jobs", params(("id" = String, Path, description = "Job id")), security(("api_key" = [])),
    responses((status = 200, body = JobRecord), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, body = ErrorBody), (status = 409, body = ErrorBody), (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
#[deprecated = "use POST /v1/jobs/{id}/cancel"]
pub async fn cancel_job_deprecated(state: St, key: ApiKey, id: Path<String>) -> AppResult<Json<JobRecord>> {
    cancel_job(state, key, id).await
}

/// Parses a JSON value (job parameters) as `T`, naming the offending field under `prefix`.
fn parse_value<T: serde::de::DeserializeOwned>(prefix: &str, value: &serde_json::Value) -> AppResult<T> {
    parse_json(value.to_string().as_bytes()).map_err(|e| ApiError {
        field: Some(match e.field.as_deref() {
            None | Some("body") => prefix.to_string(),
            Some(f) => format!("{prefix}.{f}"),
        }),
        ..e
    })
}
