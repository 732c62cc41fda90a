//! The inference core of the service, below its HTTP and gRPC adapters: a prediction request
//! checked and turned into tokens ([`predict`]), rolled out on a checkpoint's batching queue
//! ([`batcher`]) or sampled by a physics candidate ([`physics`]), with the checkpoint chosen by
//! routing and the models and maps cached ([`core`]); routed predictions kept open for what
//! happened next and scored on it in the background ([`outcomes`]); and the rolling per-site
//! buffers that dashboards post to ([`live`]) and the prediction streams over them ([`stream`]).

pub mod batcher;
pub mod core;
pub mod live;
pub mod outcomes;
pub mod physics;
pub mod predict;
pub mod stream;

pub use core::{Core, ErrorDetail, PredictResponse, ServeError, ServedBy, Serving};
