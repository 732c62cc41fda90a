//! The `phaseshift geometry …` subcommands, as library calls.

use std::path::PathBuf;

use anyhow::Context;

use super::{InduceConfig, check, curve, induce, render};
use crate::bench::truth::SiteTruth;
use crate::data::store;

/// What `phaseshift geometry` was asked to do.
pub enum Action {
    /// `geometry check DIR [--json]`.
    Check { dir: PathBuf, json: bool, min_support: usize },
    /// `geometry curve DIR [--json]`.
    Curve { dir: PathBuf, json: bool },
    /// `geometry render DIR --site S --out PNG`.
    Render { dir: PathBuf, site: String, out: PathBuf },
}

/// Runs one action, printing to stdout.
pub fn run(action: Action) -> anyhow::Result<()> {
    match action {
        Action::Check { dir, json, min_support } => {
            let cfg = InduceConfig { min_support, ..InduceConfig::default() };
            let report = check::check_dir(&dir, &cfg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                print!("{}", report.to_markdown());
            }
        }
        Action::Curve { dir, json } => {
            let rows = curve::curve_dir(&dir, &InduceConfig::default())?;
            if json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                print!("{}", curve::to_markdown(&rows));
            }
        }
        Action::Render { dir, site, out } => {
            let site_dir = dir.join(&site);
            let recording = store::read_dir(&site_dir).with_context(|| format!("reading {}", site_dir.display()))?;
            let truth = SiteTruth::read(&site_dir).ok();
            let part = check::geometry_interval(&recording);
            let geometry = induce(&part, &InduceConfig::default());
            render::render(&part, &geometry, truth.as_ref(), &out, (1400, 1400))?;
            eprintln!("wrote {}", out.display());
        }
    }
    Ok(())
}
