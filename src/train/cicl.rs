//! Class-incremental contrastive learning of the extractor (SPEC §3): SupCon on the boxes'
//! features through a projection head, period by period (classes 0–8, then the novel 9–10),
//! with an exemplar memory, distillation from the previous period's model and class-
//! balanced fine-tuning. The same code trains the crop variant (views of each crop) and the
//! frame variant (views of the whole frame, features by RoIAlign).

use std::collections::HashSet;

use candle_core::{Device, Tensor};
use candle_nn::{Linear, Module, VarBuilder, VarMap};
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};

use crate::model::extractor::Extractor;
use crate::model::init::{install_kernels, Sigmas};
use crate::model::mtl::MtlModel;
use crate::model::seeded_init::SeededVarMap;
use crate::train::augment::view;
use crate::train::dataset::TrainFrame;
use crate::train::losses::{incremental_distillation, supcon};
use crate::train::optim::{Opt, Sgd};
use crate::train::runner::StageHooks;
use crate::train::schedule::{cicl_lr, CbsSchedule};
use crate::train::step::trainable_vars;

pub const TAU: f64 = 0.07;
/// Exemplars kept per class of a period (SPEC §3.4).
pub const MEMORY_PER_CLASS: usize = 50;

/// The SupCon projection head: Linear(F, F) → ReLU → Linear(F, 128), L2-normalised.
pub struct SupConHead {
    l0: Linear,
    l2: Linear,
}

impl SupConHead {
    pub fn new(f: usize, out: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let lin = |din: usize, dout: usize, vb: VarBuilder| -> candle_core::Result<Linear> {
            let b = 1.0 / (din as f64).sqrt();
            let init = candle_nn::init::Init::Uniform { lo: -b, up: b };
            Ok(Linear::new(vb.get_with_hints((dout, din), "weight", init)?, Some(vb.get_with_hints(dout, "bias", init)?)))
        };
        Ok(Self { l0: lin(f, f, vb.pp("0"))?, l2: lin(f, out, vb.pp("2"))? })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let z = self.l2.forward(&self.l0.forward(x)?.relu()?)?;
        let n = z.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
        z.broadcast_div(&n)
    }
}

/// A box of the training set: (frame index, box index).
pub type BoxRef = (usize, usize);

/// Deep copy of every variable (the "old model" of a period).
pub fn clone_varmap(varmap: &VarMap) -> candle_core::Result<VarMap> {
    let out = VarMap::new();
    {
        let src = varmap.data().lock().expect("varmap lock");
        let mut dst = out.data().lock().expect("varmap lock");
        for (k, v) in src.iter() {
            dst.insert(k.clone(), candle_core::Var::from_tensor(&v.as_tensor().copy()?)?);
        }
    }
    Ok(out)
}

/// Extractor + head built over a varmap (existing variables are reused).
pub fn extractor_and_head(model_cfg: &crate::model::config::ModelConfig, varmap: &VarMap, seed: u64, device: &Device) -> candle_core::Result<(Extractor, SupConHead)> {
    let vb = SeededVarMap::new(varmap.clone(), seed).into_varbuilder(device);
    let e = Extractor::new(model_cfg.variant, &model_cfg.extractor, vb.pp("feature_extractor"))?;
    let h = SupConHead::new(model_cfg.feature_dim(), 128, vb.pp("supcon_head"))?;
    Ok((e, h))
}

pub struct CiclStage<'a> {
    pub model: &'a MtlModel,
    pub head: &'a SupConHead,
    pub varmap: &'a VarMap,
    pub frames: &'a [TrainFrame],
    /// The boxes this stage trains on (re-drawn per epoch for the balanced fine-tuning).
    pub boxes: Vec<BoxRef>,
    /// Novel boxes to draw `balanced_novel` of per epoch (balanced fine-tuning), plus the
    /// fixed memory.
    pub balanced: Option<(Vec<BoxRef>, Vec<BoxRef>, usize)>,
    pub old: Option<(&'a Extractor, &'a SupConHead)>,
    pub base_lr: f64,
    /// Epochs of earlier periods: σ is cumulative across periods (SPEC §2.2).
    pub sigma_offset: usize,
    /// Rebuild the extractor kernels each epoch (base training yes, fine-tuning no).
    pub update_kernels: bool,
    pub seed: u64,
    /// Items (frames) of this epoch and, per frame, the boxes that enter the loss.
    items: Vec<(usize, Vec<usize>)>,
}

