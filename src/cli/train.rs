//! `surgscene train extractor|caption|graph|mtl`: the paper's training stages (SPEC §3, §4.8,
//! §5.5, §7). Every stage writes a run folder with `metrics.jsonl` and one sub-folder per
//! stage holding `last/`, `best_graph/`, `best_caption/` (native weights folders that `infer`
//! and `serve` load) and `resume.json`.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use candle_core::Device;
use rand::SeedableRng;

use crate::data::endovis::Dataset;
use crate::data::splits::Split;
use crate::data::vocab::Vocab;
use crate::model::config::{ModelConfig, Variant};
use crate::model::init::init_model;
use crate::model::mtl::MtlModel;
use crate::train::checkpoint::{load_trainable, save_model, RunDir};
use crate::train::cicl::{boxes_of, clone_varmap, extractor_and_head, memory, CiclStage};
use crate::train::dataset::{prepare, TrainFrame};
use crate::train::heads::{cache_features, CaptionLr, CaptionStage, FeatureBn, GraphPhase, GraphStage};
use crate::train::mtl::{KdLoss, MtlStage, Regime};
use crate::train::runner::{run_stage, Stage};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub stage: StageCmd,
}

#[derive(Debug, clap::Subcommand)]
pub enum StageCmd {
    /// CICL: supervised-contrastive, class-incremental training of the extractor (SPEC §3).
    Extractor(ExtractorArgs),
    /// Single-task caption head on features of the frozen extractor (SPEC §4.8).
    Caption(CaptionArgs),
    /// Single-task graph head: D1 (source) → D2 (target + distillation) → D2F (SPEC §5.5).
    Graph(GraphArgs),
    /// Multi-task regimes: ta, ta-ft, vanilla, kd, kd-ft (SPEC §7).
    Mtl(MtlArgs),
}

/// Flags every stage has.
#[derive(Debug, Clone, clap::Args)]
pub struct Common {
    /// Read flag values from a TOML or JSON file (keys = long flag names); flags written
    /// after `--config` override it.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Dataset root (EndoVis18/TORS layout).
    #[arg(long)]
    pub data: PathBuf,
    /// Training split: a preset (sd-train, td-train, …), `seq:1,2,3` or `all`.
    #[arg(long)]
    pub split: String,
    /// Validation split scored after every epoch (none: skip validation).
    #[arg(long)]
    pub val_split: Option<String>,
    /// Validation data root, when it differs from --data.
    #[arg(long)]
    pub val_data: Option<PathBuf>,
    /// Output run folder.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Use at most the first N training frames (quick runs, tests).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Keep every N-th frame of the training split (consecutive video frames are near
    /// duplicates; subsampling trades little signal for a lot of time).
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Use at most the first N validation frames (in sequence order; after --val-every).
    #[arg(long)]
    pub max_val_frames: Option<usize>,
    /// Keep every N-th validation frame: a strided subset covers every sequence, where
    /// --max-val-frames alone would score only the first ones.
    #[arg(long, default_value_t = 1)]
    pub val_every: usize,
    /// `cpu`, `cuda` or `cuda:N` (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Also train on this dataset (e.g. source-domain frames while adapting to the target,
    /// against forgetting): its frames join the training set of the caption, graph (D1) and
    /// MTL stages, subsampled by --every like the primary data.
    #[arg(long)]
    pub mix_data: Option<PathBuf>,
    /// Split of --mix-data.
    #[arg(long, default_value = "all")]
    pub mix_split: String,
    /// Continue an interrupted run from its last completed epoch.
    #[arg(long)]
    pub resume: bool,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Debug, clap::Args)]
