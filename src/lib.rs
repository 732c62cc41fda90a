//! PhaseShift: one trajectory backbone shared across signalized intersections.
//!
//! The rooms follow the data flow of `DESIGN.md`: [`data`] (recordings, importers, partitions,
//! windows) → geometry → harmonize → model → eval; [`bench`] builds the SUMO benchmark that
//! stands in for field data, and [`server`] is the thin HTTP adapter over the library.

pub mod baselines;
pub mod benchmark;
pub mod checkpoint;
pub mod cli;
pub mod data;
pub mod dataset;
pub mod eval;
pub mod experiment;
pub mod geometry;
pub mod harmonize;
pub mod model;
pub mod perf;
pub mod registry;
pub mod serve;
pub mod server;
pub mod train;
pub mod util;
