//! The MTL regimes (SPEC §7.2–§7.4, Alg. 1–2): task-aware assembly ("MTL"), its fine-tuning
//! (MTL-FT), vanilla joint training (MTL-V), distillation from the STL teachers (MTL-KD) and
//! KD followed by fine-tuning (MTL-KD-FT). The extractor is trainable in all of them and
//! its BN runs in batch mode over a frame's boxes.

use candle_core::Tensor;
use candle_nn::VarMap;

use crate::model::init::{install_kernels, Sigmas};
use crate::model::mtl::MtlModel;
use crate::train::dataset::TrainFrame;
use crate::train::losses::{caption_ce, kd_kl, kd_legacy, multilabel_soft_margin};
use crate::train::optim::{adam, Opt};
use crate::train::runner::StageHooks;
use crate::train::schedule::CbsSchedule;
use crate::train::step::{caption_logits, frame_features, graph_logits, trainable_vars};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
pub enum Regime {
    /// Task-aware MTL: the STL heads on the CICL extractor, evaluated as assembled.
    Ta,
    /// Task-aware MTL, fine-tuned with 0.5·(L_c + L_sg).
    TaFt,
    /// Vanilla MTL: random heads, joint training from the start.
    Vanilla,
    /// Distillation from the STL teachers: 0.35·(L_g + L_c) + 0.15·(KD_g + KD_c).
    Kd,
    /// KD, then fine-tuning with 0.5·(L_c + L_sg).
    KdFt,
}

/// Which form of the KD term (SPEC §9.14).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
pub enum KdLoss {
    /// As the authors' code under PyTorch ≤ 1.10: kl_div on raw logits.
    Legacy,
    /// KL(softmax(teacher) ‖ softmax(student)), T = 1.
    Kl,
}

pub struct MtlStage<'a> {
    pub model: &'a MtlModel,
    pub varmap: &'a VarMap,
    pub frames: &'a [TrainFrame],
    pub regime: Regime,
    pub teacher: Option<&'a MtlModel>,
    pub kd_loss: KdLoss,
    /// Teacher in train mode (dropout, batch BN) as the reference (SPEC §9.15).
    pub teacher_train_mode: bool,
    pub label_smoothing: f64,
    pub lr: f64,
}

impl MtlStage<'_> {
    pub fn optimizer(&self) -> anyhow::Result<Opt> {
        let vars = trainable_vars(self.varmap, &["feature_extractor.", "caption.", "scene_graph."]);
        Ok(Opt::Adam(adam(vars, self.lr, 0.9, 0.999, 1e-8)?))
    }

    /// Loss weights (task, distillation).
    fn weights(&self) -> (f64, f64) {
        match self.regime {
            Regime::Kd => (0.35, 0.15),
            _ => (0.5, 0.0),
        }
    }
}

impl StageHooks for MtlStage<'_> {
    fn items(&self) -> usize {
        self.frames.len()
    }

    fn epoch_start(&mut self, epoch: usize, _opt: &mut Option<Opt>) -> anyhow::Result<()> {
        // Only MTL-KD rebuilds the student's caption and graph kernels (interval 4, ×0.985);
        // FT/V keep the loaded kernels (SPEC §2.3).
        if self.regime == Regime::Kd {
            let s = CbsSchedule::KD.sigma(epoch);
            install_kernels(self.varmap, Sigmas { caption: Some(s), graph: Some(s), extractor: None })?;
        }
        Ok(())
    }

    fn batch_loss(&mut self, items: &[usize], _epoch: usize) -> anyhow::Result<Tensor> {
        let frames: Vec<&TrainFrame> = items.iter().map(|&i| &self.frames[i]).collect();
        let feats: Vec<Tensor> = frames.iter().map(|f| frame_features(self.model, f, true)).collect::<candle_core::Result<_>>()?;
        let mut edge_logits = vec![];
        let mut labels = vec![];
        for (f, x) in frames.iter().zip(&feats) {
            edge_logits.push(graph_logits(self.model, x, f, true)?);
            labels.extend_from_slice(&f.edge_labels);
        }
        let edge_logits = Tensor::cat(&edge_logits, 0)?;
        let l_graph = multilabel_soft_margin(&edge_logits, &labels)?;
        let (cap_logits, tokens) = caption_logits(self.model, &feats, &frames, true)?;
        let l_cap = caption_ce(&cap_logits, &tokens, self.model.config.pad_idx(), self.label_smoothing)?;
        let (w_task, w_kd) = self.weights();
        let mut loss = ((l_graph + l_cap)? * w_task)?;
        if let (Regime::Kd, Some(t)) = (self.regime, self.teacher) {
            let train = self.teacher_train_mode;
            let tfeats: Vec<Tensor> = frames.iter().map(|f| frame_features(t, f, train).map(|x| x.detach())).collect::<candle_core::Result<_>>()?;
            let mut tl = vec![];
            for (f, x) in frames.iter().zip(&tfeats) {
                tl.push(graph_logits(t, x, f, train)?.detach());
            }
            let t_edges = Tensor::cat(&tl, 0)?;
            let (t_cap, _) = caption_logits(t, &tfeats, &frames, train)?;
            let t_cap = t_cap.detach();
            let kd = |s: &Tensor, t: &Tensor| match self.kd_loss {
                KdLoss::Legacy => kd_legacy(s, t),
                KdLoss::Kl => kd_kl(s, t),
            };
            let kd_total = (kd(&edge_logits, &t_edges)? + kd(&cap_logits, &t_cap)?)?;
            loss = (loss + (kd_total * w_kd)?)?;
        }
        Ok(loss)
    }
}
