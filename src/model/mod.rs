//! The multi-task model: a shared feature extractor feeding a caption head and an
//! interaction-graph head (SPEC §0–§5).

pub mod config;
pub mod error;
pub mod validate;
