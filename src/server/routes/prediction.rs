//! `/v1/predict`: a routed prediction, as JSON or GeoJSON; and `/v1/predictions/{id}/outcome`:
//! what happened after it, reported and scored.

use super::*;

/// Samples future trajectories for one or more targets at a site, with each sample's
/// log-likelihood and, given the observed future, its NLL; routed per site and horizon.
#[utoipa::path(post, path = "/v1/predict", tag = "predict", request_body = PredictRequest,
    responses((status = 200, description = "The prediction, or with `\"format\": \"geojson\"` or `Accept: application/geo+json` a GeoJSON FeatureCollection (WGS84, one LineString per sample)",
            content((PredictResponse = "application/json"), ("application/geo+json"))), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody), (status = 413, body = ErrorBody), (status = 415, body = ErrorBody),
        (status = 422, body = ErrorBody, description = "a field out of range, or a rule JSON Schema cannot state (consecutive 10 Hz history, distinct ids, a derivable heading)"),
        (status = 503, body = ErrorBody, description = "queue full, deadline passed, a checkpoint that does not load, or registry unavailable; see Retry-After")))]
pub async fn predict_route(State(state): St, req: Request) -> AppResult<Response> {
    let deadline = Instant::now() + state.predict_deadline;
    let accept_geojson = geojson::wants_geojson(req.headers());
    let JsonBody(request) = JsonBody::<PredictRequest>::from_request_checked(req, &state).await?;
    predict_answer(&state, request, accept_geojson, deadline).await
}

/// Answers a parsed `/v1/predict` request (also the gRPC `Predict`): JSON, or GeoJSON when its
/// `format` says so or, without one, when `accept_geojson`.
pub(crate) async fn predict_answer(
    state: &AppState,
    request: PredictRequest,
    accept_geojson: bool,
    deadline: Instant,
) -> AppResult<Response> {
    let site = state.registry.ready_site(&request.site_id, "site_id").await?;
    let geo = match request.format {
        Some(predict::AnswerFormat::Geojson) => true,
        Some(predict::AnswerFormat::Json) => false,
        None => accept_geojson,
    };
    let geo = if geo { Some(geojson::origin_of(&site, "site_id")?) } else { None };
    let starts: Vec<(f64, [f64; 2])> =
        request.targets.iter().map(|t| t.history.last().map_or((0.0, [0.0; 2]), |s| (s.t_s, [s.x_m, s.y_m]))).collect();
    let answer = state.core.predict(site, request, Serving::Routed, deadline).await?;
    Ok(match geo {
        Some(origin) => geojson::response(geojson::prediction(&answer, &starts, &origin)),
        None => Json(answer).into_response(),
    })
}

/// Reports what one or more targets of an earlier prediction did; every candidate the site has
/// is scored on it in the background (`GET` the same path for the scores), and routing may
/// switch on this live evidence.
#[utoipa::path(post, path = "/v1/predictions/{id}/outcome", tag = "predict", request_body = OutcomeRequest,
    params(("id" = String, Path, description = "The prediction's `prediction_id`")),
    security(("api_key" = []), ("api_key_header" = [])),
    responses((status = 202, body = OutcomeAccepted, description = "Stored; scored in the background", headers(("Location" = String, description = "Where the scores will be"))),
        (status = 400, body = ErrorBody), (status = 401, body = ErrorBody), (status = 403, body = ErrorBody),
        (status = 404, body = ErrorBody, description = "unknown prediction, its outcome window passed, or another replica answered it"),
        (status = 409, body = ErrorBody, description = "the prediction already has an outcome"),
        (status = 413, body = ErrorBody), (status = 415, body = ErrorBody), (status = 422, body = ErrorBody),
        (status = 503, body = ErrorBody, description = "the scoring backlog is full, or the registry does not answer; see Retry-After")))]
pub async fn post_outcome(
    State(state): St,
    _key: ApiKey,
    Path(id): Path<String>,
    JsonBody(body): JsonBody<OutcomeRequest>,
) -> AppResult<Response> {
    let accepted = state.core.report_outcome(&id, body).await?;
    Ok((StatusCode::ACCEPTED, [(header::LOCATION, format!("/v1/predictions/{id}/outcome"))], Json(accepted)).into_response())
}

/// The outcome of a prediction: its scoring state and every candidate's score per target.
#[utoipa::path(get, path = "/v1/predictions/{id}/outcome", tag = "predict",
    params(("id" = String, Path, description = "The prediction's `prediction_id`")),
    responses((status = 200, body = OutcomeView), (status = 404, body = ErrorBody, description = "no outcome was received for this prediction"),
        (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn get_outcome(State(state): St, Path(id): Path<String>) -> AppResult<Json<OutcomeView>> {
    state
        .registry
        .live_outcome(&id)
        .await?
        .map(Json)
        .ok_or_else(|| ApiError::not_found("id", format!("no outcome received for prediction {id:?}")))
}
