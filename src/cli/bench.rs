//! `phaseshift bench`: the SUMO benchmark generator, its site table, harmonizer and model timing.

use std::path::PathBuf;

use anyhow::Context;

use crate::benchmark;

/// The `phaseshift bench` subcommands.
#[derive(clap::Subcommand)]
pub enum BenchCommand {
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

/// Runs the bench command.
pub fn run(command: BenchCommand) -> anyhow::Result<()> {
    match command {
        BenchCommand::Generate { out, sites, random, minutes, seed } => {
            let sites = match sites {
                Some(ids) => ids,
                None if random > 0 => Vec::new(),
                None => benchmark::sites::SITE_IDS.iter().map(|s| s.to_string()).collect(),
            };
            benchmark::generate::generate(&benchmark::generate::GenerateOptions { out, sites, random, minutes, seed })?;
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
            let figures = crate::perf::model::measure(&presets, runs, &device, python)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&figures)?);
            } else {
                print!("{}", figures.to_markdown());
            }
        }
        BenchCommand::Stats { dir, json } => {
            let table = benchmark::stats::measure_dir(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&table)?);
            } else {
                print!("{}", table.to_markdown());
            }
        }
    }
    Ok(())
}

/// Induces each site's geometry from its geometry-building interval, then times the harmonizer
/// over the whole recording on this thread (and, with `digest`, digests its tokens).
fn harmonize_throughput(
    dir: &std::path::Path,
    sites: Option<&[String]>,
    digest: bool,
) -> anyhow::Result<Vec<crate::perf::harmonizer::Throughput>> {
    use crate::data::partition::{PartitionSpec, Split, partition};
    let mut rows = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let site_dir = entry?.path();
        let Some(site) = site_dir.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
            continue;
        };
        if !site_dir.join(crate::data::store::META_FILE).exists() || sites.is_some_and(|s| !s.contains(&site)) {
            continue;
        }
        let recording = crate::data::store::read_dir(&site_dir)?;
        let parts = partition(&recording, &PartitionSpec::default());
        let geometry = crate::geometry::induce(&parts.get(Split::Geometry).recording, &crate::geometry::InduceConfig::default());
        let map = crate::harmonize::map::SceneMap::from_geometry(&geometry, crate::harmonize::HarmonizeConfig::default().map_radius_m);
        let mut row = crate::perf::harmonizer::measure(&recording, &map);
        if digest {
            row.tokens_digest = Some(crate::perf::harmonizer::digest(&recording, &map));
        }
        rows.push(row);
    }
    rows.sort_by(|a, b| a.site.cmp(&b.site));
    Ok(rows)
}
