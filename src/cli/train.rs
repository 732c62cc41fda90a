//! `phaseshift train`: one training run of a regime (resumable).

use std::path::PathBuf;

use anyhow::Context;

/// The arguments of `phaseshift train`.
#[derive(clap::Args)]
pub struct TrainArgs {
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
    /// Train on the clean future where a site has clean tracks (a benchmark site's
    /// `truth_tracks.parquet`): the targets after each window's history follow the simulator's
    /// positions, the history stays as sensed.
    #[arg(long)]
    clean_future: bool,
}

/// Trains the run `args` describes and prints its result as JSON.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    use crate::dataset::load_sites;
    use crate::train::regimes::{Budget, Corpus, Regime, RunSpec, execute};
    let regime: Regime = args.regime.parse().map_err(anyhow::Error::msg)?;
    if regime == Regime::Physics {
        anyhow::bail!("--regime physics names the non-learned baselines the registry serves; there is nothing to train");
    }
    let model_cfg = crate::model::ModelConfig::preset(&args.preset).with_context(|| format!("unknown preset {}", args.preset))?;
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
    let clean_futures = if args.clean_future { crate::benchmark::truth::clean_tracks_of(&args.data, &used)? } else { Default::default() };
    let corpus = Corpus::draw(&used, &sources, args.windows, args.validation, args.seed, &clean_futures)?;
    let result = execute(&spec, &corpus, &used, &args.preset, &model_cfg, args.init.as_deref(), &args.out, args.resume, &mut |_| true)?;
    println!("{}", serde_json::to_string_pretty(&result)?);
    Ok(())
}
