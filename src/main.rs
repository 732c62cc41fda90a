//! The `phaseshift` command line: the service and the benchmark tools.

use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

use phaseshift::bench;

#[derive(Parser)]
#[command(name = "phaseshift", version, about = "Shared trajectory backbone for signalized intersections")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the HTTP service.
    Serve(ServeArgs),
    /// Print the service's OpenAPI document (JSON).
    Openapi,
    /// Trajectory-induced geometry: check against truth, data curve, pictures.
    Geometry {
        #[command(subcommand)]
        command: GeometryCommand,
    },
    /// The least-squares and IDM baselines: per-site IDM calibration.
    Baselines {
        #[command(subcommand)]
        command: phaseshift::baselines::cli::Command,
    },
    /// The SUMO multi-intersection benchmark.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Train one run of a regime (resumable).
    Train(TrainArgs),
    /// Evaluate one (method, site, horizon) cell, on the test split unless told the validation one;
    /// where the site has clean tracks (`truth_tracks.parquet`), also against the clean future.
    Eval(EvalArgs),
    /// Run the whole protocol and write the report.
    Experiment(ExperimentArgs),
}

#[derive(clap::Args)]
struct TrainArgs {
    /// Model preset (`paper`, `cpu`, `tiny`); ignored when `--init` gives a checkpoint.
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Benchmark directory (one recording per site).
    #[arg(long)]
    data: PathBuf,
    /// `local`, `pooled`, `zero_shot`, `fine_tuned` or `scratch`.
    #[arg(long)]
    regime: String,
    /// Target site (every regime but `pooled`).
    #[arg(long)]
    site: Option<String>,
    /// Training windows per source site.
    #[arg(long, default_value_t = 2000)]
    windows: usize,
    /// Validation windows per site.
    #[arg(long, default_value_t = 300)]
    validation: usize,
    /// Initial checkpoint (`fine_tuned`: the zero-shot checkpoint), path without extension.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Upper bound on epochs.
    #[arg(long)]
    epochs: Option<usize>,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory of the checkpoint and the run state.
    #[arg(long)]
    out: PathBuf,
    /// Continue an interrupted run from its last epoch.
    #[arg(long)]
    resume: bool,
}

