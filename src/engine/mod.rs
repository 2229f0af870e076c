//! The inference engine: runs a model on its own thread(s) behind a bounded queue, so the
//! async server never blocks on tensors. Frames from all streams share one queue and are
//! batched together (up to `max_batch`, waiting at most `max_batch_wait` for company).

pub mod batcher;
pub mod model;
pub mod stats;
mod worker;

use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

pub use batcher::SubmitError;
use batcher::JobQueue;
use model::{FrameInput, FrameModel};
use stats::EngineStats;

use crate::model::error::ModelError;
use crate::protocol::{ModelInfo, Report};

/// Identifies a live stream: at most one of its frames waits in the queue at a time.
pub type StreamKey = u64;

#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// Frames that may wait for the model, all streams together; beyond it submissions are refused.
    pub queue_capacity: usize,
    pub max_batch: usize,
    pub max_batch_wait: Duration,
    /// Worker threads, each calling `infer_batch` on the shared model.
    pub workers: usize,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self { queue_capacity: 64, max_batch: 8, max_batch_wait: Duration::from_millis(2), workers: 1 }
    }
}

/// Why a queued frame was not run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// A newer frame of the same stream replaced it in the queue.
    Superseded,
}

/// The answer to one submitted frame.
#[derive(Debug)]
pub enum Outcome {
    Done {
        result: Result<Report, ModelError>,
        /// Time between submission and the start of its batch.
        queue_ms: f64,
        batch_size: usize,
    },
    Dropped(DropReason),
}

pub(crate) struct Job {
    input: FrameInput,
    stream: Option<StreamKey>,
    enqueued: Instant,
    reply: oneshot::Sender<Outcome>,
}

pub struct Engine {
    queue: Arc<JobQueue>,
    stats: Arc<EngineStats>,
    info: ModelInfo,
    workers: Mutex<Vec<JoinHandle<()>>>,
}

impl Engine {
    /// Spawn the worker threads.
    pub fn start(model: Arc<dyn FrameModel>, cfg: &EngineConfig) -> std::io::Result<Engine> {
        let queue = Arc::new(JobQueue::new(cfg.queue_capacity));
        let stats = Arc::new(EngineStats::default());
        let info = model.info();
        let mut workers = Vec::new();
        for i in 0..cfg.workers.max(1) {
            let (model, queue, stats) = (model.clone(), queue.clone(), stats.clone());
            let (max_batch, max_wait) = (cfg.max_batch.max(1), cfg.max_batch_wait);
            workers.push(
                std::thread::Builder::new()
                    .name(format!("surgscene-engine-{i}"))
                    .spawn(move || worker::run(model, queue, stats, max_batch, max_wait))?,
            );
        }
        Ok(Engine { queue, stats, info, workers: Mutex::new(workers) })
    }

    /// Queue a frame; never blocks. A frame tagged with `stream` replaces that stream's frame
    /// still waiting in the queue, whose receiver then gets `Outcome::Dropped(Superseded)`.
    pub fn submit(&self, input: FrameInput, stream: Option<StreamKey>) -> Result<oneshot::Receiver<Outcome>, SubmitError> {
        let (reply, rx) = oneshot::channel();
        let job = Job { input, stream, enqueued: Instant::now(), reply };
        match self.queue.push(job) {
            Ok(Some(old)) => {
                let _ = old.reply.send(Outcome::Dropped(DropReason::Superseded));
                Ok(rx)
            }
            Ok(None) => Ok(rx),
            Err((e, _job)) => Err(e),
        }
    }

    pub fn queue_depth(&self) -> usize {
        self.queue.len()
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    pub fn stats(&self) -> &EngineStats {
        &self.stats
    }

    /// Refuse new frames, let the workers finish the queued ones, and join them. Blocks: call it
    /// from a blocking context. Idempotent.
    pub fn shutdown(&self) {
        self.queue.close();
        let workers: Vec<_> = std::mem::take(&mut *self.workers.lock().unwrap_or_else(|p| p.into_inner()));
        for w in workers {
            if w.join().is_err() {
                tracing::error!("an engine worker thread panicked outside the model");
            }
        }
    }
}

impl Drop for Engine {
    fn drop(&mut self) {
        self.queue.close();
    }
}
