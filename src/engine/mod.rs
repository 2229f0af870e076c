//! The inference engine: runs a model on its own thread(s) behind a bounded queue, so the
//! async server never blocks on tensors.

pub mod model;
