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

use batcher::JobQueue;
pub use batcher::SubmitError;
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
        Self { queue_capacity: 64, max_batch: 8, max_batch_wait: Duration::ZERO, workers: 1 }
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
        /// Boxed: a Report is large next to `Dropped`, and outcomes travel through channels.
        result: Result<Box<Report>, ModelError>,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::BoxInput;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Echoes the frame width as the caption; blocks each batch until `gate` allows.
    struct Echo {
        gate: Mutex<std::sync::mpsc::Receiver<()>>,
        batches: Mutex<Vec<usize>>,
        calls: AtomicUsize,
    }

    impl FrameModel for Echo {
        fn info(&self) -> ModelInfo {
            ModelInfo {
                name: "echo".into(),
                variant: "frame".into(),
                node_classes: vec![],
                interactions: vec![],
                vocab_size: 0,
                weights_hash: String::new(),
                caption_regions: 6,
                precision: None,
            }
        }
        fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>> {
            self.calls.fetch_add(1, Ordering::SeqCst);
            let _ = self.gate.lock().unwrap().recv();
            self.batches.lock().unwrap().push(frames.len());
            frames
                .iter()
                .map(|f| {
                    if f.image.width() == 13 {
                        panic!("unlucky frame");
                    }
                    Ok(Report {
                        nodes: vec![],
                        edges: vec![],
                        caption: f.image.width().to_string(),
                        timings_ms: Default::default(),
                        notes: vec![],
                        model: None,
                        session: None,
                        seq: None,
                    })
                })
                .collect()
        }
    }

    fn frame(w: u32) -> FrameInput {
        FrameInput { image: image::RgbImage::new(w, 1), boxes: vec![BoxInput { label: "kidney".into(), bbox: [0.0; 4] }] }
    }

    fn caption(rx: oneshot::Receiver<Outcome>) -> Result<String, String> {
        match rx.blocking_recv().unwrap() {
            Outcome::Done { result: Ok(r), .. } => Ok(r.caption),
            Outcome::Done { result: Err(e), .. } => Err(e.to_string()),
            Outcome::Dropped(d) => Err(format!("{d:?}")),
        }
    }

    fn start(capacity: usize, max_batch: usize) -> (Engine, std::sync::mpsc::Sender<()>, Arc<Echo>) {
        let (tx, rx) = std::sync::mpsc::channel();
        let model = Arc::new(Echo { gate: Mutex::new(rx), batches: Mutex::default(), calls: AtomicUsize::new(0) });
        let cfg = EngineConfig { queue_capacity: capacity, max_batch, max_batch_wait: Duration::from_millis(1), workers: 1 };
        (Engine::start(model.clone(), &cfg).unwrap(), tx, model)
    }

    fn wait_for_calls(m: &Echo, n: usize) {
        while m.calls.load(Ordering::SeqCst) < n {
            std::thread::sleep(Duration::from_millis(1));
        }
    }

    #[test]
    fn newest_frame_of_a_stream_replaces_its_queued_one_and_a_full_queue_refuses() {
        let (engine, gate, model) = start(2, 8);
        let running = engine.submit(frame(1), Some(7)).unwrap();
        wait_for_calls(&model, 1); // frame 1 is inside the model now
        let stale = engine.submit(frame(2), Some(7)).unwrap();
        let other = engine.submit(frame(3), Some(8)).unwrap();
        let newest = engine.submit(frame(4), Some(7)).unwrap();
        assert_eq!(engine.queue_depth(), 2, "the replacement took the stale frame's slot");
        assert_eq!(engine.submit(frame(5), None).err(), Some(SubmitError::Overloaded));
        assert_eq!(caption(stale), Err("Superseded".into()));
        gate.send(()).unwrap();
        gate.send(()).unwrap();
        assert_eq!(caption(running).unwrap(), "1");
        assert_eq!(caption(other).unwrap(), "3");
        assert_eq!(caption(newest).unwrap(), "4");
        assert_eq!(*model.batches.lock().unwrap(), vec![1, 2], "the two queued frames ran as one batch");
    }

    #[test]
    fn a_panicking_frame_fails_alone_and_shutdown_drains_the_queue() {
        let (engine, gate, model) = start(8, 8);
        let first = engine.submit(frame(1), None).unwrap();
        wait_for_calls(&model, 1);
        let queued: Vec<_> = [12, 13, 14].into_iter().map(|w| engine.submit(frame(w), None).unwrap()).collect();
        for _ in 0..8 {
            gate.send(()).unwrap();
        }
        let stopper = std::thread::spawn(move || {
            engine.shutdown();
            assert_eq!(engine.submit(frame(1), None).err(), Some(SubmitError::ShuttingDown));
        });
        assert_eq!(caption(first).unwrap(), "1");
        let got: Vec<_> = queued.into_iter().map(caption).collect();
        assert_eq!(got[0].as_deref(), Ok("12"));
        assert!(got[1].as_ref().unwrap_err().contains("panicked: unlucky frame"), "{:?}", got[1]);
        assert_eq!(got[2].as_deref(), Ok("14"));
        stopper.join().unwrap();
        // The first frame alone, the batch of three (panics), then each of the three alone.
        assert_eq!(model.calls.load(Ordering::SeqCst), 1 + 1 + 3);
        assert_eq!(*model.batches.lock().unwrap(), vec![1, 3, 1, 1, 1]);
    }
}
