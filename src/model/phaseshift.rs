//! The network: tokenizers, additive token composition, the NeighborAttention spatial encoder,
//! the temporal cross-attention decoder with the relative-position embedding, the GMM head.
//!
//! Notation follows the paper: token = φ_kin(descriptor) + φ_pose(Δx, Δy, sin Δψ, cos Δψ)
//! (+ φ_sig(signal) for stop lines); e_t = SpatialEncoder(φ_kin(ego), tokens_t);
//! h_t = TemporalDecoder(e_t, {e_τ + RPE(pose_τ | pose_t, τ − t)}); GMM(h_t).
//!
//! candle 0.11's fused `softmax_last_dim` and `ops::layer_norm` record no backward pass, so
//! this file composes softmax and layer norm from differentiable primitives.

use std::ops::Range;

use candle_core::{D, DType, Device, Result, Tensor, Var};
use candle_nn::{Linear, Module, VarBuilder, VarMap, linear};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::harmonize::{AGENT_FEATURES, LANE_TOKEN, POSE_FEATURES, SIGNAL_STATES, STOP_TOKEN};

use super::ModelConfig;
use super::batch::{Batch, RPE_FEATURES, SceneTensors};
use super::gmm::Gmm;
use super::kernels::cpu::tokenize::{Part, TokenType};

/// Negative slope of every LeakyReLU.
const LEAKY_SLOPE: f64 = 0.01;
/// Layer-norm epsilon.
const NORM_EPS: f64 = 1e-5;

/// Whether a forward pass trains (dropout drawn from the given generator), evaluates, or
/// infers.
pub enum Mode<'a> {
    /// No dropout.
    Eval,
    /// No dropout and no backward pass: softmax and layer norm in one-pass kernels (the
    /// rollout, validation and serving). Equal to [`Mode::Eval`] up to rounding.
    Infer,
    /// Dropout masks drawn from this generator (deterministic for a seed).
    Train(&'a mut ChaCha8Rng),
}

impl Mode<'_> {
    /// Whether no backward pass will be asked for.
    fn infers(&self) -> bool {
        matches!(self, Mode::Infer)
    }

    /// Inverted dropout of `xs` with probability `p`.
    fn dropout(&mut self, xs: Tensor, p: f32) -> Result<Tensor> {
        match self {
            Mode::Train(rng) if p > 0.0 => {
                let n = xs.elem_count();
                let keep = 1.0 / (1.0 - p);
                let mask: Vec<f32> = (0..n).map(|_| if rng.random::<f32>() < p { 0.0 } else { keep }).collect();
                let mask = Tensor::from_vec(mask, xs.shape(), xs.device())?.to_dtype(xs.dtype())?;
                xs * mask
            }
            _ => Ok(xs),
        }
    }
}

/// A linear layer applied over the last dimension of a tensor of any rank.
fn apply(layer: &Linear, xs: &Tensor) -> Result<Tensor> {
    let dims = xs.dims();
    let (last, lead) = dims.split_last().expect("rank ≥ 1");
    let flat = xs.reshape((lead.iter().product::<usize>(), *last))?;
    let out = layer.forward(&flat)?;
    let mut shape = lead.to_vec();
    shape.push(out.dim(1)?);
    out.reshape(shape)
}

/// LeakyReLU(`layer`(`xs`)) over the last dimension, the bias added in the activation's pass.
fn apply_leaky(layer: &Linear, xs: &Tensor) -> Result<Tensor> {
    match layer.bias() {
        Some(bias) => {
            let unbiased = Linear::new(layer.weight().clone(), None);
            super::kernels::cpu::ops::bias_leaky_relu(&apply(&unbiased, xs)?, bias, LEAKY_SLOPE)
        }
        None => super::kernels::cpu::ops::leaky_relu(&apply(layer, xs)?, LEAKY_SLOPE),
    }
}

/// Softmax over `dim`, differentiable.
fn softmax(xs: &Tensor, dim: usize) -> Result<Tensor> {
    let max = xs.max_keepdim(dim)?.detach();
    let num = xs.broadcast_sub(&max)?.exp()?;
    num.broadcast_div(&num.sum_keepdim(dim)?)
}

