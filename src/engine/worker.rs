//! The worker thread: takes batches from the queue, runs the model, answers each job.
//! A panic inside the model fails only the frame that caused it: the batch is re-run one
//! frame at a time to find it, and the thread keeps serving.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::batcher::JobQueue;
use super::model::{FrameInput, FrameModel};
use super::stats::EngineStats;
use super::{Outcome, Payload};
use crate::model::error::ModelError;
use crate::protocol::Report;

/// How a worker forms batches, and keeps the pool awake between them.
pub(crate) struct Batching {
    pub max_batch: usize,
    pub max_wait: Duration,
    /// `EngineConfig::spin`.
    pub spin: Duration,
    /// Batches running now, on all workers: the pool spins only when none is.
    pub running: Arc<AtomicUsize>,
}

pub(crate) fn run(model: Arc<dyn FrameModel>, queue: Arc<JobQueue>, stats: Arc<EngineStats>, b: Batching) {
    while let Some(batch) = queue.next_batch(b.max_batch, b.max_wait) {
        let started = Instant::now();
        // Counted before a spin is stopped, so one started by another worker either sees this
        // batch (`spin_workers`' `busy`) or is stopped here.
        b.running.fetch_add(1, Ordering::AcqRel);
        crate::model::kernels::threads::stop_spinning();
        let n = batch.len();
        let mut replies = Vec::with_capacity(n);
        let mut inputs = Vec::with_capacity(n);
        for job in batch {
            let Payload::Ready(input) = job.payload else {
                let _ = job.reply.send(Outcome::Done {
                    result: Err(ModelError::Other("engine bug: an unprepared job reached the model".into())),
                    timings: job.timing.finish(started, job.enqueued),
                    batch_size: n,
                    frame: None,
                });
                continue;
            };
            replies.push((job.reply, job.timing.finish(started, job.enqueued)));
            inputs.push(input);
        }
        stats.batch_sizes.observe(inputs.len() as f64);
        let results = infer_isolating_panics(model.as_ref(), &inputs, &stats);
        // The model's input tensors are freed after every answer is out: freeing one (1 MB for
        // the default model) shrinks the allocator's heap, ≈ 0.3 ms, and the connection task
        // that dropped it with the frame did so before sending its answer (`bench server`).
        let mut spent = Vec::with_capacity(inputs.len());
        for (((reply, timings), result), mut input) in replies.into_iter().zip(results).zip(inputs) {
            spent.push(input.prepared.take());
            match &result {
                Ok(_) => stats.frames_ok.fetch_add(1, Ordering::Relaxed),
                Err(_) => stats.frames_failed.fetch_add(1, Ordering::Relaxed),
            };
            // The receiver may be gone (client disconnected); nothing to do then.
            let frame = Some(Box::new(input));
            let _ = reply.send(Outcome::Done { result: result.map(Box::new), timings, batch_size: n, frame });
        }
        drop(spent);
        // Keep the pool's cores awake for the next frame (`EngineConfig::spin`), unless work
        // is already there: another worker's batch on the pool, or a frame waiting or being
        // prepared (the preparer's resize shares its parts with free workers, and its frame
        // reaches a worker in a moment anyway).
        if b.running.fetch_sub(1, Ordering::AcqRel) == 1 {
            crate::model::kernels::threads::spin_workers(b.spin, || b.running.load(Ordering::Acquire) > 0 || queue.len() > 0);
        }
    }
}

fn infer_isolating_panics(model: &dyn FrameModel, inputs: &[FrameInput], stats: &EngineStats) -> Vec<Result<Report, ModelError>> {
    match catch_unwind(AssertUnwindSafe(|| model.infer_batch(inputs))) {
        Ok(results) if results.len() == inputs.len() => results,
        Ok(results) => {
            let msg = format!("model returned {} results for {} frames", results.len(), inputs.len());
            tracing::error!("{msg}");
            inputs.iter().map(|_| Err(ModelError::Other(msg.clone()))).collect()
        }
        Err(panic) if inputs.len() == 1 => {
            stats.panics.fetch_add(1, Ordering::Relaxed);
            vec![Err(panicked(panic))]
        }
        Err(_) => {
            tracing::warn!(frames = inputs.len(), "model panicked on a batch; re-running its frames one by one");
            inputs.chunks(1).flat_map(|one| infer_isolating_panics(model, one, stats)).collect()
        }
    }
}

fn panicked(payload: Box<dyn std::any::Any + Send>) -> ModelError {
    let msg = panic_message(&payload);
    tracing::error!(panic = %msg, "model panicked on a frame");
    ModelError::Other(format!("model panicked: {msg}"))
}

pub(crate) fn panic_message(payload: &Box<dyn std::any::Any + Send>) -> String {
    payload
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| payload.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "non-string panic payload".into())
}
