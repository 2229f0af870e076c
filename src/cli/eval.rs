//! `surgscene eval`: run a model over a dataset split and print the paper's metrics.

use std::path::PathBuf;

use anyhow::Context;

use crate::cli::train::load_frames;
use crate::model::mtl::{default_weights_dir, MtlModel};
use crate::train::evaluate::{baseline, predict, score};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Weights folder (default: the bundled `weights/`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Dataset root (EndoVis18/TORS layout).
    #[arg(long)]
    pub data: PathBuf,
    /// Split: preset, `seq:…` or `all`.
    #[arg(long, default_value = "all")]
    pub split: String,
    /// Write every frame's prediction beside its ground truth (JSON lines).
    #[arg(long)]
    pub per_frame: Option<PathBuf>,
    /// Also print the majority-class / most-frequent-caption baseline, with the majority
    /// taken from this split of `--baseline-data` (default: --data).
    #[arg(long)]
    pub baseline_split: Option<String>,
    #[arg(long)]
    pub baseline_data: Option<PathBuf>,
    #[arg(long)]
    pub max_frames: Option<usize>,
    #[arg(long, default_value = "cpu")]
    pub device: String,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let dev = crate::model::device::open(&a.device)?;
    let dir = a.weights.clone().unwrap_or_else(default_weights_dir);
    let model = MtlModel::load(&dir, &dev)?;
    let frames = load_frames(&a.data, &a.split, &model, a.max_frames)?;
    let preds = predict(&model, &frames)?;
    let scores = score(&preds, model.config.graph.num_interactions);
    if let Some(p) = &a.per_frame {
        let mut text = String::new();
        for pr in &preds {
            text += &serde_json::to_string(pr)?;
            text.push('\n');
        }
        std::fs::write(p, text).with_context(|| format!("{}: cannot write", p.display()))?;
    }
    let mut out = serde_json::to_value(&scores)?;
    if let Some(bs) = &a.baseline_split {
        let train = load_frames(a.baseline_data.as_ref().unwrap_or(&a.data), bs, &model, None)?;
        out["baseline"] = serde_json::to_value(baseline(&train, &frames, model.config.graph.num_interactions))?;
    }
    println!("{}", serde_json::to_string_pretty(&out)?);
    Ok(())
}
