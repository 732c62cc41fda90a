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
    let stop =
        features.iter().find(|f| f["properties"]["kind"] == "stop_line" && f["properties"]["movement_ids"] == json!(["2-19"])).unwrap();
    assert_eq!(stop["properties"]["signal_group"], "4");
    let c = &stop["geometry"]["coordinates"];
    let mid = |i: usize| (c[0][i].as_f64().unwrap() + c[1][i].as_f64().unwrap()) / 2.0;
    // Within 2e-6° (17 cm of longitude here; the converter projects on a sphere and lands 7 cm east).
    assert!((mid(0) - -105.09115232580189).abs() < 2e-6 && (mid(1) - 39.59533762007272).abs() < 2e-6, "{c}");
    // The plain answer is unchanged without the header.
    assert_eq!(server.get("/v1/sites/k12110").header("content-type"), Some("application/json"));

    // A prediction on lane 2 (approach 1, from the east, westbound) as one LineString per sample.
    let history: Vec<Value> =
        (-1..20).map(|k: i32| json!({"t_s": k as f64 * 0.1, "x_m": 70.0 - 0.8 * k as f64, "y_m": 8.0, "speed_mps": 8.0})).collect();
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
    let r =
        server.request("POST", "/v1/predict", &[("content-type", "application/json"), ("accept", "application/geo+json")], Some(&bytes));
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
    let r = server.post(
        "/v1/sites",
        &json!({"site_id": "lane-geo", "geometry": {"site_id": "lane-geo", "movements": lane_geometry()["movements"]},
                                            "origin": {"lat_deg": 49.0, "lon_deg": 8.0}}),
    );
    assert_eq!(r.status, 201, "{}", r.text());
    let doc = geo_get(&server, "/v1/sites/lane-geo").json();
    let features = check_rfc7946(&doc);
    assert_eq!(features[0]["geometry"]["coordinates"][1], json!([8.0, 49.0]));
    let east = features[0]["geometry"]["coordinates"][2][0].as_f64().unwrap();
    assert!(east > 8.0 && (east - 8.0 - 50.0 / (111_320.0 * 49f64.to_radians().cos())).abs() < 1e-5, "{east}");
    let r =
        server.post("/v1/sites", &json!({"site_id": "lane-bad", "geometry": lane_geometry(), "origin": {"lat_deg": 95.0, "lon_deg": 8.0}}));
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
    let r = post(&[
        ("site_id", None, b"k729"),
        ("format", None, b"lanelet2"),
        ("origin_lat_deg", None, b"49.01160993928274"),
        ("origin_lon_deg", None, b"8.43856470258739"),
        ("map", Some("k729.osm"), &taf),
    ]);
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
    let r = post(&[
        ("site_id", None, b"m1"),
        ("format", None, b"j2735_map"),
        ("origin_lat_deg", None, b"49"),
        ("origin_lon_deg", None, b"8"),
        ("map", Some("valid.map.json"), &map),
    ]);
    assert_eq!(r.status, 422, "{}", r.text());
    assert!(r.json()["error"]["message"].as_str().unwrap().contains("carries its own origin"), "{}", r.text());
    // Tracks uploaded with an origin keep it (their induced geometry is then georeferenced).
    let fcd = std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sumo/fcd.parquet")).unwrap();
    let r = post(&[
        ("site_id", None, b"sumo-geo"),
        ("format", None, b"sumo"),
        ("origin_lat_deg", None, b"49.0"),
        ("origin_lon_deg", None, b"8.0"),
        ("fcd", Some("fcd.parquet"), &fcd),
    ]);
    assert_eq!(r.status, 202, "{}", r.text());
    assert_eq!(r.json()["site"]["origin"], json!({"lat_deg": 49.0, "lon_deg": 8.0}));
    // A map site registered twice is a conflict.
    let r = post(&[("site_id", None, b"k12110"), ("format", None, b"j2735_map"), ("map", Some("valid.map.json"), &map)]);
    assert_eq!(r.status, 409, "{}", r.text());
    assert_eq!(server.get("/health").status, 200);
}

/// A server on fresh data and model directories (kept alive by the first value) with one untrained
/// pooled checkpoint.
fn untrained_server() -> ([tempfile::TempDir; 2], Server) {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    common::ship_untrained(models.path(), "pooled-untrained");
    let server = Server::start(data.path(), models.path(), &[]);
    ([data, models], server)
}

/// POSTs a multipart form of `parts` to `path` with the test key.
fn post_form(server: &Server, path: &str, parts: &[(&str, Option<&str>, &[u8])]) -> common::Response {
    let (ct, body) = multipart(parts);
    server.request("POST", path, &[("content-type", &ct), ("authorization", &format!("Bearer {KEY}"))], Some(&body))
}

