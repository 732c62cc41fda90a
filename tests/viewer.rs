//! The viewer and the routes it needs, on loopback against the real binary: `GET
//! /v1/sites/{id}/recording` (windows, their bound, signal states led by the one in force, 404
//! and 409, bad parameters 422 naming them), `GET /v1/jobs` (newest first, filters, bounds),
//! the embedded page and its assets; then the page itself in headless Chromium
//! (`scripts/viewer_browser_check.py`): no console errors, one path per movement, a prediction
//! asked from the page drawn as N lines beside the truth, a screenshot under
//! `target/viewer-artifacts/` (and `docs/viewer.png` with `PHASESHIFT_UPDATE_DOCS_SCREENSHOT=1`).

mod common;

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use common::{KEY, LANE_SITE, Server, lane_geometry, ship_untrained};
use phaseshift::benchmark::fixture::four_leg;
use phaseshift::data::Recording;
use serde_json::{Value, json};

const SITE: &str = "viewer-4leg";

/// The four-leg fixture's recording (a few minutes, signals A and B) as site `SITE`.
fn fixture() -> Recording {
    let mut recording = four_leg(7, 4.0, 0.3, [40.0, -25.0], (0, 1), 3).recording;
    recording.site_id = SITE.into();
    recording
}

/// A server on the checkpoints in `models`, with the lane site (a geometry, no recording) and
/// `SITE` registered from the fixture's tracks, its induction done.
fn server_with_sites(data: &Path, models: &Path, recording: &Recording) -> Server {
    let server = Server::start(data, models, &[]);
    let r = server.post("/v1/sites", &json!({"site_id": LANE_SITE, "geometry": lane_geometry()}));
    assert_eq!(r.status, 201, "{}", r.text());
    let r = server.post("/v1/sites", &json!({"site_id": SITE, "recording": recording}));
    assert_eq!(r.status, 202, "{}", r.text());
    let job = server.wait_job(r.json()["job"]["id"].as_str().unwrap(), Duration::from_secs(180));
    assert_eq!(job["state"], "succeeded", "{job}");
    server
}

/// The error's field of a 4xx answer with `status`.
fn refused(server: &Server, path: &str, status: u16) -> String {
    let r = server.get(path);
    assert_eq!(r.status, status, "{path}: {}", r.text());
    r.json()["error"]["field"].as_str().unwrap_or_else(|| panic!("{path}: no field in {}", r.text())).to_string()
}

#[test]
fn recording_windows_jobs_list_and_the_embedded_page() {
    let (data, models) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let recording = fixture();
    ship_untrained(models.path(), "pooled");
    let server = server_with_sites(data.path(), models.path(), &recording);
    let (start, end) = recording.time_span_s().unwrap();

    // The sites say which hold a recording.
    let sites = server.get("/v1/sites").json();
    let has = |id: &str| sites.as_array().unwrap().iter().find(|s| s["id"] == id).unwrap()["has_recording"].clone();
    assert_eq!((has(SITE), has(LANE_SITE)), (json!(true), json!(false)));

    // The default window: the recording's first minute.
    let w = server.get(&format!("/v1/sites/{SITE}/recording")).json();
    assert_eq!((w["from_s"].as_f64().unwrap(), w["to_s"].as_f64().unwrap()), (start, start + 60.0));
    assert_eq!((w["start_s"].as_f64().unwrap(), w["end_s"].as_f64().unwrap()), (start, end));
    assert_eq!(w["max_window_s"], 60.0);

    // A window in the middle: every track with a sample inside, cut to it; each signal group led
    // by the change in force at its start.
    let (from, to) = (100.0, 130.0);
    let w = server.get(&format!("/v1/sites/{SITE}/recording?from_s={from}&to_s={to}")).json();
    let tracks = w["tracks"].as_array().unwrap();
    let expected = recording.tracks.iter().filter(|t| t.samples.iter().any(|s| s.t_s >= from && s.t_s <= to)).count();
    assert_eq!(tracks.len(), expected);
    assert!(expected > 0);
    for t in tracks {
        let samples = t["samples"].as_array().unwrap();
        assert!(samples.iter().all(|s| (from..=to).contains(&s["t_s"].as_f64().unwrap())), "{}", t["id"]);
        let original = recording.tracks.iter().find(|o| o.id == t["id"]).unwrap();
        assert_eq!(samples.len(), original.samples.iter().filter(|s| s.t_s >= from && s.t_s <= to).count());
    }
    let signals = w["signals"].as_array().unwrap();
    assert_eq!(signals.len(), recording.signals.len());
    for g in signals {
        let log = recording.signals.iter().find(|l| l.group_id == g["group_id"]).unwrap();
        let changes = g["changes"].as_array().unwrap();
        assert!(changes[0]["t_s"].as_f64().unwrap() <= from, "{g}");
        assert_eq!(changes[0]["raw_state"], log.raw_state_at(from).unwrap());
        assert_eq!(changes[0]["state"], serde_json::to_value(recording.signal_at(&log.group_id, from)).unwrap());
        assert!(changes[1..].iter().all(|c| (from..=to).contains(&c["t_s"].as_f64().unwrap())));
    }
    // Only one bound: a window of at most a minute from it.
    let w = server.get(&format!("/v1/sites/{SITE}/recording?to_s={}", start + 30.0)).json();
    assert_eq!((w["from_s"].as_f64().unwrap(), w["to_s"].as_f64().unwrap()), (start, start + 30.0));
    let w = server.get(&format!("/v1/sites/{SITE}/recording?from_s={}", end + 10.0)).json();
    assert!(w["tracks"].as_array().unwrap().is_empty());

    // Refusals name their field.
    let base = format!("/v1/sites/{SITE}/recording");
    assert_eq!(refused(&server, &format!("{base}?from_s=0&to_s=60.5"), 422), "to_s");
    assert_eq!(refused(&server, &format!("{base}?from_s=10&to_s=5"), 422), "to_s");
    assert_eq!(refused(&server, &format!("{base}?from_s=soon"), 422), "from_s");
    assert_eq!(refused(&server, &format!("{base}?from_s=NaN"), 422), "from_s");
    assert_eq!(refused(&server, &format!("{base}?to_s=1e9"), 422), "to_s");
    assert_eq!(refused(&server, &format!("{base}?from=0"), 422), "from");
    assert_eq!(refused(&server, "/v1/sites/nope/recording", 404), "id");
    assert_eq!(refused(&server, &format!("/v1/sites/{LANE_SITE}/recording"), 409), "id");

    // Jobs, newest first, by site and state.
    let r = server.post("/v1/jobs", &json!({"kind": "reroute", "params": {"site_id": LANE_SITE}}));
    assert_eq!(r.status, 202, "{}", r.text());
    let reroute = server.wait_job(r.json()["id"].as_str().unwrap(), Duration::from_secs(60));
    let all = server.get("/v1/jobs").json();
    let kinds: Vec<&str> = all.as_array().unwrap().iter().map(|j| j["kind"].as_str().unwrap()).collect();
    assert_eq!(kinds, ["reroute", "induce_geometry"]);
    assert_eq!(all[0]["id"], reroute["id"]);
    let of_site = server.get(&format!("/v1/jobs?site={SITE}&state=succeeded")).json();
    assert_eq!(of_site.as_array().unwrap().len(), 1);
    assert_eq!(of_site[0]["kind"], "induce_geometry");
    assert_eq!(server.get("/v1/jobs?state=running").json(), json!([]));
    assert_eq!(server.get("/v1/jobs?limit=1").json().as_array().unwrap().len(), 1);
    for (query, field) in [
        ("limit=0", "limit"),
        ("limit=201", "limit"),
        ("limit=x", "limit"),
        ("state=done", "state"),
        ("site=.x", "site"),
        ("sites=a", "sites"),
    ] {
        assert_eq!(refused(&server, &format!("/v1/jobs?{query}"), 422), field, "{query}");
    }

    // The page and its assets, embedded, same-origin only.
    let page = server.get("/viewer");
    assert_eq!(page.status, 200);
    assert!(page.header("content-type").unwrap().starts_with("text/html"));
    assert!(page.header("content-security-policy").unwrap().contains("default-src 'none'"));
    assert!(page.text().contains("/viewer/viewer.js"));
    for (path, kind) in [("/viewer/viewer.js", "text/javascript"), ("/viewer/viewer.css", "text/css")] {
        let r = server.get(path);
        assert_eq!(r.status, 200, "{path}");
        assert!(r.header("content-type").unwrap().starts_with(kind), "{path}");
        assert!(!r.text().contains("https://"), "{path} loads from elsewhere");
    }
}

