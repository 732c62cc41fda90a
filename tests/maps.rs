//! Sites from maps and answers in WGS84, through real HTTP: a J2735 MAP and a Lanelet2 map
//! register ready sites with their origin; `GET /v1/sites/{id}` and `/v1/predict` answer GeoJSON
//! that keeps RFC 7946's rules (exact type names, no `crs`, `[lon, lat]` positions of 2–3
//! numbers, LineStrings of ≥ 2 positions); a site without an origin says so (409); bad maps and
//! unknown formats are 422 naming the part and the map's element.

mod common;

use common::{KEY, Server, lane_geometry, lane_predict_request, multipart};
use serde_json::{Value, json};

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/maps").join(name)).unwrap()
}

/// Checks RFC 7946's rules on a FeatureCollection of LineStrings; returns its features.
fn check_rfc7946(doc: &Value) -> &Vec<Value> {
    fn no_crs(v: &Value) {
        match v {
            Value::Object(m) => {
                assert!(!m.contains_key("crs"), "RFC 7946 §4 removed `crs`: {v}");
                m.values().for_each(no_crs);
            }
            Value::Array(a) => a.iter().for_each(no_crs),
            _ => {}
        }
    }
    no_crs(doc);
    assert_eq!(doc["type"], "FeatureCollection");
    let features = doc["features"].as_array().expect("features is an array");
    assert!(!features.is_empty());
    for f in features {
        assert_eq!(f["type"], "Feature", "{f}");
        assert!(f["properties"].is_object(), "{f}");
        assert_eq!(f["geometry"]["type"], "LineString", "{f}");
        let coords = f["geometry"]["coordinates"].as_array().unwrap();
        assert!(coords.len() >= 2, "a LineString needs two or more positions: {f}");
        for p in coords {
            let p = p.as_array().unwrap();
            assert!((2..=3).contains(&p.len()) && p.iter().all(Value::is_f64), "{p:?}");
            let (lon, lat) = (p[0].as_f64().unwrap(), p[1].as_f64().unwrap());
            assert!((-180.0..=180.0).contains(&lon) && (-90.0..=90.0).contains(&lat), "{p:?}");
        }
    }
    features
}

fn geo_get(server: &Server, path: &str) -> common::Response {
    server.request("GET", path, &[("accept", "application/geo+json")], None)
}

