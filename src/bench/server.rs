//! `surgscene bench server`: real WebSocket streams (`/v1/stream`) on loopback against a server
//! started in this process (or one given by `--server`), each sending synthetic frames at a fixed
//! rate for a fixed time. Per run: client-side end-to-end latency (header sent → report
//! received), the model's own time from each report, what the server adds on top, throughput,
//! drops, and RSS over time.
//!
//! Bounded by construction: at most 64 streams a run, 240 fps a stream, one hour; loopback only.
//! The in-process server shares the CPU with the clients, so its overhead figures include the
//! client's work: they are upper bounds.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;
use futures::{SinkExt, StreamExt};
use serde::Serialize;
use serde_json::{json, Value};
use tokio_tungstenite::tungstenite::Message;

use super::input::{synthetic_frame, BenchFrame, Encoding};
use super::stats::{format_ms, Summary};

pub const MAX_STREAMS: usize = 64;
pub const MAX_FPS: f64 = 240.0;
pub const MAX_DURATION: Duration = Duration::from_secs(3600);
/// Frames sent (all streams together) at which RSS is sampled: the memory target compares
/// 1,000 with 10,000.
pub const RSS_MILESTONES: [usize; 5] = [1_000, 2_000, 5_000, 10_000, 20_000];

#[derive(Debug, Clone)]
pub struct ServerBenchOptions {
    pub weights: Option<PathBuf>,
    /// An already running server (`ws://127.0.0.1:8080` or `http://…`; loopback only); `None`
    /// starts one in this process on an ephemeral loopback port.
    pub server: Option<String>,
    pub api_key: Option<String>,
    /// One run per entry, in order, e.g. `[1, 4, 8]`.
    pub streams: Vec<usize>,
    /// Frames a second, per stream.
    pub fps: f64,
    pub duration: Duration,
    /// After the last frame is sent, how long to wait for its answer.
    pub drain: Duration,
    pub frame: (u32, u32),
    pub boxes: usize,
    pub encoding: Encoding,
    /// Distinct synthetic frames each stream cycles through.
    pub distinct_frames: usize,
    pub threads: usize,
    pub seed: u64,
    /// Where the in-process server keeps its session log (each stream is a named session,
    /// so every answer is stored).
    pub sessions: SessionStore,
    /// Precision of the in-process server's extractor (`serve --precision`).
    pub dtype: super::model::BenchDtype,
    /// Where the in-process server's model runs (`model::device::open`).
    pub device: String,
    /// The in-process server's `serve --spin-ms`.
    pub spin_ms: u64,
}

/// The in-process server's session log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SessionStore {
    /// SQLite in memory: grows with every stored frame (the server's no-`--data-dir` mode).
    Memory,
    /// A fresh temporary folder, removed after the benchmark.
    TempFolder,
    Folder(PathBuf),
}

impl SessionStore {
    fn describe(&self) -> String {
        match self {
            SessionStore::Memory => "memory".into(),
            SessionStore::TempFolder => "temporary folder".into(),
            SessionStore::Folder(p) => p.display().to_string(),
        }
    }
}

