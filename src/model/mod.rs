//! The multi-task model: a shared feature extractor feeding a caption head and an
//! interaction-graph head (SPEC §0–§5).

pub mod caption;
pub mod cbs;
pub mod config;
pub mod error;
