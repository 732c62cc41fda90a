//! The attention layers' projections, fused for inference: each product is written by `gemm`
//! straight into its destination, which starts as the bias (and the residual) instead of zeros,
//! and per-head products read and write head slices in place instead of through transposed
//! copies.
//!
//! The composite forms cost, per projection, a zero fill of the product, a bias pass and a
//! residual pass, and around the folded attention two transpose copies of the queries and one
//! of the values (see [`crate::model::phaseshift::Attention::forward`]); at d_model 64 these passes
//! over (M, d) cost about as much as the products. f32 on the CPU ([`super::ops::fusable`]);
//! no backward pass.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use candle_nn::Linear;

use super::ops::contiguous;

/// `residual + xs Wᵀ + b` over the last dimension of `xs` (…, k), then LeakyReLU with slope
/// `leaky` when given: a linear layer, its bias, an optional residual (…, n) and activation in
/// one product.
pub(in crate::model) fn linear(xs: &Tensor, layer: &Linear, residual: Option<&Tensor>, leaky: Option<f64>) -> Result<Tensor> {
    let op = Affine { bias: host_bias(layer.bias())?, leaky: leaky.map(|s| s as f32) };
    let (xs, weight) = (xs.contiguous()?, layer.weight().contiguous()?);
    match residual {
        Some(r) => xs.apply_op3_no_bwd(&weight, &r.contiguous()?, &op),
        None => xs.apply_op2_no_bwd(&weight, &op),
    }
}

/// The queries folded into key space per head: `q` (M, d) → (M, H, d) with row (m, h) =
/// Σ_i q[m, h·d_h + i] W_k[h·d_h + i, :], i.e. q_h W_k,h, one product per head on slices of `q`
/// and of the output.
pub(in crate::model) fn fold_queries(q: &Tensor, w_k: &Tensor, heads: usize) -> Result<Tensor> {
    q.contiguous()?.apply_op2_no_bwd(&w_k.contiguous()?, &PerHead { heads, direction: Direction::Fold, bias: None })
}

/// The value projection of per-head contexts: `context` (H, M, d) → (M, d) with slice h of row
/// m = W_v,h context[h, m] + b_v,h, written in place of the head-major product's transpose.
pub(in crate::model) fn head_values(context: &Tensor, layer: &Linear) -> Result<Tensor> {
    let heads = context.dim(0)?;
    let op = PerHead { heads, direction: Direction::Values, bias: host_bias(layer.bias())? };
    context.contiguous()?.apply_op2_no_bwd(&layer.weight().contiguous()?, &op)
}

fn host_bias(bias: Option<&Tensor>) -> Result<Option<Vec<f32>>> {
    bias.map(|b| b.flatten_all()?.to_vec1::<f32>()).transpose()
}

/// A row-major strided matrix view into a slice: element (i, j) at `offset + i·rs + j·cs`.
#[derive(Debug, Clone, Copy)]
struct View {
    offset: usize,
    rs: usize,
    cs: usize,
}

impl View {
    /// The view of a contiguous (rows, cols) matrix starting at `offset`.
    fn rows(offset: usize, cols: usize) -> Self {
        View { offset, rs: cols, cs: 1 }
    }

    /// Its (rows, cols) transpose.
    fn t(self) -> Self {
        View { offset: self.offset, rs: self.cs, cs: self.rs }
    }

    /// Whether a (rows, cols) matrix through this view stays inside `len` elements.
    fn fits(&self, rows: usize, cols: usize, len: usize) -> bool {
        rows == 0 || cols == 0 || self.offset + (rows - 1) * self.rs + (cols - 1) * self.cs < len
    }
}

