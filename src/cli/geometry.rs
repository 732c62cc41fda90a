//! `phaseshift geometry`: induction checked against truth, its data curve, pictures, shipped JSON.

use std::path::PathBuf;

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
        #[arg(long, default_value_t = crate::geometry::InduceConfig::default().min_support)]
        min_support: usize,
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
    /// Induce each site's geometry from its geometry-building interval and write it as JSON.
    Induce {
        /// Directory written by `bench generate`.
        dir: PathBuf,
        /// Output directory (`<site>.json` per site).
        #[arg(long)]
        out: PathBuf,
    },
}

/// Runs the geometry command.
pub fn run(command: GeometryCommand) -> anyhow::Result<()> {
    crate::geometry::cli::run(match command {
        GeometryCommand::Check { dir, json, min_support } => crate::geometry::cli::Action::Check { dir, json, min_support },
        GeometryCommand::Curve { dir, json } => crate::geometry::cli::Action::Curve { dir, json },
        GeometryCommand::Render { dir, site, out } => crate::geometry::cli::Action::Render { dir, site, out },
        GeometryCommand::Induce { dir, out } => crate::geometry::cli::Action::Induce { dir, out },
    })
}
