//! Fused CPU kernels for the element-wise work that dominates training on small models.
//!
//! candle-nn's `leaky_relu` is five tensor operations (zeros, maximum, minimum, multiply, add),
//! each allocating a tensor of the input's size, and its backward pass several more; on the
//! `cpu` preset these (M, S, d) temporaries cost more than the matrix products. Here it is one
//! pass forward and one pass backward. Other devices keep the composite form.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};

/// LeakyReLU with negative slope `slope`.
pub fn leaky_relu(xs: &Tensor, slope: f64) -> Result<Tensor> {
    if xs.device().is_cpu() && matches!(xs.dtype(), DType::F32 | DType::F64) {
        xs.contiguous()?.apply_op1(LeakyRelu(slope))
    } else {
        candle_nn::ops::leaky_relu(xs, slope)
    }
}

struct LeakyRelu(f64);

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
