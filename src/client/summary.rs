//! What a played stream amounts to: latency percentiles of the answered frames and the count of
//! every other outcome, so `surgscene stream` can print one honest summary line.

use std::collections::BTreeMap;

use serde::Serialize;

use super::stream::{FrameResult, Outcome};

/// Nearest-rank percentiles (no interpolation: every number is a latency that was measured).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Percentiles {
    pub count: usize,
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
}

/// `None` for no values; NaNs are ignored.
pub fn percentiles(values: &[f64]) -> Option<Percentiles> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| !x.is_nan()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let rank = |p: f64| v[((p / 100.0 * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    Some(Percentiles {
        count: v.len(),
        p50: rank(50.0),
        p95: rank(95.0),
        p99: rank(99.0),
        max: v[v.len() - 1],
        mean: v.iter().sum::<f64>() / v.len() as f64,
    })
}

/// How the connection ended when the server closed it before every frame was answered.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CloseInfo {
    pub code: u16,
    pub reason: String,
}

/// Totals of one `play`.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Summary {
    /// Frames whose header and image went out.
    pub sent: usize,
    /// Frames answered with a report.
    pub processed: usize,
    /// Frames answered `dropped`, by reason (`superseded`, `overloaded`, `shutting_down`).
    pub dropped: BTreeMap<String, usize>,
    /// Frames answered `error`, by error code.
    pub errors: BTreeMap<String, usize>,
    /// Frames sent but never answered (the connection ended first).
    pub unanswered: usize,
    /// Client-side: from sending a frame's header to receiving its report.
    pub latency_ms: Option<Percentiles>,
    /// Server-side: the report's `timings_ms.total` (received → report ready).
    pub server_total_ms: Option<Percentiles>,
    pub wall_s: f64,
    /// Set when the server closed the connection early.
    pub closed: Option<CloseInfo>,
    #[serde(skip)]
    latencies: Vec<f64>,
    #[serde(skip)]
    server_totals: Vec<f64>,
}

impl Summary {
    pub fn record(&mut self, r: &FrameResult) {
        match &r.outcome {
            Outcome::Report(report) => {
                self.processed += 1;
                self.latencies.push(r.latency_ms);
                if let Some(t) = report.timings_ms.get("total") {
                    self.server_totals.push(*t);
                }
            }
            Outcome::Dropped { reason } => *self.dropped.entry(reason.clone()).or_default() += 1,
            Outcome::Error { code, .. } => *self.errors.entry(code.clone()).or_default() += 1,
        }
    }

    pub fn dropped_total(&self) -> usize {
        self.dropped.values().sum()
    }

    pub fn errors_total(&self) -> usize {
        self.errors.values().sum()
    }

    /// Compute the percentiles from what was recorded.
    pub fn finish(&mut self, wall_s: f64) {
        self.wall_s = wall_s;
        self.latency_ms = percentiles(&self.latencies);
        self.server_total_ms = percentiles(&self.server_totals);
    }

    /// One human-readable block: counts, then latency percentiles.
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "sent {}, processed {}, dropped {}{}, errors {}{}, unanswered {} in {:.1} s\n",
            self.sent,
            self.processed,
            self.dropped_total(),
            by_key(&self.dropped),
            self.errors_total(),
            by_key(&self.errors),
            self.unanswered,
            self.wall_s
        );
        for (name, p) in [("latency (client)", &self.latency_ms), ("server total", &self.server_total_ms)] {
            match p {
                Some(p) => s.push_str(&format!(
                    "{name} ms: p50 {:.1}  p95 {:.1}  p99 {:.1}  max {:.1}  mean {:.1}  (n={})\n",
                    p.p50, p.p95, p.p99, p.max, p.mean, p.count
                )),
                None => s.push_str(&format!("{name} ms: no reports\n")),
            }
        }
        if let Some(c) = &self.closed {
            s.push_str(&format!("the server closed the connection: {} {}\n", c.code, c.reason));
        }
        s
    }
}

fn by_key(m: &BTreeMap<String, usize>) -> String {
    if m.is_empty() {
        return String::new();
    }
    let parts: Vec<String> = m.iter().map(|(k, n)| format!("{k}: {n}")).collect();
    format!(" ({})", parts.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let p = percentiles(&v).unwrap();
        assert_eq!((p.p50, p.p95, p.p99, p.max, p.count), (50.0, 95.0, 99.0, 100.0, 100));
        assert!((p.mean - 50.5).abs() < 1e-12);
        let one = percentiles(&[7.0]).unwrap();
        assert_eq!((one.p50, one.p99, one.max), (7.0, 7.0, 7.0));
        // Order does not matter; NaN is ignored.
        let p = percentiles(&[3.0, f64::NAN, 1.0, 2.0]).unwrap();
        assert_eq!((p.p50, p.max, p.count), (2.0, 3.0, 3));
        assert!(percentiles(&[]).is_none());
    }
}
