//! The paper crop variant's unit in bf16 — conv → CBS depthwise → bias, residual, ReLU — in
//! row bands, so the conv's f32 output never leaves the cache.
//!
//! Why: done as two passes, the conv writes its whole f32 map (6 × 226² × 64 values, 78 MB, at
//! layer 1 with six crops) and the depthwise reads it back: two trips through DRAM for a map
//! nothing else reads. Here each task takes a strip of one image's rows and walks it in bands of
//! a few rows: the conv computes the band's rows into a small scratch (a few hundred KB, in L2),
//! the depthwise turns them into output rows at once, and the last two conv rows roll over to
//! the next band (the depthwise needs one row above and below). Only a strip's first band
//! recomputes a row its neighbouring strip also computes.
//!
//! Every value is computed as the two passes compute it (the same tiles per pixel, the same
//! depthwise arithmetic), so the answers are bit-identical (`tests/fast_kernels.rs`). Six crops in
//! bf16: 10–25 % faster than the two passes (docs/PERFORMANCE.md, log entry 29).

use candle_core::{bail, Result};
use rayon::prelude::*;

use super::conv::{ConvWeights, SendPtr};
use super::conv_bf16::{Bf16Map, Bf16Outputs, SegmentPlan};
use super::depthwise::DepthwiseWeights;
use super::epilogue::Epilogue;
use super::nhwc::PaddedNhwc;

/// Scratch per task: the band's conv rows, kept well inside a core's 2 MB L2 beside the input
/// rows and weights the conv streams.
const SCRATCH_BYTES: usize = 640 << 10;
/// Strips have at least this many rows (each strip recomputes one or two conv rows).
const MIN_STRIP_ROWS: usize = 16;

