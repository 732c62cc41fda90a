//! The regimes of the paper and the composition sweep, as run specifications over a corpus of
//! tokenized windows.
//!
//! * **Local** (per site): from scratch on the target's training windows; target validation.
//! * **Pooled**: one model over every site's windows; balanced all-site validation.
//! * **Zero-Shot** (leave-one-site-out): the other sites' windows; the target's validation
//!   split only selects the checkpoint.
//! * **Fine-Tuned**: from the Zero-Shot checkpoint, the fine-tune table, 1,000 target windows.
//! * **Scratch** (beyond the paper): the same 1,000 target windows from random weights with the
//!   pre-training table, so that the value of pretrained initialisation is isolated.
//! * **Mixture**: a fixed budget split over sites (80/5/5/5/5 …), nested prefix draws.
//!
//! Every draw is a prefix of the site's balanced pool, so smaller draws nest in larger ones.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

use super::{FitOutcome, Progress, RolloutValidation, Selection, TrainConfig, fit_selecting};
use crate::checkpoint::{CheckpointMeta, load_checkpoint, save_checkpoint};
use crate::dataset::SiteData;
use crate::dataset::TokenWindow;
use crate::model::{ModelConfig, PhaseShift};

/// Which regime a run belongs to (also what the registry records of a checkpoint).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Regime {
    /// Per-site, from scratch.
    Local,
    /// All sites.
    Pooled,
    /// Leave the target out.
    ZeroShot,
    /// Zero-Shot, then the target's fine-tune windows.
    FineTuned,
    /// The fine-tune windows from scratch.
    Scratch,
    /// A fixed-budget site mixture of the sweep.
    Mixture,
    /// A non-learned physics baseline served as a candidate (CV/CA, calibrated IDM); never trained.
    Physics,
}

impl Regime {
    /// The snake-case name used in checkpoints and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Regime::Local => "local",
            Regime::Pooled => "pooled",
            Regime::ZeroShot => "zero_shot",
            Regime::FineTuned => "fine_tuned",
            Regime::Scratch => "scratch",
            Regime::Mixture => "mixture",
            Regime::Physics => "physics",
        }
    }
}

impl std::str::FromStr for Regime {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        serde_json::from_value(serde_json::Value::String(s.to_string()))
            .map_err(|_| format!("unknown regime {s:?} (local, pooled, zero_shot, fine_tuned, scratch, mixture, physics)"))
    }
}

/// One training run of the protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSpec {
    /// Unique name, also the checkpoint's file name (`local-s7`, `pooled`, …).
    pub name: String,
    /// Its regime.
    pub regime: Regime,
    /// The site it serves (none for Pooled).
    pub target_site: Option<String>,
    /// Training windows per site (prefixes of each site's pool).
    pub train_counts: BTreeMap<String, usize>,
    /// Sites whose validation windows select the checkpoint (balanced when several).
    pub validation_sites: Vec<String>,
    /// The run whose selected checkpoint initialises this one (Fine-Tuned), by name.
    pub init_from: Option<String>,
    /// Optimisation.
    pub train: TrainConfig,
}

/// Window counts and optimisation of a whole protocol.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Budget {
    /// Training windows per site (the paper: 100,000).
    pub windows_per_site: usize,
    /// Target windows of Fine-Tuned and Scratch (the paper: 1,000).
    pub fine_tune_windows: usize,
    /// Validation windows per site (the paper: 12,000).
    pub validation_per_site: usize,
    /// Pre-training optimisation (Local, Pooled, Zero-Shot, Scratch, mixtures).
    pub pretrain: TrainConfig,
    /// Fine-tuning optimisation.
    pub fine_tune: TrainConfig,
    /// The site of the composition sweep and its target shares (the paper: s7; 100, 80, 60,
    /// 40, 20 per cent).
    pub sweep_site: String,
    /// Target shares of the sweep; the rest is split evenly over the other sites.
    pub sweep_target_shares: Vec<f64>,
    /// Whether training windows follow a site's clean future where it keeps clean tracks
    /// ([`super::clean_future`]); the paper's and the default: the recorded future.
    #[serde(default)]
    pub clean_future: bool,
}

