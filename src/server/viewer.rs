//! The built-in viewer at `/viewer`: one HTML page, its script and its style sheet, embedded in
//! the binary (nothing is fetched from elsewhere at build or run time; the content security
//! policy forbids it). The page is a client of the public `/v1` API like any other: sites and
//! their geometry, routing evidence, recording replay with signal timelines, predicted fans
//! beside the truth, and jobs with progress (`docs/viewer.md`).

use std::sync::Arc;

use axum::Router;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;

use super::AppState;

/// The page.
const PAGE: &str = include_str!("viewer/index.html");
/// Its script.
const SCRIPT: &str = include_str!("viewer/viewer.js");
/// Its style sheet.
const STYLE: &str = include_str!("viewer/viewer.css");

/// Same-origin everything: the page may call the API and load its own assets, nothing else.
const CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self' data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// `/viewer` and its assets.
pub fn routes() -> Router<Arc<AppState>> {
    Router::new()
        .route("/viewer", get(|| async { asset("text/html; charset=utf-8", PAGE) }))
        .route("/viewer/viewer.js", get(|| async { asset("text/javascript; charset=utf-8", SCRIPT) }))
        .route("/viewer/viewer.css", get(|| async { asset("text/css; charset=utf-8", STYLE) }))
}

/// An embedded asset with its type and the viewer's security headers.
fn asset(content_type: &'static str, body: &'static str) -> Response {
    let mut response = body.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    headers.insert(header::CONTENT_SECURITY_POLICY, HeaderValue::from_static(CSP));
    headers.insert(header::X_CONTENT_TYPE_OPTIONS, HeaderValue::from_static("nosniff"));
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}
