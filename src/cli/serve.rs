//! `phaseshift serve`: the HTTP (and gRPC) service, configured from flags and the environment.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;

/// The arguments of `phaseshift serve`.
#[derive(clap::Args)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8080", env = "PHASESHIFT_ADDR")]
    addr: SocketAddr,
    /// Address the gRPC services listen on (the Open Inference Protocol, phaseshift.v1, health).
    #[arg(long, default_value = "127.0.0.1:50051", env = "PHASESHIFT_GRPC_ADDR")]
    grpc_addr: SocketAddr,
    /// Serve REST only.
    #[arg(long, env = "PHASESHIFT_NO_GRPC")]
    no_grpc: bool,
    /// This replica's data directory: the SQLite registry and the checkpoint objects with the
    /// defaults; a remote store's cache and fine-tune runs always.
    #[arg(long, default_value = "data", env = "PHASESHIFT_DATA_DIR")]
    data_dir: PathBuf,
    /// Registry database: sqlite://PATH (default: DATA_DIR/registry.db) or postgres://USER:PASS@HOST/DB
    /// (several replicas share it and its job queue).
    #[arg(long, env = "PHASESHIFT_DATABASE_URL", hide_env_values = true)]
    database_url: Option<String>,
    /// Checkpoint and recording store: file:///DIR (default: DATA_DIR) or s3://BUCKET[/PREFIX], with
    /// AWS_ENDPOINT, AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, AWS_REGION, AWS_ALLOW_HTTP from the environment.
    #[arg(long, env = "PHASESHIFT_OBJECT_STORE_URL")]
    object_store_url: Option<String>,
    /// This replica's name in the jobs it claims; unique among live replicas (default: $HOSTNAME-PID).
    #[arg(long, env = "PHASESHIFT_REPLICA_ID")]
    replica_id: Option<String>,
    /// Seconds a claimed job's lease lasts without a heartbeat; a dead replica's jobs move after it.
    #[arg(long, default_value_t = 30.0)]
    job_lease_s: f64,
    /// How often idle job workers poll the shared queue, milliseconds.
    #[arg(long, default_value_t = 1000)]
    job_poll_ms: u64,
    /// Shipped checkpoints and site geometries, imported on start.
    #[arg(long, default_value = "models", env = "PHASESHIFT_MODELS_DIR")]
    models_dir: PathBuf,
    /// Comma-separated API keys accepted on mutating routes (none: mutations are refused).
    #[arg(long, env = "PHASESHIFT_API_KEYS", value_delimiter = ',', hide_env_values = true)]
    api_keys: Vec<String>,
    /// Background job workers.
    #[arg(long, default_value_t = 1)]
    job_workers: usize,
    /// Most targets rolled out together in one batch.
    #[arg(long, default_value_t = 32)]
    max_batch_targets: usize,
    /// Longest wait for more requests to batch with, milliseconds.
    #[arg(long, default_value_t = 5)]
    max_wait_ms: u64,
    /// Requests queued per checkpoint before 503.
    #[arg(long, default_value_t = 64)]
    queue_capacity: usize,
    /// Deadline of one prediction, milliseconds.
    #[arg(long, default_value_t = 10_000)]
    predict_deadline_ms: u64,
    /// Routing objective: nll, min_ade or min_fde.
    #[arg(long, default_value = "nll")]
    objective: String,
    /// Domain-diagnosis threshold on pooled − best objective.
    #[arg(long, default_value_t = 0.5)]
    domain_threshold: f64,
    /// Scored live outcomes each of two or more candidates needs before routing decides on live evidence.
    #[arg(long, default_value_t = 30)]
    live_min_outcomes: u64,
    /// Share of one core the live-outcome scorer may use on average, 0.01–1.
    #[arg(long, default_value_t = 0.25)]
    live_cpu_share: f64,
    /// Seconds a prediction stays open for its outcome on the replica that answered it.
    #[arg(long, default_value_t = 300)]
    live_open_s: u64,
    /// Days scored live evidence is kept.
    #[arg(long, default_value_t = 7)]
    live_retention_days: u64,
    /// Most scored live outcomes kept per site (the oldest go first).
    #[arg(long, default_value_t = 5000)]
    live_max_outcomes_per_site: u64,
    /// Do not take a later request's tracks as the outcome of an open prediction.
    #[arg(long)]
    no_outcomes_from_requests: bool,
    /// Updates a prediction stream's subscriber may leave unread before it is dropped.
    #[arg(long, default_value_t = 8)]
    stream_queue: usize,
    /// Seconds between keep-alive comments on a quiet prediction stream.
    #[arg(long, default_value_t = 15.0)]
    stream_keep_alive_s: f64,
}

/// Serves until SIGINT or SIGTERM with the configuration `args` gives.
pub fn run(args: ServeArgs) -> anyhow::Result<()> {
    let mut config = crate::server::ServeConfig::new(args.addr, args.data_dir);
    config.grpc_addr = (!args.no_grpc).then_some(args.grpc_addr);
    config.models_dir = args.models_dir;
    config.database_url = args.database_url;
    config.object_store_url = args.object_store_url;
    if let Some(id) = args.replica_id {
        config.queue.replica_id = id;
    }
    anyhow::ensure!(args.job_lease_s.is_finite() && args.job_lease_s >= 1.0, "--job-lease-s must be at least 1");
    config.queue.lease = std::time::Duration::from_secs_f64(args.job_lease_s);
    config.queue.poll = std::time::Duration::from_millis(args.job_poll_ms.max(10));
    config.api_keys = args.api_keys.into_iter().map(|k| k.trim().to_string()).filter(|k| !k.is_empty()).collect();
    config.job_workers = args.job_workers;
    config.batch.max_batch_targets = args.max_batch_targets.max(1);
    config.batch.max_wait = std::time::Duration::from_millis(args.max_wait_ms);
    config.batch.queue_capacity = args.queue_capacity.max(1);
    config.predict_deadline = std::time::Duration::from_millis(args.predict_deadline_ms);
    config.policy.objective = args.objective.parse().map_err(anyhow::Error::msg)?;
    config.policy.domain_threshold = args.domain_threshold;
    anyhow::ensure!(args.live_min_outcomes >= 1, "--live-min-outcomes must be at least 1");
    anyhow::ensure!((0.01..=1.0).contains(&args.live_cpu_share), "--live-cpu-share must be 0.01–1");
    anyhow::ensure!(args.live_open_s >= 1, "--live-open-s must be at least 1");
    config.policy.live_min_outcomes = args.live_min_outcomes;
    config.live.cpu_share = args.live_cpu_share;
    config.live.open_ttl = std::time::Duration::from_secs(args.live_open_s);
    config.live.retention.max_age_s = (args.live_retention_days * 86_400) as i64;
    config.live.retention.max_outcomes_per_site = args.live_max_outcomes_per_site.max(1);
    config.live.outcomes_from_requests = !args.no_outcomes_from_requests;
    anyhow::ensure!(args.stream_queue >= 1, "--stream-queue must be at least 1");
    anyhow::ensure!(
        args.stream_keep_alive_s.is_finite() && (0.1..=3600.0).contains(&args.stream_keep_alive_s),
        "--stream-keep-alive-s must be 0.1–3600"
    );
    config.stream.queue_capacity = args.stream_queue;
    config.stream.keep_alive = std::time::Duration::from_secs_f64(args.stream_keep_alive_s);
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(crate::server::serve(config)).context("serving")?;
    Ok(())
}
