//! The site's georeference: a WGS84 origin and the local east-north tangent plane at it.
//!
//! A site frame is metres east (`x`) and north (`y`) of the origin on the plane tangent to the
//! WGS84 ellipsoid there (the ENU frame at height 0). [`GeoOrigin::to_local`] is the exact
//! ellipsoid → ECEF → ENU projection; [`GeoOrigin::to_wgs84`] inverts it by Newton steps to below
//! a micrometre. Over an intersection (a few hundred metres) the plane and the ellipsoid differ by
//! millimetres, so the frame is also what map importers convert node lat/lon into.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::GeometryError;

/// WGS84 semi-major axis, metres.
const A_M: f64 = 6_378_137.0;
/// WGS84 first eccentricity squared.
const E2: f64 = 6.694_379_990_141_33e-3;

/// A site's WGS84 origin: the point whose local coordinates are (0, 0).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GeoOrigin {
    /// Latitude, degrees north, in [-90, 90].
    pub lat_deg: f64,
    /// Longitude, degrees east, in [-180, 180].
    pub lon_deg: f64,
}

fn ecef(lat_deg: f64, lon_deg: f64) -> [f64; 3] {
    let (lat, lon) = (lat_deg.to_radians(), lon_deg.to_radians());
    let n = A_M / (1.0 - E2 * lat.sin().powi(2)).sqrt();
    [n * lat.cos() * lon.cos(), n * lat.cos() * lon.sin(), n * (1.0 - E2) * lat.sin()]
}

impl GeoOrigin {
    /// A checked origin; `field` names it in the error (e.g. `origin`).
    pub fn new(lat_deg: f64, lon_deg: f64, field: &str) -> Result<GeoOrigin, GeometryError> {
        if !(lat_deg.is_finite() && (-90.0..=90.0).contains(&lat_deg)) {
            return Err(GeometryError::new(format!("{field}.lat_deg"), format!("must be a latitude in [-90, 90], got {lat_deg}")));
        }
        if !(lon_deg.is_finite() && (-180.0..=180.0).contains(&lon_deg)) {
            return Err(GeometryError::new(format!("{field}.lon_deg"), format!("must be a longitude in [-180, 180], got {lon_deg}")));
        }
        Ok(GeoOrigin { lat_deg, lon_deg })
    }

    /// Checks a deserialised origin (see [`GeoOrigin::new`]).
    pub fn validate(&self, field: &str) -> Result<(), GeometryError> {
        GeoOrigin::new(self.lat_deg, self.lon_deg, field).map(|_| ())
    }

    /// The local (east, north) metres of a WGS84 point (on the ellipsoid).
    pub fn to_local(&self, lat_deg: f64, lon_deg: f64) -> [f64; 2] {
        let (o, p) = (ecef(self.lat_deg, self.lon_deg), ecef(lat_deg, lon_deg));
        let d = [p[0] - o[0], p[1] - o[1], p[2] - o[2]];
        let (lat, lon) = (self.lat_deg.to_radians(), self.lon_deg.to_radians());
        let east = -lon.sin() * d[0] + lon.cos() * d[1];
        let north = -lat.sin() * lon.cos() * d[0] - lat.sin() * lon.sin() * d[1] + lat.cos() * d[2];
        [east, north]
    }

    /// The WGS84 `[longitude, latitude]` (degrees, GeoJSON's order) of a local point.
    pub fn to_wgs84(&self, p: [f64; 2]) -> [f64; 2] {
        let lat0 = self.lat_deg.to_radians();
        let w = (1.0 - E2 * lat0.sin().powi(2)).sqrt();
        // Meridional and prime-vertical radii at the origin: metres per radian of lat / lon.
        let (m, n) = (A_M * (1.0 - E2) / w.powi(3), A_M / w);
        let (mut lat, mut lon) = (self.lat_deg + (p[1] / m).to_degrees(), self.lon_deg + (p[0] / (n * lat0.cos())).to_degrees());
        for _ in 0..4 {
            let q = self.to_local(lat, lon);
            lat += ((p[1] - q[1]) / m).to_degrees();
            lon += ((p[0] - q[0]) / (n * lat.to_radians().cos())).to_degrees();
        }
        [lon, lat]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_and_wgs84_invert_each_other() {
        let o = GeoOrigin::new(49.01160993928274, 8.43856470258739, "origin").unwrap();
        for p in [[0.0, 0.0], [120.0, -80.0], [-300.0, 250.0], [1500.0, 1500.0]] {
            let [lon, lat] = o.to_wgs84(p);
            let q = o.to_local(lat, lon);
            assert!((q[0] - p[0]).abs() < 1e-6 && (q[1] - p[1]).abs() < 1e-6, "{p:?} → {q:?}");
        }
        // One arc-second of latitude is about 30.9 m here; one of longitude 30.9·cos(49°) ≈ 20.3 m.
        let north = o.to_local(o.lat_deg + 1.0 / 3600.0, o.lon_deg);
        assert!((north[1] - 30.89).abs() < 0.05 && north[0].abs() < 1e-6, "{north:?}");
        let east = o.to_local(o.lat_deg, o.lon_deg + 1.0 / 3600.0);
        assert!((east[0] - 20.30).abs() < 0.05, "{east:?}");
    }

    #[test]
    fn out_of_range_origins_name_the_field() {
        assert_eq!(GeoOrigin::new(91.0, 0.0, "origin").unwrap_err().field, "origin.lat_deg");
        assert_eq!(GeoOrigin::new(10.0, f64::NAN, "origin").unwrap_err().field, "origin.lon_deg");
    }
}