impl Budget {
    /// The paper's protocol: 100,000 training windows per site, 1,000 fine-tune windows, 12,000
    /// validation windows, the Appendix tables; the sweep at s7. Every run selects (and stops
    /// early) on the teacher-forced validation NLL.
    pub fn paper() -> Self {
        Budget {
            windows_per_site: 100_000,
            fine_tune_windows: 1_000,
            validation_per_site: 12_000,
            pretrain: TrainConfig::pretrain(),
            fine_tune: TrainConfig::fine_tune(),
            sweep_site: "s7".into(),
            sweep_target_shares: vec![1.0, 0.8, 0.6, 0.4, 0.2],
            clean_future: false,
        }
    }

    /// Scaled so that the whole protocol with the `cpu` preset fits in about an hour on two
    /// cores (training measured 35–90 windows/s there, depending on what else ran): 800
    /// training windows per site, 100 fine-tune windows (the paper's 1 % of the local budget
    /// would be 5), 50 validation windows per site, 5 pre-training epochs (patience 2) at batch
    /// 32 with 10 warm-up updates; the fine-tune table's rate and batch, 4 epochs. Selection on
    /// the teacher-forced validation NLL.
    pub fn cpu() -> Self {
        let paper = Self::paper();
        Budget {
            windows_per_site: 800,
            fine_tune_windows: 100,
            validation_per_site: 50,
            pretrain: TrainConfig { batch_size: 32, warmup_steps: 10, max_epochs: 5, patience_epochs: 2, ..paper.pretrain },
            fine_tune: TrainConfig { max_epochs: 4, patience_epochs: 2, ..paper.fine_tune },
            ..paper
        }
    }

    /// Selects every run (and stops it early) on the rollout NLL of `scenarios_per_site`
    /// validation scenarios per site at [`SELECTION_HORIZON_STEPS`] instead
    /// ([`CPU_SELECTION_SCENARIOS`] for the `cpu` budget, [`PAPER_SELECTION_SCENARIOS`] for the
    /// paper's). Before the rollout derived its heading from the chord
    /// ([`crate::model::RolloutConfig::kinematics_chord_steps`]) this countered 10-s drift; with
    /// it, this criterion keeps the blurrier early epochs.
    pub fn select_on_rollout(&mut self, scenarios_per_site: usize) {
        let selection = Selection::rollout(SELECTION_HORIZON_STEPS, scenarios_per_site);
        self.pretrain.selection = selection;
        self.fine_tune.selection = selection;
    }
}

/// The horizon of rollout selection: the longest evaluated one (10 s).
pub const SELECTION_HORIZON_STEPS: usize = 100;

/// Validation scenarios per site of rollout selection on the `cpu` budget (a 10-s rollout of
/// 32 scenarios × 6 samples takes about 7 s on one of two busy cores).
pub const CPU_SELECTION_SCENARIOS: usize = 32;

/// Validation scenarios per site of rollout selection on the paper's budget.
pub const PAPER_SELECTION_SCENARIOS: usize = 1_000;

/// The shares of a sweep mixture: `target_share` at the target, the rest evenly elsewhere.
pub fn sweep_shares(sites: &[String], target: &str, target_share: f64) -> BTreeMap<String, f64> {
    let others = sites.iter().filter(|s| s.as_str() != target).count().max(1) as f64;
    sites
        .iter()
        .map(|s| (s.clone(), if s == target { target_share } else { (1.0 - target_share) / others }))
        .filter(|(_, share)| *share > 0.0)
        .collect()
}

/// Sites beyond the protocol's own that join it: randomized intersections whose training
/// windows Pooled also learns from, and held-out ones that no pre-training run sees, each
/// fine-tuned from Pooled on its fine-tune windows (for them Pooled is the zero-shot model).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ExtraSites {
    /// Sites whose training windows join Pooled's (and its validation).
    pub pooled_only: Vec<String>,
    /// Sites no pre-training run sees.
    pub held_out: Vec<String>,
}

