//! `surgscene init`: write a randomly initialised model (reference initialisation, σ = 1
//! CBS kernels) in the native format — for tests and as a training start.

use std::path::PathBuf;

use anyhow::Context;
use candle_core::{DType, Device};

use crate::model::config::{ModelConfig, Variant};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Extractor variant: `crop` (the paper's per-box CIFAR ResNet18) or `frame` (one
    /// ImageNet ResNet18 pass + RoIAlign).
    #[arg(long, value_parser = ["crop", "frame"], default_value = "frame")]
    pub variant: String,
    /// Seed of the initialisation (the same seed gives the same bytes).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output weights folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Small widths (base width 8, d_model 64) instead of the paper's.
    #[arg(long)]
    pub tiny: bool,
    /// Vocabulary (one token per line, JSON list, or the authors' pickle); default: the
    /// 41-token vocabulary of SPEC §4.1.
    #[arg(long)]
    pub vocab: Option<PathBuf>,
    /// Word vectors (JSON `{"kidney": [...], ...}`); default: random, seeded.
    #[arg(long)]
    pub word2vec: Option<PathBuf>,
    /// Store weights as f16 (compute stays f32).
    #[arg(long)]
    pub f16: bool,
    /// Override widths (default: the paper's, or the tiny preset with --tiny).
    #[arg(long)]
    pub base_width: Option<usize>,
    #[arg(long)]
    pub d_model: Option<usize>,
    #[arg(long)]
    pub d_ff: Option<usize>,
    #[arg(long)]
    pub heads: Option<usize>,
    #[arg(long)]
    pub word_dim: Option<usize>,
    #[arg(long)]
    pub readout_hidden: Option<usize>,
    /// Frame variant: network input size, `WxH` (default 640x512).
    #[arg(long)]
    pub frame_size: Option<String>,
    /// Model name written to config.json.
    #[arg(long)]
    pub name: Option<String>,
}

/// Apply the width overrides of `init` to a config.
fn apply_overrides(c: &mut ModelConfig, a: &Args) -> anyhow::Result<()> {
    if let Some(v) = a.base_width {
        c.extractor.base_width = v;
    }
    if let Some(v) = a.d_model {
        c.caption.d_model = v;
    }
    if let Some(v) = a.d_ff {
        c.caption.d_ff = v;
    }
    if let Some(v) = a.heads {
        c.caption.heads = v;
    }
    if let Some(v) = a.word_dim {
        c.graph.word_dim = v;
    }
    if let Some(v) = a.readout_hidden {
        c.graph.readout_hidden = v;
    }
    if let Some(fs) = &a.frame_size {
        let (w, h) = fs.split_once('x').ok_or_else(|| anyhow::anyhow!("--frame-size {fs}: expected WxH"))?;
        c.extractor.frame_size = [w.parse()?, h.parse()?];
    }
    if let Some(n) = &a.name {
        c.name = n.clone();
    }
    if c.caption.heads == 0 {
        anyhow::bail!("--heads 0: the caption head needs at least one attention head");
    }
    if !c.caption.d_model.is_multiple_of(c.caption.heads) {
        anyhow::bail!("--d-model {} is not divisible by --heads {}", c.caption.d_model, c.caption.heads);
    }
    Ok(())
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let variant = if args.variant == "crop" { Variant::Crop } else { Variant::Frame };
    let vocab = match &args.vocab {
        Some(p) => crate::weights::import::read_vocab(p)?,
        None => crate::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect(),
    };
    let mut config = if args.tiny { ModelConfig::tiny(variant, vocab) } else { ModelConfig::paper(variant, vocab) };
    apply_overrides(&mut config, &args)?;
    let wv = match &args.word2vec {
        Some(p) => {
            config.word_vectors_source = format!("{}", p.display());
            Some(crate::weights::import::read_word_vectors(p, &config.node_classes, config.graph.word_dim)?)
        }
        None => {
            config.word_vectors_source = format!("random N(0,1), seed {}", args.seed);
            None
        }
    };
    config.provenance = serde_json::json!({
        "made_by": format!("surgscene {} init", env!("CARGO_PKG_VERSION")),
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "seed": args.seed,
        "trained": false,
    });
    let device = Device::Cpu;
    let (_model, varmap) = crate::model::init::init_model(config.clone(), args.seed, wv, &device)?;
    let tensors = varmap.data().lock().expect("varmap lock").iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    let dtype = if args.f16 { DType::F16 } else { DType::F32 };
    crate::weights::native::write_folder(&args.out, &config, &tensors, dtype)
        .with_context(|| format!("writing {}", args.out.display()))?;
    eprintln!("wrote {} ({} tensors)", args.out.display(), varmap.all_vars().len());
    Ok(())
}