pub struct ExtractorArgs {
    #[command(flatten)]
    pub common: Common,
    /// Start from this weights folder (default: a fresh model from --variant/--tiny).
    #[arg(long)]
    pub init: Option<PathBuf>,
    #[arg(long, value_parser = ["crop", "frame"], default_value = "frame")]
    pub variant: String,
    /// Small widths (tests).
    #[arg(long)]
    pub tiny: bool,
    /// Data root of the novel classes (period 1), e.g. the target domain.
    #[arg(long)]
    pub novel_data: Option<PathBuf>,
    #[arg(long, default_value = "td-train")]
    pub novel_split: String,
    /// Classes of period 0 and of period 1 (SPEC §9.20: 0–8, then 9–10).
    #[arg(long, default_value = "0,1,2,3,4,5,6,7,8")]
    pub period0: String,
    #[arg(long, default_value = "9,10")]
    pub period1: String,
    /// One period over all classes instead of the incremental schedule.
    #[arg(long)]
    pub joint: bool,
    /// Base-training epochs per period (30) and balanced fine-tuning epochs (15).
    #[arg(long, default_value_t = 30)]
    pub epochs: usize,
    #[arg(long, default_value_t = 15)]
    pub ft_epochs: usize,
    /// Frames per batch (the reference batches 20 crops).
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Vocabulary for a fresh model (default: SPEC §4.1's 41 tokens).
    #[arg(long)]
    pub vocab: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
pub struct CaptionArgs {
    #[command(flatten)]
    pub common: Common,
    /// Model whose (frozen) extractor provides the features; its caption head is trained.
    #[arg(long)]
    pub weights: PathBuf,
    #[arg(long, default_value_t = 50)]
    pub epochs: usize,
    #[arg(long, default_value_t = 50)]
    pub batch: usize,
    /// `reference` (the LambdaLR of SPEC §4.8) or a constant learning rate.
    #[arg(long, default_value = "reference")]
    pub lr: String,
    /// Label smoothing ε (STL default 0, SPEC §9.24).
    #[arg(long, default_value_t = 0.0)]
    pub label_smoothing: f64,
    /// BN mode of the frozen extractor when caching features (SPEC §9.9).
    #[arg(long, value_enum, default_value = "train")]
    pub feature_bn: FeatureBn,
    /// Re-initialise the caption head before training (else continue from --weights).
    #[arg(long)]
    pub fresh: bool,
}

#[derive(Debug, clap::Args)]
pub struct GraphArgs {
    #[command(flatten)]
    pub common: Common,
    #[arg(long)]
    pub weights: PathBuf,
    /// Target-domain root for D2/D2F.
    #[arg(long)]
    pub target_data: Option<PathBuf>,
    #[arg(long, default_value = "td-train")]
    pub target_split: String,
    /// Stages to run, in order: d1, d2, d2f.
    #[arg(long, default_value = "d1")]
    pub stages: String,
    #[arg(long, default_value_t = 251)]
    pub epochs_d1: usize,
    #[arg(long, default_value_t = 251)]
    pub epochs_d2: usize,
    #[arg(long, default_value_t = 81)]
    pub epochs_d2f: usize,
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-5)]
    pub lr: f64,
    /// D2F learning rate.
    #[arg(long, default_value_t = 1e-6)]
    pub lr_d2f: f64,
    /// Source frames replayed (D2) or drawn per domain (D2F) per epoch.
    #[arg(long, default_value_t = 143)]
    pub replay: usize,
    #[arg(long, value_enum, default_value = "train")]
    pub feature_bn: FeatureBn,
    #[arg(long)]
    pub fresh: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Adapt {
    /// Unsupervised domain adaptation: train on the source domain only.
    Uda,
    /// Few-shot: train on the target domain's few training frames.
    FewShot,
}

#[derive(Debug, clap::Args)]
pub struct MtlArgs {
    #[command(flatten)]
    pub common: Common,
    #[arg(long, value_enum)]
    pub regime: Regime,
    /// Documents the setting in the run (UDA: source-domain training; few-shot: target).
    #[arg(long, value_enum, default_value = "uda")]
    pub adapt: Adapt,
    /// Initial model (already assembled, or an MTL-KD checkpoint for kd-ft).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Task-aware assembly: extractor, caption head and graph head from three folders.
    #[arg(long, requires_all = ["caption", "graph"])]
    pub extractor: Option<PathBuf>,
    #[arg(long)]
    pub caption: Option<PathBuf>,
    #[arg(long)]
    pub graph: Option<PathBuf>,
    /// KD teacher (default: the assembled STL model).
    #[arg(long)]
    pub teacher: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "legacy")]
    pub kd_loss: KdLoss,
    /// Run the KD teacher in eval mode (the reference keeps it in train mode).
    #[arg(long)]
    pub teacher_eval: bool,
    #[arg(long, default_value_t = 40)]
    pub epochs: usize,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    #[arg(long, default_value_t = 7.5e-6)]
    pub lr: f64,
    #[arg(long, default_value_t = 0.1)]
    pub label_smoothing: f64,
}

