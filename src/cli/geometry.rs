//! `phaseshift geometry`: induction checked against truth, its data curve, pictures, shipped JSON.

use std::path::PathBuf;

use anyhow::Context;

use crate::benchmark::geometry_check::InductionSpan;
use crate::benchmark::truth::SiteTruth;
use crate::benchmark::{geometry_check, geometry_curve, geometry_render};
use crate::data::store;
use crate::dataset::SiteData;
use crate::geometry::{InduceConfig, induce};

/// The `phaseshift geometry` subcommands.
#[derive(clap::Subcommand)]
pub enum GeometryCommand {
    /// Induce each site's geometry from its geometry-building interval and compare with truth.
    Check {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Minimum complete tracks for a movement.
        #[arg(long, default_value_t = InduceConfig::default().min_support)]
        min_support: usize,
        /// Induce from everything before the validation split (the geometry-building interval
        /// and the training split), as `experiment`, `train` and `eval` do, instead of the
        /// interval alone.
        #[arg(long)]
        before_validation: bool,
        /// Induce from the recording's first MINUTES instead, as a site registered that long
        /// after its recording began would have them (tracks under way then are cut there).
        #[arg(long, value_name = "MINUTES", conflicts_with = "before_validation", value_parser = positive_minutes)]
        first_minutes: Option<f64>,
    },
    /// Lateral error and movement recall against tracks per movement, per site.
    Curve {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Draw a site's induced geometry over its tracks (truth overlay when present).
    Render {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Site id (its sub-directory).
        #[arg(long)]
        site: String,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
    /// Induce each site's geometry as `experiment` trains on it (from everything before the
    /// validation split) and write it as JSON.
    Induce {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Output directory (`<site>.json` per site).
        #[arg(long)]
        out: PathBuf,
    },
}

/// Parses a positive, finite number of minutes.
fn positive_minutes(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(m) if m.is_finite() && m > 0.0 => Ok(m),
        _ => Err(format!("expected a positive number of minutes, got {s:?}")),
    }
}

/// Runs the geometry command, printing to stdout.
pub fn run(command: GeometryCommand) -> anyhow::Result<()> {
    match command {
        GeometryCommand::Check { dir, json, min_support, before_validation, first_minutes } => {
            let cfg = InduceConfig { min_support, ..InduceConfig::default() };
            let span = match (first_minutes, before_validation) {
                (Some(minutes), _) => InductionSpan::FirstMinutes(minutes),
                (None, true) => InductionSpan::BeforeValidation,
                (None, false) => InductionSpan::GeometryInterval,
            };
            let report = geometry_check::check_dir(&dir, &cfg, span)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", report.to_markdown());
            }
        }
        GeometryCommand::Curve { dir, json } => {
            let rows = geometry_curve::curve_dir(&dir, &InduceConfig::default())?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                print!("{}", geometry_curve::to_markdown(&rows));
            }
        }
        GeometryCommand::Render { dir, site, out } => {
            let site_dir = dir.join(&site);
            let recording = store::read_dir(&site_dir).with_context(|| format!("reading {}", site_dir.display()))?;
            let truth = SiteTruth::read(&site_dir).ok();
            let part = geometry_check::geometry_interval(&recording);
            let geometry = induce(&part, &InduceConfig::default());
            geometry_render::render(&part, &geometry, truth.as_ref(), &out, (1400, 1400))?;
            eprintln!("wrote {}", out.display());
        }
        GeometryCommand::Induce { dir, out } => {
            std::fs::create_dir_all(&out)?;
            for site_dir in geometry_check::site_dirs(&dir)? {
                let geometry = SiteData::load(&site_dir)?.geometry;
                let path = out.join(format!("{}.json", geometry.site_id));
                store::write_atomically(&path, |f| serde_json::to_writer_pretty(f, &geometry).map_err(|e| e.to_string()))?;
                eprintln!("wrote {} ({} movements, {} stop lines)", path.display(), geometry.movements.len(), geometry.stop_lines.len());
            }
        }
    }
    Ok(())
}
