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
    /// `geometry induce DIR --out OUT`: each site's geometry as `OUT/<site>.json`, the form
    /// `POST /v1/sites` accepts and `models/sites/` ships.
    Induce { dir: PathBuf, out: PathBuf },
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
        Action::Induce { dir, out } => {
            std::fs::create_dir_all(&out)?;
            for site_dir in check::site_dirs(&dir)? {
                let recording = store::read_dir(&site_dir)?;
                let geometry = induce(&check::geometry_interval(&recording), &InduceConfig::default());
                let path = out.join(format!("{}.json", geometry.site_id));
                store::write_atomically(&path, |f| serde_json::to_writer_pretty(f, &geometry).map_err(|e| e.to_string()))?;
                eprintln!("wrote {} ({} movements, {} stop lines)", path.display(), geometry.movements.len(), geometry.stop_lines.len());
            }
        }
    }
    Ok(())
}