/// Layer normalisation over the last dimension, differentiable.
#[derive(Debug, Clone)]
struct Norm {
    weight: Tensor,
    bias: Tensor,
}

impl Norm {
    fn load(vb: VarBuilder, d: usize) -> Result<Self> {
        Ok(Norm {
            weight: vb.get_with_hints(d, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(d, "bias", candle_nn::Init::Const(0.0))?,
        })
    }

    fn forward(&self, xs: &Tensor, mode: &Mode) -> Result<Tensor> {
        if mode.infers() {
            super::kernels::cpu::ops::layer_norm(xs, &self.weight, &self.bias, NORM_EPS)
        } else {
            candle_nn::ops::layer_norm_slow(xs, &self.weight, &self.bias, NORM_EPS as f32)
        }
    }
}

/// Multi-head attention of one query per row over that row's keys/values.
#[derive(Debug, Clone)]
pub struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl Attention {
    /// d_model → d_model projections, `heads` heads.
    pub fn load(vb: VarBuilder, d: usize, heads: usize) -> Result<Self> {
        Ok(Attention {
            q: linear(d, d, vb.pp("q"))?,
            k: linear(d, d, vb.pp("k"))?,
            v: linear(d, d, vb.pp("v"))?,
            o: linear(d, d, vb.pp("o"))?,
            heads,
        })
    }

    /// softmax(q kᵀ / √d_h + bias) v per head. `query` (M, d), `kv` (M, S, d), `bias` (M, S).
    ///
    /// With k = W_k x + b_k and v = W_v x + b_v, the key and value projections are folded
    /// into the query and the output instead of applied to every key slot:
    /// q_h·k_s = (q_h W_k,h)·x_s + q_h·b_k,h, whose second term is constant over s and cancels in
    /// the softmax; Σ_s p_s v_s = W_v,h (Σ_s p_s x_s) + b_v,h since Σ_s p_s = 1. The result is
    /// the same attention, computed with batched products over (M, h, d) instead of
    /// elementwise work over (M, S, d) per projection.
    /// `mode` only picks the kernels (attention dropout is the caller's).
    pub fn forward(&self, query: &Tensor, kv: &Tensor, bias: &Tensor, mode: &Mode) -> Result<Tensor> {
        let (m, _, d) = kv.dims3()?;
        let (h, dh) = (self.heads, d / self.heads);
        let per_head = |w: &Tensor| w.reshape((h, dh, d)); // rows of W grouped by head
        let q = self.q.forward(query)?.reshape((m, h, dh))?.transpose(0, 1)?.contiguous()?; // (h, M, dh)
        let q_folded = q.matmul(&per_head(self.k.weight())?)?.transpose(0, 1)?.contiguous()?; // (M, h, d)
        let scores = (q_folded.matmul(&kv.transpose(1, 2)?)? * self.scale())?; // (M, h, S)
        let scores = scores.broadcast_add(&bias.unsqueeze(1)?)?;
        let p = if mode.infers() { super::kernels::cpu::ops::softmax_last_dim(&scores)? } else { softmax(&scores, 2)? };
        let context = p.matmul(kv)?.transpose(0, 1)?.contiguous()?; // (h, M, d)
        let out = context.matmul(&per_head(self.v.weight())?.transpose(1, 2)?)?; // (h, M, dh)
        let mut out = out.transpose(0, 1)?.reshape((m, d))?;
        if let Some(b) = self.v.bias() {
            out = out.broadcast_add(b)?;
        }
        self.o.forward(&out)
    }

    /// `query` + [`Attention::forward`] with the fused inference kernels (CPU f32): the same
    /// folded attention, its products written in place by [`super::project`] and its core by
    /// [`super::attend`], the residual added in the output projection.
    fn forward_fused(&self, query: &Tensor, kv: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let q = super::kernels::cpu::project::linear(query, &self.q, None, None)?;
        let q_folded = super::kernels::cpu::project::fold_queries(&q, self.k.weight(), self.heads)?; // (M, h, d)
        let context = super::kernels::cpu::attend::attend(&q_folded, kv, bias, self.scale())?; // (h, M, d)
        let values = super::kernels::cpu::project::head_values(&context, &self.v)?; // (M, d)
        super::kernels::cpu::project::linear(&values, &self.o, Some(query), None)
    }

    /// 1 / √d_h.
    fn scale(&self) -> f64 {
        let d = self.q.weight().dim(0).expect("a d × d weight");
        1.0 / ((d / self.heads) as f64).sqrt()
    }
}

/// One cross-attention layer: x ← LN(x + Dropout(Attn(x, kv))); x ← LN(x + Dropout(FFN(x))).
/// The spatial encoder's NeighborAttention layers and the temporal decoder's layers share it.
#[derive(Debug, Clone)]
pub struct CrossAttentionLayer {
    attention: Attention,
    norm1: Norm,
    ffn: Option<(Linear, Linear)>,
    norm2: Norm,
    dropout: f32,
}

impl CrossAttentionLayer {
    /// A layer of `heads` heads.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig, heads: usize) -> Result<Self> {
        let d = cfg.d_model;
        let ffn = if cfg.ffn_mult == 0 {
            None
        } else {
            let hidden = cfg.ffn_mult * d;
            Some((linear(d, hidden, vb.pp("ffn_in"))?, linear(hidden, d, vb.pp("ffn_out"))?))
        };
        Ok(CrossAttentionLayer {
            attention: Attention::load(vb.pp("attention"), d, heads)?,
            norm1: Norm::load(vb.pp("norm1"), d)?,
            ffn,
            norm2: Norm::load(vb.pp("norm2"), d)?,
            dropout: cfg.dropout,
        })
    }

