//! The postoperative report of a session (`GET /v1/sessions/{id}/report`, schema
//! `proto/schemas/session_report.json`): what was done with which instrument to which tissue,
//! when and for how long, what the captions said, and how many frames it rests on.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use super::hysteresis::Smoothing;
use crate::protocol::ModelRef;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionReport {
    pub session: String,
    /// When this report was made (RFC 3339, UTC).
    pub generated_at: String,
    /// Receive time of the first and the latest stored frame (RFC 3339, UTC).
    pub started_at: Option<String>,
    pub last_frame_at: Option<String>,
    /// Whether frames may still be arriving (the report then covers the frames so far).
    pub live: bool,
    pub model: Option<ModelRef>,
    #[serde(flatten)]
    pub timeline: Timeline,
}

/// Which clock the report's times (`*_s`, seconds from the session's first frame) are on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Clock {
    /// Every frame carried the client's `time_ms` (video position): times are video times.
    Client,
    /// Some frame lacked `time_ms`: server receive times (a single clock, never mixed).
    Server,
}

/// Everything computed from the frames alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Timeline {
    pub clock: Clock,
    /// From the first to the last frame, seconds.
    pub duration_s: f64,
    pub frames: FrameCounts,
    pub smoothing: SmoothingReport,
    /// Per instrument–tissue pair and interaction, sorted by instrument, tissue, start.
    pub interactions: Vec<Interval>,
    /// In order of first appearance.
    pub instruments: Vec<InstrumentUsage>,
    /// De-duplicated captions, in order of start.
    pub captions: Vec<CaptionRange>,
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FrameCounts {
    /// Every frame the server answered for this session.
    pub seen: u64,
    pub processed: u64,
    pub dropped: u64,
    pub rejected: u64,
    /// `superseded`, `overloaded`, `shutting_down` → count.
    pub dropped_by_reason: BTreeMap<String, u64>,
    /// Error code → count.
    pub rejected_by_reason: BTreeMap<String, u64>,
}

/// How intervals were smoothed, so a reader can tell what a short gap or blip became.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SmoothingReport {
    /// Always `hysteresis`.
    pub method: String,
    #[serde(flatten)]
    pub params: Smoothing,
    /// Counted in processed frames: dropped and rejected frames carry no evidence either way.
    pub unit: String,
    /// Interactions that do not form intervals (an idle instrument is not interacting).
    pub ignored_interactions: Vec<String>,
}

/// A stretch of the session, by time and by frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Span {
    pub start_s: f64,
    pub end_s: f64,
    /// `end_s - start_s`: from the first to the last frame of the span.
    pub duration_s: f64,
    /// Positions in the session's frames (all frames, in time order, from 0).
    pub start_frame: usize,
    pub end_frame: usize,
    /// The clients' seqs of those frames, where they sent one.
    pub start_seq: Option<i64>,
    pub end_seq: Option<i64>,
    /// Processed frames inside the span that showed it.
    pub frames: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    pub instrument: String,
    pub tissue: String,
    pub interaction: String,
    #[serde(flatten)]
    pub span: Span,
    /// Mean model probability of `interaction` over the frames that showed it.
    pub mean_confidence: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InstrumentUsage {
    pub instrument: String,
    /// Sum of the smoothed on-screen spans, seconds.
    pub on_screen_s: f64,
    /// Processed frames with this instrument's box.
    pub frames: usize,
    pub spans: Vec<Span>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CaptionRange {
    pub text: String,
    #[serde(flatten)]
    pub span: Span,
}
