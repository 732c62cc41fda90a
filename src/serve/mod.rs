//! The inference core of the service, below its HTTP and gRPC adapters: a prediction request
//! checked and turned into tokens ([`predict`]), rolled out on a checkpoint's batching queue
//! ([`batcher`]) or sampled by a physics candidate ([`physics`]), with the checkpoint chosen by
//! routing and the models and maps cached ([`core`]); and the rolling per-site buffers that
//! prediction streams read ([`live`]).

pub mod batcher;
pub mod core;
pub mod live;
pub mod physics;
pub mod predict;

pub use core::{Core, PredictResponse, ServeError, Served, ServedBy, Serving};
