//! The SUMO benchmark that stands in for the paper's field data: the five site definitions,
//! the randomized sites, the generator that runs SUMO and applies the roadside-sensing layer,
//! and the site table.
//!
//! Nothing here is needed at serve time. [`perf`] times the model itself.

pub mod camera;
pub mod generate;
pub mod perf;
pub mod random;
pub mod random_stats;
pub mod sensing;
pub mod sites;
pub mod stats;
pub mod truth;
