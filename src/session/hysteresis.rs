//! Temporal smoothing of a per-frame yes/no signal (an interaction seen, an instrument on
//! screen, a caption shown): an interval opens only after `open_frames` consecutive frames
//! with it, and closes only after `close_frames` consecutive frames without it. So a one-frame
//! flicker neither splits an interval (if shorter than `close_frames`) nor opens one (if
//! shorter than `open_frames`). An opened interval starts at the first frame of the run that
//! opened it and ends at its last frame with the signal; one still open at the end of the
//! sequence ends at its last frame with the signal.

use serde::{Deserialize, Serialize};

/// Hysteresis parameters, in frames of the sequence being smoothed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Smoothing {
    /// Consecutive frames with the signal needed to open an interval (≥ 1).
    pub open_frames: usize,
    /// Consecutive frames without it needed to close one (≥ 1).
    pub close_frames: usize,
}

impl Default for Smoothing {
    /// 3 to open, 5 to close: at 25 fps a 120 ms blip is ignored and a 200 ms gap closes.
    fn default() -> Self {
        Smoothing { open_frames: 3, close_frames: 5 }
    }
}

impl Smoothing {
    /// Both at least 1 and at most `max`; Err names the offending parameter.
    pub fn validate(&self, max: usize) -> Result<(), String> {
        for (name, v) in [("open_frames", self.open_frames), ("close_frames", self.close_frames)] {
            if v == 0 || v > max {
                return Err(format!("{name} = {v}: must be between 1 and {max}"));
            }
        }
        Ok(())
    }
}

/// One smoothed interval, in positions of the input sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    pub first: usize,
    pub last: usize,
    /// Positions inside [first, last] that had the signal.
    pub hits: usize,
    /// Sum of the signal's weights (confidences) over those positions.
    pub weight_sum: f64,
}

impl Run {
    fn start(at: usize, w: f64) -> Run {
        Run { first: at, last: at, hits: 1, weight_sum: w }
    }
    fn hit(&mut self, at: usize, w: f64) {
        self.last = at;
        self.hits += 1;
        self.weight_sum += w;
    }
}

/// Smooth a signal given per position as `Some(weight)` (present) or `None` (absent).
pub fn smooth(signal: impl IntoIterator<Item = Option<f64>>, s: Smoothing) -> Vec<Run> {
    let (open_frames, close_frames) = (s.open_frames.max(1), s.close_frames.max(1));
    let mut out = Vec::new();
    let mut open: Option<Run> = None;
    let mut candidate: Option<Run> = None;
    let mut absent = 0usize;
    for (at, obs) in signal.into_iter().enumerate() {
        match (obs, open.as_mut()) {
            (Some(w), Some(run)) => {
                run.hit(at, w);
                absent = 0;
            }
            (Some(w), None) => {
                match candidate.as_mut() {
                    Some(c) => c.hit(at, w),
                    None => candidate = Some(Run::start(at, w)),
                }
                if candidate.as_ref().is_some_and(|c| c.hits >= open_frames) {
                    open = candidate.take();
                    absent = 0;
                }
            }
            (None, Some(_)) => {
                absent += 1;
                if absent >= close_frames {
                    out.extend(open.take());
                    absent = 0;
                }
            }
            (None, None) => candidate = None,
        }
    }
    out.extend(open);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn signal(s: &str) -> Vec<Option<f64>> {
        s.chars().map(|c| (c == '#').then_some(1.0)).collect()
    }
    fn spans(s: &str, open_frames: usize, close_frames: usize) -> Vec<(usize, usize, usize)> {
        smooth(signal(s), Smoothing { open_frames, close_frames }).into_iter().map(|r| (r.first, r.last, r.hits)).collect()
    }

    #[test]
    fn opens_only_after_enough_consecutive_frames() {
        assert_eq!(spans("..##..###..", 3, 2), vec![(6, 8, 3)]);
        assert_eq!(spans("#.#.#.#", 2, 5), vec![], "alternating frames never make 2 in a row");
    }

    #[test]
    fn a_gap_shorter_than_close_frames_does_not_split() {
        assert_eq!(spans("####.####", 2, 2), vec![(0, 8, 8)]);
        assert_eq!(spans("####..####", 2, 2), vec![(0, 3, 4), (6, 9, 4)]);
    }

    #[test]
    fn one_frame_settings_follow_the_raw_signal() {
        assert_eq!(spans(".#.##.", 1, 1), vec![(1, 1, 1), (3, 4, 2)]);
    }

    #[test]
    fn an_interval_open_at_the_end_ends_at_its_last_hit() {
        assert_eq!(spans("..####.", 2, 3), vec![(2, 5, 4)]);
    }
}
