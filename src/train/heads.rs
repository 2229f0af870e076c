//! The single-task stages (SPEC §4.8, §5.5): caption and graph heads trained on features of
//! the frozen extractor, cached once per dataset.

use candle_core::Tensor;
use candle_nn::VarMap;
use rand::seq::index::sample;
use rand::SeedableRng;

use crate::model::init::{install_kernels, Sigmas};
use crate::model::mtl::MtlModel;
use crate::train::dataset::TrainFrame;
use crate::train::losses::{bce_softmax, caption_ce, multilabel_soft_margin};
use crate::train::optim::{adam, Opt};
use crate::train::runner::StageHooks;
use crate::train::schedule::{caption_lr, CbsSchedule};
use crate::train::step::{caption_logits, frame_features, graph_logits, trainable_vars};

/// BatchNorm mode of the frozen extractor when caching features (SPEC §9.9).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
pub enum FeatureBn {
    /// As the authors' extraction notebooks: batch statistics of each frame's crops.
    Train,
    /// Running statistics, as the MTL model uses them at test time.
    Eval,
}

/// Features of every frame, computed once and detached (the extractor is frozen).
pub fn cache_features(model: &MtlModel, frames: &[TrainFrame], bn: FeatureBn) -> anyhow::Result<Vec<Tensor>> {
    frames.iter().map(|f| Ok(frame_features(model, f, bn == FeatureBn::Train)?.detach())).collect()
}

/// Learning-rate policy of the caption stage.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum CaptionLr {
    /// The reference LambdaLR (warm-up never finished, SPEC §9.23).
    Reference,
    /// A constant rate (our choice for short runs).
    Constant(f64),
}

pub struct CaptionStage<'a> {
    pub model: &'a MtlModel,
    pub varmap: &'a VarMap,
    pub frames: &'a [TrainFrame],
    pub feats: &'a [Tensor],
    pub label_smoothing: f64,
    pub lr: CaptionLr,
    pub cbs: Option<CbsSchedule>,
    sched_count: usize,
}

impl<'a> CaptionStage<'a> {
    pub fn new(model: &'a MtlModel, varmap: &'a VarMap, frames: &'a [TrainFrame], feats: &'a [Tensor], lr: CaptionLr) -> Self {
        Self { model, varmap, frames, feats, label_smoothing: 0.0, lr, cbs: Some(CbsSchedule::CAPTION), sched_count: 0 }
    }

    /// Adam(β 0.9/0.98, ε 1e-8) over the caption head, created once (SPEC §4.8).
    pub fn optimizer(&self) -> anyhow::Result<Opt> {
        let lr = match self.lr {
            CaptionLr::Reference => caption_lr(0),
            CaptionLr::Constant(v) => v,
        };
        Ok(Opt::Adam(adam(trainable_vars(self.varmap, &["caption."]), lr, 0.9, 0.98, 1e-8)?))
    }

    fn update_lr(&self, opt: &mut Option<Opt>) {
        if let (CaptionLr::Reference, Some(o)) = (self.lr, opt.as_mut()) {
            o.set_lr(caption_lr(self.sched_count));
        }
    }
}

impl StageHooks for CaptionStage<'_> {
    fn items(&self) -> usize {
        self.frames.len()
    }

    fn epoch_start(&mut self, epoch: usize, opt: &mut Option<Opt>) -> anyhow::Result<()> {
        if let Some(s) = self.cbs {
            install_kernels(self.varmap, Sigmas { caption: Some(s.sigma(epoch)), ..Default::default() })?;
        }
        // The reference steps its scheduler once at every epoch start as well.
        if epoch > 0 {
            self.sched_count += 1;
        }
        self.update_lr(opt);
        Ok(())
    }

    fn batch_loss(&mut self, items: &[usize], _epoch: usize) -> anyhow::Result<Tensor> {
        let frames: Vec<&TrainFrame> = items.iter().map(|&i| &self.frames[i]).collect();
        let feats: Vec<Tensor> = items.iter().map(|&i| self.feats[i].clone()).collect();
        let (logits, tokens) = caption_logits(self.model, &feats, &frames, true)?;
        Ok(caption_ce(&logits, &tokens, self.model.config.pad_idx(), self.label_smoothing)?)
    }

    fn after_step(&mut self, opt: &mut Option<Opt>) {
        self.sched_count += 1;
        self.update_lr(opt);
    }
}

