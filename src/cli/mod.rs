//! The `surgscene` command line: one subcommand a verb, one file a subcommand.

use clap::{Parser, Subcommand};

pub mod bench;
pub mod convert;
pub mod data;
pub mod eval;
pub mod infer;
pub mod init;
pub mod score;
pub mod serve;
pub mod synth;
pub mod train;

#[derive(Debug, Parser)]
#[command(name = "surgscene", version, about = "Surgical scene understanding: captions and tool–tissue interaction graphs per frame")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve a model over HTTP and WebSocket (the default: `weights/`).
    Serve(serve::Args),
    /// Run the model on one frame and print its report.
    Infer(infer::Args),
    /// Write a randomly initialised model (reference initialisation) as a weights folder.
    Init(init::Args),
    /// Import the authors' PyTorch checkpoints into a native weights folder.
    Convert(convert::Args),
    /// Generate a synthetic dataset (EndoVis18 / TORS layout).
    Synth(synth::Args),
    /// Check, count or build the vocabulary of a dataset folder.
    Data(data::Args),
    /// Train a stage: extractor (CICL), caption, graph, or an MTL regime.
    Train(train::Args),
    /// Run a model over a dataset split and print BLEU/CIDEr/ROUGE-L/Acc/mAP/Recall.
    Eval(eval::Args),
    /// Compute caption or interaction metrics from JSON files (SPEC §8).
    Score(score::Args),
    /// Performance figures: `bench model` (stages, GFLOP/s, peaks) or `bench server` (streams).
    Bench(bench::Args),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(args) => serve::run(args),
        Command::Infer(a) => infer::run(a),
        Command::Init(a) => init::run(a),
        Command::Convert(a) => convert::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Data(a) => data::run(a),
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Score(a) => score::run(a),
        Command::Bench(a) => bench::run(a),
    }
}
