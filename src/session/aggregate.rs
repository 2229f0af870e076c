//! Frames → timeline: a pure function of the stored frames and the smoothing parameters, so
//! the live server, the offline `report` command and the tests all compute the same report.
//!
//! Frames are put in time order (ties by arrival). Interactions are keyed by (instrument
//! class, tissue class, interaction): two instruments of one class in a frame count once, with
//! the higher confidence. Smoothing runs over processed frames only: a dropped frame says
//! nothing about what happened, so it neither extends nor breaks an interval.

use std::collections::{BTreeMap, BTreeSet, HashMap};

use super::hysteresis::{smooth, Run, Smoothing};
use super::record::{FrameStatus, StoredFrame};
use super::report::{CaptionRange, Clock, FrameCounts, InstrumentUsage, Interval, SmoothingReport, Span, Timeline};
use crate::labels;

/// Interactions that never form an interval.
pub const IGNORED_INTERACTIONS: &[&str] = &["Idle"];

pub fn aggregate(frames: &[StoredFrame], smoothing: Smoothing) -> Timeline {
    let clock = if !frames.is_empty() && frames.iter().all(|f| f.frame.time_ms.is_some()) { Clock::Client } else { Clock::Server };
    let time_ms = |f: &StoredFrame| match clock {
        Clock::Client => f.frame.time_ms.unwrap_or(0.0),
        Clock::Server => f.frame.received_ms as f64,
    };
    let mut order: Vec<&StoredFrame> = frames.iter().collect();
    order.sort_by(|a, b| time_ms(a).total_cmp(&time_ms(b)).then(a.id.cmp(&b.id)));
    let t0 = order.first().map(|f| time_ms(f)).unwrap_or(0.0);
    let seconds: Vec<f64> = order.iter().map(|f| (time_ms(f) - t0) / 1e3).collect();

    // Positions (in `order`) of the processed frames: the smoothing axis.
    let processed: Vec<usize> = (0..order.len()).filter(|&i| order[i].frame.status == FrameStatus::Processed).collect();
    let span_of = |run: &Run| {
        let (a, b) = (processed[run.first], processed[run.last]);
        Span {
            start_s: seconds[a],
            end_s: seconds[b],
            duration_s: seconds[b] - seconds[a],
            start_frame: a,
            end_frame: b,
            start_seq: order[a].frame.seq,
            end_seq: order[b].frame.seq,
            frames: run.hits,
        }
    };

    let interactions = interaction_intervals(&order, &processed, smoothing, &span_of);
    let instruments = instrument_usage(&order, &processed, smoothing, &span_of);
    let captions = caption_ranges(&order, &processed, smoothing, &span_of);

    Timeline {
        clock,
        duration_s: seconds.last().copied().unwrap_or(0.0),
        frames: counts(frames),
        smoothing: SmoothingReport {
            method: "hysteresis".into(),
            params: smoothing,
            unit: "processed_frames".into(),
            ignored_interactions: IGNORED_INTERACTIONS.iter().map(|s| s.to_string()).collect(),
        },
        interactions,
        instruments,
        captions,
    }
}

fn counts(frames: &[StoredFrame]) -> FrameCounts {
    let mut c = FrameCounts::default();
    for f in frames {
        c.seen += 1;
        let reason = f.frame.reason.clone().unwrap_or_else(|| "unknown".into());
        match f.frame.status {
            FrameStatus::Processed => c.processed += 1,
            FrameStatus::Dropped => {
                c.dropped += 1;
                *c.dropped_by_reason.entry(reason).or_default() += 1;
            }
            FrameStatus::Rejected => {
                c.rejected += 1;
                *c.rejected_by_reason.entry(reason).or_default() += 1;
            }
        }
    }
    c
}

fn is_ignored(interaction: &str) -> bool {
    IGNORED_INTERACTIONS.iter().any(|i| i.eq_ignore_ascii_case(interaction))
}

fn interaction_intervals(order: &[&StoredFrame], processed: &[usize], s: Smoothing, span_of: &dyn Fn(&Run) -> Span) -> Vec<Interval> {
    // Per processed frame: key → best confidence.
    type Key = (String, String, String);
    let seen: Vec<HashMap<Key, f64>> = processed
        .iter()
        .map(|&i| {
            let mut m: HashMap<Key, f64> = HashMap::new();
            for e in order[i].frame.edges.iter().filter(|e| !is_ignored(&e.interaction)) {
                let c = m.entry((e.instrument.clone(), e.tissue.clone(), e.interaction.clone())).or_insert(f64::MIN);
                *c = c.max(e.confidence as f64);
            }
            m
        })
        .collect();
    let keys: BTreeSet<&Key> = seen.iter().flat_map(|m| m.keys()).collect();
    let mut out = Vec::new();
    for key in keys {
        for run in smooth(seen.iter().map(|m| m.get(key).copied()), s) {
            out.push(Interval {
                instrument: key.0.clone(),
                tissue: key.1.clone(),
                interaction: key.2.clone(),
                mean_confidence: run.weight_sum / run.hits as f64,
                span: span_of(&run),
            });
        }
    }
    out.sort_by(|a, b| (&a.instrument, &a.tissue, a.span.start_frame).cmp(&(&b.instrument, &b.tissue, b.span.start_frame)));
    out
}

fn instrument_usage(order: &[&StoredFrame], processed: &[usize], s: Smoothing, span_of: &dyn Fn(&Run) -> Span) -> Vec<InstrumentUsage> {
    let is_tissue = |label: &str| labels::node_class(label) == Some(labels::TISSUE);
    let present: Vec<BTreeSet<&str>> =
        processed.iter().map(|&i| order[i].frame.boxes.iter().map(|b| b.label.as_str()).filter(|l| !is_tissue(l)).collect()).collect();
    // First appearance order.
    let mut first: BTreeMap<&str, usize> = BTreeMap::new();
    for (p, set) in present.iter().enumerate() {
        for l in set {
            first.entry(l).or_insert(p);
        }
    }
    let mut names: Vec<(&str, usize)> = first.into_iter().collect();
    names.sort_by_key(|&(l, p)| (p, l));
    names
        .into_iter()
        .map(|(name, _)| {
            let spans: Vec<Span> = smooth(present.iter().map(|set| set.contains(name).then_some(1.0)), s).iter().map(span_of).collect();
            InstrumentUsage {
                instrument: name.to_string(),
                on_screen_s: spans.iter().map(|s| s.duration_s).sum(),
                frames: present.iter().filter(|set| set.contains(name)).count(),
                spans,
            }
        })
        .collect()
}

fn caption_ranges(order: &[&StoredFrame], processed: &[usize], s: Smoothing, span_of: &dyn Fn(&Run) -> Span) -> Vec<CaptionRange> {
    let texts: Vec<Option<&str>> =
        processed.iter().map(|&i| order[i].frame.caption.as_deref().map(str::trim).filter(|t| !t.is_empty())).collect();
    let distinct: BTreeSet<&str> = texts.iter().flatten().copied().collect();
    let mut out: Vec<CaptionRange> = distinct
        .into_iter()
        .flat_map(|text| {
            smooth(texts.iter().map(|t| (*t == Some(text)).then_some(1.0)), s)
                .into_iter()
                .map(move |run| CaptionRange { text: text.to_string(), span: span_of(&run) })
        })
        .collect();
    out.sort_by_key(|c| (c.span.start_frame, c.span.end_frame));
    out
}
