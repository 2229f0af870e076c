//! Typed errors of the model: bad input (the caller's fault, with the offending index) versus
//! failures inside the model.

use thiserror::Error;

/// A frame or its boxes cannot be processed. `field` names the offending input the way the
/// wire protocol spells it (`boxes[2].box`), so the server can put it in its 422 answer.
#[derive(Debug, Clone, Error, PartialEq)]
pub enum InputError {
    #[error("no boxes given")]
    NoBoxes,
    #[error("boxes[{index}].label: unknown class {label:?}")]
    UnknownLabel { index: usize, label: String },
    #[error("boxes[{index}].box: coordinates must be finite, got {bbox:?}")]
    NonFinite { index: usize, bbox: [f64; 4] },
    #[error("boxes[{index}].box: empty or inverted box {bbox:?} (need xmin < xmax and ymin < ymax)")]
    EmptyBox { index: usize, bbox: [f64; 4] },
    #[error("boxes[{index}].box: {bbox:?} lies outside the {width}x{height} frame")]
    OutsideFrame { index: usize, bbox: [f64; 4], width: u32, height: u32 },
    #[error("boxes: the frame has no tissue box (class 0 must come first)")]
    NoTissue,
    #[error("boxes[{index}]: tissue boxes must come before instrument boxes (SPEC §9.30)")]
    TissueNotFirst { index: usize },
    #[error("boxes: {count} boxes, at most {max} allowed")]
    TooManyBoxes { count: usize, max: usize },
    #[error("image: {0}")]
    Image(String),
}

impl InputError {
    /// The wire name of the offending field.
    pub fn field(&self) -> String {
        match self {
            InputError::UnknownLabel { index, .. } => format!("boxes[{index}].label"),
            InputError::NonFinite { index, .. }
            | InputError::EmptyBox { index, .. }
            | InputError::OutsideFrame { index, .. } => format!("boxes[{index}].box"),
            InputError::TissueNotFirst { index } => format!("boxes[{index}]"),
            InputError::NoBoxes | InputError::NoTissue | InputError::TooManyBoxes { .. } => "boxes".into(),
            InputError::Image(_) => "image".into(),
        }
    }
}

#[derive(Debug, Error)]
pub enum ModelError {
    #[error(transparent)]
    Input(#[from] InputError),
    /// Without candle's backtrace ([`without_backtrace`]): this text goes to logs and clients.
    #[error("tensor error: {0}")]
    Tensor(candle_core::Error),
    #[error("{0}")]
    Other(String),
}

impl From<candle_core::Error> for ModelError {
    fn from(e: candle_core::Error) -> Self {
        ModelError::Tensor(without_backtrace(e))
    }
}

/// `e` without the backtraces candle attaches to every error it makes while `RUST_BACKTRACE`
/// is set. Its text (`{inner}\n{backtrace}`) would put dozens of stack frames into a log line
/// or a client's JSON answer, and resolving them reads the binary's debug info: an expected
/// failure such as "no AMX on this CPU" at `serve` start-up grew the process by ≈ 130 MiB of
/// heap that way. Context and paths are kept.
pub fn without_backtrace(e: candle_core::Error) -> candle_core::Error {
    use candle_core::Error as E;
    match e {
        E::WithBacktrace { inner, .. } => without_backtrace(*inner),
        E::WithPath { inner, path } => E::WithPath { inner: Box::new(without_backtrace(*inner)), path },
        E::Context { inner, context } => E::Context { inner: Box::new(without_backtrace(*inner)), context },
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_backtrace(e: candle_core::Error) -> candle_core::Error {
        candle_core::Error::WithBacktrace { inner: Box::new(e), backtrace: Box::new(std::backtrace::Backtrace::force_capture()) }
    }

    #[test]
    fn model_errors_carry_no_backtrace_at_any_depth() {
        let leaf = with_backtrace(candle_core::Error::Msg("bf16 convolution needs AMX".into()));
        let e = with_backtrace(leaf.context("loading the extractor")).with_path("weights/model.safetensors");
        assert!(e.to_string().lines().count() > 4, "the test's error has a backtrace to strip: {e}");
        let text = ModelError::from(e).to_string();
        assert_eq!(text, "tensor error: path: \"weights/model.safetensors\" loading the extractor\nbf16 convolution needs AMX");
    }
}
