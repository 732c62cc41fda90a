//! Fused CPU kernels for the element-wise work that dominates training on small models, and
//! the CPU threading policy of the matrix products.
//!
//! candle-nn's `leaky_relu` is five tensor operations (zeros, maximum, minimum, multiply, add),
//! each allocating a tensor of the input's size, and its backward pass several more; on the
//! `cpu` preset these (M, S, d) temporaries cost more than the matrix products. Here it is one
//! pass forward and one pass backward, and a linear layer's bias is added in the same pass
//! ([`bias_leaky_relu`]). Inference, which needs no backward pass, also gets one-pass softmax
//! and layer norm ([`softmax_last_dim`], [`layer_norm`]), on the calling thread (candle-nn's
//! fused ones hand every call to rayon). Other devices keep the composite forms.
//! The attention core, the tokenizers' composition and the attention layers' projections have
//! their own fused kernels in [`super::attend`], [`super::tokenize`] and [`super::project`].

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};

/// Whether CPU matrix products may be split across threads (process-wide; split is the
/// `gemm` crate's default, `main` turns it off).
///
/// candle hands each product to the `gemm` crate with rayon parallelism, which splits any
/// product above 48·48·256 multiply-adds per block across threads. The backbone's products
/// are thin (k, n ≤ 2·d_model), so splitting buys little and every split wakes rayon workers
/// that then spin. On the shared two-core machine, with `main`'s thread settings
/// (`cli::configure_cpu_threads`), a `cpu`-preset rollout (N = 6, 100 steps) took about 110 ms
/// instead of 586 ms and a 64-window training update about 1.8 s instead of 4.5 s.
pub fn split_gemm_across_threads(split: bool) {
    gemm::set_threading_threshold(if split { gemm::DEFAULT_THREADING_THRESHOLD } else { usize::MAX });
}

/// Whether `xs` can take the fused f32 inference kernels ([`super::attend`],
/// [`super::tokenize`], [`super::project`]).
pub fn fusable(xs: &Tensor) -> bool {
    xs.device().is_cpu() && xs.dtype() == DType::F32
}

/// Softmax over the last dimension, one pass per row, no backward pass.
pub fn softmax_last_dim(xs: &Tensor) -> Result<Tensor> {
    if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
        xs.contiguous()?.apply_op1_no_bwd(&SoftmaxLastDim)
    } else {
        candle_nn::ops::softmax_last_dim(xs)
    }
}

struct SoftmaxLastDim;

fn softmax_rows<T: num_traits::Float>(xs: &[T], width: usize) -> Vec<T> {
    let mut out = Vec::with_capacity(xs.len());
    for row in xs.chunks_exact(width) {
        let max = row.iter().copied().fold(T::neg_infinity(), T::max);
        let start = out.len();
        out.extend(row.iter().map(|&x| (x - max).exp()));
        let sum = out[start..].iter().copied().fold(T::zero(), |a, b| a + b);
        out[start..].iter_mut().for_each(|v| *v = *v / sum);
    }
    out
}

impl CustomOp1 for SoftmaxLastDim {
    fn name(&self) -> &'static str {
        "softmax-last-dim"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let width = *layout.shape().dims().last().unwrap_or(&1);
        let out = match storage {
            CpuStorage::F32(s) => CpuStorage::F32(softmax_rows(contiguous(s, layout)?, width)),
            CpuStorage::F64(s) => CpuStorage::F64(softmax_rows(contiguous(s, layout)?, width)),
            _ => candle_core::bail!("softmax: unsupported dtype"),
        };
        Ok((out, layout.shape().clone()))
    }
}

/// Layer normalisation over the last dimension (the arithmetic of
/// `candle_nn::ops::layer_norm_slow`), one pass per row, no backward pass.
pub fn layer_norm(xs: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
        xs.contiguous()?.apply_op3_no_bwd(&weight.contiguous()?, &bias.contiguous()?, &LayerNorm(eps))
    } else {
        candle_nn::ops::layer_norm_slow(xs, weight, bias, eps as f32)
    }
}

struct LayerNorm(f64);

fn layer_norm_rows<T: num_traits::Float>(xs: &[T], weight: &[T], bias: &[T], eps: T) -> Vec<T> {
    let width = weight.len();
    let n = T::from(width).expect("a width fits the float type");
    let mut out = Vec::with_capacity(xs.len());
    for row in xs.chunks_exact(width) {
        let mean = row.iter().copied().fold(T::zero(), |a, b| a + b) / n;
        let var = row.iter().fold(T::zero(), |a, &x| a + (x - mean) * (x - mean)) / n;
        let scale = (var + eps).sqrt();
        out.extend(row.iter().zip(weight).zip(bias).map(|((&x, &w), &b)| (x - mean) / scale * w + b));
    }
    out
}

