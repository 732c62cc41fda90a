//! `phaseshift eval`: one (method, site, horizon) cell, on the test split unless told the
//! validation one; against the clean future too where the site has clean tracks.

use std::path::PathBuf;

use anyhow::Context;

/// The arguments of `phaseshift eval`.
#[derive(clap::Args)]
pub struct EvalArgs {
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
    /// Also split the cell by how far each ego truly went (`by_displacement`, by default: stayed
    /// under 5 m, 5–40 m, beyond 40 m), to see where the error comes from.
    #[arg(long)]
    by_displacement: bool,
    /// Upper edges of the `--by-displacement` classes, metres, increasing; the last class is
    /// open (the generalization report's classes are `1,10`).
    #[arg(long, value_delimiter = ',', default_values_t = crate::eval::DISPLACEMENT_CLASS_EDGES_M)]
    class_edges_m: Vec<f64>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// Evaluates the cell `args` names and prints its metrics.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    use crate::data::partition::Split;
    use crate::eval::{SAMPLES, ScenarioResult, ScenarioSet, by_displacement_at, coverage, evaluate_baseline, evaluate_model, summarize};
    let site = crate::dataset::SiteData::load(&args.data.join(&args.site))?;
    let horizon_steps = (args.horizon_s / crate::data::DT_S).round() as usize;
    anyhow::ensure!((1..=100).contains(&horizon_steps), "--horizon-s must lie in (0, 10]");
    let split = match args.split.as_str() {
        "test" => Split::Test,
        "validation" => Split::Validation,
        other => anyhow::bail!("unknown --split {other} (test, validation)"),
    };
    let edges = &args.class_edges_m;
    anyhow::ensure!(
        !edges.is_empty() && edges[0] > 0.0 && edges.windows(2).all(|w| w[0] < w[1]),
        "--class-edges-m must be positive and increasing (got {edges:?})"
    );
    let mut set = ScenarioSet::draw(&site, split, horizon_steps, args.scenarios, args.seed);
    let site_dir = args.data.join(&args.site);
    if site_dir.join(crate::benchmark::truth::CLEAN_TRACKS_FILE).exists() {
        set.attach_clean_truth(&crate::benchmark::truth::read_clean_tracks(&site_dir)?)?;
    }
    let (results, coverage) = match args.method.as_str() {
        "model" => {
            let base = args.checkpoint.context("--checkpoint is required for --method model")?;
            let (model, _, _) = crate::checkpoint::load_checkpoint(&base, candle_core::DType::F32, &candle_core::Device::Cpu)?;
            (evaluate_model(&model, &set, SAMPLES, args.seed, 32)?, Some(coverage(&model, &set.windows, 200, args.seed)?))
        }
        "cv" => (evaluate_baseline(&set, crate::baselines::cv::predict), None),
        "idm" => {
            use crate::baselines::calibrate::{CalibrationConfig, calibrate};
            let config = CalibrationConfig { seed: args.seed, ..CalibrationConfig::default() };
            let calibration = calibrate(site.recording(Split::Train), &site.geometry, &config)?;
            let params = calibration.posterior_mean;
            (evaluate_baseline(&set, |scene, steps| crate::baselines::idm::predict(scene, &params, steps)), None)
        }
        other => anyhow::bail!("unknown --method {other} (model, idm, cv)"),
    };
    let metrics = summarize(&results, coverage, args.seed);
    let displacements_m = set.true_displacements_m();
    let classes = args.by_displacement.then(|| by_displacement_at(edges, &displacements_m, &results));
    // The same classes against the clean future, where every scenario has it.
    let clean_classes = ScenarioResult::all_against_clean(&results)
        .filter(|_| args.by_displacement)
        .map(|clean| by_displacement_at(edges, &displacements_m, &clean));
    if args.json {
        let mut out = serde_json::to_value(&metrics)?;
        if let Some(classes) = &classes {
            out["by_displacement"] = serde_json::to_value(classes)?;
        }
        if let Some(classes) = &clean_classes {
            out["by_displacement_clean"] = serde_json::to_value(classes)?;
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
        for (truth, list) in [("", &classes), (" (clean truth)", &clean_classes)] {
            for c in list.iter().flatten() {
                let to = c.to_m.map_or("∞".to_string(), |m| format!("{m}"));
                println!(
                    "  went {}–{to} m{truth}: {} scenarios, minADE {:.3} m, minFDE {:.3} m, {:.0} % of the minADE",
                    c.from_m,
                    c.scenarios,
                    c.min_ade,
                    c.min_fde,
                    100.0 * c.share_of_min_ade
                );
            }
        }
    }
    Ok(())
}
