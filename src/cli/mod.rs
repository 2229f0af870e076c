//! The `surgscene` command line: one subcommand a verb, one file a subcommand.

use std::ffi::OsString;

use clap::{Parser, Subcommand};

pub mod bench;
pub mod config_file;
pub mod convert;
pub mod data;
pub mod eval;
pub mod experiment;
pub mod infer;
pub mod init;
pub mod report;
pub mod score;
pub mod serve;
pub mod stream;
pub mod synth;
pub mod train;

#[derive(Debug, Parser)]
#[command(name = "surgscene", version, args_override_self = true, about = "Surgical scene understanding: captions and tool–tissue interaction graphs per frame")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve a model over HTTP and WebSocket (the default: `weights/`).
    Serve(serve::Args),
    /// Send a folder of frames to a server as a live stream; print per-frame latency and a summary.
    Stream(stream::Args),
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
    /// Run a whole study: `experiment paper` reproduces the paper's Tables 1–2 on synthetic data.
    Experiment(experiment::Args),
    /// Print a session's postoperative report from a server's --data-dir, offline.
    Report(report::Args),
    /// Performance figures: `bench model` (stages, GFLOP/s, peaks) or `bench server` (streams).
    Bench(bench::Args),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(args) => serve::run(args),
        Command::Stream(a) => stream::run(a),
        Command::Infer(a) => infer::run(a),
        Command::Init(a) => init::run(a),
        Command::Convert(a) => convert::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Data(a) => data::run(a),
        Command::Train(a) => train::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Score(a) => score::run(a),
        Command::Experiment(a) => experiment::run(a),
        Command::Report(a) => report::run(a),
        Command::Bench(a) => bench::run(a),
    }
}

/// Parse a command line, with every `--config FILE` expanded into the flags it holds
/// ([`config_file`]); flags given twice take the last value.
pub fn parse(args: Vec<OsString>) -> anyhow::Result<Cli> {
    let (args, files) = config_file::expand(args)?;
    Cli::try_parse_from(args).map_err(|e| {
        let from = files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ");
        if from.is_empty() {
            anyhow::Error::new(e)
        } else {
            anyhow::Error::new(e).context(format!("in the command line with the flags of {from}"))
        }
    })
}

/// [`parse`] for `main`: clap's own help/usage output and exit codes, plus config-file errors.
pub fn parse_or_exit(args: Vec<OsString>) -> Cli {
    let (args, files) = match config_file::expand(args) {
        Ok(x) => x,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    };
    match Cli::try_parse_from(args) {
        Ok(c) => c,
        Err(e) => {
            if !files.is_empty() && e.use_stderr() {
                let from = files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ");
                eprintln!("note: this command line includes the flags of {from}");
            }
            e.exit()
        }
    }
}
