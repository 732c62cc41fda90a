//! The PhaseShift backbone (paper §"Shared Backbone and Deployment Lifecycle"), in candle.
//!
//! One file per piece, in the candle-transformers style: a [`ModelConfig`] with the paper's
//! presets, `load(vb, cfg)` constructors, and forward methods that read like the equations.
//!
//! * [`batch`]: a slice of [`WindowView`]s (windows of
//!   [`SceneTokens`](crate::harmonize::SceneTokens) plus ego poses) → tensors, once per batch
//!   (teacher forcing);
//! * [`phaseshift`]: tokenizers, additive composition, the NeighborAttention spatial encoder,
//!   the temporal cross-attention decoder with the relative-position embedding, the GMM head;
//! * [`gmm`]: the masked mixture NLL and sampling;
//! * [`rollout`](mod@rollout): seeded autoregressive rollout of N samples batched together, with the
//!   context replayed by a caller-supplied [`rollout::SceneSource`].
//!
//! The model never reads recordings or knows about sites: it sees tokens and poses only. Saving
//! and loading its weights is [`crate::checkpoint`]'s.

pub mod batch;
pub mod gmm;
mod kernels;
pub mod phaseshift;
pub mod rollout;

use serde::{Deserialize, Serialize};

pub use batch::{Batch, SceneTensors, WindowView};

/// [`WindowView`]'s former name, kept only while `serve::predict` (being edited elsewhere) still
/// names it; remove it once that file says `WindowView`.
pub type Window<'a> = WindowView<'a>;
pub use gmm::{Gmm, HostMixture};
pub use kernels::cpu::ops::split_gemm_across_threads;
pub use phaseshift::{Mode, PhaseShift};
pub use rollout::{RolloutConfig, Rollouts, Scenario, SceneSource, rollout};

/// Architecture of the backbone. The three presets are [`ModelConfig::paper`],
/// [`ModelConfig::cpu`] and [`ModelConfig::tiny`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// Embedding width d_model.
    pub d_model: usize,
    /// NeighborAttention layers of the spatial encoder.
    pub spatial_layers: usize,
    /// Heads of every spatial attention layer.
    pub spatial_heads: usize,
    /// Cross-attention layers of the temporal decoder.
    pub temporal_layers: usize,
    /// Heads of every temporal attention layer.
    pub temporal_heads: usize,
    /// Dropout probability (tokenizers and attention sub-layers), training only.
    pub dropout: f32,
    /// Mixture components K of the GMM head.
    pub mixtures: usize,
    /// Width of the position-wise feed-forward block after each attention, as a multiple of
    /// d_model; 0 removes it. The paper does not specify one; the presets use 2.
    pub ffn_mult: usize,
    /// Observation history T_h in steps: the temporal decoder's key/value window.
    pub history_steps: usize,
    /// Time step, seconds (Δt of the relative-position embedding).
    pub dt_s: f64,
    /// Divides Δx, Δy of the relative-position embedding, metres.
    pub rpe_position_scale_m: f64,
    /// Lower and upper clamp of the predicted log standard deviations (metres).
    pub log_sigma_range: (f64, f64),
}

impl ModelConfig {
    /// Exactly the paper's Appendix table: d_model 256, 8 spatial + 8 temporal layers of 4
    /// heads, dropout 0.1, K = 25, 20-step history at 10 Hz.
    pub fn paper() -> Self {
        ModelConfig {
            d_model: 256,
            spatial_layers: 8,
            spatial_heads: 4,
            temporal_layers: 8,
            temporal_heads: 4,
            dropout: 0.1,
            mixtures: 25,
            ffn_mult: 2,
            history_steps: 20,
            dt_s: crate::data::DT_S,
            rpe_position_scale_m: 15.0,
            log_sigma_range: (-6.0, 3.0),
        }
    }

    /// Sized so that the whole protocol runs on two cores in about an hour (`bench perf`
    /// measures its cost): d_model 64, 2 + 2 layers of 4 heads, K = 25.
    pub fn cpu() -> Self {
        ModelConfig { d_model: 64, spatial_layers: 2, temporal_layers: 2, ..Self::paper() }
    }

