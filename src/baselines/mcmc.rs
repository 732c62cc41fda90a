//! Adaptive random-walk Metropolis with several chains, and the convergence diagnostics
//! (split R-hat and the multi-chain effective sample size of Stan / BDA3 §11.5).
//!
//! During warm-up each chain adapts its Gaussian proposal: the covariance is the chain's own
//! warm-up sample covariance (Haario et al. 2001), re-estimated every [`ADAPT_EVERY`]
//! iterations, and a global scale is tuned by Robbins–Monro towards an acceptance rate of
//! [`TARGET_ACCEPTANCE`]. Both are frozen when sampling starts, so the kept draws come from a
//! fixed Metropolis kernel. Each chain draws from its own ChaCha8 stream of the seed, so the
//! result does not depend on how chains are scheduled on threads.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

/// Warm-up iterations between re-estimates of the proposal covariance.
const ADAPT_EVERY: usize = 50;
/// Acceptance rate the proposal scale is tuned to (optimal for random-walk Metropolis in a
/// few dimensions).
const TARGET_ACCEPTANCE: f64 = 0.234;
/// Initial proposal standard deviation per coordinate.
const INITIAL_STEP: f64 = 0.05;

/// How long to run the sampler.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct SamplerConfig {
    /// Independent chains.
    pub chains: usize,
    /// Adaptation iterations per chain (discarded).
    pub warmup: usize,
    /// Kept iterations per chain.
    pub samples: usize,
    /// Seed; chain `c` uses stream `c` of it.
    pub seed: u64,
}

/// The kept draws of every chain and their acceptance rates.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Chains<const D: usize> {
    /// `draws[c][i]`: draw `i` of chain `c`.
    pub draws: Vec<Vec<[f64; D]>>,
    /// Share of accepted proposals among the kept iterations, per chain.
    pub acceptance: Vec<f64>,
}

impl<const D: usize> Chains<D> {
    /// The draws of coordinate `d`, per chain.
    pub fn coordinate(&self, d: usize) -> Vec<Vec<f64>> {
        self.draws.iter().map(|c| c.iter().map(|x| x[d]).collect()).collect()
    }
}

/// Each chain starts from the best of this many draws of `init` from its own stream.
const INIT_CANDIDATES: usize = 64;
/// Warm-up is run in this many stages; between stages outlying chains are reset.
const WARMUP_STAGES: usize = 3;
/// A chain whose log density trails the best chain's by more than this many units per
/// dimension at a stage boundary is stuck in a poor local mode and is reset (draws from a
/// D-dimensional Gaussian posterior trail the mode by about D/2).
const OUTLIER_LOG_DENSITY_PER_DIM: f64 = 2.0;

/// One chain's state: position, proposal, and what it has kept.
struct Chain<const D: usize> {
    rng: ChaCha8Rng,
    x: [f64; D],
    logp: f64,
    /// Cholesky factor of the proposal covariance.
    chol: [[f64; D]; D],
    /// Log of the Robbins–Monro scale on top of `chol`.
    log_scale: f64,
    /// Whether `chol` is estimated from the chain (rather than the initial diagonal).
    estimated: bool,
    /// Iterations run so far.
    iteration: usize,
    /// Warm-up states (for the covariance estimate).
    warm: Vec<[f64; D]>,
    kept: Vec<[f64; D]>,
    accepted: usize,
}

impl<const D: usize> Chain<D> {
    fn new(
        log_density: &(dyn Fn(&[f64; D]) -> f64 + Sync),
        init: &(dyn Fn(&mut ChaCha8Rng) -> [f64; D] + Sync),
        seed: u64,
        stream: u64,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(stream);
        let (x, logp) = (0..INIT_CANDIDATES)
            .map(|_| {
                let x = init(&mut rng);
                (x, log_density(&x))
            })
            .max_by(|a, b| a.1.total_cmp(&b.1))
            .expect("at least one candidate");
        let mut chol = [[0.0; D]; D];
        for (d, row) in chol.iter_mut().enumerate() {
            row[d] = INITIAL_STEP;
        }
        Chain { rng, logp, x, chol, log_scale: 0.0, estimated: false, iteration: 0, warm: Vec::new(), kept: Vec::new(), accepted: 0 }
    }

