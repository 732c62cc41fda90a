//! The SUMO benchmark that stands in for the paper's field data: the five site definitions,
//! the generator that runs SUMO and applies the roadside-sensing layer, and the site table.
//!
//! Nothing here is needed at serve time. [`perf`] times the model itself.

pub mod generate;
pub mod perf;
pub mod sensing;
pub mod sites;
pub mod stats;
pub mod truth;