#[derive(clap::Args)]
struct EvalArgs {
    /// Checkpoint path without extension (`model` only).
    #[arg(long)]
    checkpoint: Option<PathBuf>,
    /// `model`, `idm` or `cv`.
    #[arg(long, default_value = "model")]
    method: String,
    /// Benchmark directory.
    #[arg(long)]
    data: PathBuf,
    /// Site id.
    #[arg(long)]
    site: String,
    /// Horizon, seconds (2, 5 or 10 in the paper).
    #[arg(long, default_value_t = 10.0)]
    horizon_s: f64,
    /// Test scenarios.
    #[arg(long, default_value_t = 1000)]
    scenarios: usize,
    /// Seed of scenarios and rollouts.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The split the scenarios come from: `test` (the report's) or `validation` (for looking
    /// into a model without touching the test split).
    #[arg(long, default_value = "test")]
    split: String,
    /// Also split the cell by how far each ego truly went (`by_displacement`: stayed under 5 m,
    /// 5–40 m, beyond 40 m), to see where the error comes from.
    #[arg(long)]
    by_displacement: bool,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

#[derive(clap::Args)]
struct ExperimentArgs {
    /// Model preset; `cpu` uses the CPU budget, anything else the paper's.
    #[arg(long, default_value = "cpu")]
    preset: String,
    /// Benchmark directory.
    #[arg(long, required_unless_present = "render_only")]
    data: Option<PathBuf>,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Only these sites.
    #[arg(long, value_delimiter = ',')]
    sites: Option<Vec<String>>,
    /// Training windows per site (overrides the budget).
    #[arg(long)]
    windows: Option<usize>,
    /// Upper bound on pre-training epochs (overrides the budget).
    #[arg(long)]
    epochs: Option<usize>,
    /// Select checkpoints (and stop early) on the rollout NLL at 10 s instead of the
    /// teacher-forced validation NLL.
    #[arg(long)]
    select_on_rollout: bool,
    /// Test scenarios per site and horizon.
    #[arg(long)]
    scenarios: Option<usize>,
    /// Validation scenarios per site and horizon scoring the checkpoints routing chooses among.
    #[arg(long)]
    validation_scenarios: Option<usize>,
    /// Global seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seed of the training runs alone (initial weights, window order, dropout), when it should
    /// differ from `--seed`: the data draws, scenarios, calibration and rollouts stay on
    /// `--seed`, so two runs differ only by training seed.
    #[arg(long)]
    train_seed: Option<u64>,
    /// Reuse finished runs and continue interrupted ones.
    #[arg(long)]
    resume: bool,
    /// Only rewrite `report.md` and `heatmap.png` from the `report.json` in `--out` (no `--data`
    /// needed): a change to the report's layout without re-running the experiment.
    #[arg(long)]
    render_only: bool,
    /// Randomized sites (`bench generate --random`) beside the benchmark: Pooled also trains
    /// on those not held out; writes `generalization.json` and `.md`.
    #[arg(long)]
    random: Option<PathBuf>,
    /// Randomized sites that no pre-training run sees (evaluated zero-shot, fine-tuned from Pooled).
    #[arg(long, value_delimiter = ',', requires = "random")]
    held_out: Vec<String>,
    /// A real recording in the INTERACTION form (clips and `meta_data.csv`), evaluated zero-shot.
    #[arg(long)]
    real_interaction: Option<PathBuf>,
    /// Test scenarios per horizon at each randomized and real site.
    #[arg(long, default_value_t = 200)]
    generalization_scenarios: usize,
}

#[derive(clap::Args)]
struct ServeArgs {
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
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Build the benchmark sites with SUMO and write each site's recording and truth sidecar.
    Generate {
        /// Output directory (one sub-directory per site).
        #[arg(long)]
        out: PathBuf,
        /// Comma-separated site ids (default: all five, or none with --random).
        #[arg(long, value_delimiter = ',')]
        sites: Option<Vec<String>>,
        /// Also build N domain-randomized sites (`r<seed>-001` ...; docs/randomized-benchmark.md).
        #[arg(long, default_value_t = 0)]
        random: usize,
        /// Simulated minutes per site.
        #[arg(long, default_value_t = 90.0)]
        minutes: f64,
        /// Global seed; each site derives its own from it.
        #[arg(long, default_value_t = 7)]
        seed: u64,
    },
    /// Time the harmonizer: scene-steps tokenized per second on one core, per site.
    Harmonize {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Only these sites (default: every site in DIR).
        #[arg(long, value_delimiter = ',')]
        sites: Option<Vec<String>>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Also print a digest of every token (an untimed second pass), to show that a change
        /// leaves the tokens bit-for-bit unchanged.
        #[arg(long)]
        digest: bool,
    },
    /// Time the model per preset on synthetic scenes: rollout latency (one target, N = 6,
    /// 10 s) and batch-32 throughput, training windows/s, FLOPs against the machine's GEMM rate.
    Perf {
        /// Comma-separated presets.
        #[arg(long, value_delimiter = ',', default_value = "tiny,cpu,paper")]
        presets: Vec<String>,
        /// Timed batch-1 rollouts per preset (a fifth of them for the paper preset).
        #[arg(long, default_value_t = 20)]
        runs: usize,
        /// Device: `cpu`, or `cuda` (GPU 0; needs a `--features cuda` build).
        #[arg(long, default_value = "cpu")]
        device: String,
        /// Python that runs the PyTorch reference (skipped when torch does not import there).
        #[arg(long, default_value = "python3")]
        python: String,
        /// Leave the PyTorch reference out.
        #[arg(long)]
        no_torch: bool,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Print the paper's site table measured from generated recordings.
    Stats {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
enum GeometryCommand {
    /// Induce each site's geometry from its geometry-building interval and compare with truth.
    Check {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Minimum complete tracks for a movement.
        #[arg(long, default_value_t = phaseshift::geometry::InduceConfig::default().min_support)]
        min_support: usize,
    },
    /// Lateral error and movement recall against tracks per movement, per site.
    Curve {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Draw a site's induced geometry over its tracks (truth overlay when present).
    Render {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Site id (its sub-directory).
        #[arg(long)]
        site: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// Induce each site's geometry from its geometry-building interval and write it as JSON.
    Induce {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Output directory (`<site>.json` per site).
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    // SAFETY: no other thread exists yet.
    unsafe { phaseshift::model::configure_cpu_threads() };
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Serve(args) => {
            let mut config = phaseshift::server::ServeConfig::new(args.addr, args.data_dir);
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
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            runtime.block_on(phaseshift::server::serve(config)).context("serving")?;
        }
        Command::Openapi => print!("{}", phaseshift::server::openapi::spec_json()),
        Command::Geometry { command } => phaseshift::geometry::cli::run(match command {
            GeometryCommand::Check { dir, json, min_support } => phaseshift::geometry::cli::Action::Check { dir, json, min_support },
            GeometryCommand::Curve { dir, json } => phaseshift::geometry::cli::Action::Curve { dir, json },
            GeometryCommand::Render { dir, site, out } => phaseshift::geometry::cli::Action::Render { dir, site, out },
            GeometryCommand::Induce { dir, out } => phaseshift::geometry::cli::Action::Induce { dir, out },
        })?,
        Command::Train(args) => train(args)?,
        Command::Eval(args) => eval(args)?,
        Command::Experiment(args) => experiment(args)?,
        Command::Baselines { command } => phaseshift::baselines::cli::run(command)?,
        Command::Bench { command } => match command {
            BenchCommand::Generate { out, sites, random, minutes, seed } => {
                let sites = match sites {
                    Some(ids) => ids,
                    None if random > 0 => Vec::new(),
                    None => bench::sites::SITE_IDS.iter().map(|s| s.to_string()).collect(),
                };
                bench::generate::generate(&bench::generate::GenerateOptions { out, sites, random, minutes, seed })?;
            }
            BenchCommand::Harmonize { dir, sites, json, digest } => {
                let rows = harmonize_throughput(&dir, sites.as_deref(), digest)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "sites": rows }))?);
                } else {
                    println!("| site | scene-steps | wall s | CPU s | scene-steps/s (1 core) | mean tokens | digest |");
                    println!("| --- | ---: | ---: | ---: | ---: | ---: | --- |");
                    for r in &rows {
                        println!(
                            "| {} | {} | {:.2} | {:.2} | {:.0} | {:.1} | {} |",
                            r.site,
                            r.scene_steps,
                            r.seconds,
                            r.cpu_seconds,
                            r.scene_steps_per_s,
                            r.mean_tokens,
                            r.tokens_digest.as_deref().unwrap_or("-")
                        );
                    }
                }
            }
            BenchCommand::Perf { presets, runs, device, python, no_torch, json } => {
                let device = match device.as_str() {
                    "cpu" => candle_core::Device::Cpu,
                    "cuda" => candle_core::Device::new_cuda(0)?,
                    other => anyhow::bail!("unknown device {other}: cpu or cuda"),
                };
                let python = (!no_torch).then_some(python.as_str());
                let figures = bench::perf::measure(&presets, runs, &device, python)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&figures)?);
                } else {
                    print!("{}", figures.to_markdown());
                }
            }
            BenchCommand::Stats { dir, json } => {
                let table = bench::stats::measure_dir(&dir)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&table)?);
                } else {
                    print!("{}", table.to_markdown());
                }
            }
        },
    }
    Ok(())
}

