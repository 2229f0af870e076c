//! `surgscene report SESSION --data-dir DIR [--format md|html|json]`: a session's report from
//! the server's session log, offline (the server may be running or not: SQLite's WAL lets
//! this read while it writes).

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;

use crate::session::store::Store;
use crate::session::{build_report, html, markdown, Smoothing};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Md,
    Html,
    Json,
}

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The session id (as the client named it).
    pub session: String,
    /// The `--data-dir` the server ran with.
    #[arg(long, env = "SURGSCENE_DATA_DIR")]
    pub data_dir: PathBuf,
    #[arg(long, value_enum, default_value = "md")]
    pub format: Format,
    /// Consecutive processed frames that open an interval.
    #[arg(long, default_value_t = Smoothing::default().open_frames)]
    pub open_frames: usize,
    /// Consecutive processed frames without it that close one.
    #[arg(long, default_value_t = Smoothing::default().close_frames)]
    pub close_frames: usize,
    /// Write here instead of standard output.
    #[arg(long, short)]
    pub output: Option<PathBuf>,
}

/// The rendered report.
pub fn render(a: &Args) -> anyhow::Result<String> {
    let smoothing = Smoothing { open_frames: a.open_frames, close_frames: a.close_frames };
    smoothing.validate(crate::server::sessions::MAX_SMOOTHING_FRAMES).map_err(anyhow::Error::msg)?;
    let store = Store::open_existing_dir(&a.data_dir)?;
    let session = store.session(&a.session)?.ok_or_else(|| anyhow::anyhow!("no session {:?} in {}", a.session, store.location()))?;
    let frames = store.all_frames(&a.session)?;
    // Offline nobody can say whether frames are still arriving.
    let r = build_report(&session, &frames, smoothing, false);
    Ok(match a.format {
        Format::Md => markdown::markdown(&r),
        Format::Html => html::html(&r),
        Format::Json => serde_json::to_string_pretty(&r)? + "\n",
    })
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let text = render(&a)?;
    match &a.output {
        Some(path) => std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?,
        None => std::io::stdout().lock().write_all(text.as_bytes())?,
    }
    Ok(())
}
