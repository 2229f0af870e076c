//! `surgscene synth`: write a synthetic dataset in the EndoVis18 / TORS layout.

use crate::data::synth::{paper_sequences, write_dataset, Domain, ImageFormat, SynthConfig};
use anyhow::Context;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output folder (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// `source` (kidney, EndoVis18 instruments, seq_<n>/left_frames) or `target` (oropharynx, TORS instruments, <n>/resized_frames).
    #[arg(long, default_value = "source")]
    pub domain: Domain,
    /// Number of sequences (numbered 1..N). Ignored with --split-like-paper.
    #[arg(long, default_value_t = 4)]
    pub sequences: u32,
    /// Frames per sequence.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 1280)]
    pub width: u32,
    #[arg(long, default_value_t = 1024)]
    pub height: u32,
    /// Use the paper's sequence numbers (SD: 1–7, 9–12, 14–16; TD: 1–23) so split presets apply.
    #[arg(long)]
    pub split_like_paper: bool,
    /// Write JPEG instead of PNG, at this quality (1–100).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=100))]
    pub jpeg: Option<u8>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.width < 32 || args.height < 32 {
        anyhow::bail!(
            "--width and --height must be at least 32 (got {}x{})",
            args.width,
            args.height
        );
    }
    if args.frames == 0 {
        anyhow::bail!("--frames must be at least 1");
    }
    let sequences: Vec<u32> = if args.split_like_paper {
        paper_sequences(args.domain)
    } else {
        (1..=args.sequences).collect()
    };
    let cfg = SynthConfig {
        domain: args.domain,
        width: args.width,
        height: args.height,
        seed: args.seed,
        format: match args.jpeg {
            Some(quality) => ImageFormat::Jpeg { quality },
            None => ImageFormat::Png,
        },
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()?;
    let summary = pool
        .install(|| write_dataset(&cfg, &args.out, &sequences, args.frames))
        .with_context(|| format!("writing the synthetic dataset to {}", args.out.display()))?;
    println!(
        "wrote {} frames ({} sequences, {} instrument boxes) of {}x{} {} to {} in {:.1} s ({:.1} frames/s on {} threads)",
        summary.frames,
        summary.sequences,
        summary.instrument_boxes,
        cfg.width,
        cfg.height,
        cfg.domain,
        args.out.display(),
        summary.seconds,
        summary.frames_per_second(),
        pool.current_num_threads()
    );
    Ok(())
}
