//! `/v1/predict`: a routed prediction, as JSON or GeoJSON.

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
    let site = ready_site(state, &request.site_id, "site_id").await?;
    let geo = match request.format {
        Some(predict::AnswerFormat::Geojson) => true,
        Some(predict::AnswerFormat::Json) => false,
        None => accept_geojson,
    };
    let geo = if geo { Some(geojson::origin_of(&site, "site_id")?) } else { None };
    let starts: Vec<(f64, [f64; 2])> =
        request.targets.iter().map(|t| t.history.last().map_or((0.0, [0.0; 2]), |s| (s.t_s, [s.x_m, s.y_m]))).collect();
    let answer = predict_at(state, site, request, Serving::Routed, deadline).await?;
    Ok(match geo {
        Some(origin) => geojson::response(geojson::prediction(&answer, &starts, &origin)),
        None => Json(answer).into_response(),
    })
}

/// A registered site that is ready to predict at: 404 naming `field` when unknown, 409 while
/// its geometry is being induced or failed.
pub(crate) async fn ready_site(state: &AppState, id: &str, field: &str) -> AppResult<SiteRecord> {
    let site = site_or_404(state, id, field).await?;
    if site.status != SiteStatus::Ready {
        return Err(conflict(field, format!("site {} is not ready ({})", site.id, site.status.as_str())));
    }
    Ok(site)
}

/// Predicts with the serving core and, for a routed prediction, keeps it open for its outcome
/// ([`super::live`]): the one path behind `/v1/predict`, the OIP infer routes, the streams and
/// the live scorer.
pub(crate) async fn predict_at(
    state: &AppState,
    site: SiteRecord,
    request: PredictRequest,
    serving: Serving,
    deadline: Instant,
) -> AppResult<PredictResponse> {
    let Served { mut answer, routed_request } = state.core.predict(site, request, serving, deadline).await?;
    if let Some(request) = routed_request {
        let by = &answer.served_by;
        answer.prediction_id =
            Some(state.live.open_prediction(request, by.routed_horizon_steps, &by.checkpoint_id, &answer.targets, answer.seed));
    }
    Ok(answer)
}