/// The whole protocol over `sites`, in an order where every run's initialisation precedes it:
/// Local per site, Pooled (over `sites` and `extra.pooled_only`), Zero-Shot per site,
/// Fine-Tuned and Scratch per site, then the sweep mixtures (the 100 % mixture is Local at the
/// sweep site and is not repeated), then a Fine-Tuned run from Pooled per held-out site.
pub fn protocol(sites: &[String], extra: &ExtraSites, budget: &Budget) -> anyhow::Result<Vec<RunSpec>> {
    let w = budget.windows_per_site;
    let only = |site: &str, n: usize| BTreeMap::from([(site.to_string(), n)]);
    let mut runs = Vec::new();
    for s in sites {
        runs.push(RunSpec {
            name: format!("local-{s}"),
            regime: Regime::Local,
            target_site: Some(s.clone()),
            train_counts: only(s, w),
            validation_sites: vec![s.clone()],
            init_from: None,
            train: budget.pretrain.clone(),
        });
    }
    let pooled_sites: Vec<String> = sites.iter().chain(&extra.pooled_only).cloned().collect();
    runs.push(RunSpec {
        name: "pooled".into(),
        regime: Regime::Pooled,
        target_site: None,
        train_counts: pooled_sites.iter().map(|s| (s.clone(), w)).collect(),
        validation_sites: pooled_sites,
        init_from: None,
        train: budget.pretrain.clone(),
    });
    for s in sites {
        runs.push(RunSpec {
            name: format!("zero_shot-{s}"),
            regime: Regime::ZeroShot,
            target_site: Some(s.clone()),
            train_counts: sites.iter().filter(|o| *o != s).map(|o| (o.clone(), w)).collect(),
            validation_sites: vec![s.clone()],
            init_from: None,
            train: budget.pretrain.clone(),
        });
    }
    for s in sites {
        for (regime, init_from, train) in [
            (Regime::FineTuned, Some(format!("zero_shot-{s}")), budget.fine_tune.clone()),
            (Regime::Scratch, None, budget.pretrain.clone()),
        ] {
            runs.push(RunSpec {
                name: format!("{}-{s}", regime.as_str()),
                regime,
                target_site: Some(s.clone()),
                train_counts: only(s, budget.fine_tune_windows),
                validation_sites: vec![s.clone()],
                init_from,
                train,
            });
        }
    }
    if sites.contains(&budget.sweep_site) {
        for &share in &budget.sweep_target_shares {
            if share >= 1.0 {
                continue;
            }
            let mixture = crate::data::windows::Mixture { budget: w, shares: sweep_shares(sites, &budget.sweep_site, share) };
            runs.push(RunSpec {
                name: format!("mixture-{}-{:.0}", budget.sweep_site, share * 100.0),
                regime: Regime::Mixture,
                target_site: Some(budget.sweep_site.clone()),
                train_counts: mixture.counts()?,
                validation_sites: vec![budget.sweep_site.clone()],
                init_from: None,
                train: budget.pretrain.clone(),
            });
        }
    }
    for s in &extra.held_out {
        runs.push(RunSpec {
            name: format!("fine_tuned-{s}"),
            regime: Regime::FineTuned,
            target_site: Some(s.clone()),
            train_counts: only(s, budget.fine_tune_windows),
            validation_sites: vec![s.clone()],
            init_from: Some("pooled".into()),
            train: budget.fine_tune.clone(),
        });
    }
    Ok(runs)
}

/// Tokenized training and validation windows of one site.
pub struct SiteWindows {
    /// The site.
    pub site_id: String,
    /// Training windows in pool order (draws are prefixes).
    pub train: Vec<TokenWindow>,
    /// Validation windows in pool order.
    pub validation: Vec<TokenWindow>,
    /// Whether the windows' futures follow the site's clean track ([`super::clean_future`]).
    pub clean_future: bool,
}

