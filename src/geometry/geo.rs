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

/// A projected map frame: map metres, turned by `hdg_rad` and shifted by `offset_m` into the
/// coordinates of a PROJ projection (OpenDRIVE's `<geoReference>` and header `<offset>`; a SUMO
/// network's `projParameter` with the negated `netOffset`).
pub struct ProjectedFrame {
    proj: proj4rs::Proj,
    wgs84: proj4rs::Proj,
    offset_m: [f64; 2],
    hdg_rad: f64,
}

impl ProjectedFrame {
    /// The frame of PROJ string `proj`; an unknown or geographic (lat/lon) projection is an error.
    pub fn new(proj: &str, offset_m: [f64; 2], hdg_rad: f64) -> Result<ProjectedFrame, String> {
        let parsed = proj4rs::Proj::from_proj_string(proj).map_err(|e| format!("PROJ string {proj:?}: {e}"))?;
        if parsed.is_latlong() || parsed.is_geocent() {
            return Err(format!("PROJ string {proj:?} is not a projected frame in metres"));
        }
        if !(offset_m.iter().all(|v| v.is_finite()) && hdg_rad.is_finite()) {
            return Err(format!("offset ({}, {}) m, heading {hdg_rad} rad must be finite", offset_m[0], offset_m[1]));
        }
        let wgs84 = proj4rs::Proj::from_proj_string("+proj=longlat +ellps=WGS84 +datum=WGS84 +no_defs").map_err(|e| e.to_string())?;
        Ok(ProjectedFrame { proj: parsed, wgs84, offset_m, hdg_rad })
    }

    /// The WGS84 (latitude, longitude) in degrees of map point `p`.
    pub fn to_wgs84(&self, p: [f64; 2]) -> Result<(f64, f64), String> {
        let (c, s) = (self.hdg_rad.cos(), self.hdg_rad.sin());
        let mut q = (c * p[0] - s * p[1] + self.offset_m[0], s * p[0] + c * p[1] + self.offset_m[1], 0.0);
        proj4rs::transform::transform(&self.proj, &self.wgs84, &mut q).map_err(|e| format!("point ({}, {}) m: {e}", p[0], p[1]))?;
        Ok((q.1.to_degrees(), q.0.to_degrees()))
    }

    /// The origin at map point (0, 0) and the exact conversion of map points onto the east-north
    /// plane there (points that cannot be projected become NaN, which site validation refuses).
    pub fn tangent_plane(self) -> Result<(GeoOrigin, impl Fn([f64; 2]) -> [f64; 2]), String> {
        let (lat, lon) = self.to_wgs84([0.0, 0.0])?;
        let origin = GeoOrigin::new(lat, lon, "origin").map_err(|e| e.message)?;
        let convert = move |p: [f64; 2]| match self.to_wgs84(p) {
            Ok((lat, lon)) => origin.to_local(lat, lon),
            Err(_) => [f64::NAN, f64::NAN],
        };
        Ok((origin, convert))
    }
}

/// Moves `recording` from a projected frame onto the east-north plane at the frame's (0, 0),
/// which it returns as the origin: every position exactly, every heading hint turned by the
/// angle between the frame's and the plane's axes there (the grid convergence; it changes by
/// well under 0.01° across an intersection).
pub fn georeference_recording(recording: &mut crate::data::Recording, frame: ProjectedFrame) -> Result<GeoOrigin, String> {
    let (origin, to_plane) = frame.tangent_plane()?;
    let (o, x_axis) = (to_plane([0.0, 0.0]), to_plane([1.0, 0.0]));
    let turn_rad = (x_axis[1] - o[1]).atan2(x_axis[0] - o[0]);
    for track in &mut recording.tracks {
        for s in &mut track.samples {
            [s.x_m, s.y_m] = to_plane([s.x_m, s.y_m]);
            s.heading_rad = s.heading_rad.map(|h| super::path::wrap(h + turn_rad));
        }
    }
    Ok(origin)
}

