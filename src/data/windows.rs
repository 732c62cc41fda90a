//! Eligible windows and balanced, nested sampling.
//!
//! A window is one target vehicle at one time: [`HISTORY_STEPS`] observed steps ending at its
//! anchor step, then `future_steps` steps to predict. It is eligible when every one of those
//! steps has a sample (gaps are never filled). Training windows need 20 + 20 valid steps;
//! evaluation windows need 20 + H for H = 20, 50, 100.
//!
//! Balanced sampling permutes each site's eligible pool once, with a seed derived from the site
//! id and one global seed, and takes prefixes: a draw of n windows is contained in every larger
//! draw from the same pool, so site mixtures built from prefixes are nested too.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::Recording;

/// Observed history per window, steps (2 s at 10 Hz).
pub const HISTORY_STEPS: usize = 20;
/// Supervised future of a training window, steps (2 s).
pub const TRAIN_FUTURE_STEPS: usize = 20;
/// Evaluation horizons, steps (2, 5 and 10 s); each is a separate rollout.
pub const EVAL_HORIZON_STEPS: [usize; 3] = [20, 50, 100];

/// Longest horizon served or evaluated, steps (10 s at 10 Hz).
pub const MAX_HORIZON_STEPS: u32 = 100;

/// One window: track `track` of a recording, history ending at sample index `anchor`
/// (inclusive), future starting at `anchor + 1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Window {
    /// Index of the target track in `Recording::tracks`.
    pub track: u32,
    /// Index of the last history sample within the track.
    pub anchor: u32,
}

impl Window {
    /// Sample indices of the history, oldest first.
    pub fn history(&self) -> std::ops::Range<usize> {
        let end = self.anchor as usize + 1;
        end - HISTORY_STEPS..end
    }

    /// Sample indices of a future of `steps` steps.
    pub fn future(&self, steps: usize) -> std::ops::Range<usize> {
        let start = self.anchor as usize + 1;
        start..start + steps
    }
}

/// Every eligible window of `recording`'s vehicle tracks with `future_steps` valid future steps,
/// in (track, anchor) order.
pub fn eligible_windows(recording: &Recording, future_steps: usize) -> Vec<Window> {
    let need = HISTORY_STEPS + future_steps;
    let mut windows = Vec::new();
    for (ti, track) in recording.tracks.iter().enumerate() {
        if !track.class.is_vehicle() || track.samples.len() < need {
            continue;
        }
        // Walk runs of consecutive 10-Hz steps; a run of length L holds L - need + 1 windows.
        let mut run_start = 0;
        for i in 1..=track.samples.len() {
            let run_breaks = i == track.samples.len() || track.samples[i].step() != track.samples[i - 1].step() + 1;
            if run_breaks {
                let len = i - run_start;
                for first in run_start..(run_start + len + 1).saturating_sub(need) {
                    windows.push(Window { track: ti as u32, anchor: (first + HISTORY_STEPS - 1) as u32 });
                }
                run_start = i;
            }
        }
    }
    windows
}

/// Number of eligible windows, without materialising them.
pub fn count_eligible_windows(recording: &Recording, future_steps: usize) -> usize {
    let need = HISTORY_STEPS + future_steps;
    recording
        .tracks
        .iter()
        .filter(|t| t.class.is_vehicle())
        .map(|track| {
            let mut total = 0;
            let mut run = 0usize;
            for (i, s) in track.samples.iter().enumerate() {
                run = if i > 0 && s.step() == track.samples[i - 1].step() + 1 { run + 1 } else { 1 };
                if run >= need {
                    total += 1;
                }
            }
            total
        })
        .sum()
}

/// A stable 64-bit FNV-1a hash of a site id (stable across platforms and releases, unlike
/// `std`'s hasher), used to derive each site's sampling seed.
pub fn site_hash(site_id: &str) -> u64 {
    site_id.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

/// The per-site sampling seed: `hash(site_id) xor global_seed`.
pub fn site_seed(site_id: &str, global_seed: u64) -> u64 {
    site_hash(site_id) ^ global_seed
}

/// A site's window pool permuted once; draws are prefixes.
#[derive(Debug, Clone)]
pub struct BalancedPool {
    site_id: String,
    order: Vec<Window>,
}

impl BalancedPool {
    /// Permutes `windows` with the seed of `site_id` under `global_seed`.
    pub fn new(site_id: &str, mut windows: Vec<Window>, global_seed: u64) -> Self {
        windows.sort_unstable();
        let mut rng = ChaCha8Rng::seed_from_u64(site_seed(site_id, global_seed));
        windows.shuffle(&mut rng);
        BalancedPool { site_id: site_id.to_string(), order: windows }
    }

    /// The site the pool belongs to.
    pub fn site_id(&self) -> &str {
        &self.site_id
    }

    /// Pool size.
    pub fn len(&self) -> usize {
        self.order.len()
    }

    /// Whether the pool has no windows.
    pub fn is_empty(&self) -> bool {
        self.order.is_empty()
    }

    /// The first `n` windows of the permutation, or an error if the pool is smaller.
    pub fn draw(&self, n: usize) -> Result<&[Window], SamplingError> {
        self.order.get(..n).ok_or_else(|| SamplingError::PoolTooSmall {
            site_id: self.site_id.clone(),
            requested: n,
            available: self.order.len(),
        })
    }
}

/// A sampling request that the pools cannot satisfy.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SamplingError {
    /// Fewer eligible windows than requested.
    #[error("site {site_id}: {requested} windows requested but only {available} are eligible")]
    PoolTooSmall { site_id: String, requested: usize, available: usize },
    /// A mixture names a site without a pool.
    #[error("mixture names site {0}, which has no window pool")]
    UnknownSite(String),
    /// Mixture shares must be non-negative and sum to one.
    #[error("mixture shares must be non-negative and sum to 1 (got {0})")]
    BadShares(f64),
}

