//! `phaseshift experiment`: the whole protocol — every regime's training runs, the composition
//! sweep, the baselines and the evaluation of every (site, method, horizon) cell — then
//! `report.md`, `report.json` and the heatmap. Resumable: a finished run's checkpoint is reused
//! and an interrupted one continues from its last epoch.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

use crate::baselines::calibrate::{Calibration, CalibrationConfig, calibrate};
use crate::baselines::{cv, idm};
use crate::data::partition::Split;
use crate::eval::report::{MainRow, Report, RunRow, SweepRow};
use crate::eval::{SAMPLES, SCENARIOS_METRIC, ScenarioSet, coverage, evaluate_baseline, evaluate_model, summarize, validation_metrics};
use crate::model::checkpoint::checkpoint_paths;
use crate::model::{CheckpointMeta, ModelConfig, load_checkpoint};
use crate::train::FitOutcome;
use crate::train::dataset::{SiteData, load_sites};
use crate::train::regimes::{Budget, Corpus, Regime, RunResult, execute, protocol};

/// Everything an experiment needs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExperimentConfig {
    /// Model preset name.
    pub preset: String,
    /// Benchmark directory (one recording per site).
    pub data_dir: PathBuf,
    /// Output directory: checkpoints, run states, report.
    pub out_dir: PathBuf,
    /// Only these sites (default: all under `data_dir`).
    pub sites: Option<Vec<String>>,
    /// Window counts and optimisation.
    pub budget: Budget,
    /// Test scenarios per site and horizon (the paper: 1,000).
    pub scenarios_per_site: usize,
    /// Validation scenarios per site and horizon on which the checkpoints routing chooses among
    /// are scored for the service (`site_val_metrics` in their metadata).
    pub validation_scenarios_per_site: usize,
    /// Evaluation horizons, steps.
    pub horizons_steps: Vec<usize>,
    /// Global seed of sampling, scenarios and rollouts.
    pub seed: u64,
    /// Reuse finished runs and continue interrupted ones.
    pub resume: bool,
}

/// Scenarios per batched rollout.
const ROLLOUT_CHUNK: usize = 32;
/// Mixture draws per query of the coverage estimate.
const COVERAGE_DRAWS: usize = 200;

