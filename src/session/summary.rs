//! One session as `GET /v1/sessions` lists it (schema `proto/schemas/session_summary.json`).

use serde::Serialize;

use super::store::StoredSession;
use super::time::rfc3339;
use crate::protocol::ModelRef;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionSummary {
    pub id: String,
    /// Frames may still arrive (see `live.rs`).
    pub live: bool,
    /// First stored frame (or, for a live session with none yet, when its stream opened), RFC 3339.
    pub started_at: Option<String>,
    /// Latest stored frame, RFC 3339; None before the first.
    pub last_frame_at: Option<String>,
    pub started_at_ms: Option<i64>,
    pub last_frame_at_ms: Option<i64>,
    pub frames_seen: u64,
    pub frames_processed: u64,
    pub frames_dropped: u64,
    pub frames_rejected: u64,
    pub model: Option<ModelRef>,
}

impl SessionSummary {
    pub fn stored(s: &StoredSession, live: bool) -> SessionSummary {
        SessionSummary {
            id: s.id.clone(),
            live,
            started_at: Some(rfc3339(s.created_ms)),
            last_frame_at: Some(rfc3339(s.last_frame_ms)),
            started_at_ms: Some(s.created_ms),
            last_frame_at_ms: Some(s.last_frame_ms),
            frames_seen: s.frames_processed + s.frames_dropped + s.frames_rejected,
            frames_processed: s.frames_processed,
            frames_dropped: s.frames_dropped,
            frames_rejected: s.frames_rejected,
            model: s.model.clone(),
        }
    }

    /// A live session that has no stored frame yet.
    pub fn live_only(id: &str, since_ms: i64) -> SessionSummary {
        SessionSummary {
            id: id.to_string(),
            live: true,
            started_at: Some(rfc3339(since_ms)),
            last_frame_at: None,
            started_at_ms: Some(since_ms),
            last_frame_at_ms: None,
            frames_seen: 0,
            frames_processed: 0,
            frames_dropped: 0,
            frames_rejected: 0,
            model: None,
        }
    }
}
