//! Adam (Kingma & Ba) whose moments can be saved and restored, so that a run resumes exactly.
//! candle-nn's `AdamW` keeps its moments private; resuming needs them.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Result, Tensor, Var, backprop::GradStore};
use candle_nn::VarMap;

/// β₁ of the paper's Adam (PyTorch's default).
const BETA1: f64 = 0.9;
/// β₂.
const BETA2: f64 = 0.999;
/// ε.
const EPS: f64 = 1e-8;

/// Adam over every variable of a [`VarMap`], in name order.
pub struct Adam {
    vars: Vec<(String, Var)>,
    first: Vec<Tensor>,
    second: Vec<Tensor>,
    /// Updates applied so far.
    pub step: usize,
}

impl Adam {
    /// Fresh moments for every variable of `varmap`.
    pub fn new(varmap: &VarMap) -> Result<Self> {
        let data = varmap.data().lock().expect("varmap lock");
        let mut vars: Vec<(String, Var)> = data.iter().map(|(n, v)| (n.clone(), v.clone())).collect();
        drop(data);
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let first = vars.iter().map(|(_, v)| v.zeros_like()).collect::<Result<Vec<_>>>()?;
        let second = vars.iter().map(|(_, v)| v.zeros_like()).collect::<Result<Vec<_>>>()?;
        Ok(Adam { vars, first, second, step: 0 })
    }

    /// One update with learning rate `lr` from the gradients of `grads`.
    pub fn update(&mut self, grads: &GradStore, lr: f64) -> Result<()> {
        self.step += 1;
        let t = self.step as i32;
        let (c1, c2) = (1.0 - BETA1.powi(t), 1.0 - BETA2.powi(t));
        for (i, (_, var)) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var) else { continue };
            let m = ((&self.first[i] * BETA1)? + (g * (1.0 - BETA1))?)?;
            let v = ((&self.second[i] * BETA2)? + (g.sqr()? * (1.0 - BETA2))?)?;
            let step = ((&m / c1)? / ((&v / c2)?.sqrt()? + EPS)?)?;
            var.set(&(var.as_tensor() - (step * lr)?)?)?;
            self.first[i] = m;
            self.second[i] = v;
        }
        Ok(())
    }

    /// Writes the moments to `path` (safetensors), atomically.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let mut tensors = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            tensors.insert(format!("m.{name}"), self.first[i].clone());
            tensors.insert(format!("v.{name}"), self.second[i].clone());
        }
        crate::util::atomic::replace_via_path(path, |tmp| Ok(candle_core::safetensors::save(&tensors, tmp)?))
    }

    /// Restores moments written by [`Adam::save`], and the step count.
    pub fn load(&mut self, path: &Path, step: usize) -> anyhow::Result<()> {
        let device = self.vars.first().map(|(_, v)| v.device().clone()).unwrap_or(candle_core::Device::Cpu);
        let tensors = candle_core::safetensors::load(path, &device)?;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            let get = |k: String| tensors.get(&k).cloned().ok_or_else(|| anyhow::anyhow!("optimizer state {} lacks {k}", path.display()));
            self.first[i] = get(format!("m.{name}"))?.to_dtype(var.dtype())?;
            self.second[i] = get(format!("v.{name}"))?.to_dtype(var.dtype())?;
        }
        self.step = step;
        Ok(())
    }
}
