//! Fused CPU kernels for the element-wise work that dominates training on small models, and
//! the CPU threading policy of the matrix products.
//!
//! candle-nn's `leaky_relu` is five tensor operations (zeros, maximum, minimum, multiply, add),
//! each allocating a tensor of the input's size, and its backward pass several more; on the
//! `cpu` preset these (M, S, d) temporaries cost more than the matrix products. Here it is one
//! pass forward and one pass backward, and a linear layer's bias is added in the same pass
//! ([`bias_leaky_relu`]). Other devices keep the composite form.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};

/// Whether CPU matrix products may be split across threads (process-wide; split is the
/// `gemm` crate's default, `main` turns it off).
///
/// candle hands each product to the `gemm` crate with rayon parallelism, which splits any
/// product above 48·48·256 multiply-adds per block across threads. The backbone's products
/// are thin (k, n ≤ 2·d_model), so splitting buys little and every split wakes rayon workers
/// that then spin. On the shared two-core machine, with [`configure_cpu_threads`]' settings, a
/// `cpu`-preset rollout (N = 6, 100 steps) took about 110 ms instead of 586 ms and a 64-window
/// training update about 1.8 s instead of 4.5 s.
pub fn split_gemm_across_threads(split: bool) {
    gemm::set_threading_threshold(if split { gemm::DEFAULT_THREADING_THRESHOLD } else { usize::MAX });
}

/// The process's CPU threading for the model, unless the environment already sets it:
/// RAYON_NUM_THREADS to the available cores, CANDLE_NUM_THREADS to 1, products unsplit.
///
/// candle asks for its thread count on every matrix product, and without RAYON_NUM_THREADS
/// that re-reads /proc/cpuinfo each time (most of a `cpu`-preset rollout's wall time on the
/// shared machine); rayon's own pool keeps every core for data-parallel work. candle splits
/// element-wise kernels of ≥ 64 Ki elements over a pool of spinning workers sized by
/// CANDLE_NUM_THREADS, which on two shared cores costs more than it gives, as does
/// splitting products ([`split_gemm_across_threads`]).
///
/// # Safety
/// Sets environment variables: call it before any other thread starts.
pub unsafe fn configure_cpu_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: the caller guarantees no other thread runs.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", cores.to_string()) };
    }
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: as above.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    split_gemm_across_threads(false);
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
            (CpuStorage::F32(x), CpuStorage::F32(b)) => {
                CpuStorage::F32(bias_leaky(contiguous(x, l1)?, contiguous(b, l2)?, self.0 as f32))
            }
            (CpuStorage::F64(x), CpuStorage::F64(b)) => {
                CpuStorage::F64(bias_leaky(contiguous(x, l1)?, contiguous(b, l2)?, self.0))
            }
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

fn contiguous<'a, T: candle_core::WithDType>(s: &'a [T], layout: &Layout) -> Result<&'a [T]> {
    match layout.contiguous_offsets() {
        Some((a, b)) => Ok(&s[a..b]),
        None => candle_core::bail!("leaky_relu needs a contiguous input"),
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