    /// For tests: d_model 32, 1 + 1 layers of 2 heads, no dropout, K = 25.
    pub fn tiny() -> Self {
        ModelConfig {
            d_model: 32,
            spatial_layers: 1,
            spatial_heads: 2,
            temporal_layers: 1,
            temporal_heads: 2,
            dropout: 0.0,
            ..Self::paper()
        }
    }

    /// A preset by name: `paper`, `cpu` or `tiny`.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "cpu" => Some(Self::cpu()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// The preset names, in decreasing size.
    pub const PRESETS: [&'static str; 3] = ["paper", "cpu", "tiny"];

    /// Forward multiply-add FLOPs (2 per MAC, matrix products only) of the spatial encoder for
    /// one scene-step as executed: tokenizers, then per layer the products of the folded
    /// attention (see [`phaseshift::Attention::forward`]) and the feed-forward block.
    pub fn spatial_flops_per_step(&self) -> f64 {
        use crate::harmonize::*;
        let d = self.d_model as f64;
        let (nb, pd) = (MAX_NEIGHBORS as f64, MAX_PEDESTRIANS as f64);
        let lanes = batch::LANE_SLOTS as f64;
        let stops = MAX_STOP_LINES as f64;
        let keys = batch::SCENE_KEYS as f64;
        let pose = POSE_FEATURES as f64;
        let tokenizers = 2.0
            * d
            * ((1.0 + nb + pd) * AGENT_FEATURES as f64
                + (nb + pd + lanes + stops) * pose
                + lanes * (LANE_TOKEN as f64 - pose)
                + stops * (STOP_TOKEN as f64 - pose));
        tokenizers + self.spatial_layers as f64 * self.layer_flops(keys, self.spatial_heads)
    }

    /// Forward FLOPs of the temporal decoder and GMM head for one query over a full window.
    pub fn decoder_flops_per_query(&self) -> f64 {
        let d = self.d_model as f64;
        let w = self.history_steps as f64;
        let rpe = w * (2.0 * batch::RPE_FEATURES as f64 * d + 2.0 * d * d);
        let head = 2.0 * d * 5.0 * self.mixtures as f64;
        rpe + self.temporal_layers as f64 * self.layer_flops(w, self.temporal_heads) + head
    }

    /// One attention layer over `keys` slots for one query: the query projection, its fold
    /// into key space (q_h W_k,h), scores and weighted sum per head over d-wide slots, the value
    /// and output projections, the feed-forward block. The textbook form would instead project
    /// every slot's key and value (4 · keys · d² instead of 4 · heads · keys · d + 2 d²).
    fn layer_flops(&self, keys: f64, heads: usize) -> f64 {
        let d = self.d_model as f64;
        let ffn = 4.0 * d * d * self.ffn_mult as f64;
        4.0 * 2.0 * d * d + 4.0 * heads as f64 * keys * d + ffn
    }

    /// Forward FLOPs of one rollout of `samples` samples over `steps` steps from a full
    /// history: the history is encoded once, every step decodes each sample and encodes its
    /// new scene (but the last).
    pub fn rollout_flops(&self, samples: usize, steps: usize) -> f64 {
        let history = self.history_steps as f64 * self.spatial_flops_per_step();
        let per_step = self.decoder_flops_per_query() + self.spatial_flops_per_step();
        history + samples as f64 * (steps as f64 * per_step - self.spatial_flops_per_step())
    }

    /// Checks the dimensions are consistent.
    pub fn validate(&self) -> candle_core::Result<()> {
        if self.d_model == 0 || self.mixtures == 0 || self.history_steps == 0 {
            candle_core::bail!("d_model, mixtures and history_steps must be positive");
        }
        for heads in [self.spatial_heads, self.temporal_heads] {
            if heads == 0 || !self.d_model.is_multiple_of(heads) {
                candle_core::bail!("d_model {} is not divisible by {heads} heads", self.d_model);
            }
        }
        if !(0.0..1.0).contains(&self.dropout) {
            candle_core::bail!("dropout {} outside [0, 1)", self.dropout);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
