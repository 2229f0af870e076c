//! The inference engine: runs a model on its own thread(s) behind a bounded queue, so the
//! async server never blocks on tensors. Frames from all streams share one queue and are
//! batched together (up to `max_batch`, waiting at most `max_batch_wait` for company).
//! Frames arrive still encoded: a preparer thread decodes and preprocesses each stream's newest
//! frame while the model runs earlier ones (`batcher` has the two stages).

pub mod batcher;
pub mod model;
mod preparer;
pub mod stats;
pub mod warmup;
mod worker;

use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use batcher::JobQueue;
pub use batcher::SubmitError;
use model::{FrameInput, FrameModel, FrameSource};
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
    /// Preparer threads, decoding and preprocessing frames ahead of the workers.
    pub preparers: usize,
    /// After each batch the compute pool's workers busy-wait this long for the next frame
    /// instead of sleeping (`serve --spin-ms`; `kernels::threads::spin_workers`). Zero: they sleep.
    pub spin: Duration,
}

impl Default for EngineConfig {
    fn default() -> Self {
        Self { queue_capacity: 64, max_batch: 8, max_batch_wait: Duration::ZERO, workers: 1, preparers: 1, spin: Duration::ZERO }
    }
}

/// Why a queued frame was not run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DropReason {
    /// A newer frame of the same stream replaced it in the queue.
    Superseded,
}

/// Where a frame's time went before the model started on it (ms).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FrameTimings {
    /// Waiting: submission → start of its batch, less `decode` and `preprocess`.
    pub queue_ms: f64,
    /// Decoding the encoded frame (0 for a frame submitted decoded).
    pub decode_ms: f64,
    /// The model's `prepare` (resize/crop, tensor build).
    pub preprocess_ms: f64,
}

/// The answer to one submitted frame.
#[derive(Debug)]
pub enum Outcome {
    Done {
        /// Boxed: a Report is large next to `Dropped`, and outcomes travel through channels.
        result: Result<Box<Report>, ModelError>,
        timings: FrameTimings,
        /// Frames in its `infer_batch` call; 0 when it failed before the model.
        batch_size: usize,
        /// The decoded frame, handed back (e.g. for a watch preview, made after the answer);
        /// None when it failed before the model.
        frame: Option<Box<FrameInput>>,
    },
    Dropped(DropReason),
}

/// A job's frame as it moves through the stages.
pub(crate) enum Payload {
    Source(FrameSource),
    Ready(FrameInput),
    /// Momentarily, while a preparer works on it.
    Taken,
}

/// Stage times recorded on the way.
#[derive(Default)]
pub(crate) struct JobTiming {
    prepare_started: Option<Instant>,
    decode_ms: f64,
    preprocess_ms: f64,
}

impl JobTiming {
    /// The frame's timings when the model (or a failure) takes it at `now`.
    fn finish(&self, now: Instant, enqueued: Instant) -> FrameTimings {
        let elapsed = now.saturating_duration_since(enqueued).as_secs_f64() * 1e3;
        FrameTimings {
            queue_ms: (elapsed - self.decode_ms - self.preprocess_ms).max(0.0),
            decode_ms: self.decode_ms,
            preprocess_ms: self.preprocess_ms,
        }
    }
}

pub(crate) struct Job {
    payload: Payload,
    stream: Option<StreamKey>,
    enqueued: Instant,
    timing: JobTiming,
    reply: oneshot::Sender<Outcome>,
}

pub struct Engine {
    queue: Arc<JobQueue>,
    stats: Arc<EngineStats>,
    info: ModelInfo,
    /// Preparers first, then workers: joined in that order at shutdown.
    workers: Mutex<Vec<JoinHandle<()>>>,
}

impl Engine {
    /// Spawn the worker threads.
    pub fn start(model: Arc<dyn FrameModel>, cfg: &EngineConfig) -> std::io::Result<Engine> {
        let queue = Arc::new(JobQueue::new(cfg.queue_capacity));
        let stats = Arc::new(EngineStats::default());
        let info = model.info();
        let mut workers = Vec::new();
        for i in 0..cfg.preparers.max(1) {
            let (model, queue, stats) = (model.clone(), queue.clone(), stats.clone());
            workers.push(
                std::thread::Builder::new()
                    .name(format!("surgscene-prepare-{i}"))
                    .spawn(move || preparer::run(model, queue, stats))?,
            );
        }
        let running = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        for i in 0..cfg.workers.max(1) {
            let (model, queue, stats) = (model.clone(), queue.clone(), stats.clone());
            let batching = worker::Batching { max_batch: cfg.max_batch.max(1), max_wait: cfg.max_batch_wait, spin: cfg.spin, running: running.clone() };
            workers.push(
                std::thread::Builder::new()
                    .name(format!("surgscene-engine-{i}"))
                    .spawn(move || worker::run(model, queue, stats, batching))?,
            );
        }
        Ok(Engine { queue, stats, info, workers: Mutex::new(workers) })
    }

