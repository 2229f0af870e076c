//! Test support for the server suites: a deterministic stand-in model and a helper that starts
//! the real server in-process on an ephemeral port. Switching a suite to the real model is one
//! line: pass `Arc::new(MtlModel::load(dir, &Device::Cpu)?)` to `start_server` instead.
#![allow(dead_code)]

use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use surgscene::engine::model::{FrameInput, FrameModel};
use surgscene::labels;
use surgscene::model::error::ModelError;
use surgscene::model::validate::validate_boxes;
use surgscene::protocol::{Edge, ModelInfo, Node, Report};
use surgscene::server::{Server, ServerConfig};
use tokio_tungstenite::tungstenite::Message;

/// Answers like the real model will (same box validation, one node per box, one edge per
/// instrument→tissue pair with a 13-way softmax), from a hash of its input instead of
/// weights, after `delay` per batch.
pub struct TestModel {
    pub delay: Duration,
    /// Panic while processing any frame that has a box with this label.
    pub panic_on_label: Option<String>,
    /// Extra caption characters, to make reports large (slow-reader tests).
    pub caption_pad: usize,
    pub max_boxes: usize,
    pub batches: AtomicUsize,
    pub frames: AtomicUsize,
}

impl TestModel {
    pub fn new(delay: Duration) -> Self {
        Self { delay, panic_on_label: None, caption_pad: 0, max_boxes: 32, batches: AtomicUsize::new(0), frames: AtomicUsize::new(0) }
    }
    pub fn instant() -> Self {
        Self::new(Duration::ZERO)
    }

    fn one(&self, f: &FrameInput) -> Result<Report, ModelError> {
        let (w, h) = f.image.dimensions();
        if let Some(l) = &self.panic_on_label {
            if f.boxes.iter().any(|b| &b.label == l) {
                panic!("test model told to panic on {l}");
            }
        }
        let classes: Vec<String> = labels::NODE_CLASSES.iter().map(|s| s.to_string()).collect();
        let valid = validate_boxes(&f.boxes, w, h, &classes, self.max_boxes)?;
        let mean: u64 = f.image.pixels().map(|p| p.0.iter().map(|&c| c as u64).sum::<u64>()).sum::<u64>() / (w as u64 * h as u64);
        let nodes: Vec<Node> = f
            .boxes
            .iter()
            .enumerate()
            .map(|(index, b)| Node { index, label: labels::NODE_CLASSES[valid[index].class].to_string(), bbox: b.bbox })
            .collect();
        let mut edges = Vec::new();
        let mut words = Vec::new();
        for (i, vi) in valid.iter().enumerate().filter(|(_, v)| v.class != labels::TISSUE) {
            for (j, vj) in valid.iter().enumerate().filter(|(_, v)| v.class == labels::TISSUE) {
                let seed = (vi.class as u64 * 31 + vj.bbox.iter().sum::<i64>() as u64 + vi.bbox.iter().sum::<i64>() as u64 + mean) as f32;
                let logits: Vec<f32> = (0..labels::INTERACTIONS.len()).map(|k| ((seed * 0.37 + k as f32 * 1.3).sin()) * 3.0).collect();
                let max = logits.iter().cloned().fold(f32::MIN, f32::max);
                let exp: Vec<f32> = logits.iter().map(|l| (l - max).exp()).collect();
                let z: f32 = exp.iter().sum();
                let scores: Vec<f32> = exp.iter().map(|e| e / z).collect();
                let best = (0..scores.len()).max_by(|&a, &b| scores[a].total_cmp(&scores[b])).unwrap();
                words.push(format!("{} {} tissue", labels::instrument_words(vi.class), labels::interaction_verb(best)));
                edges.push(Edge { subject: i, object: j, label: labels::INTERACTIONS[best].into(), score: scores[best], scores });
            }
        }
        let mut caption = if words.is_empty() { "no instrument".to_string() } else { words.join(" and ") };
        caption.extend(std::iter::repeat_n('.', self.caption_pad));
        let mut timings_ms = std::collections::BTreeMap::new();
        timings_ms.insert("model".to_string(), self.delay.as_secs_f64() * 1e3);
        Ok(Report { nodes, edges, caption, timings_ms, ..Report::default() })
    }
}

