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
    /// The SUMO multi-intersection benchmark.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:8080", env = "PHASESHIFT_ADDR")]
    addr: SocketAddr,
    /// Registry directory (SQLite database and checkpoint files).
    #[arg(long, default_value = "data", env = "PHASESHIFT_DATA_DIR")]
    data_dir: PathBuf,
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
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Build the benchmark sites with SUMO and write each site's recording and truth sidecar.
    Generate {
        /// Output directory (one sub-directory per site).
        #[arg(long)]
        out: PathBuf,
        /// Comma-separated site ids (default: all five).
        #[arg(long, value_delimiter = ',')]
        sites: Option<Vec<String>>,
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
        #[arg(long, default_value_t = 3)]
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
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Serve(args) => {
            let mut config = phaseshift::server::ServeConfig::new(args.addr, args.data_dir);
            config.models_dir = args.models_dir;
            config.api_keys = args.api_keys.into_iter().map(|k| k.trim().to_string()).filter(|k| !k.is_empty()).collect();
            config.job_workers = args.job_workers;
            config.batch.max_batch_targets = args.max_batch_targets.max(1);
            config.batch.max_wait = std::time::Duration::from_millis(args.max_wait_ms);
            config.batch.queue_capacity = args.queue_capacity.max(1);
            config.predict_deadline = std::time::Duration::from_millis(args.predict_deadline_ms);
            config.policy.objective = args.objective.parse().map_err(anyhow::Error::msg)?;
            config.policy.domain_threshold = args.domain_threshold;
            let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
            runtime.block_on(phaseshift::server::serve(config)).context("serving")?;
        }
        Command::Openapi => print!("{}", phaseshift::server::openapi::spec_json()),
        Command::Geometry { command } => phaseshift::geometry::cli::run(match command {
            GeometryCommand::Check { dir, json, min_support } => {
                phaseshift::geometry::cli::Action::Check { dir, json, min_support }
            }
            GeometryCommand::Curve { dir, json } => phaseshift::geometry::cli::Action::Curve { dir, json },
            GeometryCommand::Render { dir, site, out } => {
                phaseshift::geometry::cli::Action::Render { dir, site, out }
            }
        })?,
        Command::Bench { command } => match command {
            BenchCommand::Generate { out, sites, minutes, seed } => {
                let sites = match sites {
                    Some(ids) => ids,
                    None => bench::sites::SITE_IDS.iter().map(|s| s.to_string()).collect(),
                };
                bench::generate::generate(&bench::generate::GenerateOptions {
                    out,
                    sites,
                    minutes,
                    seed,
                })?;
            }
            BenchCommand::Harmonize { dir, sites, json } => {
                let rows = harmonize_throughput(&dir, sites.as_deref())?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "sites": rows }))?);
                } else {
                    println!("| site | scene-steps | seconds | scene-steps/s (1 core) | mean tokens |");
                    println!("| --- | ---: | ---: | ---: | ---: |");
                    for r in &rows {
                        println!(
                            "| {} | {} | {:.2} | {:.0} | {:.1} |",
                            r.site, r.scene_steps, r.seconds, r.scene_steps_per_s, r.mean_tokens
                        );
                    }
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

/// Induces each site's geometry from its geometry-building interval, then times the harmonizer
/// over the whole recording on this thread.
fn harmonize_throughput(
    dir: &std::path::Path,
    sites: Option<&[String]>,
) -> anyhow::Result<Vec<phaseshift::harmonize::throughput::Throughput>> {
    use phaseshift::data::partition::{PartitionSpec, Split, partition};
    let mut rows = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let site_dir = entry?.path();
        let Some(site) = site_dir.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
            continue;
        };
        if !site_dir.join(phaseshift::data::store::META_FILE).exists()
            || sites.is_some_and(|s| !s.contains(&site))
        {
            continue;
        }
        let recording = phaseshift::data::store::read_dir(&site_dir)?;
        let parts = partition(&recording, &PartitionSpec::default());
        let geometry = phaseshift::geometry::induce(
            &parts.get(Split::Geometry).recording,
            &phaseshift::geometry::InduceConfig::default(),
        );
        let map = phaseshift::harmonize::map::SceneMap::from_geometry(&geometry, phaseshift::harmonize::HarmonizeConfig::default().map_radius_m);
        rows.push(phaseshift::harmonize::throughput::measure(&recording, &map));
    }
    rows.sort_by(|a, b| a.site.cmp(&b.site));
    Ok(rows)
}
