//! The path of one frame, shared by `POST /v1/frames` and `/v1/stream`: check and decode off
//! the async threads, validate the boxes, queue it, and stamp the model's Report with the
//! server's timings, the model reference and the caller's session/seq.

use std::collections::BTreeMap;
use std::time::Instant;

use axum::body::Bytes;

use super::error::ApiError;
use super::limits;
use super::AppState;
use crate::engine::model::FrameInput;
use crate::engine::{DropReason, Outcome, StreamKey, SubmitError};
use crate::model::validate::validate_boxes;
use crate::protocol::{BoxInput, ModelRef, Report};
use crate::session::FrameRecord;

/// A frame ready for the engine.
pub struct Prepared {
    pub input: FrameInput,
    pub decode_ms: f64,
    /// Downscaled JPEG for `watch?frames=1` subscribers, made only when one is listening.
    pub preview: Option<Bytes>,
}

/// What became of a frame.
pub enum Answer {
    Report(Box<Report>),
    /// Not run: `superseded`, `overloaded` or `shutting_down`.
    Dropped(&'static str),
    Error(ApiError),
}

/// Check the image header, decode, validate the boxes (and make a preview when asked), on the
/// blocking pool so a large decode never stalls other connections.
pub async fn prepare(st: &AppState, image: Bytes, boxes: Vec<BoxInput>, preview_side: Option<u32>) -> Result<Prepared, ApiError> {
    let limits = st.cfg.limits.clone();
    let classes = st.engine.info().node_classes.clone();
    let work = move || -> Result<Prepared, ApiError> {
        let t0 = Instant::now();
        let checked = limits::check_image(&image, &limits)?;
        // Boxes first: cheaper than decoding, and a bad box makes the decode wasted work.
        validate_boxes(&boxes, checked.width, checked.height, &classes, limits.max_boxes)?;
        let rgb = limits::decode(&checked, &limits)?;
        let preview = preview_side.map(|side| encode_preview(&rgb, side)).transpose()?;
        Ok(Prepared { input: FrameInput { image: rgb, boxes }, decode_ms: t0.elapsed().as_secs_f64() * 1e3, preview })
    };
    tokio::task::spawn_blocking(work)
        .await
        .map_err(|e| ApiError::new(axum::http::StatusCode::INTERNAL_SERVER_ERROR, "internal", format!("decoder task failed: {e}")))?
}

fn encode_preview(rgb: &image::RgbImage, side: u32) -> Result<Bytes, ApiError> {
    let (w, h) = rgb.dimensions();
    let scale = (side as f64 / w.max(h) as f64).min(1.0);
    let (tw, th) = (((w as f64 * scale).round() as u32).max(1), ((h as f64 * scale).round() as u32).max(1));
    let small = image::imageops::thumbnail(rgb, tw, th);
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 75)
        .encode_image(&small)
        .map_err(|e| ApiError::new(axum::http::StatusCode::INTERNAL_SERVER_ERROR, "internal", format!("preview encoding failed: {e}")))?;
    Ok(Bytes::from(with_frame_size_comment(out, w, h)))
}

/// Marks a preview with the size of the frame it was made from, as a JPEG comment segment
/// `surgscene-frame WxH`: the report's boxes are in frame pixels, and a watcher (the dashboard)
/// needs the scale to draw them on the preview. Decoders ignore comments.
pub fn with_frame_size_comment(jpeg: Vec<u8>, w: u32, h: u32) -> Vec<u8> {
    let text = format!("surgscene-frame {w}x{h}");
    // After SOI, and after the JFIF APP0 segment if there is one (JFIF wants it first).
    let mut at = 2;
    if jpeg.len() > 6 && jpeg[2] == 0xFF && jpeg[3] == 0xE0 {
        at = (4 + u16::from_be_bytes([jpeg[4], jpeg[5]]) as usize).min(jpeg.len());
    }
    let mut out = Vec::with_capacity(jpeg.len() + text.len() + 4);
    out.extend_from_slice(&jpeg[..at]);
    out.extend_from_slice(&[0xFF, 0xFE]);
    out.extend_from_slice(&((text.len() + 2) as u16).to_be_bytes());
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(&jpeg[at..]);
    out
}

/// Queue a prepared frame; Err is the immediate answer (overloaded / shutting down).
pub fn submit(st: &AppState, input: FrameInput, stream: Option<StreamKey>) -> Result<tokio::sync::oneshot::Receiver<Outcome>, Answer> {
    st.engine.submit(input, stream).map_err(|e| match e {
        SubmitError::Overloaded => Answer::Dropped("overloaded"),
        SubmitError::ShuttingDown => Answer::Dropped("shutting_down"),
    })
}

