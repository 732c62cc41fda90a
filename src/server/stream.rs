//! Live feeds and prediction streams over HTTP: a dashboard posts a site's observations as they
//! arrive (`POST /v1/sites/{id}/live`) and subscribes to updated predictions (`GET
//! /v1/sites/{id}/stream`, server-sent events). The buffers, the prediction tasks and their
//! backpressure are [`crate::serve::stream`]'s; this adapter parses, calls it, and writes its
//! events as SSE. The documentation is `docs/streaming.md`.

use std::collections::BTreeMap;
use std::convert::Infallible;
use std::sync::Arc;

use axum::extract::rejection::QueryRejection;
use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::StreamExt;

use super::AppState;
use super::auth::ApiKey;
use super::error::{ApiError, ErrorBody, JsonBody};
use super::routes;
use crate::serve::live::{FeedState, Observations};
use crate::serve::stream::{StreamQuery, Subscription};

/// Body limit of `POST /v1/sites/{id}/live`: a post carries what arrived since the last one.
pub const LIVE_BODY_LIMIT: usize = 1 << 20;

/// The `/v1/sites/{id}/live` and `/v1/sites/{id}/stream` routes.
pub fn routes() -> Router<Arc<AppState>> {
    Router::new()
        .route("/v1/sites/{id}/live", post(post_live).layer(DefaultBodyLimit::max(LIVE_BODY_LIMIT)))
        .route("/v1/sites/{id}/stream", get(stream))
}

/// Adds newly arrived observations of a ready site to its live buffer: track samples (as
/// `/v1/predict`'s context tracks) and signal changes. The buffer keeps the last 30 s before the
/// newest time posted, at most 256 tracks and 64 signal groups; a post is checked whole (values
/// finite and in range, each track's samples at least 0.1 s apart and after its buffered ones,
/// each group's changes increasing) and refused whole, naming the field.
#[utoipa::path(post, path = "/v1/sites/{id}/live", tag = "streaming", request_body = Observations,
    params(("id" = String, Path, description = "A ready site")),
    security(("api_key" = [])),
    responses((status = 200, body = FeedState), (status = 400, body = ErrorBody), (status = 401, body = ErrorBody),
        (status = 403, body = ErrorBody), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody, description = "the site is not ready (its geometry is being induced, or that failed)"),
        (status = 413, body = ErrorBody, description = "over 1 MiB"), (status = 415, body = ErrorBody),
        (status = 422, body = ErrorBody, description = "a field out of range, or a rule JSON Schema cannot state (times after the buffered ones, distinct ids, a track's class unchanged)"),
        (status = 503, body = ErrorBody, description = "32 sites have a live buffer in use, or the registry does not answer; see Retry-After")))]
pub async fn post_live(
    State(state): State<Arc<AppState>>,
    _key: ApiKey,
    Path(id): Path<String>,
    body: JsonBody<Observations>,
) -> Result<Json<FeedState>, ApiError> {
    let JsonBody(posted) = body;
    Ok(Json(state.streams.post(&id, posted).await?))
}

/// Subscribes to a ready site's predictions as server-sent events. The first event is
/// `subscribed` (the stream's parameters and the buffer); then, at most `rate_hz` times a second
/// and only when the buffer changed, `prediction` (the `/v1/predict` answer for the buffer's
/// current vehicles: the 16 nearest the site's stop lines with 2.1 s of consecutive 10 Hz
/// history, plus `tick` and `buffer_end_s`), `waiting` (no such vehicle) or `error` (this update
/// failed; the stream goes on). A subscriber that leaves `queue_capacity` updates unread when
/// another comes gets a last `dropped` event (`reason`: `slow_consumer`; `shutdown` when the
/// server stops) and its stream ends. Quiet streams carry a keep-alive comment every 15 s.
/// Subscribers with the same site and parameters share one prediction per update.
#[utoipa::path(get, path = "/v1/sites/{id}/stream", tag = "streaming",
    params(("id" = String, Path, description = "A ready site"),
        ("rate_hz" = Option<f64>, Query, description = "Most updates a second (default 2)", minimum = 0.2, maximum = 10.0),
        ("horizon_steps" = Option<u32>, Query, description = "Steps to generate at 10 Hz (default 50)", minimum = 1, maximum = 100),
        ("samples" = Option<u32>, Query, description = "Samples per target (default 6)", minimum = 1, maximum = 64)),
    responses((status = 200, description = "`text/event-stream`: events `subscribed` (Subscribed), `prediction` (LiveUpdate), `waiting` (LiveWaiting), `error` (LiveError), `dropped` (Dropped, the last)",
            content_type = "text/event-stream", body = String),
        (status = 400, body = ErrorBody, description = "a malformed query string"), (status = 404, body = ErrorBody),
        (status = 409, body = ErrorBody, description = "the site is not ready"),
        (status = 422, body = ErrorBody, description = "`rate_hz`, `horizon_steps` or `samples` out of range, or an unknown parameter"),
        (status = 503, body = ErrorBody, description = "256 streams are open, 32 distinct streams run, the server is shutting down, or the registry does not answer; see Retry-After")))]
pub async fn stream(
    State(state): State<Arc<AppState>>,
    Path(id): Path<String>,
    query: Result<Query<BTreeMap<String, String>>, QueryRejection>,
) -> Result<Response, ApiError> {
    let params = routes::query_params(query, &["rate_hz", "horizon_steps", "samples"])?;
    let query = StreamQuery {
        rate_hz: params.get("rate_hz").map(String::as_str),
        horizon_steps: params.get("horizon_steps").map(String::as_str),
        samples: params.get("samples").map(String::as_str),
    };
    let Subscription { first, updates, leave } = state.streams.subscribe(&id, query).await?;
    let first = Event::default().event("subscribed").data(serde_json::to_string(&first).map_err(ApiError::internal)?);
    let updates = futures_util::stream::unfold((updates, leave, false), |(mut rx, leave, ended)| async move {
        if ended {
            return None;
        }
        let m = rx.recv().await?;
        let mut event = Event::default().event(m.event).data(&m.data);
        if let Some(id) = m.id {
            event = event.id(id.to_string());
        }
        Some((Ok::<_, Infallible>(event), (rx, leave, m.last)))
    });
    let events = futures_util::stream::once(std::future::ready(Ok(first))).chain(updates);
    Ok(Sse::new(events).keep_alive(KeepAlive::new().interval(state.streams.keep_alive())).into_response())
}