    /// `x` (M, d) attends over `kv` (M, S, d) with additive `bias` (M, S).
    pub fn forward(&self, x: &Tensor, kv: &Tensor, bias: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        if mode.infers() && super::kernels::cpu::ops::fusable(x) {
            return self.forward_fused(x, kv, bias);
        }
        let a = self.attention.forward(x, kv, bias, mode)?;
        let a = mode.dropout(a, self.dropout)?;
        let x = self.norm1.forward(&(x + a)?, mode)?;
        let Some((fin, fout)) = &self.ffn else { return Ok(x) };
        let f = fout.forward(&apply_leaky(fin, &x)?)?;
        let f = mode.dropout(f, self.dropout)?;
        self.norm2.forward(&(x + f)?, mode)
    }

    /// [`CrossAttentionLayer::forward`] for inference with the fused kernels (CPU f32): biases
    /// and residuals added inside the products, the activation in the same pass.
    fn forward_fused(&self, x: &Tensor, kv: &Tensor, bias: &Tensor) -> Result<Tensor> {
        let x = self.norm1.forward(&self.attention.forward_fused(x, kv, bias)?, &Mode::Infer)?;
        let Some((fin, fout)) = &self.ffn else { return Ok(x) };
        let hidden = super::kernels::cpu::project::linear(&x, fin, None, Some(LEAKY_SLOPE))?;
        self.norm2.forward(&super::kernels::cpu::project::linear(&hidden, fout, Some(&x), None)?, &Mode::Infer)
    }
}

/// Stage 1: tokenizers, additive composition and stacked NeighborAttention layers → one ego
/// embedding per scene-step. Each tokenizer φ = Dropout(LeakyReLU(W x + b)) into d_model is
/// held as its linear layer; activation and dropout are applied where the token types are
/// composed (`SpatialEncoder::token_types`).
#[derive(Debug, Clone)]
pub struct SpatialEncoder {
    /// φ_kin of every actor (ego, neighbours, pedestrians): shared across contexts.
    agent: Linear,
    /// φ_kin of lane segments (length, turn class).
    lane: Linear,
    /// φ_kin of stop lines (length).
    stop: Linear,
    /// φ_sig of stop lines (canonical state one-hot).
    signal: Linear,
    /// Type-specific φ_pose.
    pose_neighbor: Linear,
    pose_pedestrian: Linear,
    pose_lane: Linear,
    pose_stop: Linear,
    /// Dropout probability of every tokenizer, training only.
    dropout: f32,
    layers: Vec<CrossAttentionLayer>,
}

