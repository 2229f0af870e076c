//! Lock-free counters and fixed-bucket histograms: the engine records into them from its
//! worker threads, the server renders them as Prometheus text.

use std::sync::atomic::{AtomicU64, Ordering};

/// A cumulative histogram with fixed upper bounds (Prometheus `le` semantics).
#[derive(Debug)]
pub struct Histogram {
    bounds: Vec<f64>,
    /// One count per bound plus the `+Inf` bucket; not cumulative (summed when rendered).
    counts: Vec<AtomicU64>,
    /// Sum of observations, as f64 bits updated by compare-and-swap.
    sum_bits: AtomicU64,
}

impl Histogram {
    pub fn new(bounds: &[f64]) -> Self {
        Self {
            bounds: bounds.to_vec(),
            counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(),
            sum_bits: AtomicU64::new(0f64.to_bits()),
        }
    }

    /// Latency buckets in milliseconds, 0.1 ms … 10 s.
    pub fn latency_ms() -> Self {
        Self::new(&[0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 25.0, 50.0, 100.0, 250.0, 500.0, 1000.0, 2500.0, 5000.0, 10000.0])
    }

    pub fn observe(&self, v: f64) {
        let i = self.bounds.iter().position(|b| v <= *b).unwrap_or(self.bounds.len());
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        let mut cur = self.sum_bits.load(Ordering::Relaxed);
        loop {
            let next = (f64::from_bits(cur) + v).to_bits();
            match self.sum_bits.compare_exchange_weak(cur, next, Ordering::Relaxed, Ordering::Relaxed) {
                Ok(_) => break,
                Err(actual) => cur = actual,
            }
        }
    }

    /// `(upper bound, cumulative count)` per bucket, the last with bound `+Inf`; plus sum and count.
    pub fn snapshot(&self) -> (Vec<(f64, u64)>, f64, u64) {
        let mut acc = 0;
        let mut out = Vec::with_capacity(self.counts.len());
        for (i, c) in self.counts.iter().enumerate() {
            acc += c.load(Ordering::Relaxed);
            out.push((self.bounds.get(i).copied().unwrap_or(f64::INFINITY), acc));
        }
        (out, f64::from_bits(self.sum_bits.load(Ordering::Relaxed)), acc)
    }
}

/// What the worker threads count.
#[derive(Debug)]
pub struct EngineStats {
    /// Frames per `infer_batch` call.
    pub batch_sizes: Histogram,
    /// Frames the model answered with a Report.
    pub frames_ok: AtomicU64,
    /// Frames the model answered with an error (bad input found by the model, tensor errors).
    pub frames_failed: AtomicU64,
    /// Frames whose processing panicked (each also counted in `frames_failed`).
    pub panics: AtomicU64,
}

impl Default for EngineStats {
    fn default() -> Self {
        Self {
            batch_sizes: Histogram::new(&[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0]),
            frames_ok: AtomicU64::new(0),
            frames_failed: AtomicU64::new(0),
            panics: AtomicU64::new(0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_is_cumulative() {
        let h = Histogram::new(&[1.0, 10.0]);
        for v in [0.5, 1.0, 3.0, 50.0] {
            h.observe(v);
        }
        let (buckets, sum, count) = h.snapshot();
        assert_eq!(buckets, vec![(1.0, 2), (10.0, 3), (f64::INFINITY, 4)]);
        assert_eq!((sum, count), (54.5, 4));
    }
}