/// A fixed-budget site mixture such as 80/5/5/5/5: site id → share of the budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mixture {
    /// Total windows drawn.
    pub budget: usize,
    /// Site id → share in [0, 1]; shares sum to one.
    pub shares: BTreeMap<String, f64>,
}

impl Mixture {
    /// Per-site window counts: each share's floor, with the remainder handed out by largest
    /// fractional part (ties by site id), so the counts always sum to the budget.
    pub fn counts(&self) -> Result<BTreeMap<String, usize>, SamplingError> {
        let total: f64 = self.shares.values().sum();
        if (total - 1.0).abs() > 1e-9 || self.shares.values().any(|s| !(*s >= 0.0)) {
            return Err(SamplingError::BadShares(total));
        }
        let exact: Vec<(&String, f64)> = self.shares.iter().map(|(s, share)| (s, share * self.budget as f64)).collect();
        let mut counts: BTreeMap<String, usize> = exact.iter().map(|(s, x)| ((*s).clone(), x.floor() as usize)).collect();
        let mut remainder = self.budget - counts.values().sum::<usize>();
        let mut by_fraction = exact.clone();
        by_fraction.sort_by(|a, b| (b.1.fract()).total_cmp(&a.1.fract()).then(a.0.cmp(b.0)));
        for (site, _) in by_fraction {
            if remainder == 0 {
                break;
            }
            *counts.get_mut(site).expect("site counted") += 1;
            remainder -= 1;
        }
        Ok(counts)
    }

    /// The windows of the mixture: each site's count taken as a prefix of its pool.
    pub fn draw<'a>(&self, pools: &'a [BalancedPool]) -> Result<Vec<(&'a str, &'a [Window])>, SamplingError> {
        self.counts()?
            .into_iter()
            .filter(|(_, n)| *n > 0)
            .map(|(site, n)| {
                let pool = pools.iter().find(|p| p.site_id == site).ok_or_else(|| SamplingError::UnknownSite(site.clone()))?;
                Ok((pool.site_id(), pool.draw(n)?))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{AgentClass, Sample, Track};

    fn track_with_steps(steps: &[i64], class: AgentClass) -> Track {
        Track {
            id: "t".into(),
            class,
            samples: steps
                .iter()
                .map(|&k| Sample { t_s: k as f64 * 0.1, x_m: 0.0, y_m: 0.0, heading_rad: None, speed_mps: None })
                .collect(),
        }
    }

    fn recording(tracks: Vec<Track>) -> Recording {
        Recording { site_id: "s".into(), tracks, signals: vec![], signal_mapping: Default::default() }
    }

    #[test]
    fn windows_need_contiguous_history_and_future() {
        // 45 consecutive steps, a gap, then 39: only the first run holds 40-step windows.
        let steps: Vec<i64> = (0..45).chain(50..89).collect();
        let rec = recording(vec![track_with_steps(&steps, AgentClass::Car)]);
        let windows = eligible_windows(&rec, TRAIN_FUTURE_STEPS);
        assert_eq!(windows.len(), 6);
        assert_eq!(windows[0], Window { track: 0, anchor: 19 });
        assert_eq!(windows[5].future(20).end, 45);
        assert_eq!(count_eligible_windows(&rec, TRAIN_FUTURE_STEPS), 6);
    }

    #[test]
    fn pedestrians_are_never_targets() {
        let steps: Vec<i64> = (0..100).collect();
        let rec = recording(vec![track_with_steps(&steps, AgentClass::Pedestrian)]);
        assert!(eligible_windows(&rec, 20).is_empty());
    }

    #[test]
    fn mixture_counts_sum_to_budget() {
        let shares = [("s7", 0.8), ("s8", 0.05), ("s9", 0.05), ("s10", 0.05), ("s22", 0.05)];
        let mix = Mixture { budget: 1001, shares: shares.iter().map(|(s, x)| (s.to_string(), *x)).collect() };
        let counts = mix.counts().unwrap();
        assert_eq!(counts.values().sum::<usize>(), 1001);
        assert_eq!(counts["s7"], 801);
    }
}
