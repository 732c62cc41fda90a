//! GeoJSON answers (RFC 7946) by content negotiation: `Accept: application/geo+json` (or a
//! predict body's `"format": "geojson"`) turns a prediction into one LineString per sample and a
//! site into its movement and stop-line LineStrings, in WGS84 `[longitude, latitude]` through the
//! site's origin. A site without an origin answers 409 `no_origin`.

use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde_json::{Value, json};

use super::error::ApiError;
use crate::geometry::SiteGeometry;
use crate::geometry::geo::GeoOrigin;
use crate::registry::SiteRecord;
use crate::serve::PredictResponse;

/// The GeoJSON media type.
pub const GEOJSON: &str = "application/geo+json";

/// Whether `Accept` prefers `application/geo+json`: it is listed with q > 0 and no JSON type
/// (`application/json`, `*/*`) is listed with a higher q.
pub fn wants_geojson(headers: &HeaderMap) -> bool {
    let mut geo_q: Option<f64> = None;
    let mut json_q = 0.0f64;
    for value in headers.get_all(header::ACCEPT).iter().filter_map(|v| v.to_str().ok()) {
        for range in value.split(',') {
            let mut parts = range.split(';');
            let media = parts.next().unwrap_or("").trim().to_ascii_lowercase();
            let q = parts.filter_map(|p| p.trim().strip_prefix("q=").and_then(|q| q.trim().parse::<f64>().ok())).next().unwrap_or(1.0);
            match media.as_str() {
                GEOJSON => geo_q = Some(geo_q.unwrap_or(0.0).max(q)),
                "application/json" | "application/*" | "*/*" => json_q = json_q.max(q),
                _ => {}
            }
        }
    }
    geo_q.is_some_and(|g| g > 0.0 && g >= json_q)
}

/// The site's origin, or the 409 that says it has none (`field` names the site in the request).
pub fn origin_of(site: &SiteRecord, field: &str) -> Result<GeoOrigin, ApiError> {
    site.origin.ok_or_else(|| ApiError {
        field: Some(field.into()),
        ..ApiError::new(
            StatusCode::CONFLICT,
            "no_origin",
            format!(
                "site {} has no WGS84 origin, so it cannot answer in GeoJSON; register it from a georeferenced map or with an origin",
                site.id
            ),
        )
    })
}

/// A GeoJSON position of a site-frame point: `[lon, lat]`, rounded to 1e-8° (about 1 mm).
fn position(origin: &GeoOrigin, p: [f64; 2]) -> Value {
    let [lon, lat] = origin.to_wgs84(p);
    let round = |x: f64| (x * 1e8).round() / 1e8;
    json!([round(lon), round(lat)])
}

fn line(origin: &GeoOrigin, points: impl IntoIterator<Item = [f64; 2]>) -> Value {
    json!({"type": "LineString", "coordinates": points.into_iter().map(|p| position(origin, p)).collect::<Vec<_>>()})
}

fn feature(geometry: Value, properties: Value) -> Value {
    json!({"type": "Feature", "geometry": geometry, "properties": properties})
}

/// A body as `application/geo+json`.
pub fn response(collection: Value) -> Response {
    let mut r = axum::Json(collection).into_response();
    r.headers_mut().insert(header::CONTENT_TYPE, HeaderValue::from_static(GEOJSON));
    r
}

/// A prediction as a FeatureCollection: per target and sample a LineString from the target's
/// current position (`starts`, the last history sample's `(t_s, [x, y])`) through the sampled
/// poses, with `target_id`, `sample`, `times_s`, `log_likelihood` and `served_by`.
pub fn prediction(answer: &PredictResponse, starts: &[(f64, [f64; 2])], origin: &GeoOrigin) -> Value {
    let served_by = serde_json::to_value(&answer.served_by).unwrap_or(Value::Null);
    let features: Vec<Value> = answer
        .targets
        .iter()
        .zip(starts)
        .flat_map(|(target, &(t0, p0))| {
            let served_by = served_by.clone();
            target.samples.iter().enumerate().map(move |(k, sample)| {
                let points = std::iter::once(p0).chain(sample.trajectory.iter().map(|p| [p.x_m, p.y_m]));
                let times: Vec<f64> = std::iter::once(t0).chain(sample.trajectory.iter().map(|p| p.t_s)).collect();
                feature(
                    line(origin, points),
                    json!({"target_id": target.id, "sample": k, "times_s": times, "log_likelihood": sample.log_likelihood, "served_by": served_by}),
                )
            })
        })
        .collect();
    json!({"type": "FeatureCollection", "features": features})
}

/// A site's geometry as a FeatureCollection: one LineString per movement (`kind: movement`, id,
/// zones, turn, support, signal group) and per stop line (`kind: stop_line`, movement ids,
/// signal group).
pub fn site(geometry: &SiteGeometry, origin: &GeoOrigin) -> Value {
    let movements = geometry.movements.iter().map(|m| {
        feature(
            line(origin, m.polyline.iter().copied()),
            json!({"kind": "movement", "site_id": geometry.site_id, "id": m.id, "entry_zone": m.entry_zone, "exit_zone": m.exit_zone,
                   "turn": m.turn.as_str(), "support": m.support, "signal_group": geometry.signal_group_of(&m.id)}),
        )
    });
    let stops = geometry.stop_lines.iter().map(|s| {
        feature(
            line(origin, s.segment),
            json!({"kind": "stop_line", "site_id": geometry.site_id, "movement_ids": s.movement_ids, "signal_group": s.signal_group}),
        )
    });
    json!({"type": "FeatureCollection", "features": movements.chain(stops).collect::<Vec<_>>()})
}

#[cfg(test)]
mod tests {
    use super::*;

    fn accept(v: &'static str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::ACCEPT, HeaderValue::from_static(v));
        h
    }

    #[test]
    fn negotiation_follows_the_accept_weights() {
        assert!(wants_geojson(&accept("application/geo+json")));
        assert!(wants_geojson(&accept("application/json;q=0.5, application/geo+json")));
        assert!(!wants_geojson(&accept("application/json, application/geo+json;q=0.9")));
        assert!(!wants_geojson(&accept("application/geo+json;q=0")));
        assert!(!wants_geojson(&accept("*/*")));
        assert!(!wants_geojson(&HeaderMap::new()));
    }
}
