//! `surgscene bench model|server|precision`: performance figures (issue #8). Not tests: nothing here
//! passes or fails on a time; see docs/PERFORMANCE.md for what each number means.

use std::path::PathBuf;
use std::time::Duration;

use crate::bench::input::{parse_size, Encoding};
use crate::bench::model::{BenchDtype, ModelBenchOptions};
use crate::bench::peak::PeakOptions;
use crate::bench::server::{ServerBenchOptions, SessionStore};
use crate::model::config::Variant;

/// The compute pool every benchmark sizes before its first tensor op.
#[derive(Debug, clap::Args)]
pub struct PoolArgs {
    /// Threads for candle/rayon (default: RAYON_NUM_THREADS, else all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Pin the compute workers to cores of their own (see `serve --help`).
    #[arg(long, env = "SURGSCENE_PIN_THREADS", value_enum, default_value = "off")]
    pub pin_threads: crate::model::kernels::threads::Pinning,
}

impl PoolArgs {
    /// Size (and pin) the pool; the thread count.
    fn configure(&self) -> anyhow::Result<usize> {
        crate::model::kernels::threads::configure(self.threads, self.pin_threads)
    }
}

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub what: What,
}

#[derive(Debug, clap::Subcommand)]
pub enum What {
    /// Time every stage of one frame through the model; extractor GFLOP/s against measured peaks.
    Model(ModelArgs),
    /// Real WebSocket streams against the server on loopback: latency, throughput, drops, RSS.
    Server(ServerArgs),
    /// Reduced precision or another device against f32 on the CPU, on synthetic frames: share
    /// of frames whose labels or caption change, probability and feature error, extractor time.
    Precision(PrecisionArgs),
}

#[derive(Debug, clap::Args)]
pub struct PrecisionArgs {
    /// Weights folder (default: the bundled `weights/`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "bf16")]
    pub dtype: BenchDtype,
    /// Where the compared model runs: `cpu`, or `cuda` / `cuda:N` with `--dtype f32` (CUDA
    /// against the CPU; bench/gpu.sh).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Frames in all (sequences alternate between the source and target domain).
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    #[arg(long, default_value_t = 10)]
    pub frames_per_sequence: usize,
    #[command(flatten)]
    pub pool: PoolArgs,
    /// Seed of the synthetic scenes.
    #[arg(long, default_value_t = 41)]
    pub seed: u64,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// Weights folder (default: the bundled `weights/`; with --variant and no --weights, a
    /// randomly initialised model of the paper's widths).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, value_parser = ["crop", "frame"])]
    pub variant: Option<String>,
    /// Network input WxH: the crop side (e.g. 224x224) for `crop`, the resized frame for `frame`
    /// (default: the model's).
    #[arg(long)]
    pub size: Option<String>,
    /// The synthetic camera frame WxH that is decoded and cropped/resized.
    #[arg(long, default_value = "1280x1024")]
    pub frame: String,
    /// Boxes per frame (tissue first): crops for `crop`, RoIs for `frame`.
    #[arg(long, default_value_t = 3)]
    pub boxes: usize,
    /// Threads for candle/rayon (default: RAYON_NUM_THREADS, else all cores).
    #[command(flatten)]
    pub pool: PoolArgs,
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: BenchDtype,
    /// Where the model runs: `cpu`, or `cuda` / `cuda:N` in a build with `--features cuda`
    /// (candle's CUDA kernels, f32; the CPU peaks are then not measured). bench/gpu.sh.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Timed iterations.
    #[arg(long, default_value_t = 20)]
    pub iters: usize,
    /// Untimed iterations first.
    #[arg(long, default_value_t = 2)]
    pub warmup: usize,
    #[arg(long, value_enum, default_value = "jpeg")]
    pub encoding: Encoding,
    /// Skip the hardware peak measurements.
    #[arg(long)]
    pub no_peaks: bool,
    /// Milliseconds each peak trial runs.
    #[arg(long, default_value_t = 300)]
    pub peak_ms: u64,
    /// Side of the candle matmul peak.
    #[arg(long, default_value_t = 2048)]
    pub matmul_size: usize,
    /// Write the extractor's input/output (and frame, boxes, labels) as safetensors (bench/peers.py).
    #[arg(long)]
    pub save_io: Option<PathBuf>,
    /// With --json: also every iteration's ms per stage (`samples`).
    #[arg(long)]
    pub samples: bool,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct ServerArgs {
    /// Weights folder of the in-process server (default: the bundled `weights/`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Target a running server instead (ws://127.0.0.1:PORT; loopback only).
    #[arg(long)]
    pub server: Option<String>,
    #[arg(long, env = "SURGSCENE_API_KEY")]
    pub api_key: Option<String>,
    /// Concurrent streams per run, comma-separated: one run each.
    #[arg(long, value_delimiter = ',', default_value = "1,4,8")]
    pub streams: Vec<usize>,
    /// Frames per second, per stream.
    #[arg(long, default_value_t = 15.0)]
    pub fps: f64,
    /// Seconds each run sends for.
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
    /// Seconds to wait for outstanding answers after the last frame.
    #[arg(long, default_value_t = 30.0)]
    pub drain: f64,
    /// Frame size WxH sent by the clients.
    #[arg(long, default_value = "1280x1024")]
    pub size: String,
    #[arg(long, default_value_t = 3)]
    pub boxes: usize,
    #[arg(long, value_enum, default_value = "jpeg")]
    pub encoding: Encoding,
    /// Distinct synthetic frames each stream cycles through.
    #[arg(long, default_value_t = 8)]
    pub distinct_frames: usize,
    #[command(flatten)]
    pub pool: PoolArgs,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Session log folder of the in-process server (as `serve --data-dir`); default: a fresh
    /// temporary folder, removed afterwards.
    #[arg(long)]
    pub data_dir: Option<std::path::PathBuf>,
    /// Keep the in-process server's session log in memory instead (it then grows with every
    /// frame stored, by design).
    #[arg(long, conflicts_with = "data_dir")]
    pub sessions_in_memory: bool,
    /// Precision of the in-process server's extractor (bf16: AMX, refused where missing).
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: BenchDtype,
    /// Where the in-process server's model runs: `cpu`, or `cuda` / `cuda:N` in a build with
    /// `--features cuda` (as `serve --device`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// The in-process server's compute workers busy-wait this many ms after each frame (as
    /// `serve --spin-ms`; 0: they sleep).
    #[arg(long, default_value_t = 0)]
    pub spin_ms: u64,
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.what {
        What::Model(a) => model(a),
        What::Server(a) => server(a),
        What::Precision(a) => precision(a),
    }
}

fn precision(a: PrecisionArgs) -> anyhow::Result<()> {
    a.pool.configure()?;
    if a.frames == 0 {
        anyhow::bail!("--frames 0: compare at least one frame");
    }
    let opts = crate::bench::precision::PrecisionOptions {
        weights: a.weights,
        dtype: a.dtype,
        device: a.device,
        frames: a.frames,
        frames_per_sequence: a.frames_per_sequence,
        seed: a.seed,
    };
    print_report(&crate::bench::precision::run(&opts)?, a.json, crate::bench::precision::render_text)
}

/// A bench's report as one JSON object (`--json`) or its text table.
fn print_report<R: serde::Serialize>(report: &R, json: bool, render_text: fn(&R) -> String) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string(report)?);
    } else {
        print!("{}", render_text(report));
    }
    Ok(())
}

