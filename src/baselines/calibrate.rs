//! Per-site Bayesian calibration of the IDM parameters on the training split (the paper's
//! "posterior means of a Bayesian calibration performed per intersection").
//!
//! **Data.** Training windows with [`CalibrationConfig::horizon_steps`] valid future steps are
//! permuted with the site's balanced-sampling seed ([`BalancedPool`], seed
//! [`CalibrationConfig::seed`]) and the first [`CalibrationConfig::windows`] that give a
//! [`Scene`] are kept. Defaults: 120 windows, 3 s simulated (30 steps), observed every 0.5 s
//! (6 observations per window, 720 in all): the spacing limits the serial correlation of the
//! residuals that a per-step likelihood would pretend is independent.
//!
//! **Likelihood.** Each window is simulated with [`idm::rollout_arc`] from its logged anchor
//! state, with the other vehicles and the signal replayed from the log. The residual is the
//! simulated minus the observed position *along the lane* (the observed position projected onto
//! the same movement polyline): the baseline moves only along the lane, so lateral offsets carry
//! no information about (v0, s0, T, a, b). Residuals are independent Gaussian with an unknown
//! noise scale σ that is sampled with the IDM parameters.
//!
//! **Priors** (weakly informative, independent log-normal; median, standard deviation of the
//! log): v0 14 m/s (50 km/h), 0.5 · s0 2 m, 0.5 · T 1.2 s, 0.5 · a 1.5 m/s², 0.5 ·
//! b 2 m/s², 0.5 · σ 1 m, 1.0. See [`PRIORS`].
//!
//! **Sampler.** Adaptive random-walk Metropolis in log-parameter space (six dimensions), four
//! chains, each started from the best of 64 prior draws, 6,000 adaptation iterations in three
//! stages with the outlier-chain reset between stages (see `mcmc`), then 2,000 kept
//! iterations each; chains
//! run in parallel with rayon and each uses its own stream of the seed, so a seed gives the same
//! draws on any number of threads. Reported: posterior mean, sd and 5/50/95 % quantiles of each
//! parameter, per-chain acceptance rates, split R-hat and the multi-chain effective sample
//! size per parameter, and up to [`POSTERIOR_DRAWS_KEPT`] thinned draws for the sampled IDM
//! ([`super::sampled`]). With the earlier 2,000 + 1,000 the chains had not mixed at s8 (split
//! R-hat 1.62) and s22 (2.51); with 6,000 + 2,000 every parameter's R-hat is ≤ 1.02 there
//! (ESS ≥ 210), at 36 s (s8) and 407 s (s22, the densest site) of a loaded 2-core machine.

use serde::{Deserialize, Serialize};

use crate::data::Recording;
use crate::data::windows::{BalancedPool, eligible_windows};
use crate::geometry::SiteGeometry;
use crate::harmonize::map::SceneMap;
use crate::harmonize::{HarmonizeConfig, Harmonizer};

use super::Scene;
use super::idm::{self, IdmParams};
use super::mcmc::{self, SamplerConfig};

/// A log-normal prior: the parameter's median and the standard deviation of its logarithm.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Prior {
    /// Parameter name (the [`IdmParams`] field, or `noise_sd_m`).
    pub name: &'static str,
    /// Median, in the parameter's unit.
    pub median: f64,
    /// Standard deviation of the natural logarithm.
    pub log_sd: f64,
}

/// Dimensions of the sampled vector: the five IDM parameters, then the noise scale σ.
pub const DIM: usize = 6;

/// The priors, in (v0, s0, T, a, b, σ) order.
pub const PRIORS: [Prior; DIM] = [
    Prior { name: "v0_mps", median: 14.0, log_sd: 0.5 },
    Prior { name: "s0_m", median: 2.0, log_sd: 0.5 },
    Prior { name: "t_headway_s", median: 1.2, log_sd: 0.5 },
    Prior { name: "a_mps2", median: 1.5, log_sd: 0.5 },
    Prior { name: "b_mps2", median: 2.0, log_sd: 0.5 },
    Prior { name: "noise_sd_m", median: 1.0, log_sd: 1.0 },
];

/// How to calibrate (see the module documentation for the defaults' rationale).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalibrationConfig {
    /// Seed of the window subsample and of the chains.
    pub seed: u64,
    /// Training windows used.
    pub windows: usize,
    /// Simulated steps per window.
    pub horizon_steps: usize,
    /// Observe every this many steps (the last observation is at `horizon_steps`).
    pub observation_stride_steps: usize,
    /// Independent chains (at least 2, for R-hat).
    pub chains: usize,
    /// Adaptation iterations per chain, discarded.
    pub warmup_iterations: usize,
    /// Kept iterations per chain.
    pub sample_iterations: usize,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig {
            seed: 7,
            windows: 120,
            horizon_steps: 30,
            observation_stride_steps: 5,
            chains: 4,
            warmup_iterations: 6000,
            sample_iterations: 2000,
        }
    }
}