/// Open a split and prepare its frames for `model`'s extractor.
pub fn load_frames(root: &Path, split: &str, model: &MtlModel, limit: Option<usize>) -> anyhow::Result<Vec<TrainFrame>> {
    load_frames_every(root, split, model, limit, 1)
}

/// Like [`load_frames`], keeping every `every`-th frame.
pub fn load_frames_every(root: &Path, split: &str, model: &MtlModel, limit: Option<usize>, every: usize) -> anyhow::Result<Vec<TrainFrame>> {
    let split = Split::parse(split)?;
    let mut ds = Dataset::open(root, &split).with_context(|| format!("{}: cannot open split {}", root.display(), split.name()))?;
    if every == 0 {
        bail!("--every / --val-every must be at least 1");
    }
    if every > 1 {
        ds.frames = ds.frames.into_iter().enumerate().filter(|(i, _)| i % every == 0).map(|(_, f)| f).collect();
    }
    let vocab = Vocab::from_itos(model.config.vocab.clone());
    let mut frames = prepare(&ds, &model.extractor, &vocab)?;
    if let Some(n) = limit {
        frames.truncate(n);
    }
    if frames.is_empty() {
        bail!("{}: split {} has no captioned frames with instruments", root.display(), split.name());
    }
    Ok(frames)
}

/// The training frames of a stage: `--data`/`--split`, plus `--mix-data` when given.
fn training_frames(c: &Common, model: &MtlModel) -> anyhow::Result<Vec<TrainFrame>> {
    let mut frames = load_frames_every(&c.data, &c.split, model, c.max_frames, c.every)?;
    if let Some(r) = &c.mix_data {
        frames.extend(load_frames_every(r, &c.mix_split, model, c.max_frames, c.every)?);
    }
    Ok(frames)
}

fn val_frames(c: &Common, model: &MtlModel) -> anyhow::Result<Option<Vec<TrainFrame>>> {
    match &c.val_split {
        Some(s) => Ok(Some(load_frames_every(c.val_data.as_ref().unwrap_or(&c.data), s, model, c.max_val_frames, c.val_every)?)),
        None => Ok(None),
    }
}

fn stage<'a>(c: &Common, name: &str, epochs: usize, batch: usize, run: &'a RunDir, val: Option<&'a [TrainFrame]>) -> Stage<'a> {
    Stage { name: name.into(), epochs, batch, seed: c.seed, drop_last: false, run, val, quiet: c.quiet }
}

fn parse_classes(s: &str) -> anyhow::Result<HashSet<usize>> {
    s.split(',').map(|p| p.trim().parse::<usize>().with_context(|| format!("bad class id {p:?}"))).collect()
}

/// Write the final model of a run to `<out>/model` and say where it is.
fn finish(run: &RunDir, config: &ModelConfig, varmap: &candle_nn::VarMap, what: &str) -> anyhow::Result<()> {
    let dir = run.root.join("model");
    save_model(&dir, config, varmap)?;
    eprintln!("{what}: wrote {} (per-epoch metrics in {})", dir.display(), run.root.join("metrics.jsonl").display());
    Ok(())
}

fn with_provenance(mut config: ModelConfig, stage: &str) -> ModelConfig {
    let prev = std::mem::take(&mut config.provenance);
    config.provenance = serde_json::json!({
        "made_by": format!("surgscene {} train {stage}", env!("CARGO_PKG_VERSION")),
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "trained": true,
        "previous": prev,
    });
    config
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.stage {
        StageCmd::Extractor(a) => extractor(a),
        StageCmd::Caption(a) => caption(a),
        StageCmd::Graph(a) => graph(a),
        StageCmd::Mtl(a) => mtl(a),
    }
}

fn starting_model(c: &Common, init: Option<&Path>, reinit: &[&str], dev: &Device) -> anyhow::Result<(MtlModel, candle_nn::VarMap)> {
    let resumed = if c.resume { latest_checkpoint(&c.out) } else { None };
    let from = resumed.as_deref().or(init);
    match from {
        Some(p) => load_trainable(p, reinit, c.seed, dev),
        None => bail!("no starting weights: pass --weights/--init"),
    }
}

/// The most recently written `<out>/<stage>/last` folder (what `--resume` continues from).
fn latest_checkpoint(out: &Path) -> Option<PathBuf> {
    std::fs::read_dir(out)
        .ok()?
        .filter_map(|e| e.ok())
        .map(|e| e.path().join("last"))
        .filter(|p| p.join("config.json").exists())
        .max_by_key(|p| std::fs::metadata(p.join("model.safetensors")).and_then(|m| m.modified()).ok())
}

