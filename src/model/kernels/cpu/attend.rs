//! The attention core, fused for inference: for every row m and head h the probabilities
//! p = softmax(scale · q[m, h] · kv[m, s] + bias[m, s]) over the row's slots s, and the context
//! Σ_s p_s kv[m, s], in one pass per row while the row's slots sit in L1.
//!
//! The composite form is two batched products of one tiny matrix per row (whose per-call set-up
//! costs more than their arithmetic at d_model 64) and three (M, H, S) temporaries. On x86-64
//! with AVX2 and FMA (checked at run time) the heads of a row share every load of a slot; other
//! CPUs take a portable loop with the same arithmetic up to rounding.

use candle_core::{CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

use super::ops::contiguous;

/// The fused attention core. `q` (M, H, d) are the queries folded into key space, `kv`
/// (M, S, d) the slots, `bias` (M, S) the additive mask → the contexts (H, M, d), head-major
/// as the value projection consumes them. f32 on the CPU only ([`super::ops::fusable`]); no
/// backward pass.
pub fn attend(q: &Tensor, kv: &Tensor, bias: &Tensor, scale: f64) -> Result<Tensor> {
    q.contiguous()?.apply_op3_no_bwd(&kv.contiguous()?, &bias.contiguous()?, &Attend(scale as f32))
}

struct Attend(f32);

/// Dimensions of an [`attend`] call.
#[derive(Debug, Clone, Copy)]
struct Rows {
    m: usize,
    heads: usize,
    slots: usize,
    d: usize,
}

impl CustomOp3 for Attend {
    fn name(&self) -> &'static str {
        "attend"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, heads, d) = l1.shape().dims3()?;
        let (m_kv, slots, d_kv) = l2.shape().dims3()?;
        if (m_kv, d_kv) != (m, d) || l3.shape().dims() != [m, slots] {
            candle_core::bail!("attend: q {:?}, kv {:?}, bias {:?}", l1.shape(), l2.shape(), l3.shape());
        }
        let (CpuStorage::F32(q), CpuStorage::F32(kv), CpuStorage::F32(bias)) = (s1, s2, s3) else {
            candle_core::bail!("attend: f32 only");
        };
        let (q, kv, bias) = (contiguous(q, l1)?, contiguous(kv, l2)?, contiguous(bias, l3)?);
        let out = attend_rows(q, kv, bias, Rows { m, heads, slots, d }, self.0);
        Ok((CpuStorage::F32(out), Shape::from((heads, m, d))))
    }
}

/// The AVX2 kernel where the CPU and d allow, else the portable one.
fn attend_rows(q: &[f32], kv: &[f32], bias: &[f32], shape: Rows, scale: f32) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    if avx2::available(shape.d) {
        // SAFETY: `available` checked AVX2 and FMA, and the slices have the lengths of `shape`.
        return unsafe { avx2::attend_rows(q, kv, bias, shape, scale) };
    }
    portable(q, kv, bias, shape, scale)
}

/// One row and head at a time.
fn portable(q: &[f32], kv: &[f32], bias: &[f32], shape: Rows, scale: f32) -> Vec<f32> {
    let Rows { m, heads, slots, d } = shape;
    let mut out = vec![0f32; heads * m * d];
    let mut p = vec![0f32; slots];
    for row in 0..m {
        let keys = &kv[row * slots * d..][..slots * d];
        for head in 0..heads {
            let query = &q[(row * heads + head) * d..][..d];
            for ((score, key), &b) in p.iter_mut().zip(keys.chunks_exact(d)).zip(&bias[row * slots..][..slots]) {
                *score = query.iter().zip(key).map(|(x, y)| x * y).sum::<f32>() * scale + b;
            }
            softmax_in_place(&mut p);
            let context = &mut out[(head * m + row) * d..][..d];
            for (&weight, key) in p.iter().zip(keys.chunks_exact(d)).filter(|(w, _)| **w != 0.0) {
                context.iter_mut().zip(key).for_each(|(c, &k)| *c += weight * k);
            }
        }
    }
    out
}

