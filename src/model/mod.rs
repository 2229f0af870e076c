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

/// The fast-or-reference switch of an inference path, read from environment variable `var`
/// (`SURGSCENE_CONV`, `SURGSCENE_CAPTION`): unset, empty or `fast` → `Ok(true)`, `candle` →
/// `Ok(false)`. Any other value is an error, so a typo does not silently measure the wrong path.
pub(crate) fn env_picks_fast(var: &str) -> candle_core::Result<bool> {
    match std::env::var(var) {
        Err(_) => Ok(true),
        Ok(v) => match v.trim().to_ascii_lowercase().as_str() {
            "" | "fast" => Ok(true),
            "candle" => Ok(false),
            other => candle_core::bail!("{var}={other:?}: expected \"fast\" or \"candle\""),
        },
    }
}
