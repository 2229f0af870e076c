//! The `surgscene` command line: one subcommand a verb, one file a subcommand.

pub mod score;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "surgscene", version, about = "Surgical scene understanding: captions and tool–tissue interaction graphs per frame")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Compute caption or interaction metrics from JSON files (SPEC §8).
    Score(score::Args),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Score(args) => score::run(args),
    }
}
