//! The path of one frame, shared by `POST /v1/frames` and `/v1/stream`: check the image header
//! and the boxes at once (cheap), queue the still-encoded frame, and stamp the model's Report
//! with the server's timings, the model reference and the caller's session/seq. The engine
//! decodes a frame only when it is still its stream's newest (`engine::batcher`), on its
//! preparer thread, overlapped with the model's work on the previous frame.

use std::collections::BTreeMap;
use std::time::Instant;

use axum::body::Bytes;

use super::error::ApiError;
use super::limits;
use super::AppState;
use crate::engine::model::{FrameInput, FrameSource};
use crate::engine::{DropReason, FrameTimings, Outcome, StreamKey, SubmitError};
use crate::model::error::{InputError, ModelError};
use crate::model::validate::validate_boxes;
use crate::protocol::{BoxInput, ModelRef, Report};
use crate::session::FrameRecord;

/// What became of a frame.
pub enum Answer {
    Report(Box<Report>),
    /// Not run: `superseded`, `overloaded` or `shutting_down`.
    Dropped(&'static str),
    Error(ApiError),
}

/// Check the image header (format, size limits, JPEG end marker) and validate the boxes
/// against it — no pixel is decoded here, so it runs inline — and wrap the bytes for the
/// engine, which decodes them lazily.
pub fn admit(st: &AppState, image: Bytes, boxes: Vec<BoxInput>) -> Result<FrameSource, ApiError> {
    let limits = &st.cfg.limits;
    let checked = limits::check_image(&image, limits)?;
    validate_boxes(&boxes, checked.width, checked.height, &st.engine.info().node_classes, limits.max_boxes)?;
    let limits = limits.clone();
    Ok(FrameSource::Encoded(Box::new(move || {
        let checked = limits::check_image(&image, &limits).map_err(image_error)?;
        let rgb = limits::decode(&checked, &limits).map_err(image_error)?;
        Ok(FrameInput::new(rgb, boxes))
    })))
}

/// A decode failure as the engine carries it: `ApiError::from` turns it back into a 422
/// `invalid_image` naming the field `image`.
fn image_error(e: ApiError) -> ModelError {
    ModelError::Input(InputError::Image(e.message))
}

/// Make the watch preview of a decoded frame on the blocking pool; None (logged) if that fails.
pub async fn preview(frame: Box<FrameInput>, side: u32) -> Option<Bytes> {
    match tokio::task::spawn_blocking(move || encode_preview(&frame.image, side)).await {
        Ok(Ok(jpeg)) => Some(jpeg),
        Ok(Err(e)) => {
            tracing::warn!("watch preview: {}", e.message);
            None
        }
        Err(e) => {
            tracing::warn!("watch preview task failed: {e}");
            None
        }
    }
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

/// Queue an admitted frame; Err is the immediate answer (overloaded / shutting down).
pub fn submit(st: &AppState, source: FrameSource, stream: Option<StreamKey>) -> Result<tokio::sync::oneshot::Receiver<Outcome>, Answer> {
    st.engine.submit(source, stream).map_err(|e| match e {
        SubmitError::Overloaded => Answer::Dropped("overloaded"),
        SubmitError::ShuttingDown => Answer::Dropped("shutting_down"),
    })
}

/// Identifies the frame in the answer.
pub struct Stamp {
    pub received: Instant,
    pub session: Option<String>,
    pub seq: Option<i64>,
}

/// Wait for the engine's outcome and turn it into an Answer; counts metrics. The decoded
/// frame comes back with a report (for a watch preview).
pub async fn await_outcome(st: &AppState, rx: tokio::sync::oneshot::Receiver<Outcome>, stamp: Stamp) -> (Answer, Option<Box<FrameInput>>) {
    let (answer, frame) = match rx.await {
        Ok(Outcome::Done { result: Ok(report), timings, frame, .. }) => (Answer::Report(Box::new(finish(st, *report, timings, stamp))), frame),
        Ok(Outcome::Done { result: Err(e), .. }) => {
            // Bad input found by the engine (an undecodable image) is an invalid frame, as when
            // the server finds it; a failure inside the model is not.
            if matches!(e, ModelError::Input(_)) {
                st.metrics.count_dropped("invalid");
            }
            (Answer::Error(e.into()), None)
        }
        Ok(Outcome::Dropped(DropReason::Superseded)) => (Answer::Dropped("superseded"), None),
        // The engine went away with the frame queued: only happens while shutting down.
        Err(_) => (Answer::Dropped("shutting_down"), None),
    };
    if let Answer::Dropped(reason) = &answer {
        st.metrics.count_dropped(reason);
    }
    (answer, frame)
}

fn finish(st: &AppState, mut report: Report, engine: FrameTimings, stamp: Stamp) -> Report {
    let timings: &mut BTreeMap<String, f64> = &mut report.timings_ms;
    timings.insert("decode".into(), engine.decode_ms);
    timings.insert("preprocess".into(), engine.preprocess_ms);
    timings.insert("queue".into(), engine.queue_ms);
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