/// Every site's windows.
pub struct Corpus {
    /// One entry per site.
    pub sites: Vec<SiteWindows>,
}

impl Corpus {
    /// Tokenizes, for each of `sites`, the first `train_windows` training windows (none when the
    /// site is not among `train_sites`) and the first `validation_windows` validation windows of
    /// its balanced pools under `seed`. A site with clean tracks in `clean_futures` (by site id)
    /// has the targets after each window's history on its clean track
    /// ([`super::clean_future`]), the history as observed.
    pub fn draw(
        sites: &[crate::dataset::SiteData],
        train_sites: &[String],
        train_windows: usize,
        validation_windows: usize,
        seed: u64,
        clean_futures: &BTreeMap<String, Vec<crate::data::Track>>,
    ) -> anyhow::Result<Corpus> {
        use crate::data::partition::Split;
        use crate::data::windows::TRAIN_FUTURE_STEPS;
        use crate::dataset::draw_tokenized;
        use anyhow::Context;
        use rayon::prelude::*;
        let draw = |s: &crate::dataset::SiteData, split: Split, n: usize| -> anyhow::Result<Vec<TokenWindow>> {
            let recorded = s.harmonizer(split);
            let windows = draw_tokenized(&recorded, &s.pool(split, TRAIN_FUTURE_STEPS, seed), n, TRAIN_FUTURE_STEPS);
            let Some(clean_tracks) = clean_futures.get(&s.site_id) else { return Ok(windows) };
            let clean: BTreeMap<&str, &crate::data::Track> = clean_tracks.iter().map(|t| (t.id.as_str(), t)).collect();
            let rollout = crate::model::RolloutConfig { speed_scale_mps: s.harmonize.speed_scale_mps, ..Default::default() };
            let tracks = &s.recording(split).tracks;
            windows
                .par_iter()
                .map(|w| {
                    let track = &tracks[w.window.track as usize];
                    let clean = clean.get(track.id.as_str()).with_context(|| format!("{}: no clean track for {}", s.site_id, track.id))?;
                    super::clean_future::with_clean_future(w, &recorded, track, clean, &rollout, crate::data::DT_S)
                })
                .collect()
        };
        let sites = sites
            .iter()
            .map(|s| {
                Ok(SiteWindows {
                    site_id: s.site_id.clone(),
                    train: if train_sites.contains(&s.site_id) { draw(s, Split::Train, train_windows)? } else { Vec::new() },
                    validation: draw(s, Split::Validation, validation_windows)?,
                    clean_future: clean_futures.contains_key(&s.site_id),
                })
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Corpus { sites })
    }

    fn site(&self, id: &str) -> anyhow::Result<&SiteWindows> {
        self.sites.iter().find(|s| s.site_id == id).ok_or_else(|| anyhow::anyhow!("no windows for site {id}"))
    }

    /// The training windows of `spec`: each site's prefix.
    pub fn train_windows(&self, spec: &RunSpec) -> anyhow::Result<Vec<&TokenWindow>> {
        let mut out = Vec::new();
        for (site, &n) in &spec.train_counts {
            let s = self.site(site)?;
            if s.train.len() < n {
                anyhow::bail!("{}: {n} training windows of {site} requested, {} tokenized", spec.name, s.train.len());
            }
            out.extend(s.train[..n].iter());
        }
        Ok(out)
    }

    /// The validation windows of `spec`: every validation site's windows (balanced: equal
    /// counts per site).
    pub fn validation_windows(&self, spec: &RunSpec) -> anyhow::Result<Vec<&TokenWindow>> {
        let sites = spec.validation_sites.iter().map(|s| self.site(s)).collect::<anyhow::Result<Vec<_>>>()?;
        let n = sites.iter().map(|s| s.validation.len()).min().unwrap_or(0);
        Ok(sites.iter().flat_map(|s| s.validation[..n].iter()).collect())
    }
}

/// What one executed run left behind.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunResult {
    /// The specification.
    pub spec: RunSpec,
    /// Checkpoint base path (without extension).
    pub checkpoint: PathBuf,
    /// The optimisation record.
    pub outcome: FitOutcome,
    /// Wall time, seconds.
    pub seconds: f64,
}