impl<'a> CiclStage<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: &'a MtlModel,
        head: &'a SupConHead,
        varmap: &'a VarMap,
        frames: &'a [TrainFrame],
        boxes: Vec<BoxRef>,
        balanced: Option<(Vec<BoxRef>, Vec<BoxRef>, usize)>,
        old: Option<(&'a Extractor, &'a SupConHead)>,
        base_lr: f64,
        sigma_offset: usize,
        update_kernels: bool,
        seed: u64,
    ) -> Self {
        let mut s = Self { model, head, varmap, frames, boxes, balanced, old, base_lr, sigma_offset, update_kernels, seed, items: vec![] };
        s.regroup(0);
        s
    }

    fn regroup(&mut self, epoch: usize) {
        if let Some((memory, novel, k)) = &self.balanced {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ 0xbb67_ae85 ^ epoch as u64);
            let picked = sample(&mut rng, novel.len(), (*k).min(novel.len())).into_vec();
            self.boxes = memory.iter().copied().chain(picked.into_iter().map(|i| novel[i])).collect();
        }
        let mut per_frame: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for &(f, b) in &self.boxes {
            per_frame.entry(f).or_default().push(b);
        }
        self.items = per_frame.into_iter().collect();
    }

    /// Projections of both views of the given frames: (view1, view2, labels), and the same
    /// from the old model when distilling.
    fn project(&self, extractor: &Extractor, head: &SupConHead, items: &[usize], train: bool, seed: u64) -> anyhow::Result<(Tensor, Tensor, Vec<usize>)> {
        let mut v = [vec![], vec![]];
        let mut labels = vec![];
        for &it in items {
            let (fi, ref sel) = self.items[it];
            let f = &self.frames[fi];
            let x = f.input()?.to_device(&self.model.device)?;
            let per_crop = matches!(extractor, Extractor::Crop { .. });
            for (k, out) in v.iter_mut().enumerate() {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ ((fi as u64) << 8) ^ k as u64);
                let (xv, bv) = view(&x, &f.boxes, f.frame_wh.0, per_crop, &mut rng)?;
                let feats = extractor.features(&xv, &bv, f.frame_wh, train)?;
                let idx: Vec<u32> = sel.iter().map(|&b| b as u32).collect();
                out.push(feats.index_select(&Tensor::new(idx.as_slice(), feats.device())?, 0)?);
            }
            labels.extend(sel.iter().map(|&b| f.classes[b]));
        }
        let z1 = head.forward(&Tensor::cat(&v[0], 0)?)?;
        let z2 = head.forward(&Tensor::cat(&v[1], 0)?)?;
        Ok((z1, z2, labels))
    }
}

impl StageHooks for CiclStage<'_> {
    fn items(&self) -> usize {
        self.items.len()
    }

    fn epoch_start(&mut self, epoch: usize, opt: &mut Option<Opt>) -> anyhow::Result<()> {
        if self.update_kernels {
            let s = CbsSchedule::EXTRACTOR.sigma(epoch + self.sigma_offset);
            install_kernels(self.varmap, Sigmas { extractor: Some(s), ..Default::default() })?;
        }
        self.regroup(epoch);
        // SGD re-created every epoch (momentum reset, SPEC §9.22), lr ×0.8 every 3 epochs.
        let vars = trainable_vars(self.varmap, &["feature_extractor.", "supcon_head."]);
        *opt = Some(Opt::Sgd(Sgd::new(vars, cicl_lr(self.base_lr, epoch), 0.6, 1e-4)));
        Ok(())
    }

    fn batch_loss(&mut self, items: &[usize], epoch: usize) -> anyhow::Result<Tensor> {
        let items: Vec<usize> = items.iter().copied().filter(|&i| i < self.items.len()).collect();
        let seed = self.seed ^ (epoch as u64).wrapping_mul(0x3c6e_f372);
        let (z1, z2, labels) = self.project(&self.model.extractor, self.head, &items, true, seed)?;
        let all: Vec<usize> = labels.iter().chain(labels.iter()).copied().collect();
        let mut loss = supcon(&Tensor::cat(&[&z1, &z2], 0)?, &all, TAU)?;
        if let Some((old_e, old_h)) = self.old {
            // The old model runs in train mode, without gradients (SPEC §3.4).
            let (o1, o2, _) = self.project(old_e, old_h, &items, true, seed)?;
            loss = (loss + (incremental_distillation(&z1, &z2, &o1.detach(), &o2.detach(), &labels, TAU)? * 0.5)?)?;
        }
        Ok(loss)
    }
}

/// All boxes of the given classes.
pub fn boxes_of(frames: &[TrainFrame], classes: &HashSet<usize>) -> Vec<BoxRef> {
    let mut v = vec![];
    for (fi, f) in frames.iter().enumerate() {
        for (bi, c) in f.classes.iter().enumerate() {
            if classes.contains(c) {
                v.push((fi, bi));
            }
        }
    }
    v
}

/// The exemplar memory after a period: the first (#classes × 50) boxes of a random
/// permutation of the period's boxes (random, not class-balanced — as the reference).
pub fn memory(boxes: &[BoxRef], n_classes: usize, rng: &mut impl Rng) -> Vec<BoxRef> {
    let k = (n_classes * MEMORY_PER_CLASS).min(boxes.len());
    sample(rng, boxes.len(), k).into_iter().map(|i| boxes[i]).collect()
}
