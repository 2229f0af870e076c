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
    #[error("tensor error: {0}")]
    Tensor(#[from] candle_core::Error),
    #[error("{0}")]
    Other(String),
}
