//! `surgscene experiment paper --out DIR`: the paper's whole study (SPEC §3, §4.8, §5.5, §7.3,
//! §7.6; Tables 1–2) on synthetic SD/TD data, written up as `DIR/RESULTS.md`.
//!
//! The study is a list of ordinary `surgscene` commands (synth, init, train …, see
//! [`plan::steps`]) run in-process through the same parser and code as the command line, so a
//! smoke run and the full study share one code path and RESULTS.md can print every command
//! exactly. Steps whose output already exists are skipped (re-running finishes an interrupted
//! study); each step's wall time is kept in `DIR/timings.json`, each evaluation in
//! `DIR/evals.json`.

pub mod plan;
pub mod results;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;

use crate::cli::train::load_frames;
use crate::model::mtl::MtlModel;
use crate::train::dataset::TrainFrame;
use crate::train::evaluate::{baseline, predict, score, EvalScores};
use plan::{Domain, Plan, Preset};

#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub study: Study,
}

#[derive(Debug, clap::Subcommand)]
pub enum Study {
    /// Tables 1–2 of the paper on synthetic data: CICL extractor, STL heads, task-aware MTL,
    /// MTL-FT, MTL-V, MTL-KD, MTL-KD-FT, each in the UDA and few-shot settings, scored on
    /// the SD and TD validation splits.
    Paper(PaperArgs),
}

#[derive(Debug, Clone, clap::Args)]
pub struct PaperArgs {
    /// Read flag values from a TOML or JSON file (keys = long flag names).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Study folder: data, every stage's run folder, RESULTS.md, results.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Sizes and epochs: `smoke` (seconds, for tests), `small` (about 1.5 h on a busy 2-core CPU),
    /// `full` (the paper's widths, crop variant and epochs; days on a CPU).
    #[arg(long, value_enum, default_value = "small")]
    pub preset: Preset,
    /// Frames per synthetic SD / TD sequence (the paper's sequence numbers are used).
    #[arg(long)]
    pub sd_frames: Option<usize>,
    #[arg(long)]
    pub td_frames: Option<usize>,
    /// Synthetic image size, WxH.
    #[arg(long)]
    pub image_size: Option<String>,
    /// Extractor variant (`crop`: the paper's per-box crops; `frame`: one pass per frame).
    #[arg(long, value_parser = ["crop", "frame"])]
    pub variant: Option<String>,
    /// Model widths (see `surgscene init`).
    #[arg(long)]
    pub base_width: Option<usize>,
    #[arg(long)]
    pub frame_size: Option<String>,
    #[arg(long)]
    pub d_model: Option<usize>,
    #[arg(long)]
    pub readout_hidden: Option<usize>,
    /// Epochs: CICL per period, STL caption, STL graph (D1 and D2 each), every MTL regime.
    #[arg(long)]
    pub epochs_extractor: Option<usize>,
    #[arg(long)]
    pub epochs_caption: Option<usize>,
    #[arg(long)]
    pub epochs_graph: Option<usize>,
    #[arg(long)]
    pub epochs_mtl: Option<usize>,
    /// Learning rate of the MTL regimes (the reference's 7.5e-6 barely moves in a short run).
    #[arg(long)]
    pub lr_mtl: Option<f64>,
    /// Keep every N-th training frame.
    #[arg(long)]
    pub every: Option<usize>,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print the commands of the study and stop.
    #[arg(long)]
    pub dry_run: bool,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    match a.study {
        Study::Paper(p) => paper(p),
    }
}

