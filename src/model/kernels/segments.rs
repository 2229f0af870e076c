//! How a conv's output pixels are cut into work units (`SegmentPlan`: runs of output pixels
//! whose input windows are evenly spaced, so one A tile or one register block covers them) and
//! into tasks (`SegmentPlan::tasks` by pixels, `channel_split` by output channels). Shared by the
//! bf16 AMX conv (`conv_bf16`, 16-pixel segments) and the direct f32 kernel (`conv_direct`,
//! 12-pixel segments).

use super::conv::ConvWeights;
use super::conv_bf16::{Bf16Map, M_TILE};

/// Where a conv's weight tiles outweigh its input map by 2× or more (the narrow, wide stages:
/// 512 channels at 640×512 have 4.7 MB of weights against a 0.4 MB map), tasks take output
/// channels instead of pixels, as ranges of N tiles (even starts): each task then streams only
/// its share of the weights, once, instead of every task streaming all of them for its rows.
/// Measured alone, one process, alternating (log entry 48): 512→512 at 20×16 −10 to −14 %,
/// 256→512 stride 2 −11 to −18 %; at 1.6× (256 channels at 640×512) nothing, so 2×.
pub(super) fn channel_split(n_tiles: usize, weight_bytes: usize, input_bytes: usize, tasks: usize) -> Option<Vec<std::ops::Range<usize>>> {
    if n_tiles < 4 || weight_bytes < 2 * input_bytes {
        return None;
    }
    let pairs = n_tiles.div_ceil(2);
    let per = pairs.div_ceil(tasks.clamp(1, pairs));
    Some((0..pairs).step_by(per).map(|p0| 2 * p0..(2 * (p0 + per)).min(n_tiles)).collect())
}

/// A run of `SegmentPlan::rows` output pixels computed as one unit (an A tile, or one register
/// block): where its input rows start (values of the input map, kernel row 0) and its first
/// output value.
#[derive(Clone, Copy, Debug)]
pub(super) struct Segment {
    pub(super) a: usize,
    pub(super) o: usize,
    /// Pixels at its start that the segment before it computes too: the last segment of a run
    /// is moved back to end at the run's end. The two must be written by the same task, and a
    /// conv that adds its output onto the map it writes stores only the pixels after these
    /// (`ConvWeights::forward_bf16_onto`), or it would add the residual twice.
    pub(super) redone: usize,
}

impl Segment {
    /// Whether it shares pixels with the segment before it.
    fn tied(&self) -> bool {
        self.redone > 0
    }
}

/// How a conv's output pixels are cut into units: segments of at most `max_rows` pixels (16
/// for the AMX tiles, 12 for the f32 kernel; the figures below are for 16).
///
/// - **Row plan** (any stride): per output row, segments of `min(ow, max_rows)` pixels, the
///   last one moved back to end at the row's end. On narrow maps most of a tile is wasted: 20
///   pixels take two 16-row tiles, a 7-pixel row one 7-row tile.
/// - **Flat plan** (stride 1, input and output borders equal): the input and output padded
///   grids then have the same width, and the window of output pixel `q` (flat padded index)
///   starts at input pixel `q − δ` for one constant `δ`, so consecutive flat positions are
///   consecutive A rows *across* row ends, as in the f32 implicit conv. One run per image from
///   its first to its last interior pixel, cut into 16-pixel segments; the side-border pixels
///   in between get junk, zeroed afterwards (`zero_border`). The 20-pixel rows of
///   640×512's last stage then cost 22/32 of the row plan's tiles.
pub(super) struct SegmentPlan {
    pub(super) segments: Vec<Segment>,
    pub(super) rows: usize,
    pub(super) flat: bool,
}

impl SegmentPlan {
    pub(super) fn new(conv: &ConvWeights, x: &Bf16Map, out: (usize, usize, usize)) -> Self {
        let (batch, h, w, _, pad) = x.geometry();
        Self::with_rows(conv, (batch, h + 2 * pad, w + 2 * pad, pad), out, M_TILE)
    }