fn train(args: TrainArgs) -> anyhow::Result<()> {
    use phaseshift::train::dataset::load_sites;
    use phaseshift::train::regimes::{Budget, Corpus, Regime, RunSpec, execute};
    let regime: Regime = args.regime.parse().map_err(anyhow::Error::msg)?;
    if regime == Regime::Physics {
        anyhow::bail!("--regime physics names the non-learned baselines the registry serves; there is nothing to train");
    }
    let model_cfg = phaseshift::model::ModelConfig::preset(&args.preset).with_context(|| format!("unknown preset {}", args.preset))?;
    let sites = load_sites(&args.data, None)?;
    let ids: Vec<String> = sites.iter().map(|s| s.site_id.clone()).collect();
    let target = args.site.clone();
    if regime != Regime::Pooled && target.as_ref().is_none_or(|t| !ids.contains(t)) {
        anyhow::bail!("--site must name one of {ids:?} for regime {}", regime.as_str());
    }
    let sources: Vec<String> = match regime {
        Regime::Pooled => ids.clone(),
        Regime::ZeroShot => ids.iter().filter(|s| Some(*s) != target.as_ref()).cloned().collect(),
        _ => vec![target.clone().expect("checked")],
    };
    let budget = Budget::cpu();
    let mut train = if regime == Regime::FineTuned { budget.fine_tune } else { budget.pretrain };
    train.seed = args.seed;
    if let Some(e) = args.epochs {
        train.max_epochs = e;
    }
    let validation_sites = match &target {
        Some(t) if regime != Regime::Pooled => vec![t.clone()],
        _ => ids.clone(),
    };
    let spec = RunSpec {
        name: format!("{}{}", regime.as_str(), target.as_ref().map(|t| format!("-{t}")).unwrap_or_default()),
        regime,
        target_site: target,
        train_counts: sources.iter().map(|s| (s.clone(), args.windows)).collect(),
        validation_sites: validation_sites.clone(),
        init_from: args.init.as_ref().map(|p| p.display().to_string()),
        train,
    };
    let used: Vec<_> = sites.into_iter().filter(|s| sources.contains(&s.site_id) || validation_sites.contains(&s.site_id)).collect();
    let corpus = Corpus::draw(&used, &sources, args.windows, args.validation, args.seed);
    let result = execute(&spec, &corpus, &used, &args.preset, &model_cfg, args.init.as_deref(), &args.out, args.resume, &mut |_| true)?;
    println!("{}", serde_json::to_string_pretty(&result)?);
    Ok(())
}

