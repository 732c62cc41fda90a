//! Shared by the service tests: the real binary on a random loopback port, a minimal HTTP/1.1
//! client over `std::net`, and a tiny checkpoint trained on a recording; for the harmonizer's
//! tests, a scene's tokens as one feature list; for the SUMO tests, the skip switch and
//! `bench generate`; for the browser test, its skip switch.

#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

/// The API key the tests configure.
pub const KEY: &str = "test-key-1";

/// The one-movement site of [`lane_geometry`].
pub const LANE_SITE: &str = "lane";

/// A one-movement site along +x with a stop line at x = 30.
pub fn lane_geometry() -> Value {
    serde_json::json!({
        "site_id": LANE_SITE,
        "movements": [{"id": "m0", "entry_zone": "w", "exit_zone": "e", "turn": "through",
                       "polyline": [[-50.0, 0.0], [0.0, 0.0], [50.0, 0.0]], "support": 10}],
        "stop_lines": [{"segment": [[30.0, -2.0], [30.0, 2.0]], "movement_ids": ["m0"], "signal_group": "1"}],
        "signal_mapping": {"default": {"G": "protected_green", "r": "red"}}
    })
}

/// `n` samples at 10 Hz from `t0` (a multiple of 0.1 s) of a car at 8 m/s along the lane, at
/// x = −20 m at time 0.
pub fn lane_history(n: usize, t0: f64) -> Vec<Value> {
    let k0 = (t0 / 0.1).round() as i64;
    (k0..k0 + n as i64)
        .map(|k| serde_json::json!({"t_s": k as f64 * 0.1, "x_m": -20.0 + 0.8 * k as f64, "y_m": 0.0, "speed_mps": 8.0}))
        .collect()
}

/// A valid 10-step, 3-sample prediction request on the lane, with a leader and a green signal.
/// The history has no headings, so it starts one step before the 20 the model reads (from −0.1 s):
/// a heading is derived from the step before, never from the next one.
pub fn lane_predict_request() -> Value {
    serde_json::json!({
        "site_id": LANE_SITE, "horizon_steps": 10, "samples": 3, "seed": 1,
        "targets": [{"id": "ego", "class": "car", "history": lane_history(21, -0.1)}],
        "context": {"tracks": [{"id": "lead", "class": "car", "samples": lane_history(30, 0.0).iter().map(|s| {
            let mut s = s.clone(); s["x_m"] = serde_json::json!(s["x_m"].as_f64().unwrap() + 10.0); s }).collect::<Vec<_>>()}],
            "signals": [{"group_id": "1", "changes": [{"t_s": 0.0, "raw_state": "G"}]}]}
    })
}

/// Writes an untrained `tiny` pooled checkpoint `name` into a models directory.
pub fn ship_untrained(models: &Path, name: &str) {
    use candle_core::{DType, Device};
    use phaseshift::checkpoint::{CheckpointMeta, save_checkpoint};
    use phaseshift::model::{ModelConfig, PhaseShift};
    let cfg = ModelConfig::tiny();
    let (_, varmap) = PhaseShift::init(&cfg, 4, DType::F32, &Device::Cpu).unwrap();
    save_checkpoint(&models.join(name), &varmap, &CheckpointMeta::new("tiny", &cfg, serde_json::json!({"regime": "pooled"}))).unwrap();
}

/// A server with an untrained `pooled` checkpoint and the lane site registered.
pub fn lane_server(data: &Path, models: &Path) -> Server {
    ship_untrained(models, "pooled");
    let server = Server::start(data, models, &[]);
    let r = server.post("/v1/sites", &serde_json::json!({"site_id": LANE_SITE, "geometry": lane_geometry()}));
    assert_eq!(r.status, 201, "{}", r.text());
    server
}