/// Reads the SUMO network `net`'s `<location>`; when it names a projection, moves `recording`
/// onto the east-north plane at the network's (0, 0) and returns that origin (a network without
/// one leaves the recording in its own frame: `None`).
pub fn georeference_by_sumo_net(
    recording: &mut crate::data::Recording,
    net: &std::path::Path,
) -> Result<Option<GeoOrigin>, crate::data::ImportError> {
    use crate::data::{ImportError, Location};
    let location = crate::data::sumo::read_location(net)?;
    let Some(proj) = location.proj else { return Ok(None) };
    let at = || Location::file(&net.display().to_string());
    let [x, y] = location.net_offset_m;
    let frame = ProjectedFrame::new(&proj, [-x, -y], 0.0).map_err(|e| ImportError::invalid(at(), e))?;
    georeference_recording(recording, frame).map(Some).map_err(|e| ImportError::invalid(at(), e))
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
    fn a_utm_frame_lands_on_its_own_origin() {
        // netconvert's network of nodes given in lon/lat (tests/fixtures/opendrive/geo.net.xml):
        // junction C, at 8.4386° E, 49.0116° N, lies at (197.44, 200.10) m of the network frame,
        // which is UTM 32N less (-458749.98, -5428697.02) m. The tangent plane at the frame's (0, 0)
        // agrees with the projection to within its scale (0.9996) over 100 m, and its north stays
        // north within the grid convergence (under 1.5° there).
        let utm = "+proj=utm +zone=32 +ellps=WGS84 +datum=WGS84 +units=m +no_defs";
        let frame = ProjectedFrame::new(utm, [458749.98, 5428697.02], 0.0).unwrap();
        let (lat, lon) = frame.to_wgs84([197.44, 200.10]).unwrap();
        assert!((lat - 49.0116).abs() < 2e-7 && (lon - 8.4386).abs() < 2e-7, "{lat} {lon}");
        let (_, to_plane) = frame.tangent_plane().unwrap();
        let north = to_plane([0.0, 100.0]);
        assert!((north[0].hypot(north[1]) - 100.04).abs() < 0.02, "{north:?}");
        assert!(north[0].atan2(north[1]).to_degrees().abs() < 1.5, "{north:?}");
        assert!(ProjectedFrame::new("+proj=longlat +datum=WGS84", [0.0, 0.0], 0.0).is_err());
        assert!(ProjectedFrame::new("+proj=nonsense", [0.0, 0.0], 0.0).is_err());
    }

    #[test]
    fn a_recording_moves_onto_the_plane_with_its_headings_turned() {
        use crate::data::{AgentClass, Recording, Sample, SignalMapping, Track};
        let utm = "+proj=utm +zone=32 +ellps=WGS84 +datum=WGS84 +units=m +no_defs";
        let frame = ProjectedFrame::new(utm, [458749.98, 5428697.02], 0.0).unwrap();
        // Junction C of the fixture network, heading due grid north.
        let sample = Sample { t_s: 0.0, x_m: 197.44, y_m: 200.10, heading_rad: Some(std::f64::consts::FRAC_PI_2), speed_mps: Some(5.0) };
        let track = Track { id: "v".into(), class: AgentClass::Car, samples: vec![sample] };
        let mut recording =
            Recording { site_id: "s".into(), tracks: vec![track], signals: vec![], signal_mapping: SignalMapping::default() };
        let origin = georeference_recording(&mut recording, frame).unwrap();
        let moved = recording.tracks[0].samples[0];
        let c = origin.to_local(49.0116, 8.4386);
        assert!((moved.x_m - c[0]).abs() < 0.05 && (moved.y_m - c[1]).abs() < 0.05, "{moved:?} vs {c:?}");
        // West of zone 32's central meridian (9° E) grid north lies west of true north, by the
        // convergence (9° − 8.44°) · sin 49.01° ≈ 0.42°: a grid-north heading turns left by it.
        let turn = moved.heading_rad.unwrap() - std::f64::consts::FRAC_PI_2;
        assert!((turn.to_degrees() - 0.42).abs() < 0.05, "{}", turn.to_degrees());
        assert_eq!(moved.speed_mps, Some(5.0));
    }

    #[test]
    fn out_of_range_origins_name_the_field() {
        assert_eq!(GeoOrigin::new(91.0, 0.0, "origin").unwrap_err().field, "origin.lat_deg");
        assert_eq!(GeoOrigin::new(10.0, f64::NAN, "origin").unwrap_err().field, "origin.lon_deg");
    }
}
