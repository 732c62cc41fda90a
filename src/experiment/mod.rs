//! `phaseshift experiment`: the whole protocol — every regime's training runs, the composition
//! sweep, the baselines and the evaluation of every (site, method, horizon) cell — then
//! `report.md`, `report.json` and the heatmap, and, with randomized or real sites beside the
//! benchmark, [`generalization`]'s report. Resumable: a finished run's checkpoint is reused and
//! an interrupted one continues from its last epoch.

pub mod generalization;
pub mod report;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

use crate::baselines::calibrate::{Calibration, CalibrationConfig, calibrate};
use crate::baselines::{cv, idm};
use crate::checkpoint::{CheckpointMeta, checkpoint_paths, load_checkpoint};
use crate::data::partition::Split;
use crate::dataset::{SiteData, load_sites};
use crate::eval::{
    SAMPLES, SCENARIOS_METRIC, ScenarioResult, ScenarioSet, coverage, evaluate_baseline, evaluate_model, summarize, validation_metrics,
};
use crate::experiment::report::{MainRow, Report, RunRow, SweepRow};
use crate::model::ModelConfig;
use crate::train::FitOutcome;
use crate::train::regimes::{Budget, Corpus, ExtraSites, Regime, RunResult, execute, protocol};
use generalization::{GeneralizationReport, Group};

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
    /// Randomized sites beside the benchmark (`bench generate --random`).
    pub random: Option<RandomSites>,
    /// A real recording in the INTERACTION form (a directory of `*_NNN.csv` clips with its
    /// `meta_data.csv`), evaluated zero-shot.
    pub real_interaction: Option<PathBuf>,
    /// Test scenarios per horizon at each randomized and real site.
    pub generalization_scenarios: usize,
}

/// Randomized sites that join an experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RandomSites {
    /// Their directory (one sub-directory per site).
    pub dir: PathBuf,
    /// Sites no pre-training run sees; the others join Pooled's training data.
    pub held_out: Vec<String>,
}

/// Sites of one group, with the directory of each one's recording (for its clean tracks;
/// `None` for an imported one).
struct GroupSites {
    group: Group,
    sites: Vec<(SiteData, Option<PathBuf>)>,
}

/// The site id of a real INTERACTION recording.
const REAL_SITE_ID: &str = "k729";