    /// Runs `iterations` Metropolis steps; adapts the proposal while `adapt`, keeps the draws
    /// otherwise.
    fn advance(&mut self, log_density: &(dyn Fn(&[f64; D]) -> f64 + Sync), iterations: usize, adapt: bool) {
        for _ in 0..iterations {
            let z: [f64; D] = std::array::from_fn(|_| StandardNormal.sample(&mut self.rng));
            let scale = self.log_scale.exp();
            let proposal: [f64; D] = std::array::from_fn(|r| self.x[r] + scale * (0..=r).map(|k| self.chol[r][k] * z[k]).sum::<f64>());
            let logq = log_density(&proposal);
            let u: f64 = rand::Rng::random(&mut self.rng);
            let accept_prob = if logq.is_finite() { (logq - self.logp).min(0.0).exp() } else { 0.0 };
            let accept = u < accept_prob;
            if accept {
                self.x = proposal;
                self.logp = logq;
            }
            self.iteration += 1;
            if adapt {
                self.warm.push(self.x);
                self.log_scale += (accept_prob - TARGET_ACCEPTANCE) / (self.iteration as f64).powf(0.6);
                if self.iteration.is_multiple_of(ADAPT_EVERY)
                    && self.warm.len() >= 4 * D
                    && let Some(l) = cholesky(&covariance(&self.warm[self.warm.len() / 2..]))
                {
                    // The Haario proposal, 2.38² / D times the target's covariance, estimated
                    // from the later half of the warm-up (the earlier half is transient).
                    let c = 2.38 / (D as f64).sqrt();
                    self.chol = l.map(|row| row.map(|v| v * c));
                    // The scale tuned for the initial diagonal proposal means nothing for the
                    // estimated one; later re-estimates keep the tuned scale.
                    if !self.estimated {
                        self.log_scale = 0.0;
                        self.estimated = true;
                    }
                }
            } else {
                self.accepted += usize::from(accept);
                self.kept.push(self.x);
            }
        }
    }
}

/// Runs `config.chains` chains on `log_density` (unnormalised, `-inf` outside the support),
/// each started from `init(rng)`.
///
/// The warm-up runs in [`WARMUP_STAGES`] stages; after each but the last, a chain whose log
/// density trails the best chain's by more than [`OUTLIER_LOG_DENSITY_PER_DIM`] per dimension
/// is moved to the best chain's state and proposal (the outlier-chain correction of DREAM,
/// Vrugt et al. 2009), so that a chain stranded in a poor local mode of a rough likelihood does
/// not waste the run. Draws are kept only after the warm-up, from a frozen kernel.
pub(crate) fn sample<const D: usize>(
    log_density: &(dyn Fn(&[f64; D]) -> f64 + Sync),
    init: &(dyn Fn(&mut ChaCha8Rng) -> [f64; D] + Sync),
    config: SamplerConfig,
) -> Chains<D> {
    let mut chains: Vec<Chain<D>> =
        (0..config.chains).into_par_iter().map(|c| Chain::new(log_density, init, config.seed, c as u64)).collect();
    for stage in 0..WARMUP_STAGES {
        let iterations = config.warmup * (stage + 1) / WARMUP_STAGES - config.warmup * stage / WARMUP_STAGES;
        chains.par_iter_mut().for_each(|c| c.advance(log_density, iterations, true));
        if stage + 1 < WARMUP_STAGES {
            reset_outliers(&mut chains);
        }
    }
    chains.par_iter_mut().for_each(|c| c.advance(log_density, config.samples, false));
    let acceptance = chains.iter().map(|c| c.accepted as f64 / config.samples.max(1) as f64).collect();
    Chains { draws: chains.into_iter().map(|c| c.kept).collect(), acceptance }
}