fn extractor(a: ExtractorArgs) -> anyhow::Result<()> {
    let c = &a.common;
    let dev = crate::model::device::open(&c.device)?;
    let resumed = if c.resume { latest_checkpoint(&c.out) } else { None };
    let (model, varmap) = match resumed.as_ref().or(a.init.as_ref()) {
        Some(p) => load_trainable(p, &[], c.seed, &dev)?,
        None => {
            let variant = if a.variant == "crop" { Variant::Crop } else { Variant::Frame };
            let vocab = match &a.vocab {
                Some(p) => crate::weights::import::read_vocab(p)?,
                None => crate::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect(),
            };
            let cfg = if a.tiny { ModelConfig::tiny(variant, vocab) } else { ModelConfig::paper(variant, vocab) };
            init_model(cfg, c.seed, None, &dev)?
        }
    };
    let config = with_provenance(model.config.clone(), "extractor");
    let (_, head) = extractor_and_head(&config, &varmap, c.seed, &dev)?;
    let run = RunDir::create(&c.out)?;
    let mut frames = load_frames_every(&c.data, &c.split, &model, c.max_frames, c.every)?;
    let novel_start = frames.len();
    if let Some(nd) = &a.novel_data {
        frames.extend(load_frames_every(nd, &a.novel_split, &model, c.max_frames, c.every)?);
    }
    let p0 = parse_classes(&a.period0)?;
    let p1 = parse_classes(&a.period1)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(c.seed ^ 0x6d_65_6d);
    let mut opt = None;
    if a.joint {
        let all: HashSet<usize> = p0.union(&p1).copied().collect();
        let boxes = boxes_of(&frames, &all);
        let mut hooks = CiclStage::new(&model, &head, &varmap, &frames, boxes, None, None, a.lr, 0, true, c.seed);
        run_stage(&stage(c, "cicl-joint", a.epochs, a.batch, &run, None), &model, &config, &varmap, &mut hooks, &mut opt)?;
        return finish(&run, &config, &varmap, "extractor (joint)");
    }
    // Period 0: base classes, from the primary data only.
    let b0: Vec<_> = boxes_of(&frames[..novel_start], &p0);
    let mut hooks = CiclStage::new(&model, &head, &varmap, &frames, b0.clone(), None, None, a.lr, 0, true, c.seed);
    run_stage(&stage(c, "cicl-p0", a.epochs, a.batch, &run, None), &model, &config, &varmap, &mut hooks, &mut opt)?;
    let mem0 = memory(&b0, p0.len(), &mut rng);
    save_model(&run.root.join("period0"), &config, &varmap)?;
    // Period 1: novel classes + memory, distilled from the period-0 model.
    let novel: Vec<_> = boxes_of(&frames, &p1);
    if novel.is_empty() {
        eprintln!("no boxes of the period-1 classes {:?}: stopping after period 0", a.period1);
        return finish(&run, &config, &varmap, "extractor (period 0 only)");
    }
    let old_vm = clone_varmap(&varmap)?;
    let (old_e, old_h) = extractor_and_head(&config, &old_vm, c.seed, &dev)?;
    let train1: Vec<_> = mem0.iter().copied().chain(novel.iter().copied()).collect();
    let mut hooks = CiclStage::new(&model, &head, &varmap, &frames, train1, None, Some((&old_e, &old_h)), a.lr, a.epochs, true, c.seed);
    run_stage(&stage(c, "cicl-p1", a.epochs, a.batch, &run, None), &model, &config, &varmap, &mut hooks, &mut opt)?;
    // Class-balanced fine-tuning: memory + (#novel classes × 50) fresh novel boxes per epoch.
    let old_vm = clone_varmap(&varmap)?;
    let (old_e, old_h) = extractor_and_head(&config, &old_vm, c.seed, &dev)?;
    let k = p1.len() * crate::train::cicl::MEMORY_PER_CLASS;
    let mut hooks = CiclStage::new(
        &model,
        &head,
        &varmap,
        &frames,
        vec![],
        Some((mem0.clone(), novel.clone(), k)),
        Some((&old_e, &old_h)),
        a.lr * 0.1,
        2 * a.epochs,
        false,
        c.seed,
    );
    run_stage(&stage(c, "cicl-p1-ft", a.ft_epochs, a.batch, &run, None), &model, &config, &varmap, &mut hooks, &mut opt)?;
    finish(&run, &config, &varmap, "extractor")
}