/// Why a calibration could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// A configuration field is out of range.
    #[error("{field}: {message}")]
    Config { field: &'static str, message: String },
    /// The training recording has no window a scene can be built for.
    #[error("site {site_id}: no usable training window ({eligible} eligible with {horizon_steps} future steps)")]
    NoWindows { site_id: String, eligible: usize, horizon_steps: usize },
}

impl CalibrationConfig {
    /// Rejects sizes the sampler or the diagnostics cannot work with, naming the field.
    pub fn validate(&self) -> Result<(), CalibrationError> {
        let at_least = |field: &'static str, value: usize, min: usize| {
            if value < min {
                Err(CalibrationError::Config { field, message: format!("must be at least {min} (got {value})") })
            } else {
                Ok(())
            }
        };
        at_least("windows", self.windows, 1)?;
        at_least("horizon_steps", self.horizon_steps, 1)?;
        at_least("observation_stride_steps", self.observation_stride_steps, 1)?;
        at_least("chains", self.chains, 2)?;
        at_least("warmup_iterations", self.warmup_iterations, 100)?;
        at_least("sample_iterations", self.sample_iterations, 10)?;
        if self.observation_stride_steps > self.horizon_steps {
            return Err(CalibrationError::Config {
                field: "observation_stride_steps",
                message: format!("must not exceed horizon_steps ({} > {})", self.observation_stride_steps, self.horizon_steps),
            });
        }
        Ok(())
    }
}

/// Posterior summary and convergence diagnostics of one parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ParamSummary {
    /// Parameter name.
    pub name: String,
    /// Posterior mean, in the parameter's unit.
    pub mean: f64,
    /// Posterior standard deviation.
    pub sd: f64,
    /// 5 % quantile.
    pub q05: f64,
    /// Median.
    pub q50: f64,
    /// 95 % quantile.
    pub q95: f64,
    /// Split R-hat over the chains (≈ 1 when they agree; above 1.01–1.05 means run longer).
    pub r_hat: f64,
    /// Multi-chain effective sample size.
    pub ess: f64,
}

/// What the sampler did and how well it mixed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Diagnostics {
    /// Chains run.
    pub chains: usize,
    /// Adaptation iterations per chain.
    pub warmup_iterations: usize,
    /// Kept iterations per chain.
    pub sample_iterations: usize,
    /// Training windows simulated.
    pub windows: usize,
    /// Residuals in the likelihood (windows × observations per window).
    pub observations: usize,
    /// Acceptance rate of the kept iterations, per chain.
    pub acceptance_rate: Vec<f64>,
    /// Every sampled parameter, in (v0, s0, T, a, b, σ) order.
    pub parameters: Vec<ParamSummary>,
}

/// A site's calibrated IDM.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// The site.
    pub site_id: String,
    /// Posterior means of (v0, s0, T, a, b): the baseline's parameters.
    pub posterior_mean: IdmParams,
    /// Posterior mean of the residual scale σ, metres.
    pub noise_sd_m: f64,
    /// The configuration it ran with.
    pub config: CalibrationConfig,
    /// Sampler diagnostics.
    pub diagnostics: Diagnostics,
    /// Up to [`POSTERIOR_DRAWS_KEPT`] kept draws of (v0, s0, T, a, b, σ) in natural units,
    /// thinned evenly over every chain: what the sampled IDM candidate draws its parameter sets
    /// from. Empty in a calibration stored before draws were kept.
    #[serde(default)]
    pub posterior_draws: Vec<[f64; DIM]>,
}

/// Most posterior draws a [`Calibration`] keeps (enough for 64 samples per request to use
/// distinct parameter sets, small enough to store with the site).
pub const POSTERIOR_DRAWS_KEPT: usize = 256;

/// Up to `kept` of `draws` (log-parameter space), evenly spaced, in natural units.
fn thinned_natural(draws: &[Vec<[f64; DIM]>], kept: usize) -> Vec<[f64; DIM]> {
    let all: Vec<&[f64; DIM]> = draws.iter().flatten().collect();
    let stride = all.len().div_ceil(kept.max(1)).max(1);
    all.iter().step_by(stride).map(|x| std::array::from_fn(|d| x[d].exp())).collect()
}

/// One training window: its scene and the observed arc positions at the observation steps.
struct Observed {
    scene: Scene,
    /// Observed arc length at steps `stride, 2·stride, …` (index `j` ↔ step `(j + 1)·stride`).
    arc_m: Vec<f64>,
}