/// The learned methods of the main table and the run that serves each at `site`.
fn learned_methods(site: &str) -> [(&'static str, String); 5] {
    [
        ("local", format!("local-{site}")),
        ("scratch", format!("scratch-{site}")),
        ("zero_shot", format!("zero_shot-{site}")),
        ("fine_tuned", format!("fine_tuned-{site}")),
        ("pooled", "pooled".to_string()),
    ]
}

/// Runs the protocol and writes the report; returns it.
pub fn run(cfg: &ExperimentConfig) -> anyhow::Result<Report> {
    let started = Instant::now();
    let model_cfg = ModelConfig::preset(&cfg.preset).with_context(|| format!("unknown preset {}", cfg.preset))?;
    std::fs::create_dir_all(&cfg.out_dir)?;
    let sites = load_sites(&cfg.data_dir, cfg.sites.as_deref())?;
    let site_ids: Vec<String> = sites.iter().map(|s| s.site_id.clone()).collect();
    tracing::info!(sites = ?site_ids, seconds = started.elapsed().as_secs_f64(), "sites loaded");

    let b = &cfg.budget;
    let need = b.windows_per_site.max(b.fine_tune_windows);
    let corpus = Corpus::draw(&sites, &site_ids, need, b.validation_per_site, cfg.seed);
    tracing::info!(seconds = started.elapsed().as_secs_f64(), "windows tokenized");

    let checkpoints = cfg.out_dir.join("checkpoints");
    let mut results: BTreeMap<String, RunResult> = BTreeMap::new();
    for spec in protocol(&site_ids, b)? {
        let base = checkpoints.join(&spec.name);
        let state = checkpoints.join("runs").join(&spec.name).join("state.json");
        if cfg.resume && base.with_extension("json").exists() && state.exists() {
            let outcome: FitOutcome = serde_json::from_slice(&std::fs::read(&state)?)?;
            tracing::info!(run = %spec.name, "reusing the finished run");
            results.insert(spec.name.clone(), RunResult { spec, checkpoint: base, outcome, seconds: f64::NAN });
            continue;
        }
        let init = spec.init_from.as_ref().map(|n| checkpoints.join(n));
        let result = execute(&spec, &corpus, &sites, &cfg.preset, &model_cfg, init.as_deref(), &checkpoints, cfg.resume, &mut |_| true)?;
        tracing::info!(
            run = %spec.name,
            seconds = result.seconds,
            best_epoch = result.outcome.best_epoch,
            val_nll = result.outcome.best_val_nll,
            selection = result.outcome.best_selection(),
            "run finished"
        );
        results.insert(spec.name.clone(), result);
    }
    drop(corpus);
    record_routing_evidence(cfg, &sites, &results)?;
    tracing::info!(seconds = started.elapsed().as_secs_f64(), "routing evidence recorded");

    let mut report = Report {
        setup: serde_json::json!({
            "preset": cfg.preset,
            "model": model_cfg,
            "budget": cfg.budget,
            "scenarios_per_site": cfg.scenarios_per_site,
            "validation_scenarios_per_site": cfg.validation_scenarios_per_site,
            "horizons_steps": cfg.horizons_steps,
            "samples": SAMPLES,
            "seed": cfg.seed,
            "data_dir": cfg.data_dir,
            "code_version": env!("CARGO_PKG_VERSION"),
        }),
        main: Vec::new(),
        sweep: Vec::new(),
        runs: results
            .values()
            .map(|r| RunRow {
                name: r.spec.name.clone(),
                windows: r.spec.train_counts.values().sum(),
                epochs: r.outcome.history.len(),
                best_epoch: r.outcome.best_epoch,
                val_nll_initial: r.outcome.initial_val_nll,
                val_nll: r.outcome.best_val_nll,
                selection: Some(r.outcome.selection.label()),
                val_rollout_initial: r.outcome.initial_rollout.clone(),
                val_rollout: r.outcome.best_rollout().cloned(),
                history: r.outcome.history.clone(),
                seconds: r.seconds,
                windows_per_s: mean(r.outcome.history.iter().map(|e| e.windows_per_s)),
            })
            .collect(),
        targets: Vec::new(),
    };
    let mut calibrations = Vec::new();
    for site in &sites {
        let calibration =
            calibrate(site.recording(Split::Train), &site.geometry, &CalibrationConfig { seed: cfg.seed, ..CalibrationConfig::default() })
                .with_context(|| format!("calibrating IDM at {}", site.site_id))?;
        tracing::info!(site = %site.site_id, params = ?calibration.posterior_mean, "IDM calibrated");
        evaluate_site(cfg, site, &calibration, &checkpoints, &results, &mut report)?;
        calibrations.push(calibration);
        tracing::info!(site = %site.site_id, seconds = started.elapsed().as_secs_f64(), "site evaluated");
    }
    report.setup["idm_calibration"] = serde_json::to_value(&calibrations)?;
    report.check_targets();
    report.setup["wall_s"] = serde_json::json!(started.elapsed().as_secs_f64());
    write_report(&report, &cfg.out_dir)?;
    Ok(report)
}

/// Scores the checkpoints the service routes among — pooled at every site, each leave-one-out
/// and fine-tuned checkpoint at its target — on each site's validation split at every horizon
/// (never the test split), and records the figures in their metadata as `site_val_metrics`:
/// site → horizon steps → [`validation_metrics`] with the scenario count.
fn record_routing_evidence(cfg: &ExperimentConfig, sites: &[SiteData], results: &BTreeMap<String, RunResult>) -> anyhow::Result<()> {
    let routed: Vec<&RunResult> =
        results.values().filter(|r| matches!(r.spec.regime, Regime::Pooled | Regime::ZeroShot | Regime::FineTuned)).collect();
    let models = routed
        .iter()
        .map(|r| Ok((r.spec.name.as_str(), load_checkpoint(&r.checkpoint, DType::F32, &Device::Cpu)?.0)))
        .collect::<anyhow::Result<BTreeMap<_, _>>>()?;
    let mut evidence: BTreeMap<&str, serde_json::Map<String, serde_json::Value>> = BTreeMap::new();
    for site in sites {
        let id = site.site_id.as_str();
        let scored: Vec<&str> =
            routed.iter().filter(|r| r.spec.target_site.as_deref().is_none_or(|t| t == id)).map(|r| r.spec.name.as_str()).collect();
        let mut per_run: BTreeMap<&str, serde_json::Map<String, serde_json::Value>> = BTreeMap::new();
        for &h in &cfg.horizons_steps {
            let set = ScenarioSet::draw(site, Split::Validation, h, cfg.validation_scenarios_per_site, cfg.seed);
            let seed = crate::eval::rollout_seed(cfg.seed, id, h);
            for &run in &scored {
                let Some((mut metrics, scenarios)) = validation_metrics(&models[run], &set, seed)? else { continue };
                metrics.insert(SCENARIOS_METRIC.into(), scenarios as f64);
                per_run.entry(run).or_default().insert(h.to_string(), serde_json::json!(metrics));
            }
        }
        for (run, horizons) in per_run {
            evidence.entry(run).or_default().insert(id.to_string(), serde_json::Value::Object(horizons));
        }
    }
    for run in routed {
        let (_, json) = checkpoint_paths(&run.checkpoint);
        let mut meta: CheckpointMeta = serde_json::from_slice(&std::fs::read(&json)?)?;
        let by_site = evidence.remove(run.spec.name.as_str()).unwrap_or_default();
        meta.extra["site_val_metrics"] = serde_json::Value::Object(by_site);
        crate::data::store::write_atomically(&json, |f| serde_json::to_writer_pretty(f, &meta).map_err(|e| e.to_string()))?;
    }
    Ok(())
}

fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { f64::NAN } else { s / n as f64 }
}

