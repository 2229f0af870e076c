//! The `surgscene` command line: one subcommand a verb, one file a subcommand.

use clap::{Parser, Subcommand};

pub mod convert;
pub mod eval;
pub mod infer;
pub mod init;
pub mod score;
pub mod train;

#[derive(Debug, Parser)]
#[command(name = "surgscene", version, about = "Surgical scene understanding: captions and tool–tissue interaction graphs per frame")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Write a randomly initialised model (reference initialisation) as a weights folder.
    Init(init::Args),
    /// Import the authors' PyTorch checkpoints into a native weights folder.
    Convert(convert::Args),
    /// Run the model on one frame and print its report.
    Infer(infer::Args),
    /// Compute caption or interaction metrics from JSON files (SPEC §8).
    Score(score::Args),
    /// Train a stage: extractor (CICL), caption, graph, or an MTL regime.
    Train(train::Args),
    /// Run a model over a dataset split and print BLEU/CIDEr/ROUGE-L/Acc/mAP/Recall.
    Eval(eval::Args),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Init(a) => init::run(a),
        Command::Convert(a) => convert::run(a),
        Command::Infer(a) => infer::run(a),
        Command::Score(a) => score::run(a),
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
    }
}