fn eval(args: EvalArgs) -> anyhow::Result<()> {
    use phaseshift::data::partition::Split;
    use phaseshift::eval::{SAMPLES, ScenarioSet, by_displacement, coverage, evaluate_baseline, evaluate_model, summarize};
    let site = phaseshift::train::dataset::SiteData::load(&args.data.join(&args.site))?;
    let horizon_steps = (args.horizon_s / phaseshift::data::DT_S).round() as usize;
    anyhow::ensure!((1..=100).contains(&horizon_steps), "--horizon-s must lie in (0, 10]");
    let split = match args.split.as_str() {
        "test" => Split::Test,
        "validation" => Split::Validation,
        other => anyhow::bail!("unknown --split {other} (test, validation)"),
    };
    let mut set = ScenarioSet::draw(&site, split, horizon_steps, args.scenarios, args.seed);
    let site_dir = args.data.join(&args.site);
    if site_dir.join(phaseshift::bench::truth::CLEAN_TRACKS_FILE).exists() {
        set.attach_clean_truth(&phaseshift::bench::truth::read_clean_tracks(&site_dir)?)?;
    }
    let (results, coverage) = match args.method.as_str() {
        "model" => {
            let base = args.checkpoint.context("--checkpoint is required for --method model")?;
            let (model, _, _) = phaseshift::model::load_checkpoint(&base, candle_core::DType::F32, &candle_core::Device::Cpu)?;
            (evaluate_model(&model, &set, SAMPLES, args.seed, 32)?, Some(coverage(&model, &set.windows, 200, args.seed)?))
        }
        "cv" => (evaluate_baseline(&set, phaseshift::baselines::cv::predict), None),
        "idm" => {
            use phaseshift::baselines::calibrate::{CalibrationConfig, calibrate};
            let config = CalibrationConfig { seed: args.seed, ..CalibrationConfig::default() };
            let calibration = calibrate(site.recording(Split::Train), &site.geometry, &config)?;
            let params = calibration.posterior_mean;
            (evaluate_baseline(&set, |scene, steps| phaseshift::baselines::idm::predict(scene, &params, steps)), None)
        }
        other => anyhow::bail!("unknown --method {other} (model, idm, cv)"),
    };
    let metrics = summarize(&results, coverage, args.seed);
    let classes = args.by_displacement.then(|| {
        let displacements_m: Vec<f64> = (0..results.len()).map(|i| set.true_displacement_m(i)).collect();
        by_displacement(&displacements_m, &results)
    });
    if args.json {
        let mut out = serde_json::to_value(&metrics)?;
        if let Some(classes) = &classes {
            out["by_displacement"] = serde_json::to_value(classes)?;
        }
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{} {} {} s: minADE {:.3} m, minFDE {:.3} m, NLL {:?} over {} scenarios",
            args.site, args.method, args.horizon_s, metrics.min_ade, metrics.min_fde, metrics.nll, metrics.scenarios
        );
        if let Some(c) = &metrics.clean {
            println!(
                "  against clean truth: minADE {:.3} m, minFDE {:.3} m; noise floor (recorded vs clean ADE) {:.3} m",
                c.min_ade, c.min_fde, c.noise_floor_ade_m
            );
        }
        for c in classes.iter().flatten() {
            let to = c.to_m.map_or("∞".to_string(), |m| format!("{m}"));
            println!(
                "  went {}–{to} m: {} scenarios, minADE {:.3} m, minFDE {:.3} m, {:.0} % of the minADE",
                c.from_m,
                c.scenarios,
                c.min_ade,
                c.min_fde,
                100.0 * c.share_of_min_ade
            );
        }
    }
    Ok(())
}

