//! Evaluation (paper §"Evaluation"): minADE and minFDE over N sampled rollouts, the test NLL of
//! the ground-truth displacements with the sampled state fed back, and beyond the paper top-1 and
//! expected ADE, the calibration of the predicted one-step distribution (coverage of its 50 % and
//! 90 % highest-density regions) and bootstrap 95 % intervals over scenarios.
//!
//! Scenarios are test windows with a valid history and future at the horizon, drawn as a prefix
//! of the site's balanced test pool under a fixed seed, so every method sees the same ones. Each
//! horizon is a separate rollout.
//!
//! Where the site keeps clean tracks beside its recording (a benchmark site's
//! `truth_tracks.parquet`), [`ScenarioSet::attach_clean_truth`] makes every scenario also scored
//! against the ego's clean future, with the noise floor (the recorded future's ADE against the
//! clean one) beside it: [`CleanErrors`], [`CleanMetrics`].

use std::collections::BTreeMap;

use candle_core::{DType, Device};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::baselines::Scene;
use crate::baselines::sampled::{self, PhysicsModel};
use crate::data::Track;
use crate::data::partition::Split;
use crate::dataset::{SiteData, TokenWindow, draw_tokenized};
use crate::harmonize::Pose;
use crate::model::batch::displacement;
use crate::model::{Batch, PhaseShift, RolloutConfig, Scenario, rollout};

/// Rollout samples per scenario (the paper's N).
pub const SAMPLES: usize = 6;

/// One scenario's outcome under one method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScenarioResult {
    /// Average displacement error of each sample, metres.
    pub ade_m: Vec<f64>,
    /// Final displacement error of each sample, metres.
    pub fde_m: Vec<f64>,
    /// Log-likelihood of each sample's own trajectory under the model (None for deterministic
    /// baselines).
    pub sample_log_lik: Option<Vec<f64>>,
    /// Mean NLL of the ground-truth displacements with each sample's state fed back, over
    /// samples and steps (None for deterministic baselines).
    pub nll: Option<f64>,
    /// The same samples against the clean future, where the site has clean tracks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clean: Option<CleanErrors>,
}

/// One scenario's errors against the ego's clean future (the simulator's positions of the
/// point the sensor reports, at the recorded future's times).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CleanErrors {
    /// Average displacement error of each sample against the clean future, metres.
    pub ade_m: Vec<f64>,
    /// Final displacement error of each sample against the clean future, metres.
    pub fde_m: Vec<f64>,
    /// The recorded future's average distance from the clean one over the same steps, metres:
    /// the noise floor, what a perfect forecast of the clean motion scores on recorded truth.
    pub noise_floor_ade_m: f64,
}

/// ADE and FDE, metres, of each trajectory against `truth` (positions, metres), over the
/// steps both have.
fn displacement_errors(trajectories: &[Vec<Pose>], truth: &[[f64; 2]]) -> (Vec<f64>, Vec<f64>) {
    let (mut ade_m, mut fde_m) = (Vec::new(), Vec::new());
    for t in trajectories {
        let errors: Vec<f64> = t.iter().zip(truth).map(|(p, g)| (p.x_m - g[0]).hypot(p.y_m - g[1])).collect();
        ade_m.push(errors.iter().sum::<f64>() / errors.len().max(1) as f64);
        fde_m.push(errors.last().copied().unwrap_or(f64::NAN));
    }
    (ade_m, fde_m)
}

impl ScenarioResult {
    /// Errors of `trajectories` (each `horizon` poses, at most `truth.len()`) against the
    /// ground truth.
    pub fn from_trajectories(trajectories: &[Vec<Pose>], truth: &[Pose]) -> Self {
        let truth: Vec<[f64; 2]> = truth.iter().map(|g| [g.x_m, g.y_m]).collect();
        let (ade_m, fde_m) = displacement_errors(trajectories, &truth);
        ScenarioResult { ade_m, fde_m, sample_log_lik: None, nll: None, clean: None }
    }