/// Removes the temporary session folder when the benchmark ends.
struct TempDir(PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// One run: `streams` concurrent streams for `duration_s`.
#[derive(Debug, Clone, Serialize)]
pub struct StreamRun {
    pub streams: usize,
    pub fps_per_stream: f64,
    pub duration_s: f64,
    pub sent: usize,
    pub reports: usize,
    /// `dropped` answers by reason (`superseded`, `overloaded`, `shutting_down`).
    pub dropped: BTreeMap<String, usize>,
    pub errors: usize,
    /// Frames with no answer within the drain time.
    pub unanswered: usize,
    /// (dropped + errors + unanswered) / sent.
    pub drop_rate: f64,
    /// Reports per second, all streams, first frame sent → last answer.
    pub throughput_fps: f64,
    /// Client-side end to end, all streams (ms).
    pub latency: Option<Summary>,
    /// The same per stream.
    pub per_stream: Vec<Option<Summary>>,
    /// The model's own time per report (`timings_ms.model_total`).
    pub model: Option<Summary>,
    /// End to end minus model: decode + queue + transport + serialisation (ms).
    pub overhead: Option<Summary>,
    /// Server-side decode, preprocessing (model input built ahead of the model) and queue wait
    /// (from the report's timings).
    pub decode: Option<Summary>,
    pub preprocess: Option<Summary>,
    pub queue: Option<Summary>,
    /// End to end minus (model + decode + preprocess + queue): sockets, JSON, session store,
    /// scheduling. It splits into the two below.
    pub transport: Option<Summary>,
    /// Inside the server, outside the engine: the report's `timings_ms.total` (receipt of the
    /// image → the engine's answer back on the connection) minus model, decode, preprocess and
    /// queue: admission and the engine's hand-offs.
    pub in_server: Option<Summary>,
    /// End to end minus the server's `total`: both WebSocket directions (client and server
    /// framing, loopback, task wake-ups), the client's JSON parse, and what the server does
    /// after stamping `total`: the session store's commit (each benchmark stream is a session,
    /// and an answer waits for its commit), the report's JSON.
    pub wire: Option<Summary>,
    pub rss_start_bytes: Option<u64>,
    pub rss_end_bytes: Option<u64>,
    /// CPU seconds this process used per second of the run (user + system, all threads; in
    /// process: the server and the clients together). 2.0 = both cores of this VM busy.
    pub cpu_per_second: Option<f64>,
    /// (seconds since start, reports so far, RSS bytes), once a second.
    pub rss_timeline: Vec<(f64, usize, u64)>,
    /// (frames sent so far, all streams, RSS bytes) when the count reached each of
    /// `RSS_MILESTONES` (in-process only).
    pub rss_at_sent: Vec<(usize, u64)>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ServerBenchReport {
    pub bench: &'static str,
    pub surgscene_version: &'static str,
    pub cpu: String,
    pub threads: usize,
    /// Whether the compute workers were pinned to cores of their own (`SURGSCENE_PIN_THREADS`).
    pub threads_pinned: bool,
    /// The in-process server's `serve --spin-ms` (None against a running server).
    pub spin_ms: Option<u64>,
    /// `in-process` or the URL given.
    pub target: String,
    pub model: Value,
    pub frame: [u32; 2],
    pub encoding: Encoding,
    pub encoded_bytes: usize,
    pub boxes: usize,
    /// RSS of this process after loading the model and starting the server (in-process only).
    pub rss_after_start_bytes: Option<u64>,
    /// The in-process server's session log: `memory`, `temporary folder` or its path.
    pub sessions: Option<String>,
    pub runs: Vec<StreamRun>,
}

/// Check the bounds and that a given server is on loopback.
pub fn validate(o: &ServerBenchOptions) -> anyhow::Result<()> {
    if o.streams.is_empty() || o.streams.iter().any(|&s| s == 0 || s > MAX_STREAMS) {
        anyhow::bail!("--streams {:?}: each entry must be 1..={MAX_STREAMS}", o.streams);
    }
    if !(o.fps > 0.0 && o.fps <= MAX_FPS) {
        anyhow::bail!("--fps {}: must be in (0, {MAX_FPS}]", o.fps);
    }
    if o.duration.is_zero() || o.duration > MAX_DURATION {
        anyhow::bail!("--duration {:?}: must be in (0, {} s]", o.duration, MAX_DURATION.as_secs());
    }
    if let Some(url) = &o.server {
        stream_url(url)?;
    }
    Ok(())
}

/// `ws://host:port/v1/stream` from what the user gave; refuses anything but loopback.
pub fn stream_url(given: &str) -> anyhow::Result<String> {
    let rest = given
        .strip_prefix("ws://")
        .or_else(|| given.strip_prefix("http://"))
        .ok_or_else(|| anyhow::anyhow!("--server {given}: expected ws://HOST:PORT or http://HOST:PORT (no TLS on loopback)"))?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, ""),
    };
    let host = match authority.rsplit_once(':') {
        Some((h, port)) if port.parse::<u16>().is_ok() => h,
        _ => authority,
    };
    let loopback = match host.trim_start_matches('[').trim_end_matches(']') {
        "localhost" => true,
        h => h.parse::<std::net::IpAddr>().map(|ip| ip.is_loopback()).unwrap_or(false),
    };
    if !loopback {
        anyhow::bail!("--server {given}: the benchmark only targets loopback (127.0.0.1, ::1, localhost)");
    }
    let path = if path.is_empty() || path == "/" { "/v1/stream" } else { path };
    Ok(format!("ws://{authority}{path}"))
}

