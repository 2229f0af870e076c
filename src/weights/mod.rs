//! Weights on disk: the native folder format, and import of the authors' PyTorch files.

pub mod import;
pub mod native;
pub mod torch;
