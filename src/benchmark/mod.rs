//! The SUMO benchmark that stands in for the paper's field data: the five site definitions,
//! the randomized sites, the generator that runs SUMO and applies the roadside-sensing layer,
//! the truth sidecars, the site table, and the checks of induced geometry against that truth.
//!
//! Nothing here is needed at serve time.

pub mod camera;
pub mod fixture;
pub mod generate;
pub mod geometry_check;
pub mod geometry_curve;
pub mod geometry_render;
pub mod random;
pub mod random_stats;
pub mod sensing;
pub mod sites;
pub mod stats;
pub mod truth;