fn opendrive_fixture(name: &str) -> Vec<u8> {
    std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/opendrive").join(name)).unwrap()
}

#[test]
fn opendrive_and_sumo_networks_bring_their_georeference_and_tracks_confirm_a_map() {
    let (_dirs, server) = untrained_server();
    let post = |path: &str, parts: &[(&str, Option<&str>, &[u8])]| post_form(&server, path, parts);
    let fcd = std::fs::read(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sumo/fcd.parquet")).unwrap();

    // netconvert's OpenDRIVE of the SUMO fixture network: 20 movements, each with its own signal.
    let local = opendrive_fixture("local.xodr");
    let r = post("/v1/sites", &[("site_id", None, b"od-local"), ("format", None, b"opendrive"), ("map", Some("local.xodr"), &local)]);
    assert_eq!(r.status, 201, "{}", r.text());
    let site = r.json()["site"].clone();
    assert_eq!((site["source"].as_str(), site["origin"].is_null()), (Some("map"), true));
    assert_eq!(site["geometry"]["movements"].as_array().unwrap().len(), 20);
    assert_eq!(site["geometry"]["stop_lines"].as_array().unwrap().len(), 20);

    // The same network built from lon/lat nodes is georeferenced: stop lines by junction C.
    let geo = opendrive_fixture("geo.xodr");
    let r = post("/v1/sites", &[("site_id", None, b"od-geo"), ("format", None, b"opendrive"), ("map", Some("geo.xodr"), &geo)]);
    assert_eq!(r.status, 201, "{}", r.text());
    let origin = r.json()["site"]["origin"].clone();
    assert!((origin["lat_deg"].as_f64().unwrap() - 49.0098).abs() < 2e-5, "{origin}");
    let doc = geo_get(&server, "/v1/sites/od-geo").json();
    for f in check_rfc7946(&doc).iter().filter(|f| f["properties"]["kind"] == "stop_line") {
        let p = &f["geometry"]["coordinates"][0];
        // 16 m is about 2.2e-4° of longitude and 1.5e-4° of latitude here.
        let (dlon, dlat) = (p[0].as_f64().unwrap() - 8.4386, p[1].as_f64().unwrap() - 49.0116);
        assert!(dlon.abs() < 2.2e-4 && dlat.abs() < 1.5e-4, "{p}");
    }
    let r =
        post("/v1/sites", &[("site_id", None, b"od-bad"), ("format", None, b"opendrive"), ("map", Some("x.xodr"), b"<OpenDRIVE><road")]);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("map")), "{}", r.text());

    // A SUMO network's <location> georeferences the tracks uploaded with it.
    let geo_net = opendrive_fixture("geo.net.xml");
    let r = post(
        "/v1/sites",
        &[
            ("site_id", None, b"sumo-net-geo"),
            ("format", None, b"sumo"),
            ("fcd", Some("fcd.parquet"), &fcd),
            ("net", Some("geo.net.xml"), &geo_net),
        ],
    );
    assert_eq!(r.status, 202, "{}", r.text());
    let own = r.json()["site"]["origin"].clone();
    assert!((own["lat_deg"].as_f64().unwrap() - 49.0098).abs() < 2e-5 && (own["lon_deg"].as_f64().unwrap() - 8.4359).abs() < 3e-5, "{own}");
    let local_net = opendrive_fixture("local.net.xml");
    let r = post(
        "/v1/sites",
        &[
            ("site_id", None, b"sumo-net-local"),
            ("format", None, b"sumo"),
            ("fcd", Some("fcd.parquet"), &fcd),
            ("net", Some("local.net.xml"), &local_net),
        ],
    );
    assert_eq!(r.status, 202, "{}", r.text());
    assert!(r.json()["site"]["origin"].is_null(), "projParameter \"!\": no georeference");
    let r = post(
        "/v1/sites",
        &[
            ("site_id", None, b"sumo-net-both"),
            ("format", None, b"sumo"),
            ("origin_lat_deg", None, b"49"),
            ("origin_lon_deg", None, b"8"),
            ("fcd", Some("fcd.parquet"), &fcd),
            ("net", Some("geo.net.xml"), &geo_net),
        ],
    );
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("net")), "{}", r.text());

    // Tracks added to the map site confirm the movements its flows use (N→S and W→E through,
    // E→N right) and none other; the map's stop lines stay.
    let r = post("/v1/sites/od-local/tracks", &[("format", None, b"sumo"), ("fcd", Some("fcd.parquet"), &fcd)]);
    assert_eq!(r.status, 200, "{}", r.text());
    let body = r.json();
    let refinement = &body["refinement"];
    let matched = refinement["matched_tracks"].as_u64().unwrap();
    assert!(matched >= 3 && matched <= refinement["vehicle_tracks"].as_u64().unwrap(), "{refinement}");
    let movements = body["site"]["geometry"]["movements"].as_array().unwrap();
    let support: u64 = movements.iter().map(|m| m["support"].as_u64().unwrap()).sum();
    assert_eq!(support, matched);
    for m in movements.iter().filter(|m| m["support"].as_u64().unwrap() > 0) {
        assert!(m["turn"] == "through" || m["turn"] == "right", "{} confirmed as {}", m["id"], m["turn"]);
    }
    assert_eq!(refinement["unconfirmed_movements"].as_array().unwrap().len(), movements.iter().filter(|m| m["support"] == 0).count());
    assert_eq!(body["site"]["geometry"]["stop_lines"].as_array().unwrap().len(), 20);
    // Once only; not for sites registered from tracks; the site must exist.
    let r = post("/v1/sites/od-local/tracks", &[("format", None, b"sumo"), ("fcd", Some("fcd.parquet"), &fcd)]);
    assert_eq!(r.status, 409, "{}", r.text());
    let r = post("/v1/sites/sumo-net-local/tracks", &[("format", None, b"sumo"), ("fcd", Some("fcd.parquet"), &fcd)]);
    assert_eq!(r.status, 409, "{}", r.text());
    let r = post("/v1/sites/nowhere/tracks", &[("format", None, b"sumo"), ("fcd", Some("fcd.parquet"), &fcd)]);
    assert_eq!(r.status, 404, "{}", r.text());
    let r = post("/v1/sites/od-geo/tracks", &[("site_id", None, b"other"), ("format", None, b"sumo"), ("fcd", Some("fcd.parquet"), &fcd)]);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("site_id")), "{}", r.text());
    // The JSON form checks the recording's site id.
    let r = server.post("/v1/sites/od-geo/tracks", &json!({"recording": {"site_id": "other", "tracks": []}}));
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("recording.site_id")), "{}", r.text());
}

