//! Evaluation metrics of SPEC §8, reproducing the reference implementations the paper's
//! numbers come from: coco-caption (pycocoevalcap) for captions, scikit-learn for edges.
//!
//! Captions: BLEU-1..4, CIDEr-D and ROUGE-L on PTB-style tokens. **METEOR is absent**: it is
//! METEOR 1.5 in Java with WordNet synonyms, stemming and paraphrase tables, which cannot be
//! reproduced faithfully here; no METEOR field is reported rather than an approximate one.
//! The paper's single "BLEU" is BLEU-1 (`bleu[0]`), its "CIDEr" is CIDEr-D with df from the
//! evaluated references.

pub mod bleu;
pub mod cider;
pub mod interactions;
pub mod rouge;
pub mod tokenize;

use serde::ser::{Serialize, SerializeStruct, Serializer};

pub use interactions::{interaction_scores, InteractionScores};

/// Corpus caption scores, unrounded (the original rounds to 4 decimals only when printing).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CaptionScores {
    /// BLEU-1..4; `bleu[0]` is the paper's "BLEU".
    pub bleu: [f64; 4],
    /// CIDEr-D (×10 scale, as coco-caption).
    pub cider: f64,
    pub rouge_l: f64,
}

/// Serialises flat as `{"bleu1", "bleu2", "bleu3", "bleu4", "cider", "rouge_l"}`.
impl Serialize for CaptionScores {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut st = s.serialize_struct("CaptionScores", 6)?;
        st.serialize_field("bleu1", &self.bleu[0])?;
        st.serialize_field("bleu2", &self.bleu[1])?;
        st.serialize_field("bleu3", &self.bleu[2])?;
        st.serialize_field("bleu4", &self.bleu[3])?;
        st.serialize_field("cider", &self.cider)?;
        st.serialize_field("rouge_l", &self.rouge_l)?;
        st.end()
    }
}

/// Score raw caption strings: `refs[i]` are the references of sample i (at least one),
/// `hyps[i]` its generated caption. Both are tokenised here (`tokenize::tokenize`), as
/// coco-caption's `PTBTokenizer` does before scoring. The CIDEr document frequencies come
/// from exactly these references, so the scores depend on the whole set (a one-sample set
/// has CIDEr 0). An empty set scores 0 everywhere.
/// Panics if the lengths differ or a sample has no reference (a caller bug).
pub fn caption_scores(refs: &[Vec<String>], hyps: &[String]) -> CaptionScores {
    assert_eq!(
        refs.len(),
        hyps.len(),
        "caption metrics: one reference set per hypothesis"
    );
    let refs: Vec<Vec<Vec<String>>> = refs
        .iter()
        .map(|rs| rs.iter().map(|r| tokenize::tokenize(r)).collect())
        .collect();
    let hyps: Vec<Vec<String>> = hyps.iter().map(|h| tokenize::tokenize(h)).collect();
    CaptionScores {
        bleu: bleu::corpus_bleu(&refs, &hyps),
        cider: cider::cider_d(&refs, &hyps),
        rouge_l: rouge::rouge_l(&refs, &hyps),
    }
}

/// numpy's pairwise summation (`np.sum` / `np.mean` of a contiguous float64 array), so that
/// means agree with the Python references to the last bit rather than to ~1e-16.
pub(crate) fn numpy_sum(a: &[f64]) -> f64 {
    const BLOCK: usize = 128;
    let n = a.len();
    if n < 8 {
        a.iter().fold(0.0, |acc, &x| acc + x)
    } else if n <= BLOCK {
        let mut r = [0.0f64; 8];
        r.copy_from_slice(&a[..8]);
        let full = n - n % 8;
        let mut i = 8;
        while i < full {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &x in &a[full..] {
            res += x;
        }
        res
    } else {
        let mut half = n / 2;
        half -= half % 8;
        numpy_sum(&a[..half]) + numpy_sum(&a[half..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_sum_matches_naive_on_integers() {
        for n in [0usize, 1, 7, 8, 9, 17, 128, 129, 300] {
            let a: Vec<f64> = (0..n).map(|i| i as f64).collect();
            assert_eq!(
                numpy_sum(&a),
                (n * n.saturating_sub(1) / 2) as f64,
                "n = {n}"
            );
        }
    }

    #[test]
    fn serialises_flat_field_names() {
        let s = CaptionScores {
            bleu: [0.5, 0.25, 0.125, 0.0625],
            cider: 2.0,
            rouge_l: 0.75,
        };
        let v = serde_json::to_value(s).unwrap();
        assert_eq!(v["bleu1"], 0.5);
        assert_eq!(v["bleu4"], 0.0625);
        assert_eq!(v["cider"], 2.0);
        assert_eq!(v["rouge_l"], 0.75);
        assert_eq!(v.as_object().unwrap().len(), 6);
    }
}