#[test]
fn map_sites_answer_geojson_in_wgs84_and_sites_without_origin_say_so() {
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    common::ship_untrained(models.path(), "pooled-untrained");
    let server = Server::start(data.path(), models.path(), &[]);
    let key = format!("Bearer {KEY}");
    let post = |parts: &[(&str, Option<&str>, &[u8])]| {
        let (ct, body) = multipart(parts);
        server.request("POST", "/v1/sites", &[("content-type", &ct), ("authorization", &key)], Some(&body))
    };

    // A J2735 MAP registers a ready site, its origin the refPoint.
    let map = fixture("valid.map.json");
    let r = post(&[("site_id", None, b"k12110"), ("format", None, b"j2735_map"), ("map", Some("valid.map.json"), &map)]);
    assert_eq!(r.status, 201, "{}", r.text());
    let site = r.json()["site"].clone();
    assert_eq!(site["status"], "ready");
    assert_eq!(site["source"], "map");
    assert_eq!(site["origin"], json!({"lat_deg": 39.5952649, "lon_deg": -105.0914122}));
    assert_eq!(site["geometry"]["movements"].as_array().unwrap().len(), 17);

    // Its geometry in GeoJSON: 17 movements and 17 stop lines, lane 2's stop line where the
    // ODE converter puts lane 2's first node.
    let r = geo_get(&server, "/v1/sites/k12110");
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/geo+json"));
    let doc = r.json();
    let features = check_rfc7946(&doc);
    let kinds = |k: &str| features.iter().filter(|f| f["properties"]["kind"] == k).count();
    assert_eq!((kinds("movement"), kinds("stop_line")), (17, 17));
    let stop = features.iter().find(|f| f["properties"]["kind"] == "stop_line" && f["properties"]["movement_ids"] == json!(["2-19"])).unwrap();
    assert_eq!(stop["properties"]["signal_group"], "4");
    let c = &stop["geometry"]["coordinates"];
    let mid = |i: usize| (c[0][i].as_f64().unwrap() + c[1][i].as_f64().unwrap()) / 2.0;
    // Within 2e-6° (17 cm of longitude here; the converter projects on a sphere and lands 7 cm east).
    assert!((mid(0) - -105.09115232580189).abs() < 2e-6 && (mid(1) - 39.59533762007272).abs() < 2e-6, "{c}");
    // The plain answer is unchanged without the header.
    assert_eq!(server.get("/v1/sites/k12110").header("content-type"), Some("application/json"));

    // A prediction on lane 2 (approach 1, from the east, westbound) as one LineString per sample.
    let history: Vec<Value> = (-1..20).map(|k: i32| json!({"t_s": k as f64 * 0.1, "x_m": 70.0 - 0.8 * k as f64, "y_m": 8.0, "speed_mps": 8.0})).collect();
    let request = json!({"site_id": "k12110", "horizon_steps": 10, "samples": 3, "seed": 5, "format": "geojson",
                         "targets": [{"id": "ego", "class": "car", "history": history}]});
    let r = server.post("/v1/predict", &request);
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.header("content-type"), Some("application/geo+json"));
    let doc = r.json();
    let features = check_rfc7946(&doc);
    assert_eq!(features.len(), 3);
    for (k, f) in features.iter().enumerate() {
        let p = &f["properties"];
        assert_eq!((p["target_id"].as_str(), p["sample"].as_u64()), (Some("ego"), Some(k as u64)));
        let times = p["times_s"].as_array().unwrap();
        assert_eq!(times.len(), 11, "the current position, then 10 steps");
        assert_eq!(times.len(), f["geometry"]["coordinates"].as_array().unwrap().len());
        assert!((times[0].as_f64().unwrap() - 1.9).abs() < 1e-9);
        assert!(p["log_likelihood"].as_f64().unwrap().is_finite());
        assert_eq!(p["served_by"]["checkpoint_id"], "pooled-untrained");
    }
    // The same by Accept; `"format": "json"` overrides it.
    let bytes = serde_json::to_vec(&{
        let mut r = request.clone();
        r.as_object_mut().unwrap().remove("format");
        r
    })
    .unwrap();
    let r = server.request("POST", "/v1/predict", &[("content-type", "application/json"), ("accept", "application/geo+json")], Some(&bytes));
    assert_eq!(r.header("content-type"), Some("application/geo+json"), "{}", r.text());
    let mut as_json = request.clone();
    as_json["format"] = json!("json");
    let r = server.post("/v1/predict", &as_json);
    assert!(r.json()["targets"].is_array(), "{}", r.text());
    let mut bad = request.clone();
    bad["format"] = json!("kml");
    let r = server.post("/v1/predict", &bad);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("format")), "{}", r.text());

    // A JSON geometry with an origin: the vertex at (0, 0) is the origin, longitude first.
    let r = server.post("/v1/sites", &json!({"site_id": "lane-geo", "geometry": {"site_id": "lane-geo", "movements": lane_geometry()["movements"]},
                                            "origin": {"lat_deg": 49.0, "lon_deg": 8.0}}));
    assert_eq!(r.status, 201, "{}", r.text());
    let doc = geo_get(&server, "/v1/sites/lane-geo").json();
    let features = check_rfc7946(&doc);
    assert_eq!(features[0]["geometry"]["coordinates"][1], json!([8.0, 49.0]));
    let east = features[0]["geometry"]["coordinates"][2][0].as_f64().unwrap();
    assert!(east > 8.0 && (east - 8.0 - 50.0 / (111_320.0 * 49f64.to_radians().cos())).abs() < 1e-5, "{east}");
    let r = server.post("/v1/sites", &json!({"site_id": "lane-bad", "geometry": lane_geometry(), "origin": {"lat_deg": 95.0, "lon_deg": 8.0}}));
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("origin.lat_deg")), "{}", r.text());

    // A site without an origin answers GeoJSON with 409 saying so, JSON as before.
    assert_eq!(server.post("/v1/sites", &json!({"site_id": common::LANE_SITE, "geometry": lane_geometry()})).status, 201);
    let r = geo_get(&server, "/v1/sites/lane");
    assert_eq!(r.status, 409, "{}", r.text());
    assert_eq!(r.json()["error"]["code"], "no_origin");
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("has no WGS84 origin"));
    let mut geo_lane = lane_predict_request();
    geo_lane["format"] = json!("geojson");
    let r = server.post("/v1/predict", &geo_lane);
    assert_eq!((r.status, r.json()["error"]["code"].as_str()), (409, Some("no_origin")), "{}", r.text());
    assert_eq!(server.post("/v1/predict", &lane_predict_request()).status, 200);

    // Lanelet2 with the recording's origin; a map drawn around (0°, 0°) has none.
    let taf = fixture("k729_2022-03-16.osm");
    let r = post(&[("site_id", None, b"k729"), ("format", None, b"lanelet2"), ("origin_lat_deg", None, b"49.01160993928274"),
                   ("origin_lon_deg", None, b"8.43856470258739"), ("map", Some("k729.osm"), &taf)]);
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(r.json()["site"]["geometry"]["movements"].as_array().unwrap().len(), 21);
    assert_eq!(r.json()["site"]["origin"]["lat_deg"], 49.01160993928274);
    let features = geo_get(&server, "/v1/sites/k729").json();
    assert_eq!(check_rfc7946(&features).len(), 21);
    let sind = fixture("xian_shanglin_lanelet2.osm");
    let r = post(&[("site_id", None, b"xian"), ("format", None, b"lanelet2"), ("map", Some("xian.osm"), &sind)]);
    assert_eq!(r.status, 201, "{}", r.text());
    assert!(r.json()["site"]["origin"].is_null());

    // Bad uploads name the part, the file and the element.
    let r = post(&[("site_id", None, b"m1"), ("format", None, b"kml"), ("map", Some("a.kml"), b"<kml/>")]);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("format")), "{}", r.text());
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("j2735_map"));
    let r = post(&[("site_id", None, b"m1"), ("format", None, b"lanelet2")]);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("map")), "{}", r.text());
    let processed = fixture("sample.processed-map.json");
    let r = post(&[("site_id", None, b"m1"), ("format", None, b"j2735_map"), ("map", Some("sample.processed-map.json"), &processed)]);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("map")), "{}", r.text());
    let message = r.json()["error"]["message"].as_str().unwrap().to_string();
    assert!(message.starts_with("sample.processed-map.json: mapFeatureCollection.features[0]") && message.contains("lane 19"), "{message}");
    let broken = String::from_utf8(fixture("junction_traffic_light.osm")).unwrap().replacen("v='road'", "v='hovercraft'", 1);
    let r = post(&[("site_id", None, b"m1"), ("format", None, b"lanelet2"), ("map", Some("j.osm"), broken.as_bytes())]);
    assert_eq!(r.status, 422, "{}", r.text());
    assert!(r.json()["error"]["message"].as_str().unwrap().starts_with("j.osm: relation 10: unknown lanelet subtype"), "{}", r.text());
    let r = post(&[("site_id", None, b"m1"), ("format", None, b"lanelet2"), ("origin_lat_deg", None, b"49"), ("map", Some("k.osm"), &taf)]);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("origin_lon_deg")), "{}", r.text());
    let r = post(&[("site_id", None, b"m1"), ("format", None, b"j2735_map"), ("origin_lat_deg", None, b"49"), ("origin_lon_deg", None, b"8"),
                   ("map", Some("valid.map.json"), &map)]);
    assert_eq!(r.status, 422, "{}", r.text());
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("carries its own origin"), "{}", r.text());
    // Tracks uploaded with an origin keep it (their induced geometry is then georeferenced).
    let fcd = std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sumo/fcd.parquet")).unwrap();
    let r = post(&[("site_id", None, b"sumo-geo"), ("format", None, b"sumo"), ("origin_lat_deg", None, b"49.0"),
                   ("origin_lon_deg", None, b"8.0"), ("fcd", Some("fcd.parquet"), &fcd)]);
    assert_eq!(r.status, 202, "{}", r.text());
    assert_eq!(r.json()["site"]["origin"], json!({"lat_deg": 49.0, "lon_deg": 8.0}));
    // A map site registered twice is a conflict.
    let r = post(&[("site_id", None, b"k12110"), ("format", None, b"j2735_map"), ("map", Some("valid.map.json"), &map)]);
    assert_eq!(r.status, 409, "{}", r.text());
    assert_eq!(server.get("/health").status, 200);
}