fn paper(a: PaperArgs) -> anyhow::Result<()> {
    let plan = Plan::resolve(&a)?;
    let steps = plan::steps(&plan);
    if a.dry_run {
        for s in &steps {
            println!("{}", s.command_line());
        }
        return Ok(());
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}: cannot create", a.out.display()))?;
    std::fs::write(a.out.join("plan.json"), serde_json::to_string_pretty(&plan)?)?;
    let timings_path = a.out.join("timings.json");
    let mut timings: BTreeMap<String, f64> = read_json(&timings_path).unwrap_or_default();
    let study_start = Instant::now();
    for (i, s) in steps.iter().enumerate() {
        if a.out.join(&s.output).exists() {
            eprintln!("[{}/{}] {}: done already ({})", i + 1, steps.len(), s.id, s.output.display());
            continue;
        }
        eprintln!("[{}/{}] {}: {}", i + 1, steps.len(), s.id, s.command_line());
        let t = Instant::now();
        let argv: Vec<std::ffi::OsString> = std::iter::once("surgscene".into()).chain(s.argv.iter().map(Into::into)).collect();
        let cli = crate::cli::parse(argv).with_context(|| format!("step {}", s.id))?;
        in_dir(&a.out, || crate::cli::run(cli)).with_context(|| format!("step {} failed: {}", s.id, s.command_line()))?;
        timings.insert(s.id.clone(), t.elapsed().as_secs_f64());
        std::fs::write(&timings_path, serde_json::to_string_pretty(&timings)?)?;
    }
    let evals = evaluate_all(&a.out, &plan)?;
    let text = results::render(&plan, &steps, &evals, &timings);
    std::fs::write(a.out.join("RESULTS.md"), &text)?;
    std::fs::write(a.out.join("results.json"), serde_json::to_string_pretty(&evals)?)?;
    eprintln!(
        "study done in {:.0} s (this invocation): {}",
        study_start.elapsed().as_secs_f64(),
        a.out.join("RESULTS.md").display()
    );
    Ok(())
}

/// Run `f` with `dir` as the working directory (the steps' paths are relative to the study).
fn in_dir<T>(dir: &Path, f: impl FnOnce() -> anyhow::Result<T>) -> anyhow::Result<T> {
    let back = std::env::current_dir()?;
    std::env::set_current_dir(dir).with_context(|| format!("{}: cannot enter", dir.display()))?;
    let r = f();
    std::env::set_current_dir(back)?;
    r
}

fn read_json<T: serde::de::DeserializeOwned>(p: &Path) -> Option<T> {
    serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok()
}

/// Every scored model on each domain's validation split, plus the majority baselines.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Evals {
    /// `<model id>/<sd|td>` → scores.
    pub scores: BTreeMap<String, EvalScores>,
    /// `<sd|td>` → the majority-class / most-frequent-caption baseline (majority taken from
    /// that domain's training split).
    pub baseline: BTreeMap<String, EvalScores>,
    /// Wall time of the evaluations, seconds.
    pub eval_s: f64,
}

fn evaluate_all(out: &Path, plan: &Plan) -> anyhow::Result<Evals> {
    let path = out.join("evals.json");
    let mut evals: Evals = read_json(&path).unwrap_or_default();
    let models = plan::scored_models(plan);
    let t = Instant::now();
    // Every model of the study shares the extractor's input size, so the frames are
    // prepared once per domain with the first model's preprocessing.
    let mut cache: BTreeMap<&'static str, (Vec<TrainFrame>, Vec<TrainFrame>)> = BTreeMap::new();
    for m in &models {
        for d in [Domain::Sd, Domain::Td] {
            let key = format!("{}/{}", m.id, d.key());
            if evals.scores.contains_key(&key) {
                continue;
            }
            let dir = out.join(&m.dir);
            let model = MtlModel::load(&dir, &candle_core::Device::Cpu).with_context(|| format!("model {}", m.id))?;
            if !cache.contains_key(d.key()) {
                let root = out.join(d.data_dir());
                let val = load_frames(&root, d.val_split(), &model, None)?;
                let train = load_frames(&root, d.train_split(), &model, None)?;
                cache.insert(d.key(), (val, train));
            }
            let (val, train) = &cache[d.key()];
            let n = model.config.graph.num_interactions;
            eprintln!("eval {key} ({} frames)", val.len());
            evals.scores.insert(key, score(&predict(&model, val)?, n));
            evals.baseline.entry(d.key().to_string()).or_insert_with(|| baseline(train, val, n));
            std::fs::write(&path, serde_json::to_string_pretty(&evals)?)?;
        }
    }
    evals.eval_s += t.elapsed().as_secs_f64();
    std::fs::write(&path, serde_json::to_string_pretty(&evals)?)?;
    Ok(evals)
}
