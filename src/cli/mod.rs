//! The `surgscene` command line: one subcommand a verb, one file a subcommand.

use clap::{Parser, Subcommand};

pub mod serve;

#[derive(Debug, Parser)]
#[command(name = "surgscene", version, about = "Surgical scene understanding: captions and tool–tissue interaction graphs per frame")]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Serve a model over HTTP and WebSocket.
    Serve(serve::Args),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Serve(args) => serve::run(args),
    }
}
