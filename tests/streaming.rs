//! Live feeds and prediction streams over loopback against the real binary: observations posted
//! to `/v1/sites/{id}/live` come back as server-sent `prediction` events at the stream's rate,
//! shared by subscribers with the same parameters; bad input is refused naming the field; a
//! consumer that does not read is dropped with a `dropped` event while the server's memory stays
//! flat; a stream's task stops when its subscribers leave.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use common::{KEY, LANE_SITE, Server, lane_geometry, lane_history};
use serde_json::{Value, json};

/// A server with an untrained `pooled` checkpoint, the lane site and `extra` serve flags.
fn lane_server_with(data: &Path, models: &Path, extra: &[&str]) -> Server {
    common::ship_untrained(models, "pooled");
    let server = Server::start(data, models, extra);
    let r = server.post("/v1/sites", &json!({"site_id": LANE_SITE, "geometry": lane_geometry()}));
    assert_eq!(r.status, 201, "{}", r.text());
    server
}

/// Samples `[k0, k0 + n)` of the lane car `offset_m` ahead of the ego car.
fn car(id: &str, k0: usize, n: usize, offset_m: f64) -> Value {
    let samples: Vec<Value> = lane_history(n, k0 as f64 * 0.1)
        .into_iter()
        .map(|mut s| {
            s["x_m"] = json!(s["x_m"].as_f64().unwrap() + offset_m);
            s
        })
        .collect();
    json!({"id": id, "class": "car", "samples": samples})
}

/// Posts `k0..k0 + n` of the ego car and its leader 10 m ahead.
fn post_cars(server: &Server, k0: usize, n: usize) -> common::Response {
    server.post(&format!("/v1/sites/{LANE_SITE}/live"), &json!({"tracks": [car("ego", k0, n, 0.0), car("lead", k0, n, 10.0)]}))
}

/// Samples `[k0, k0 + n)` of a car standing at the stop line with no `heading_rad`: no heading
/// can be derived for it, so a prediction refuses it.
fn parked(k0: usize, n: usize) -> Value {
    let samples: Vec<Value> = (k0..k0 + n).map(|k| json!({"t_s": k as f64 * 0.1, "x_m": 29.0, "y_m": 0.0})).collect();
    json!({"id": "parked", "class": "car", "samples": samples})
}

/// Posts one more step of both cars and the parked one every `period` (from step `k0`) until `stop` is set.
fn keep_posting(server_addr: SocketAddr, k0: usize, period: Duration, stop: Arc<AtomicBool>) -> std::thread::JoinHandle<usize> {
    std::thread::spawn(move || {
        let mut k = k0;
        while !stop.load(Ordering::SeqCst) {
            let body = serde_json::to_vec(&json!({"tracks": [car("ego", k, 1, 0.0), car("lead", k, 1, 10.0), parked(k, 1)],
                "signals": if k.is_multiple_of(50) { json!([{"group_id": "1", "changes": [{"t_s": k as f64 * 0.1, "raw_state": if k.is_multiple_of(100) { "G" } else { "r" }}]}]) } else { json!([]) }}))
            .unwrap();
            let auth = format!("Bearer {KEY}");
            let r = common::http(
                server_addr,
                "POST",
                &format!("/v1/sites/{LANE_SITE}/live"),
                &[("content-type", "application/json"), ("authorization", &auth)],
                Some(&body),
            )
            .unwrap();
            assert_eq!(r.status, 200, "{}", r.text());
            k += 1;
            std::thread::sleep(period);
        }
        k
    })
}

/// One item of an event stream.
#[derive(Debug, Clone)]
enum Item {
    /// An event: its name, id and data.
    Event { name: String, id: Option<String>, data: String, at: Instant },
    /// A comment (a keep-alive).
    Comment,
}

impl Item {
    fn json(&self) -> Value {
        match self {
            Item::Event { data, .. } => serde_json::from_str(data).unwrap_or_else(|e| panic!("not JSON ({e}): {data}")),
            Item::Comment => panic!("a comment has no data"),
        }
    }

