//! Corpus BLEU-1..4 exactly as coco-caption's `BleuScorer` with option `'closest'` (SPEC §8.2).
//!
//! Clipped n-gram matches and hypothesis n-gram counts are summed over the whole corpus
//! first; BLEU-n is the geometric mean of the smoothed precisions times the brevity
//! penalty. The smoothing constants and the form of the brevity-penalty test are copied
//! from the original because they change the last digits: the ratio is
//! `(c + 1e-15) / (r + 1e-9)`, so a corpus whose hypothesis length equals the reference
//! length still gets a penalty of `exp(1 − 1/ratio)` ≈ `1 − 1e-9/c`.

use std::collections::HashMap;

/// Highest n-gram order.
pub const MAX_N: usize = 4;
/// Added to the match counts, "so that if guess is 0 still return 0" (coco-caption).
const TINY: f64 = 1e-15;
/// Added to the guess counts and the reference length against division by zero.
const SMALL: f64 = 1e-9;

/// Sufficient statistics of one sample (coco-caption's `cook_test` result).
#[derive(Debug, Clone, PartialEq)]
struct SampleStats {
    hyp_len: usize,
    /// The reference length closest to the hypothesis length (shorter one on ties).
    ref_len: usize,
    guess: [usize; MAX_N],
    correct: [usize; MAX_N],
}

/// Corpus BLEU-1..4. `refs[i]` are the tokenised references of sample i, `hyps[i]` its
/// tokenised hypothesis. Panics if the lengths differ or a sample has no reference.
pub fn corpus_bleu(refs: &[Vec<Vec<String>>], hyps: &[Vec<String>]) -> [f64; MAX_N] {
    assert_eq!(
        refs.len(),
        hyps.len(),
        "BLEU: one reference set per hypothesis"
    );
    let mut hyp_len = 0usize;
    let mut ref_len = 0usize;
    let mut guess = [0usize; MAX_N];
    let mut correct = [0usize; MAX_N];
    for (r, h) in refs.iter().zip(hyps) {
        let s = sample_stats(r, h);
        hyp_len += s.hyp_len;
        ref_len += s.ref_len;
        for k in 0..MAX_N {
            guess[k] += s.guess[k];
            correct[k] += s.correct[k];
        }
    }
    let mut bleus = [0.0; MAX_N];
    let mut product = 1.0f64;
    for k in 0..MAX_N {
        product *= (correct[k] as f64 + TINY) / (guess[k] as f64 + SMALL);
        bleus[k] = product.powf(1.0 / (k as f64 + 1.0));
    }
    let ratio = (hyp_len as f64 + TINY) / (ref_len as f64 + SMALL);
    if ratio < 1.0 {
        let penalty = (1.0 - 1.0 / ratio).exp();
        for b in &mut bleus {
            *b *= penalty;
        }
    }
    bleus
}

fn sample_stats(refs: &[Vec<String>], hyp: &[String]) -> SampleStats {
    assert!(
        !refs.is_empty(),
        "BLEU: a sample needs at least one reference"
    );
    let mut max_ref_counts: HashMap<&[String], usize> = HashMap::new();
    for r in refs {
        for (gram, count) in ngram_counts(r) {
            let m = max_ref_counts.entry(gram).or_insert(0);
            *m = (*m).max(count);
        }
    }
    let hyp_len = hyp.len();
    let ref_len = refs
        .iter()
        .map(|r| r.len())
        .min_by_key(|&l| (l.abs_diff(hyp_len), l))
        .expect("non-empty refs");
    let mut guess = [0usize; MAX_N];
    for (k, g) in guess.iter_mut().enumerate() {
        *g = (hyp_len + 1).saturating_sub(k + 1);
    }
    let mut correct = [0usize; MAX_N];
    for (gram, count) in ngram_counts(hyp) {
        correct[gram.len() - 1] += count.min(max_ref_counts.get(gram).copied().unwrap_or(0));
    }
    SampleStats {
        hyp_len,
        ref_len,
        guess,
        correct,
    }
}

/// Counts of all 1..4-grams of a token sequence.
fn ngram_counts(tokens: &[String]) -> HashMap<&[String], usize> {
    let mut counts = HashMap::new();
    for n in 1..=MAX_N {
        for gram in tokens.windows(n) {
            *counts.entry(gram).or_insert(0) += 1;
        }
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;

    fn toks(s: &str) -> Vec<String> {
        s.split_whitespace().map(str::to_string).collect()
    }

    #[test]
    fn closest_reference_length_prefers_shorter_on_ties() {
        let refs = [toks("a b"), toks("a b c d")];
        let s = sample_stats(&refs, &toks("a b c"));
        assert_eq!(s.ref_len, 2);
        assert_eq!(s.guess, [3, 2, 1, 0]);
        assert_eq!(s.correct, [3, 2, 1, 0]);
    }
}
