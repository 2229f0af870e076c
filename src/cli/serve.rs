//! `surgscene serve`: load a weights folder and serve it over HTTP and WebSocket (issue #5).
//! Settings come from `--config FILE.toml`, then `SURGSCENE_*` environment variables, then flags.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Context;

use crate::client::demo;
use crate::engine::model::FrameModel;
use crate::server::config::{LogFormat, ServerConfig};
use crate::server::Server;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// TOML file with any of the settings below (keys as in `ServerConfig`, limits under `[limits]`).
    #[arg(long, env = "SURGSCENE_CONFIG")]
    pub config: Option<PathBuf>,
    /// Native weights folder (default: ./weights, else the crate's weights/).
    #[arg(long, env = "SURGSCENE_WEIGHTS")]
    pub weights: Option<PathBuf>,
    /// The model's arithmetic. `bf16`: the extractor's convolutions on the CPU's AMX units
    /// (bf16 products, f32 sums) and the caption decoder's weights streamed as f16 (f32
    /// products); its measured effect on answers is in docs/PERFORMANCE.md. Falls back to f32
    /// with a warning where AMX is missing. `auto`: bf16 where AMX is present, else f32.
    /// `f32`: the reference arithmetic. `GET /v1/model` says which one runs.
    #[arg(long, env = "SURGSCENE_PRECISION", value_enum, default_value = "auto")]
    pub precision: PrecisionArg,
    /// Where the model runs: `cpu` (our AVX-512/AMX kernels), or `cuda` / `cuda:N` for an
    /// NVIDIA GPU in a build with `--features cuda` (candle's CUDA kernels, f32; bf16 is the
    /// CPU's AMX mode, so `--precision auto` means f32 there). Frames are decoded and
    /// cropped on the CPU either way.
    #[arg(long, env = "SURGSCENE_DEVICE", default_value = "cpu")]
    pub device: String,
    /// Synthetic 1280×1024 frames run through the model before the server listens, so the
    /// first camera frames are not its slowest (a fresh process fills its buffers over its first
    /// frames). 0: listen at once.
    #[arg(long, env = "SURGSCENE_WARMUP_FRAMES", default_value_t = crate::engine::warmup::DEFAULT_WARMUP_FRAMES)]
    pub warmup_frames: usize,
    /// Pin the model's compute workers (one per core, or RAYON_NUM_THREADS) to cores of their
    /// own. For a box serving one camera: a worker woken after the idle gap between two frames
    /// otherwise waits for a core (model p50 −1.2 ms on the default model), but with several
    /// busy streams pinned workers cannot make way for the frame decoder (−20 % frames/s at 8
    /// streams; docs/DEPLOY.md). `auto`: where there is one worker per core the process may use
    /// (a small VM, a container with a CPU set); `on`: also with fewer workers than cores;
    /// `off` (default): never.
    #[arg(long, env = "SURGSCENE_PIN_THREADS", value_enum, default_value = "off")]
    pub pin_threads: crate::model::kernels::threads::Pinning,
    /// Address to listen on (default 127.0.0.1:8080).
    #[arg(long, env = "SURGSCENE_ADDR")]
    pub addr: Option<SocketAddr>,
    /// Also play a synthetic surgical sequence, looping, through this server's own `/v1/stream`
    /// as session `demo` (open the dashboard at `/`).
    #[arg(long, env = "SURGSCENE_DEMO")]
    pub demo: bool,
    /// Accepted API key (repeat, or comma-separate in the env var).
    #[arg(long = "api-key", env = "SURGSCENE_API_KEY", value_delimiter = ',')]
    pub api_keys: Vec<String>,
    /// File with one API key per line.
    #[arg(long, env = "SURGSCENE_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// Serve a non-loopback address without API keys.
    #[arg(long, env = "SURGSCENE_INSECURE_NO_AUTH")]
    pub insecure_no_auth: bool,
    #[arg(long, env = "SURGSCENE_LOG_FORMAT", value_enum)]
    pub log_format: Option<LogFormat>,
    #[arg(long, env = "SURGSCENE_QUEUE_CAPACITY")]
    pub queue_capacity: Option<usize>,
    #[arg(long, env = "SURGSCENE_MAX_BATCH")]
    pub max_batch: Option<usize>,
    #[arg(long, env = "SURGSCENE_MAX_BATCH_WAIT_MS")]
    pub max_batch_wait_ms: Option<u64>,
    #[arg(long, env = "SURGSCENE_WORKERS")]
    pub workers: Option<usize>,
    /// After each frame, keep the compute workers busy-waiting up to this many ms for the next
    /// one instead of sleeping (as OpenMP's KMP_BLOCKTIME). Above the frame interval (e.g. 100
    /// at 15 fps) the cores stay awake while a stream is live: lower and steadier latency where
    /// an idle core is halted or lent to another guest, at the price of every compute core busy
    /// meanwhile (docs/DEPLOY.md). 0 (default): sleep.
    #[arg(long, env = "SURGSCENE_SPIN_MS")]
    pub spin_ms: Option<u64>,
    #[arg(long, env = "SURGSCENE_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    #[arg(long, env = "SURGSCENE_REQUEST_TIMEOUT_MS")]
    pub request_timeout_ms: Option<u64>,
    #[arg(long, env = "SURGSCENE_PING_INTERVAL_MS")]
    pub ping_interval_ms: Option<u64>,
    #[arg(long, env = "SURGSCENE_SHUTDOWN_GRACE_MS")]
    pub shutdown_grace_ms: Option<u64>,
    #[arg(long, env = "SURGSCENE_MAX_BODY_BYTES")]
    pub max_body_bytes: Option<usize>,
    #[arg(long, env = "SURGSCENE_MAX_IMAGE_WIDTH")]
    pub max_image_width: Option<u32>,
    #[arg(long, env = "SURGSCENE_MAX_IMAGE_HEIGHT")]
    pub max_image_height: Option<u32>,
    #[arg(long, env = "SURGSCENE_MAX_IMAGE_PIXELS")]
    pub max_image_pixels: Option<u64>,
    #[arg(long, env = "SURGSCENE_MAX_BOXES")]
    pub max_boxes: Option<usize>,
    #[arg(long, env = "SURGSCENE_MAX_WS_MESSAGE_BYTES")]
    pub max_ws_message_bytes: Option<usize>,
    #[arg(long, env = "SURGSCENE_WS_SEND_QUEUE")]
    pub ws_send_queue: Option<usize>,
    /// Directory of the session log (`sessions.sqlite3`, created if missing): every answered
    /// frame of a named session is stored there (no pixels) for `/v1/sessions/{id}/report` and
    /// `surgscene report`. Without it sessions live in memory and are lost when the server stops.
    #[arg(long, env = "SURGSCENE_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Delete sessions whose latest frame is older than this many days (at start-up, then
    /// hourly). Default: keep sessions until `DELETE /v1/sessions/{id}`.
    #[arg(long, env = "SURGSCENE_RETAIN_DAYS", value_parser = clap::value_parser!(u32).range(1..))]
    pub retain_days: Option<u32>,
}