/// Loads the randomized sites (split into Pooled's and the held-out ones) and the real one.
fn extra_sites(cfg: &ExperimentConfig) -> anyhow::Result<Vec<GroupSites>> {
    let mut groups = Vec::new();
    if let Some(random) = &cfg.random {
        let sites = load_sites(&random.dir, None)?;
        let missing: Vec<&String> = random.held_out.iter().filter(|h| !sites.iter().any(|s| &s.site_id == *h)).collect();
        if !missing.is_empty() {
            anyhow::bail!("held-out sites {missing:?} are not under {}", random.dir.display());
        }
        let (held_out, train): (Vec<SiteData>, Vec<SiteData>) = sites.into_iter().partition(|s| random.held_out.contains(&s.site_id));
        for (group, sites) in [(Group::RandomTrain, train), (Group::RandomHeldout, held_out)] {
            let sites = sites
                .into_iter()
                .map(|s| {
                    let dir = random.dir.join(&s.site_id);
                    (s, Some(dir))
                })
                .collect();
            groups.push(GroupSites { group, sites });
        }
    }
    if let Some(dir) = &cfg.real_interaction {
        use crate::data::{interaction, repair};
        let import = interaction::read_dir(REAL_SITE_ID, dir, repair::RowChecks::KeepForRepair)
            .with_context(|| format!("importing {}", dir.display()))?;
        let (recording, report) = repair::ingest(import.recording, "interaction", Some(repair::RepairConfig::default()))?;
        tracing::info!(site = REAL_SITE_ID, report = ?report, "real recording imported");
        groups.push(GroupSites { group: Group::Real, sites: vec![(SiteData::new(&recording, None), None)] });
    }
    Ok(groups)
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

    // Randomized sites train (or are fine-tuned and select) runs beside the benchmark's: they
    // move into one list, `sites[..paper]` the benchmark's; real ones stay in `real`.
    let mut sites = sites;
    let paper = sites.len();
    let mut extra = ExtraSites::default();
    // (group, index into `sites` or into `real`, recording directory) of each extra site.
    let mut extra_dirs: Vec<(Group, usize, Option<PathBuf>)> = Vec::new();
    let mut real: Vec<SiteData> = Vec::new();
    for group in extra_sites(cfg)? {
        for (site, dir) in group.sites {
            match group.group {
                Group::RandomTrain => extra.pooled_only.push(site.site_id.clone()),
                Group::RandomHeldout => extra.held_out.push(site.site_id.clone()),
                _ => {}
            }
            if group.group == Group::Real {
                extra_dirs.push((group.group, real.len(), dir));
                real.push(site);
            } else {
                extra_dirs.push((group.group, sites.len(), dir));
                sites.push(site);
            }
        }
    }
    let train_ids: Vec<String> = sites.iter().map(|s| s.site_id.clone()).collect();
    if let Some(twice) = train_ids.iter().enumerate().find(|(i, id)| train_ids[..*i].contains(id)).map(|(_, id)| id) {
        anyhow::bail!("site {twice} is both under --data and under --random: a held-out site would be trained on");
    }

    let b = &cfg.budget;
    let need = b.windows_per_site.max(b.fine_tune_windows);
    let mut clean_futures = BTreeMap::new();
    if b.clean_future {
        use crate::benchmark::truth::clean_tracks_of;
        clean_futures = clean_tracks_of(&cfg.data_dir, &sites)?;
        if let Some(random) = &cfg.random {
            clean_futures.extend(clean_tracks_of(&random.dir, &sites)?);
        }
    }
    let corpus = Corpus::draw(&sites, &train_ids, need, b.validation_per_site, cfg.seed, &clean_futures)?;
    tracing::info!(seconds = started.elapsed().as_secs_f64(), "windows tokenized");

    let checkpoints = cfg.out_dir.join("checkpoints");
    let mut results: BTreeMap<String, RunResult> = BTreeMap::new();
    for spec in protocol(&site_ids, &extra, b)? {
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
    record_routing_evidence(cfg, &sites[..paper], &results)?;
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
                windows_per_s: generalization::mean(r.outcome.history.iter().map(|e| e.windows_per_s)).unwrap_or(f64::NAN),
            })
            .collect(),
        targets: Vec::new(),
    };
    let mut calibrations = Vec::new();
    let mut rows = Vec::new();
    for site in &sites[..paper] {
        let calibration = calibrate_idm(cfg, site)?;
        let dir = cfg.data_dir.join(&site.site_id);
        let mut cell = |method: &str, horizon_s: f64, set: &ScenarioSet<'_>, results: &[ScenarioResult]| {
            if matches!(method, "pooled" | "zero_shot" | "fine_tuned" | "cv" | "idm") {
                rows.extend(generalization::rows(&site.site_id, Group::Paper, method, horizon_s, &set.true_displacements_m(), results));
            }
        };
        evaluate_site(cfg, site, &dir, &calibration, &checkpoints, &results, &mut report, &mut cell)?;
        calibrations.push(calibration);
        tracing::info!(site = %site.site_id, seconds = started.elapsed().as_secs_f64(), "site evaluated");
    }
    report.setup["idm_calibration"] = serde_json::to_value(&calibrations)?;
    report.check_targets();
    report.setup["wall_s"] = serde_json::json!(started.elapsed().as_secs_f64());
    write_report(&report, &cfg.out_dir)?;
    if !extra_dirs.is_empty() {
        for (group, index, dir) in &extra_dirs {
            let site = if *group == Group::Real { &real[*index] } else { &sites[*index] };
            rows.extend(evaluate_extra_site(cfg, *group, site, dir.as_deref(), &checkpoints)?);
            tracing::info!(site = %site.site_id, seconds = started.elapsed().as_secs_f64(), "site evaluated");
        }
        let sites_of = |group: Group| -> Vec<String> {
            let mut ids: Vec<String> = rows.iter().filter(|r| r.group == group).map(|r| r.site.clone()).collect();
            ids.dedup();
            ids
        };
        let mut generalization = GeneralizationReport {
            setup: serde_json::json!({
                "preset": cfg.preset,
                "budget": cfg.budget,
                "seed": cfg.seed,
                "sites": {
                    "paper": sites_of(Group::Paper),
                    "random_train": sites_of(Group::RandomTrain),
                    "random_heldout": sites_of(Group::RandomHeldout),
                    "real": sites_of(Group::Real),
                },
                "paper_scenarios_per_site": cfg.scenarios_per_site,
                "generalization_scenarios_per_site": cfg.generalization_scenarios,
                "samples": SAMPLES,
                "wall_s": started.elapsed().as_secs_f64(),
            }),
            rows,
            targets: Vec::new(),
        };
        generalization.check_targets();
        write_generalization(&generalization, &cfg.out_dir)?;
    }
    Ok(report)
}

