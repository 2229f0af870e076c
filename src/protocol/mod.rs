//! Wire types shared by the CLI, the server, clients and the JSON Schemas in `proto/`.
//! Plain serde types: no candle, no axum in here.

use serde::{Deserialize, Serialize};

/// One input box, as in `BOXES.json`: `{"label": "kidney", "box": [xmin, ymin, xmax, ymax]}`.
/// Pixel coordinates, inclusive on both ends, as in the EndoVis18 XML.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxInput {
    pub label: String,
    #[serde(rename = "box")]
    pub bbox: [f64; 4],
}

/// A node of the returned interaction graph (one per input box, in input order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Node {
    pub index: usize,
    pub label: String,
    #[serde(rename = "box")]
    pub bbox: [f64; 4],
}

/// An instrument→tissue edge with its predicted interaction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Edge {
    /// Node index of the instrument (subject).
    pub subject: usize,
    /// Node index of the tissue (object).
    pub object: usize,
    /// Argmax interaction name.
    pub label: String,
    /// Softmax probability of `label`.
    pub score: f32,
    /// Softmax probabilities of all 13 interaction classes, in `labels::INTERACTIONS` order.
    pub scores: Vec<f32>,
}

/// What the model says about one frame. `Default` is the empty report: no boxes, no caption.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub nodes: Vec<Node>,
    pub edges: Vec<Edge>,
    pub caption: String,
    /// Milliseconds per stage (`decode`, `preprocess`, `extractor`, `caption`, `graph`, … and
    /// `queue`/`total` when served).
    pub timings_ms: std::collections::BTreeMap<String, f64>,
    /// Notes about how the frame was processed, e.g. that only the first 6 boxes fed the caption.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelRef>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub session: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq: Option<i64>,
}

/// Which model produced a report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRef {
    pub name: String,
    /// SHA-256 (hex, first 16 chars) of `model.safetensors`.
    pub weights_hash: String,
}

/// What `GET /v1/model` and the WebSocket `ready` message say about the loaded model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub name: String,
    /// `crop` or `frame`.
    pub variant: String,
    pub node_classes: Vec<String>,
    pub interactions: Vec<String>,
    pub vocab_size: usize,
    pub weights_hash: String,
    /// Boxes beyond this many still enter the graph, but not the caption (SPEC §9.37).
    pub caption_regions: usize,
    /// Arithmetic of the extractor's convolutions, `f32` or `bf16` (`serve --precision`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub precision: Option<String>,
    /// Where the model runs, `cpu` or `cuda:N` (`serve --device`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
}