/// Which graph stage (SPEC §5.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GraphPhase {
    /// D1: source domain only.
    Source,
    /// D2: target frames, plus `replay` random source frames per epoch distilled from the
    /// frozen D1 model (MLSM + 0.5·BCE of the softmaxes).
    Target { replay: usize },
    /// D2F: `per_domain` random frames from each domain per epoch.
    Mixed { per_domain: usize },
}

pub struct GraphStage<'a> {
    pub model: &'a MtlModel,
    pub varmap: &'a VarMap,
    /// Primary frames (source for D1, target for D2/D2F) and their cached features.
    pub frames: &'a [TrainFrame],
    pub feats: &'a [Tensor],
    /// Source frames and features for D2 replay and D2F.
    pub other: Option<(&'a [TrainFrame], &'a [Tensor])>,
    /// The frozen D1 model (D2 distillation); runs in train mode as the reference.
    pub teacher: Option<&'a MtlModel>,
    pub phase: GraphPhase,
    pub lr: f64,
    pub seed: u64,
    /// This epoch's item → (from `other`?, index) mapping.
    mapping: Vec<(bool, usize)>,
}

impl<'a> GraphStage<'a> {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        model: &'a MtlModel,
        varmap: &'a VarMap,
        frames: &'a [TrainFrame],
        feats: &'a [Tensor],
        other: Option<(&'a [TrainFrame], &'a [Tensor])>,
        teacher: Option<&'a MtlModel>,
        phase: GraphPhase,
        lr: f64,
        seed: u64,
    ) -> Self {
        let mut s = Self { model, varmap, frames, feats, other, teacher, phase, lr, seed, mapping: vec![] };
        s.remap(0);
        s
    }

    fn remap(&mut self, epoch: usize) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ 0x6a09_e667 ^ epoch as u64);
        let other_len = self.other.map(|o| o.0.len()).unwrap_or(0);
        let mut pick = |n: usize, k: usize| -> Vec<usize> { sample(&mut rng, n, k.min(n)).into_vec() };
        self.mapping = match self.phase {
            GraphPhase::Source => (0..self.frames.len()).map(|i| (false, i)).collect(),
            GraphPhase::Target { replay } => {
                let mut m: Vec<(bool, usize)> = (0..self.frames.len()).map(|i| (false, i)).collect();
                m.extend(pick(other_len, replay).into_iter().map(|i| (true, i)));
                m
            }
            GraphPhase::Mixed { per_domain } => {
                let mut m: Vec<(bool, usize)> = pick(self.frames.len(), per_domain).into_iter().map(|i| (false, i)).collect();
                m.extend(pick(other_len, per_domain).into_iter().map(|i| (true, i)));
                m
            }
        };
    }
}

impl StageHooks for GraphStage<'_> {
    fn items(&self) -> usize {
        self.mapping.len()
    }

    fn epoch_start(&mut self, epoch: usize, opt: &mut Option<Opt>) -> anyhow::Result<()> {
        // σ reset at every stage (epoch counter restarts), ×0.985 every 4 epochs.
        install_kernels(self.varmap, Sigmas { graph: Some(CbsSchedule::GRAPH.sigma(epoch)), ..Default::default() })?;
        self.remap(epoch);
        // Adam re-created every epoch (SPEC §9.22).
        *opt = Some(Opt::Adam(adam(trainable_vars(self.varmap, &["scene_graph."]), self.lr, 0.9, 0.999, 1e-8)?));
        Ok(())
    }

    fn batch_loss(&mut self, items: &[usize], _epoch: usize) -> anyhow::Result<Tensor> {
        let mut losses = vec![];
        let mut edges = 0usize;
        for &it in items {
            let (from_other, i) = self.mapping[it];
            let (frames, feats) = if from_other { self.other.expect("other domain") } else { (self.frames, self.feats) };
            let f = &frames[i];
            let logits = graph_logits(self.model, &feats[i], f, true)?;
            let e = f.edge_labels.len();
            let mut l = multilabel_soft_margin(&logits, &f.edge_labels)?;
            if let (true, GraphPhase::Target { .. }, Some(t)) = (from_other, self.phase, self.teacher) {
                let tl = graph_logits(t, &feats[i], f, true)?.detach();
                l = (l + (bce_softmax(&logits, &tl)? * 0.5)?)?;
            }
            losses.push((l * e as f64)?);
            edges += e;
        }
        Ok((Tensor::stack(&losses, 0)?.sum_all()? / edges.max(1) as f64)?)
    }
}