    /// `results` scored against the clean future, where every one of them (at least one) has
    /// it; `None` otherwise.
    pub fn all_against_clean(results: &[ScenarioResult]) -> Option<Vec<ScenarioResult>> {
        results.iter().map(ScenarioResult::against_clean).collect::<Option<Vec<_>>>().filter(|c| !c.is_empty())
    }

    /// The same samples scored against the clean future, where the scenario has one.
    pub fn against_clean(&self) -> Option<ScenarioResult> {
        let c = self.clean.as_ref()?;
        Some(ScenarioResult {
            ade_m: c.ade_m.clone(),
            fde_m: c.fde_m.clone(),
            sample_log_lik: self.sample_log_lik.clone(),
            nll: None,
            clean: None,
        })
    }

    /// The smallest ADE over the samples, metres.
    pub fn min_ade(&self) -> f64 {
        self.ade_m.iter().copied().fold(f64::INFINITY, f64::min)
    }

    /// The smallest FDE over the samples, metres.
    pub fn min_fde(&self) -> f64 {
        self.fde_m.iter().copied().fold(f64::INFINITY, f64::min)
    }

    /// ADE and FDE of the most likely sample (the first, when there are no likelihoods).
    fn top1(&self) -> (f64, f64) {
        let best = match &self.sample_log_lik {
            Some(ll) => ll.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, _)| i).unwrap_or(0),
            None => 0,
        };
        (self.ade_m[best], self.fde_m[best])
    }
}

/// A bootstrap 95 % interval of a mean.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// 2.5th percentile.
    pub lo: f64,
    /// 97.5th percentile.
    pub hi: f64,
}

/// Percentile bootstrap (1,000 resamples, seeded) of the mean of `values`.
pub fn bootstrap_mean(values: &[f64], seed: u64) -> Interval {
    if values.is_empty() {
        return Interval { lo: f64::NAN, hi: f64::NAN };
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = values.len();
    let mut means: Vec<f64> = (0..1000).map(|_| (0..n).map(|_| values[rng.random_range(0..n)]).sum::<f64>() / n as f64).collect();
    means.sort_by(f64::total_cmp);
    Interval { lo: means[24], hi: means[974] }
}

/// The metrics of one (site, method, horizon) cell.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CellMetrics {
    /// Scenarios evaluated.
    pub scenarios: usize,
    /// Mean over scenarios of the best sample's ADE, metres.
    pub min_ade: f64,
    /// Mean over scenarios of the best sample's FDE, metres.
    pub min_fde: f64,
    /// ADE of the most likely sample, metres.
    pub top1_ade: f64,
    /// FDE of the most likely sample, metres.
    pub top1_fde: f64,
    /// Mean ADE over all samples, metres.
    pub expected_ade: f64,
    /// Test NLL, nats (learned models only).
    pub nll: Option<f64>,
    /// Bootstrap interval of `min_ade`.
    pub min_ade_ci: Interval,
    /// Bootstrap interval of `min_fde`.
    pub min_fde_ci: Interval,
    /// Share of ground-truth next displacements inside the predicted 50 % region.
    pub coverage_50: Option<f64>,
    /// … inside the 90 % region.
    pub coverage_90: Option<f64>,
    /// The cell against clean truth, where every scenario has it; absent otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clean: Option<CleanMetrics>,
}

/// A cell scored against the clean future, with the noise floor beside it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CleanMetrics {
    /// Mean over scenarios of the best sample's ADE against the clean future, metres.
    pub min_ade: f64,
    /// Mean over scenarios of the best sample's FDE against the clean future, metres.
    pub min_fde: f64,
    /// Mean over scenarios of the recorded future's ADE against the clean one, metres.
    pub noise_floor_ade_m: f64,
}

