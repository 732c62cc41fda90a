//! The spatial encoder's tokenizers and additive composition, fused for inference: every
//! present token's embedding Σ_parts LeakyReLU(W_part x[part] + b_part) (φ_kin + φ_pose, + φ_sig
//! for stop lines) is written straight into its slot of the key/value tensor.
//!
//! The composite form runs, per token type, a product of k ≤ 10 inputs per part, a bias and
//! activation pass, a sum and a narrow-and-copy, and then concatenates the types: six passes
//! over (M, S, d) where this makes one, and absent tokens (masked in attention, so their
//! values never count) are left at zero instead of computed.

use std::ops::Range;

use candle_core::{Result, Tensor};
use candle_nn::Linear;

use super::batch::MASKED;

/// One tokenizer over some columns of a token: LeakyReLU(W x[columns] + b).
pub(super) struct Part<'a> {
    /// The columns of the token row it reads.
    pub columns: Range<usize>,
    /// Its linear layer (d × columns).
    pub linear: &'a Linear,
}

/// The tokens of one type, (M, n, F) or (M, F) for one per row, and the parts of each token.
pub(super) struct TokenType<'a> {
    /// The raw tokens.
    pub tokens: &'a Tensor,
    /// Summed into each token's embedding.
    pub parts: Vec<Part<'a>>,
}

/// A part's weights on the host, transposed so that each input column is a row of d.
struct HostPart {
    columns: Range<usize>,
    weight_t: Vec<f32>,
    bias: Vec<f32>,
}

/// The key/value tensor (M, S, d) of the types in slot order, S = `key_bias`' width; slot s of
/// row m is 0 where `key_bias` masks it. f32 on the CPU.
pub(super) fn compose(types: &[TokenType<'_>], key_bias: &Tensor, slope: f64) -> Result<Tensor> {
    let (m, slots) = key_bias.dims2()?;
    let d = types.first().and_then(|t| t.parts.first()).map_or(0, |p| p.linear.weight().dim(0).unwrap_or(0));
    let bias = key_bias.flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0f32; m * slots * d];
    let mut first_slot = 0;
    for ty in types {
        let (n, features) = match ty.tokens.dims() {
            [_, f] => (1, *f),
            [_, n, f] => (*n, *f),
            dims => candle_core::bail!("tokens of shape {dims:?}"),
        };
        let parts = ty
            .parts
            .iter()
            .map(|p| {
                let weight_t = p.linear.weight().t()?.flatten_all()?.to_vec1::<f32>()?;
                let bias = match p.linear.bias() {
                    Some(b) => b.to_vec1::<f32>()?,
                    None => vec![0.0; d],
                };
                if p.columns.end > features || weight_t.len() != p.columns.len() * d {
                    candle_core::bail!("a part reads columns {:?} of {features}", p.columns);
                }
                Ok(HostPart { columns: p.columns.clone(), weight_t, bias })
            })
            .collect::<Result<Vec<_>>>()?;
        let x = ty.tokens.flatten_all()?.to_vec1::<f32>()?;
        let at = Slots { m, slots, first: first_slot, n, features, d };
        compose_type(&x, &parts, &bias, at, slope as f32, &mut out);
        first_slot += n;
    }
    if first_slot != slots {
        candle_core::bail!("{first_slot} token slots for a mask of {slots}");
    }
    Tensor::from_vec(out, (m, slots, d), key_bias.device())
}

/// Where one token type's slots sit.
#[derive(Clone, Copy)]
struct Slots {
    m: usize,
    slots: usize,
    first: usize,
    n: usize,
    features: usize,
    d: usize,
}

/// [`compose_body`] for AVX2 where the CPU has it (the axpy loops vectorise 8 wide).
fn compose_type(x: &[f32], parts: &[HostPart], bias: &[f32], at: Slots, slope: f32, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked just above.
        return unsafe { compose_avx2(x, parts, bias, at, slope, out) };
    }
    compose_body(x, parts, bias, at, slope, out)
}

/// [`compose_body`] compiled for AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn compose_avx2(x: &[f32], parts: &[HostPart], bias: &[f32], at: Slots, slope: f32, out: &mut [f32]) {
    compose_body(x, parts, bias, at, slope, out)
}

#[inline(always)]
fn compose_body(x: &[f32], parts: &[HostPart], bias: &[f32], at: Slots, slope: f32, out: &mut [f32]) {
    let Slots { m, slots, first, n, features, d } = at;
    let mut acc = vec![0f32; d];
    for row in 0..m {
        for t in 0..n {
            let slot = first + t;
            if bias[row * slots + slot] == MASKED {
                continue;
            }
            let token = &x[(row * n + t) * features..][..features];
            let embedding = &mut out[(row * slots + slot) * d..][..d];
            for part in parts {
                acc.copy_from_slice(&part.bias);
                for (&xj, w) in token[part.columns.clone()].iter().zip(part.weight_t.chunks_exact(d)) {
                    if xj != 0.0 {
                        acc.iter_mut().zip(w).for_each(|(a, &w)| *a += xj * w);
                    }
                }
                embedding.iter_mut().zip(&acc).for_each(|(e, &a)| *e += if a > 0.0 { a } else { a * slope });
            }
        }
    }
}
