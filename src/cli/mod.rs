//! The `surgscene` command line: one subcommand a verb, one file a subcommand.

pub mod data;
pub mod synth;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "surgscene", version, about = "Surgical scene understanding: captions and tool–tissue interaction graphs per frame")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Generate a synthetic dataset (EndoVis18 / TORS layout).
    Synth(synth::Args),
    /// Check, count or build the vocabulary of a dataset folder.
    Data(data::Args),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Synth(a) => synth::run(a),
        Command::Data(a) => data::run(a),
    }
}