/// What one stream saw.
#[derive(Default)]
struct StreamResult {
    sent: usize,
    latency: Vec<f64>,
    model: Vec<f64>,
    decode: Vec<f64>,
    preprocess: Vec<f64>,
    queue: Vec<f64>,
    /// The server's `timings_ms.total`.
    server_total: Vec<f64>,
    dropped: BTreeMap<String, usize>,
    errors: usize,
    answered: usize,
    last_answer: Option<Instant>,
}

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(url: &str, index: usize, api_key: Option<&str>) -> anyhow::Result<Ws> {
    let (mut ws, _) =
        tokio_tungstenite::connect_async_with_config(url, None, true).await.with_context(|| format!("connecting to {url}"))?;
    let mut hello = json!({"type": "hello", "session": format!("bench-{index}")});
    if let Some(k) = api_key {
        hello["token"] = json!(k);
    }
    ws.send(Message::Text(hello.to_string().into())).await?;
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match tokio::time::timeout(left, ws.next()).await.context("no `ready` within 10 s")? {
            Some(Ok(Message::Text(t))) => {
                let v: Value = serde_json::from_str(t.as_str())?;
                match v["type"].as_str() {
                    Some("ready") => return Ok(ws),
                    _ => anyhow::bail!("{url}: expected `ready`, got {v}"),
                }
            }
            Some(Ok(_)) => continue,
            Some(Err(e)) => return Err(e.into()),
            None => anyhow::bail!("{url}: closed before `ready`"),
        }
    }
}