/// The site's IDM, calibrated on its training split.
fn calibrate_idm(cfg: &ExperimentConfig, site: &SiteData) -> anyhow::Result<Calibration> {
    let calibration =
        calibrate(site.recording(Split::Train), &site.geometry, &CalibrationConfig { seed: cfg.seed, ..CalibrationConfig::default() })
            .with_context(|| format!("calibrating IDM at {}", site.site_id))?;
    tracing::info!(site = %site.site_id, params = ?calibration.posterior_mean, "IDM calibrated");
    Ok(calibration)
}

/// A site's scenarios of `split` at `horizon_steps`, scored against clean truth too where its
/// directory has clean tracks.
fn scenario_set<'a>(
    site: &'a SiteData,
    dir: Option<&Path>,
    split: Split,
    horizon_steps: usize,
    count: usize,
    seed: u64,
) -> anyhow::Result<ScenarioSet<'a>> {
    let mut set = ScenarioSet::draw(site, split, horizon_steps, count, seed);
    if let Some(dir) = dir.filter(|d| d.join(crate::benchmark::truth::CLEAN_TRACKS_FILE).exists()) {
        set.attach_clean_truth(&crate::benchmark::truth::read_clean_tracks(dir)?)?;
    }
    Ok(set)
}

/// The generalization rows of a randomized or real site: Pooled (the zero-shot model where
/// the site is held out or real), the held-out site's Fine-Tuned run, CV and the site's own
/// IDM, on its test split; a real site, which no run trains on, on its validation and test
/// splits together (its IDM calibrates on the training split).
fn evaluate_extra_site(
    cfg: &ExperimentConfig,
    group: Group,
    site: &SiteData,
    dir: Option<&Path>,
    checkpoints: &Path,
) -> anyhow::Result<Vec<generalization::Row>> {
    let id = &site.site_id;
    // A site too small to calibrate IDM on loses the IDM rows, not the run's report.
    let calibration = calibrate_idm(cfg, site).map_err(|e| tracing::warn!(site = %id, error = %e, "no IDM rows")).ok();
    let mut learned = vec![("pooled", checkpoints.join("pooled"))];
    let tuned = checkpoints.join(format!("fine_tuned-{id}"));
    if group == Group::RandomHeldout && tuned.with_extension("json").exists() {
        learned.push(("fine_tuned", tuned));
    }
    let models =
        learned.iter().map(|(m, path)| Ok((*m, load_checkpoint(path, DType::F32, &Device::Cpu)?.0))).collect::<anyhow::Result<Vec<_>>>()?;
    let splits: &[Split] = if group == Group::Real { &[Split::Validation, Split::Test] } else { &[Split::Test] };
    let mut rows = Vec::new();
    for &h in &cfg.horizons_steps {
        let horizon_s = h as f64 * crate::data::DT_S;
        let seed = crate::eval::rollout_seed(cfg.seed, id, h);
        let mut by_method: BTreeMap<&str, Vec<ScenarioResult>> = BTreeMap::new();
        let mut moved_m = Vec::new();
        for &split in splits {
            let set = scenario_set(site, dir, split, h, cfg.generalization_scenarios, cfg.seed)?;
            moved_m.extend(set.true_displacements_m());
            by_method.entry("cv").or_default().extend(evaluate_baseline(&set, cv::predict));
            if let Some(c) = &calibration {
                by_method
                    .entry("idm")
                    .or_default()
                    .extend(evaluate_baseline(&set, |scene, steps| idm::predict(scene, &c.posterior_mean, steps)));
            }
            for (method, model) in &models {
                by_method.entry(method).or_default().extend(evaluate_model(model, &set, SAMPLES, seed, ROLLOUT_CHUNK)?);
            }
        }
        if moved_m.is_empty() {
            tracing::warn!(site = %id, horizon_s, "no scenarios");
            continue;
        }
        for (method, results) in &by_method {
            rows.extend(generalization::rows(id, group, method, horizon_s, &moved_m, results));
        }
    }
    Ok(rows)
}

