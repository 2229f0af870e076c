//! `surgscene infer`: one frame + its boxes → the Report, as JSON or a readable summary.

use std::path::PathBuf;

use anyhow::Context;
use candle_core::Device;

use crate::model::mtl::{default_weights_dir, MtlModel};
use crate::protocol::{BoxInput, Report};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// Weights folder (default: the bundled `weights/`).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// The frame (PNG, JPEG or binary PPM).
    #[arg(long)]
    pub image: PathBuf,
    /// JSON array `[{"label": "kidney", "box": [xmin, ymin, xmax, ymax]}, …]`, inclusive pixels.
    #[arg(long)]
    pub boxes: PathBuf,
    /// Output format.
    #[arg(long, value_parser = ["json", "text"], default_value = "json")]
    pub format: String,
    /// Beam size (default: the model's, 5).
    #[arg(long)]
    pub beam_size: Option<usize>,
    /// Maximum caption length in tokens (default: the model's, 20).
    #[arg(long)]
    pub max_len: Option<usize>,
}

pub fn read_boxes(path: &std::path::Path) -> anyhow::Result<Vec<BoxInput>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    serde_json::from_str(&text).with_context(|| {
        format!("{}: expected a JSON array of {{\"label\": name, \"box\": [xmin, ymin, xmax, ymax]}}", path.display())
    })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let dir = args.weights.clone().unwrap_or_else(default_weights_dir);
    let mut model = MtlModel::load(&dir, &Device::Cpu)?;
    if let Some(b) = args.beam_size {
        model.config.caption.beam_size = b;
    }
    if let Some(m) = args.max_len {
        model.config.caption.max_steps = m;
    }
    let t = std::time::Instant::now();
    let image = image::open(&args.image).with_context(|| format!("{}: cannot decode the image", args.image.display()))?.to_rgb8();
    let decode_ms = t.elapsed().as_secs_f64() * 1e3;
    let boxes = read_boxes(&args.boxes)?;
    let mut report = model.infer(&image, &boxes).map_err(|e| anyhow::anyhow!("{}: {e}", args.boxes.display()))?;
    report.timings_ms.insert("decode".into(), decode_ms);
    match args.format.as_str() {
        "text" => print!("{}", summary(&report)),
        _ => println!("{}", serde_json::to_string_pretty(&report)?),
    }
    Ok(())
}

/// A readable one-screen summary of a report.
pub fn summary(r: &Report) -> String {
    let mut s = format!("caption: {}\n", r.caption);
    for e in &r.edges {
        s += &format!(
            "  {} -> {}: {} ({:.1}%)\n",
            r.nodes[e.subject].label,
            r.nodes[e.object].label,
            e.label,
            100.0 * e.score
        );
    }
    for n in &r.notes {
        s += &format!("note: {n}\n");
    }
    let t: Vec<String> = r.timings_ms.iter().map(|(k, v)| format!("{k} {v:.1} ms")).collect();
    s += &format!("timings: {}\n", t.join(", "));
    s
}