/// Drive one stream: send at `fps` until `end`, read answers until all are in or `drain` passes.
async fn run_stream(
    ws: Ws,
    frames: Arc<Vec<BenchFrame>>,
    fps: f64,
    end: Instant,
    drain: Duration,
    reports_total: Arc<AtomicUsize>,
    milestones: Arc<Milestones>,
) -> anyhow::Result<StreamResult> {
    let (mut tx, mut rx) = ws.split();
    let sent_at: Arc<Mutex<Vec<Instant>>> = Arc::default();
    let done = Arc::new(AtomicBool::new(false));
    let sent_count = Arc::new(AtomicUsize::new(0));
    let sender = {
        let (sent_at, done, sent_count) = (sent_at.clone(), done.clone(), sent_count.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / fps));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut seq = 0usize;
            let result: anyhow::Result<()> = async {
                loop {
                    tick.tick().await;
                    if Instant::now() >= end {
                        break;
                    }
                    let f = &frames[seq % frames.len()];
                    let header = json!({"type": "frame", "seq": seq, "boxes": f.boxes});
                    sent_at.lock().expect("sent_at").push(Instant::now());
                    tx.send(Message::Text(header.to_string().into())).await?;
                    tx.send(Message::Binary(f.encoded.clone())).await?;
                    seq += 1;
                    sent_count.store(seq, Ordering::Release);
                    milestones.sent_one();
                }
                Ok(())
            }
            .await;
            done.store(true, Ordering::Release);
            (tx, result)
        })
    };
    let mut r = StreamResult::default();
    let mut drain_deadline: Option<Instant> = None;
    loop {
        if done.load(Ordering::Acquire) {
            let deadline = *drain_deadline.get_or_insert_with(|| Instant::now() + drain);
            if r.answered >= sent_count.load(Ordering::Acquire) || Instant::now() >= deadline {
                break;
            }
        }
        let msg = match tokio::time::timeout(Duration::from_millis(50), rx.next()).await {
            Err(_) => continue,
            Ok(None) => break,
            Ok(Some(m)) => m?,
        };
        let Message::Text(t) = msg else { continue };
        let now = Instant::now();
        let v: Value = serde_json::from_str(t.as_str()).context("the server sent invalid JSON")?;
        let seq = v["seq"].as_u64().map(|s| s as usize);
        match v["type"].as_str() {
            Some("report") => {
                let seq = seq.ok_or_else(|| anyhow::anyhow!("a report without seq: {v}"))?;
                let sent = *sent_at.lock().expect("sent_at").get(seq).ok_or_else(|| anyhow::anyhow!("a report for unsent seq {seq}"))?;
                r.latency.push((now - sent).as_secs_f64() * 1e3);
                let timing = |k: &str| v["timings_ms"][k].as_f64().unwrap_or(f64::NAN);
                r.model.push(timing("model_total"));
                r.decode.push(timing("decode"));
                r.preprocess.push(timing("preprocess"));
                r.queue.push(timing("queue"));
                r.server_total.push(timing("total"));
                reports_total.fetch_add(1, Ordering::Relaxed);
            }
            Some("dropped") => *r.dropped.entry(v["reason"].as_str().unwrap_or("unknown").to_string()).or_default() += 1,
            Some("error") => {
                r.errors += 1;
                tracing::warn!(message = %v, "the server answered a benchmark frame with an error");
            }
            _ => continue,
        }
        r.answered += 1;
        r.last_answer = Some(now);
    }
    let (mut tx, send_result) = sender.await.context("sender task")?;
    send_result?;
    let _ = tx.send(Message::Close(None)).await;
    r.sent = sent_count.load(Ordering::Acquire);
    Ok(r)
}

/// Samples RSS when the frames sent by all streams together reach each of `RSS_MILESTONES`.
struct Milestones {
    sent: AtomicUsize,
    sample: bool,
    taken: Mutex<Vec<(usize, u64)>>,
}

impl Milestones {
    fn sent_one(&self) {
        let n = self.sent.fetch_add(1, Ordering::Relaxed) + 1;
        if self.sample && RSS_MILESTONES.contains(&n) {
            if let Some(r) = super::rss::read() {
                self.taken.lock().expect("milestones").push((n, r.current_bytes));
            }
        }
    }
}

/// One run of `n` streams.
async fn run_streams(url: &str, n: usize, frames: Arc<Vec<BenchFrame>>, o: &ServerBenchOptions, in_process: bool) -> anyhow::Result<StreamRun> {
    let mut sockets = Vec::with_capacity(n);
    for i in 0..n {
        sockets.push(connect(url, i, o.api_key.as_deref()).await?);
    }
    let rss = || if in_process { super::rss::read().map(|r| r.current_bytes) } else { None };
    let rss_start = rss();
    let cpu_start = super::cpu_time::process_seconds();
    let start = Instant::now();
    let end = start + o.duration;
    let answered_total = Arc::new(AtomicUsize::new(0));
    let milestones = Arc::new(Milestones { sent: AtomicUsize::new(0), sample: in_process, taken: Mutex::default() });
    let tasks: Vec<_> = sockets
        .into_iter()
        .map(|ws| {
            let (frames, milestones) = (frames.clone(), milestones.clone());
            let (fps, drain, total) = (o.fps, o.drain, answered_total.clone());
            tokio::spawn(async move { run_stream(ws, frames, fps, end, drain, total, milestones).await })
        })
        .collect();
    // RSS once a second while the streams run, with the number of reports so far.
    let (stop_sampler, mut stopped) = tokio::sync::oneshot::channel::<()>();
    let sampler = {
        let answered_total = answered_total.clone();
        tokio::spawn(async move {
            let mut timeline = Vec::new();
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            while timeline.len() < 4 * 3600 {
                tokio::select! {
                    _ = &mut stopped => break,
                    _ = tick.tick() => {}
                }
                if let Some(r) = super::rss::read() {
                    timeline.push((start.elapsed().as_secs_f64(), answered_total.load(Ordering::Relaxed), r.current_bytes));
                }
            }
            timeline
        })
    };
    let mut results = Vec::with_capacity(n);
    for t in tasks {
        results.push(t.await.context("stream task")??);
    }
    let _ = stop_sampler.send(());
    let timeline = if in_process { sampler.await.unwrap_or_default() } else { Vec::new() };
    let mut run = summarise(n, o, &results, start, rss_start, rss(), timeline);
    run.rss_at_sent = std::mem::take(&mut *milestones.taken.lock().expect("milestones"));
    let wall = start.elapsed().as_secs_f64();
    run.cpu_per_second = cpu_start.zip(super::cpu_time::process_seconds()).map(|(a, b)| (b - a) / wall);
    Ok(run)
}