    fn name(&self) -> &str {
        match self {
            Item::Event { name, .. } => name,
            Item::Comment => ":",
        }
    }
}

/// A server-sent-events reader over one HTTP/1.1 connection: the chunked body decoded as it
/// arrives, split into events.
struct EventStream {
    reader: BufReader<TcpStream>,
    pending: Vec<u8>,
    ended: bool,
}

/// Sends `GET path` on a new connection and returns it without reading.
fn connect(addr: SocketAddr, path: &str) -> TcpStream {
    let mut stream = TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    write!(stream, "GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\nConnection: close\r\n\r\n").unwrap();
    stream
}

impl EventStream {
    /// Opens `path` and checks the answer is a 200 event stream.
    fn open(addr: SocketAddr, path: &str) -> EventStream {
        EventStream::over(connect(addr, path))
    }

    /// Reads the answer's head on `stream` and checks it is a 200 event stream.
    fn over(stream: TcpStream) -> EventStream {
        let mut reader = BufReader::new(stream);
        let mut head = Vec::new();
        loop {
            let mut line = String::new();
            reader.read_line(&mut line).unwrap();
            if line.trim().is_empty() {
                break;
            }
            head.push(line.trim().to_string());
        }
        assert!(head[0].contains(" 200 "), "{head:?}");
        let header = |name: &str| {
            head.iter().find_map(|l| l.split_once(':').filter(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.trim().to_string()))
        };
        assert_eq!(header("content-type").as_deref(), Some("text/event-stream"), "{head:?}");
        assert!(header("transfer-encoding").is_some_and(|v| v.contains("chunked")), "{head:?}");
        EventStream { reader, pending: Vec::new(), ended: false }
    }

    /// Reads one more chunk of the body; false at its end.
    fn fill(&mut self) -> bool {
        let mut line = String::new();
        if self.ended || self.reader.read_line(&mut line).unwrap() == 0 {
            self.ended = true;
            return false;
        }
        let size = usize::from_str_radix(line.trim(), 16).unwrap_or_else(|_| panic!("chunk size {line:?}"));
        let mut chunk = vec![0; size + 2];
        self.reader.read_exact(&mut chunk).unwrap();
        if size == 0 {
            self.ended = true;
            return false;
        }
        self.pending.extend_from_slice(&chunk[..size]);
        true
    }

    /// The next event or comment; `None` when the stream ended.
    fn next(&mut self) -> Option<Item> {
        loop {
            if let Some(end) = self.pending.windows(2).position(|w| w == b"\n\n") {
                let block: Vec<u8> = self.pending.drain(..end + 2).collect();
                let block = String::from_utf8(block).expect("UTF-8 events");
                let (mut name, mut id, mut data) = (None, None, Vec::new());
                for line in block.lines() {
                    let (field, value) = line.split_once(':').unwrap_or((line, ""));
                    let value = value.strip_prefix(' ').unwrap_or(value);
                    match field {
                        "event" => name = Some(value.to_string()),
                        "id" => id = Some(value.to_string()),
                        "data" => data.push(value.to_string()),
                        _ => {}
                    }
                }
                return Some(match name {
                    Some(name) => Item::Event { name, id, data: data.join("\n"), at: Instant::now() },
                    None if data.is_empty() => Item::Comment,
                    None => Item::Event { name: "message".into(), id, data: data.join("\n"), at: Instant::now() },
                });
            }
            if !self.fill() {
                return None;
            }
        }
    }

    /// The next event named `name`, skipping others; panics after `limit`.
    fn next_named(&mut self, name: &str, limit: Duration) -> Item {
        let t0 = Instant::now();
        loop {
            assert!(t0.elapsed() < limit, "no {name} event within {limit:?}");
            let item = self.next().unwrap_or_else(|| panic!("the stream ended before a {name} event"));
            if item.name() == "error" {
                panic!("error event: {}", item.json());
            }
            if item.name() == name {
                return item;
            }
        }
    }
}

