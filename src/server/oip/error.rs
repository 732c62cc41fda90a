//! The protocol's error answer, and the mapping of the prediction core's field paths onto tensor names.

use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

use crate::server::error::ApiError;

/// The protocol's error body.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct OipErrorBody {
    /// What went wrong, starting with the offending field's path when one is to blame
    /// (`inputs[0].shape: ...`, `parameters.samples: ...`).
    pub error: String,
}

/// An OIP error answer: the status and the message (field first).
#[derive(Debug, Clone)]
pub struct OipError {
    /// HTTP status.
    pub status: StatusCode,
    /// `<field>: <message>` or the message alone.
    pub message: String,
    /// Seconds for a `Retry-After` header.
    pub retry_after_s: Option<u32>,
}

impl OipError {
    /// 400 naming `field`.
    pub fn bad(field: impl std::fmt::Display, message: impl std::fmt::Display) -> Self {
        OipError { status: StatusCode::BAD_REQUEST, message: format!("{field}: {message}"), retry_after_s: None }
    }

    /// 404 naming `field`.
    pub(super) fn not_found(field: &str, message: impl std::fmt::Display) -> Self {
        OipError { status: StatusCode::NOT_FOUND, message: format!("{field}: {message}"), retry_after_s: None }
    }
}

impl From<ApiError> for OipError {
    /// The service's error as the protocol's: a field out of range (422) is the protocol's bad
    /// input (400); every other status is kept, with `Retry-After`.
    fn from(e: ApiError) -> Self {
        let status = if e.status == StatusCode::UNPROCESSABLE_ENTITY { StatusCode::BAD_REQUEST } else { e.status };
        let message = match e.field {
            Some(f) => format!("{}: {}", tensor_field(&f), e.message),
            None => e.message,
        };
        OipError { status, message, retry_after_s: e.retry_after_s }
    }
}

impl IntoResponse for OipError {
    fn into_response(self) -> Response {
        let mut response = (self.status, Json(OipErrorBody { error: self.message })).into_response();
        if let Some(s) = self.retry_after_s {
            response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        response
    }
}

/// The tensor or parameter behind a field path of the prediction core's request (which this
/// module builds from the tensors): `targets[1].history[4].x_m` is `history_m[1][4]`.
fn tensor_field(core: &str) -> String {
    let index = |s: &str| -> Option<(usize, String)> {
        let rest = s.strip_prefix('[')?;
        let (n, tail) = rest.split_once(']')?;
        Some((n.parse().ok()?, tail.to_string()))
    };
    if let Some(rest) = core.strip_prefix("targets")
        && let Some((j, tail)) = index(rest)
    {
        if tail.ends_with(".t_s") {
            return "parameters.t0_s".into();
        }
        let (tensor, tail) = match tail.strip_prefix(".history") {
            Some(t) if t.ends_with(".heading_rad") => ("heading_rad", t.trim_end_matches(".heading_rad").to_string()),
            Some(t) => ("history_m", t.to_string()),
            None => match tail.strip_prefix(".observed_future") {
                Some(t) => ("observed_future_m", t.to_string()),
                None if tail == ".class" => ("target_class", String::new()),
                None => ("history_m", String::new()),
            },
        };
        let step = index(&tail).map(|(k, _)| format!("[{k}]")).unwrap_or_default();
        return format!("{tensor}[{j}]{step}");
    }
    if let Some(rest) = core.strip_prefix("context.tracks") {
        return match index(rest) {
            Some((n, _)) => format!("context_m[{n}]"),
            None => "context_m".into(),
        };
    }
    if let Some(rest) = core.strip_prefix("context.signals") {
        return match index(rest) {
            Some((g, _)) => format!("signal_states[{g}]"),
            None => "signal_states".into(),
        };
    }
    match core {
        "horizon_steps" | "samples" | "seed" => format!("parameters.{core}"),
        "targets" => "history_m".into(),
        "site_id" => "parameters.site_id".into(),
        "context" => "context_m".into(),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::tensor_field;

    #[test]
    fn core_fields_name_tensors() {
        assert_eq!(tensor_field("targets[1].history[4].x_m"), "history_m[1][4]");
        assert_eq!(tensor_field("targets[0].history[3].heading_rad"), "heading_rad[0][3]");
        assert_eq!(tensor_field("targets[0].history[3].t_s"), "parameters.t0_s");
        assert_eq!(tensor_field("targets[2].observed_future[0]"), "observed_future_m[2][0]");
        assert_eq!(tensor_field("targets[0].class"), "target_class[0]");
        assert_eq!(tensor_field("context.tracks[3].samples[2]"), "context_m[3]");
        assert_eq!(tensor_field("context.signals[1].changes"), "signal_states[1]");
        assert_eq!(tensor_field("horizon_steps"), "parameters.horizon_steps");
    }
}