impl SpatialEncoder {
    /// The encoder of `cfg`.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let lane_desc = LANE_TOKEN - POSE_FEATURES;
        let stop_desc = STOP_TOKEN - POSE_FEATURES - SIGNAL_STATES.len();
        let layers = (0..cfg.spatial_layers)
            .map(|i| CrossAttentionLayer::load(vb.pp(format!("layer{i}")), cfg, cfg.spatial_heads))
            .collect::<Result<_>>()?;
        let tokenizer = |name: &str, inputs: usize| linear(inputs, cfg.d_model, vb.pp(name));
        Ok(SpatialEncoder {
            agent: tokenizer("phi_agent", AGENT_FEATURES)?,
            lane: tokenizer("phi_lane", lane_desc)?,
            stop: tokenizer("phi_stop", stop_desc)?,
            signal: tokenizer("phi_sig", SIGNAL_STATES.len())?,
            pose_neighbor: tokenizer("pose_neighbor", POSE_FEATURES)?,
            pose_pedestrian: tokenizer("pose_pedestrian", POSE_FEATURES)?,
            pose_lane: tokenizer("pose_lane", POSE_FEATURES)?,
            pose_stop: tokenizer("pose_stop", POSE_FEATURES)?,
            dropout: cfg.dropout,
            layers,
        })
    }

    /// φ_kin(ego) (M, d) and the keys/values [φ_kin(ego); tokens] (M, S, d), each token the sum
    /// of its type's tokenizers in [`SpatialEncoder::token_types`]' order (which is also the
    /// order their dropout masks are drawn in).
    fn tokens(&self, scene: &SceneTensors, mode: &mut Mode) -> Result<(Tensor, Tensor)> {
        let mut embedded = Vec::with_capacity(5);
        for ty in self.token_types(scene) {
            let mut sum: Option<Tensor> = None;
            for part in &ty.parts {
                let x = ty.tokens.narrow(D::Minus1, part.columns.start, part.columns.len())?.contiguous()?;
                let e = mode.dropout(apply_leaky(part.linear, &x)?, self.dropout)?;
                sum = Some(match sum {
                    Some(s) => (s + e)?,
                    None => e,
                });
            }
            embedded.push(sum.expect("every token type has a part"));
        }
        let ego = embedded[0].clone();
        embedded[0] = ego.unsqueeze(1)?;
        Ok((ego, Tensor::cat(&embedded, 1)?))
    }

    /// The token types in slot order (ego, neighbours, pedestrians, lanes, stop lines), each
    /// with the columns its tokenizers read: the composite path and the fused kernel both
    /// compose from this one description.
    fn token_types<'a>(&'a self, scene: &'a SceneTensors) -> [TokenType<'a>; 5] {
        let p = POSE_FEATURES;
        let part = |columns: Range<usize>, linear: &'a Linear| Part { columns, linear };
        let actor = |tokens, pose| TokenType { tokens, parts: vec![part(p..p + AGENT_FEATURES, &self.agent), part(0..p, pose)] };
        let stop_desc = p..STOP_TOKEN - SIGNAL_STATES.len();
        [
            TokenType { tokens: &scene.ego, parts: vec![part(0..AGENT_FEATURES, &self.agent)] },
            actor(&scene.neighbors, &self.pose_neighbor),
            actor(&scene.pedestrians, &self.pose_pedestrian),
            TokenType { tokens: &scene.lanes, parts: vec![part(p..LANE_TOKEN, &self.lane), part(0..p, &self.pose_lane)] },
            TokenType {
                tokens: &scene.stop_lines,
                parts: vec![
                    part(stop_desc.clone(), &self.stop),
                    part(0..p, &self.pose_stop),
                    part(stop_desc.end..STOP_TOKEN, &self.signal),
                ],
            },
        ]
    }

    /// e = NeighborAttention^L(φ_kin(ego), [φ_kin(ego); tokens]) for M scene-steps → (M, d).
    /// The ego's own token is always a key, so a scene with no other token is well defined.
    pub fn forward(&self, scene: &SceneTensors, mode: &mut Mode) -> Result<Tensor> {
        let (ego, kv) = if mode.infers() && super::kernels::cpu::ops::fusable(&scene.ego) {
            let kv = super::kernels::cpu::tokenize::compose(&self.token_types(scene), &scene.key_bias, LEAKY_SLOPE)?;
            (kv.narrow(1, 0, 1)?.squeeze(1)?.contiguous()?, kv)
        } else {
            self.tokens(scene, mode)?
        };
        let mut x = ego;
        for layer in &self.layers {
            x = layer.forward(&x, &kv, &scene.key_bias, mode)?;
        }
        Ok(x)
    }
}

