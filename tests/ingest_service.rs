//! Forgiving ingest and hint checks through real HTTP: a recording with repeated timestamps is
//! refused strictly (422 naming the sample) and accepted with `repair`, whose report counts
//! them; a TAF-BW upload (multipart, `format=interaction`) is strict or repaired the same way;
//! a predict request whose speeds disagree with its positions gets a warning and the
//! predictions of the same request without speeds.

mod common;

use common::{KEY, Server};
use serde_json::{Value, json};

/// Four cars along +x at 10 Hz, 60 samples each, with `repeats` samples written twice
/// (spread evenly over the tracks).
fn recording(site_id: &str, repeats: usize) -> (Value, usize) {
    let mut tracks = Vec::new();
    let mut written = 0;
    for c in 0..4 {
        let mut samples = Vec::new();
        for k in 0..60 {
            let s =
                json!({"t_s": k as f64 * 0.1, "x_m": -40.0 + 0.9 * k as f64, "y_m": 3.0 * c as f64, "speed_mps": 9.0, "heading_rad": 0.0});
            samples.push(s.clone());
            // Track c repeats samples 5, 7, 9, ... until its share is written.
            if k >= 5 && k % 2 == 1 && (k - 5) / 2 < repeats / 4 + usize::from(c < repeats % 4) {
                samples.push(s);
            }
        }
        written += samples.len();
        tracks.push(json!({"id": format!("c{c}"), "class": "car", "samples": samples}));
    }
    (json!({"site_id": site_id, "tracks": tracks}), written)
}

fn tally<'a>(report: &'a Value, kind: &str) -> &'a Value {
    report["repairs"].as_array().unwrap().iter().find(|t| t["kind"] == kind).unwrap_or_else(|| panic!("no {kind} in {report}"))
}

#[test]
fn repeated_timestamps_are_refused_strictly_and_repaired_on_request() {
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    let server = Server::start(data.path(), models.path(), &[]);

    let (strict, written) = recording("rep1", 104);
    assert_eq!(written, 240 + 104);
    let r = server.post("/v1/sites", &json!({"site_id": "rep1", "recording": strict}));
    assert_eq!(r.status, 422, "{}", r.text());
    // The first repeat: track c0's sample 5 written again as its row 6.
    assert_eq!(r.json()["error"]["field"], "recording.tracks[id=c0].samples[6]", "{}", r.text());
    assert!(server.get("/v1/sites/rep1").status == 404);

    let (repaired, _) = recording("rep2", 104);
    let r = server.post("/v1/sites", &json!({"site_id": "rep2", "recording": repaired, "repair": true}));
    assert_eq!(r.status, 202, "{}", r.text());
    let report = &r.json()["ingest_report"];
    assert_eq!(report["repair"], true);
    let repeated = tally(report, "repeated_time");
    assert_eq!(repeated["count"], 104, "{report}");
    let examples = repeated["examples"].as_array().unwrap();
    assert_eq!(examples.len(), 5);
    assert_eq!((examples[0]["track_id"].as_str(), examples[0]["row"].as_u64()), (Some("c0"), Some(6)));
    assert_eq!(report["received"], json!({"tracks": 4, "samples": 344}));
    assert_eq!(report["kept"], json!({"tracks": 4, "samples": 240}));
    for kind in ["non_finite", "decreasing_time", "gap_split", "empty_track", "speed_rederived", "heading_rederived"] {
        assert_eq!(tally(report, kind)["count"], 0, "{kind}: {report}");
    }
    assert_eq!(report["hints"]["tracks_checked"], 4);
    assert!((report["hints"]["median_speed_ratio"].as_f64().unwrap() - 1.0).abs() < 1e-9, "{report}");
    assert_eq!(server.get("/v1/sites/rep2").status, 200);
    // A non-boolean `repair` is refused by the strict body parser.
    let r = server.post("/v1/sites", &json!({"site_id": "rep3", "recording": recording("rep3", 0).0, "repair": "yes"}));
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("repair")), "{}", r.text());
}

