//! ROUGE-L as coco-caption's `Rouge` computes it (SPEC §8.2): LCS precision and recall
//! against each reference, the maximum of each over the references (taken separately),
//! then the F-measure with β = 1.2; the corpus score is the mean over samples.
//!
//! coco-caption splits the joined sentence with `split(" ")`, so an empty sentence is one
//! empty token: an empty hypothesis scores 0 against a non-empty reference but 1 against
//! an empty one. That is reproduced.

use super::numpy_sum;

/// Weight of recall against precision ("updated based on discussion with Hovey").
pub const BETA: f64 = 1.2;

/// Length of the longest common subsequence of two token sequences.
pub fn lcs_len<T: PartialEq>(a: &[T], b: &[T]) -> usize {
    let (long, short) = if a.len() >= b.len() { (a, b) } else { (b, a) };
    let mut row = vec![0usize; short.len() + 1];
    for x in long {
        let mut diag = 0; // row[j-1] of the previous line
        for (j, y) in short.iter().enumerate() {
            let up = row[j + 1];
            row[j + 1] = if x == y { diag + 1 } else { up.max(row[j]) };
            diag = up;
        }
    }
    row[short.len()]
}

/// ROUGE-L of one hypothesis against its references. Panics on an empty reference list.
pub fn rouge_l_sample(refs: &[Vec<String>], hyp: &[String]) -> f64 {
    assert!(
        !refs.is_empty(),
        "ROUGE-L: a sample needs at least one reference"
    );
    let empty = [String::new()];
    let as_split = |t: &[String]| -> Vec<String> {
        if t.is_empty() {
            empty.to_vec()
        } else {
            t.to_vec()
        }
    };
    let hyp = as_split(hyp);
    let mut prec_max = f64::NEG_INFINITY;
    let mut rec_max = f64::NEG_INFINITY;
    for r in refs {
        let r = as_split(r);
        let lcs = lcs_len(&r, &hyp) as f64;
        prec_max = prec_max.max(lcs / hyp.len() as f64);
        rec_max = rec_max.max(lcs / r.len() as f64);
    }
    if prec_max != 0.0 && rec_max != 0.0 {
        let b2 = BETA * BETA;
        ((1.0 + b2) * prec_max * rec_max) / (rec_max + b2 * prec_max)
    } else {
        0.0
    }
}

/// Corpus ROUGE-L: mean over samples (0 for an empty corpus). Panics if the lengths differ.
pub fn rouge_l(refs: &[Vec<Vec<String>>], hyps: &[Vec<String>]) -> f64 {
    assert_eq!(
        refs.len(),
        hyps.len(),
        "ROUGE-L: one reference set per hypothesis"
    );
    if hyps.is_empty() {
        return 0.0;
    }
    let scores: Vec<f64> = refs
        .iter()
        .zip(hyps)
        .map(|(r, h)| rouge_l_sample(r, h))
        .collect();
    numpy_sum(&scores) / scores.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lcs_examples() {
        let a: Vec<char> = "abcbdab".chars().collect();
        let b: Vec<char> = "bdcaba".chars().collect();
        assert_eq!(lcs_len(&a, &b), 4);
        assert_eq!(lcs_len(&b, &a), 4);
        assert_eq!(lcs_len::<char>(&[], &b), 0);
    }

    #[test]
    fn empty_sentences_follow_coco_split() {
        let t = |s: &str| s.split_whitespace().map(str::to_string).collect::<Vec<_>>();
        assert_eq!(rouge_l_sample(&[t("a b")], &t("")), 0.0);
        assert_eq!(rouge_l_sample(&[t("")], &t("")), 1.0);
        // Max precision and max recall are taken over different references.
        let f = rouge_l_sample(&[t("a b c d"), t("a x")], &t("a b"));
        let (p, r) = (1.0, 0.5); // P from either ref, R = 1/2 from "a x"
        assert!((f - (1.0 + 1.44) * p * r / (r + 1.44 * p)).abs() < 1e-15);
    }
}
