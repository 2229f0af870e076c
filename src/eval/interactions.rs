//! Interaction (edge) metrics of SPEC §8.1: accuracy, mAP and macro recall over all
//! readout edges.
//!
//! * **Acc**: fraction of edges whose argmax logit is the label.
//! * **mAP**: per class, sklearn's `average_precision_score` on the softmax scores
//!   (Σ_k (R_k − R_{k−1})·P_k over distinct thresholds, no interpolation); a class without
//!   positives scores 0; the sum is **always divided by the number of classes** (13 in the
//!   reference), as the original code does, so a domain with few classes present is bounded
//!   by (#present / 13).
//! * **Recall**: sklearn's `recall_score(average='macro')` on argmax labels: the mean over the
//!   union of labels occurring in targets or predictions of TP / (TP + FN), 0 for a label
//!   that is only predicted.
//!
//! Softmax is taken in f64 from the f32 logits (the original used torch f32); only ties
//! between scores matter for AP, and identical logit rows tie in either precision.

use serde::Serialize;

use super::numpy_sum;

/// Edge-classification scores.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct InteractionScores {
    /// Fraction of edges whose argmax logit is the label.
    pub acc: f64,
    /// Σ per-class AP / num_classes.
    pub map: f64,
    /// sklearn macro recall over labels in targets ∪ predictions.
    pub recall: f64,
}

/// Index of the first maximum (torch/numpy `argmax` tie rule); NaNs are passed over
/// (validated input has none).
pub fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate() {
        if v > row[best] || row[best].is_nan() && !v.is_nan() {
            best = i;
        }
    }
    best
}

/// Row softmax in f64 (max-subtracted).
pub fn softmax(row: &[f32]) -> Vec<f64> {
    let max = row
        .iter()
        .map(|&v| v as f64)
        .fold(f64::NEG_INFINITY, f64::max);
    let exps: Vec<f64> = row.iter().map(|&v| (v as f64 - max).exp()).collect();
    let sum = numpy_sum(&exps);
    exps.iter().map(|e| e / sum).collect()
}

/// sklearn `average_precision_score` of one binary problem; 0 when there is no positive.
pub fn average_precision(positive: &[bool], scores: &[f64]) -> f64 {
    assert_eq!(positive.len(), scores.len(), "AP: one score per sample");
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    // Cumulative true/false positives at the last index of each distinct score.
    let mut tps = Vec::new();
    let mut fps = Vec::new();
    let (mut tp, mut fp) = (0usize, 0usize);
    for (k, &i) in order.iter().enumerate() {
        if positive[i] {
            tp += 1;
        } else {
            fp += 1;
        }
        let last_of_group = order.get(k + 1).is_none_or(|&j| scores[j] != scores[i]);
        if last_of_group {
            tps.push(tp as f64);
            fps.push(fp as f64);
        }
    }
    let total_pos = tp as f64;
    if total_pos == 0.0 {
        return 0.0;
    }
    // sklearn's form: reversed curve with (P=1, R=0) appended, -Σ diff(R)·P[:-1].
    let m = tps.len();
    let precision: Vec<f64> = (0..m).rev().map(|k| tps[k] / (tps[k] + fps[k])).collect();
    let mut recall: Vec<f64> = (0..m).rev().map(|k| tps[k] / total_pos).collect();
    recall.push(0.0);
    let terms: Vec<f64> = (0..m)
        .map(|k| (recall[k + 1] - recall[k]) * precision[k])
        .collect();
    (-numpy_sum(&terms)).max(0.0)
}

/// Acc, mAP (divided by `num_classes`) and macro recall over all edges (0 for no edges).
/// Panics if `labels` and `logits` differ in length, a row is not `num_classes` long, or a
/// label is out of range: callers validate user input first.
pub fn interaction_scores(
    labels: &[usize],
    logits: &[Vec<f32>],
    num_classes: usize,
) -> InteractionScores {
    assert_eq!(
        labels.len(),
        logits.len(),
        "interaction metrics: one logit row per label"
    );
    for (i, (&l, row)) in labels.iter().zip(logits).enumerate() {
        assert_eq!(
            row.len(),
            num_classes,
            "interaction metrics: edge {i} has {} logits",
            row.len()
        );
        assert!(
            l < num_classes,
            "interaction metrics: edge {i} has label {l} >= {num_classes}"
        );
    }
    if labels.is_empty() {
        return InteractionScores {
            acc: 0.0,
            map: 0.0,
            recall: 0.0,
        };
    }
    let predictions: Vec<usize> = logits.iter().map(|r| argmax(r)).collect();
    let correct = labels
        .iter()
        .zip(&predictions)
        .filter(|(l, p)| l == p)
        .count();
    let acc = correct as f64 / labels.len() as f64;

    let probs: Vec<Vec<f64>> = logits.iter().map(|r| softmax(r)).collect();
    let mut ap_sum = 0.0;
    for c in 0..num_classes {
        let positive: Vec<bool> = labels.iter().map(|&l| l == c).collect();
        let scores: Vec<f64> = probs.iter().map(|p| p[c]).collect();
        ap_sum += average_precision(&positive, &scores);
    }
    let map = ap_sum / num_classes as f64;

    InteractionScores {
        acc,
        map,
        recall: macro_recall(labels, &predictions, num_classes),
    }
}

/// sklearn `recall_score(average='macro')` over the labels present in either list.
pub fn macro_recall(targets: &[usize], predictions: &[usize], num_classes: usize) -> f64 {
    let mut present = vec![false; num_classes];
    let mut true_count = vec![0usize; num_classes];
    let mut hit = vec![0usize; num_classes];
    for (&t, &p) in targets.iter().zip(predictions) {
        present[t] = true;
        present[p] = true;
        true_count[t] += 1;
        if t == p {
            hit[t] += 1;
        }
    }
    let recalls: Vec<f64> = (0..num_classes)
        .filter(|&c| present[c])
        .map(|c| {
            if true_count[c] == 0 {
                0.0
            } else {
                hit[c] as f64 / true_count[c] as f64
            }
        })
        .collect();
    if recalls.is_empty() {
        return 0.0;
    }
    numpy_sum(&recalls) / recalls.len() as f64
}