fn experiment(args: ExperimentArgs) -> anyhow::Result<()> {
    use phaseshift::train::regimes::Budget;
    if args.render_only {
        let path = args.out.join("report.json");
        let report: phaseshift::eval::report::Report =
            serde_json::from_slice(&std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?)?;
        return phaseshift::experiment::write_report(&report, &args.out);
    }
    let mut budget = if args.preset == "cpu" { Budget::cpu() } else { Budget::paper() };
    if let Some(w) = args.windows {
        budget.windows_per_site = w;
    }
    if let Some(e) = args.epochs {
        budget.pretrain.max_epochs = e;
    }
    if args.select_on_rollout {
        use phaseshift::train::regimes::{CPU_SELECTION_SCENARIOS, PAPER_SELECTION_SCENARIOS};
        budget.select_on_rollout(if args.preset == "cpu" { CPU_SELECTION_SCENARIOS } else { PAPER_SELECTION_SCENARIOS });
    }
    let train_seed = args.train_seed.unwrap_or(args.seed);
    budget.pretrain.seed = train_seed;
    budget.fine_tune.seed = train_seed;
    let cfg = phaseshift::experiment::ExperimentConfig {
        preset: args.preset.clone(),
        data_dir: args.data.context("--data is required")?,
        out_dir: args.out.clone(),
        sites: args.sites,
        budget,
        scenarios_per_site: args.scenarios.unwrap_or(if args.preset == "cpu" { 500 } else { 1000 }),
        validation_scenarios_per_site: args.validation_scenarios.unwrap_or(if args.preset == "cpu" { 100 } else { 1000 }),
        horizons_steps: phaseshift::data::windows::EVAL_HORIZON_STEPS.to_vec(),
        seed: args.seed,
        resume: args.resume,
        random: args.random.map(|dir| phaseshift::experiment::RandomSites { dir, held_out: args.held_out }),
        real_interaction: args.real_interaction,
        generalization_scenarios: args.generalization_scenarios,
    };
    let report = phaseshift::experiment::run(&cfg)?;
    for t in &report.targets {
        println!("{}: {:.3} (threshold {:.2}) {}", t.name, t.value, t.threshold, if t.met { "met" } else { "missed" });
    }
    println!("report: {}", args.out.join("report.md").display());
    Ok(())
}

/// Induces each site's geometry from its geometry-building interval, then times the harmonizer
/// over the whole recording on this thread (and, with `digest`, digests its tokens).
fn harmonize_throughput(
    dir: &std::path::Path,
    sites: Option<&[String]>,
    digest: bool,
) -> anyhow::Result<Vec<phaseshift::harmonize::throughput::Throughput>> {
    use phaseshift::data::partition::{PartitionSpec, Split, partition};
    let mut rows = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let site_dir = entry?.path();
        let Some(site) = site_dir.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
            continue;
        };
        if !site_dir.join(phaseshift::data::store::META_FILE).exists() || sites.is_some_and(|s| !s.contains(&site)) {
            continue;
        }
        let recording = phaseshift::data::store::read_dir(&site_dir)?;
        let parts = partition(&recording, &PartitionSpec::default());
        let geometry = phaseshift::geometry::induce(&parts.get(Split::Geometry).recording, &phaseshift::geometry::InduceConfig::default());
        let map =
            phaseshift::harmonize::map::SceneMap::from_geometry(&geometry, phaseshift::harmonize::HarmonizeConfig::default().map_radius_m);
        let mut row = phaseshift::harmonize::throughput::measure(&recording, &map);
        if digest {
            row.tokens_digest = Some(phaseshift::harmonize::throughput::digest(&recording, &map));
        }
        rows.push(row);
    }
    rows.sort_by(|a, b| a.site.cmp(&b.site));
    Ok(rows)
}