impl CleanMetrics {
    /// The clean-truth means of `results`; `None` unless every one of them (at least one) has
    /// clean errors.
    pub fn of(results: &[ScenarioResult]) -> Option<CleanMetrics> {
        let clean: Option<Vec<&CleanErrors>> = results.iter().map(|r| r.clean.as_ref()).collect();
        let clean = clean.filter(|c| !c.is_empty())?;
        let n = clean.len() as f64;
        let mean = |f: &dyn Fn(&CleanErrors) -> f64| clean.iter().map(|c| f(c)).sum::<f64>() / n;
        let min = |v: &[f64]| v.iter().copied().fold(f64::INFINITY, f64::min);
        Some(CleanMetrics {
            min_ade: mean(&|c| min(&c.ade_m)),
            min_fde: mean(&|c| min(&c.fde_m)),
            noise_floor_ade_m: mean(&|c| c.noise_floor_ade_m),
        })
    }
}

/// Aggregates scenario results (with `coverage` when measured) into a cell.
pub fn summarize(results: &[ScenarioResult], coverage: Option<(f64, f64)>, seed: u64) -> CellMetrics {
    let n = results.len().max(1) as f64;
    let mean = |f: &dyn Fn(&ScenarioResult) -> f64| results.iter().map(f).sum::<f64>() / n;
    let min_ades: Vec<f64> = results.iter().map(ScenarioResult::min_ade).collect();
    let min_fdes: Vec<f64> = results.iter().map(ScenarioResult::min_fde).collect();
    let nlls: Option<Vec<f64>> = results.iter().map(|r| r.nll).collect();
    CellMetrics {
        scenarios: results.len(),
        min_ade: min_ades.iter().sum::<f64>() / n,
        min_fde: min_fdes.iter().sum::<f64>() / n,
        top1_ade: mean(&|r| r.top1().0),
        top1_fde: mean(&|r| r.top1().1),
        expected_ade: mean(&|r| r.ade_m.iter().sum::<f64>() / r.ade_m.len().max(1) as f64),
        nll: nlls.filter(|v| !v.is_empty()).map(|v| v.iter().sum::<f64>() / v.len() as f64),
        min_ade_ci: bootstrap_mean(&min_ades, seed),
        min_fde_ci: bootstrap_mean(&min_fdes, seed ^ 1),
        coverage_50: coverage.map(|c| c.0),
        coverage_90: coverage.map(|c| c.1),
        clean: CleanMetrics::of(results),
    }
}

/// A site's fixed scenarios of one split at one horizon: the first `count` windows of the split
/// (balanced order under the seed) that tokenize throughout and give a baseline [`Scene`] from
/// their history, so that every method, learned or not, is scored on the same scenarios. The
/// test split scores the report; the validation split gives routing its evidence.
pub struct ScenarioSet<'a> {
    /// The site.
    pub site: &'a SiteData,
    /// The split the scenarios and their replayed context come from.
    pub split: Split,
    /// Generated steps.
    pub horizon_steps: usize,
    /// Windows of history + `horizon_steps` future, tokenized throughout.
    pub windows: Vec<TokenWindow>,
    /// The baselines' view of each window: the scene a served request with its history builds
    /// ([`Scene::from_past`]), so CV, IDM and the physics candidates read no movement from the
    /// ego's future.
    pub scenes: Vec<Scene>,
    /// Each scenario's clean future positions (metres, one per future step), once
    /// [`ScenarioSet::attach_clean_truth`] has found them.
    pub clean_futures: Option<Vec<Vec<[f64; 2]>>>,
}