fn summarise(
    n: usize,
    o: &ServerBenchOptions,
    results: &[StreamResult],
    start: Instant,
    rss_start: Option<u64>,
    rss_end: Option<u64>,
    rss_timeline: Vec<(f64, usize, u64)>,
) -> StreamRun {
    let all = |f: fn(&StreamResult) -> &Vec<f64>| results.iter().flat_map(|r| f(r).iter().copied()).collect::<Vec<f64>>();
    let latency = all(|r| &r.latency);
    let model = all(|r| &r.model);
    let decode = all(|r| &r.decode);
    let preprocess = all(|r| &r.preprocess);
    let queue = all(|r| &r.queue);
    let overhead: Vec<f64> = latency.iter().zip(&model).map(|(l, m)| l - m).collect();
    // A server without the `preprocess` timing (older builds) counts it as 0.
    let transport: Vec<f64> = (0..overhead.len())
        .map(|i| overhead[i] - decode[i] - queue[i] - if preprocess[i].is_nan() { 0.0 } else { preprocess[i] })
        .collect();
    let server_total = all(|r| &r.server_total);
    let wire: Vec<f64> = latency.iter().zip(&server_total).map(|(l, t)| l - t).collect();
    let in_server: Vec<f64> = transport.iter().zip(&wire).map(|(t, w)| t - w).collect();
    let sent: usize = results.iter().map(|r| r.sent).sum();
    let reports = latency.len();
    let mut dropped = BTreeMap::new();
    for r in results {
        for (k, v) in &r.dropped {
            *dropped.entry(k.clone()).or_insert(0) += v;
        }
    }
    let errors: usize = results.iter().map(|r| r.errors).sum();
    let answered: usize = results.iter().map(|r| r.answered).sum();
    let unanswered = sent.saturating_sub(answered);
    let n_dropped: usize = dropped.values().sum();
    let last = results.iter().filter_map(|r| r.last_answer).max();
    let elapsed = last.map(|l| (l - start).as_secs_f64()).unwrap_or(0.0);
    StreamRun {
        streams: n,
        fps_per_stream: o.fps,
        duration_s: o.duration.as_secs_f64(),
        sent,
        reports,
        dropped,
        errors,
        unanswered,
        drop_rate: if sent == 0 { 0.0 } else { (n_dropped + errors + unanswered) as f64 / sent as f64 },
        throughput_fps: if elapsed > 0.0 { reports as f64 / elapsed } else { 0.0 },
        latency: Summary::of(&latency),
        per_stream: results.iter().map(|r| Summary::of(&r.latency)).collect(),
        model: Summary::of(&model),
        overhead: Summary::of(&overhead),
        decode: Summary::of(&decode),
        preprocess: Summary::of(&preprocess),
        queue: Summary::of(&queue),
        transport: Summary::of(&transport),
        in_server: Summary::of(&in_server),
        wire: Summary::of(&wire),
        rss_start_bytes: rss_start,
        rss_end_bytes: rss_end,
        cpu_per_second: None,
        rss_timeline,
        rss_at_sent: Vec::new(),
    }
}