fn seconds(v: f64, flag: &str) -> anyhow::Result<Duration> {
    if !(v.is_finite() && v >= 0.0) {
        anyhow::bail!("{flag} {v}: expected a non-negative number of seconds");
    }
    Ok(Duration::from_secs_f64(v))
}

fn model(a: ModelArgs) -> anyhow::Result<()> {
    let threads = a.pool.configure()?;
    let size = a.size.as_deref().map(parse_size).transpose().map_err(|e| anyhow::anyhow!("--size: {e}"))?;
    let frame = parse_size(&a.frame).map_err(|e| anyhow::anyhow!("--frame: {e}"))?;
    let opts = ModelBenchOptions {
        weights: a.weights,
        variant: a.variant.as_deref().map(|v| if v == "crop" { Variant::Crop } else { Variant::Frame }),
        size,
        frame,
        boxes: a.boxes,
        encoding: a.encoding,
        threads,
        device: a.device,
        dtype: a.dtype,
        iters: a.iters,
        warmup: a.warmup,
        peaks: (!a.no_peaks).then_some(PeakOptions {
            threads,
            trial: Duration::from_millis(a.peak_ms.max(1)),
            trials: 3,
            matmul_size: a.matmul_size,
        }),
        save_io: a.save_io,
        keep_samples: a.samples,
        seed: a.seed,
    };
    print_report(&crate::bench::model::run(&opts)?, a.json, crate::bench::model::render_text)
}

fn server(a: ServerArgs) -> anyhow::Result<()> {
    let threads = a.pool.configure()?;
    let opts = ServerBenchOptions {
        weights: a.weights,
        server: a.server,
        api_key: a.api_key,
        streams: a.streams,
        fps: a.fps,
        duration: seconds(a.duration, "--duration")?,
        drain: seconds(a.drain, "--drain")?,
        frame: parse_size(&a.size).map_err(|e| anyhow::anyhow!("--size: {e}"))?,
        boxes: a.boxes,
        encoding: a.encoding,
        distinct_frames: a.distinct_frames,
        threads,
        seed: a.seed,
        sessions: match (a.data_dir, a.sessions_in_memory) {
            (Some(dir), _) => SessionStore::Folder(dir),
            (None, true) => SessionStore::Memory,
            (None, false) => SessionStore::TempFolder,
        },
        dtype: a.dtype,
        device: a.device,
        spin_ms: a.spin_ms,
    };
    print_report(&crate::bench::server::run(&opts)?, a.json, crate::bench::server::render_text)
}