/// Softmax of one row of scores, in place. A masked slot (bias −1e9) gets exactly 0.
#[inline]
fn softmax_in_place(scores: &mut [f32]) {
    let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0f32;
    for v in scores.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    scores.iter_mut().for_each(|v| *v /= sum);
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::Rows;

    /// f32 lanes of one register.
    const LANES: usize = 8;

    /// Whether this CPU has AVX2 and FMA and d fills whole registers.
    pub fn available(d: usize) -> bool {
        d.is_multiple_of(LANES) && is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")
    }

    /// The heads of each row in groups of up to four, which share every load of a slot.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; d is a multiple of 8.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn attend_rows(q: &[f32], kv: &[f32], bias: &[f32], shape: Rows, scale: f32) -> Vec<f32> {
        let Rows { m, heads, slots, d } = shape;
        assert!(q.len() == m * heads * d && kv.len() == m * slots * d && bias.len() == m * slots && d % LANES == 0);
        let mut out = vec![0f32; heads * m * d];
        let mut scratch = Scratch { p: vec![0f32; 4 * slots], live: Vec::with_capacity(slots) };
        for row in 0..m {
            let mut head = 0;
            while head < heads {
                let at = Group { row, head, shape };
                // SAFETY (all three): the lengths were asserted above, the features are ours.
                head += unsafe {
                    match heads - head {
                        1 => group::<1>(q, kv, bias, scale, at, &mut scratch, &mut out),
                        2 | 3 => group::<2>(q, kv, bias, scale, at, &mut scratch, &mut out),
                        _ => group::<4>(q, kv, bias, scale, at, &mut scratch, &mut out),
                    }
                };
            }
        }
        out
    }

    /// Where a group of heads of one row sits.
    #[derive(Clone, Copy)]
    struct Group {
        row: usize,
        head: usize,
        shape: Rows,
    }

    /// Per-call buffers: the probabilities of up to four heads, the slots any of them attends.
    struct Scratch {
        p: Vec<f32>,
        live: Vec<usize>,
    }

    /// `G` heads of one row: scores with one accumulator register per head over d, the
    /// softmax, then per 8 lanes of d the probability-weighted sum over the attended slots.
    /// Returns `G`.
    ///
    /// # Safety
    /// As [`attend_rows`], whose assertion bounds every pointer here.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn group<const G: usize>(
        q: &[f32],
        kv: &[f32],
        bias: &[f32],
        scale: f32,
        at: Group,
        scratch: &mut Scratch,
        out: &mut [f32],
    ) -> usize {
        let Rows { m, heads, slots, d } = at.shape;
        let queries = q[(at.row * heads + at.head) * d..][..G * d].as_ptr();
        let keys = kv[at.row * slots * d..][..slots * d].as_ptr();
        let bias = &bias[at.row * slots..][..slots];
        let (p, live) = (&mut scratch.p[..G * slots], &mut scratch.live);
        let chunks = d / LANES;
        let mut s = 0;
        while s < slots {
            // SAFETY (both): s + P ≤ slots, so the slots read are this row's.
            s += unsafe {
                if s + 2 <= slots {
                    scores::<G, 2>(queries, keys, d, s, scale, bias, p)
                } else {
                    scores::<G, 1>(queries, keys, d, s, scale, bias, p)
                }
            };
        }
        p.chunks_exact_mut(slots).for_each(|row| softmax(row));
        live.clear();
        live.extend((0..slots).filter(|&s| (0..G).any(|g| p[g * slots + s] != 0.0)));
        let mut c = 0;
        while c < chunks {
            let first = ((at.head * m + at.row) * d + c * LANES, m * d);
            // SAFETY (both): c + C ≤ chunks, so the lanes read and written are this row's.
            c += unsafe {
                if c + 2 <= chunks {
                    context::<G, 2>(keys, d, c, live, (p, slots), &mut out[first.0..], first.1)
                } else {
                    context::<G, 1>(keys, d, c, live, (p, slots), &mut out[first.0..], first.1)
                }
            };
        }
        G
    }

    /// Scores of slots s..s+P for the `G` heads: 2 G independent accumulator chains, each
    /// query chunk loaded once for the P slots. Returns P.
    ///
    /// # Safety
    /// `queries` holds G · d floats, `keys` the row's S · d; s + P ≤ S = `bias.len()`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn scores<const G: usize, const P: usize>(
        queries: *const f32,
        keys: *const f32,
        d: usize,
        s: usize,
        scale: f32,
        bias: &[f32],
        p: &mut [f32],
    ) -> usize {
        let slots = bias.len();
        let mut acc = [[_mm256_setzero_ps(); P]; G];
        for c in 0..d / LANES {
            let mut k = [_mm256_setzero_ps(); P];
            for (j, kj) in k.iter_mut().enumerate() {
                // SAFETY: slot s + j < S and c · 8 + 8 ≤ d.
                *kj = unsafe { _mm256_loadu_ps(keys.add((s + j) * d + c * LANES)) };
            }
            for (g, a) in acc.iter_mut().enumerate() {
                // SAFETY: head g < G and c · 8 + 8 ≤ d.
                let q = unsafe { _mm256_loadu_ps(queries.add(g * d + c * LANES)) };
                for j in 0..P {
                    a[j] = _mm256_fmadd_ps(q, k[j], a[j]);
                }
            }
        }
        for (g, a) in acc.iter().enumerate() {
            for (j, &v) in a.iter().enumerate() {
                p[g * slots + s + j] = horizontal_sum(v) * scale + bias[s + j];
            }
        }
        P
    }

    /// Lanes of chunks c..c+C of the `G` heads' contexts: Σ over the attended slots of
    /// p_s · key_s, G · C independent chains, each probability broadcast once for the C chunks.
    /// `out` starts at head 0, chunk c of this row; heads are `head_stride` apart. Returns C.
    ///
    /// # Safety
    /// `keys` holds the row's S · d floats; c + C ≤ d / 8; every slot in `live` is < S.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn context<const G: usize, const C: usize>(
        keys: *const f32,
        d: usize,
        c: usize,
        live: &[usize],
        (p, slots): (&[f32], usize),
        out: &mut [f32],
        head_stride: usize,
    ) -> usize {
        let mut acc = [[_mm256_setzero_ps(); C]; G];
        for &s in live {
            let mut k = [_mm256_setzero_ps(); C];
            for (j, kj) in k.iter_mut().enumerate() {
                // SAFETY: s < S and (c + j) · 8 + 8 ≤ d.
                *kj = unsafe { _mm256_loadu_ps(keys.add(s * d + (c + j) * LANES)) };
            }
            for (g, a) in acc.iter_mut().enumerate() {
                let w = _mm256_set1_ps(p[g * slots + s]);
                for j in 0..C {
                    a[j] = _mm256_fmadd_ps(w, k[j], a[j]);
                }
            }
        }
        for (g, a) in acc.iter().enumerate() {
            let dst = &mut out[g * head_stride..][..C * LANES];
            for (j, &v) in a.iter().enumerate() {
                // SAFETY: `dst` holds C · 8 floats.
                unsafe { _mm256_storeu_ps(dst.as_mut_ptr().add(j * LANES), v) };
            }
        }
        C
    }

    /// [`softmax_in_place`] 8 lanes at a time with [`exp`]; the tail takes the scalar path.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn softmax(scores: &mut [f32]) {
        let full = scores.len() / LANES * LANES;
        let (body, tail) = scores.split_at_mut(full);
        let mut max = _mm256_set1_ps(f32::NEG_INFINITY);
        for chunk in body.chunks_exact(LANES) {
            // SAFETY: `chunk` holds 8 floats.
            max = _mm256_max_ps(max, unsafe { _mm256_loadu_ps(chunk.as_ptr()) });
        }
        let mut lanes = [0f32; LANES];
        // SAFETY: `lanes` holds 8 floats.
        unsafe { _mm256_storeu_ps(lanes.as_mut_ptr(), max) };
        let max = lanes.iter().chain(tail.iter()).copied().fold(f32::NEG_INFINITY, f32::max);
        let (shift, mut sum) = (_mm256_set1_ps(max), _mm256_setzero_ps());
        for chunk in body.chunks_exact_mut(LANES) {
            // SAFETY: `chunk` holds 8 floats.
            let e = exp(_mm256_sub_ps(unsafe { _mm256_loadu_ps(chunk.as_ptr()) }, shift));
            sum = _mm256_add_ps(sum, e);
            unsafe { _mm256_storeu_ps(chunk.as_mut_ptr(), e) };
        }
        let mut total = horizontal_sum(sum);
        for v in tail.iter_mut() {
            *v = (*v - max).exp();
            total += *v;
        }
        let inverse = _mm256_set1_ps(1.0 / total);
        for chunk in body.chunks_exact_mut(LANES) {
            // SAFETY: `chunk` holds 8 floats.
            unsafe { _mm256_storeu_ps(chunk.as_mut_ptr(), _mm256_mul_ps(_mm256_loadu_ps(chunk.as_ptr()), inverse)) };
        }
        tail.iter_mut().for_each(|v| *v /= total);
    }

    /// e^x per lane for x ≤ 0 (shifted scores): Cephes' single-precision range reduction
    /// x = n ln 2 + r and degree-6 polynomial (relative error about 2e-7); lanes below −87 (a
    /// masked slot's −1e9) are exactly 0, as `expf` gives.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn exp(x: __m256) -> __m256 {
        let underflow = _mm256_cmp_ps::<_CMP_LT_OQ>(x, _mm256_set1_ps(-87.0));
        let x = _mm256_max_ps(x, _mm256_set1_ps(-87.0));
        let n = _mm256_floor_ps(_mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), _mm256_set1_ps(0.5)));
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
        let mut y = _mm256_set1_ps(1.987_569_1e-4);
        for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
            y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(c));
        }
        let y = _mm256_add_ps(_mm256_fmadd_ps(y, _mm256_mul_ps(r, r), r), _mm256_set1_ps(1.0));
        let pow2n = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127))));
        _mm256_andnot_ps(underflow, _mm256_mul_ps(y, pow2n))
    }

    /// The sum of the 8 lanes.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    fn horizontal_sum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)))
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        /// The vector exp against `f32::exp` over the shifted scores' range, and exactly 0
        /// below it (masked slots).
        #[test]
        fn vector_exp_matches_the_scalar_one() {
            if !available(LANES) {
                return;
            }
            let xs: Vec<f32> =
                (0..8000).map(|i| -90.0 + i as f32 * 0.01125).chain([-1e9, -0.0, 0.0, -1e-3, -5e-8, -2.0, -3.0, -4.0]).collect();
            for chunk in xs.chunks_exact(LANES) {
                let mut got = [0f32; LANES];
                // SAFETY: the CPU has AVX2 and FMA (checked above); both buffers hold 8 floats.
                unsafe { _mm256_storeu_ps(got.as_mut_ptr(), exp(_mm256_loadu_ps(chunk.as_ptr()))) };
                for (&x, &y) in chunk.iter().zip(&got) {
                    let want = if x < -87.0 { 0.0 } else { x.exp() };
                    assert!((y - want).abs() <= 4e-7 * want, "exp({x}) = {y}, not {want}");
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;

    /// The kernel this CPU runs equals the portable one, and both equal the composite
    /// (products, softmax) form, with masked slots and every head-group size.
    #[test]
    fn fused_attention_equals_the_composite_form() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (m, heads, slots, d) in [(5, 4, 7, 16), (3, 2, 5, 32), (4, 3, 6, 8), (2, 5, 9, 24), (3, 4, 4, 12)] {
            let q: Vec<f32> = (0..m * heads * d).map(|_| rng.random_range(-1.0..1.0)).collect();
            let kv: Vec<f32> = (0..m * slots * d).map(|_| rng.random_range(-1.0..1.0)).collect();
            let bias: Vec<f32> = (0..m * slots).map(|i| if i % 3 == 2 { crate::model::batch::MASKED } else { 0.0 }).collect();
            let shape = Rows { m, heads, slots, d };
            let fast = attend_rows(&q, &kv, &bias, shape, 0.5);
            let slow = portable(&q, &kv, &bias, shape, 0.5);
            let t = |v: &[f32], dims: &[usize]| Tensor::from_slice(v, dims, &candle_core::Device::Cpu).unwrap();
            let (qt, kvt, bt) = (t(&q, &[m, heads, d]), t(&kv, &[m, slots, d]), t(&bias, &[m, slots]));
            let scores = (qt.matmul(&kvt.transpose(1, 2).unwrap()).unwrap() * 0.5).unwrap();
            let scores = scores.broadcast_add(&bt.unsqueeze(1).unwrap()).unwrap();
            let p = candle_nn::ops::softmax_last_dim(&scores).unwrap();
            let composite = p.matmul(&kvt).unwrap().transpose(0, 1).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (name, got) in [("dispatched", &fast), ("portable", &slow)] {
                let worst = got.iter().zip(&composite).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                assert!(worst < 1e-5, "{name} kernel, shape {shape:?}: differs by {worst}");
            }
        }
    }
}
