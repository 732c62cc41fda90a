//! The one error shape of the API, `{"error": {"code", "message", "field"}}`, and the JSON body
//! extractor that turns every malformed body into it (with the offending field's path).

use axum::Json;
use axum::extract::{FromRequest, Request};
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use serde::de::DeserializeOwned;
use utoipa::ToSchema;

pub use crate::serve::ErrorDetail;

/// The body of every error answer.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ErrorBody {
    /// The error.
    pub error: ErrorDetail,
}

/// An error answer: status, code, message, field, and optionally `Retry-After` seconds.
#[derive(Debug, Clone)]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Machine-readable code.
    pub code: &'static str,
    /// Explanation.
    pub message: String,
    /// Offending field.
    pub field: Option<String>,
    /// Seconds for a `Retry-After` header.
    pub retry_after_s: Option<u32>,
}

impl ApiError {
    /// An error without a field.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError { status, code, message: message.into(), field: None, retry_after_s: None }
    }

    /// 422 naming `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        ApiError { field: Some(field.into()), ..Self::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message) }
    }

    /// 404 for an unknown id in `field`.
    pub fn not_found(field: impl Into<String>, message: impl Into<String>) -> Self {
        ApiError { field: Some(field.into()), ..Self::new(StatusCode::NOT_FOUND, "not_found", message) }
    }

    /// 503 with `Retry-After`.
    pub fn unavailable(code: &'static str, message: impl Into<String>, retry_after_s: u32) -> Self {
        ApiError { retry_after_s: Some(retry_after_s), ..Self::new(StatusCode::SERVICE_UNAVAILABLE, code, message) }
    }

    /// 500; the detail is logged, not returned.
    pub fn internal(detail: impl std::fmt::Display) -> Self {
        tracing::error!(error = %detail, "internal error");
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", "internal error (logged)")
    }
}

impl From<crate::serve::ServeError> for ApiError {
    /// An invalid field is 422 naming it, an unknown id 404, a site or prediction not in the
    /// state the request needs 409, "not now" (a full queue, a registry that does not answer)
    /// 503 with `Retry-After`, anything else 500 (logged).
    fn from(e: crate::serve::ServeError) -> Self {
        use crate::registry::admission::Refused;
        use crate::serve::ServeError;
        let status = match &e {
            ServeError::Invalid { .. } | ServeError::Refused(Refused::Invalid { .. }) => StatusCode::UNPROCESSABLE_ENTITY,
            ServeError::Refused(Refused::NotFound { .. }) => StatusCode::NOT_FOUND,
            ServeError::Refused(Refused::Conflict { .. }) => StatusCode::CONFLICT,
            _ if e.is_internal() => StatusCode::INTERNAL_SERVER_ERROR,
            _ => StatusCode::SERVICE_UNAVAILABLE,
        };
        if e.is_internal() {
            tracing::error!(error = %e, "internal error");
        } else if e.code() == "registry_unavailable" {
            tracing::warn!(error = %e, "registry database unavailable");
        }
        let ErrorDetail { message, field, .. } = e.detail();
        ApiError { status, code: e.code(), message, field, retry_after_s: e.retry_after_s() }
    }
}

impl From<crate::registry::admission::Refused> for ApiError {
    /// As the serving core's refusals map.
    fn from(e: crate::registry::admission::Refused) -> Self {
        crate::serve::ServeError::Refused(e).into()
    }
}

impl From<crate::registry::RegistryError> for ApiError {
    /// A database that does not answer (down, unreachable, pool exhausted) is 503 with
    /// `Retry-After`: the request may succeed on a retry or another replica. Anything else is 500.
    fn from(e: crate::registry::RegistryError) -> Self {
        crate::serve::ServeError::Registry(e).into()
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = ErrorBody { error: ErrorDetail { code: self.code.to_string(), message: self.message, field: self.field } };
        let mut response = (self.status, Json(body)).into_response();
        if let Some(s) = self.retry_after_s {
            response.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        if self.status == StatusCode::UNAUTHORIZED {
            response.headers_mut().insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        response
    }
}

/// A JSON body parsed strictly: a wrong content type is 415, a body over the route's limit 413,
/// malformed JSON 400, and a body of the wrong shape 422 naming the field's path.
#[derive(Debug, Clone)]
pub struct JsonBody<T>(pub T);

/// Parses `bytes` as `T`, reporting the path of the first offending field. A number with no
/// fractional part counts as an integer (`16.0` for a window count), as JSON Schema's
/// `integer` says.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiError> {
    let mut value: serde_json::Value = serde_json::from_slice(bytes)
        .map_err(|e| ApiError { field: Some("body".into()), ..ApiError::new(StatusCode::BAD_REQUEST, "malformed_json", e.to_string()) })?;
    integral_floats_as_integers(&mut value);
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        match inner.classify() {
            serde_json::error::Category::Data => ApiError::invalid(field_of(&path, &inner.to_string()), inner.to_string()),
            _ => ApiError { field: Some("body".into()), ..ApiError::new(StatusCode::BAD_REQUEST, "malformed_json", inner.to_string()) },
        }
    })
}

/// Rewrites every float with no fractional part (and exactly representable, |x| < 2^53) as an
/// integer, so that integer fields accept it; float fields read integers as well.
fn integral_floats_as_integers(value: &mut serde_json::Value) {
    use serde_json::Value;
    match value {
        Value::Number(n) if n.is_f64() => {
            if let Some(x) = n.as_f64().filter(|x| x.fract() == 0.0 && x.abs() < 9.007_199_254_740_992e15) {
                *value = Value::from(x as i64);
            }
        }
        Value::Array(items) => items.iter_mut().for_each(integral_floats_as_integers),
        Value::Object(map) => map.values_mut().for_each(integral_floats_as_integers),
        _ => {}
    }
}

/// The JSON path to blame: serde's path, extended by the key a "missing field" or "unknown
/// field" message names.
fn field_of(path: &str, message: &str) -> String {
    let named = ["missing field `", "unknown field `"].iter().find_map(|p| message.strip_prefix(p)).and_then(|rest| rest.split('`').next());
    let base = if path == "." { "" } else { path };
    match named {
        Some(key) if !base.ends_with(key) => {
            if base.is_empty() {
                key.to_string()
            } else {
                format!("{base}.{key}")
            }
        }
        _ if base.is_empty() => "body".to_string(),
        _ => base.to_string(),
    }
}

/// Reads a request body within the route's limit (413 beyond it).
pub async fn body_bytes<S: Send + Sync>(req: Request, state: &S) -> Result<axum::body::Bytes, ApiError> {
    axum::body::Bytes::from_request(req, state).await.map_err(|e| {
        let status = e.status();
        let code = if status == StatusCode::PAYLOAD_TOO_LARGE { "body_too_large" } else { "unreadable_body" };
        ApiError { field: Some("body".into()), ..ApiError::new(status, code, e.body_text()) }
    })
}

fn is_json(req: &Request) -> bool {
    req.headers().get(header::CONTENT_TYPE).and_then(|v| v.to_str().ok()).and_then(|v| v.split(';').next()).is_some_and(|m| {
        let m = m.trim().to_ascii_lowercase();
        m == "application/json" || (m.starts_with("application/") && m.ends_with("+json"))
    })
}

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for JsonBody<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, ApiError> {
        if !is_json(&req) {
            return Err(ApiError {
                field: Some("content-type".into()),
                ..ApiError::new(StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type", "expected Content-Type: application/json")
            });
        }
        let bytes = body_bytes(req, state).await?;
        parse_json(&bytes).map(JsonBody)
    }
}