/// Run every stream count in `o.streams`, in order.
pub fn run(o: &ServerBenchOptions) -> anyhow::Result<ServerBenchReport> {
    validate(o)?;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async {
        let node_classes: Vec<String>;
        let model_info: Value;
        let mut rss_after_start = None;
        let mut server_handle = None;
        let mut temp_dir: Option<TempDir> = None;
        let (url, target) = match &o.server {
            Some(given) => {
                node_classes = crate::labels::NODE_CLASSES.iter().map(|s| s.to_string()).collect();
                model_info = Value::Null;
                (stream_url(given)?, given.clone())
            }
            None => {
                let dir = o.weights.clone().unwrap_or_else(crate::model::mtl::default_weights_dir);
                let mut model = crate::model::mtl::MtlModel::load(&dir, &crate::model::device::open(&o.device)?)
                    .with_context(|| format!("loading the model from {}", dir.display()))?;
                super::model::apply_dtype(&mut model, o.dtype)?;
                node_classes = model.config.node_classes.clone();
                model_info = json!({"name": model.config.name, "weights": dir.display().to_string(), "weights_hash": model.weights_hash,
                    "variant": model.info().variant, "input": model.config.extractor.frame_size, "precision": model.info().precision, "device": model.info().device});
                let data_dir = match &o.sessions {
                    SessionStore::Memory => None,
                    SessionStore::Folder(p) => Some(p.clone()),
                    SessionStore::TempFolder => {
                        let p = std::env::temp_dir().join(format!("surgscene-bench-{}-{}", std::process::id(), o.seed));
                        std::fs::create_dir_all(&p).with_context(|| format!("creating {}", p.display()))?;
                        temp_dir = Some(TempDir(p.clone()));
                        Some(p)
                    }
                };
                // As `serve` does by default: the streams' first frames are not its cold ones.
                crate::engine::warmup::warm_up_and_log(&model, crate::engine::warmup::DEFAULT_WARMUP_FRAMES);
                let cfg = crate::server::ServerConfig { addr: "127.0.0.1:0".parse().expect("loopback"), data_dir, spin_ms: o.spin_ms, ..Default::default() };
                let server = crate::server::Server::bind(Arc::new(model), cfg).await?;
                let addr = server.local_addr();
                let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
                let handle = tokio::spawn(server.run(async move {
                    let _ = stop_rx.await;
                }));
                server_handle = Some((stop_tx, handle));
                rss_after_start = super::rss::read().map(|r| r.current_bytes);
                (format!("ws://{addr}/v1/stream"), "in-process".to_string())
            }
        };
        let frames: Vec<BenchFrame> = (0..o.distinct_frames.max(1))
            .map(|i| synthetic_frame(o.frame.0, o.frame.1, o.boxes, o.encoding, o.seed, i, &node_classes))
            .collect::<anyhow::Result<_>>()?;
        let encoded_bytes = frames[0].encoded.len();
        let frames = Arc::new(frames);
        let mut runs = Vec::new();
        for &n in &o.streams {
            runs.push(run_streams(&url, n, frames.clone(), o, o.server.is_none()).await?);
        }
        if let Some((stop, handle)) = server_handle {
            let _ = stop.send(());
            handle.await.context("server task")??;
        }
        drop(temp_dir);
        Ok(ServerBenchReport {
            bench: "server",
            surgscene_version: env!("CARGO_PKG_VERSION"),
            cpu: super::cpu_model(),
            threads: o.threads,
            threads_pinned: crate::model::kernels::threads::pinned(),
            spin_ms: o.server.is_none().then_some(o.spin_ms),
            target,
            model: model_info,
            frame: [o.frame.0, o.frame.1],
            encoding: o.encoding,
            encoded_bytes,
            boxes: o.boxes,
            rss_after_start_bytes: rss_after_start,
            sessions: o.server.is_none().then(|| o.sessions.describe()),
            runs,
        })
    })
}