#[test]
fn a_taf_bw_upload_is_strict_or_repaired_and_names_the_file() {
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    let server = Server::start(data.path(), models.path(), &[]);
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/taf-bw-k729");
    let read = |f: &str| std::fs::read(fixtures.join(f)).unwrap();
    let meta = read("meta_data.csv");
    // Clip 022 with its data row 20 written twice.
    let text = String::from_utf8(read("vehicle_tracks_022.csv")).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines.insert(22, lines[21]);
    let damaged = lines.join("\n").into_bytes();
    let clip_024 = read("vehicle_tracks_024.csv");
    let key = format!("Bearer {KEY}");
    let post = |site: &str, repair: Option<&str>, with_meta: bool| {
        let mut parts: Vec<(&str, Option<&str>, &[u8])> = vec![
            ("site_id", None, site.as_bytes()),
            ("format", None, b"interaction"),
            ("tracks", Some("vehicle_tracks_022.csv"), &damaged),
            ("tracks", Some("vehicle_tracks_024.csv"), &clip_024),
        ];
        if with_meta {
            parts.push(("meta", Some("meta_data.csv"), &meta));
        }
        if let Some(r) = repair {
            parts.push(("repair", None, r.as_bytes()));
        }
        let (ct, body) = common::multipart(&parts);
        server.request("POST", "/v1/sites", &[("content-type", &ct), ("authorization", &key)], Some(&body))
    };
    let r = post("k729-strict", None, true);
    assert_eq!(r.status, 422, "{}", r.text());
    let error = &r.json()["error"];
    assert_eq!(error["field"], "tracks");
    let message = error["message"].as_str().unwrap();
    assert!(message.contains("vehicle_tracks_022.csv") && message.contains("row 21") && !message.contains("/tmp"), "{message}");

    let r = post("k729-repaired", Some("true"), true);
    assert_eq!(r.status, 202, "{}", r.text());
    let report = &r.json()["ingest_report"];
    assert_eq!(tally(report, "repeated_time")["count"], 1, "{report}");
    // 131 + 166 data rows, one of them the repeat; 3 + 3 tracks.
    assert_eq!(report["received"], json!({"tracks": 6, "samples": 298}));
    assert_eq!(report["kept"], json!({"tracks": 6, "samples": 297}));

    let r = post("k729-no-meta", Some("true"), false);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("meta")), "{}", r.text());
    let r = post("k729-bad-flag", Some("maybe"), true);
    assert_eq!((r.status, r.json()["error"]["field"].as_str()), (422, Some("repair")), "{}", r.text());
}

#[test]
fn predict_ignores_speeds_that_disagree_with_the_positions_and_says_so() {
    let data = tempfile::tempdir().unwrap();
    let models = tempfile::tempdir().unwrap();
    common::ship_untrained(models.path(), "pooled-untrained");
    let server = Server::start(data.path(), models.path(), &[]);
    let r = server.post("/v1/sites", &json!({"site_id": common::LANE_SITE, "geometry": common::lane_geometry()}));
    assert_eq!(r.status, 201, "{}", r.text());

    // The ego moves 0.8 m per 10-Hz step: 8 m/s. `speed` rewrites its stated speeds.
    let with_speed = |speed: Option<f64>| {
        let mut request = common::lane_predict_request();
        for s in request["targets"][0]["history"].as_array_mut().unwrap() {
            match speed {
                Some(v) => s["speed_mps"] = json!(v),
                None => {
                    s.as_object_mut().unwrap().remove("speed_mps");
                }
            }
        }
        let r = server.post("/v1/predict", &request);
        assert_eq!(r.status, 200, "{}", r.text());
        r.json()
    };
    let without = with_speed(None);
    let fast = with_speed(Some(1.8 * 8.0));
    let close = with_speed(Some(1.1 * 8.0));
    assert!(without.get("warnings").is_none(), "{without}");

    let warnings = fast["warnings"].as_array().unwrap_or_else(|| panic!("no warnings: {fast}"));
    assert_eq!(warnings.len(), 1, "{fast}");
    assert_eq!((warnings[0]["track_id"].as_str(), warnings[0]["field"].as_str()), (Some("ego"), Some("speed_mps")));
    assert!(warnings[0]["message"].as_str().unwrap().contains("1.80×"), "{}", warnings[0]);
    assert_eq!(fast["targets"], without["targets"], "a dropped speed must predict as no speed");

    // Within tolerance the hint is used: the answer differs from the one without speeds, so
    // the equality above is the hint being dropped, not the speed being ignored anyway.
    assert!(close.get("warnings").is_none(), "{close}");
    assert_ne!(close["targets"], without["targets"]);
}
