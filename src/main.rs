//! The `phaseshift` command line: the service and the benchmark tools ([`phaseshift::cli`]).

use clap::Parser;

fn main() -> anyhow::Result<()> {
    // SAFETY: no other thread exists yet.
    unsafe { phaseshift::cli::configure_cpu_threads() };
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    phaseshift::cli::run(phaseshift::cli::Cli::parse().command)
}
