//! Everything the server can be told, with safe defaults. `surgscene serve` fills it from a
//! TOML file (`--config`), then `SURGSCENE_*` environment variables, then flags (last wins).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::limits::Limits;
use crate::engine::EngineConfig;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    #[default]
    Text,
    Json,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    pub addr: SocketAddr,
    /// Native weights folder; None = `weights/` (see `cli::serve::default_weights_dir`).
    pub weights: Option<PathBuf>,
    /// Accepted API keys. Empty = no auth (only allowed on loopback unless `insecure_no_auth`).
    pub api_keys: Vec<String>,
    /// File with one API key per line (`#` comments and blank lines ignored), added to `api_keys`.
    pub api_keys_file: Option<PathBuf>,
    /// Allow serving a non-loopback address without any API key.
    pub insecure_no_auth: bool,
    pub log_format: LogFormat,
    /// Frames waiting for the model, all clients together; beyond it: 429 / `dropped: overloaded`.
    pub queue_capacity: usize,
    pub max_batch: usize,
    /// How long a worker holding one frame waits for more before running. 0 (default): run what
    /// is queued as soon as the worker is free; batches still form under load, while frames
    /// pile up behind a running batch, and a lone stream pays no latency for them.
    pub max_batch_wait_ms: u64,
    /// Engine threads, each running batches on the shared model.
    pub workers: usize,
    /// After each batch the compute workers busy-wait up to this long for the next frame
    /// instead of sleeping. 0 (default): they sleep. Lower, steadier latency for a live stream on
    /// a shared or power-managed host, at the price of the compute cores busy while it runs
    /// (docs/PERFORMANCE.md, log entry 86).
    pub spin_ms: u64,
    /// Concurrent HTTP requests plus open WebSocket connections; beyond it: 503.
    pub max_connections: usize,
    /// Whole-request deadline for HTTP routes (408 after it).
    pub request_timeout_ms: u64,
    /// WebSocket ping period; a peer silent for 3 periods is disconnected.
    pub ping_interval_ms: u64,
    /// A WebSocket must send `hello` within this time.
    pub hello_timeout_ms: u64,
    /// On shutdown, how long open streams get to finish their queued frames.
    pub shutdown_grace_ms: u64,
    /// Where the session log lives (`sessions.sqlite3`, created if missing). None: in memory,
    /// so session reports work while the server runs and are gone when it stops.
    pub data_dir: Option<PathBuf>,
    /// Delete sessions whose latest frame is older than this many days (at start-up and
    /// hourly). None: keep them until deleted.
    pub retain_days: Option<u32>,
    pub limits: Limits,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            weights: None,
            api_keys: Vec::new(),
            api_keys_file: None,
            insecure_no_auth: false,
            log_format: LogFormat::Text,
            queue_capacity: 64,
            max_batch: 8,
            max_batch_wait_ms: 0,
            spin_ms: 0,
            workers: 1,
            max_connections: 256,
            request_timeout_ms: 30_000,
            ping_interval_ms: 15_000,
            hello_timeout_ms: 10_000,
            shutdown_grace_ms: 10_000,
            data_dir: None,
            retain_days: None,
            limits: Limits::default(),
        }
    }
}

impl ServerConfig {
    /// Parse a TOML config file; unknown keys are an error so typos do not pass silently.
    pub fn from_toml_file(path: &std::path::Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("reading config {}: {e}", path.display()))?;
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))
    }

    pub fn engine(&self) -> EngineConfig {
        EngineConfig {
            queue_capacity: self.queue_capacity,
            max_batch: self.max_batch,
            max_batch_wait: Duration::from_millis(self.max_batch_wait_ms),
            workers: self.workers,
            preparers: 1,
            spin: Duration::from_millis(self.spin_ms),
        }
    }
}