impl<'a> ScenarioSet<'a> {
    /// Draws the set of `count` scenarios of `site`'s `split` at `horizon_steps` under `seed`:
    /// the first windows of the pool that tokenize throughout and whose history builds a scene,
    /// so which windows are scored depends on nothing after their anchor but the future's
    /// presence.
    pub fn draw(site: &'a SiteData, split: Split, horizon_steps: usize, count: usize, seed: u64) -> Self {
        let pool = site.pool(split, horizon_steps, seed);
        let harmonizer = site.harmonizer(split);
        let recording = site.recording(split);
        let (mut windows, mut scenes) = (Vec::with_capacity(count), Vec::with_capacity(count));
        let mut asked = count;
        while windows.len() < count {
            let drawn = draw_tokenized(&harmonizer, &pool, asked, horizon_steps);
            let exhausted = drawn.len() < asked;
            windows.clear();
            scenes.clear();
            for w in drawn {
                let (track, anchor) = (w.window.track as usize, w.window.anchor as usize);
                if let Ok(scene) = Scene::from_past(recording, &site.geometry, &harmonizer, track, anchor) {
                    windows.push(w);
                    scenes.push(scene);
                }
            }
            if exhausted {
                break;
            }
            asked *= 2;
        }
        windows.truncate(count);
        scenes.truncate(count);
        ScenarioSet { site, split, horizon_steps, windows, scenes, clean_futures: None }
    }