impl candle_core::CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "layer-norm"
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
        if l1.shape().dims().last() != Some(&l2.shape().elem_count()) {
            candle_core::bail!("layer_norm: weight of {:?} for input {:?}", l2.shape(), l1.shape());
        }
        let out = match (s1, s2, s3) {
            (CpuStorage::F32(x), CpuStorage::F32(w), CpuStorage::F32(b)) => {
                CpuStorage::F32(layer_norm_rows(contiguous(x, l1)?, contiguous(w, l2)?, contiguous(b, l3)?, self.0 as f32))
            }
            (CpuStorage::F64(x), CpuStorage::F64(w), CpuStorage::F64(b)) => {
                CpuStorage::F64(layer_norm_rows(contiguous(x, l1)?, contiguous(w, l2)?, contiguous(b, l3)?, self.0))
            }
            _ => candle_core::bail!("layer_norm: unsupported or mismatched dtypes"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// LeakyReLU with negative slope `slope`.
pub fn leaky_relu(xs: &Tensor, slope: f64) -> Result<Tensor> {
    if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
        xs.contiguous()?.apply_op1(LeakyRelu(slope))
    } else {
        candle_nn::ops::leaky_relu(xs, slope)
    }
}

struct LeakyRelu(f64);

/// LeakyReLU(`xs` + `bias`) with negative slope `slope`, `bias` (d) broadcast over the rows
/// of `xs` (…, d): a linear layer's bias and activation in one pass.
pub fn bias_leaky_relu(xs: &Tensor, bias: &Tensor, slope: f64) -> Result<Tensor> {
    if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
        xs.contiguous()?.apply_op2(&bias.contiguous()?, BiasLeakyRelu(slope))
    } else {
        candle_nn::ops::leaky_relu(&xs.broadcast_add(bias)?, slope)
    }
}

struct BiasLeakyRelu(f64);

fn bias_leaky<T>(xs: &[T], bias: &[T], slope: T) -> Vec<T>
where
    T: Copy + Default + PartialOrd + std::ops::Add<Output = T> + std::ops::Mul<Output = T>,
{
    let mut out = Vec::with_capacity(xs.len());
    for row in xs.chunks_exact(bias.len()) {
        out.extend(row.iter().zip(bias).map(|(&x, &b)| {
            let v = x + b;
            if v > T::default() { v } else { v * slope }
        }));
    }
    out
}

impl CustomOp2 for BiasLeakyRelu {
    fn name(&self) -> &'static str {
        "bias-leaky-relu"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = l2.shape().elem_count();
        if l1.shape().dims().last() != Some(&d) {
            candle_core::bail!("bias_leaky_relu: bias of {d} for input {:?}", l1.shape());
        }
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(b)) => CpuStorage::F32(bias_leaky(contiguous(x, l1)?, contiguous(b, l2)?, self.0 as f32)),
            (CpuStorage::F64(x), CpuStorage::F64(b)) => CpuStorage::F64(bias_leaky(contiguous(x, l1)?, contiguous(b, l2)?, self.0)),
            _ => candle_core::bail!("bias_leaky_relu: unsupported or mismatched dtypes"),
        };
        Ok((out, l1.shape().clone()))
    }

    /// The output has the sign of x + b (the slope is positive), so the mask comes from it.
    fn bwd(&self, _xs: &Tensor, bias: &Tensor, res: &Tensor, grad_res: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = res.apply_op2_no_bwd(&grad_res.contiguous()?, &LeakyReluGrad(self.0))?;
        let d = bias.elem_count();
        let grad_bias = grad.reshape((grad.elem_count() / d, d))?.sum(0)?;
        Ok((Some(grad), Some(grad_bias)))
    }
}

pub(in crate::model) fn contiguous<'a, T: candle_core::WithDType>(s: &'a [T], layout: &Layout) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => candle_core::bail!("a fused kernel needs a contiguous input"),
    }
}

impl CustomOp1 for LeakyRelu {
    fn name(&self) -> &'static str {
        "leaky-relu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match storage {
            CpuStorage::F32(s) => {
                let k = self.0 as f32;
                CpuStorage::F32(contiguous(s, layout)?.iter().map(|&v| if v > 0.0 { v } else { v * k }).collect())
            }
            CpuStorage::F64(s) => {
                let k = self.0;
                CpuStorage::F64(contiguous(s, layout)?.iter().map(|&v| if v > 0.0 { v } else { v * k }).collect())
            }
            _ => candle_core::bail!("leaky_relu: unsupported dtype"),
        };
        Ok((out, layout.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(arg.contiguous()?.apply_op2_no_bwd(&grad_res.contiguous()?, &LeakyReluGrad(self.0))?))
    }
}

/// d/dx LeakyReLU(x) · g, given (x, g).
struct LeakyReluGrad(f64);

impl CustomOp2 for LeakyReluGrad {
    fn name(&self) -> &'static str {
        "leaky-relu-grad"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match (s1, s2) {
            (CpuStorage::F32(x), CpuStorage::F32(g)) => {
                let k = self.0 as f32;
                let (x, g) = (contiguous(x, l1)?, contiguous(g, l2)?);
                CpuStorage::F32(x.iter().zip(g).map(|(&x, &g)| if x > 0.0 { g } else { g * k }).collect())
            }
            (CpuStorage::F64(x), CpuStorage::F64(g)) => {
                let k = self.0;
                let (x, g) = (contiguous(x, l1)?, contiguous(g, l2)?);
                CpuStorage::F64(x.iter().zip(g).map(|(&x, &g)| if x > 0.0 { g } else { g * k }).collect())
            }
            _ => candle_core::bail!("leaky_relu backward: mismatched dtypes"),
        };
        Ok((out, l1.shape().clone()))
    }
}
