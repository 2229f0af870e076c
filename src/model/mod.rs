//! The multi-task model: a shared feature extractor feeding a caption head and an
//! interaction-graph head (SPEC §0–§5).

pub mod caption;
pub mod cbs;
pub mod config;
pub mod error;
pub mod extractor;
pub mod graph;
pub mod init;
pub mod kernels;
pub mod mtl;
pub mod seeded_init;
pub mod validate;