/// The readable summary `bench server` prints without `--json`.
pub fn render_text(r: &ServerBenchReport) -> String {
    let mb = |b: Option<u64>| b.map(|v| format!("{:.1} MiB", super::rss::mib(v))).unwrap_or_else(|| "n/a".into());
    let mut s = format!(
        "surgscene bench server: {} | {} | threads {}{}{} | frame {}x{} {} ({} bytes), {} boxes | RSS after start {} | sessions {}\n",
        r.target,
        r.cpu,
        r.threads,
        if r.threads_pinned { " (pinned)" } else { "" },
        match r.spin_ms {
            Some(ms) if ms > 0 => format!(", spinning {ms} ms after each frame"),
            _ => String::new(),
        },
        r.frame[0],
        r.frame[1],
        r.encoding.name(),
        r.encoded_bytes,
        r.boxes,
        mb(r.rss_after_start_bytes),
        r.sessions.as_deref().unwrap_or("n/a")
    );
    let q = |x: &Option<Summary>| match x {
        Some(v) => format!("p50 {} p95 {} p99 {} max {}", format_ms(v.p50), format_ms(v.p95), format_ms(v.p99), format_ms(v.max)),
        None => "none".into(),
    };
    for run in &r.runs {
        s += &format!(
            "\n{} stream(s) x {} fps for {} s: sent {}, reports {}, dropped {:?}, errors {}, unanswered {}, drop rate {:.1}%, throughput {:.2} frames/s\n",
            run.streams, run.fps_per_stream, run.duration_s, run.sent, run.reports, run.dropped, run.errors, run.unanswered,
            100.0 * run.drop_rate, run.throughput_fps
        );
        s += &format!("  end to end (ms)  {}\n", q(&run.latency));
        s += &format!("  model (ms)       {}\n", q(&run.model));
        s += &format!("  overhead (ms)    {}   (end to end − model)\n", q(&run.overhead));
        s += &format!(
            "    decode         {}\n    preprocess     {}\n    queue          {}\n    transport      {}\n      in server    {}\n      wire         {}\n",
            q(&run.decode),
            q(&run.preprocess),
            q(&run.queue),
            q(&run.transport),
            q(&run.in_server),
            q(&run.wire)
        );
        for (i, p) in run.per_stream.iter().enumerate() {
            s += &format!("  stream {i}: {}\n", q(p));
        }
        s += &format!("  RSS start {} end {}", mb(run.rss_start_bytes), mb(run.rss_end_bytes));
        if let Some(c) = run.cpu_per_second {
            s += &format!(" | CPU {c:.2} s per s (this process)");
        }
        for (sent, bytes) in &run.rss_at_sent {
            s += &format!(", at {sent} frames sent {}", mb(Some(*bytes)));
        }
        s += "\n";
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_loopback_servers_are_accepted() {
        assert_eq!(stream_url("ws://127.0.0.1:8080").unwrap(), "ws://127.0.0.1:8080/v1/stream");
        assert_eq!(stream_url("http://localhost:9000/").unwrap(), "ws://localhost:9000/v1/stream");
        assert_eq!(stream_url("ws://[::1]:8080/v1/stream").unwrap(), "ws://[::1]:8080/v1/stream");
        assert!(stream_url("ws://10.0.0.5:8080").unwrap_err().to_string().contains("loopback"));
        assert!(stream_url("ws://example.com").unwrap_err().to_string().contains("loopback"));
        assert!(stream_url("wss://127.0.0.1:8080").unwrap_err().to_string().contains("expected ws://"));
    }
}