impl FrameModel for TestModel {
    fn info(&self) -> ModelInfo {
        ModelInfo {
            name: "test-model".into(),
            variant: "frame".into(),
            node_classes: labels::NODE_CLASSES.iter().map(|s| s.to_string()).collect(),
            interactions: labels::INTERACTIONS.iter().map(|s| s.to_string()).collect(),
            vocab_size: 41,
            weights_hash: "0123456789abcdef".into(),
            caption_regions: 6,
            precision: None,
            device: None,
        }
    }

    fn infer_batch(&self, frames: &[FrameInput]) -> Vec<Result<Report, ModelError>> {
        self.batches.fetch_add(1, Ordering::Relaxed);
        self.frames.fetch_add(frames.len(), Ordering::Relaxed);
        if !self.delay.is_zero() {
            std::thread::sleep(self.delay);
        }
        frames.iter().map(|f| self.one(f)).collect()
    }
}

/// The model the protocol tests run against (those that need no special behaviour). Today the
/// stand-in; switching the suites to the real model is this one line, e.g.
/// `Arc::new(MtlModel::load(&tiny_weights_dir(), &Device::Cpu).unwrap())`.
pub fn model() -> Arc<dyn FrameModel> {
    // The real multi-task model (the tiny frame-variant fixture: a few ms per frame).
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_frame/native");
    Arc::new(surgscene::model::mtl::MtlModel::load(&dir, &candle_core::Device::Cpu).expect("tiny fixture model"))
}

/// A server running in this process.
pub struct TestServer {
    pub addr: SocketAddr,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    handle: Option<tokio::task::JoinHandle<anyhow::Result<()>>>,
}

impl TestServer {
    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.addr, path)
    }
    pub fn ws_url(&self, path: &str) -> String {
        format!("ws://{}{}", self.addr, path)
    }
    /// Trigger graceful shutdown and wait for the server to return.
    pub async fn stop(mut self) -> anyhow::Result<()> {
        let _ = self.shutdown.take().unwrap().send(());
        self.handle.take().unwrap().await?
    }
    /// Trigger shutdown without waiting.
    pub fn begin_stop(&mut self) -> tokio::task::JoinHandle<anyhow::Result<()>> {
        let _ = self.shutdown.take().unwrap().send(());
        self.handle.take().unwrap()
    }
}

impl Drop for TestServer {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }
}

/// Test defaults on top of the server defaults: ephemeral loopback port, short timeouts.
pub fn test_config() -> ServerConfig {
    ServerConfig { addr: "127.0.0.1:0".parse().unwrap(), shutdown_grace_ms: 5_000, ..ServerConfig::default() }
}

pub async fn start_server(model: Arc<dyn FrameModel>, cfg: ServerConfig) -> TestServer {
    let server = Server::bind(model, cfg).await.expect("server binds");
    let addr = server.local_addr();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let handle = tokio::spawn(server.run(async move {
        let _ = rx.await;
    }));
    TestServer { addr, shutdown: Some(tx), handle: Some(handle) }
}

/// A `w`×`h` PNG with a gradient (so frames differ by size).
pub fn png(w: u32, h: u32) -> Vec<u8> {
    encode(w, h, image::ImageFormat::Png)
}

/// CRC-32 (PNG chunk checksum), so forged headers look valid to the decoder.
pub fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

/// A PNG whose IHDR claims `w`×`h`, with a correct chunk CRC (a real "bomb" is well-formed).
pub fn png_claiming(w: u32, h: u32) -> Vec<u8> {
    let mut b = png(4, 4);
    b[16..20].copy_from_slice(&w.to_be_bytes());
    b[20..24].copy_from_slice(&h.to_be_bytes());
    let crc = crc32(&b[12..29]);
    b[29..33].copy_from_slice(&crc.to_be_bytes());
    b
}

