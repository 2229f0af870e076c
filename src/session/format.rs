//! Small text helpers both renderers share: times, counts, escaping.

use super::report::{FrameCounts, SessionReport, Span};

/// `75.25` s → `1:15.25`; under a minute `9.50 s`.
pub fn clock_time(s: f64) -> String {
    if s < 60.0 {
        return format!("{s:.2} s");
    }
    let m = (s / 60.0).floor();
    format!("{}:{:05.2}", m as u64, s - m * 60.0)
}

/// An instrument's on-screen spans: `0.00 s–4.50 s, 1:02.00–1:10.25`.
pub fn spans(spans: &[Span]) -> String {
    spans.iter().map(|s| format!("{}–{}", clock_time(s.start_s), clock_time(s.end_s))).collect::<Vec<_>>().join(", ")
}

/// `300 seen · 290 processed · 8 dropped (superseded 8) · 2 rejected (invalid_image 2)`.
pub fn frame_counts(c: &FrameCounts) -> String {
    let by = |m: &std::collections::BTreeMap<String, u64>| {
        if m.is_empty() {
            String::new()
        } else {
            format!(" ({})", m.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", "))
        }
    };
    format!(
        "{} seen · {} processed · {} dropped{} · {} rejected{}",
        c.seen,
        c.processed,
        c.dropped,
        by(&c.dropped_by_reason),
        c.rejected,
        by(&c.rejected_by_reason)
    )
}

pub fn smoothing(r: &SessionReport) -> String {
    let s = &r.timeline.smoothing;
    let ignored =
        if s.ignored_interactions.is_empty() { String::new() } else { format!("; ignored: {}", s.ignored_interactions.join(", ")) };
    format!(
        "{}: an interval opens after {} consecutive and closes after {} consecutive processed frames{}",
        s.method, s.params.open_frames, s.params.close_frames, ignored
    )
}

pub fn clock(r: &SessionReport) -> &'static str {
    match r.timeline.clock {
        super::report::Clock::Client => "client frame times",
        super::report::Clock::Server => "server receive times",
    }
}

pub fn model(r: &SessionReport) -> String {
    r.model.as_ref().map(|m| format!("{} (weights {})", m.name, m.weights_hash)).unwrap_or_else(|| "—".into())
}

/// Node labels read better with spaces: `bipolar_forceps` → `bipolar forceps`.
pub fn label(s: &str) -> String {
    s.replace('_', " ")
}

pub fn html_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// A Markdown table cell: no pipes or line breaks can escape it.
pub fn md_cell(s: &str) -> String {
    s.replace('\\', "\\\\").replace('|', "\\|").replace(['\n', '\r'], " ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_and_escapes() {
        assert_eq!(clock_time(9.5), "9.50 s");
        assert_eq!(clock_time(75.25), "1:15.25");
        assert_eq!(html_escape("<b a=\"1\">&'"), "&lt;b a=&quot;1&quot;&gt;&amp;&#39;");
        assert_eq!(md_cell("a|b\nc"), "a\\|b c");
    }
}
