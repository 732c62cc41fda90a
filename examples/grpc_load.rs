//! The gRPC half of `load-tests/run.sh`: drives `phaseshift.v1.PhaseShift/Predict` of a running
//! service with the same request body as the REST load test, closed-loop, for a bounded time,
//! and prints p50/p99 latency, throughput and error rate in the same form.
//!
//!     cargo run --release --example grpc_load -- [GRPC_URL] [DURATION_S] [CONNECTIONS] [REQUEST_JSON]
//!
//! Defaults: `http://127.0.0.1:50051`, 20 s, 8 connections (one HTTP/2 connection each, one
//! request in flight on each), `examples/predict.json`.

use std::time::{Duration, Instant};

use phaseshift::server::grpc::proto::phaseshift_v1::PredictRequest;
use phaseshift::server::grpc::proto::phaseshift_v1::phase_shift_client::PhaseShiftClient;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, default: &str| args.get(i).cloned().unwrap_or_else(|| default.to_string());
    let url = arg(0, "http://127.0.0.1:50051");
    let duration = Duration::from_secs_f64(arg(1, "20").parse()?);
    let connections: usize = arg(2, "8").parse()?;
    let json = std::fs::read(arg(3, "examples/predict.json"))?;

    let mut clients = Vec::new();
    for _ in 0..connections {
        let channel = tonic::transport::Channel::from_shared(url.clone())?.connect().await?;
        clients.push(PhaseShiftClient::new(channel).max_decoding_message_size(64 << 20));
    }
    let started = Instant::now();
    let end = started + duration;
    let mut workers = Vec::new();
    for mut client in clients {
        let json = json.clone();
        workers.push(tokio::spawn(async move {
            let (mut latencies, mut errors) = (Vec::new(), 0usize);
            while Instant::now() < end {
                let t0 = Instant::now();
                match client.predict(PredictRequest { json: json.clone() }).await {
                    Ok(_) => latencies.push(t0.elapsed()),
                    Err(_) => errors += 1,
                }
            }
            (latencies, errors)
        }));
    }
    let (mut latencies, mut errors) = (Vec::new(), 0);
    for w in workers {
        let (l, e) = w.await?;
        latencies.extend(l);
        errors += e;
    }
    let elapsed = started.elapsed().as_secs_f64().max(duration.as_secs_f64());
    latencies.sort_unstable();
    let pct =
        |p: f64| latencies.get(((latencies.len() as f64 * p).ceil() as usize).saturating_sub(1)).map_or(0.0, |d| d.as_secs_f64() * 1e3);
    let total = latencies.len() + errors;
    println!("generator: grpc_load  requests: {total}");
    println!("p50 latency: {:.1} ms  p99 latency: {:.1} ms", pct(0.50), pct(0.99));
    println!("throughput: {:.1} req/s  error rate: {:.2} %", latencies.len() as f64 / elapsed, errors as f64 / total.max(1) as f64 * 100.0);
    Ok(())
}
