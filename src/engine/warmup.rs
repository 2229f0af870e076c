//! A few synthetic frames through the model before the server listens.
//!
//! Why: a fresh process fills its activation-buffer pools, faults in its maps and packs what it
//! packs lazily over its first frames, which then run slower than every later one (the default
//! model in bf16: 24 ms for the first frame, 12–19 ms from the third on; docs/PERFORMANCE.md log
//! entry 44). Served cold, those are the first frames of the first stream, and over a session
//! they sit among its slowest — its p99. Warmed, the first camera frame finds the pools filled
//! and the buffers mapped.

use std::time::Instant;

use super::model::{FrameInput, FrameModel};
use crate::protocol::BoxInput;

/// Warm-up frames `serve` runs by default (`--warmup-frames`): a fresh process's first two or
/// three frames run 15–60 % slower than later ones (`bench model --samples`, log entry 44).
pub const DEFAULT_WARMUP_FRAMES: usize = 3;
/// Camera frame size of the warm-up frames: EndoVis18's.
pub const WARMUP_FRAME: (u32, u32) = (1280, 1024);
/// Boxes per warm-up frame: tissue and two instruments.
const WARMUP_BOXES: usize = 3;

/// How long each warm-up frame took (preprocessing and model), in order.
#[derive(Debug, Clone, PartialEq)]
pub struct WarmUp {
    pub frames_ms: Vec<f64>,
}

/// Run `frames` synthetic frames of `size` through `model` (`prepare`, then `infer_batch`), one
/// at a time as a lone stream's frames run. Fails on the first frame the model refuses, naming
/// it; the caller decides whether that stops the server.
pub fn warm_up(model: &dyn FrameModel, frames: usize, size: (u32, u32)) -> anyhow::Result<WarmUp> {
    if frames == 0 {
        return Ok(WarmUp { frames_ms: vec![] });
    }
    let (image, boxes) = warmup_frame(size, &model.info().node_classes)?;
    let mut frames_ms = Vec::with_capacity(frames);
    for i in 0..frames {
        let mut frame = FrameInput::new(image.clone(), boxes.clone());
        let start = Instant::now();
        let answer = model.prepare(&mut frame).and_then(|()| model.infer_batch(std::slice::from_ref(&frame)).remove(0));
        answer.map_err(|e| anyhow::anyhow!("warm-up frame {} of {frames}: the model refused it: {e}", i + 1))?;
        frames_ms.push(start.elapsed().as_secs_f64() * 1e3);
    }
    Ok(WarmUp { frames_ms })
}

/// The warm-up frame: a plain gradient (what it shows does not matter, only its size; the
/// project's scene renderer added ≈ 0.9 s to a release build's start for a 1280×1024 frame),
/// the tissue box over the whole frame, then instrument boxes of a quarter frame each.
fn warmup_frame((w, h): (u32, u32), classes: &[String]) -> anyhow::Result<(image::RgbImage, Vec<BoxInput>)> {
    if classes.len() < 2 {
        anyhow::bail!("warm-up: the model has {} node classes; a frame needs tissue + one instrument", classes.len());
    }
    if w < 4 || h < 4 {
        anyhow::bail!("warm-up: frame size {w}x{h} is too small");
    }
    let image = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, 96]));
    let full = [0.0, 0.0, (w - 1) as f64, (h - 1) as f64];
    let mut boxes = vec![BoxInput { label: classes[0].clone(), bbox: full }];
    for i in 1..WARMUP_BOXES {
        let (bw, bh) = (w / 4, h / 4);
        let (x0, y0) = ((i as u32 * w / 3).min(w - bw), (i as u32 * h / 3).min(h - bh));
        let label = classes[1 + (i - 1) % (classes.len() - 1)].clone();
        boxes.push(BoxInput { label, bbox: [x0 as f64, y0 as f64, (x0 + bw - 1) as f64, (y0 + bh - 1) as f64] });
    }
    Ok((image, boxes))
}

/// [`warm_up`] at [`WARMUP_FRAME`], logged; a frame the model refuses is a warning, not a
/// reason to stop (real frames may still be served). For the servers (`serve`, `bench server`).
pub fn warm_up_and_log(model: &dyn FrameModel, frames: usize) {
    if frames == 0 {
        return;
    }
    match warm_up(model, frames, WARMUP_FRAME) {
        Ok(w) => tracing::info!(frames, first_ms = %format!("{:.1}", w.frames_ms[0]), last_ms = %format!("{:.1}", w.frames_ms[frames - 1]), "warmed up"),
        Err(e) => eprintln!("warning: {e:#}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::error::ModelError;
    use crate::protocol::{ModelInfo, Report};
    use std::sync::Mutex;

    /// What `Recorder` saw of one frame: width, height, box labels, whether it was prepared.
    type Seen = (u32, u32, Vec<String>, bool);

    /// Records what it is given; refuses the frame numbered `refuse` (0-based), if any.
    struct Recorder {
        seen: Mutex<Vec<Seen>>,
        refuse: Option<usize>,
    }

    impl FrameModel for Recorder {
        fn info(&self) -> ModelInfo {
            ModelInfo { node_classes: vec!["kidney".into(), "forceps".into(), "scissors".into()], ..crate::engine::tests::test_info("recorder") }
        }
        fn prepare(&self, frame: &mut FrameInput) -> Result<(), ModelError> {
            frame.prepared = Some(candle_core::Tensor::zeros(1, candle_core::DType::F32, &candle_core::Device::Cpu)?);
            Ok(())
        }
        fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>> {
            let mut seen = self.seen.lock().unwrap();
            frames
                .iter()
                .map(|f| {
                    seen.push((f.image.width(), f.image.height(), f.boxes.iter().map(|b| b.label.clone()).collect(), f.prepared.is_some()));
                    if Some(seen.len() - 1) == self.refuse {
                        return Err(ModelError::Other("no".into()));
                    }
                    Ok(Report::default())
                })
                .collect()
        }
    }

    #[test]
    fn each_frame_is_prepared_then_run_alone_at_the_asked_size() {
        let model = Recorder { seen: Mutex::new(vec![]), refuse: None };
        let w = warm_up(&model, 3, (320, 256)).unwrap();
        assert_eq!(w.frames_ms.len(), 3);
        let seen = model.seen.lock().unwrap();
        assert_eq!(seen.len(), 3);
        for (width, height, labels, prepared) in seen.iter() {
            assert_eq!((*width, *height), (320, 256));
            assert!(*prepared, "infer_batch got a frame `prepare` had not seen");
            assert_eq!(labels.len(), WARMUP_BOXES);
            assert_eq!(labels[0], "kidney", "tissue box first");
            assert!(labels[1..].iter().all(|l| l != "kidney"), "{labels:?}");
        }
        drop(seen);
        assert!(warm_up(&model, 0, (320, 256)).unwrap().frames_ms.is_empty());
    }

    #[test]
    fn a_refused_frame_is_an_error_naming_it() {
        let model = Recorder { seen: Mutex::new(vec![]), refuse: Some(1) };
        let e = warm_up(&model, 3, (64, 64)).unwrap_err().to_string();
        assert!(e.contains("warm-up frame 2 of 3") && e.contains("no"), "{e}");
        assert_eq!(model.seen.lock().unwrap().len(), 2, "stopped at the refused frame");
    }
}