/// dst (m, n) ← [dst +] lhs (m, k) · rhs (k, n), through the views, on this thread.
fn gemm_into(
    (m, n, k): (usize, usize, usize),
    (dst, d): (&mut [f32], View),
    accumulate: bool,
    (lhs, l): (&[f32], View),
    (rhs, r): (&[f32], View),
) {
    assert!(d.fits(m, n, dst.len()) && l.fits(m, k, lhs.len()) && r.fits(k, n, rhs.len()), "a product outside its buffers");
    // SAFETY: the assertion keeps every element each view addresses inside its slice; dst is
    // borrowed mutably and so overlaps neither input.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(d.offset),
            d.cs as isize,
            d.rs as isize,
            accumulate,
            lhs.as_ptr().add(l.offset),
            l.cs as isize,
            l.rs as isize,
            rhs.as_ptr().add(r.offset),
            r.cs as isize,
            r.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// `rows` copies of `bias` (or zeros), the starting value of a product's destination.
fn initial(rows: usize, bias: Option<&[f32]>, n: usize) -> Vec<f32> {
    match bias {
        Some(b) => b.repeat(rows),
        None => vec![0.0; rows * n],
    }
}

struct Affine {
    bias: Option<Vec<f32>>,
    leaky: Option<f32>,
}

impl Affine {
    /// xs (…, k) and W (n, k) → the destination (…, n) from `init`, or the bias.
    fn run(
        &self,
        x: (&CpuStorage, &Layout),
        w: (&CpuStorage, &Layout),
        init: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, k) = w.1.shape().dims2()?;
        let dims = x.1.shape().dims();
        if dims.last() != Some(&k) || self.bias.as_ref().is_some_and(|b| b.len() != n) {
            candle_core::bail!("linear: weight {:?} for input {dims:?}", w.1.shape());
        }
        let (CpuStorage::F32(xs), CpuStorage::F32(ws)) = (x.0, w.0) else { candle_core::bail!("linear: f32 only") };
        let (xs, ws) = (contiguous(xs, x.1)?, contiguous(ws, w.1)?);
        let m = xs.len() / k.max(1);
        let mut out = match init {
            Some((CpuStorage::F32(r), l)) if l.shape().elem_count() == m * n => {
                let mut out = contiguous(r, l)?.to_vec();
                if let Some(b) = &self.bias {
                    out.chunks_exact_mut(n).for_each(|row| row.iter_mut().zip(b).for_each(|(x, b)| *x += b));
                }
                out
            }
            Some((_, l)) => {
                candle_core::bail!("linear: residual {:?} for {m} rows of {n}", l.shape())
            }
            None => initial(m, self.bias.as_deref(), n),
        };
        gemm_into((m, n, k), (&mut out, View::rows(0, n)), true, (xs, View::rows(0, k)), (ws, View::rows(0, k).t()));
        if let Some(slope) = self.leaky {
            out.iter_mut().for_each(|v| *v = if *v > 0.0 { *v } else { *v * slope });
        }
        let mut shape = dims.to_vec();
        *shape.last_mut().expect("rank ≥ 1") = n;
        Ok((CpuStorage::F32(out), Shape::from(shape)))
    }
}

impl CustomOp2 for Affine {
    fn name(&self) -> &'static str {
        "linear"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), (s2, l2), None)
    }
}

impl CustomOp3 for Affine {
    fn name(&self) -> &'static str {
        "linear-residual"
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
        self.run((s1, l1), (s2, l2), Some((s3, l3)))
    }
}

/// Which per-head product a [`PerHead`] computes.
#[derive(Clone, Copy)]
enum Direction {
    /// (M, d) queries → (M, H, d): [`fold_queries`].
    Fold,
    /// (H, M, d) contexts → (M, d): [`head_values`].
    Values,
}

struct PerHead {
    heads: usize,
    direction: Direction,
    bias: Option<Vec<f32>>,
}