/// Stage 2: the latest embedding queries the history embeddings, to which the learned
/// relative-position embedding RPE(Δx, Δy, sin Δθ, cos Δθ, Δt) is added (so it enters both
/// keys and values).
#[derive(Debug, Clone)]
pub struct TemporalDecoder {
    rpe_in: Linear,
    rpe_out: Linear,
    layers: Vec<CrossAttentionLayer>,
}

impl TemporalDecoder {
    /// The decoder of `cfg`.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        let d = cfg.d_model;
        let layers = (0..cfg.temporal_layers)
            .map(|i| CrossAttentionLayer::load(vb.pp(format!("layer{i}")), cfg, cfg.temporal_heads))
            .collect::<Result<_>>()?;
        Ok(TemporalDecoder { rpe_in: linear(RPE_FEATURES, d, vb.pp("rpe_in"))?, rpe_out: linear(d, d, vb.pp("rpe_out"))?, layers })
    }

    /// RPE^{t,τ} for (Q, W, RPE_FEATURES) relative poses → (Q, W, d).
    pub fn rpe(&self, relative: &Tensor) -> Result<Tensor> {
        apply(&self.rpe_out, &apply_leaky(&self.rpe_in, relative)?)
    }

    /// `query` (Q, d) = e_t; `history` (Q, W, d) = e_τ newest first; `relative` (Q, W, 5);
    /// `bias` (Q, W) → h_t (Q, d).
    pub fn forward(&self, query: &Tensor, history: &Tensor, relative: &Tensor, bias: &Tensor, mode: &mut Mode) -> Result<Tensor> {
        let kv = if mode.infers() && super::kernels::cpu::ops::fusable(relative) {
            // The first layer fused with the bias and activation (masked steps stay 0: their
            // keys never count), the second with the bias and the history.
            let part = Part { columns: 0..RPE_FEATURES, linear: &self.rpe_in };
            let hidden = super::kernels::cpu::tokenize::compose(&[TokenType { tokens: relative, parts: vec![part] }], bias, LEAKY_SLOPE)?;
            super::kernels::cpu::project::linear(&hidden, &self.rpe_out, Some(history), None)?
        } else {
            (history + self.rpe(relative)?)?
        };
        let mut x = query.clone();
        for layer in &self.layers {
            x = layer.forward(&x, &kv, bias, mode)?;
        }
        Ok(x)
    }
}

/// The GMM head: a separate mixture-logit layer, and per mode a mean (μx, μy) and diagonal
/// log-scales (log σx, log σy) of the next displacement in the current ego frame, metres.
#[derive(Debug, Clone)]
pub struct GmmHead {
    logits: Linear,
    params: Linear,
    mixtures: usize,
    log_sigma_range: (f64, f64),
}