/// A Prometheus sample `series` (a name with its labels) from `/metrics`.
fn metric(server: &Server, series: &str) -> Option<f64> {
    let text = server.get("/metrics").text();
    text.lines().find_map(|l| l.strip_prefix(series).and_then(|rest| rest.strip_prefix(' ')).and_then(|v| v.trim().parse().ok()))
}

/// Polls `series` until `ok` holds for it, panicking after `limit`.
fn wait_metric(server: &Server, series: &str, limit: Duration, ok: impl Fn(f64) -> bool) -> f64 {
    let t0 = Instant::now();
    loop {
        if let Some(v) = metric(server, series).filter(|v| ok(*v)) {
            return v;
        }
        assert!(t0.elapsed() < limit, "{series} is {:?} after {limit:?}", metric(server, series));
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The server's resident memory, KiB.
fn rss_kib(server: &Server) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{}/status", server.child.id())).unwrap();
    status.lines().find_map(|l| l.strip_prefix("VmRSS:")).and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok()).unwrap()
}

#[test]
fn posted_observations_come_back_as_predictions_at_the_stated_rate() {
    let dir = tempfile::tempdir().unwrap();
    let server = lane_server_with(&dir.path().join("data"), &dir.path().join("models"), &["--stream-keep-alive-s", "1"]);
    let path = format!("/v1/sites/{LANE_SITE}/stream?rate_hz=4&horizon_steps=10&samples=3");
    let mut a = EventStream::open(server.addr, &path);
    let subscribed = a.next_named("subscribed", Duration::from_secs(10)).json();
    assert_eq!((subscribed["rate_hz"].as_f64(), subscribed["horizon_steps"].as_u64()), (Some(4.0), Some(10)));
    assert_eq!(subscribed["feed"]["tracks"], 0);
    // Nothing posted, nothing predicted: the stream carries keep-alive comments only.
    let t0 = Instant::now();
    match a.next() {
        Some(Item::Comment) => assert!(t0.elapsed() < Duration::from_secs(3)),
        other => panic!("expected a keep-alive comment, got {other:?}"),
    }

    // 2.5 s of history for both cars and the parked one, then a step of each every 50 ms.
    let r = post_cars(&server, 0, 25);
    assert_eq!(r.status, 200, "{}", r.text());
    let feed = r.json();
    assert_eq!((feed["tracks"].as_u64(), feed["current_vehicles"].as_u64(), feed["samples_added"].as_u64()), (Some(2), Some(2), Some(50)));
    let r = server.post(&format!("/v1/sites/{LANE_SITE}/live"), &json!({"tracks": [parked(0, 25)]}));
    assert_eq!(r.json()["current_vehicles"], 3, "{}", r.text());
    assert!((feed["buffer_end_s"].as_f64().unwrap() - 2.4).abs() < 1e-9, "{feed}");
    let stop = Arc::new(AtomicBool::new(false));
    let poster = keep_posting(server.addr, 25, Duration::from_millis(50), stop.clone());

    let mut predictions = Vec::new();
    while predictions.len() < 5 {
        predictions.push(a.next_named("prediction", Duration::from_secs(30)));
    }
    let mut last_end = f64::NEG_INFINITY;
    for p in &predictions {
        let update = p.json();
        assert_eq!(update["site_id"], LANE_SITE);
        assert_eq!((update["horizon_steps"].as_u64(), update["samples"].as_u64()), (Some(10), Some(3)));
        assert_eq!(update["served_by"]["checkpoint_id"], "pooled", "{update}");
        assert!(update.get("prediction_id").is_none(), "stream updates are not kept open for outcomes: {update}");
        let mut ids: Vec<&str> = update["targets"].as_array().unwrap().iter().map(|t| t["id"].as_str().unwrap()).collect();
        ids.sort();
        assert_eq!(ids, ["ego", "lead"], "both moving cars are current");
        // The parked car is current too, but no heading can be derived for it: it is context,
        // and the others are predicted.
        let skipped = update["skipped_targets"].as_array().unwrap();
        assert_eq!(skipped.len(), 1, "{update}");
        assert_eq!(skipped[0]["id"], "parked");
        assert!(skipped[0]["message"].as_str().unwrap().contains("heading"), "{update}");
        for target in update["targets"].as_array().unwrap() {
            assert_eq!(target["samples"].as_array().unwrap().len(), 3);
            assert_eq!(target["samples"][0]["trajectory"].as_array().unwrap().len(), 10);
        }
        let end = update["buffer_end_s"].as_f64().unwrap();
        assert!(end > last_end, "each update describes a later buffer ({end} after {last_end})");
        last_end = end;
        let Item::Event { id, .. } = p else { unreachable!() };
        assert_eq!(id.as_deref(), Some(update["tick"].to_string().as_str()));
    }
    // About the stated rate: 4 Hz, never faster, and not much slower on a loaded machine.
    let at = |i: usize| match &predictions[i] {
        Item::Event { at, .. } => *at,
        Item::Comment => unreachable!(),
    };
    let mean_s = (at(4) - at(0)).as_secs_f64() / 4.0;
    assert!((0.2..=1.0).contains(&mean_s), "mean interval {mean_s:.3} s at rate_hz=4");

    // A second subscriber with the same parameters shares the task: it gets the latest update
    // at once, then the same updates as the first, byte for byte.
    let tick_data = |item: &Item| match item {
        Item::Event { id: Some(id), data, .. } => (id.parse::<u64>().unwrap(), data.clone()),
        other => panic!("{other:?}"),
    };
    let mut seen_by_a: std::collections::HashMap<u64, String> = predictions.iter().map(tick_data).collect();
    let mut b = EventStream::open(server.addr, &path);
    b.next_named("subscribed", Duration::from_secs(10));
    let seen_by_b: Vec<(u64, String)> = (0..2).map(|_| tick_data(&b.next_named("prediction", Duration::from_secs(30)))).collect();
    while seen_by_a.keys().max() < Some(&seen_by_b[1].0) {
        let (tick, data) = tick_data(&a.next_named("prediction", Duration::from_secs(30)));
        seen_by_a.insert(tick, data);
    }
    for (tick, data) in &seen_by_b {
        assert_eq!(seen_by_a.get(tick), Some(data), "tick {tick}: one prediction, shared");
    }
    assert_eq!(metric(&server, "phaseshift_stream_tasks"), Some(1.0));
    assert_eq!(metric(&server, "phaseshift_stream_subscribers"), Some(2.0));
    // Other parameters: another task.
    let mut c = EventStream::open(server.addr, &format!("/v1/sites/{LANE_SITE}/stream?rate_hz=2"));
    let sub_c = c.next_named("subscribed", Duration::from_secs(10)).json();
    assert_eq!(
        (sub_c["horizon_steps"].as_u64(), sub_c["samples"].as_u64(), sub_c["queue_capacity"].as_u64()),
        (Some(50), Some(6), Some(8))
    );
    assert_eq!(metric(&server, "phaseshift_stream_tasks"), Some(2.0));
    assert_eq!(metric(&server, "phaseshift_stream_subscribers"), Some(3.0));

    // Everyone leaves: both tasks stop, though observations keep coming.
    drop((a, b, c));
    wait_metric(&server, "phaseshift_stream_subscribers", Duration::from_secs(10), |v| v == 0.0);
    wait_metric(&server, "phaseshift_stream_tasks", Duration::from_secs(10), |v| v == 0.0);
    stop.store(true, Ordering::SeqCst);
    poster.join().unwrap();
    assert_eq!(metric(&server, "phaseshift_stream_dropped_total{reason=\"slow_consumer\"}"), None);
}

