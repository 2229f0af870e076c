//! What the store keeps of one frame: when it came, what became of it and, if the model ran,
//! its caption, boxes and instrument→tissue edges. Never the pixels.

use serde::{Deserialize, Serialize};

use crate::protocol::Report;

/// What became of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameStatus {
    /// The model ran and answered a report.
    Processed,
    /// Not run: `superseded` (newest frame wins), `overloaded` or `shutting_down`.
    Dropped,
    /// Refused or failed: the reason is the error code (`invalid_image`, `model_error`, …).
    Rejected,
}

impl FrameStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            FrameStatus::Processed => "processed",
            FrameStatus::Dropped => "dropped",
            FrameStatus::Rejected => "rejected",
        }
    }

    pub fn parse(s: &str) -> Option<FrameStatus> {
        match s {
            "processed" => Some(FrameStatus::Processed),
            "dropped" => Some(FrameStatus::Dropped),
            "rejected" => Some(FrameStatus::Rejected),
            _ => None,
        }
    }
}

/// An input box as stored (its node label and pixel box).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredBox {
    pub label: String,
    #[serde(rename = "box")]
    pub bbox: [f64; 4],
}

/// One instrument→tissue edge, with the node labels resolved so a report needs no node table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredEdge {
    pub instrument: String,
    pub tissue: String,
    pub interaction: String,
    /// The model's probability of `interaction`.
    pub confidence: f32,
}

/// One frame of a session, as written and read back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    /// The client's seq (None for a `POST /v1/frames` without one).
    pub seq: Option<i64>,
    /// Server receive time, Unix milliseconds.
    pub received_ms: i64,
    /// The client's frame time (`time_ms` in the request: video position or capture clock), if sent.
    pub time_ms: Option<f64>,
    pub status: FrameStatus,
    /// Drop reason or error code; None when processed.
    pub reason: Option<String>,
    pub caption: Option<String>,
    pub boxes: Vec<StoredBox>,
    pub edges: Vec<StoredEdge>,
    /// Request received → answer, milliseconds (processed frames).
    pub total_ms: Option<f64>,
}

impl FrameRecord {
    /// A frame the model answered.
    pub fn processed(report: &Report, received_ms: i64, time_ms: Option<f64>) -> FrameRecord {
        let label = |i: usize| report.nodes.get(i).map(|n| n.label.clone()).unwrap_or_else(|| format!("node{i}"));
        FrameRecord {
            seq: report.seq,
            received_ms,
            time_ms,
            status: FrameStatus::Processed,
            reason: None,
            caption: Some(report.caption.clone()),
            boxes: report.nodes.iter().map(|n| StoredBox { label: n.label.clone(), bbox: n.bbox }).collect(),
            edges: report
                .edges
                .iter()
                .map(|e| StoredEdge {
                    instrument: label(e.subject),
                    tissue: label(e.object),
                    interaction: e.label.clone(),
                    confidence: e.score,
                })
                .collect(),
            total_ms: report.timings_ms.get("total").copied(),
        }
    }

    /// A frame answered `dropped` (reason `superseded`, `overloaded`, `shutting_down`).
    pub fn dropped(seq: Option<i64>, reason: &str, received_ms: i64, time_ms: Option<f64>) -> FrameRecord {
        Self::unanswered(FrameStatus::Dropped, seq, reason, received_ms, time_ms)
    }

    /// A frame answered with an error (reason = its error code).
    pub fn rejected(seq: Option<i64>, code: &str, received_ms: i64, time_ms: Option<f64>) -> FrameRecord {
        Self::unanswered(FrameStatus::Rejected, seq, code, received_ms, time_ms)
    }

    fn unanswered(status: FrameStatus, seq: Option<i64>, reason: &str, received_ms: i64, time_ms: Option<f64>) -> FrameRecord {
        FrameRecord {
            seq,
            received_ms,
            time_ms,
            status,
            reason: Some(reason.to_string()),
            caption: None,
            boxes: Vec::new(),
            edges: Vec::new(),
            total_ms: None,
        }
    }
}

/// A frame read back from the store: its row id orders frames that share a timestamp.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredFrame {
    pub id: i64,
    #[serde(flatten)]
    pub frame: FrameRecord,
}
