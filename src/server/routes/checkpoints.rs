//! `/v1/checkpoints`: the registered checkpoints.

use super::*;

/// Every checkpoint with its metadata and validation metrics.
#[utoipa::path(get, path = "/v1/checkpoints", tag = "checkpoints", responses((status = 200, body = Vec<CheckpointRecord>), (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn list_checkpoints(State(state): St) -> AppResult<Json<Vec<CheckpointRecord>>> {
    Ok(Json(state.registry.checkpoints().await?))
}

/// One checkpoint.
#[utoipa::path(get, path = "/v1/checkpoints/{id}", tag = "checkpoints", params(("id" = String, Path, description = "Checkpoint id")),
    responses((status = 200, body = CheckpointRecord), (status = 404, body = ErrorBody), (status = 503, body = ErrorBody, description = "the registry does not answer; see Retry-After")))]
pub async fn get_checkpoint(State(state): St, Path(id): Path<String>) -> AppResult<Json<CheckpointRecord>> {
    state.registry.checkpoint(&id).await?.map(Json).ok_or_else(|| ApiError::not_found("id", format!("no checkpoint {id:?}")))
}