/// Writes `bytes` to `path` atomically.
fn write_atomically(path: &Path, bytes: &[u8]) -> anyhow::Result<()> {
    crate::util::atomic::replace_bytes(path, bytes).with_context(|| format!("writing {}", path.display()))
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

/// Evaluates every method (and the sweep, at the sweep site) at every horizon of one site
/// (recorded in `dir`), handing each method's scenario results to `cell` too.
#[allow(clippy::too_many_arguments)]
fn evaluate_site(
    cfg: &ExperimentConfig,
    site: &SiteData,
    dir: &Path,
    calibration: &Calibration,
    checkpoints: &Path,
    results: &BTreeMap<String, RunResult>,
    report: &mut Report,
    cell: &mut dyn FnMut(&str, f64, &ScenarioSet<'_>, &[ScenarioResult]),
) -> anyhow::Result<()> {
    let id = &site.site_id;
    let mut sweep_runs: Vec<&RunResult> =
        results.values().filter(|r| r.spec.regime == Regime::Mixture && r.spec.target_site.as_deref() == Some(id.as_str())).collect();
    if id == &cfg.budget.sweep_site
        && let Some(local) = results.get(&format!("local-{id}"))
    {
        sweep_runs.insert(0, local);
    }
    for &h in &cfg.horizons_steps {
        let set = scenario_set(site, Some(dir), Split::Test, h, cfg.scenarios_per_site, cfg.seed)?;
        let horizon_s = h as f64 * crate::data::DT_S;
        let seed = crate::eval::rollout_seed(cfg.seed, id, h);
        let baselines: [(&str, Box<dyn Fn(&crate::baselines::Scene, usize) -> Vec<crate::harmonize::Pose>>); 2] =
            [("cv", Box::new(cv::predict)), ("idm", Box::new(|scene, steps| idm::predict(scene, &calibration.posterior_mean, steps)))];
        for (method, predict) in &baselines {
            let scenario_results = evaluate_baseline(&set, predict);
            cell(method, horizon_s, &set, &scenario_results);
            let metrics = summarize(&scenario_results, None, seed);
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
            cell(method, horizon_s, &set, &scenario_results);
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
    write_atomically(&dir.join("report.json"), &serde_json::to_vec_pretty(report)?)?;
    write_atomically(&dir.join("report.md"), report.to_markdown("heatmap.png").as_bytes())?;
    crate::util::atomic::replace_via_path(&dir.join("heatmap.png"), |tmp| report.draw_heatmap(tmp))
}

/// Writes `generalization.json` and `generalization.md` into `dir`, each atomically.
pub fn write_generalization(report: &GeneralizationReport, dir: &Path) -> anyhow::Result<()> {
    write_atomically(&dir.join("generalization.json"), &serde_json::to_vec_pretty(report)?)?;
    write_atomically(&dir.join("generalization.md"), report.to_markdown().as_bytes())
}
