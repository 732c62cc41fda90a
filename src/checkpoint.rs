//! Checkpoints on disk: `<name>.safetensors` (the [`VarMap`]) + `<name>.json` (preset, config
//! and the caller's metadata). Both are replaced atomically ([`crate::util::atomic`]), the
//! weights first, so a reader never sees a half-written checkpoint.
//!
//! The room sits right above [`crate::model`]: the model is the network alone and never touches
//! a file; this is where its weights and metadata are saved and loaded (for training, the
//! experiment, the registry and serving).

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::VarMap;
use serde::{Deserialize, Serialize};

use crate::model::{ModelConfig, PhaseShift};

/// The JSON half of a checkpoint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Preset the config started from (`paper`, `cpu`, `tiny` or a custom label).
    pub preset: String,
    /// The exact architecture.
    pub config: ModelConfig,
    /// The crate version that wrote it.
    pub code_version: String,
    /// Seconds since the Unix epoch at writing.
    pub created_unix_s: u64,
    /// Everything the training side records (regime, sites, window counts, metrics, seed).
    #[serde(default)]
    pub extra: serde_json::Value,
}

impl CheckpointMeta {
    /// Metadata stamped now with this crate's version.
    pub fn new(preset: &str, config: &ModelConfig, extra: serde_json::Value) -> Self {
        let created_unix_s = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        CheckpointMeta {
            preset: preset.to_string(),
            config: config.clone(),
            code_version: env!("CARGO_PKG_VERSION").to_string(),
            created_unix_s,
            extra,
        }
    }
}

/// The two files of checkpoint `base` (a path without extension).
pub fn checkpoint_paths(base: &Path) -> (PathBuf, PathBuf) {
    (base.with_extension("safetensors"), base.with_extension("json"))
}

/// Writes `varmap` and `meta` as checkpoint `base`, atomically (temp file + rename each).
pub fn save_checkpoint(base: &Path, varmap: &VarMap, meta: &CheckpointMeta) -> anyhow::Result<()> {
    let (weights, json) = checkpoint_paths(base);
    crate::util::atomic::replace_via_path(&weights, |tmp| Ok::<_, anyhow::Error>(varmap.save(tmp)?))?;
    crate::util::atomic::replace_bytes(&json, &serde_json::to_vec_pretty(meta)?)?;
    Ok(())
}

/// Reads checkpoint `base`: the model built from its config, its weights and metadata.
pub fn load_checkpoint(base: &Path, dtype: DType, device: &Device) -> anyhow::Result<(PhaseShift, VarMap, CheckpointMeta)> {
    let (weights, json) = checkpoint_paths(base);
    let meta: CheckpointMeta = serde_json::from_slice(&std::fs::read(&json)?)?;
    let (model, mut varmap) = PhaseShift::init(&meta.config, 0, dtype, device)?;
    varmap.load(&weights)?;
    Ok((model, varmap, meta))
}

/// Loads checkpoint `base`'s model for serving: f32, on the first CUDA device with the `cuda`
/// feature, else the CPU.
pub fn load_for_serving(base: &Path) -> anyhow::Result<PhaseShift> {
    #[cfg(feature = "cuda")]
    let device = Device::new_cuda(0)?;
    #[cfg(not(feature = "cuda"))]
    let device = Device::Cpu;
    let (model, _, _) = load_checkpoint(base, DType::F32, &device)?;
    Ok(model)
}
