//! The differentiable forward passes used by every regime: features of a frame, teacher-
//! forced caption logits of a batch, edge logits of a frame. The very same modules as
//! inference (`model/`), with `train` switching dropout and batch-statistics BN.

use candle_core::{Result, Tensor, Var};
use candle_nn::VarMap;

use crate::model::graph::GraphInput;
use crate::model::mtl::MtlModel;
use crate::train::dataset::{pad_tokens, TrainFrame};

/// Per-box features `[N, F]` of one frame (crop variant: BN over the frame's crops, SPEC §9.40).
pub fn frame_features(model: &MtlModel, f: &TrainFrame, train: bool) -> Result<Tensor> {
    let input = f.input()?.to_device(&model.device)?;
    model.extractor.features(&input, &f.boxes, f.frame_wh, train)
}

/// Pad the first `regions` features of each frame to `[B, regions, F]`.
pub fn caption_inputs(feats: &[Tensor], regions: usize) -> Result<(Tensor, Vec<usize>)> {
    let mut rows = vec![];
    let mut n = vec![];
    for f in feats {
        let k = f.dim(0)?.min(regions);
        let x = f.narrow(0, 0, k)?;
        rows.push(if k < regions { x.pad_with_zeros(0, 0, regions - k)? } else { x });
        n.push(k);
    }
    Ok((Tensor::stack(&rows, 0)?, n))
}

/// Teacher-forced caption logits `[B, L, V]` and the padded tokens `[B, L]`.
pub fn caption_logits(model: &MtlModel, feats: &[Tensor], frames: &[&TrainFrame], train: bool) -> Result<(Tensor, Tensor)> {
    let (x, n) = caption_inputs(feats, model.config.caption.regions)?;
    let (enc, mask) = model.caption.encode(&x, &n, train)?;
    let lists: Vec<&[u32]> = frames.iter().map(|f| f.tokens.as_slice()).collect();
    let tokens = pad_tokens(&lists, model.config.pad_idx(), &model.device)?;
    Ok((model.caption.forward_teacher(&tokens, &enc, &mask, train)?, tokens))
}

/// Edge logits `[E, 13]` of one frame.
pub fn graph_logits(model: &MtlModel, feats: &Tensor, f: &TrainFrame, train: bool) -> Result<Tensor> {
    let idx: Vec<u32> = f.classes.iter().map(|&c| c as u32).collect();
    let words = model.word_vectors.index_select(&Tensor::new(idx.as_slice(), &model.device)?, 0)?;
    model.graph.forward_t(&GraphInput { visual: feats, words: &words, boxes: &f.boxes, classes: &f.classes, frame_wh: f.frame_wh }, train)
}

/// The variables an optimiser may change: those under the given module prefixes, minus the
/// fixed tensors (CBS kernels, BN running statistics, the frozen positional table, word
/// vectors), which are not trainable in the reference either.
pub fn trainable_vars(varmap: &VarMap, prefixes: &[&str]) -> Vec<Var> {
    let data = varmap.data().lock().expect("varmap lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    names
        .into_iter()
        .filter(|n| prefixes.iter().any(|p| n.starts_with(p)))
        .filter(|n| {
            !(n.contains(".kernel") || n.ends_with("running_mean") || n.ends_with("running_var") || n.ends_with("pos_emb.weight") || *n == "word_vectors")
        })
        .map(|n| data[n].clone())
        .collect()
}
