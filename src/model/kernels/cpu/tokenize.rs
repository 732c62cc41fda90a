//! The spatial encoder's tokenizers and additive composition, fused for inference: every
//! present token's embedding Σ_parts LeakyReLU(W_part x[part] + b_part) (φ_kin + φ_pose, + φ_sig
//! for stop lines) is written straight into its slot of the key/value tensor.
//!
//! The composite form runs, per token type, a product of k ≤ 10 inputs per part, a bias and
//! activation pass, a sum and a narrow-and-copy, and then concatenates the types: six passes
//! over (M, S, d) where this makes one, and absent tokens (masked in attention, so their
//! values never count) are left at zero instead of computed. The temporal decoder's
//! relative-position embedding uses it for its first layer too.

use std::ops::Range;

use candle_core::{Result, Tensor};
use candle_nn::Linear;

use crate::model::batch::MASKED;

/// One tokenizer over some columns of a token: LeakyReLU(W x[columns] + b).
pub(in crate::model) struct Part<'a> {
    /// The columns of the token row it reads.
    pub columns: Range<usize>,
    /// Its linear layer (d × columns).
    pub linear: &'a Linear,
}

/// The tokens of one type, (M, n, F) or (M, F) for one per row, and the parts of each token.
pub(in crate::model) struct TokenType<'a> {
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

/// One token type on the host: its raw tokens, n per row of `features` columns, and parts.
struct HostType {
    x: Vec<f32>,
    n: usize,
    features: usize,
    parts: Vec<HostPart>,
}

/// The key/value tensor (M, S, d) of the types in slot order, S = `key_bias`' width; slot s of
/// row m is 0 where `key_bias` masks it. f32 on the CPU.
pub(in crate::model) fn compose(types: &[TokenType<'_>], key_bias: &Tensor, slope: f64) -> Result<Tensor> {
    let (m, slots) = key_bias.dims2()?;
    let d = types.first().and_then(|t| t.parts.first()).map_or(0, |p| p.linear.weight().dim(0).unwrap_or(0));
    let bias = key_bias.flatten_all()?.to_vec1::<f32>()?;
    let types = types.iter().map(|ty| host_type(ty, d)).collect::<Result<Vec<_>>>()?;
    let present = types.iter().map(|t| t.n).sum::<usize>();
    if present != slots {
        candle_core::bail!("{present} token slots for a mask of {slots}");
    }
    if let Some(ty) = types.iter().find(|t| t.x.len() != m * t.n * t.features) {
        candle_core::bail!("{} token values for {m} rows of {} × {}", ty.x.len(), ty.n, ty.features);
    }
    let out = compose_rows(&types, &bias, Rows { m, slots, d }, slope as f32);
    Tensor::from_vec(out, (m, slots, d), key_bias.device())
}

/// The host copy of one token type, with its parts checked against its width and d.
fn host_type(ty: &TokenType<'_>, d: usize) -> Result<HostType> {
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
            if p.columns.end > features || weight_t.len() != p.columns.len() * d || bias.len() != d {
                candle_core::bail!("a part reads columns {:?} of {features} into {d}", p.columns);
            }
            Ok(HostPart { columns: p.columns.clone(), weight_t, bias })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(HostType { x: ty.tokens.flatten_all()?.to_vec1::<f32>()?, n, features, parts })
}

/// The output's dimensions: rows, slots per row (all types' tokens), width.
#[derive(Clone, Copy)]
struct Rows {
    m: usize,
    slots: usize,
    d: usize,
}

/// The AVX2 kernel where the CPU and d allow, else [`compose_body`].
fn compose_rows(types: &[HostType], bias: &[f32], at: Rows, slope: f32) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if avx2::available(at.d) {
        // SAFETY: `available` checked AVX2, FMA and d; `compose` checked the types' sizes.
        return unsafe { avx2::compose(types, bias, at, slope) };
    }
    compose_body(types, bias, at, slope)
}

/// Walks every slot in output order, appending it to the output zeroed and calling
/// `f(token, parts, embedding)` on the present ones: each slot is written once, while in
/// cache.
#[inline(always)]
fn for_each_present(types: &[HostType], bias: &[f32], at: Rows, mut f: impl FnMut(&[f32], &[HostPart], &mut [f32])) -> Vec<f32> {
    let Rows { m, slots, d } = at;
    let mut out = Vec::with_capacity(m * slots * d);
    for row in 0..m {
        let mut slot = row * slots;
        for ty in types {
            for token in ty.x[row * ty.n * ty.features..][..ty.n * ty.features].chunks_exact(ty.features) {
                let start = out.len();
                out.resize(start + d, 0.0);
                if bias[slot] != MASKED {
                    f(token, &ty.parts, &mut out[start..]);
                }
                slot += 1;
            }
        }
    }
    out
}

