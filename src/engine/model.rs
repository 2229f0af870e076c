//! The one seam between the engine and the model: anything that turns decoded frames with
//! boxes into Reports. `model::mtl::MtlModel` implements it.

use crate::model::error::ModelError;
use crate::model::kernels::buffers::BufferPool;
use crate::protocol::{BoxInput, ModelInfo, Report};

/// A decoded frame and its boxes, ready for the model.
pub struct FrameInput {
    pub image: image::RgbImage,
    pub boxes: Vec<BoxInput>,
    /// The model's input tensor for this frame, built ahead by `FrameModel::prepare` on the
    /// engine's preparer thread (so it overlaps the previous frame's model run); None: the
    /// model builds it inside `infer_batch`.
    pub prepared: Option<candle_core::Tensor>,
}

impl std::fmt::Debug for FrameInput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrameInput")
            .field("image", &self.image.dimensions())
            .field("boxes", &self.boxes.len())
            .field("prepared", &self.prepared.as_ref().map(|t| t.dims().to_vec()))
            .finish()
    }
}

/// Decoded RGB frames, reused: `server::limits::decode` decodes into them, a dropped
/// `FrameInput` gives its pixels back. A 1280×1024 frame is 3.9 MB; freed, it was unmapped on the
/// thread that dropped it (the connection's task, 0.8 ms p50 on the answer's path: `bench
/// server`, docs/PERFORMANCE.md log entry 25), and the next decode faulted a fresh mapping in.
/// One stream has up to three frames in flight (queued, in the model, being answered); at most
/// four frames and 32 MiB stay pooled (four 1280×1024 frames, or one 4K frame), more streams
/// allocate as before.
pub(crate) static FRAME_PIXELS: BufferPool<u8> = BufferPool::bounded(4, 32 << 20);

impl Drop for FrameInput {
    fn drop(&mut self) {
        FRAME_PIXELS.give(std::mem::take(&mut self.image).into_raw());
    }
}

impl FrameInput {
    pub fn new(image: image::RgbImage, boxes: Vec<BoxInput>) -> Self {
        Self { image, boxes, prepared: None }
    }
}

/// Turns what the server received into a `FrameInput`; run on a preparer thread, and only for
/// a frame that is still its stream's newest when its turn comes. Errors are the caller's
/// (an undecodable image: `ModelError::Input`).
pub type Decode = Box<dyn FnOnce() -> Result<FrameInput, ModelError> + Send>;

/// What `Engine::submit` takes.
pub enum FrameSource {
    /// Already decoded.
    Decoded(FrameInput),
    /// Still encoded: decoded by the engine, lazily.
    Encoded(Decode),
}

pub trait FrameModel: Send + Sync + 'static {
    fn info(&self) -> ModelInfo;

    /// Per-frame preprocessing that needs no other frame (validation, resize/crop, tensor
    /// build), stored in `frame.prepared`. The engine calls it on its preparer thread before
    /// the frame waits for the model; an error answers the frame without running it. The
    /// default does nothing: `infer_batch` then does all the work.
    fn prepare(&self, frame: &mut FrameInput) -> Result<(), ModelError> {
        let _ = frame;
        Ok(())
    }

    /// Run several frames (possibly from several streams). One result per input, in order;
    /// one frame's error does not fail the others.
    fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>>;
}
