//! The benchmark generator: `phaseshift bench generate`.
//!
//! For each site: netconvert builds the network from the repository's definitions
//! (`bench/sites/<site>/`, with sidewalks and crossings); the generator reads the link indices
//! back from the net, writes one long static signal program whose per-cycle durations come from
//! the site's seed (so the cycle mean and CoV hit the site's targets), the demand (Poisson
//! flows per entry → exit movement with the region's driver population, pedestrian flows), and
//! runs SUMO at 0.1 s with FCD parquet and TLS switch-state output. The roadside-sensing layer
//! ([`super::sensing`]) then turns SUMO's truth into the site's recording, in the site's own
//! frame, track ids and signal labels; the truth sidecar ([`super::truth`]) goes beside it.
//! SUMO's intermediate files stay under `DIR/<site>/sumo/`. Every site also gets its clean
//! tracks (`truth_tracks.parquet`). Randomized sites ([`super::random`]) bring their own
//! network (written into `sumo/`), population, control (fixed time or SUMO actuated), camera
//! ([`super::camera`]) and signal-log completeness, and declare them in `site.json`.

mod demand;
mod heads;
mod net;
mod recording;
mod signals;
mod site;

use std::path::{Path, PathBuf};

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use rayon::prelude::*;

use super::random::{self, RandomSite};
use super::sites::{self, SiteSpec};
use crate::data::ImportError;
pub use demand::Population;
use site::generate_site;

/// What `bench generate` was asked for.
pub struct GenerateOptions {
    /// Output directory; one sub-directory per site.
    pub out: PathBuf,
    /// Site ids to build (of the paper's five).
    pub sites: Vec<String>,
    /// Randomized sites to build besides them ([`super::random`]): `r<seed>-001` ...
    pub random: usize,
    /// Simulated minutes per site.
    pub minutes: f64,
    /// Global seed.
    pub seed: u64,
}

/// Why a benchmark could not be built.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// A site id that is not one of the benchmark's.
    #[error("unknown site {0:?} (known: s7, s8, s9, s10, s22)")]
    UnknownSite(String),
    /// Options that cannot produce a recording.
    #[error("invalid options: {0}")]
    InvalidOptions(String),
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    /// netconvert or sumo failed.
    #[error("{tool} failed for site {site}: {message}")]
    Tool { tool: &'static str, site: String, message: String },
    /// The network netconvert wrote lacks something the generator needs.
    #[error("site {site}: network: {message}")]
    Network { site: String, message: String },
    /// SUMO output that does not import.
    #[error(transparent)]
    Import(#[from] ImportError),
}

pub(super) fn io_err(path: &Path, e: impl std::fmt::Display) -> BenchError {
    BenchError::Io { path: path.display().to_string(), message: e.to_string() }
}

/// Simulated seconds before the recording starts (queues and signal plan settle).
pub const WARMUP_S: f64 = 240.0;

/// What one site's generation produced.
#[derive(Debug, Clone)]
pub struct SiteSummary {
    /// Site id.
    pub site: String,
    /// Sensed tracks (vehicles, pedestrians).
    pub vehicles: usize,
    /// Sensed pedestrian tracks.
    pub pedestrians: usize,
    /// Signal groups logged.
    pub groups: usize,
    /// Wall time, s.
    pub wall_s: f64,
}

/// Builds every requested site under `opts.out`.
pub fn generate(opts: &GenerateOptions) -> Result<Vec<SiteSummary>, BenchError> {
    if !(opts.minutes > 0.0 && opts.minutes.is_finite()) {
        return Err(BenchError::InvalidOptions(format!("--minutes must be positive, got {}", opts.minutes)));
    }
    let mut jobs = opts
        .sites
        .iter()
        .map(|id| sites::site(id).map(Job::Paper).ok_or_else(|| BenchError::UnknownSite(id.clone())))
        .collect::<Result<Vec<_>, _>>()?;
    jobs.extend((1..=opts.random).map(|i| Job::Random(Box::new(random::draw(opts.seed, i)))));
    if jobs.is_empty() {
        return Err(BenchError::InvalidOptions("no sites: give --sites or --random N".into()));
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| io_err(&opts.out, e))?;
    let specs: Vec<&SiteSpec> = jobs.iter().map(Job::spec).collect();
    let multi = MultiProgress::new();
    let style = ProgressStyle::with_template("{prefix:>4} [{elapsed_precise}] {bar:24} {pos}/{len} {msg}").expect("valid template");
    let bars: Vec<ProgressBar> = specs
        .iter()
        .map(|s| {
            let bar = multi.add(ProgressBar::new(STEPS));
            bar.set_style(style.clone());
            bar.set_prefix(s.id.clone());
            bar.set_message("queued");
            bar
        })
        .collect();
    // Biggest sites first, so the longest run starts at once.
    let mut order: Vec<usize> = (0..specs.len()).collect();
    order.sort_by(|&a, &b| specs[b].total_demand().total_cmp(&specs[a].total_demand()));
    let mut results: Vec<(usize, Result<SiteSummary, BenchError>)> = order
        .par_iter()
        .with_max_len(1)
        .map(|&i| {
            let (job, bar) = (&jobs[i], &bars[i]);
            let spec = job.spec();
            let random = match job {
                Job::Paper(_) => None,
                Job::Random(site) => Some(&**site),
            };
            let dir = opts.out.join(&spec.id);
            let r = generate_site(spec, random, &dir, opts.minutes, site_seed(&spec.id, opts.seed), bar);
            match &r {
                Ok(s) => bar.finish_with_message(format!(
                    "done: {} vehicle / {} pedestrian tracks, {} signal groups, {:.0} s",
                    s.vehicles, s.pedestrians, s.groups, s.wall_s
                )),
                Err(e) => bar.abandon_with_message(format!("failed: {e}")),
            }
            (i, r)
        })
        .collect();
    results.sort_by_key(|r| r.0);
    results.into_iter().map(|r| r.1).collect()
}

const STEPS: u64 = 6;

/// One site to build: one of the paper's five, or a randomized one.
enum Job {
    Paper(SiteSpec),
    Random(Box<RandomSite>),
}

impl Job {
    fn spec(&self) -> &SiteSpec {
        match self {
            Job::Paper(spec) => spec,
            Job::Random(site) => &site.spec,
        }
    }
}

/// The site's own seed: FNV-1a of the site id, mixed with the global seed.
pub fn site_seed(site: &str, seed: u64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in site.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn site_seeds_differ_and_repeat() {
        assert_eq!(site_seed("s7", 7), site_seed("s7", 7));
        assert_ne!(site_seed("s7", 7), site_seed("s8", 7));
        assert_ne!(site_seed("s7", 7), site_seed("s7", 8));
    }

    #[test]
    fn unknown_site_and_bad_minutes_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let opts = |sites: &[&str], minutes| GenerateOptions {
            out: dir.path().to_path_buf(),
            sites: sites.iter().map(|s| s.to_string()).collect(),
            random: 0,
            minutes,
            seed: 1,
        };
        assert!(matches!(generate(&opts(&["s99"], 1.0)), Err(BenchError::UnknownSite(_))));
        assert!(matches!(generate(&opts(&[], 1.0)), Err(BenchError::InvalidOptions(_))));
        assert!(matches!(generate(&opts(&["s7"], 0.0)), Err(BenchError::InvalidOptions(_))));
        assert!(matches!(generate(&opts(&["s7"], f64::NAN)), Err(BenchError::InvalidOptions(_))));
    }
}