/// Evaluates every method (and the sweep, at the sweep site) at every horizon of one site.
fn evaluate_site(
    cfg: &ExperimentConfig,
    site: &SiteData,
    calibration: &Calibration,
    checkpoints: &Path,
    results: &BTreeMap<String, RunResult>,
    report: &mut Report,
) -> anyhow::Result<()> {
    let id = &site.site_id;
    let mut sweep_runs: Vec<&RunResult> =
        results.values().filter(|r| r.spec.regime == Regime::Mixture && r.spec.target_site.as_deref() == Some(id.as_str())).collect();
    if id == &cfg.budget.sweep_site {
        if let Some(local) = results.get(&format!("local-{id}")) {
            sweep_runs.insert(0, local);
        }
    }
    for &h in &cfg.horizons_steps {
        let set = ScenarioSet::draw(site, Split::Test, h, cfg.scenarios_per_site, cfg.seed);
        let horizon_s = h as f64 * crate::data::DT_S;
        let seed = crate::eval::rollout_seed(cfg.seed, id, h);
        let baselines: [(&str, Box<dyn Fn(&crate::baselines::Scene, usize) -> Vec<crate::harmonize::Pose>>); 2] =
            [("cv", Box::new(cv::predict)), ("idm", Box::new(|scene, steps| idm::predict(scene, &calibration.posterior_mean, steps)))];
        for (method, predict) in &baselines {
            let metrics = summarize(&evaluate_baseline(&set, predict), None, seed);
            report.main.push(MainRow {
                site: id.clone(),
                method: method.to_string(),
                horizon_s,
                nll: None,
                min_ade: metrics.min_ade,
                min_fde: metrics.min_fde,
                metrics,
            });
        }
        for (method, run) in learned_methods(id) {
            if !results.contains_key(&run) {
                continue;
            }
            let (model, _, _) = load_checkpoint(&checkpoints.join(&run), DType::F32, &Device::Cpu)?;
            let scenario_results = evaluate_model(&model, &set, SAMPLES, seed, ROLLOUT_CHUNK)?;
            let cov = if h == cfg.horizons_steps[0] { Some(coverage(&model, &set.windows, COVERAGE_DRAWS, seed)?) } else { None };
            let metrics = summarize(&scenario_results, cov, seed);
            report.main.push(MainRow {
                site: id.clone(),
                method: method.to_string(),
                horizon_s,
                nll: metrics.nll,
                min_ade: metrics.min_ade,
                min_fde: metrics.min_fde,
                metrics,
            });
        }
        for run in &sweep_runs {
            let (model, _, _) = load_checkpoint(&run.checkpoint, DType::F32, &Device::Cpu)?;
            let scenario_results = evaluate_model(&model, &set, SAMPLES, seed, ROLLOUT_CHUNK)?;
            report.sweep.push(SweepRow {
                counts: run.spec.train_counts.clone(),
                horizon_s,
                metrics: summarize(&scenario_results, None, seed),
            });
        }
    }
    Ok(())
}

/// Writes `report.json`, `report.md` and `heatmap.png` into `dir`, each atomically.
pub fn write_report(report: &Report, dir: &Path) -> anyhow::Result<()> {
    let write = |name: &str, bytes: &[u8]| -> anyhow::Result<()> {
        let tmp = dir.join(format!(".{name}.tmp"));
        std::fs::write(&tmp, bytes)?;
        std::fs::rename(&tmp, dir.join(name))?;
        Ok(())
    };
    write("report.json", &serde_json::to_vec_pretty(report)?)?;
    write("report.md", report.to_markdown("heatmap.png").as_bytes())?;
    let tmp = dir.join(".heatmap.tmp.png");
    report.draw_heatmap(&tmp)?;
    std::fs::rename(&tmp, dir.join("heatmap.png"))?;
    Ok(())
}
