//! Prometheus text exposition of what the server and the engine count. Hand-rolled: a few
//! counters and histograms do not justify a metrics framework.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::{Arc, Mutex};

use axum::extract::{MatchedPath, Request, State};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::AppState;
use crate::engine::stats::Histogram;
use crate::engine::Engine;

#[derive(Default)]
pub struct Metrics {
    /// (route template, status) → count.
    requests: Mutex<BTreeMap<(String, u16), u64>>,
    /// Frames not run, by reason (`superseded`, `overloaded`, `invalid`, `shutting_down`).
    dropped: Mutex<BTreeMap<&'static str, u64>>,
    /// Per stage of `timings_ms` (model stages, `decode`, `queue`, `total`).
    stages: Mutex<BTreeMap<String, Arc<Histogram>>>,
    /// WebSocket connections closed because the client did not read.
    pub slow_consumer_disconnects: AtomicI64,
    /// Open `/v1/stream` and `watch` sockets.
    pub open_sockets: AtomicI64,
}

impl Metrics {
    pub fn count_request(&self, route: &str, status: u16) {
        *self.requests.lock().unwrap_or_else(|p| p.into_inner()).entry((route.to_string(), status)).or_default() += 1;
    }

    pub fn count_dropped(&self, reason: &'static str) {
        *self.dropped.lock().unwrap_or_else(|p| p.into_inner()).entry(reason).or_default() += 1;
    }

    pub fn observe_timings(&self, timings: &BTreeMap<String, f64>) {
        let mut stages = self.stages.lock().unwrap_or_else(|p| p.into_inner());
        for (stage, ms) in timings {
            stages.entry(stage.clone()).or_insert_with(|| Arc::new(Histogram::latency_ms())).observe(*ms);
        }
    }

    pub fn render(&self, engine: &Engine) -> String {
        let mut out = String::new();
        out.push_str("# HELP surgscene_http_requests_total HTTP requests by route template and status.\n# TYPE surgscene_http_requests_total counter\n");
        for ((route, status), n) in self.requests.lock().unwrap_or_else(|p| p.into_inner()).iter() {
            let _ = writeln!(out, "surgscene_http_requests_total{{route=\"{route}\",status=\"{status}\"}} {n}");
        }
        let st = engine.stats();
        out.push_str(
            "# HELP surgscene_frames_processed_total Frames the model ran, by result.\n# TYPE surgscene_frames_processed_total counter\n",
        );
        let _ = writeln!(out, "surgscene_frames_processed_total{{result=\"ok\"}} {}", st.frames_ok.load(Ordering::Relaxed));
        let _ = writeln!(out, "surgscene_frames_processed_total{{result=\"error\"}} {}", st.frames_failed.load(Ordering::Relaxed));
        out.push_str(
            "# HELP surgscene_model_panics_total Frames whose processing panicked.\n# TYPE surgscene_model_panics_total counter\n",
        );
        let _ = writeln!(out, "surgscene_model_panics_total {}", st.panics.load(Ordering::Relaxed));
        out.push_str("# HELP surgscene_frames_dropped_total Frames answered without running the model, by reason.\n# TYPE surgscene_frames_dropped_total counter\n");
        for (reason, n) in self.dropped.lock().unwrap_or_else(|p| p.into_inner()).iter() {
            let _ = writeln!(out, "surgscene_frames_dropped_total{{reason=\"{reason}\"}} {n}");
        }
        out.push_str("# HELP surgscene_queue_depth Frames waiting for the model.\n# TYPE surgscene_queue_depth gauge\n");
        let _ = writeln!(out, "surgscene_queue_depth {}", engine.queue_depth());
        out.push_str("# HELP surgscene_open_sockets Open WebSocket connections.\n# TYPE surgscene_open_sockets gauge\n");
        let _ = writeln!(out, "surgscene_open_sockets {}", self.open_sockets.load(Ordering::Relaxed));
        out.push_str("# HELP surgscene_slow_consumer_disconnects_total WebSockets closed because the client stopped reading.\n# TYPE surgscene_slow_consumer_disconnects_total counter\n");
        let _ = writeln!(out, "surgscene_slow_consumer_disconnects_total {}", self.slow_consumer_disconnects.load(Ordering::Relaxed));
        out.push_str("# HELP surgscene_batch_size Frames per model call.\n# TYPE surgscene_batch_size histogram\n");
        render_histogram(&mut out, "surgscene_batch_size", "", &st.batch_sizes);
        out.push_str(
            "# HELP surgscene_stage_ms Latency per stage in milliseconds (`total` = end to end).\n# TYPE surgscene_stage_ms histogram\n",
        );
        for (stage, h) in self.stages.lock().unwrap_or_else(|p| p.into_inner()).iter() {
            render_histogram(&mut out, "surgscene_stage_ms", &format!("stage=\"{stage}\","), h);
        }
        out
    }
}

fn render_histogram(out: &mut String, name: &str, labels: &str, h: &Histogram) {
    let (buckets, sum, count) = h.snapshot();
    for (le, n) in buckets {
        let le = if le.is_infinite() { "+Inf".to_string() } else { le.to_string() };
        let _ = writeln!(out, "{name}_bucket{{{labels}le=\"{le}\"}} {n}");
    }
    let labels = labels.trim_end_matches(',');
    let braces = if labels.is_empty() { String::new() } else { format!("{{{labels}}}") };
    let _ = writeln!(out, "{name}_sum{braces} {sum}");
    let _ = writeln!(out, "{name}_count{braces} {count}");
}

/// Middleware: count every request by its route template (not its raw path, which would let
/// clients grow the label set without bound).
pub async fn track_requests(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let route = req.extensions().get::<MatchedPath>().map_or("unmatched", |p| p.as_str()).to_string();
    let resp = next.run(req).await;
    st.metrics.count_request(&route, resp.status().as_u16());
    resp
}

pub async fn get_metrics(State(st): State<AppState>) -> Response {
    ([("content-type", "text/plain; version=0.0.4")], st.metrics.render(&st.engine)).into_response()
}
