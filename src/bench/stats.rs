//! Order statistics of timing samples: what every benchmark reports (min / p50 / p95 / p99 /
//! max), computed one way so the model and server benchmarks and the compare table agree.

use serde::Serialize;

/// Summary of a sample of values (milliseconds, by convention).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub n: usize,
    pub min: f64,
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
}

/// The `q`-quantile (0 ≤ q ≤ 1) of an ascending slice, linearly interpolated between the two
/// nearest ranks (NumPy's default), so small samples still give distinct p95/p99. `None` when empty.
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let q = q.clamp(0.0, 1.0);
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let frac = pos - lo as f64;
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * frac)
}

impl Summary {
    /// Summarise `samples` (any order). `None` for an empty sample; NaNs are ignored.
    pub fn of(samples: &[f64]) -> Option<Summary> {
        let mut v: Vec<f64> = samples.iter().copied().filter(|x| !x.is_nan()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let q = |p| quantile(&v, p).expect("non-empty");
        Some(Summary {
            n: v.len(),
            min: v[0],
            p50: q(0.5),
            p95: q(0.95),
            p99: q(0.99),
            max: v[v.len() - 1],
            mean: v.iter().sum::<f64>() / v.len() as f64,
        })
    }
}

/// Header matching [`format_row`].
pub fn format_header(label_width: usize) -> String {
    format!("{:<label_width$} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9}", "stage", "n", "min", "p50", "p95", "p99", "max")
}

/// One aligned table row: `label  n  min  p50  p95  p99  max` in ms with adaptive precision
/// (3 decimals below 10 ms, 1 above), so sub-millisecond stages stay readable.
pub fn format_row(label: &str, s: &Summary, label_width: usize) -> String {
    format!(
        "{:<label_width$} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9}",
        label,
        s.n,
        format_ms(s.min),
        format_ms(s.p50),
        format_ms(s.p95),
        format_ms(s.p99),
        format_ms(s.max)
    )
}

/// A millisecond figure with 3 decimals below 10 ms and 1 above.
pub fn format_ms(v: f64) -> String {
    if v.abs() < 10.0 {
        format!("{v:.3}")
    } else {
        format!("{v:.1}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate_between_ranks() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(quantile(&v, 0.0), Some(1.0));
        assert_eq!(quantile(&v, 0.5), Some(3.0));
        assert_eq!(quantile(&v, 1.0), Some(5.0));
        // rank 0.95·4 = 3.8 → 4 + 0.8·(5 − 4)
        assert!((quantile(&v, 0.95).unwrap() - 4.8).abs() < 1e-12);
        assert!((quantile(&[10.0, 20.0], 0.25).unwrap() - 12.5).abs() < 1e-12);
        assert_eq!(quantile(&[], 0.5), None);
    }

    #[test]
    fn summary_sorts_and_skips_nan() {
        let s = Summary::of(&[5.0, f64::NAN, 1.0, 3.0, 2.0, 4.0]).unwrap();
        assert_eq!(s.n, 5);
        assert_eq!((s.min, s.p50, s.max, s.mean), (1.0, 3.0, 5.0, 3.0));
        assert!(s.p95 > s.p50 && s.p99 > s.p95 && s.p99 <= s.max);
        assert!(Summary::of(&[]).is_none());
        assert!(Summary::of(&[f64::NAN]).is_none());
    }

    #[test]
    fn one_sample_gives_that_sample_everywhere() {
        let s = Summary::of(&[7.25]).unwrap();
        assert_eq!((s.min, s.p50, s.p95, s.p99, s.max), (7.25, 7.25, 7.25, 7.25, 7.25));
    }

    #[test]
    fn rows_align_with_the_header_and_switch_precision() {
        let s = Summary::of(&[0.1234, 12.345, 250.0]).unwrap();
        let row = format_row("extractor", &s, 16);
        assert_eq!(row.len(), format_header(16).len());
        assert!(row.contains("0.123") && row.contains("12.3") && row.contains("250.0"), "{row}");
        assert_eq!(format_ms(9.9996), "10.000");
        assert_eq!(format_ms(10.04), "10.0");
    }
}