/// `act(depthwise(conv(x)) + bias + residual)` from `xb` (the input rounded to bf16), as the
/// maps `outputs` names; the same values as `conv.forward_bf16` (no bias, no epilogue, border 1)
/// followed by `dw.forward_to`.
pub fn forward_bf16_smoothed(conv: &ConvWeights, dw: &DepthwiseWeights, xb: &Bf16Map, ep: Epilogue, out_pad: usize, outputs: Bf16Outputs) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
    let tiles = conv.bf16_tiles()?;
    let (batch, h, w, c, pad) = xb.geometry();
    let (oh, ow) = conv.check_output(batch, h, w, c, pad, Epilogue::default(), 1)?;
    let cout = conv.cout;
    if dw.c != cout {
        bail!("smoothed conv: the depthwise kernel has {} channels, the conv {cout}", dw.c);
    }
    if let Some(r) = ep.residual {
        if (r.batch, r.h, r.w, r.c, r.pad) != (batch, oh, ow, cout, out_pad) {
            bail!("smoothed conv: residual geometry differs from the output's");
        }
    }
    // The conv's (unsmoothed) map as the two-pass path lays it out: border 1. Its segments'
    // output offsets are in that layout; the scratch holds a window of its rows.
    let plan = SegmentPlan::new(conv, xb, (oh, ow, 1));
    let (ohp1, owp1) = (oh + 2, ow + 2);
    let row_len = owp1 * cout;
    // A segment covers at most 16 flat positions, so one chosen for a row range writes at
    // most 15 pixels either side of it: `margin` rows of slack above and below the window.
    let margin = 15usize.div_ceil(owp1);
    let band = (SCRATCH_BYTES / (row_len * 4)).saturating_sub(2 + 2 * margin).clamp(1, oh);
    let scratch_rows = band + 2 + 2 * margin;

    let mut out = outputs.f32().then(|| PaddedNhwc::unfilled(batch, oh, ow, cout, out_pad));
    let mut out16 = outputs.bf16().then(|| Bf16Map::unfilled(batch, oh, ow, cout, out_pad));
    let dst = out.as_mut().map(|u| SendPtr(u.ptr()));
    let dst16 = out16.as_mut().map(|u| SendPtr(u.ptr()));
    let (ohp, owp) = (oh + 2 * out_pad, ow + 2 * out_pad);

    let threads = rayon::current_num_threads().max(1);
    let strips = (4 * threads).div_ceil(batch).min(oh.div_ceil(MIN_STRIP_ROWS)).max(1);
    let per_strip = oh.div_ceil(strips);
    let tasks: Vec<(usize, usize, usize)> = (0..batch).flat_map(|b| (0..oh).step_by(per_strip).map(move |s0| (b, s0, (s0 + per_strip).min(oh)))).collect();
    tasks.into_par_iter().for_each(|(b, s0, s1)| {
        let mut scratch = vec![0f32; scratch_rows * row_len];
        let image = b * ohp1 * row_len;
        let mut y0 = s0;
        while y0 < s1 {
            let y1 = (y0 + band).min(s1);
            // The window: padded conv rows y0 ..= y1 + 1 (image rows y0 - 1 ..= y1), at scratch
            // rows margin .. margin + (y1 - y0) + 2. Rows y0, y0 + 1 rolled over from the band
            // before, except in a strip's first band.
            let top = y0 as isize - margin as isize;
            let first = if y0 == s0 { y0.saturating_sub(1) } else { y0 + 1 };
            let last = (y1 + 1).min(oh);
            if first < last {
                // Flat offsets (in the conv's map) of the first and one past the last interior
                // pixel of image rows first .. last.
                let start = image + ((first + 1) * owp1 + 1) * cout;
                let end = image + (last * owp1 + 1 + ow) * cout;
                let span = plan.rows * cout;
                let lo = plan.segments.partition_point(|s| s.o + span <= start);
                let hi = plan.segments.partition_point(|s| s.o < end);
                let base = image as isize + top * row_len as isize;
                debug_assert!(
                    plan.segments[lo..hi].iter().all(|s| s.o as isize >= base && (s.o + span) as isize <= base + scratch.len() as isize),
                    "a chosen segment writes outside the scratch"
                );
                let window = SendPtr(scratch.as_mut_ptr().wrapping_offset(-base));
                // SAFETY: `tiles` came from `enable_bf16` (AMX checked); the chosen segments
                // write within `margin` rows of rows first .. last, all inside the scratch
                // (`margin`), which is this task's alone.
                unsafe { conv.run_segments(tiles, xb, Epilogue::default(), plan.rows, &plan.segments[lo..hi], Some(window), None) };
            }
            // The depthwise reads the border as zero padding: the side columns (the flat plan
            // writes junk there) and the rows above and below the image.
            for (i, row) in scratch.chunks_exact_mut(row_len).enumerate().skip(margin).take(y1 - y0 + 2) {
                let padded = y0 + i - margin;
                if padded == 0 || padded == ohp1 - 1 {
                    row.fill(0.0);
                } else {
                    row[..cout].fill(0.0);
                    row[row_len - cout..].fill(0.0);
                }
            }
            for y in y0..y1 {
                let src = [0, 1, 2].map(|dy| (margin + y - y0 + dy) * row_len);
                let o = ((b * ohp + y + out_pad) * owp + out_pad) * cout;
                // SAFETY: output row (b, y) is this task's alone (strips do not overlap) and
                // inside both maps.
                unsafe { dw.write_row(&scratch, src, ep, ow, o, dst, dst16) };
            }
            // Roll the window's last two rows (padded y1, y1 + 1) to the top for the next band.
            let from = (margin + y1 - y0) * row_len;
            scratch.copy_within(from..from + 2 * row_len, margin * row_len);
            y0 = y1;
        }
    });
    // SAFETY: every output row of every image was written above (the strips cover 0..oh).
    let out = out.map(|u| unsafe { PaddedNhwc::assume_filled(u, batch, oh, ow, cout, out_pad) });
    let out16 = out16.map(|u| unsafe { Bf16Map::assume_filled(u, batch, oh, ow, cout, out_pad) });
    Ok((out, out16))
}
