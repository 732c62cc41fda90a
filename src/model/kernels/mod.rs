//! The backbone's hand-written kernels, by device: [`cpu`] holds the fused f32 inference
//! kernels and the CPU threading policy that the layers of [`super::phaseshift`] branch to.
//! On CUDA the layers run candle's own operations.

pub mod cpu;