fn caption(a: CaptionArgs) -> anyhow::Result<()> {
    let c = &a.common;
    let dev = crate::model::device::open(&c.device)?;
    let reinit: &[&str] = if a.fresh { &["caption."] } else { &[] };
    let (model, varmap) = starting_model(c, Some(&a.weights), reinit, &dev)?;
    let config = with_provenance(model.config.clone(), "caption");
    let run = RunDir::create(&c.out)?;
    let frames = training_frames(c, &model)?;
    let val = val_frames(c, &model)?;
    let feats = cache_features(&model, &frames, a.feature_bn)?;
    let lr = if a.lr == "reference" {
        CaptionLr::Reference
    } else {
        CaptionLr::Constant(a.lr.parse().with_context(|| format!("--lr {}: expected `reference` or a number", a.lr))?)
    };
    let mut hooks = CaptionStage::new(&model, &varmap, &frames, &feats, lr);
    hooks.label_smoothing = a.label_smoothing;
    let mut opt = Some(hooks.optimizer()?);
    let mut st = stage(c, "caption", a.epochs, a.batch, &run, val.as_deref());
    st.drop_last = true;
    run_stage(&st, &model, &config, &varmap, &mut hooks, &mut opt)?;
    finish(&run, &config, &varmap, "caption head")
}

fn graph(a: GraphArgs) -> anyhow::Result<()> {
    let c = &a.common;
    let dev = crate::model::device::open(&c.device)?;
    let reinit: &[&str] = if a.fresh { &["scene_graph."] } else { &[] };
    let (model, varmap) = starting_model(c, Some(&a.weights), reinit, &dev)?;
    let config = with_provenance(model.config.clone(), "graph");
    let run = RunDir::create(&c.out)?;
    let src = training_frames(c, &model)?;
    let src_feats = cache_features(&model, &src, a.feature_bn)?;
    let val = val_frames(c, &model)?;
    let tgt = match &a.target_data {
        Some(t) => Some(load_frames(t, &a.target_split, &model, c.max_frames)?),
        None => None,
    };
    let tgt_feats = match &tgt {
        Some(t) => Some(cache_features(&model, t, a.feature_bn)?),
        None => None,
    };
    let mut opt = None;
    for st in a.stages.split(',').map(str::trim) {
        match st {
            "d1" => {
                let mut h = GraphStage::new(&model, &varmap, &src, &src_feats, None, None, GraphPhase::Source, a.lr, c.seed);
                run_stage(&stage(c, "graph-d1", a.epochs_d1, a.batch, &run, val.as_deref()), &model, &config, &varmap, &mut h, &mut opt)?;
            }
            "d2" | "d2f" => {
                let (Some(t), Some(tf)) = (&tgt, &tgt_feats) else { bail!("stage {st} needs --target-data") };
                if st == "d2" {
                    // Teacher: a frozen copy of the D1 model.
                    let tvm = clone_varmap(&varmap)?;
                    let tvb = crate::model::seeded_init::SeededVarMap::new(tvm, c.seed).into_varbuilder(&dev);
                    let teacher = MtlModel::from_varbuilder(config.clone(), tvb, &dev, String::new())?;
                    let mut h = GraphStage::new(
                        &model,
                        &varmap,
                        t,
                        tf,
                        Some((&src, &src_feats)),
                        Some(&teacher),
                        GraphPhase::Target { replay: a.replay },
                        a.lr,
                        c.seed,
                    );
                    run_stage(&stage(c, "graph-d2", a.epochs_d2, a.batch, &run, val.as_deref()), &model, &config, &varmap, &mut h, &mut opt)?;
                } else {
                    let mut h = GraphStage::new(
                        &model,
                        &varmap,
                        t,
                        tf,
                        Some((&src, &src_feats)),
                        None,
                        GraphPhase::Mixed { per_domain: a.replay },
                        a.lr_d2f,
                        c.seed,
                    );
                    run_stage(&stage(c, "graph-d2f", a.epochs_d2f, a.batch, &run, val.as_deref()), &model, &config, &varmap, &mut h, &mut opt)?;
                }
            }
            other => bail!("--stages: unknown stage {other:?} (d1, d2, d2f)"),
        }
    }
    finish(&run, &config, &varmap, "graph head")
}