/// One token at a time, one part at a time, axpy over d per input column.
fn compose_body(types: &[HostType], bias: &[f32], at: Rows, slope: f32) -> Vec<f32> {
    let mut acc = vec![0f32; at.d];
    for_each_present(types, bias, at, |token, parts, embedding| {
        for part in parts {
            acc.copy_from_slice(&part.bias);
            for (&xj, w) in token[part.columns.clone()].iter().zip(part.weight_t.chunks_exact(at.d)) {
                if xj != 0.0 {
                    acc.iter_mut().zip(w).for_each(|(a, &w)| *a += xj * w);
                }
            }
            embedding.iter_mut().zip(&acc).for_each(|(e, &a)| *e += if a > 0.0 { a } else { a * slope });
        }
    })
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{HostPart, HostType, Rows};

    /// f32 lanes of one register.
    const LANES: usize = 8;
    /// Registers of one block of d kept in flight (64 floats).
    const BLOCK: usize = 8;

    /// Whether this CPU has AVX2 and FMA and d fills whole registers.
    pub fn available(d: usize) -> bool {
        d.is_multiple_of(LANES) && is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }

    /// [`super::compose_body`] with each token's embedding held in registers, 64 floats of d
    /// at a time, across all its parts and input columns.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; d is a multiple of 8.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn compose(types: &[HostType], bias: &[f32], at: Rows, slope: f32) -> Vec<f32> {
        let d = at.d;
        assert!(bias.len() == at.m * at.slots);
        assert!(types.iter().all(|t| {
            t.parts.iter().all(|p| p.columns.end <= t.features && p.bias.len() == d && p.weight_t.len() == p.columns.len() * d)
        }));
        super::for_each_present(types, bias, at, |token, parts, embedding| {
            let mut start = 0;
            while start < d {
                // SAFETY (both): the assertions bound every offset below start + 8 · R ≤ d.
                start += unsafe {
                    if d - start >= BLOCK * LANES {
                        block::<BLOCK>(token, parts, start, slope, embedding)
                    } else {
                        block::<1>(token, parts, start, slope, embedding)
                    }
                };
            }
        })
    }

    /// Floats start..start + 8R of one token's embedding: Σ_parts LeakyReLU(b + Σ_j x_j W_j).
    /// Returns 8R.
    ///
    /// # Safety
    /// As [`compose`]; start + 8R ≤ d.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block<const R: usize>(token: &[f32], parts: &[HostPart], start: usize, slope: f32, embedding: &mut [f32]) -> usize {
        let d = embedding.len();
        let (zero, slope) = (_mm256_setzero_ps(), _mm256_set1_ps(slope));
        let mut sum = [zero; R];
        for part in parts {
            let bias = part.bias[start..][..R * LANES].as_ptr();
            // SAFETY: `bias` holds R · 8 floats.
            let mut acc: [__m256; R] = std::array::from_fn(|r| unsafe { _mm256_loadu_ps(bias.add(r * LANES)) });
            for (j, &xj) in token[part.columns.clone()].iter().enumerate() {
                if xj == 0.0 {
                    continue;
                }
                let (xj, w) = (_mm256_set1_ps(xj), part.weight_t[j * d + start..][..R * LANES].as_ptr());
                for (r, a) in acc.iter_mut().enumerate() {
                    // SAFETY: `w` holds R · 8 floats.
                    *a = _mm256_fmadd_ps(xj, unsafe { _mm256_loadu_ps(w.add(r * LANES)) }, *a);
                }
            }
            for (s, a) in sum.iter_mut().zip(acc) {
                // LeakyReLU(a) = max(a, 0) + slope · min(a, 0).
                *s = _mm256_add_ps(*s, _mm256_fmadd_ps(slope, _mm256_min_ps(a, zero), _mm256_max_ps(a, zero)));
            }
        }
        let dst = embedding[start..][..R * LANES].as_mut_ptr();
        for (r, s) in sum.iter().enumerate() {
            // SAFETY: `dst` holds R · 8 floats.
            unsafe { _mm256_storeu_ps(dst.add(r * LANES), *s) };
        }
        R * LANES
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The kernel this CPU runs equals the portable one, masked slots stay zero and present
    /// ones do not, and a d that is not a whole number of 64-float blocks is covered.
    #[test]
    fn dispatched_composition_equals_the_portable_one() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for d in [8, 72, 64] {
            let (m, features) = (3, 7);
            let mut part = |columns: Range<usize>| HostPart {
                weight_t: (0..columns.len() * d).map(|_| rng.random_range(-1.0..1.0)).collect(),
                bias: (0..d).map(|_| rng.random_range(-1.0..1.0)).collect(),
                columns,
            };
            let parts = (vec![part(0..3)], vec![part(0..3), part(3..7)]);
            let mut ty = |n: usize, parts: Vec<HostPart>| HostType {
                x: (0..m * n * features).map(|i| if i % 5 == 0 { 0.0 } else { rng.random_range(-2.0..2.0) }).collect(),
                n,
                features,
                parts,
            };
            let types = [ty(1, parts.0), ty(4, parts.1)];
            let at = Rows { m, slots: 5, d };
            let bias: Vec<f32> = (0..m * at.slots).map(|i| if i % 4 == 3 { MASKED } else { 0.0 }).collect();
            let fast = compose_rows(&types, &bias, at, 0.01);
            let slow = compose_body(&types, &bias, at, 0.01);
            assert_eq!((fast.len(), slow.len()), (m * at.slots * d, m * at.slots * d));
            let worst = fast.iter().zip(&slow).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(worst < 1e-5, "d {d}: differs by {worst}");
            for (i, &b) in bias.iter().enumerate() {
                let zero = fast[i * d..][..d].iter().all(|&v| v == 0.0);
                assert_eq!(zero, b == MASKED, "slot {i}");
            }
        }
    }
}
