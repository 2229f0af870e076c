//! Frames prepared for training: decoded once, preprocessed to the extractor's input (u8,
//! so a few thousand frames fit in memory), with caption tokens and per-edge labels.

use anyhow::Context;
use candle_core::{DType, Device, Tensor};
use rayon::prelude::*;

use crate::data::endovis::{Dataset, FrameRecord};
use crate::data::vocab::Vocab;
use crate::model::extractor::Extractor;
use crate::model::graph::readout_edges;

/// One training frame.
pub struct TrainFrame {
    /// Where it came from (`seq_<n>/<name>`).
    pub id: String,
    pub seq: u32,
    /// The extractor input as u8: crops `[N, 3, S, S]` or the resized frame `[1, 3, h, w]`.
    pub input_u8: Tensor,
    pub boxes: Vec<[i64; 4]>,
    pub classes: Vec<usize>,
    /// Label of every readout edge (instrument i → tissue t: i's interaction), in order.
    pub edge_labels: Vec<usize>,
    /// `<bos> … <eos>` tokens of the reference caption.
    pub tokens: Vec<u32>,
    pub caption: String,
    pub frame_wh: (u32, u32),
}

impl TrainFrame {
    /// The extractor input as f32 in [0, 1].
    pub fn input(&self) -> candle_core::Result<Tensor> {
        self.input_u8.to_dtype(DType::F32)? / 255.0
    }
}

/// Decode and preprocess every frame of a dataset (in parallel). Frames without a caption
/// or without an instrument are skipped (the MTL loader uses only captioned frames).
pub fn prepare(ds: &Dataset, extractor: &Extractor, vocab: &Vocab) -> anyhow::Result<Vec<TrainFrame>> {
    let frames: Vec<&FrameRecord> =
        ds.frames.iter().filter(|f| f.caption.is_some() && f.objects.iter().any(|o| !o.is_tissue())).collect();
    frames
        .par_iter()
        .map(|f| prepare_one(f, extractor, vocab))
        .collect::<anyhow::Result<Vec<_>>>()
}

fn prepare_one(f: &FrameRecord, extractor: &Extractor, vocab: &Vocab) -> anyhow::Result<TrainFrame> {
    let img = image::open(&f.image_path).with_context(|| format!("{}: cannot decode", f.image_path.display()))?.to_rgb8();
    let boxes: Vec<[i64; 4]> = f.objects.iter().map(|o| o.bbox).collect();
    let classes: Vec<usize> = f.objects.iter().map(|o| o.class).collect();
    let input = extractor.preprocess(&img, &boxes, &Device::Cpu)?;
    let input_u8 = (input * 255.0)?.round()?.to_dtype(DType::U8)?;
    let edge_labels = readout_edges(&classes).iter().map(|&(i, _)| f.objects[i].interaction).collect();
    let caption = f.caption.clone().unwrap_or_default();
    Ok(TrainFrame {
        id: format!("seq_{}/{}", f.seq, f.name),
        seq: f.seq,
        input_u8,
        boxes,
        classes,
        edge_labels,
        tokens: vocab.encode(&caption),
        caption,
        frame_wh: (f.width, f.height),
    })
}

/// Pad token lists to one `[B, L]` tensor with `<pad>`.
pub fn pad_tokens(lists: &[&[u32]], pad: u32, device: &Device) -> candle_core::Result<Tensor> {
    let l = lists.iter().map(|t| t.len()).max().unwrap_or(1);
    let mut v = Vec::with_capacity(lists.len() * l);
    for t in lists {
        v.extend_from_slice(t);
        v.extend(std::iter::repeat_n(pad, l - t.len()));
    }
    Tensor::from_vec(v, (lists.len(), l), device)
}
