//! The WebSocket messages of `/v1/stream` (JSON text; the image of a frame travels as the
//! binary message right after its header). Schemas: `proto/schemas/ws_*.json`.

use serde::{Deserialize, Serialize};

use super::error::ApiError;
use crate::protocol::{BoxInput, ModelInfo, Report};

/// Client → server.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ClientMessage {
    /// First message of a connection. `token` authenticates browsers (no headers on a WebSocket);
    /// `session` names the stream for `watch` subscribers.
    Hello {
        #[serde(default)]
        token: Option<String>,
        #[serde(default)]
        session: Option<String>,
    },
    /// A frame header. Without `image` (base64) the image is the next binary message.
    Frame {
        #[serde(default)]
        seq: Option<i64>,
        boxes: Vec<BoxInput>,
        #[serde(default)]
        image: Option<String>,
        /// The frame's time on the client's clock (video position or capture time), ms; the
        /// session report uses it instead of receive times when every frame has one.
        #[serde(default)]
        time_ms: Option<f64>,
    },
}

/// Server → client.
#[derive(Debug, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage<'a> {
    Ready {
        #[serde(skip_serializing_if = "Option::is_none")]
        session: Option<&'a str>,
        model: &'a ModelInfo,
        limits: &'a super::limits::Limits,
        max_batch: usize,
        /// Seconds between the server's pings.
        ping_interval_s: f64,
    },
    Report(&'a Report),
    Dropped {
        seq: i64,
        /// `superseded` (a newer frame of this stream replaced it), `overloaded` (queue full),
        /// `shutting_down`.
        reason: &'a str,
    },
    Error {
        #[serde(skip_serializing_if = "Option::is_none")]
        seq: Option<i64>,
        code: &'a str,
        message: &'a str,
        #[serde(skip_serializing_if = "Option::is_none")]
        field: Option<&'a str>,
    },
}

impl ServerMessage<'_> {
    pub fn to_text(&self) -> String {
        serde_json::to_string(self).expect("server messages always serialise")
    }
}

pub fn error_text(seq: Option<i64>, e: &ApiError) -> String {
    ServerMessage::Error { seq, code: e.code, message: &e.message, field: e.field.as_deref() }.to_text()
}
