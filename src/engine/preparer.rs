//! The preparer thread: takes pending jobs (newest frame of each stream only: older ones were
//! replaced while pending and never reach it), decodes them and runs the model's `prepare`,
//! then hands them to the workers. It runs while the model works on earlier frames, so decode
//! and preprocessing leave the model's critical path whenever the model is busy.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use super::batcher::JobQueue;
use super::model::{FrameInput, FrameModel, FrameSource};
use super::stats::EngineStats;
use super::{DropReason, Job, Outcome, Payload};
use crate::model::error::ModelError;

pub(crate) fn run(model: Arc<dyn FrameModel>, queue: Arc<JobQueue>, stats: Arc<EngineStats>) {
    while let Some(mut job) = queue.next_to_prepare() {
        let stream = job.stream;
        job.timing.prepare_started = Some(Instant::now());
        let payload = std::mem::replace(&mut job.payload, Payload::Taken);
        match prepare(model.as_ref(), payload, &mut job) {
            Ok(input) => {
                job.payload = Payload::Ready(input);
                if let Some(old) = queue.finish_preparing(stream, Some(job)) {
                    let _ = old.reply.send(Outcome::Dropped(DropReason::Superseded));
                }
            }
            Err(e) => {
                queue.finish_preparing(stream, None);
                stats.frames_failed.fetch_add(1, Ordering::Relaxed);
                let timings = job.timing.finish(Instant::now(), job.enqueued);
                let _ = job.reply.send(Outcome::Done { result: Err(e), timings, batch_size: 0, frame: None });
            }
        }
    }
}

/// Decode (if still encoded) and run the model's `prepare`, timing each; a panic in either
/// fails only this frame.
fn prepare(model: &dyn FrameModel, payload: Payload, job: &mut Job) -> Result<FrameInput, ModelError> {
    let source = match payload {
        Payload::Source(s) => s,
        Payload::Ready(input) => return Ok(input),
        Payload::Taken => return Err(ModelError::Other("engine bug: a job was prepared twice".into())),
    };
    let t = Instant::now();
    let mut input = match source {
        FrameSource::Decoded(input) => input,
        FrameSource::Encoded(decode) => catch_unwind(AssertUnwindSafe(decode)).map_err(|p| panicked("decoding", p))??,
    };
    job.timing.decode_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    // Preprocessing may hand work to the pool: workers still spinning after the last batch
    // (`EngineConfig::spin`) go back to it. They spun through the decode above, which runs
    // here alone (a strip decode shares its parts and stops them itself).
    crate::model::kernels::threads::stop_spinning();
    catch_unwind(AssertUnwindSafe(|| model.prepare(&mut input))).map_err(|p| panicked("preprocessing", p))??;
    job.timing.preprocess_ms = t.elapsed().as_secs_f64() * 1e3;
    Ok(input)
}

fn panicked(stage: &str, payload: Box<dyn std::any::Any + Send>) -> ModelError {
    let msg = super::worker::panic_message(&payload);
    tracing::error!(panic = %msg, "{stage} a frame panicked");
    ModelError::Other(format!("{stage} panicked: {msg}"))
}
