//! The five benchmark site definitions (being written).

/// The benchmark's site ids, in the paper's order.
pub const SITE_IDS: [&str; 5] = ["s7", "s8", "s9", "s10", "s22"];