/// A vehicle of `recording` and a moment at which it has 21 consecutive samples behind it (what
/// the API needs without headings) and 50 ahead, while it moves (10 m over those 50): what the
/// page predicts from.
fn predictable(recording: &Recording) -> (String, f64) {
    for track in recording.tracks.iter().filter(|t| t.class.is_vehicle()) {
        let s = &track.samples;
        for a in 20..s.len().saturating_sub(50) {
            let consecutive = s[a + 50].step() - s[a - 20].step() == 70;
            let moved = (s[a].x_m - s[a - 20].x_m).hypot(s[a].y_m - s[a - 20].y_m) > 3.0
                && (s[a + 50].x_m - s[a].x_m).hypot(s[a + 50].y_m - s[a].y_m) > 10.0;
            if consecutive && moved {
                return (track.id.clone(), s[a].t_s);
            }
        }
    }
    panic!("no track to predict");
}

#[test]
fn the_viewer_in_headless_chromium() {
    if common::skip_browser() {
        return;
    }
    // The shipped checkpoints: the pooled backbone draws a fan worth a screenshot.
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let data = tempfile::tempdir().unwrap();
    let recording = fixture();
    let server = server_with_sites(data.path(), &root.join("models"), &recording);
    let site = server.get(&format!("/v1/sites/{SITE}")).json();
    let movements = site["geometry"]["movements"].as_array().unwrap().len();
    assert!(movements >= 4, "{movements} movements");
    let (agent, t) = predictable(&recording);

    let artifacts = root.join("target/viewer-artifacts");
    let mut command = Command::new("python3");
    command.arg(root.join("scripts/viewer_browser_check.py")).args([
        "--url",
        &format!("http://{}", server.addr),
        "--site",
        SITE,
        "--movements",
        &movements.to_string(),
        "--agent",
        &agent,
        "--t",
        &format!("{t:.1}"),
        "--samples",
        "12",
        "--key",
        KEY,
    ]);
    command.arg("--artifacts").arg(&artifacts);
    if std::env::var_os("PHASESHIFT_UPDATE_DOCS_SCREENSHOT").is_some() {
        command.arg("--docs-shot").arg(root.join("docs/viewer.png"));
    }
    let out = command.output().expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "the browser check failed (artefacts in {})", artifacts.display());
    let summary: Value = serde_json::from_str(stdout.lines().last().unwrap_or("")).expect("a JSON summary");
    assert_eq!(summary["movement_paths"], movements);
    assert_eq!(summary["fan_lines"], 12);
    assert_eq!(summary["truth_lines"], 1);
    assert!(artifacts.join("viewer.png").metadata().unwrap().len() > 10_000);
}