    /// The plan for an input map of `(batch, padded height, padded width, border)` (f32 or
    /// bf16: the offsets are in values of either) with segments of at most `max_rows` pixels.
    pub(super) fn with_rows(conv: &ConvWeights, (batch, hp, wp, pad): (usize, usize, usize, usize), (oh, ow, op): (usize, usize, usize), max_rows: usize) -> Self {
        let (cin, cout, s) = (conv.cin, conv.cout, conv.stride);
        let off = pad - conv.padding;
        let (ohp, owp) = (oh + 2 * op, ow + 2 * op);
        let (in_image, out_image) = (hp * wp * cin, ohp * owp * cout);
        let mut segments = Vec::new();
        // Segments of `rows` pixels over `len` consecutive positions from `first`, the last one
        // moved back; `at(q)` gives (A offset, output offset) of position q.
        let mut cut = |first: usize, len: usize, rows: usize, at: &dyn Fn(usize) -> (usize, usize)| {
            let n = len.div_ceil(rows);
            for i in 0..n {
                let q = (first + i * rows).min(first + len - rows);
                let (a, o) = at(q);
                segments.push(Segment { a, o, redone: first + i * rows - q });
            }
        };
        let flat = Self::is_flat(conv, wp, pad, (ow, op));
        if flat {
            // Flat padded positions of image b: output q ↔ input window start q − δ.
            let delta = (op - off) * (owp + 1);
            let first = op * owp + op;
            let len = (op + oh - 1) * owp + op + ow - first;
            let rows = len.min(max_rows);
            for b in 0..batch {
                cut(first, len, rows, &|q| (b * in_image + (q - delta) * cin, b * out_image + q * cout));
            }
            Self { segments, rows, flat }
        } else {
            let rows = ow.min(max_rows);
            for b in 0..batch {
                for oy in 0..oh {
                    cut(0, ow, rows, &|ox| {
                        let a = b * in_image + ((oy * s + off) * wp + ox * s + off) * cin;
                        (a, b * out_image + ((oy + op) * owp + ox + op) * cout)
                    });
                }
            }
            Self { segments, rows, flat }
        }
    }

    /// Whether `with_rows` makes a flat plan for an input `wp` padded pixels wide with border
    /// `pad` and an output `ow` pixels wide with border `op`: stride 1, and the two padded grids
    /// of one width.
    pub(super) fn is_flat(conv: &ConvWeights, wp: usize, pad: usize, (ow, op): (usize, usize)) -> bool {
        conv.stride == 1 && pad == op && wp == ow + 2 * op
    }

    /// The segments that cover output rows `rows` of image `b` of the border-1 map this plan
    /// was made for (`cout` channels, `(oh, ow)` interior pixels), and the offset in that map
    /// of a window of `window_len` values that starts at its padded row `top` (it may start
    /// above the image: the banded passes keep slack rows, since a segment may write up to
    /// `rows − 1` pixels either side of the rows it was chosen for). Panics if a chosen segment
    /// would write outside the window.
    pub(super) fn rows_in_window(&self, cout: usize, b: usize, rows: std::ops::Range<usize>, (oh, ow): (usize, usize), top: isize, window_len: usize) -> (&[Segment], isize) {
        let (owp1, row_len) = (ow + 2, (ow + 2) * cout);
        let image = b * (oh + 2) * row_len;
        let base = image as isize + top * row_len as isize;
        if rows.is_empty() {
            return (&[], base);
        }
        // Flat offsets of the first and one past the last interior pixel of those rows.
        let start = image + ((rows.start + 1) * owp1 + 1) * cout;
        let end = image + (rows.end * owp1 + 1 + ow) * cout;
        let span = self.rows * cout;
        let segs = &self.segments[self.segments.partition_point(|s| s.o + span <= start)..self.segments.partition_point(|s| s.o < end)];
        // Segments are in output order, so the first and the last bound all of them.
        if let (Some(f), Some(l)) = (segs.first(), segs.last()) {
            assert!(
                f.o as isize >= base && (l.o + span) as isize <= base + window_len as isize,
                "conv: rows {rows:?} need more of the map than the scratch window holds"
            );
        }
        (segs, base)
    }

    /// About `n` tasks of consecutive segments (an even number each, so pairs stay within a
    /// task), never separating a tied segment from the one before it.
    pub(super) fn tasks(&self, n: usize) -> Vec<&[Segment]> {
        let per = self.segments.len().div_ceil(n.max(1)).next_multiple_of(2).max(2);
        let mut out = Vec::with_capacity(n + 1);
        let mut rest = &self.segments[..];
        while !rest.is_empty() {
            let mut take = per.min(rest.len());
            while take < rest.len() && rest[take].tied() {
                take += 1;
            }
            let (task, tail) = rest.split_at(take);
            out.push(task);
            rest = tail;
        }
        out
    }
}

