//! The report as Markdown (`?format=md`, `surgscene report --format md`): readable in a
//! terminal, pastes into notes and tickets.

use std::fmt::Write;

use super::format::{clock, clock_time, frame_counts, label, md_cell, model, smoothing, spans};
use super::report::SessionReport;

pub fn markdown(r: &SessionReport) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "# Session report: {}\n", md_cell(&r.session));
    let _ = writeln!(o, "| | |\n|---|---|");
    let row = |o: &mut String, k: &str, v: &str| {
        let _ = writeln!(o, "| {k} | {} |", md_cell(v));
    };
    row(&mut o, "Started", r.started_at.as_deref().unwrap_or("—"));
    row(&mut o, "Last frame", r.last_frame_at.as_deref().unwrap_or("—"));
    row(&mut o, "Duration", &format!("{} ({})", clock_time(r.timeline.duration_s), clock(r)));
    row(&mut o, "Live", if r.live { "yes: frames may still arrive" } else { "no" });
    row(&mut o, "Model", &model(r));
    row(&mut o, "Frames", &frame_counts(&r.timeline.frames));
    row(&mut o, "Smoothing", &smoothing(r));
    row(&mut o, "Generated", &r.generated_at);

    let _ = writeln!(o, "\n## Interactions\n");
    if r.timeline.interactions.is_empty() {
        let _ = writeln!(o, "No interaction lasted long enough to form an interval.");
    } else {
        let _ = writeln!(o, "| Instrument | Tissue | Interaction | Start | End | Duration | Frames | Mean confidence |");
        let _ = writeln!(o, "|---|---|---|---|---|---|---|---|");
        for i in &r.timeline.interactions {
            let s = &i.span;
            let _ = writeln!(
                o,
                "| {} | {} | {} | {} (frame {}) | {} (frame {}) | {} | {} | {:.2} |",
                md_cell(&label(&i.instrument)),
                md_cell(&label(&i.tissue)),
                md_cell(&label(&i.interaction)),
                clock_time(s.start_s),
                s.start_frame,
                clock_time(s.end_s),
                s.end_frame,
                clock_time(s.duration_s),
                s.frames,
                i.mean_confidence
            );
        }
    }

    let _ = writeln!(o, "\n## Instruments\n");
    if r.timeline.instruments.is_empty() {
        let _ = writeln!(o, "No instrument was seen.");
    } else {
        let _ = writeln!(o, "| Instrument | On screen | Frames | Spans |");
        let _ = writeln!(o, "|---|---|---|---|");
        for u in &r.timeline.instruments {
            let _ = writeln!(
                o,
                "| {} | {} | {} | {} |",
                md_cell(&label(&u.instrument)),
                clock_time(u.on_screen_s),
                u.frames,
                md_cell(&spans(&u.spans))
            );
        }
    }

    let _ = writeln!(o, "\n## Captions\n");
    if r.timeline.captions.is_empty() {
        let _ = writeln!(o, "No caption was shown long enough to count.");
    } else {
        let _ = writeln!(o, "| From | To | Frames | Caption |");
        let _ = writeln!(o, "|---|---|---|---|");
        for c in &r.timeline.captions {
            let s = &c.span;
            let _ = writeln!(o, "| {} | {} | {} | {} |", clock_time(s.start_s), clock_time(s.end_s), s.frames, md_cell(&c.text));
        }
    }
    o
}
