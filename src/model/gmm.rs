//! The Gaussian mixture of the next displacement: masked NLL and sampling.
//!
//! log p(Δp) = logsumexp_j [ log π_j + log N(Δp | μ_j, diag σ_j²) ], with
//! log N = −log 2π − log σx − log σy − ½((Δx−μx)/σx)² − ½((Δy−μy)/σy)²;
//! L = −(1/M) Σ m · log p over the M valid targets.

use candle_core::{D, Result, Tensor};
use rand::Rng;
use rand_distr::StandardNormal;

const LOG_2PI: f64 = 1.837_877_066_409_345_3;

/// One mixture per row: `logits` (Q, K), `mu` (Q, K, 2), `log_sigma` (Q, K, 2).
#[derive(Debug, Clone)]
pub struct Gmm {
    /// Unnormalised mixture logits.
    pub logits: Tensor,
    /// Means (μx, μy), metres, ego frame.
    pub mu: Tensor,
    /// Diagonal log standard deviations (log σx, log σy).
    pub log_sigma: Tensor,
}

impl Gmm {
    /// log p(x) of every row, `x` (Q, 2) → (Q).
    pub fn log_prob(&self, x: &Tensor) -> Result<Tensor> {
        let log_pi = self.logits.broadcast_sub(&self.logits.log_sum_exp(D::Minus1)?.unsqueeze(1)?)?;
        let z = x.unsqueeze(1)?.broadcast_sub(&self.mu)?.mul(&self.log_sigma.neg()?.exp()?)?;
        let log_n = ((z.sqr()?.sum(D::Minus1)? * -0.5)? - self.log_sigma.sum(D::Minus1)?)? - LOG_2PI;
        (log_pi + log_n?)?.log_sum_exp(D::Minus1)
    }

    /// The masked NLL: −Σ m log p(x) / Σ m (0 when no target is valid).
    pub fn nll(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let total = (self.log_prob(x)? * mask)?.sum_all()?.neg()?;
        let count = mask.sum_all()?.maximum(1.0)?;
        total / count
    }

    /// The mixtures on the host, as f32.
    pub fn to_host(&self) -> Result<HostMixture> {
        let k = self.logits.dim(1)?;
        let f = |t: &Tensor| t.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>();
        Ok(HostMixture { k, logits: f(&self.logits)?, mu: f(&self.mu)?, log_sigma: f(&self.log_sigma)? })
    }
}

/// Rows of mixtures on the host: for sampling and for per-sample likelihoods.
#[derive(Debug, Clone, PartialEq)]
pub struct HostMixture {
    /// Modes K.
    pub k: usize,
    /// (rows × K).
    pub logits: Vec<f32>,
    /// (rows × K × 2).
    pub mu: Vec<f32>,
    /// (rows × K × 2).
    pub log_sigma: Vec<f32>,
}

impl HostMixture {
    /// The rows of `parts` one after another (all of the same K); `None` for no parts.
    pub fn concat(parts: impl IntoIterator<Item = HostMixture>) -> Option<HostMixture> {
        parts.into_iter().reduce(|mut all, part| {
            assert_eq!(part.k, all.k, "mixtures of different K");
            all.logits.extend(part.logits);
            all.mu.extend(part.mu);
            all.log_sigma.extend(part.log_sigma);
            all
        })
    }

    /// Rows.
    pub fn rows(&self) -> usize {
        self.logits.len() / self.k
    }

    /// Mixture weights π of `row`.
    pub fn weights(&self, row: usize) -> Vec<f64> {
        let l = &self.logits[row * self.k..(row + 1) * self.k];
        let max = l.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
        let e: Vec<f64> = l.iter().map(|&v| (v as f64 - max).exp()).collect();
        let s: f64 = e.iter().sum();
        e.into_iter().map(|v| v / s).collect()
    }

    /// log p(x) under `row`'s mixture, nats.
    pub fn log_prob(&self, row: usize, x: [f64; 2]) -> f64 {
        let pi = self.weights(row);
        let terms: Vec<f64> = (0..self.k)
            .map(|j| {
                let i = (row * self.k + j) * 2;
                let mut log_n = -LOG_2PI;
                for a in 0..2 {
                    let ls = self.log_sigma[i + a] as f64;
                    let z = (x[a] - self.mu[i + a] as f64) * (-ls).exp();
                    log_n += -0.5 * z * z - ls;
                }
                pi[j].ln() + log_n
            })
            .collect();
        let max = terms.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        max + terms.iter().map(|t| (t - max).exp()).sum::<f64>().ln()
    }

    /// Draws a mode j ~ π, then a displacement ~ N(μ_j, diag σ_j²). Returns (j, displacement).
    pub fn sample<R: Rng + ?Sized>(&self, row: usize, rng: &mut R) -> (usize, [f64; 2]) {
        let pi = self.weights(row);
        let u: f64 = rng.random();
        let mut acc = 0.0;
        let mut j = self.k - 1;
        for (m, p) in pi.iter().enumerate() {
            acc += p;
            if u < acc {
                j = m;
                break;
            }
        }
        let i = (row * self.k + j) * 2;
        let mut d = [0.0; 2];
        for (a, v) in d.iter_mut().enumerate() {
            let n: f64 = rng.sample(StandardNormal);
            *v = self.mu[i + a] as f64 + (self.log_sigma[i + a] as f64).exp() * n;
        }
        (j, d)
    }
}