/// The sub-folder of an MTL run holding its `last/`, `best_graph/`, `best_caption/`.
pub fn mtl_stage_name(regime: Regime) -> String {
    format!("mtl-{regime:?}").to_lowercase()
}

/// Task-aware assembly (Alg. 1 steps 1–4): extractor, caption and graph from three folders.
pub fn assemble(extractor: &Path, caption: &Path, graph: &Path, out: &Path) -> anyhow::Result<()> {
    let (cfg_e, we) = crate::weights::native::read_folder(extractor)?;
    let (cfg_c, wc) = crate::weights::native::read_folder(caption)?;
    let (cfg_g, wg) = crate::weights::native::read_folder(graph)?;
    if cfg_e.feature_dim() != cfg_c.feature_dim() || cfg_e.feature_dim() != cfg_g.feature_dim() || cfg_e.variant != cfg_c.variant {
        bail!("cannot assemble: the three folders have different extractor variants or feature widths");
    }
    let mut tensors = std::collections::HashMap::new();
    for (path, prefix) in [(&we, "feature_extractor."), (&wc, "caption."), (&wg, "scene_graph."), (&wg, "word_vectors")] {
        for (k, t) in candle_core::safetensors::load(path, &Device::Cpu)? {
            if k.starts_with(prefix) {
                tensors.insert(k, t);
            }
        }
    }
    let mut cfg = cfg_e.clone();
    cfg.caption = cfg_c.caption.clone();
    cfg.vocab = cfg_c.vocab.clone();
    cfg.graph = cfg_g.graph.clone();
    cfg.provenance = serde_json::json!({
        "made_by": "task-aware assembly",
        "extractor": cfg_e.provenance, "caption": cfg_c.provenance, "graph": cfg_g.provenance,
    });
    crate::weights::native::write_folder(out, &cfg, &tensors, candle_core::DType::F32)
}

fn mtl(a: MtlArgs) -> anyhow::Result<()> {
    let c = &a.common;
    let dev = crate::model::device::open(&c.device)?;
    let run = RunDir::create(&c.out)?;
    let init = match (&a.weights, &a.extractor) {
        (Some(w), _) => w.clone(),
        (None, Some(e)) => {
            let dir = run.root.join("assembled");
            assemble(e, a.caption.as_ref().expect("clap requires"), a.graph.as_ref().expect("clap requires"), &dir)?;
            dir
        }
        (None, None) => bail!("give --weights DIR or --extractor/--caption/--graph"),
    };
    // MTL-V and MTL-KD start from random heads on the trained extractor.
    let reinit: &[&str] = match a.regime {
        Regime::Vanilla | Regime::Kd => &["caption.", "scene_graph."],
        _ => &[],
    };
    let (model, varmap) = starting_model(c, Some(&init), reinit, &dev)?;
    let mut config = with_provenance(model.config.clone(), &format!("mtl --regime {:?} --adapt {:?}", a.regime, a.adapt));
    config.name = format!("{}-{:?}", config.name, a.regime).to_lowercase();
    let val = val_frames(c, &model)?;
    if a.regime == Regime::Ta {
        // Evaluation of the assembled model only (the epoch-0 line of the reference's log).
        let scores = match &val {
            Some(v) => Some(crate::train::evaluate::score(&crate::train::evaluate::predict(&model, v)?, config.graph.num_interactions)),
            None => None,
        };
        println!("{}", serde_json::to_string(&scores)?);
        return finish(&run, &config, &varmap, "task-aware MTL (assembled)");
    }
    let frames = training_frames(c, &model)?;
    let teacher = match a.regime {
        Regime::Kd => Some(MtlModel::load(a.teacher.as_ref().unwrap_or(&init), &dev)?),
        _ => None,
    };
    let mut hooks = MtlStage {
        model: &model,
        varmap: &varmap,
        frames: &frames,
        regime: a.regime,
        teacher: teacher.as_ref(),
        kd_loss: a.kd_loss,
        teacher_train_mode: !a.teacher_eval,
        label_smoothing: a.label_smoothing,
        lr: a.lr,
    };
    let mut opt = Some(hooks.optimizer()?);
    let name = mtl_stage_name(a.regime);
    run_stage(&stage(c, &name, a.epochs, a.batch, &run, val.as_deref()), &model, &config, &varmap, &mut hooks, &mut opt)?;
    finish(&run, &config, &varmap, "MTL")
}
