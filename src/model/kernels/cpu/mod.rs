//! Fused CPU kernels: element-wise work and the threading policy ([`ops`]), the attention core
//! ([`attend`]), the attention projections ([`project`]) and the spatial encoder's tokenizers
//! ([`tokenize`]), each checked against the composite candle form it replaces.

pub mod attend;
pub mod ops;
pub mod project;
pub mod tokenize;