impl GmmHead {
    /// K = `cfg.mixtures` modes.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        Ok(GmmHead {
            logits: linear(cfg.d_model, cfg.mixtures, vb.pp("logits"))?,
            params: linear(cfg.d_model, 4 * cfg.mixtures, vb.pp("params"))?,
            mixtures: cfg.mixtures,
            log_sigma_range: cfg.log_sigma_range,
        })
    }

    /// The mixture of every row of `h` (Q, d).
    pub fn forward(&self, h: &Tensor) -> Result<Gmm> {
        let q = h.dim(0)?;
        let logits = self.logits.forward(h)?;
        let params = self.params.forward(h)?.reshape((q, self.mixtures, 4))?;
        let mu = params.narrow(2, 0, 2)?;
        let (lo, hi) = self.log_sigma_range;
        let log_sigma = params.narrow(2, 2, 2)?.clamp(lo, hi)?;
        Ok(Gmm { logits, mu, log_sigma })
    }
}

/// The PhaseShift backbone.
#[derive(Debug, Clone)]
pub struct PhaseShift {
    /// Its configuration.
    pub config: ModelConfig,
    /// Stage 1.
    pub spatial: SpatialEncoder,
    /// Stage 2.
    pub temporal: TemporalDecoder,
    /// The output distribution.
    pub head: GmmHead,
    device: Device,
    dtype: DType,
}

impl PhaseShift {
    /// The backbone of `cfg` with its weights under `vb`.
    pub fn load(vb: VarBuilder, cfg: &ModelConfig) -> Result<Self> {
        cfg.validate()?;
        Ok(PhaseShift {
            config: cfg.clone(),
            spatial: SpatialEncoder::load(vb.pp("spatial"), cfg)?,
            temporal: TemporalDecoder::load(vb.pp("temporal"), cfg)?,
            head: GmmHead::load(vb.pp("head"), cfg)?,
            device: vb.device().clone(),
            dtype: vb.dtype(),
        })
    }

    /// A freshly initialised backbone and the [`VarMap`] holding its weights. The
    /// initialisation is deterministic for `seed` (candle's CPU generator cannot be seeded):
    /// every linear weight and bias is drawn from U(−1/√fan_in, 1/√fan_in) in name order,
    /// layer norms start at (1, 0).
    pub fn init(cfg: &ModelConfig, seed: u64, dtype: DType, device: &Device) -> Result<(Self, VarMap)> {
        let varmap = VarMap::new();
        let model = Self::load(VarBuilder::from_varmap(&varmap, dtype, device), cfg)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let vars = varmap.data().lock().expect("varmap lock");
        let mut names: Vec<&String> = vars.keys().collect();
        names.sort();
        let fan_in = |name: &str| -> usize {
            let weight = name.rsplit_once('.').map(|(p, _)| format!("{p}.weight")).unwrap_or_default();
            vars.get(&weight).and_then(|w| w.dims().get(1).copied()).unwrap_or(1)
        };
        for name in names {
            if name.contains(".norm") {
                continue;
            }
            let var: &Var = &vars[name];
            let bound = 1.0 / (fan_in(name) as f64).sqrt();
            let values: Vec<f64> = (0..var.elem_count()).map(|_| rng.random_range(-bound..bound)).collect();
            var.set(&Tensor::from_vec(values, var.shape(), device)?.to_dtype(dtype)?)?;
        }
        drop(vars);
        Ok((model, varmap))
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The weights' dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// Teacher-forced forward pass: the predicted mixture of every query of `batch`.
    pub fn forward(&self, batch: &Batch, mode: &mut Mode) -> Result<Gmm> {
        let e = self.spatial.forward(&batch.scene, mode)?;
        let (bq, w) = batch.key_bias.dims2()?;
        let query = e.index_select(&batch.query_index, 0)?;
        let history = e.index_select(&batch.key_index, 0)?.reshape((bq, w, self.config.d_model))?;
        let h = self.temporal.forward(&query, &history, &batch.relative, &batch.key_bias, mode)?;
        self.head.forward(&h)
    }

    /// The masked GMM NLL of `batch`'s targets (mean over valid targets, nats).
    pub fn loss(&self, batch: &Batch, mode: &mut Mode) -> Result<Tensor> {
        self.forward(batch, mode)?.nll(&batch.targets, &batch.target_mask)
    }
}