#[test]
fn a_map_site_with_sumo_tracks_is_evaluated_by_an_evaluate_job() {
    if common::skip_sumo() {
        return;
    }
    // Ten minutes of the SUMO fixture's three flows on the fixture network (the recording reaches
    // 200 m out along each leg, four times the map's 50 m approaches).
    let dir = tempfile::tempdir().unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let routes = std::fs::read_to_string(root.join("sumo/routes.rou.xml")).unwrap().replace("end=\"40\"", "end=\"600\"");
    std::fs::write(dir.path().join("r.rou.xml"), routes).unwrap();
    let status = std::process::Command::new("sumo")
        .arg("-n")
        .arg(root.join("opendrive/local.net.xml"))
        .args(["-r", "r.rou.xml", "--step-length", "0.1", "--end", "600", "--seed", "3", "--fcd-output", "fcd.parquet", "--no-step-log"])
        .current_dir(dir.path())
        .status()
        .expect("run sumo (pip install eclipse-sumo)");
    assert!(status.success());
    let fcd = std::fs::read(dir.path().join("fcd.parquet")).unwrap();

    let (_dirs, server) = untrained_server();
    let post = |path: &str, parts: &[(&str, Option<&str>, &[u8])]| post_form(&server, path, parts);
    let map = opendrive_fixture("local.xodr");
    assert_eq!(
        post("/v1/sites", &[("site_id", None, b"od"), ("format", None, b"opendrive"), ("map", Some("local.xodr"), &map)]).status,
        201
    );
    let r = post("/v1/sites/od/tracks", &[("format", None, b"sumo"), ("fcd", Some("fcd.parquet"), &fcd)]);
    assert_eq!(r.status, 200, "{}", r.text());
    let refinement = r.json()["refinement"].clone();
    // Cut to the map's extent, nearly every vehicle track follows one of its movements.
    let (kept, matched) = (refinement["vehicle_tracks"].as_u64().unwrap(), refinement["matched_tracks"].as_u64().unwrap());
    assert!(kept >= 50 && matched * 100 >= kept * 95, "{refinement}");
    assert!(refinement["samples_outside_dropped"].as_u64().unwrap() > 0);

    let job = server.post("/v1/jobs", &json!({"kind": "evaluate", "params": {"site_id": "od", "max_windows": 8}}));
    assert_eq!(job.status, 202, "{}", job.text());
    let done = server.wait_job(job.json()["id"].as_str().unwrap(), std::time::Duration::from_secs(300));
    assert_eq!(done["state"], "succeeded", "{done}");
    let evaluations = done["result"]["evaluations"].as_array().unwrap();
    // Every candidate (the untrained backbone and physics-cv) at every horizon, on real scenarios.
    assert_eq!(evaluations.len(), 6, "{done}");
    for e in evaluations {
        let ade = e["metrics"]["min_ade_m"].as_f64().unwrap();
        assert!(ade.is_finite() && ade > 0.0, "{e}");
    }
}