/// Moves every chain far below the best one to the best one's state and proposal.
fn reset_outliers<const D: usize>(chains: &mut [Chain<D>]) {
    let Some(best) = (0..chains.len()).max_by(|&a, &b| chains[a].logp.total_cmp(&chains[b].logp)) else { return };
    let (x, logp, chol, log_scale, estimated) =
        (chains[best].x, chains[best].logp, chains[best].chol, chains[best].log_scale, chains[best].estimated);
    let warm_tail: Vec<[f64; D]> = chains[best].warm[chains[best].warm.len() / 2..].to_vec();
    for c in chains.iter_mut() {
        if c.logp < logp - OUTLIER_LOG_DENSITY_PER_DIM * D as f64 {
            c.x = x;
            c.logp = logp;
            c.chol = chol;
            c.log_scale = log_scale;
            c.estimated = estimated;
            c.warm = warm_tail.clone();
        }
    }
}

/// Sample covariance of `xs`, with a small ridge so it stays positive definite.
fn covariance<const D: usize>(xs: &[[f64; D]]) -> [[f64; D]; D] {
    let n = xs.len() as f64;
    let mean: [f64; D] = std::array::from_fn(|d| xs.iter().map(|x| x[d]).sum::<f64>() / n);
    std::array::from_fn(|r| {
        std::array::from_fn(|c| {
            let cov = xs.iter().map(|x| (x[r] - mean[r]) * (x[c] - mean[c])).sum::<f64>() / (n - 1.0);
            if r == c { cov + 1e-10 } else { cov }
        })
    })
}