/// `rows(b, rows, top, window)`: a conv's output rows `rows` of image `b` into a window of its
/// border-1 map from padded row `top` on — what the banded passes (`conv_smoothed`,
/// `conv_pooled`) ask of the bf16 or the f32 kernel.
pub(super) type BandRows<'a> = dyn Fn(usize, std::ops::Range<usize>, isize, &mut [f32]) + Sync + 'a;

#[cfg(test)]
mod tests {
    use candle_core::{Device, Tensor};

    use super::*;

    /// Channel tasks cover every output tile once, start on even tiles (pairs stay together),
    /// and are used only where the weights are at least twice the input map.
    #[test]
    fn channel_split_covers_every_tile_once_in_pairs() {
        assert_eq!(channel_split(32, 4 << 20, 1 << 20, 8).map(|r| r.len()), Some(8));
        for (n_tiles, tasks) in [(32, 8), (17, 8), (4, 8), (5, 2), (9, 1), (16, 3)] {
            let ranges = channel_split(n_tiles, 2, 1, tasks).expect("weights ≥ 2× the input");
            assert!(ranges.len() <= tasks.max(1), "{n_tiles} tiles, {tasks} tasks: {ranges:?}");
            let mut next = 0;
            for r in &ranges {
                assert!(r.start == next && r.start % 2 == 0 && r.end > r.start, "{n_tiles} tiles, {tasks} tasks: {ranges:?}");
                next = r.end;
            }
            assert_eq!(next, n_tiles, "{n_tiles} tiles, {tasks} tasks: {ranges:?}");
        }
        assert!(channel_split(32, 3, 2, 8).is_none(), "weights under 2× the input: rows split");
        assert!(channel_split(3, 100, 1, 8).is_none(), "fewer than 4 tiles: rows split");
    }

    /// Every interior output value of every image is in some segment, the flat plan is taken
    /// exactly where the grids line up, and no task separates a tied segment from the one
    /// before it.
    #[test]
    fn segment_plans_cover_every_output_pixel_and_keep_overlaps_in_one_task() {
        for (batch, h, w, stride, in_pad, out_pad) in [(3, 7, 7, 1, 1, 1), (2, 20, 16, 1, 1, 1), (1, 9, 37, 1, 1, 0), (2, 17, 35, 2, 1, 1), (2, 2, 3, 1, 1, 1)] {
            let wt = Tensor::zeros((16, 16, 3, 3), candle_core::DType::F32, &Device::Cpu).unwrap();
            let conv = ConvWeights::from_oihw(&wt, None, stride, 1).unwrap();
            let x = Bf16Map::zeros(batch, h, w, 16, in_pad);
            let (oh, ow) = conv.out_size(h, w).unwrap();
            let plan = SegmentPlan::new(&conv, &x, (oh, ow, out_pad));
            assert_eq!(plan.flat, stride == 1 && in_pad == out_pad, "{batch}×{h}×{w} stride {stride}");
            let (ohp, owp) = (oh + 2 * out_pad, ow + 2 * out_pad);
            let mut covered = vec![false; batch * ohp * owp];
            // Past each segment's redone pixels every position is written once (what an
            // accumulating conv relies on).
            let mut written_once = vec![0u8; batch * ohp * owp];
            for sgm in &plan.segments {
                for i in 0..plan.rows {
                    covered[sgm.o / 16 + i] = true;
                }
                for i in sgm.redone..plan.rows {
                    written_once[sgm.o / 16 + i] += 1;
                }
            }
            assert!(written_once.iter().zip(&covered).all(|(&n, &c)| n == u8::from(c)), "{batch}×{h}×{w} stride {stride}: a pixel past the redone ones is written twice, or a covered one never");
            for b in 0..batch {
                for y in 0..oh {
                    for xx in 0..ow {
                        assert!(covered[(b * ohp + y + out_pad) * owp + xx + out_pad], "pixel ({b}, {y}, {xx}) of {h}×{w} not computed");
                    }
                }
            }
            for n in [1, 2, 3, 8] {
                let tasks = plan.tasks(n);
                assert_eq!(tasks.iter().map(|t| t.len()).sum::<usize>(), plan.segments.len());
                assert!(tasks.iter().all(|t| !t[0].tied()), "a task starts with a tied segment ({h}×{w}, {n} tasks)");
            }
        }
    }
}