/// Identifies the frame in the answer.
pub struct Stamp {
    pub received: Instant,
    pub decode_ms: f64,
    pub session: Option<String>,
    pub seq: Option<i64>,
}

/// Wait for the engine's outcome and turn it into an Answer; counts metrics.
pub async fn await_outcome(st: &AppState, rx: tokio::sync::oneshot::Receiver<Outcome>, stamp: Stamp) -> Answer {
    let answer = match rx.await {
        Ok(Outcome::Done { result: Ok(report), queue_ms, .. }) => Answer::Report(Box::new(finish(st, *report, queue_ms, stamp))),
        Ok(Outcome::Done { result: Err(e), .. }) => Answer::Error(e.into()),
        Ok(Outcome::Dropped(DropReason::Superseded)) => Answer::Dropped("superseded"),
        // The engine went away with the frame queued: only happens while shutting down.
        Err(_) => Answer::Dropped("shutting_down"),
    };
    if let Answer::Dropped(reason) = &answer {
        st.metrics.count_dropped(reason);
    }
    answer
}

fn finish(st: &AppState, mut report: Report, queue_ms: f64, stamp: Stamp) -> Report {
    let timings: &mut BTreeMap<String, f64> = &mut report.timings_ms;
    timings.insert("decode".into(), stamp.decode_ms);
    timings.insert("queue".into(), queue_ms);
    timings.insert("total".into(), stamp.received.elapsed().as_secs_f64() * 1e3);
    if report.model.is_none() {
        let info = st.engine.info();
        report.model = Some(ModelRef { name: info.name.clone(), weights_hash: info.weights_hash.clone() });
    }
    report.session = stamp.session;
    report.seq = stamp.seq;
    st.metrics.observe_timings(&report.timings_ms);
    report
}

/// Where a frame came from, for the session store: frames of a named session are stored,
/// frames without one are not (see `session`).
#[derive(Debug, Clone)]
pub struct Origin {
    pub session: Option<String>,
    pub seq: Option<i64>,
    /// Receive time, Unix ms.
    pub received_ms: i64,
    /// The client's frame time, if it sent one.
    pub time_ms: Option<f64>,
}

impl Origin {
    pub fn new(session: Option<String>, seq: Option<i64>, received: Instant, time_ms: Option<f64>) -> Origin {
        Origin { session, seq, received_ms: crate::session::time::unix_ms_ago(received.elapsed()), time_ms }
    }

    /// Store the answer before it is sent, so an answered frame is never lost (durability:
    /// `session::writer`). A store failure does not withhold the answer: a report says so in
    /// its `notes`, and it is logged.
    pub async fn persist_answer(&self, st: &AppState, answer: &mut Answer) {
        let (record, model) = match &*answer {
            Answer::Report(r) => (FrameRecord::processed(r, self.received_ms, self.time_ms), r.model.clone()),
            Answer::Dropped(reason) => (FrameRecord::dropped(self.seq, reason, self.received_ms, self.time_ms), None),
            Answer::Error(e) => (FrameRecord::rejected(self.seq, e.code, self.received_ms, self.time_ms), None),
        };
        if let Err(e) = self.persist(st, record, model).await {
            if let Answer::Report(r) = answer {
                r.notes.push(format!("not stored in the session log: {e}"));
            }
        }
    }

    /// Store a frame answered with an error before it reached the engine.
    pub async fn persist_error(&self, st: &AppState, e: &ApiError) {
        let _ = self.persist(st, FrameRecord::rejected(self.seq, e.code, self.received_ms, self.time_ms), None).await;
    }

    /// Store a frame answered `dropped` before it reached the engine.
    pub async fn persist_dropped(&self, st: &AppState, reason: &str) {
        let _ = self.persist(st, FrameRecord::dropped(self.seq, reason, self.received_ms, self.time_ms), None).await;
    }

    async fn persist(&self, st: &AppState, record: FrameRecord, model: Option<ModelRef>) -> Result<(), crate::session::SessionError> {
        let Some(session) = &self.session else { return Ok(()) };
        st.session_log.record(session, record, model).await.inspect_err(|e| {
            tracing::error!(session = %session, seq = ?self.seq, "storing a session frame failed: {e}");
        })
    }
}