/// The `extra` metadata of a checkpoint selected by `outcome` of run `spec`, as the registry
/// reads it (regime, target and source sites, window counts, validation sites, initialisation,
/// selection and optimisation).
pub fn run_metadata(spec: &RunSpec, outcome: &FitOutcome) -> serde_json::Value {
    serde_json::json!({
        "regime": spec.regime.as_str(),
        "target_site": spec.target_site,
        "source_sites": spec.train_counts.keys().collect::<Vec<_>>(),
        "window_counts": spec.train_counts,
        "validation_sites": spec.validation_sites,
        "init_from": spec.init_from,
        "val_nll": outcome.best_val_nll,
        "selection": outcome.selection,
        "selection_value": outcome.best_selection(),
        "val_rollout": outcome.best_rollout(),
        "best_epoch": outcome.best_epoch,
        "epochs": outcome.history.len(),
        "train": spec.train,
    })
}

/// Executes `spec` on `corpus`, initialised from the checkpoint `init` when given (else fresh
/// weights of `model_cfg` seeded by the run's seed), and writes the selected weights as the
/// checkpoint `out_dir/<name>` with the run's metadata. The run's resumable state lives in
/// `out_dir/runs/<name>/`. A rollout selection draws its validation scenarios from the
/// validation sites among `sites`.
#[allow(clippy::too_many_arguments)]
pub fn execute(
    spec: &RunSpec,
    corpus: &Corpus,
    sites: &[SiteData],
    preset: &str,
    model_cfg: &ModelConfig,
    init: Option<&Path>,
    out_dir: &Path,
    resume: bool,
    observer: &mut dyn FnMut(&Progress) -> bool,
) -> anyhow::Result<RunResult> {
    let started = std::time::Instant::now();
    let (model, varmap, cfg, preset) = match init {
        Some(base) => {
            let (m, v, meta) = load_checkpoint(base, DType::F32, &Device::Cpu)?;
            (m, v, meta.config.clone(), meta.preset)
        }
        None => {
            let (m, v) = PhaseShift::init(model_cfg, spec.train.seed, DType::F32, &Device::Cpu)?;
            (m, v, model_cfg.clone(), preset.to_string())
        }
    };
    let train = corpus.train_windows(spec)?;
    let validation = corpus.validation_windows(spec)?;
    let run_dir = out_dir.join("runs").join(&spec.name);
    tracing::info!(run = %spec.name, train = train.len(), validation = validation.len(), "training");
    let validation_sites = spec
        .validation_sites
        .iter()
        .map(|id| sites.iter().find(|s| &s.site_id == id).ok_or_else(|| anyhow::anyhow!("{}: no site data for {id}", spec.name)))
        .collect::<anyhow::Result<Vec<_>>>();
    let rollout = match spec.train.selection {
        Selection::TeacherForcedNll => None,
        selection => RolloutValidation::for_selection(selection, &validation_sites?, spec.train.seed),
    };
    let outcome = fit_selecting(&model, &varmap, &train, &validation, rollout.as_ref(), &spec.train, Some(&run_dir), resume, observer)?;
    let checkpoint = out_dir.join(&spec.name);
    let mut metadata = run_metadata(spec, &outcome);
    let clean: Vec<&str> =
        corpus.sites.iter().filter(|s| s.clean_future && spec.train_counts.contains_key(&s.site_id)).map(|s| s.site_id.as_str()).collect();
    metadata["clean_future_sites"] = serde_json::json!(clean);
    let meta = CheckpointMeta::new(&preset, &cfg, metadata);
    save_checkpoint(&checkpoint, &varmap, &meta)?;
    Ok(RunResult { spec: spec.clone(), checkpoint, outcome, seconds: started.elapsed().as_secs_f64() })
}