/// Calibrates IDM on `train` (the training split of one site) over `geometry`.
pub fn calibrate(train: &Recording, geometry: &SiteGeometry, config: &CalibrationConfig) -> Result<Calibration, CalibrationError> {
    config.validate()?;
    let observed = training_windows(train, geometry, config)?;
    let observations: usize = observed.iter().map(|o| o.arc_m.len()).sum();

    let log_density = |theta: &[f64; DIM]| -> f64 {
        let prior: f64 = theta.iter().zip(&PRIORS).map(|(t, p)| -0.5 * ((t - p.median.ln()) / p.log_sd).powi(2)).sum();
        let params = IdmParams::from_array(std::array::from_fn(|d| theta[d].exp()));
        let sigma = theta[DIM - 1].exp();
        let sse = squared_error(&observed, &params, config);
        prior - observations as f64 * theta[DIM - 1] - sse / (2.0 * sigma * sigma)
    };
    let init = |rng: &mut rand_chacha::ChaCha8Rng| -> [f64; DIM] {
        use rand_distr::{Distribution, StandardNormal};
        std::array::from_fn(|d| {
            let z: f64 = StandardNormal.sample(rng);
            PRIORS[d].median.ln() + PRIORS[d].log_sd * z
        })
    };
    let chains = mcmc::sample(
        &log_density,
        &init,
        SamplerConfig { chains: config.chains, warmup: config.warmup_iterations, samples: config.sample_iterations, seed: config.seed },
    );

    let parameters: Vec<ParamSummary> = (0..DIM)
        .map(|d| {
            let natural: Vec<Vec<f64>> = chains.coordinate(d).into_iter().map(|c| c.into_iter().map(f64::exp).collect()).collect();
            summarise(PRIORS[d].name, &natural)
        })
        .collect();
    Ok(Calibration {
        site_id: train.site_id.clone(),
        posterior_mean: IdmParams::from_array(std::array::from_fn(|d| parameters[d].mean)),
        noise_sd_m: parameters[DIM - 1].mean,
        config: *config,
        posterior_draws: thinned_natural(&chains.draws, POSTERIOR_DRAWS_KEPT),
        diagnostics: Diagnostics {
            chains: config.chains,
            warmup_iterations: config.warmup_iterations,
            sample_iterations: config.sample_iterations,
            windows: observed.len(),
            observations,
            acceptance_rate: chains.acceptance,
            parameters,
        },
    })
}

/// The seeded subsample of training windows with their observed arc positions.
fn training_windows(train: &Recording, geometry: &SiteGeometry, config: &CalibrationConfig) -> Result<Vec<Observed>, CalibrationError> {
    let harmonize = HarmonizeConfig::default();
    let map = SceneMap::from_geometry(geometry, harmonize.map_radius_m);
    let harmonizer = Harmonizer::new(train, &map, harmonize);
    let pool = BalancedPool::new(&train.site_id, eligible_windows(train, config.horizon_steps), config.seed);
    let all = pool.draw(pool.len()).expect("the whole pool");
    let stride = config.observation_stride_steps;
    let observed: Vec<Observed> = all
        .iter()
        .filter_map(|w| {
            let (track, anchor) = (w.track as usize, w.anchor as usize);
            let scene = Scene::with_context_steps(train, geometry, &harmonizer, track, anchor, config.horizon_steps).ok()?;
            let samples = &train.tracks[track].samples;
            let arc_m = (1..=config.horizon_steps / stride)
                .map(|j| {
                    let s = &samples[anchor + j * stride];
                    scene.lane.project([s.x_m, s.y_m]).0
                })
                .collect();
            Some(Observed { scene, arc_m })
        })
        .take(config.windows)
        .collect();
    if observed.is_empty() {
        return Err(CalibrationError::NoWindows {
            site_id: train.site_id.clone(),
            eligible: pool.len(),
            horizon_steps: config.horizon_steps,
        });
    }
    Ok(observed)
}

/// The sum of squared arc-position residuals of `params` over the observed windows, m².
fn squared_error(observed: &[Observed], params: &IdmParams, config: &CalibrationConfig) -> f64 {
    let stride = config.observation_stride_steps;
    let mut arc = Vec::with_capacity(config.horizon_steps);
    let mut sse = 0.0;
    for o in observed {
        idm::rollout_arc(&o.scene, params, config.horizon_steps, &mut arc);
        for (j, obs) in o.arc_m.iter().enumerate() {
            sse += (arc[(j + 1) * stride - 1] - obs).powi(2);
        }
    }
    sse
}

/// Mean, sd, quantiles and diagnostics of one parameter's draws (per chain).
fn summarise(name: &str, chains: &[Vec<f64>]) -> ParamSummary {
    let mut all: Vec<f64> = chains.iter().flatten().copied().collect();
    let n = all.len() as f64;
    let mean = all.iter().sum::<f64>() / n;
    let sd = (all.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    all.sort_by(f64::total_cmp);
    let quantile = |q: f64| all[((q * (n - 1.0)).round() as usize).min(all.len() - 1)];
    ParamSummary {
        name: name.to_string(),
        mean,
        sd,
        q05: quantile(0.05),
        q50: quantile(0.5),
        q95: quantile(0.95),
        r_hat: mcmc::split_r_hat(chains),
        ess: mcmc::effective_sample_size(chains),
    }
}