/// Lower-triangular Cholesky factor; `None` when `a` is not positive definite.
fn cholesky<const D: usize>(a: &[[f64; D]; D]) -> Option<[[f64; D]; D]> {
    let mut l = [[0.0; D]; D];
    for r in 0..D {
        for c in 0..=r {
            let s = a[r][c] - (0..c).map(|k| l[r][k] * l[c][k]).sum::<f64>();
            if r == c {
                if !(s > 0.0) {
                    return None;
                }
                l[r][c] = s.sqrt();
            } else {
                l[r][c] = s / l[c][c];
            }
        }
    }
    Some(l)
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

fn variance(xs: &[f64]) -> f64 {
    let m = mean(xs);
    xs.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (xs.len() as f64 - 1.0)
}

/// Each chain cut into its first and second half (dropping a middle draw of an odd length).
fn split(chains: &[Vec<f64>]) -> Vec<&[f64]> {
    chains
        .iter()
        .flat_map(|c| {
            let half = c.len() / 2;
            [&c[..half], &c[c.len() - half..]]
        })
        .collect()
}

/// The within-chain variance W and the pooled variance estimate var⁺ of `chains` (equal
/// lengths n): var⁺ = (n − 1)/n · W + B/n.
fn variances(chains: &[&[f64]]) -> (f64, f64) {
    let n = chains[0].len() as f64;
    let means: Vec<f64> = chains.iter().map(|c| mean(c)).collect();
    let w = mean(&chains.iter().map(|c| variance(c)).collect::<Vec<_>>());
    let b_over_n = variance(&means);
    (w, (n - 1.0) / n * w + b_over_n)
}

/// Split R-hat (Gelman et al., BDA3): near 1 when the chains agree.
pub(crate) fn split_r_hat(chains: &[Vec<f64>]) -> f64 {
    let halves = split(chains);
    let (w, var_plus) = variances(&halves);
    if w <= 0.0 {
        return if var_plus <= 0.0 { 1.0 } else { f64::INFINITY };
    }
    (var_plus / w).sqrt()
}

/// Multi-chain effective sample size over the split chains, with Geyer's initial monotone
/// sequence truncation of the autocorrelations.
pub(crate) fn effective_sample_size(chains: &[Vec<f64>]) -> f64 {
    let halves = split(chains);
    let (m, n) = (halves.len(), halves[0].len());
    let total = (m * n) as f64;
    let (w, var_plus) = variances(&halves);
    if w <= 0.0 || n < 4 {
        return total;
    }
    let means: Vec<f64> = halves.iter().map(|c| mean(c)).collect();
    // Mean over chains of the biased autocovariance at `lag`.
    let autocov = |lag: usize| -> f64 {
        halves.iter().zip(&means).map(|(c, mu)| (0..n - lag).map(|i| (c[i] - mu) * (c[i + lag] - mu)).sum::<f64>() / n as f64).sum::<f64>()
            / m as f64
    };
    let rho = |lag: usize| 1.0 - (w - autocov(lag)) / var_plus;
    let mut tau = -1.0;
    let mut previous_pair = f64::INFINITY;
    let mut lag = 0;
    while lag + 1 < n {
        let pair = if lag == 0 { 1.0 + rho(1) } else { rho(lag) + rho(lag + 1) };
        if pair <= 0.0 {
            break;
        }
        let pair = pair.min(previous_pair);
        tau += 2.0 * pair;
        previous_pair = pair;
        lag += 2;
    }
    total / tau.max(1.0 / total.ln().max(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_a_correlated_gaussian_with_good_diagnostics() {
        // N(mu, Σ) with correlation 0.8 and very different scales.
        let mu = [1.0, -2.0];
        let (s0, s1, r) = (0.5f64, 3.0f64, 0.8f64);
        let det = (s0 * s1).powi(2) * (1.0 - r * r);
        let log_density = |x: &[f64; 2]| {
            let (a, b) = (x[0] - mu[0], x[1] - mu[1]);
            -0.5 * (a * a * s1 * s1 - 2.0 * a * b * r * s0 * s1 + b * b * s0 * s0) / det
        };
        let init = |rng: &mut ChaCha8Rng| -> [f64; 2] {
            std::array::from_fn(|_| {
                let z: f64 = StandardNormal.sample(rng);
                4.0 * z
            })
        };
        let config = SamplerConfig { chains: 4, warmup: 2000, samples: 4000, seed: 3 };
        let chains = sample(&log_density, &init, config);
        for d in 0..2 {
            let xs = chains.coordinate(d);
            let all: Vec<f64> = xs.iter().flatten().copied().collect();
            let sd = [s0, s1][d];
            assert!((mean(&all) - mu[d]).abs() < 0.1 * sd, "mean {d}: {}", mean(&all));
            assert!((variance(&all).sqrt() / sd - 1.0).abs() < 0.1, "sd {d}: {}", variance(&all).sqrt());
            let r_hat = split_r_hat(&xs);
            assert!(r_hat < 1.02, "r_hat {d}: {r_hat}");
            let ess = effective_sample_size(&xs);
            assert!(ess > 400.0 && ess < 16000.0, "ess {d}: {ess}");
        }
        for a in &chains.acceptance {
            assert!((0.15..0.5).contains(a), "acceptance {a}");
        }
        assert_eq!(sample(&log_density, &init, config), chains, "seeded runs repeat");
    }

    #[test]
    fn diagnostics_flag_disagreeing_chains_and_count_independent_draws() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let iid: Vec<Vec<f64>> = (0..4).map(|_| (0..1000).map(|_| StandardNormal.sample(&mut rng)).collect()).collect();
        let ess = effective_sample_size(&iid);
        assert!((3000.0..5500.0).contains(&ess), "iid ess {ess}");
        assert!(split_r_hat(&iid) < 1.01);
        let shifted: Vec<Vec<f64>> = iid.iter().enumerate().map(|(c, xs)| xs.iter().map(|x| x + c as f64).collect()).collect();
        assert!(split_r_hat(&shifted) > 1.5, "chains centred apart must not pass");
    }
}
