//! The `phaseshift` command line, one module per command: its arguments and its `run`; and the
//! process's thread set-up that `main` applies first ([`threads`]).

pub mod baselines;
pub mod bench;
pub mod eval;
pub mod experiment;
pub mod geometry;
pub mod serve;
pub mod threads;
pub mod train;

pub use threads::configure_cpu_threads;

use clap::{Parser, Subcommand};

use bench::BenchCommand;
use eval::EvalArgs;
use experiment::ExperimentArgs;
use geometry::GeometryCommand;
use serve::ServeArgs;
use train::TrainArgs;

/// The command line.
#[derive(Parser)]
#[command(name = "phaseshift", version, about = "Shared trajectory backbone for signalized intersections")]
pub struct Cli {
    /// The command to run.
    #[command(subcommand)]
    pub command: Command,
}

/// The commands.
#[derive(Subcommand)]
pub enum Command {
    /// Run the HTTP service.
    Serve(ServeArgs),
    /// Print the service's OpenAPI document (JSON).
    Openapi,
    /// Trajectory-induced geometry: check against truth, data curve, pictures.
    Geometry {
        #[command(subcommand)]
        command: GeometryCommand,
    },
    /// The least-squares and IDM baselines: per-site IDM calibration.
    Baselines {
        #[command(subcommand)]
        command: baselines::BaselinesCommand,
    },
    /// The SUMO multi-intersection benchmark.
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Train one run of a regime (resumable).
    Train(TrainArgs),
    /// Evaluate one (method, site, horizon) cell, on the test split unless told the validation one;
    /// where the site has clean tracks (`truth_tracks.parquet`), also against the clean future.
    Eval(EvalArgs),
    /// Run the whole protocol and write the report.
    Experiment(ExperimentArgs),
}

/// Runs `command`.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Serve(args) => serve::run(args),
        Command::Openapi => {
            print!("{}", crate::server::openapi::spec_json());
            Ok(())
        }
        Command::Geometry { command } => geometry::run(command),
        Command::Baselines { command } => baselines::run(command),
        Command::Bench { command } => bench::run(command),
        Command::Train(args) => train::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Experiment(args) => experiment::run(args),
    }
}