    /// Makes every scenario also scored against its ego's clean future, from `clean` (the
    /// site's clean tracks: one per recorded track, under the same id, on the recorded
    /// samples' 10-Hz steps; the splits keep track ids). An error names the recorded track of
    /// the first scenario whose clean future is missing.
    pub fn attach_clean_truth(&mut self, clean: &[Track]) -> anyhow::Result<()> {
        let by_id: BTreeMap<&str, &Track> = clean.iter().map(|t| (t.id.as_str(), t)).collect();
        let recording = self.site.recording(self.split);
        let mut futures = Vec::with_capacity(self.windows.len());
        for w in &self.windows {
            let track = &recording.tracks[w.window.track as usize];
            let clean = by_id.get(track.id.as_str()).ok_or_else(|| anyhow::anyhow!("no clean track for recorded track {}", track.id))?;
            let anchor = w.window.anchor as usize;
            let future = track.samples[anchor + 1..=anchor + self.horizon_steps]
                .iter()
                .map(|s| match clean.sample_at_step(s.step()) {
                    Some(c) => Ok([c.x_m, c.y_m]),
                    None => anyhow::bail!("clean track {} has no sample at {} s", track.id, s.t_s),
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            futures.push(future);
        }
        self.clean_futures = Some(futures);
        Ok(())
    }

    /// Scores `trajectories` of scenario `i` against its recorded future and, where attached,
    /// its clean one.
    pub fn score(&self, i: usize, trajectories: &[Vec<Pose>]) -> ScenarioResult {
        let truth = self.truth(i);
        let mut result = ScenarioResult::from_trajectories(trajectories, truth);
        result.clean = self.clean_futures.as_ref().map(|futures| {
            let clean = &futures[i];
            let (ade_m, fde_m) = displacement_errors(trajectories, clean);
            let floor: f64 = truth.iter().zip(clean).map(|(g, c)| (g.x_m - c[0]).hypot(g.y_m - c[1])).sum();
            CleanErrors { ade_m, fde_m, noise_floor_ade_m: floor / clean.len().max(1) as f64 }
        });
        result
    }

    /// Ground-truth future poses of scenario `i`.
    pub fn truth(&self, i: usize) -> &[Pose] {
        &self.windows[i].poses[crate::data::windows::HISTORY_STEPS..]
    }

    /// [`ScenarioSet::true_displacement_m`] of every scenario, in order.
    pub fn true_displacements_m(&self) -> Vec<f64> {
        (0..self.windows.len()).map(|i| self.true_displacement_m(i)).collect()
    }

    /// How far scenario `i`'s ego truly went over the horizon: metres from its last observed
    /// position to its final one.
    pub fn true_displacement_m(&self, i: usize) -> f64 {
        let (from, to) = (self.windows[i].poses[crate::data::windows::HISTORY_STEPS - 1], self.truth(i).last());
        to.map_or(0.0, |to| (to.x_m - from.x_m).hypot(to.y_m - from.y_m))
    }
}

/// Upper edges, metres, of the default classes [`by_displacement_at`] sorts scenarios into by
/// how far the ego truly went over the horizon: below 5 m it stayed (in a queue, say), 5–40 m it started
/// or stopped, beyond 40 m it went through; the last class is open.
pub const DISPLACEMENT_CLASS_EDGES_M: [f64; 2] = [5.0, 40.0];

/// One class of [`by_displacement_at`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DisplacementClass {
    /// Lower edge, metres.
    pub from_m: f64,
    /// Upper edge, metres; `None` for the open last class.
    pub to_m: Option<f64>,
    /// Scenarios in the class.
    pub scenarios: usize,
    /// Mean minADE over the class, metres.
    pub min_ade: f64,
    /// Mean minFDE over the class, metres.
    pub min_fde: f64,
    /// The class's part of the whole set's minADE (its summed minADE over the set's): where the
    /// error comes from.
    pub share_of_min_ade: f64,
}

/// The results split by each scenario's true displacement (`displacements_m[i]` for
/// `results[i]`) at the classes' upper edges `edges_m` (increasing; the last class is open; the
/// default classes are [`DISPLACEMENT_CLASS_EDGES_M`]), every class listed, empty ones with NaN
/// means.
pub fn by_displacement_at(edges_m: &[f64], displacements_m: &[f64], results: &[ScenarioResult]) -> Vec<DisplacementClass> {
    let total: f64 = results.iter().map(ScenarioResult::min_ade).sum();
    let edges: Vec<(f64, Option<f64>)> =
        std::iter::once(0.0).chain(edges_m.iter().copied()).zip(edges_m.iter().copied().map(Some).chain([None])).collect();
    edges
        .into_iter()
        .map(|(from_m, to_m)| {
            let members: Vec<&ScenarioResult> = displacements_m
                .iter()
                .zip(results)
                .filter(|(d, _)| **d >= from_m && to_m.is_none_or(|to| **d < to))
                .map(|(_, r)| r)
                .collect();
            let n = members.len() as f64;
            let ade_sum: f64 = members.iter().map(|r| r.min_ade()).sum();
            DisplacementClass {
                from_m,
                to_m,
                scenarios: members.len(),
                min_ade: ade_sum / n,
                min_fde: members.iter().map(|r| r.min_fde()).sum::<f64>() / n,
                share_of_min_ade: ade_sum / total,
            }
        })
        .collect()
}

/// A deterministic baseline on every scenario: one trajectory each.
pub fn evaluate_baseline(set: &ScenarioSet<'_>, predict: impl Fn(&Scene, usize) -> Vec<Pose>) -> Vec<ScenarioResult> {
    set.scenes.iter().enumerate().map(|(i, scene)| set.score(i, &[predict(scene, set.horizon_steps)])).collect()
}

/// Rolls `model` out `samples` times on every scenario, `chunk` scenarios per batched rollout,
/// with the context replayed from the set's split of the recording; seeded per chunk.
pub fn evaluate_model(
    model: &PhaseShift,
    set: &ScenarioSet<'_>,
    samples: usize,
    seed: u64,
    chunk: usize,
) -> candle_core::Result<Vec<ScenarioResult>> {
    let harmonizer = set.site.harmonizer(set.split);
    let recording = set.site.recording(set.split);
    let mut out = Vec::with_capacity(set.windows.len());
    let chunk = chunk.max(1);
    for (ci, windows) in set.windows.chunks(chunk).enumerate() {
        let scenarios: Vec<Scenario> = windows
            .iter()
            .map(|w| {
                let (tokens, poses) = w.history();
                let anchor = &recording.tracks[w.window.track as usize].samples[w.window.anchor as usize];
                Scenario { tokens, poses, step: anchor.step() }
            })
            .collect();
        let tracks: Vec<usize> = windows.iter().map(|w| w.window.track as usize).collect();
        let cfg = RolloutConfig {
            samples,
            horizon: set.horizon_steps,
            seed: seed ^ (ci as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
            record_mixtures: true,
            ..RolloutConfig::default()
        };
        let source = |si: usize, pose: Pose, step: i64, out: &mut crate::harmonize::SceneTokens| {
            harmonizer.tokens_at_pose(pose, step, Some(tracks[si]), out)
        };
        let rolled = rollout(model, &scenarios, &cfg, &source)?;
        for (si, w) in windows.iter().enumerate() {
            let truth = &w.poses[crate::data::windows::HISTORY_STEPS..];
            let last_observed = w.poses[crate::data::windows::HISTORY_STEPS - 1];
            let trajectories = &rolled.trajectories[si];
            let mut result = set.score(ci * chunk + si, trajectories);
            let (mut nll_sum, mut lik) = (0.0, vec![0.0; samples]);
            for (k, mixture) in rolled.mixtures.iter().enumerate() {
                let gt_prev = if k == 0 { last_observed } else { truth[k - 1] };
                let gt = displacement(&gt_prev, &truth[k]);
                for (s, ll) in lik.iter_mut().enumerate() {
                    let row = si * samples + s;
                    let prev = if k == 0 { last_observed } else { trajectories[s][k - 1] };
                    let own = displacement(&prev, &trajectories[s][k]);
                    *ll += mixture.log_prob(row, [own[0] as f64, own[1] as f64]);
                    nll_sum -= mixture.log_prob(row, [gt[0] as f64, gt[1] as f64]);
                }
            }
            result.nll = Some(nll_sum / (samples * rolled.mixtures.len()).max(1) as f64);
            result.sample_log_lik = Some(lik);
            out.push(result);
        }
    }
    Ok(out)
}

/// The evidence routing reads for `model`: the paper's metrics on `set`, scenarios of a site's
/// *validation* split (minADE/minFDE over [`SAMPLES`] rollouts, the rollout NLL, top-1 and
/// expected ADE), keyed `nll`, `min_ade_m`, `min_fde_m`, `top1_ade_m`, `top1_fde_m`,
/// `expected_ade_m`, with the scenario count; `None` when the set is empty. The service's
/// `evaluate` and `fine_tune` jobs and the experiment's shipped checkpoints score the same way;
/// callers draw each (site, horizon) set once and score every candidate on it.
pub fn validation_metrics(
    model: &PhaseShift,
    set: &ScenarioSet<'_>,
    seed: u64,
) -> candle_core::Result<Option<(BTreeMap<String, f64>, usize)>> {
    if set.windows.is_empty() {
        return Ok(None);
    }
    Ok(Some(routing_metrics(&evaluate_model(model, set, SAMPLES, seed, VALIDATION_CHUNK)?, seed)))
}

/// [`validation_metrics`] of a sampled physics baseline ([`sampled`]): the same scenarios, on
/// the scenes serving builds ([`ScenarioSet::scenes`]), [`SAMPLES`] samples each, the same
/// metric keys, its NLL under the stated noise model.
pub fn physics_validation_metrics(model: PhysicsModel<'_>, set: &ScenarioSet<'_>, seed: u64) -> Option<(BTreeMap<String, f64>, usize)> {
    (!set.windows.is_empty()).then(|| routing_metrics(&evaluate_physics(set, model, SAMPLES, seed), seed))
}

/// The metrics routing reads of scored scenarios, with their count.
fn routing_metrics(results: &[ScenarioResult], seed: u64) -> (BTreeMap<String, f64>, usize) {
    let cell = summarize(results, None, seed);
    let mut metrics = BTreeMap::from([
        ("min_ade_m".to_string(), cell.min_ade),
        ("min_fde_m".to_string(), cell.min_fde),
        ("top1_ade_m".to_string(), cell.top1_ade),
        ("top1_fde_m".to_string(), cell.top1_fde),
        ("expected_ade_m".to_string(), cell.expected_ade),
    ]);
    if let Some(nll) = cell.nll {
        metrics.insert("nll".into(), nll);
    }
    (metrics, cell.scenarios)
}

/// Samples a physics baseline `samples` times on every scenario of `set` (seeded per scenario),
/// from its scene, with each sample's log-likelihood and the NLL of the ground truth under the
/// sampler's step densities (see [`sampled`]): the learned model's definitions.
pub fn evaluate_physics(set: &ScenarioSet<'_>, model: PhysicsModel<'_>, samples: usize, seed: u64) -> Vec<ScenarioResult> {
    set.scenes
        .iter()
        .enumerate()
        .map(|(i, scene)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
            let rollout = sampled::sample(scene, model, set.horizon_steps, samples, &mut rng);
            let truth = set.truth(i);
            let mut result = set.score(i, &rollout.trajectories);
            result.nll = Some(rollout.nll(&set.windows[i].poses[crate::data::windows::HISTORY_STEPS - 1], truth));
            result.sample_log_lik = Some(rollout.log_likelihood);
            result
        })
        .collect()
}

/// The rollout seed of `site`'s scenarios at `horizon_steps` under the global `seed`: the
/// experiment's test and validation scoring and the rollout selection criterion all sample with it.
pub fn rollout_seed(seed: u64, site: &str, horizon_steps: usize) -> u64 {
    seed ^ crate::data::windows::site_hash(site) ^ horizon_steps as u64
}

/// The metric of a checkpoint's validation metrics that counts the validation windows (scenarios)
/// behind the others; the registry stores it as an evaluation's `windows`, not as a metric.
pub const SCENARIOS_METRIC: &str = "scenarios";

/// Scenarios per batched rollout of [`validation_metrics`].
pub const VALIDATION_CHUNK: usize = 16;

/// Coverage of the model's one-step predicted distribution on teacher-forced `windows`: for each
/// query, the share of `draws` mixture samples denser than the ground truth is its
/// highest-density level; returns the shares of levels below 0.5 and 0.9 (a calibrated model
/// gives 0.5 and 0.9).
pub fn coverage(model: &PhaseShift, windows: &[TokenWindow], draws: usize, seed: u64) -> candle_core::Result<(f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut inside50, mut inside90, mut total) = (0usize, 0usize, 0usize);
    for chunk in windows.chunks(64) {
        let views: Vec<_> = chunk.iter().map(TokenWindow::view).collect();
        let batch = Batch::new(&views, &model.config, DType::F32, &Device::Cpu)?;
        let mixture = model.forward(&batch, &mut crate::model::Mode::Infer)?.to_host()?;
        let targets = batch.targets.to_dtype(DType::F64)?.to_vec2::<f64>()?;
        let mask = batch.target_mask.to_dtype(DType::F64)?.to_vec1::<f64>()?;
        for (row, target) in targets.iter().enumerate() {
            if mask[row] == 0.0 {
                continue;
            }
            let truth = mixture.log_prob(row, [target[0], target[1]]);
            let denser = (0..draws)
                .filter(|_| {
                    let (_, x) = mixture.sample(row, &mut rng);
                    mixture.log_prob(row, x) > truth
                })
                .count();
            let level = denser as f64 / draws as f64;
            inside50 += usize::from(level <= 0.5);
            inside90 += usize::from(level <= 0.9);
            total += 1;
        }
    }
    let t = total.max(1) as f64;
    Ok((inside50 as f64 / t, inside90 as f64 / t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn which_scenarios_are_scored_and_what_a_baseline_predicts_depend_on_no_future_position() {
        use crate::benchmark::fixture::four_leg;
        let fx = four_leg(5, 12.0, 0.3, [120.0, -40.0], (3, 0), 2);
        let site = SiteData::new(&fx.recording, None);
        let horizon_steps = 30;
        let set = ScenarioSet::draw(&site, Split::Test, horizon_steps, 40, 3);
        assert!(set.windows.len() >= 20, "{} scenarios", set.windows.len());
        let recorded = site.recording(Split::Test);
        let mut checked = 0;
        for i in (0..set.windows.len()).step_by(7) {
            // The ego turns off a quarter turn after its anchor instead of driving on.
            let w = set.windows[i].window;
            let track = &recorded.tracks[w.track as usize];
            let anchor = track.samples[w.anchor as usize];
            let mut turned = fx.recording.clone();
            let whole = turned.tracks.iter_mut().find(|t| t.id == track.id).expect("the split keeps ids");
            for s in whole.samples.iter_mut().filter(|s| s.t_s > anchor.t_s + 1e-6) {
                let (dx, dy) = (s.x_m - anchor.x_m, s.y_m - anchor.y_m);
                (s.x_m, s.y_m) = (anchor.x_m - dy, anchor.y_m + dx);
                (s.heading_rad, s.speed_mps) = (None, None);
            }
            let changed = SiteData::new(&turned, Some(site.geometry.clone()));
            let again = ScenarioSet::draw(&changed, Split::Test, horizon_steps, 40, 3);
            let ids = |s: &ScenarioSet<'_>| s.windows.iter().map(|w| (w.window.track, w.window.anchor)).collect::<Vec<_>>();
            assert_eq!(ids(&again), ids(&set), "the same scenarios whatever the ego did after its anchor");
            let predict = |s: &ScenarioSet<'_>| crate::baselines::cv::predict(&s.scenes[i], horizon_steps);
            assert_eq!(predict(&again), predict(&set), "scenario {i}: CV reads only the history");
            assert_ne!(again.truth(i), set.truth(i), "the future did change");
            checked += 1;
        }
        assert!(checked >= 3);
    }

    fn result(ade_m: &[f64], fde_m: &[f64]) -> ScenarioResult {
        ScenarioResult { ade_m: ade_m.to_vec(), fde_m: fde_m.to_vec(), sample_log_lik: None, nll: None, clean: None }
    }

    #[test]
    fn by_displacement_sorts_scenarios_into_their_classes_and_shares_the_error() {
        let results = [result(&[1.0, 0.5], &[2.0, 1.0]), result(&[3.0], &[6.0]), result(&[4.5, 9.0], &[9.0, 8.0])];
        // 4.9 m stayed, exactly 5 m opens the second class, 60 m went through.
        let classes = by_displacement_at(&DISPLACEMENT_CLASS_EDGES_M, &[4.9, 5.0, 60.0], &results);
        assert_eq!(classes.len(), 3);
        assert_eq!((classes[0].from_m, classes[0].to_m, classes[0].scenarios), (0.0, Some(5.0), 1));
        assert_eq!((classes[1].from_m, classes[1].to_m, classes[1].scenarios), (5.0, Some(40.0), 1));
        assert_eq!((classes[2].from_m, classes[2].to_m, classes[2].scenarios), (40.0, None, 1));
        // The best sample per scenario: minADE 0.5, 3, 4.5 (total 8); minFDE 1, 6, 8.
        assert_eq!([classes[0].min_ade, classes[1].min_ade, classes[2].min_ade], [0.5, 3.0, 4.5]);
        assert_eq!([classes[0].min_fde, classes[1].min_fde, classes[2].min_fde], [1.0, 6.0, 8.0]);
        assert_eq!([classes[0].share_of_min_ade, classes[2].share_of_min_ade], [0.0625, 0.5625]);
        // An empty class is listed, with no mean.
        let classes = by_displacement_at(&DISPLACEMENT_CLASS_EDGES_M, &[1.0, 2.0], &results[..2]);
        assert_eq!(classes[2].scenarios, 0);
        assert!(classes[2].min_ade.is_nan() && classes[2].share_of_min_ade == 0.0);
    }
}
