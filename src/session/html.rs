//! The report as one self-contained, printable HTML page (`?format=html`): no scripts, fonts,
//! stylesheets or images from anywhere else, so it prints, archives and opens offline. The
//! timeline is inline SVG: one lane per instrument (time on screen) and one per
//! instrument–tissue pair (its interactions, coloured by kind).

use std::collections::BTreeSet;
use std::fmt::Write;

use super::format::{clock, clock_time, frame_counts, html_escape as esc, label, model, smoothing, spans};
use super::report::{SessionReport, Span};
use crate::labels;

/// One colour per interaction class, in `labels::INTERACTIONS` order (Idle never drawn).
const PALETTE: [&str; 13] = [
    "#9e9e9e", "#1f77b4", "#ff7f0e", "#2ca02c", "#17becf", "#d62728", "#8c564b", "#9467bd", "#e377c2", "#bcbd22", "#7f7f7f", "#393b79",
    "#637939",
];

fn colour(interaction: &str) -> &'static str {
    labels::interaction_class(interaction).map(|i| PALETTE[i]).unwrap_or("#444444")
}

const CSS: &str = "
body{font:14px/1.4 system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;color:#111;margin:24px auto;max-width:1100px;padding:0 16px}
h1{font-size:22px;margin:0 0 12px}h2{font-size:17px;margin:24px 0 8px;border-bottom:1px solid #ccc;padding-bottom:2px}
table{border-collapse:collapse;width:100%;margin:4px 0}th,td{border:1px solid #ddd;padding:3px 6px;text-align:left;vertical-align:top}
th{background:#f3f3f3}td.n{text-align:right;font-variant-numeric:tabular-nums}table.meta th{width:140px}
.swatch{display:inline-block;width:12px;height:12px;margin-right:4px;vertical-align:-1px;border-radius:2px}
.legend span{margin-right:14px;white-space:nowrap}svg{width:100%;height:auto;display:block}
.note{color:#555}
@media print{body{margin:0;max-width:none}tr,svg{page-break-inside:avoid}@page{size:A4 landscape;margin:12mm}}
";

pub fn html(r: &SessionReport) -> String {
    let t = &r.timeline;
    let mut o = String::new();
    let _ = write!(
        o,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width,initial-scale=1\">\
         <title>Session report: {id}</title><style>{CSS}</style></head><body>\n<h1>Session report: {id}</h1>\n",
        id = esc(&r.session)
    );
    let _ = writeln!(o, "<table class=\"meta\">");
    for (k, v) in [
        ("Started", r.started_at.clone().unwrap_or_else(|| "—".into())),
        ("Last frame", r.last_frame_at.clone().unwrap_or_else(|| "—".into())),
        ("Duration", format!("{} ({})", clock_time(t.duration_s), clock(r))),
        ("Live", if r.live { "yes: frames may still arrive".into() } else { "no".into() }),
        ("Model", model(r)),
        ("Frames", frame_counts(&t.frames)),
        ("Smoothing", smoothing(r)),
        ("Generated", r.generated_at.clone()),
    ] {
        let _ = writeln!(o, "<tr><th>{k}</th><td>{}</td></tr>", esc(&v));
    }
    let _ = writeln!(o, "</table>");

    let _ = writeln!(o, "<h2>Timeline</h2>");
    o.push_str(&timeline_svg(r));
    let kinds: BTreeSet<&str> = t.interactions.iter().map(|i| i.interaction.as_str()).collect();
    if !kinds.is_empty() {
        let _ = write!(o, "<p class=\"legend\">");
        for k in kinds {
            let _ = write!(o, "<span><i class=\"swatch\" style=\"background:{}\"></i>{}</span>", colour(k), esc(&label(k)));
        }
        let _ = writeln!(o, "<span><i class=\"swatch\" style=\"background:#b0bec5\"></i>instrument on screen</span></p>");
    }

    let _ = writeln!(o, "<h2>Interactions</h2>");
    if t.interactions.is_empty() {
        let _ = writeln!(o, "<p class=\"note\">No interaction lasted long enough to form an interval.</p>");
    } else {
        let _ = writeln!(
            o,
            "<table><tr><th>Instrument</th><th>Tissue</th><th>Interaction</th><th>Start</th><th>End</th><th>Duration</th>\
             <th>Frames</th><th>Mean confidence</th></tr>"
        );
        for i in &t.interactions {
            let s = &i.span;
            let _ = writeln!(
                o,
                "<tr><td>{}</td><td>{}</td><td><i class=\"swatch\" style=\"background:{}\"></i>{}</td><td class=\"n\">{} <span class=\"note\">#{}</span></td>\
                 <td class=\"n\">{} <span class=\"note\">#{}</span></td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{:.2}</td></tr>",
                esc(&label(&i.instrument)),
                esc(&label(&i.tissue)),
                colour(&i.interaction),
                esc(&label(&i.interaction)),
                clock_time(s.start_s),
                s.start_frame,
                clock_time(s.end_s),
                s.end_frame,
                clock_time(s.duration_s),
                s.frames,
                i.mean_confidence
            );
        }
        let _ = writeln!(o, "</table>");
    }

    let _ = writeln!(o, "<h2>Instruments</h2>");
    if t.instruments.is_empty() {
        let _ = writeln!(o, "<p class=\"note\">No instrument was seen.</p>");
    } else {
        let _ = writeln!(o, "<table><tr><th>Instrument</th><th>On screen</th><th>Frames</th><th>Spans</th></tr>");
        for u in &t.instruments {
            let _ = writeln!(
                o,
                "<tr><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td>{}</td></tr>",
                esc(&label(&u.instrument)),
                clock_time(u.on_screen_s),
                u.frames,
                esc(&spans(&u.spans))
            );
        }
        let _ = writeln!(o, "</table>");
    }

    let _ = writeln!(o, "<h2>Captions</h2>");
    if t.captions.is_empty() {
        let _ = writeln!(o, "<p class=\"note\">No caption was shown long enough to count.</p>");
    } else {
        let _ = writeln!(o, "<table><tr><th>From</th><th>To</th><th>Frames</th><th>Caption</th></tr>");
        for c in &t.captions {
            let s = &c.span;
            let _ = writeln!(
                o,
                "<tr><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td>{}</td></tr>",
                clock_time(s.start_s),
                clock_time(s.end_s),
                s.frames,
                esc(&c.text)
            );
        }
        let _ = writeln!(o, "</table>");
    }
    let _ = writeln!(o, "</body></html>");
    o
}

const WIDTH: f64 = 1000.0;
const LABEL_W: f64 = 250.0;
const LANE_H: f64 = 22.0;
const AXIS_H: f64 = 24.0;

/// A lane of the timeline: its label and its bars (span, colour, hover text).
struct Lane {
    label: String,
    bars: Vec<(Span, &'static str, String)>,
}

fn lanes(r: &SessionReport) -> Vec<Lane> {
    let t = &r.timeline;
    let mut out = Vec::new();
    for u in &t.instruments {
        let bars = u.spans.iter().map(|s| (s.clone(), "#b0bec5", format!("{} on screen", label(&u.instrument)))).collect();
        out.push(Lane { label: format!("{} (on screen)", label(&u.instrument)), bars });
    }
    let pairs: BTreeSet<(&str, &str)> = t.interactions.iter().map(|i| (i.instrument.as_str(), i.tissue.as_str())).collect();
    for (inst, tissue) in pairs {
        let bars = t
            .interactions
            .iter()
            .filter(|i| i.instrument == inst && i.tissue == tissue)
            .map(|i| {
                let tip = format!(
                    "{}: {}–{}, confidence {:.2}",
                    label(&i.interaction),
                    clock_time(i.span.start_s),
                    clock_time(i.span.end_s),
                    i.mean_confidence
                );
                (i.span.clone(), colour(&i.interaction), tip)
            })
            .collect();
        out.push(Lane { label: format!("{} → {}", label(inst), label(tissue)), bars });
    }
    out
}

/// A round tick step giving about 8 ticks over `duration` seconds.
fn tick_step(duration: f64) -> f64 {
    const STEPS: [f64; 16] = [0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 900.0, 1800.0, 3600.0];
    STEPS.iter().copied().find(|s| duration / s <= 10.0).unwrap_or(7200.0)
}

fn timeline_svg(r: &SessionReport) -> String {
    let lanes = lanes(r);
    if lanes.is_empty() {
        return "<p class=\"note\">Nothing to draw: no instrument was seen.</p>\n".into();
    }
    let duration = r.timeline.duration_s.max(1e-3);
    let plot_w = WIDTH - LABEL_W - 10.0;
    let x = |s: f64| LABEL_W + s / duration * plot_w;
    let height = AXIS_H + lanes.len() as f64 * LANE_H + 6.0;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {WIDTH} {height}\" role=\"img\" aria-label=\"Timeline of session {}\" font-size=\"12\" font-family=\"system-ui,sans-serif\">",
        esc(&r.session)
    );
    let step = tick_step(duration);
    let mut tick = 0.0;
    while tick <= duration + 1e-9 {
        let tx = x(tick);
        let _ = writeln!(
            o,
            "<line x1=\"{tx:.1}\" y1=\"{AXIS_H}\" x2=\"{tx:.1}\" y2=\"{height}\" stroke=\"#e0e0e0\"/><text x=\"{tx:.1}\" y=\"14\" text-anchor=\"middle\" fill=\"#555\">{}</text>",
            esc(&clock_time(tick))
        );
        tick += step;
    }
    for (n, lane) in lanes.iter().enumerate() {
        let y = AXIS_H + n as f64 * LANE_H;
        let _ = writeln!(
            o,
            "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\" fill=\"#222\">{}</text><line x1=\"{LABEL_W}\" y1=\"{:.1}\" x2=\"{WIDTH}\" y2=\"{:.1}\" stroke=\"#f0f0f0\"/>",
            LABEL_W - 6.0,
            y + LANE_H * 0.68,
            esc(&lane.label),
            y + LANE_H,
            y + LANE_H
        );
        for (span, fill, tip) in &lane.bars {
            // At least 2 px, so a short interval stays visible.
            let w = (x(span.end_s) - x(span.start_s)).max(2.0);
            let _ = writeln!(
                o,
                "<rect class=\"bar\" x=\"{:.1}\" y=\"{:.1}\" width=\"{w:.1}\" height=\"{:.1}\" rx=\"2\" fill=\"{fill}\"><title>{}</title></rect>",
                x(span.start_s),
                y + 3.0,
                LANE_H - 6.0,
                esc(tip)
            );
        }
    }
    o.push_str("</svg>\n");
    o
}