/// A `multipart/form-data` body of `(name, file name, bytes)` parts.
pub fn multipart(parts: &[(&str, Option<&str>, &[u8])]) -> (String, Vec<u8>) {
    let boundary = "phaseshift-test-boundary-7d1f";
    let mut body = Vec::new();
    for (name, file, bytes) in parts {
        body.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        match file {
            Some(f) => body.extend_from_slice(
                format!(
                    "Content-Disposition: form-data; name=\"{name}\"; filename=\"{f}\"\r\nContent-Type: application/octet-stream\r\n\r\n"
                )
                .as_bytes(),
            ),
            None => body.extend_from_slice(format!("Content-Disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes()),
        }
        body.extend_from_slice(bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// A running `phaseshift serve`.
pub struct Server {
    pub child: Child,
    pub addr: SocketAddr,
    /// Where its gRPC services listen.
    pub grpc_addr: SocketAddr,
    pub data_dir: PathBuf,
    pub models_dir: PathBuf,
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

impl Server {
    /// Starts the binary on a free port (gRPC on another) and waits for `/health`.
    pub fn start(data_dir: &Path, models_dir: &Path, extra: &[&str]) -> Server {
        Server::start_with_env(data_dir, models_dir, extra, &[])
    }

    /// As [`Server::start`], with extra environment variables.
    pub fn start_with_env(data_dir: &Path, models_dir: &Path, extra: &[&str], env: &[(&str, &str)]) -> Server {
        let addr: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
        let grpc_addr: SocketAddr = format!("127.0.0.1:{}", free_port()).parse().unwrap();
        let child = Command::new(env!("CARGO_BIN_EXE_phaseshift"))
            .envs(env.iter().copied())
            .args(["serve", "--addr", &addr.to_string(), "--grpc-addr", &grpc_addr.to_string()])
            .arg("--data-dir")
            .arg(data_dir)
            .arg("--models-dir")
            .arg(models_dir)
            .args(extra)
            .env("PHASESHIFT_API_KEYS", format!("{KEY},second-key"))
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the phaseshift binary starts");
        let server = Server { child, addr, grpc_addr, data_dir: data_dir.to_path_buf(), models_dir: models_dir.to_path_buf() };
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(60) {
            if let Ok(r) = server.try_request("GET", "/health", &[], None)
                && r.status == 200
            {
                return server;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("the server did not answer /health within 60 s");
    }

    /// Kills the process with SIGKILL (no shutdown path runs) and reaps it.
    pub fn kill9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// One request; panics on a transport error.
    pub fn request(&self, method: &str, path: &str, headers: &[(&str, &str)], body: Option<&[u8]>) -> Response {
        self.try_request(method, path, headers, body).unwrap_or_else(|e| panic!("{method} {path}: {e}"))
    }

    /// One request.
    pub fn try_request(&self, method: &str, path: &str, headers: &[(&str, &str)], body: Option<&[u8]>) -> std::io::Result<Response> {
        http(self.addr, method, path, headers, body)
    }

    /// GET returning JSON.
    pub fn get(&self, path: &str) -> Response {
        self.request("GET", path, &[], None)
    }

    /// POST of a JSON value with the test key.
    pub fn post(&self, path: &str, body: &Value) -> Response {
        let bytes = serde_json::to_vec(body).unwrap();
        self.request("POST", path, &[("content-type", "application/json"), ("authorization", &format!("Bearer {KEY}"))], Some(&bytes))
    }

    /// Polls job `id` until it ends; returns its record.
    pub fn wait_job(&self, id: &str, limit: Duration) -> Value {
        let t0 = Instant::now();
        loop {
            let job = self.get(&format!("/v1/jobs/{id}")).json();
            let state = job["state"].as_str().unwrap_or("").to_string();
            if ["succeeded", "failed", "cancelled"].contains(&state.as_str()) {
                return job;
            }
            assert!(t0.elapsed() < limit, "job {id} still {state} after {limit:?}");
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// An HTTP answer.
#[derive(Debug, Clone)]
pub struct Response {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Response {
    /// The body as JSON (panics with the body when it is not).
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }

    /// A header's value.
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.as_str())
    }

    /// The body as text.
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// A minimal HTTP/1.1 exchange with `Connection: close`.
pub fn http(addr: SocketAddr, method: &str, path: &str, headers: &[(&str, &str)], body: Option<&[u8]>) -> std::io::Result<Response> {
    let mut stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
    stream.set_read_timeout(Some(Duration::from_secs(120)))?;
    let mut head = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    if let Some(b) = body {
        head.push_str(&format!("Content-Length: {}\r\n", b.len()));
    }
    head.push_str("\r\n");
    stream.write_all(head.as_bytes())?;
    if let Some(b) = body {
        // The server may answer (413) and close before reading a large body.
        let _ = stream.write_all(b);
    }
    let mut raw = Vec::new();
    let _ = stream.read_to_end(&mut raw);
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n").ok_or_else(|| std::io::Error::other("no HTTP head"))?;
    let head = String::from_utf8_lossy(&raw[..split]).into_owned();
    let mut lines = head.split("\r\n");
    let status: u16 = lines
        .next()
        .and_then(|l| l.split(' ').nth(1))
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| std::io::Error::other("bad status line"))?;
    let headers: Vec<(String, String)> =
        lines.filter_map(|l| l.split_once(':')).map(|(k, v)| (k.trim().to_string(), v.trim().to_string())).collect();
    let mut body = raw[split + 4..].to_vec();
    if headers.iter().any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked")) {
        body = dechunk(&body);
    }
    Ok(Response { status, headers, body })
}

fn dechunk(mut data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = data.windows(2).position(|w| w == b"\r\n") {
        let size = usize::from_str_radix(String::from_utf8_lossy(&data[..eol]).trim(), 16).unwrap_or(0);
        if size == 0 {
            break;
        }
        out.extend_from_slice(&data[eol + 2..eol + 2 + size]);
        data = &data[eol + 2 + size + 2..];
    }
    out
}

/// Trains a `tiny` backbone for `steps` AdamW steps on `recording`'s 28-step windows over
/// `geometry`'s map and writes it as checkpoint `name` in `dir` with `extra` metadata.
pub fn train_tiny(
    recording: &phaseshift::data::Recording,
    geometry: &phaseshift::geometry::SiteGeometry,
    steps: usize,
    dir: &Path,
    name: &str,
    extra: Value,
) {
    use candle_core::{DType, Device};
    use candle_nn::{Optimizer, ParamsAdamW};
    use phaseshift::checkpoint::{CheckpointMeta, save_checkpoint};
    use phaseshift::harmonize::map::SceneMap;
    use phaseshift::harmonize::{HarmonizeConfig, Harmonizer};
    use phaseshift::model::{Batch, Mode, ModelConfig, PhaseShift, WindowView};
    use rand::SeedableRng;
    use rand::seq::SliceRandom;

    let cfg = ModelConfig::tiny();
    let map = SceneMap::from_geometry(geometry, HarmonizeConfig::default().map_radius_m);
    let h = Harmonizer::new(recording, &map, HarmonizeConfig::default());
    let len = cfg.history_steps + 8;
    let mut windows = Vec::new();
    for (ti, track) in recording.tracks.iter().enumerate() {
        if !track.class.is_vehicle() {
            continue;
        }
        let mut first = 0;
        while first + len <= track.samples.len() {
            let consecutive = track.samples[first + len - 1].step() - track.samples[first].step() == len as i64 - 1;
            let tokens: Option<Vec<_>> = (first..first + len).map(|s| h.tokens(ti, s)).collect();
            let poses: Option<Vec<_>> = (first..first + len).map(|s| h.pose(ti, s)).collect();
            if let (true, Some(t), Some(p)) = (consecutive, tokens, poses) {
                windows.push((t, p));
            }
            first += 5;
        }
    }
    assert!(windows.len() > 100, "only {} training windows", windows.len());
    let (model, varmap) = PhaseShift::init(&cfg, 1, DType::F32, &Device::Cpu).unwrap();
    let mut opt = candle_nn::AdamW::new(varmap.all_vars(), ParamsAdamW { lr: 3e-3, weight_decay: 0.0, ..Default::default() }).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let mut order: Vec<usize> = (0..windows.len()).collect();
    let batch_size = 16;
    let mut cursor = order.len();
    for step in 0..steps {
        if cursor + batch_size > order.len() {
            order.shuffle(&mut rng);
            cursor = 0;
        }
        let picked: Vec<WindowView> = order[cursor..cursor + batch_size]
            .iter()
            .map(|&i| WindowView { tokens: &windows[i].0, poses: &windows[i].1, valid: None })
            .collect();
        cursor += batch_size;
        let b = Batch::new(&picked, &cfg, DType::F32, &Device::Cpu).unwrap();
        opt.set_learning_rate(3e-3 * ((step + 1) as f64 / 30.0).min(1.0));
        let loss = model.loss(&b, &mut Mode::Train(&mut rng)).unwrap();
        opt.backward_step(&loss).unwrap();
    }
    save_checkpoint(&dir.join(name), &varmap, &CheckpointMeta::new("tiny", &cfg, extra)).unwrap();
}

/// The learned checkpoints of a `/v1/checkpoints` answer: the physics candidates (regime
/// `physics`, registered on every start) left out.
pub fn learned_checkpoints(listed: &Value) -> Vec<Value> {
    listed.as_array().expect("a list").iter().filter(|c| c["regime"] != "physics").cloned().collect()
}

/// Every feature of a scene's tokens, in a fixed order (masked slots are zeros).
pub fn flat(tokens: &phaseshift::harmonize::SceneTokens) -> Vec<f32> {
    let mut v = tokens.ego.to_vec();
    v.extend(tokens.neighbors.iter().flatten());
    v.extend(tokens.pedestrians.iter().flatten());
    v.extend(tokens.lanes.iter().flatten().flatten());
    v.extend(tokens.stop_lines.iter().flatten());
    v
}

/// Whether `PHASESHIFT_SKIP_SUMO` asks to skip the tests that need SUMO (it says so on stderr).
pub fn skip_sumo() -> bool {
    if std::env::var_os("PHASESHIFT_SKIP_SUMO").is_some() {
        eprintln!("PHASESHIFT_SKIP_SUMO set: skipping the SUMO end-to-end test");
        return true;
    }
    false
}

/// Debian's Chromium, which the browser test drives.
pub const CHROMIUM: &str = "/usr/bin/chromium";

/// Whether the browser test must skip because Chromium or Python's Playwright is missing here
/// (it says which on stderr); with `PHASESHIFT_REQUIRE_BROWSER` set (CI) a missing part fails
/// the test instead.
pub fn skip_browser() -> bool {
    let playwright = Command::new("python3").args(["-c", "import playwright.sync_api"]).output().is_ok_and(|o| o.status.success());
    let missing: Vec<&str> = [(!Path::new(CHROMIUM).exists()).then_some(CHROMIUM), (!playwright).then_some("python3 -m playwright")]
        .into_iter()
        .flatten()
        .collect();
    if missing.is_empty() {
        return false;
    }
    let why = format!("{} missing (apt-get install chromium; pip install playwright)", missing.join(" and "));
    assert!(std::env::var_os("PHASESHIFT_REQUIRE_BROWSER").is_none(), "PHASESHIFT_REQUIRE_BROWSER is set but {why}");
    eprintln!("skipping the browser test: {why}");
    true
}

/// Runs `phaseshift bench generate --out OUT SELECTION --minutes M --seed S`, where `selection`
/// is `["--sites", "s7,s9"]` or `["--random", "2"]`; panics if it fails.
pub fn bench_generate(out: &Path, selection: [&str; 2], minutes: &str, seed: &str) {
    let status = Command::new(env!("CARGO_BIN_EXE_phaseshift"))
        .args(["bench", "generate", "--out"])
        .arg(out)
        .args(selection)
        .args(["--minutes", minutes, "--seed", seed])
        .status()
        .expect("run phaseshift");
    assert!(status.success(), "bench generate failed: {status}");
}

/// The table `phaseshift bench stats --json DIR` prints; panics if the command fails.
pub fn bench_stats_json(dir: &Path) -> serde_json::Value {
    let out = Command::new(env!("CARGO_BIN_EXE_phaseshift")).args(["bench", "stats", "--json"]).arg(dir).output().expect("run bench stats");
    assert!(out.status.success(), "bench stats failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("stats JSON")
}