#[test]
fn bad_input_is_refused_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let server = lane_server_with(&dir.path().join("data"), &dir.path().join("models"), &[]);
    let live = format!("/v1/sites/{LANE_SITE}/live");
    let refused = |r: common::Response, status: u16, field: &str| {
        assert_eq!(r.status, status, "{}", r.text());
        assert_eq!(r.json()["error"]["field"], field, "{}", r.text());
    };
    // A key is needed to post; predicting's stream needs none.
    let body = serde_json::to_vec(&json!({"tracks": [car("ego", 0, 3, 0.0)]})).unwrap();
    refused(server.request("POST", &live, &[("content-type", "application/json")], Some(&body)), 401, "authorization");
    // Unknown site: 404 JSON, before any stream starts.
    refused(server.post("/v1/sites/nowhere/live", &json!({"tracks": []})), 404, "id");
    let r = server.get("/v1/sites/nowhere/stream");
    assert_eq!(r.header("content-type"), Some("application/json"));
    refused(r, 404, "id");
    // Values out of range, times that do not increase, a changed class, signals out of order.
    let mut far = car("ego", 0, 3, 0.0);
    far["samples"][1]["x_m"] = json!(2.0e6);
    refused(server.post(&live, &json!({"tracks": [far]})), 422, "tracks[0].samples[1].x_m");
    let mut back = car("ego", 0, 3, 0.0);
    back["samples"][2]["t_s"] = json!(0.1);
    refused(server.post(&live, &json!({"tracks": [back]})), 422, "tracks[0].samples[2].t_s");
    let mut fast = car("ego", 0, 3, 0.0);
    fast["samples"][1]["t_s"] = json!(0.01);
    refused(server.post(&live, &json!({"tracks": [fast]})), 422, "tracks[0].samples[1].t_s");
    let r = post_cars(&server, 0, 5);
    assert_eq!(r.status, 200, "{}", r.text());
    refused(server.post(&live, &json!({"tracks": [car("ego", 4, 2, 0.0)]})), 422, "tracks[0].samples[0].t_s");
    let mut truck = car("lead", 5, 1, 10.0);
    truck["class"] = json!("truck");
    refused(server.post(&live, &json!({"tracks": [car("ego", 5, 1, 0.0), truck]})), 422, "tracks[1].class");
    refused(server.post(&live, &json!({"tracks": [car("ego", 5, 1, 0.0), car("ego", 6, 1, 0.0)]})), 422, "tracks[1].id");
    refused(server.post(&live, &json!({"tracks": [{"id": "x", "class": "car", "samples": []}]})), 422, "tracks[0].samples");
    let signals = json!([{"group_id": "1", "changes": [{"t_s": 1.0, "raw_state": "G"}, {"t_s": 1.0, "raw_state": "r"}]}]);
    refused(server.post(&live, &json!({"signals": signals})), 422, "signals[0].changes[1].t_s");
    refused(server.post(&live, &json!({"tracks": [], "weather": "rain"})), 422, "weather");
    // A refused post changed nothing.
    let r = post_cars(&server, 5, 1);
    assert_eq!((r.status, r.json()["samples"].as_u64()), (200, Some(12)), "{}", r.text());
    // Stream parameters out of range or unknown: 422 naming the query parameter.
    for (query, field) in [
        ("rate_hz=50", "rate_hz"),
        ("rate_hz=0", "rate_hz"),
        ("rate_hz=fast", "rate_hz"),
        ("horizon_steps=0", "horizon_steps"),
        ("horizon_steps=101", "horizon_steps"),
        ("samples=65", "samples"),
        ("seed=3", "seed"),
    ] {
        refused(server.get(&format!("/v1/sites/{LANE_SITE}/stream?{query}")), 422, field);
    }
    // A site that is not ready (its geometry is being induced, or that failed): 409.
    let samples: Vec<Value> = (0..3).map(|k| json!({"t_s": k as f64 * 0.1, "x_m": k as f64, "y_m": 0.0})).collect();
    let recording = json!({"site_id": "raw", "tracks": [{"id": "a", "class": "car", "samples": samples}]});
    let r = server.post("/v1/sites", &json!({"site_id": "raw", "recording": recording}));
    assert_eq!(r.status, 202, "{}", r.text());
    refused(server.get("/v1/sites/raw/stream"), 409, "id");
    refused(server.post("/v1/sites/raw/live", &json!({"tracks": [car("ego", 0, 3, 0.0)]})), 409, "id");
}