impl CustomOp2 for PerHead {
    fn name(&self) -> &'static str {
        "per-head-projection"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(xs), CpuStorage::F32(ws)) = (s1, s2) else { candle_core::bail!("per-head projection: f32 only") };
        let (xs, w) = (contiguous(xs, l1)?, contiguous(ws, l2)?);
        let (d, d_in) = l2.shape().dims2()?;
        let h = self.heads;
        if d != d_in || h == 0 || d % h != 0 || self.bias.as_ref().is_some_and(|b| b.len() != d) {
            candle_core::bail!("per-head projection: weight {:?} for {h} heads", l2.shape());
        }
        let dh = d / h;
        match self.direction {
            Direction::Fold => {
                let (m, d_q) = l1.shape().dims2()?;
                if d_q != d {
                    candle_core::bail!("fold_queries: queries {:?} for weight {:?}", l1.shape(), l2.shape());
                }
                // out[m, h, :] = q[m, h·dh .. (h+1)·dh] · W[h·dh .. (h+1)·dh, :].
                let mut out = vec![0f32; m * h * d];
                for head in 0..h {
                    let dst = View { offset: head * d, rs: h * d, cs: 1 };
                    let lhs = View { offset: head * dh, rs: d, cs: 1 };
                    gemm_into((m, d, dh), (&mut out, dst), false, (xs, lhs), (w, View::rows(head * dh * d, d)));
                }
                Ok((CpuStorage::F32(out), Shape::from((m, h, d))))
            }
            Direction::Values => {
                let (h_c, m, d_c) = l1.shape().dims3()?;
                if (h_c, d_c) != (h, d) {
                    candle_core::bail!("head_values: contexts {:?} for weight {:?}", l1.shape(), l2.shape());
                }
                // out[m, h·dh .. (h+1)·dh] = b_h + context[h, m, :] · W[h·dh .. (h+1)·dh, :]ᵀ.
                let mut out = initial(m, self.bias.as_deref(), d);
                for head in 0..h {
                    let dst = View { offset: head * dh, rs: d, cs: 1 };
                    let rhs = View::rows(head * dh * d, d).t();
                    gemm_into((m, dh, d), (&mut out, dst), true, (xs, View::rows(head * m * d, d)), (w, rhs));
                }
                Ok((CpuStorage::F32(out), Shape::from((m, d))))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};
    use candle_nn::{Linear, Module};

    use super::*;

    fn random(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = (0..n).map(|i| ((i as u64 * 2654435761 + seed * 97) % 1000) as f32 / 500.0 - 1.0).collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
    }

    fn worst(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    /// Each fused projection equals its composite form (candle's products, bias and residual
    /// adds, transposes) for 1, 2 and 4 heads, with and without biases.
    #[test]
    fn fused_projections_equal_the_composite_forms() {
        let (m, d) = (5, 16);
        for (heads, biased) in [(1, true), (2, false), (4, true)] {
            let dh = d / heads;
            let layer = Linear::new(random(&[d, d], 1), biased.then(|| random(&[d], 2)));
            let x = random(&[m, 3, d], 3);
            let residual = random(&[m, 3, d], 4);
            let composite = layer.forward(&x.reshape((3 * m, d)).unwrap()).unwrap().reshape((m, 3, d)).unwrap();
            let fused = linear(&x, &layer, Some(&residual), None).unwrap();
            assert!(worst(&fused, &(&composite + &residual).unwrap()) < 1e-5, "linear with a residual");
            let leaky = linear(&x, &layer, None, Some(0.01)).unwrap();
            let expected = crate::model::kernels::cpu::ops::leaky_relu(&composite, 0.01).unwrap();
            assert!(worst(&leaky, &expected) < 1e-5, "linear with LeakyReLU");

            let q = random(&[m, d], 5);
            let w = layer.weight();
            let per_head = w.reshape((heads, dh, d)).unwrap();
            let folded = q.reshape((m, heads, dh)).unwrap().transpose(0, 1).unwrap().contiguous().unwrap().matmul(&per_head).unwrap();
            let expected = folded.transpose(0, 1).unwrap().contiguous().unwrap(); // (M, h, d)
            assert!(worst(&fold_queries(&q, w, heads).unwrap(), &expected) < 1e-5, "{heads} heads: fold");

            let context = random(&[heads, m, d], 6);
            let values = context.matmul(&per_head.transpose(1, 2).unwrap()).unwrap(); // (h, M, dh)
            let mut expected = values.transpose(0, 1).unwrap().reshape((m, d)).unwrap();
            if let Some(b) = layer.bias() {
                expected = expected.broadcast_add(b).unwrap();
            }
            assert!(worst(&head_values(&context, &layer).unwrap(), &expected) < 1e-5, "{heads} heads: values");
        }
    }
}
