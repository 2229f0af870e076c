//! The epoch loop every training stage shares: seeded shuffling, batches, a progress bar
//! with loss / throughput / ETA, per-epoch validation, the metrics log, checkpoints and
//! resume. Stages plug in what differs: how a batch's loss is computed, the optimiser and
//! its schedule, and what happens at an epoch boundary (CBS kernels).

use std::time::Instant;

use candle_core::Tensor;
use candle_nn::VarMap;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::SeedableRng;

use crate::model::config::ModelConfig;
use crate::model::mtl::MtlModel;
use crate::train::checkpoint::{EpochRecord, ResumeState, RunDir};
use crate::train::dataset::TrainFrame;
use crate::train::evaluate::{predict, score, EvalScores};
use crate::train::optim::Opt;

pub struct Stage<'a> {
    /// Name in logs and the resume marker (`caption`, `graph-D1`, `mtl-ft`, …).
    pub name: String,
    pub epochs: usize,
    pub batch: usize,
    pub seed: u64,
    /// Drop the last incomplete batch (the caption STL loader does, SPEC §4.8).
    pub drop_last: bool,
    pub run: &'a RunDir,
    /// Validation frames (scored every epoch) — the training domain's val split.
    pub val: Option<&'a [TrainFrame]>,
    /// Hide the progress bar (tests, CI logs).
    pub quiet: bool,
}

/// Hooks of one stage.
pub trait StageHooks {
    /// Called at the start of every epoch (CBS kernels, learning rates); may return a new
    /// optimiser (the reference re-creates some every epoch).
    fn epoch_start(&mut self, epoch: usize, opt: &mut Option<Opt>) -> anyhow::Result<()>;
    /// The loss of a batch of item indices and how many frames it covered.
    fn batch_loss(&mut self, items: &[usize], epoch: usize) -> anyhow::Result<Tensor>;
    /// Items (frames) in the current epoch, asked after `epoch_start`.
    fn items(&self) -> usize;
    /// After each optimiser step (e.g. the caption scheduler's step count).
    fn after_step(&mut self, _opt: &mut Option<Opt>) {}
}

pub fn run_stage(
    stage: &Stage,
    model: &MtlModel,
    config: &ModelConfig,
    varmap: &VarMap,
    hooks: &mut dyn StageHooks,
    opt: &mut Option<Opt>,
) -> anyhow::Result<Vec<EpochRecord>> {
    // Each stage keeps its checkpoints and resume marker in its own sub-folder.
    let dir = RunDir::create(&stage.run.root.join(&stage.name))?;
    let mut state = match dir.resume_state() {
        Some(s) if s.stage == stage.name => s,
        _ => ResumeState { stage: stage.name.clone(), epoch: 0, best_acc: -1.0, best_cider: -1.0 },
    };
    let start_epoch = if state.epoch > 0 { state.epoch } else { 0 };
    let mut records = vec![];
    let t_stage = Instant::now();
    for epoch in start_epoch..stage.epochs {
        hooks.epoch_start(epoch, opt)?;
        let n_items = hooks.items();
        let mut order: Vec<usize> = (0..n_items).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(stage.seed ^ (epoch as u64).wrapping_mul(0x9e37_79b9));
        order.shuffle(&mut rng);
        let batches: Vec<&[usize]> =
            order.chunks(stage.batch.max(1)).filter(|b| !stage.drop_last || b.len() == stage.batch || n_items < stage.batch).collect();
        let bar = if stage.quiet { ProgressBar::hidden() } else { ProgressBar::new(batches.len() as u64) };
        bar.set_style(
            ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} eta {eta}").expect("template").progress_chars("=> "),
        );
        bar.set_prefix(format!("{} epoch {}/{}", stage.name, epoch + 1, stage.epochs));
        let t = Instant::now();
        let (mut loss_sum, mut seen) = (0.0, 0usize);
        for (bi, items) in batches.iter().enumerate() {
            let loss = hooks.batch_loss(items, epoch)?;
            let lv = loss.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
            if !lv.is_finite() {
                anyhow::bail!("{} epoch {epoch} batch {bi}: loss is {lv}", stage.name);
            }
            if let Some(o) = opt.as_mut() {
                o.backward_step(&loss)?;
            }
            hooks.after_step(opt);
            loss_sum += lv;
            seen += items.len();
            bar.inc(1);
            bar.set_message(format!("loss {:.4} {:.1} frames/s", loss_sum / (bi + 1) as f64, seen as f64 / t.elapsed().as_secs_f64()));
        }
        bar.finish_and_clear();
        let train_loss = if batches.is_empty() { 0.0 } else { loss_sum / batches.len() as f64 };
        let fps = seen as f64 / t.elapsed().as_secs_f64().max(1e-9);
        let val: Option<EvalScores> = match stage.val {
            Some(v) if !v.is_empty() => Some(score(&predict(model, v)?, config.graph.num_interactions)),
            _ => None,
        };
        state.epoch = epoch + 1;
        dir.checkpoint(config, varmap, &mut state, val.as_ref())?;
        let rec = EpochRecord {
            stage: stage.name.clone(),
            epoch,
            train_loss,
            frames_per_s: fps,
            val,
            elapsed_s: t_stage.elapsed().as_secs_f64(),
        };
        stage.run.log(&rec)?;
        if !stage.quiet {
            eprintln!("{}", serde_json::to_string(&rec)?);
        }
        records.push(rec);
    }
    Ok(records)
}
