//! The benchmark generator (being written).

use std::path::PathBuf;

/// What `bench generate` was asked for.
pub struct GenerateOptions {
    /// Output directory; one sub-directory per site.
    pub out: PathBuf,
    /// Site ids to build.
    pub sites: Vec<String>,
    /// Simulated minutes per site.
    pub minutes: f64,
    /// Global seed.
    pub seed: u64,
}

/// Builds every requested site under `opts.out`.
pub fn generate(opts: &GenerateOptions) -> anyhow::Result<()> {
    anyhow::bail!("bench generate for {:?} is being written", opts.sites)
}
