//! Timing benchmarks beside the command line: the model's rollout and training throughput
//! ([`model`], `phaseshift bench perf`) and the harmonizer's ([`harmonizer`], `phaseshift bench
//! harmonize`). Nothing here is needed at serve time.

pub mod harmonizer;
pub mod model;