    /// Queue a frame; never blocks. A frame tagged with `stream` replaces that stream's frame
    /// still waiting in the queue (undecoded, or prepared and waiting for the model), whose
    /// receiver then gets `Outcome::Dropped(Superseded)`.
    pub fn submit(&self, source: FrameSource, stream: Option<StreamKey>) -> Result<oneshot::Receiver<Outcome>, SubmitError> {
        let (reply, rx) = oneshot::channel();
        let job = Job { payload: Payload::Source(source), stream, enqueued: Instant::now(), timing: JobTiming::default(), reply };
        match self.queue.push(job) {
            Ok(Some(old)) => {
                let _ = old.reply.send(Outcome::Dropped(DropReason::Superseded));
                Ok(rx)
            }
            Ok(None) => Ok(rx),
            Err((e, _job)) => Err(e),
        }
    }

    /// Frames waiting, in any stage (to decode, being decoded, ready for the model).
    pub fn queue_depth(&self) -> usize {
        self.queue.len()
    }

    /// Frames decoded and preprocessed, waiting for the model.
    pub fn ready_depth(&self) -> usize {
        self.queue.ready_len()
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

    /// A frame-variant model called `name` with no classes (the engine's test models).
    pub(crate) fn test_info(name: &str) -> ModelInfo {
        ModelInfo {
            name: name.into(),
            variant: "frame".into(),
            node_classes: vec![],
            interactions: vec![],
            vocab_size: 0,
            weights_hash: String::new(),
            caption_regions: 6,
            precision: None,
            device: None,
        }
    }

    impl FrameModel for Echo {
        fn info(&self) -> ModelInfo {
            test_info("echo")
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
                    Ok(Report { caption: f.image.width().to_string(), ..Report::default() })
                })
                .collect()
        }
    }

    fn frame(w: u32) -> FrameSource {
        FrameSource::Decoded(FrameInput::new(image::RgbImage::new(w, 1), vec![BoxInput { label: "kidney".into(), bbox: [0.0; 4] }]))
    }

    /// An encoded frame whose decode records its width in `log` (after saying it started and
    /// waiting on the gate, if given).
    fn encoded(w: u32, log: &Arc<Mutex<Vec<u32>>>, gate: Option<(Arc<AtomicUsize>, std::sync::mpsc::Receiver<()>)>) -> FrameSource {
        let log = log.clone();
        FrameSource::Encoded(Box::new(move || {
            if let Some((started, g)) = gate {
                started.fetch_add(1, Ordering::SeqCst);
                let _ = g.recv();
            }
            log.lock().unwrap().push(w);
            if w == 99 {
                return Err(ModelError::Input(crate::model::error::InputError::Image("cannot decode".into())));
            }
            let FrameSource::Decoded(f) = frame(w) else { unreachable!() };
            Ok(f)
        }))
    }

    fn wait_until(what: &str, ok: impl Fn() -> bool) {
        let t = std::time::Instant::now();
        while !ok() {
            assert!(t.elapsed() < Duration::from_secs(10), "timed out waiting until {what}");
            std::thread::sleep(Duration::from_millis(1));
        }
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
        let cfg = EngineConfig { queue_capacity: capacity, max_batch, max_batch_wait: Duration::from_millis(1), workers: 1, preparers: 1, spin: Duration::ZERO };
        (Engine::start(model.clone(), &cfg).unwrap(), tx, model)
    }

    /// Uses the compute pool as the real model does: from the preparer (a parallel loop started
    /// outside the pool) and from the worker (`in_pool`).
    struct PoolUser;

    impl FrameModel for PoolUser {
        fn info(&self) -> ModelInfo {
            test_info("pool-user")
        }
        fn prepare(&self, frame: &mut FrameInput) -> Result<(), ModelError> {
            use rayon::prelude::*;
            let sum: u32 = (0..frame.image.width()).into_par_iter().sum();
            frame.boxes[0].label = sum.to_string();
            Ok(())
        }
        fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>> {
            use rayon::prelude::*;
            frames
                .iter()
                .map(|f| {
                    let sum: u32 = crate::model::kernels::in_pool(|| (0..f.image.width()).into_par_iter().sum());
                    Ok(Report { caption: format!("{} {sum}", f.boxes[0].label), ..Report::default() })
                })
                .collect()
        }
    }

    #[test]
    fn spinning_workers_never_hold_up_a_frame() {
        let _one = crate::model::kernels::threads::SPIN_TESTS.lock().unwrap_or_else(|p| p.into_inner());
        let cfg = EngineConfig { spin: Duration::from_secs(20), ..EngineConfig::default() };
        let engine = Engine::start(Arc::new(PoolUser), &cfg).unwrap();
        let t = std::time::Instant::now();
        for w in [100u32, 200, 300] {
            let rx = engine.submit(frame(w), Some(1)).unwrap();
            let want = (0..w).sum::<u32>();
            assert_eq!(caption(rx).unwrap(), format!("{want} {want}"));
            // The batch's end started a 20 s spin (where the pool has two threads); the next frame
            // must not wait for it, neither in its preprocessing nor in the model.
            std::thread::sleep(Duration::from_millis(20));
        }
        assert!(t.elapsed() < Duration::from_secs(15), "frames waited for the spin: {:?}", t.elapsed());
        engine.shutdown();
        crate::model::kernels::threads::stop_spinning();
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
        assert_eq!(caption(stale), Err("Superseded".into()));
        wait_until("frames 3 and 4 are prepared", || engine.ready_depth() == 2);
        assert_eq!(engine.queue_depth(), 2, "the replacement took the stale frame's slot");
        assert_eq!(engine.submit(frame(5), None).err(), Some(SubmitError::Overloaded));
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
        wait_until("all three are prepared", || engine.ready_depth() == 3);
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

    #[test]
    fn a_frame_superseded_before_its_turn_is_never_decoded() {
        let (engine, gate, model) = start(8, 8);
        let blocker = engine.submit(frame(9), Some(9)).unwrap();
        wait_for_calls(&model, 1); // the model is busy until the gate opens
        let decoded = Arc::new(Mutex::new(Vec::new()));
        let (open_decoder, decoder_gate) = std::sync::mpsc::channel();
        // Frame 1 holds the preparer inside its decode; 2 and 3 then wait undecoded and are
        // replaced by 4, the stream's newest.
        let started = Arc::new(AtomicUsize::new(0));
        let first = engine.submit(encoded(1, &decoded, Some((started.clone(), decoder_gate))), Some(7)).unwrap();
        wait_until("frame 1 is being decoded", || started.load(Ordering::SeqCst) == 1);
        let second = engine.submit(encoded(2, &decoded, None), Some(7)).unwrap();
        let third = engine.submit(encoded(3, &decoded, None), Some(7)).unwrap();
        let fourth = engine.submit(encoded(4, &decoded, None), Some(7)).unwrap();
        assert_eq!(caption(second), Err("Superseded".into()));
        assert_eq!(caption(third), Err("Superseded".into()));
        open_decoder.send(()).unwrap();
        // Decoded frame 1 waits for the model and is replaced there by decoded frame 4.
        assert_eq!(caption(first), Err("Superseded".into()));
        gate.send(()).unwrap();
        gate.send(()).unwrap();
        assert_eq!(caption(blocker).unwrap(), "9");
        assert_eq!(caption(fourth).unwrap(), "4");
        assert_eq!(*decoded.lock().unwrap(), vec![1, 4], "superseded frames 2 and 3 were decoded");
        assert_eq!(*model.batches.lock().unwrap(), vec![1, 1], "the model ran frames 9 and 4 only");
    }

    #[test]
    fn the_next_frame_is_decoded_while_the_model_runs_and_a_bad_one_fails_alone() {
        let (engine, gate, model) = start(8, 8);
        let decoded = Arc::new(Mutex::new(Vec::new()));
        let running = engine.submit(encoded(1, &decoded, None), Some(1)).unwrap();
        wait_for_calls(&model, 1);
        let next = engine.submit(encoded(2, &decoded, None), Some(1)).unwrap();
        let bad = engine.submit(encoded(99, &decoded, None), Some(2)).unwrap();
        // Both are decoded with the model still busy on frame 1; the bad one is answered at once.
        let bad = bad.blocking_recv().unwrap();
        assert!(
            matches!(&bad, Outcome::Done { result: Err(ModelError::Input(_)), batch_size: 0, frame: None, .. }),
            "{bad:?}"
        );
        wait_until("frame 2 is ready", || engine.ready_depth() == 1);
        assert_eq!(model.calls.load(Ordering::SeqCst), 1, "the model is still on frame 1");
        gate.send(()).unwrap();
        gate.send(()).unwrap();
        assert_eq!(caption(running).unwrap(), "1");
        match next.blocking_recv().unwrap() {
            Outcome::Done { result: Ok(r), timings, frame, .. } => {
                assert_eq!(r.caption, "2");
                assert!(timings.queue_ms >= 0.0 && timings.decode_ms >= 0.0);
                assert_eq!(frame.expect("the frame comes back").image.width(), 2);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(*decoded.lock().unwrap(), vec![1, 2, 99]);
    }
}
