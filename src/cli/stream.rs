//! `surgscene stream`: the reference live-stream client. Sends a folder of frames (a synthetic
//! or EndoVis18 sequence) over `/v1/stream` as a live source, prints one line per answered frame
//! (latency, outcome) and a summary (p50/p95/p99/max, processed, dropped by reason).

use std::path::PathBuf;

use anyhow::Context;
use futures::StreamExt;

use crate::client::frames::{self, BoxesFrom};
use crate::client::stream::{stream_url, FrameResult, Outcome, Pacing, StreamClient, StreamTarget};

#[derive(Debug, clap::Args)]
pub struct Args {
    /// The server, e.g. http://127.0.0.1:8080.
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub server: String,
    /// Folder of PNG/JPEG/PPM frames (or an EndoVis18/TORS sequence folder with left_frames/ or resized_frames/).
    #[arg(long)]
    pub frames: PathBuf,
    /// Where boxes come from: per-frame annotation XML (`<stem>.xml` beside the image or in ../xml/)
    /// or JSON (`<stem>.json` beside it or in ../boxes/). Default: XML when present, else JSON.
    #[arg(long, value_enum)]
    pub boxes_from: Option<BoxesFrom>,
    /// Send at this rate like a live camera (the server drops what it cannot keep up with).
    /// Without it, each frame waits for the previous answer.
    #[arg(long)]
    pub fps: Option<f64>,
    /// Session name, so `/v1/sessions/{id}/watch` (the dashboard) shows this stream.
    #[arg(long)]
    pub session: Option<String>,
    /// API key (Authorization: Bearer).
    #[arg(long, env = "SURGSCENE_API_KEY")]
    pub api_key: Option<String>,
    /// Send the folder this many times (seq numbers continue).
    #[arg(long, default_value_t = 1)]
    pub repeat: usize,
    /// Print the summary as JSON on stdout (per-frame lines go to stderr).
    #[arg(long)]
    pub json: bool,
    /// No per-frame lines.
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(fps) = args.fps {
        anyhow::ensure!(fps.is_finite() && fps > 0.0, "--fps must be a positive number (got {fps})");
    }
    anyhow::ensure!(args.repeat >= 1, "--repeat must be at least 1");
    let url = stream_url(&args.server)?;
    let files = frames::list_frames(&args.frames, args.boxes_from)?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async move {
        let target = StreamTarget { url: url.clone(), token: args.api_key.clone(), session: args.session.clone() };
        let client = StreamClient::connect(&target).await?;
        let model = client.ready()["model"]["name"].as_str().unwrap_or("?").to_string();
        eprintln!("streaming {} frames from {} to {url} (model {model}){}", files.len() * args.repeat, args.frames.display(), match args.fps {
            Some(f) => format!(" at {f} fps"),
            None => " in lock-step".into(),
        });
        let pacing = args.fps.map_or(Pacing::Lockstep, Pacing::Fps);
        let total = files.len() * args.repeat;
        let stream = futures::stream::iter((0..total).map(move |i| files[i % files.len()].clone())).then(|f| async move { frames::load(&f).await }).boxed();
        let stop = async {
            let _ = tokio::signal::ctrl_c().await;
        };
        let (json, quiet) = (args.json, args.quiet);
        let summary = client
            .play(stream, pacing, 0, stop, |r| {
                if quiet {
                    return;
                }
                let line = frame_line(r);
                if json {
                    eprintln!("{line}");
                } else {
                    println!("{line}");
                }
            })
            .await
            .context("streaming")?;
        if json {
            println!("{}", serde_json::to_string_pretty(&summary)?);
        } else {
            print!("{}", summary.to_text());
        }
        if let Some(c) = &summary.closed {
            anyhow::bail!("the server closed the stream ({} {}) with {} frames unanswered", c.code, c.reason, summary.unanswered);
        }
        if summary.unanswered > 0 {
            anyhow::bail!("{} frames were not answered", summary.unanswered);
        }
        if summary.errors_total() > 0 {
            anyhow::bail!("{} frames were refused with an error (see the lines above)", summary.errors_total());
        }
        Ok(())
    })
}

/// `seq 12  frame012.png  report  153.2 ms (server 140.1)  bipolar forceps … tissue`
fn frame_line(r: &FrameResult) -> String {
    let head = format!("seq {:>5}  {:<16} {:>8.1} ms", r.seq, r.name, r.latency_ms);
    match &r.outcome {
        Outcome::Report(rep) => {
            let server = rep.timings_ms.get("total").map_or(String::new(), |t| format!(" (server {t:.1})"));
            format!("{head}{server}  report   {}", rep.caption)
        }
        Outcome::Dropped { reason } => format!("{head}  dropped  {reason}"),
        Outcome::Error { code, message, field } => {
            let at = field.as_deref().map_or(String::new(), |f| format!(" at {f}"));
            format!("{head}  error    {code}{at}: {message}")
        }
    }
}
