//! `surgscene convert`: import the authors' PyTorch files into a native weights folder.

use std::path::PathBuf;

use anyhow::{bail, Context};
use candle_core::{DType, Device};
use candle_nn::VarBuilder;

use crate::weights::import::{collect, infer_config, read_vocab, read_word_vectors, Sources};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Extractor checkpoint (`inc_ResNet18_SC_CBS_0_*.pkl`, keys `encoder.module.*`).
    #[arg(long)]
    pub feature_extractor: Option<PathBuf>,
    /// Caption checkpoint (`m2_transformer_best.pth`, a dict with `state_dict`).
    #[arg(long)]
    pub caption: Option<PathBuf>,
    /// Scene-graph checkpoint (`checkpoint_D1230_epoch.pth`).
    #[arg(long)]
    pub graph: Option<PathBuf>,
    /// One MTL checkpoint instead of the three files (`feature_extractor.`/`caption.`/`scene_graph.` keys).
    #[arg(long, conflicts_with_all = ["feature_extractor", "caption", "graph"])]
    pub mtl: Option<PathBuf>,
    /// Vocabulary: text (one token per line, index order), JSON list, or the authors' pickle.
    #[arg(long)]
    pub vocab: PathBuf,
    /// Word vectors: JSON `{"kidney": [300 floats], …}` with the 11 class names (+ "tissue").
    #[arg(long)]
    pub word2vec: Option<PathBuf>,
    /// Attention heads of the caption transformer (not recoverable from shapes).
    #[arg(long, default_value_t = 8)]
    pub heads: usize,
    /// Model name written to config.json.
    #[arg(long, default_value = "surgscene-mtl")]
    pub name: String,
    /// Output weights folder.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let sources = match (&args.mtl, &args.feature_extractor, &args.caption, &args.graph) {
        (Some(m), ..) => Sources::Mtl(m.clone()),
        (None, Some(e), Some(c), Some(g)) => Sources::Separate { extractor: e.clone(), caption: c.clone(), graph: g.clone() },
        _ => bail!("give either --mtl FILE or all of --feature-extractor, --caption and --graph"),
    };
    let mut tensors = collect(&sources)?;
    let vocab = read_vocab(&args.vocab)?;
    let mut config = infer_config(&tensors, vocab, args.heads)?;
    config.name = args.name.clone();
    match &args.word2vec {
        Some(p) => {
            let wv = read_word_vectors(p, &config.node_classes, config.graph.word_dim)?;
            tensors.insert("word_vectors".into(), wv);
            config.word_vectors_source = p.display().to_string();
        }
        None => bail!("--word2vec is required: the graph head needs one word vector per class (SPEC §5.2)"),
    }
    config.provenance = serde_json::json!({
        "made_by": format!("surgscene {} convert", env!("CARGO_PKG_VERSION")),
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "trained": true,
        "source": "authors' PyTorch checkpoints",
    });
    // Build the model from the tensors: any missing key or wrong shape fails here, by name.
    let vb = VarBuilder::from_tensors(tensors.clone(), DType::F32, &Device::Cpu);
    crate::model::mtl::MtlModel::from_varbuilder(config.clone(), vb, &Device::Cpu, String::new())
        .context("the imported tensors do not form a complete model")?;
    crate::weights::native::write_folder(&args.out, &config, &tensors, DType::F32)?;
    eprintln!("wrote {} ({} tensors, variant {:?}, vocab {})", args.out.display(), tensors.len(), config.variant, config.vocab.len());
    Ok(())
}