pub fn jpeg(w: u32, h: u32) -> Vec<u8> {
    encode(w, h, image::ImageFormat::Jpeg)
}

fn encode(w: u32, h: u32, format: image::ImageFormat) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 255 / w.max(1)) as u8, (y * 255 / h.max(1)) as u8, 128]));
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), format).unwrap();
    out
}

/// Valid boxes for a 64×48 frame: tissue first, then two instruments.
pub fn boxes() -> serde_json::Value {
    serde_json::json!([
        {"label": "kidney", "box": [0, 0, 63, 47]},
        {"label": "bipolar_forceps", "box": [5, 5, 20, 30]},
        {"label": "monopolar_curved_scissors", "box": [30, 10, 60, 40]}
    ])
}

pub type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

/// Connect to `/v1/stream`, say hello, return the socket and the `ready` message.
pub async fn stream_connect(srv: &TestServer, hello: serde_json::Value) -> (Ws, serde_json::Value) {
    let mut ws = connect(&srv.ws_url("/v1/stream")).await.expect("ws connects");
    ws.send(Message::Text(hello.to_string().into())).await.unwrap();
    let ready = next_json(&mut ws).await;
    (ws, ready)
}

/// A WebSocket client with Nagle off (a header and its image go out at once).
pub async fn connect(url: &str) -> Result<Ws, tokio_tungstenite::tungstenite::Error> {
    tokio_tungstenite::connect_async_with_config(url, None, true).await.map(|(ws, _)| ws)
}

/// Send one frame as a text header plus a binary image.
pub async fn send_frame(ws: &mut Ws, seq: i64, boxes: &serde_json::Value, image: &[u8]) {
    let header = serde_json::json!({"type": "frame", "seq": seq, "boxes": boxes});
    ws.send(Message::Text(header.to_string().into())).await.unwrap();
    ws.send(Message::Binary(image.to_vec().into())).await.unwrap();
}

/// The next text message as JSON (skipping pings), with a generous timeout.
pub async fn next_json(ws: &mut Ws) -> serde_json::Value {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, ws.next()).await.expect("message within 20 s") {
            Some(Ok(Message::Text(t))) => return serde_json::from_str(t.as_str()).expect("server sends JSON"),
            Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
            other => panic!("expected a text message, got {other:?}"),
        }
    }
}

/// JSON Schema validators for `proto/schemas/*.json`, with cross-file `$ref`s resolved.
pub struct Schemas {
    resources: Vec<(String, serde_json::Value)>,
}

impl Schemas {
    pub fn load() -> Self {
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/proto/schemas");
        let mut resources = Vec::new();
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let id = v["$id"].as_str().unwrap_or_else(|| panic!("{} has no $id", path.display())).to_string();
            resources.push((id, v));
        }
        Self { resources }
    }

    /// Panics with every violation when `instance` does not match schema `name` (file stem).
    pub fn check(&self, name: &str, instance: &serde_json::Value) {
        let (_, schema) =
            self.resources.iter().find(|(id, _)| id.ends_with(&format!("/{name}.json"))).unwrap_or_else(|| panic!("no schema {name}"));
        let mut opts = jsonschema::options();
        for (id, v) in &self.resources {
            opts = opts.with_resource(id.clone(), jsonschema::Resource::from_contents(v.clone()).unwrap());
        }
        let validator = opts.build(schema).unwrap_or_else(|e| panic!("schema {name} does not compile: {e}"));
        let errors: Vec<String> = validator.iter_errors(instance).map(|e| format!("{} at {}", e, e.instance_path)).collect();
        assert!(errors.is_empty(), "{instance} violates {name}.json: {errors:#?}");
    }
}
