//! `surgscene data check|stats|vocab`: validate a dataset folder, count what is in it, build
//! the caption vocabulary.

use crate::data::annotate::draw_annotations;
use crate::data::endovis::Dataset;
use crate::data::splits::Split;
use crate::data::vocab::{Vocab, MIN_FREQ};
use crate::labels;
use anyhow::Context;
use serde::Serialize;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: DataCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum DataCommand {
    /// List every problem of a dataset; exits non-zero if there is any.
    Check {
        dir: PathBuf,
        #[arg(long, default_value = "all")]
        split: Split,
    },
    /// Frames, boxes, class and interaction counts per split.
    Stats {
        dir: PathBuf,
        /// Split(s) to count (repeatable): sd-train, sd-val, td-train, td-val, all, seq:1,5,16.
        #[arg(long = "split", default_value = "all")]
        splits: Vec<Split>,
        #[arg(long)]
        json: bool,
    },
    /// Build the caption vocabulary (SPEC §4.1) and save it as JSON.
    Vocab {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "all")]
        split: Split,
        #[arg(long, default_value_t = MIN_FREQ)]
        min_freq: usize,
    },
    /// Draw boxes, labels and captions onto downscaled copies of the frames (visual check).
    Draw {
        dir: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value = "all")]
        split: Split,
        /// Draw every N-th frame.
        #[arg(long, default_value_t = 1)]
        every: usize,
        /// Width of the drawn copies.
        #[arg(long, default_value_t = 640)]
        width: u32,
    },
}

/// Counts of one split.
#[derive(Debug, Serialize, PartialEq)]
pub struct SplitStats {
    pub split: String,
    pub sequences: Vec<u32>,
    pub frames: usize,
    pub captioned_frames: usize,
    /// All boxes incl. tissue.
    pub boxes: usize,
    /// Instrument→tissue edges (one per instrument box).
    pub edges: usize,
    /// Boxes per class name.
    pub classes: std::collections::BTreeMap<String, usize>,
    /// Instrument boxes per interaction name.
    pub interactions: std::collections::BTreeMap<String, usize>,
}

pub fn split_stats(ds: &Dataset, split: &Split) -> SplitStats {
    let mut s = SplitStats {
        split: split.name().to_string(),
        sequences: ds.sequences(),
        frames: ds.frames.len(),
        captioned_frames: ds.frames.iter().filter(|f| f.caption.is_some()).count(),
        boxes: 0,
        edges: 0,
        classes: Default::default(),
        interactions: Default::default(),
    };
    for f in &ds.frames {
        for o in &f.objects {
            s.boxes += 1;
            *s.classes
                .entry(labels::NODE_CLASSES[o.class].to_string())
                .or_default() += 1;
            if !o.is_tissue() {
                s.edges += 1;
                *s.interactions
                    .entry(labels::INTERACTIONS[o.interaction].to_string())
                    .or_default() += 1;
            }
        }
    }
    s
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        DataCommand::Check { dir, split } => {
            let problems = Dataset::check(&dir, &split);
            if problems.is_empty() {
                let ds = Dataset::open(&dir, &split)?;
                println!(
                    "{}: ok ({} frames in {} sequences)",
                    dir.display(),
                    ds.frames.len(),
                    ds.sequences().len()
                );
                Ok(())
            } else {
                for p in &problems {
                    println!("{p}");
                }
                anyhow::bail!("{}: {} problem(s)", dir.display(), problems.len())
            }
        }
        DataCommand::Stats { dir, splits, json } => {
            let mut all = Vec::new();
            for split in &splits {
                let ds = Dataset::open(&dir, split)?;
                all.push(split_stats(&ds, split));
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&all)?);
            } else {
                for s in &all {
                    println!(
                        "split {}: {} sequences {:?}, {} frames ({} captioned), {} boxes, {} edges",
                        s.split,
                        s.sequences.len(),
                        s.sequences,
                        s.frames,
                        s.captioned_frames,
                        s.boxes,
                        s.edges
                    );
                    for (k, v) in &s.classes {
                        println!("  class {k:<30} {v}");
                    }
                    for (k, v) in &s.interactions {
                        println!("  interaction {k:<24} {v}");
                    }
                }
            }
            Ok(())
        }
        DataCommand::Vocab {
            dir,
            out,
            split,
            min_freq,
        } => {
            let ds = Dataset::open(&dir, &split)?;
            let vocab = Vocab::build(
                ds.frames.iter().filter_map(|f| f.caption.as_deref()),
                min_freq,
            );
            vocab.save(&out)?;
            println!("wrote {} tokens to {}", vocab.len(), out.display());
            Ok(())
        }
        DataCommand::Draw {
            dir,
            out,
            split,
            every,
            width,
        } => {
            let ds = Dataset::open(&dir, &split)?;
            std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
            let mut n = 0;
            for f in ds.frames.iter().step_by(every.max(1)) {
                let img = image::open(&f.image_path)
                    .with_context(|| format!("decoding {}", f.image_path.display()))?
                    .to_rgb8();
                let drawn = draw_annotations(&img, &f.objects, f.caption.as_deref(), width);
                let path = out.join(format!("seq{}-{}.png", f.seq, f.name));
                drawn
                    .save(&path)
                    .with_context(|| format!("writing {}", path.display()))?;
                n += 1;
            }
            println!("drew {n} frames into {}", out.display());
            Ok(())
        }
    }
}
