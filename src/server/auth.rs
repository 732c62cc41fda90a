//! API keys for mutating routes: `Authorization: Bearer <key>` or `X-API-Key: <key>`. A request
//! without a key is 401, one with a key that is not configured 403. gRPC calls present the same
//! keys in their metadata ([`check`]).

use std::sync::Arc;

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::{HeaderMap, StatusCode, header};

use super::AppState;
use super::error::ApiError;

/// Proof that the request carried a configured API key.
#[derive(Debug, Clone, Copy)]
pub struct ApiKey;

/// Constant-time equality of two byte strings of possibly different lengths.
fn same(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for (i, x) in a.iter().enumerate() {
        diff |= (*x ^ b.get(i).copied().unwrap_or(0)) as usize;
    }
    diff == 0
}

/// The key a request presents, if any.
fn presented(headers: &HeaderMap) -> Option<&str> {
    if let Some(v) = headers.get("x-api-key").and_then(|v| v.to_str().ok()) {
        return Some(v.trim());
    }
    let auth = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, key) = auth.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| key.trim())
}

/// Whether `headers` (HTTP headers or gRPC metadata) present one of `keys`: 401 naming
/// `authorization` without a key, 403 with one that is not accepted.
pub fn check(headers: &HeaderMap, keys: &[String]) -> Result<ApiKey, ApiError> {
    match presented(headers).filter(|k| !k.is_empty()) {
        None => Err(ApiError {
            field: Some("authorization".into()),
            ..ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", "this route needs an API key (Authorization: Bearer <key>)")
        }),
        Some(key) if keys.iter().any(|k| same(k.as_bytes(), key.as_bytes())) => Ok(ApiKey),
        Some(_) => Err(ApiError {
            field: Some("authorization".into()),
            ..ApiError::new(StatusCode::FORBIDDEN, "forbidden", "the API key is not accepted")
        }),
    }
}

impl FromRequestParts<Arc<AppState>> for ApiKey {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &Arc<AppState>) -> Result<Self, ApiError> {
        check(&parts.headers, &state.api_keys)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn key_comparison_is_exact() {
        assert!(super::same(b"abc", b"abc"));
        assert!(!super::same(b"abc", b"abd"));
        assert!(!super::same(b"abc", b"abcd"));
        assert!(!super::same(b"", b"a"));
    }
}
