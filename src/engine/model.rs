//! The one seam between the engine and the model: anything that turns decoded frames with
//! boxes into Reports. `model::mtl::MtlModel` implements it.

use crate::model::error::ModelError;
use crate::protocol::{BoxInput, ModelInfo, Report};

/// A decoded frame and its boxes, ready for the model.
pub struct FrameInput {
    pub image: image::RgbImage,
    pub boxes: Vec<BoxInput>,
}

pub trait FrameModel: Send + Sync + 'static {
    fn info(&self) -> ModelInfo;
    /// Run several frames (possibly from several streams). One result per input, in order;
    /// one frame's error does not fail the others.
    fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>>;
}
