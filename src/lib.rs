//! PhaseShift: one trajectory backbone shared across signalized intersections.
//!
//! The rooms are layers, lowest first, each importing only those below it (`docs/design.md`;
//! `tests/architecture.rs` keeps the order): [`util`] → [`data`] (recordings, importers,
//! partitions, windows) → [`geometry`] → [`harmonize`] → [`dataset`] → [`model`] →
//! [`checkpoint`] → [`baselines`] → [`eval`] → [`train`] → [`benchmark`] (the SUMO benchmark
//! that stands in for field data) → [`experiment`] → [`registry`] → [`serve`] (the inference
//! core) → [`server`] (the thin HTTP adapter) → [`perf`] and [`cli`].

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