impl Args {
    /// Defaults < config file < env/flags (clap already merged those two).
    pub fn to_config(&self) -> anyhow::Result<ServerConfig> {
        let mut c = match &self.config {
            Some(p) => ServerConfig::from_toml_file(p)?,
            None => ServerConfig::default(),
        };
        macro_rules! set {
            ($($field:ident => $target:expr),* $(,)?) => { $(if let Some(v) = self.$field.clone() { $target = v; })* };
        }
        set!(addr => c.addr, log_format => c.log_format, queue_capacity => c.queue_capacity, max_batch => c.max_batch,
             max_batch_wait_ms => c.max_batch_wait_ms, workers => c.workers, spin_ms => c.spin_ms, max_connections => c.max_connections,
             request_timeout_ms => c.request_timeout_ms, ping_interval_ms => c.ping_interval_ms,
             shutdown_grace_ms => c.shutdown_grace_ms, max_body_bytes => c.limits.max_body_bytes,
             max_image_width => c.limits.max_image_width, max_image_height => c.limits.max_image_height,
             max_image_pixels => c.limits.max_image_pixels, max_boxes => c.limits.max_boxes,
             max_ws_message_bytes => c.limits.max_ws_message_bytes, ws_send_queue => c.limits.ws_send_queue);
        if self.weights.is_some() {
            c.weights = self.weights.clone();
        }
        if !self.api_keys.is_empty() {
            c.api_keys = self.api_keys.clone();
        }
        if self.api_keys_file.is_some() {
            c.api_keys_file = self.api_keys_file.clone();
        }
        if self.data_dir.is_some() {
            c.data_dir = self.data_dir.clone();
        }
        if self.retain_days.is_some() {
            c.retain_days = self.retain_days;
        }
        c.insecure_no_auth |= self.insecure_no_auth;
        Ok(c)
    }
}

