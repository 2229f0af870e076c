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
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let variant = if args.variant == "crop" { Variant::Crop } else { Variant::Frame };
    let vocab = match &args.vocab {
        Some(p) => crate::weights::import::read_vocab(p)?,
        None => crate::labels::PAPER_VOCAB.iter().map(|s| s.to_string()).collect(),
    };
    let mut config = if args.tiny { ModelConfig::tiny(variant, vocab) } else { ModelConfig::paper(variant, vocab) };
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
