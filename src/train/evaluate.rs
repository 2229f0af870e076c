//! Running a model over prepared frames and scoring it with the paper's metrics (SPEC §8):
//! used for per-epoch validation and by `surgscene eval`.

use serde::Serialize;

use crate::eval::{caption_scores, interaction_scores};
use crate::model::caption::tokens_to_caption;
use crate::model::mtl::MtlModel;
use crate::train::dataset::TrainFrame;
use crate::train::step::{caption_inputs, frame_features, graph_logits};

/// One frame's prediction beside its ground truth (`surgscene eval --per-frame`).
#[derive(Debug, Clone, Serialize)]
pub struct FramePrediction {
    pub id: String,
    pub caption: String,
    pub reference: String,
    pub edge_labels: Vec<usize>,
    pub edge_predictions: Vec<usize>,
    pub edge_logits: Vec<Vec<f32>>,
}

/// The metrics printed by `surgscene eval` and logged per epoch.
#[derive(Debug, Clone, Serialize, serde::Deserialize, Default)]
pub struct EvalScores {
    pub bleu1: f64,
    pub bleu2: f64,
    pub bleu3: f64,
    pub bleu4: f64,
    pub cider: f64,
    pub rouge_l: f64,
    pub acc: f64,
    pub map: f64,
    pub recall: f64,
    pub frames: usize,
    pub edges: usize,
}

/// Predict every frame in eval mode (beam search for captions).
pub fn predict(model: &MtlModel, frames: &[TrainFrame]) -> anyhow::Result<Vec<FramePrediction>> {
    let mut out = Vec::with_capacity(frames.len());
    let cfg = &model.config;
    for f in frames {
        let feats = frame_features(model, f, false)?;
        let (x, n) = caption_inputs(std::slice::from_ref(&feats), cfg.caption.regions)?;
        let (enc, mask) = model.caption.encode(&x, &n, false)?;
        let beams = model.caption.beam_search(&enc, &mask, cfg.caption.beam_size, cfg.caption.max_steps, cfg.bos_idx(), cfg.eos_idx())?;
        let tokens = beams.into_iter().next().map(|b| b.0).unwrap_or_default();
        let caption = tokens_to_caption(&tokens, &cfg.vocab, cfg.eos_idx());
        let logits = graph_logits(model, &feats, f, false)?.to_vec2::<f32>()?;
        let preds = logits.iter().map(|l| crate::model::mtl::argmax(l).0).collect();
        out.push(FramePrediction {
            id: f.id.clone(),
            caption,
            reference: f.caption.clone(),
            edge_labels: f.edge_labels.clone(),
            edge_predictions: preds,
            edge_logits: logits,
        });
    }
    Ok(out)
}

/// Score predictions: BLEU-1..4, CIDEr-D, ROUGE-L over captions; Acc, mAP, Recall over edges.
pub fn score(preds: &[FramePrediction], num_classes: usize) -> EvalScores {
    let refs: Vec<Vec<String>> = preds.iter().map(|p| vec![p.reference.clone()]).collect();
    let hyps: Vec<String> = preds.iter().map(|p| p.caption.clone()).collect();
    let c = caption_scores(&refs, &hyps);
    let labels: Vec<usize> = preds.iter().flat_map(|p| p.edge_labels.iter().copied()).collect();
    let logits: Vec<Vec<f32>> = preds.iter().flat_map(|p| p.edge_logits.iter().cloned()).collect();
    let i = interaction_scores(&labels, &logits, num_classes);
    EvalScores {
        bleu1: c.bleu[0],
        bleu2: c.bleu[1],
        bleu3: c.bleu[2],
        bleu4: c.bleu[3],
        cider: c.cider,
        rouge_l: c.rouge_l,
        acc: i.acc,
        map: i.map,
        recall: i.recall,
        frames: preds.len(),
        edges: labels.len(),
    }
}

/// Majority-class / most-frequent-caption baselines on `eval` given the training frames:
/// what a model that learnt nothing from pixels would score.
pub fn baseline(train: &[TrainFrame], eval: &[TrainFrame], num_classes: usize) -> EvalScores {
    let mut counts = vec![0usize; num_classes];
    for f in train {
        for &l in &f.edge_labels {
            counts[l] += 1;
        }
    }
    let majority = crate::model::mtl::argmax(&counts.iter().map(|&c| c as f32).collect::<Vec<_>>()).0;
    let mut caps: std::collections::HashMap<&str, usize> = Default::default();
    for f in train {
        *caps.entry(f.caption.as_str()).or_default() += 1;
    }
    let best_caption = caps.into_iter().max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(a.0))).map(|c| c.0.to_string()).unwrap_or_default();
    let preds: Vec<FramePrediction> = eval
        .iter()
        .map(|f| {
            let onehot: Vec<f32> = (0..num_classes).map(|c| if c == majority { 1.0 } else { 0.0 }).collect();
            FramePrediction {
                id: f.id.clone(),
                caption: best_caption.clone(),
                reference: f.caption.clone(),
                edge_labels: f.edge_labels.clone(),
                edge_predictions: vec![majority; f.edge_labels.len()],
                edge_logits: vec![onehot; f.edge_labels.len()],
            }
        })
        .collect();
    score(&preds, num_classes)
}
