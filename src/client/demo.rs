//! The `serve --demo` source: a synthetic surgical sequence (the project's generator, source
//! domain) played in a loop at its natural frame rate through the server's own `/v1/stream`
//! as session `demo`, with the same client as `surgscene stream`. Everything downstream —
//! watchers (the dashboard), metrics, session records — sees ordinary traffic.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures::StreamExt;
use tokio::sync::watch;

use super::stream::{ClientError, OutgoingFrame, Outcome, Pacing, StreamClient, StreamTarget};
use crate::data::synth::{Domain, SequenceRenderer, SynthConfig};
use crate::labels;
use crate::protocol::BoxInput;

/// The generator scripts motion per frame (camera and instrument oscillations of 0.01–0.03 rad
/// a frame, contact eased over 8 frames, interaction segments tens of frames long); played at
/// 10 frames/s that is slow, plausible laparoscopic motion. The generator itself has no clock.
pub const NATURAL_FPS: f64 = 10.0;

/// The session name the demo streams as (`/?session=demo` on the dashboard).
pub const DEMO_SESSION: &str = "demo";

#[derive(Debug, Clone)]
pub struct DemoConfig {
    /// `ws://HOST:PORT/v1/stream` of the server to feed.
    pub url: String,
    pub token: Option<String>,
    pub fps: f64,
    /// Frame size: 640×512 renders (~tens of ms) and decodes fast on 2 cores, and the model
    /// resizes to its 320×256 input anyway.
    pub width: u32,
    pub height: u32,
    /// Frames in the loop (rendered once, then replayed from memory as JPEG).
    pub loop_frames: usize,
    pub seed: u64,
}

impl DemoConfig {
    pub fn new(url: String, token: Option<String>) -> Self {
        Self { url, token, fps: NATURAL_FPS, width: 640, height: 512, loop_frames: 300, seed: 7 }
    }
}

/// One rendered demo frame: its JPEG bytes and its ground-truth boxes, shared by the cache and
/// the sender.
type EncodedFrame = Arc<(Vec<u8>, Vec<BoxInput>)>;

/// Frames of the demo sequence, rendered on first use and kept as JPEG.
struct DemoFrames {
    renderer: SequenceRenderer,
    cache: Mutex<Vec<Option<EncodedFrame>>>,
}

impl DemoFrames {
    fn new(cfg: &DemoConfig) -> Self {
        let synth = SynthConfig { width: cfg.width, height: cfg.height, ..SynthConfig::new(Domain::Source, cfg.seed) };
        let n = cfg.loop_frames.max(1);
        DemoFrames { renderer: SequenceRenderer::new(&synth, 1, n), cache: Mutex::new(vec![None; n]) }
    }

    fn get(&self, t: usize) -> Result<EncodedFrame, ClientError> {
        let i = t % self.renderer.frames();
        if let Some(f) = &self.cache.lock().unwrap_or_else(|p| p.into_inner())[i] {
            return Ok(f.clone());
        }
        let f = self.renderer.frame(i);
        // With restart markers, as a capture pipeline should send them: the server decodes the
        // frame in strips on every core (`server::jpeg_strips`).
        let jpeg = crate::server::jpeg_strips::encode_with_restart_rows(&f.image, 85)
            .map_err(|e| ClientError::Frame(format!("demo frame {i}: JPEG encoding failed: {e}")))?;
        let boxes = f
            .objects
            .iter()
            .map(|o| BoxInput { label: labels::NODE_CLASSES[o.class].to_string(), bbox: o.bbox.map(|v| v as f64) })
            .collect();
        let entry = Arc::new((jpeg, boxes));
        self.cache.lock().unwrap_or_else(|p| p.into_inner())[i] = Some(entry.clone());
        Ok(entry)
    }
}

/// Stream the demo until `stop` turns true or the server says it is shutting down (1001).
/// Connection failures are retried with backoff (the server may still be starting).
pub async fn run(cfg: DemoConfig, mut stop: watch::Receiver<bool>) {
    let frames = Arc::new(DemoFrames::new(&cfg));
    // Frame counter across reconnects: the sequence and the seq numbers carry on.
    let next = Arc::new(AtomicU64::new(0));
    let target = StreamTarget { url: cfg.url.clone(), token: cfg.token.clone(), session: Some(DEMO_SESSION.into()) };
    let mut backoff = Duration::from_millis(250);
    while !*stop.borrow() {
        match StreamClient::connect(&target).await {
            Ok(client) => {
                backoff = Duration::from_millis(250);
                let first = next.load(Ordering::Relaxed);
                tracing::info!(session = DEMO_SESSION, fps = cfg.fps, from_seq = first, "demo source streaming");
                let (src, counter) = (frames.clone(), next.clone());
                let stream = futures::stream::unfold((), move |()| {
                    let (src, counter) = (src.clone(), counter.clone());
                    async move {
                        let t = counter.fetch_add(1, Ordering::Relaxed);
                        let got = tokio::task::spawn_blocking(move || src.get(t as usize))
                            .await
                            .map_err(|e| ClientError::Frame(format!("demo renderer failed: {e}")))
                            .and_then(|r| r);
                        let frame = got.map(|f| OutgoingFrame { name: format!("demo-{t}"), image: f.0.clone(), boxes: f.1.clone() });
                        Some((frame, ()))
                    }
                })
                .boxed();
                let mut stop_rx = stop.clone();
                let stopping = async move {
                    let _ = stop_rx.wait_for(|s| *s).await;
                };
                let result = client
                    .play(stream, Pacing::Fps(cfg.fps), first as i64, stopping, |r| {
                        if let Outcome::Error { code, message, .. } = &r.outcome {
                            tracing::warn!(seq = r.seq, %code, %message, "demo frame refused");
                        }
                    })
                    .await;
                match result {
                    Ok(s) if s.closed.as_ref().is_some_and(|c| c.code == 1001) => {
                        tracing::info!("demo source: server shutting down");
                        return;
                    }
                    Ok(s) => {
                        if *stop.borrow() {
                            return;
                        }
                        tracing::warn!(closed = ?s.closed, "demo stream ended; reconnecting");
                    }
                    Err(e) => tracing::warn!(error = %e, "demo stream failed; reconnecting"),
                }
            }
            Err(e) => tracing::warn!(error = %e, retry_in = ?backoff, "demo source cannot connect"),
        }
        tokio::select! {
            _ = tokio::time::sleep(backoff) => {}
            _ = stop.wait_for(|s| *s) => return,
        }
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}
