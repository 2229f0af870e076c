//! CIDEr-D as coco-caption's `CiderScorer` computes it (SPEC §8.2).
//!
//! * n = 1..4; tf-idf vectors with document frequencies taken from the references of the
//!   evaluated set itself; idf = log(N) − log(max(1, df)).
//! * Per n: clipped cosine Σ min(h, r)·r / (‖h‖‖r‖) (left unnormalised when a norm is 0),
//!   times the Gaussian length penalty exp(−δ²/(2·6²)), where the "length" is the number of
//!   **bigram** occurrences (coco-caption counts `n == 1` with 0-based n); mean over n,
//!   mean over references, ×10; the corpus score is the mean over samples. The bigram
//!   count is max(0, words − 1), so δ equals the word-length difference whenever both
//!   sentences have a word, and an empty side scores 0 anyway: the quirk is kept but can
//!   never change a score.
//!
//! Consequences of the corpus-df design worth knowing: a one-sample corpus always scores 0
//! (log 1 − log 1 = 0 for every n-gram), and an n-gram present in every sample's references
//! carries no weight.
//!
//! Sums run in the same order as the Python (n-grams in first-occurrence order, numpy's
//! pairwise summation for the mean) so that results agree to the last bits.

use std::collections::HashMap;

use super::numpy_sum;

/// Highest n-gram order.
pub const MAX_N: usize = 4;
/// Standard deviation of the Gaussian length penalty.
pub const SIGMA: f64 = 6.0;

/// An n-gram count table that remembers first-occurrence order (Python dict order).
struct NgramCounts<'a> {
    grams: Vec<(&'a [String], f64)>,
}

impl<'a> NgramCounts<'a> {
    fn new(tokens: &'a [String]) -> Self {
        let mut index: HashMap<&[String], usize> = HashMap::new();
        let mut grams: Vec<(&[String], f64)> = Vec::new();
        for n in 1..=MAX_N {
            for gram in tokens.windows(n) {
                match index.get(gram) {
                    Some(&i) => grams[i].1 += 1.0,
                    None => {
                        index.insert(gram, grams.len());
                        grams.push((gram, 1.0));
                    }
                }
            }
        }
        NgramCounts { grams }
    }
}

/// tf-idf vector of one sentence, split by n-gram order.
struct TfIdf<'a> {
    /// Per order: n-grams in first-occurrence order with their weight.
    weights: [Vec<(&'a [String], f64)>; MAX_N],
    lookup: [HashMap<&'a [String], f64>; MAX_N],
    norm: [f64; MAX_N],
    /// Number of bigram occurrences (coco-caption's "length").
    length: f64,
}

impl<'a> TfIdf<'a> {
    fn new(counts: &NgramCounts<'a>, df: &HashMap<&[String], f64>, log_n: f64) -> Self {
        let mut weights: [Vec<(&[String], f64)>; MAX_N] = Default::default();
        let mut norm_sq = [0.0f64; MAX_N];
        let mut length = 0.0;
        for &(gram, tf) in &counts.grams {
            let log_df = df.get(gram).copied().unwrap_or(0.0).max(1.0).ln();
            let n = gram.len() - 1;
            let w = tf * (log_n - log_df);
            weights[n].push((gram, w));
            norm_sq[n] += w * w;
            if n == 1 {
                length += tf;
            }
        }
        let lookup = std::array::from_fn(|n| weights[n].iter().copied().collect());
        TfIdf {
            weights,
            lookup,
            norm: norm_sq.map(f64::sqrt),
            length,
        }
    }

    /// Per-order clipped cosine with the length penalty (coco-caption's `sim`).
    fn similarity(&self, reference: &TfIdf) -> [f64; MAX_N] {
        let delta = self.length - reference.length;
        let penalty = std::f64::consts::E.powf(-(delta * delta) / (2.0 * SIGMA * SIGMA));
        std::array::from_fn(|n| {
            let mut val = 0.0;
            for &(gram, h) in &self.weights[n] {
                let r = reference.lookup[n].get(gram).copied().unwrap_or(0.0);
                val += h.min(r) * r;
            }
            if self.norm[n] != 0.0 && reference.norm[n] != 0.0 {
                val /= self.norm[n] * reference.norm[n];
            }
            val * penalty
        })
    }
}

/// Per-sample CIDEr-D scores. `refs[i]` are the tokenised references of sample i.
/// Panics if the lengths differ or a sample has no reference.
pub fn cider_d_per_sample(refs: &[Vec<Vec<String>>], hyps: &[Vec<String>]) -> Vec<f64> {
    assert_eq!(
        refs.len(),
        hyps.len(),
        "CIDEr: one reference set per hypothesis"
    );
    let ref_counts: Vec<Vec<NgramCounts>> = refs
        .iter()
        .map(|rs| rs.iter().map(|r| NgramCounts::new(r)).collect())
        .collect();
    let mut df: HashMap<&[String], f64> = HashMap::new();
    for sample in &ref_counts {
        let mut seen: std::collections::HashSet<&[String]> = std::collections::HashSet::new();
        for counts in sample {
            for &(gram, _) in &counts.grams {
                if seen.insert(gram) {
                    *df.entry(gram).or_insert(0.0) += 1.0;
                }
            }
        }
    }
    let log_n = (refs.len() as f64).ln();
    hyps.iter()
        .zip(&ref_counts)
        .map(|(hyp, sample_refs)| {
            assert!(
                !sample_refs.is_empty(),
                "CIDEr: a sample needs at least one reference"
            );
            let h = TfIdf::new(&NgramCounts::new(hyp), &df, log_n);
            let mut score = [0.0f64; MAX_N];
            for r in sample_refs {
                let sim = h.similarity(&TfIdf::new(r, &df, log_n));
                for n in 0..MAX_N {
                    score[n] += sim[n];
                }
            }
            let mut avg = numpy_sum(&score) / MAX_N as f64;
            avg /= sample_refs.len() as f64;
            avg * 10.0
        })
        .collect()
}

/// Corpus CIDEr-D: the mean of the per-sample scores (0 for an empty corpus).
pub fn cider_d(refs: &[Vec<Vec<String>>], hyps: &[Vec<String>]) -> f64 {
    let scores = cider_d_per_sample(refs, hyps);
    if scores.is_empty() {
        return 0.0;
    }
    numpy_sum(&scores) / scores.len() as f64
}