pub use crate::model::mtl::default_weights_dir;

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PrecisionArg {
    Auto,
    F32,
    Bf16,
}

/// Load the native weights folder at `dir` onto `device` (`--device`), in `precision` where
/// the hardware allows it, else f32 with a warning (`--precision bf16`) or an info line (`auto`).
pub fn load_model(dir: &Path, precision: PrecisionArg, device: &str) -> anyhow::Result<Arc<dyn FrameModel>> {
    let device = crate::model::device::open(device)?;
    let mut model = crate::model::mtl::MtlModel::load(dir, &device)?;
    if precision != PrecisionArg::F32 {
        match model.set_precision(crate::model::extractor::Precision::Bf16).map_err(crate::model::error::without_backtrace) {
            Ok(()) => {}
            Err(e) if precision == PrecisionArg::Bf16 => eprintln!("warning: --precision bf16 unavailable, serving in f32: {e}"),
            Err(e) => tracing::info!("precision auto: f32 ({e})"),
        }
    }
    Ok(Arc::new(model))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = args.to_config()?;
    init_logging(cfg.log_format);
    // The compute pool (RAYON_NUM_THREADS, else every core), before the model's first op.
    crate::model::kernels::threads::configure(None, args.pin_threads)?;
    let weights = cfg.weights.clone().unwrap_or_else(default_weights_dir);
    let model = load_model(&weights, args.precision, &args.device).with_context(|| format!("loading the model from {}", weights.display()))?;
    let crate::protocol::ModelInfo { precision, device, .. } = model.info();
    crate::engine::warmup::warm_up_and_log(&*model, args.warmup_frames);
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        let demo_token = if args.demo { first_api_key(&cfg)? } else { None };
        let server = Server::bind(model, cfg).await?;
        let addr = server.local_addr();
        println!("surgscene serving on http://{addr}");
        println!("device: {}", device.as_deref().unwrap_or("cpu"));
        println!("precision: {}", match precision.as_deref() {
            Some("bf16") => "bf16 (extractor convolutions bf16 on AMX, caption decoder weights f16)",
            Some(other) => other,
            None => "f32",
        });
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let demo = args.demo.then(|| {
            println!("demo source: session {0}; dashboard at http://{1}/?session={0}", demo::DEMO_SESSION, loopback(addr));
            let url = format!("ws://{}/v1/stream", loopback(addr));
            tokio::spawn(demo::run(demo::DemoConfig::new(url, demo_token), stop_rx))
        });
        let result = server
            .run(async move {
                shutdown_signal().await;
                stop_tx.send_replace(true);
            })
            .await;
        if let Some(d) = demo {
            d.abort();
        }
        result
    })
}

/// Where a local client reaches a server bound to `addr` (a wildcard bind means loopback).
fn loopback(addr: SocketAddr) -> SocketAddr {
    match addr.ip() {
        std::net::IpAddr::V4(ip) if ip.is_unspecified() => SocketAddr::from(([127, 0, 0, 1], addr.port())),
        std::net::IpAddr::V6(ip) if ip.is_unspecified() => SocketAddr::from((std::net::Ipv6Addr::LOCALHOST, addr.port())),
        _ => addr,
    }
}

/// The demo source authenticates like any client: with the first configured key.
fn first_api_key(cfg: &ServerConfig) -> anyhow::Result<Option<String>> {
    if let Some(k) = cfg.api_keys.iter().map(|k| k.trim()).find(|k| !k.is_empty()) {
        return Ok(Some(k.to_string()));
    }
    let Some(path) = &cfg.api_keys_file else { return Ok(None) };
    let text = std::fs::read_to_string(path).with_context(|| format!("reading API keys file {}", path.display()))?;
    Ok(text.lines().map(str::trim).find(|l| !l.is_empty() && !l.starts_with('#')).map(String::from))
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,tower_http=debug".into());
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = match format {
        LogFormat::Json => builder.json().try_init(),
        LogFormat::Text => builder.try_init(),
    };
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
