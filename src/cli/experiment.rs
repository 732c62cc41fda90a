//! `phaseshift experiment`: the whole protocol and its report (or the report re-rendered).

use std::path::PathBuf;

use anyhow::Context;

/// The arguments of `phaseshift experiment`.
#[derive(clap::Args)]
pub struct ExperimentArgs {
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
    /// Only rewrite `report.md` and `heatmap.png` from the `report.json` in `--out`, and
    /// `generalization.md` from its `generalization.json` when there is one (no `--data`
    /// needed): a change to the reports' layout without re-running the experiment.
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
    /// Train on the clean future where a site keeps clean tracks (`truth_tracks.parquet`): the
    /// targets after each window's history follow the simulator's positions, the history stays
    /// as sensed.
    #[arg(long)]
    clean_future: bool,
}

/// Runs the protocol `args` configures (or re-renders its report) and prints the targets.
pub fn run(args: ExperimentArgs) -> anyhow::Result<()> {
    use crate::train::regimes::Budget;
    if args.render_only {
        let path = args.out.join("report.json");
        let report: crate::experiment::report::Report =
            serde_json::from_slice(&std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?)?;
        crate::experiment::write_report(&report, &args.out)?;
        let path = args.out.join("generalization.json");
        if path.exists() {
            let generalization: crate::experiment::generalization::GeneralizationReport =
                serde_json::from_slice(&std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?)?;
            crate::experiment::write_generalization(&generalization, &args.out)?;
        }
        return Ok(());
    }
    let mut budget = if args.preset == "cpu" { Budget::cpu() } else { Budget::paper() };
    if let Some(w) = args.windows {
        budget.windows_per_site = w;
    }
    if let Some(e) = args.epochs {
        budget.pretrain.max_epochs = e;
    }
    if args.select_on_rollout {
        use crate::train::regimes::{CPU_SELECTION_SCENARIOS, PAPER_SELECTION_SCENARIOS};
        budget.select_on_rollout(if args.preset == "cpu" { CPU_SELECTION_SCENARIOS } else { PAPER_SELECTION_SCENARIOS });
    }
    budget.clean_future = args.clean_future;
    let train_seed = args.train_seed.unwrap_or(args.seed);
    budget.pretrain.seed = train_seed;
    budget.fine_tune.seed = train_seed;
    let cfg = crate::experiment::ExperimentConfig {
        preset: args.preset.clone(),
        data_dir: args.data.context("--data is required")?,
        out_dir: args.out.clone(),
        sites: args.sites,
        budget,
        scenarios_per_site: args.scenarios.unwrap_or(if args.preset == "cpu" { 500 } else { 1000 }),
        validation_scenarios_per_site: args.validation_scenarios.unwrap_or(if args.preset == "cpu" { 100 } else { 1000 }),
        horizons_steps: crate::data::windows::EVAL_HORIZON_STEPS.to_vec(),
        seed: args.seed,
        resume: args.resume,
        random: args.random.map(|dir| crate::experiment::RandomSites { dir, held_out: args.held_out }),
        real_interaction: args.real_interaction,
        generalization_scenarios: args.generalization_scenarios,
    };
    let report = crate::experiment::run(&cfg)?;
    for t in &report.targets {
        println!("{}: {:.3} (threshold {:.2}) {}", t.name, t.value, t.threshold, if t.met { "met" } else { "missed" });
    }
    println!("report: {}", args.out.join("report.md").display());
    Ok(())
}