#[test]
fn a_consumer_that_does_not_read_is_dropped_and_memory_stays_flat() {
    let dir = tempfile::tempdir().unwrap();
    let server = lane_server_with(&dir.path().join("data"), &dir.path().join("models"), &["--stream-queue", "2"]);
    assert_eq!(post_cars(&server, 0, 25).status, 200);
    let stop = Arc::new(AtomicBool::new(false));
    let poster = keep_posting(server.addr, 25, Duration::from_millis(100), stop.clone());
    // Large updates (2 targets × 64 samples × 100 steps, about 1 MB each) to a client that reads
    // nothing: the socket's buffers fill, then its queue.
    let stalled = connect(server.addr, &format!("/v1/sites/{LANE_SITE}/stream?rate_hz=10&horizon_steps=100&samples=64"));
    let t0 = Instant::now();
    wait_metric(&server, "phaseshift_stream_events_sent_total{event=\"prediction\"}", Duration::from_secs(60), |v| v >= 1.0);
    eprintln!("first update after {:?}", t0.elapsed());
    let rss_start = rss_kib(&server);
    wait_metric(&server, "phaseshift_stream_dropped_total{reason=\"slow_consumer\"}", Duration::from_secs(120), |v| v == 1.0);
    let rss_dropped = rss_kib(&server);
    eprintln!("dropped after {:?}", t0.elapsed());
    let sent = metric(&server, "phaseshift_stream_events_sent_total{event=\"prediction\"}").unwrap();
    // Dropped: it no longer counts, and its task (it was alone) stopped; observations keep
    // coming and nothing grows.
    wait_metric(&server, "phaseshift_stream_subscribers", Duration::from_secs(10), |v| v == 0.0);
    wait_metric(&server, "phaseshift_stream_tasks", Duration::from_secs(10), |v| v == 0.0);
    std::thread::sleep(Duration::from_secs(3));
    let rss_after = rss_kib(&server);
    assert_eq!(metric(&server, "phaseshift_stream_events_sent_total{event=\"prediction\"}"), Some(sent), "no update after the drop");
    eprintln!("RSS {rss_start} KiB once streaming, {rss_dropped} KiB at the drop ({sent} updates queued), {rss_after} KiB 3 s later");
    assert!(rss_dropped < rss_start + 48 * 1024, "memory grew by {} KiB while the consumer stalled", rss_dropped - rss_start);
    assert!(rss_after < rss_dropped + 16 * 1024, "memory grew by {} KiB after the drop", rss_after.saturating_sub(rss_dropped));
    stop.store(true, Ordering::SeqCst);
    poster.join().unwrap();

    let t1 = Instant::now();
    // When the consumer finally reads, it finds what its buffers held, then the reason, then the end.
    let mut events = EventStream::over(stalled);
    let mut names = Vec::new();
    let mut last = None;
    while let Some(item) = events.next() {
        names.push(item.name().to_string());
        last = Some(item);
    }
    eprintln!("read {} events in {:?}", names.len(), t1.elapsed());
    assert_eq!(names.first().map(String::as_str), Some("subscribed"), "{names:?}");
    let last = last.unwrap();
    assert_eq!(last.name(), "dropped", "{names:?}");
    let why = last.json();
    assert_eq!(why["reason"], "slow_consumer");
    assert!(why["message"].as_str().unwrap().contains("2 updates unread"), "{why}");
    assert!(names.iter().filter(|n| *n == "prediction").count() as f64 <= sent, "{names:?}");
}
