//! The ImageNet stem — 7×7/2 conv + bias + ReLU → 3×3/2 max-pool — in row bands, so the
//! stem's f32 map never leaves the cache: in bf16 (the AMX conv) and in f32 (the direct kernel).
//!
//! Why: done as two passes, the stem writes its whole f32 map (at 640×512 paper widths 320 ×
//! 256 × 64 values, 21 MB) and the max-pool reads it back, for a map nothing else reads. Here
//! each task takes a strip of one image's pool rows and walks it in bands: the conv computes the
//! band's stem rows into a small scratch (in L2), the pool turns every two of them into an
//! output row at once, and the band's last stem row rolls over to the next band (pool row `y`
//! reads padded stem rows `2y ..= 2y + 2`). Only a strip's first band recomputes a stem row its
//! neighbouring strip also computes.
//!
//! Every value is computed as the two passes compute it (the same tiles per pixel, the same
//! maxima, the same rounding), so the answers are bit-identical (`tests/fast_kernels.rs`).

use candle_core::Result;
use rayon::prelude::*;

use std::mem::MaybeUninit;

use super::buffers::with_scratch;
use super::conv::{ConvWeights, SendPtr};
use super::conv_bf16::{round_to_bf16_into, strip_tasks, zero_window_padding, Bf16Map, Bf16Outputs};
use super::segments::{BandRows, SegmentPlan};
use super::epilogue::Epilogue;
use super::nhwc::PaddedNhwc;
use super::pool::max_row;

/// Scratch per task: the band's stem rows, kept well inside a core's 2 MB L2 beside the input
/// rows and weights the conv streams.
const SCRATCH_BYTES: usize = 640 << 10;
/// Strips have at least this many pool rows (each strip recomputes one stem row).
const MIN_STRIP_ROWS: usize = 8;

/// `max_pool_3x3_s2(conv(x) with ep)` from `xb` (the input rounded to bf16), as the maps
/// `outputs` names (the bf16 trunk's first block reads only the rounded one): the same values as
/// `conv.forward_bf16_to` (f32 output, border 1) followed by `pool::max_pool_3x3_s2[_and_round]`.
/// `ep` must not add a residual (the stem has none).
pub fn forward_bf16_pooled(conv: &ConvWeights, xb: &Bf16Map, ep: Epilogue, out_pad: usize, outputs: Bf16Outputs) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
    if ep.residual.is_some() {
        candle_core::bail!("pooled conv: the stem takes no residual");
    }
    let tiles = conv.bf16_tiles()?;
    let (batch, h, w, c, pad) = xb.geometry();
    // The stem's map as the two-pass path lays it out (border 1, which the pool reads as its
    // zero padding: post-ReLU values are ≥ 0). Its segments' output offsets are in that layout;
    // the scratch holds a window of its rows.
    let (oh, ow) = conv.check_output(batch, h, w, c, pad, ep, 1)?;
    let plan = SegmentPlan::new(conv, xb, (oh, ow, 1));
    banded(conv, (batch, oh, ow), out_pad, outputs, &|b, rows, top, scratch| {
        // SAFETY: `tiles` are this conv's and `plan` was made for it and `xb`.
        unsafe { conv.run_rows_into(tiles, xb, ep, &plan, b, rows, (oh, ow), top, scratch) }
    })
}

/// [`forward_bf16_pooled`] in f32, on the direct kernel: the same values as `conv.forward`
/// (border 1) followed by `pool::max_pool_3x3_s2[_and_round]`. The conv must run on the direct
/// kernel (`ConvWeights::is_direct`).
pub fn forward_pooled(conv: &ConvWeights, x: &PaddedNhwc, ep: Epilogue, out_pad: usize, outputs: Bf16Outputs) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
    if ep.residual.is_some() {
        candle_core::bail!("pooled conv: the stem takes no residual");
    }
    let panels = conv.direct_panels()?;
    let (oh, ow) = conv.check_output(x.batch, x.h, x.w, x.c, x.pad, ep, 1)?;
    let plan = conv.direct_plan(x, (oh, ow, 1));
    banded(conv, (x.batch, oh, ow), out_pad, outputs, &|b, rows, top, scratch| {
        // SAFETY: `panels` are this conv's and `plan` was made for it and `x`.
        unsafe { conv.direct_rows_into(panels, x, ep.relu, &plan, b, rows, (oh, ow), top, scratch) }
    })
}

/// The bands of both precisions: the stem's rows from `conv_rows`, pooled into the maps
/// `outputs` names.
fn banded(conv: &ConvWeights, (batch, oh, ow): (usize, usize, usize), out_pad: usize, outputs: Bf16Outputs, conv_rows: &BandRows<'_>) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
    let cout = conv.cout;
    let owp1 = ow + 2;
    let row_len = owp1 * cout;
    let (ph, pw) = ((oh - 1) / 2 + 1, (ow - 1) / 2 + 1);
    // A segment covers at most 16 flat positions, so one chosen for a row range writes at most
    // 15 pixels either side of it: `margin` rows of slack above and below the window.
    let margin = 15usize.div_ceil(owp1);
    let band = ((SCRATCH_BYTES / (row_len * 4)).saturating_sub(1 + 2 * margin) / 2).clamp(1, ph);
    let scratch_rows = 2 * band + 1 + 2 * margin;

    let mut out = outputs.f32().then(|| PaddedNhwc::unfilled(batch, ph, pw, cout, out_pad));
    let mut out16 = outputs.bf16().then(|| Bf16Map::unfilled(batch, ph, pw, cout, out_pad));
    let dst = out.as_mut().map(|u| SendPtr(u.ptr()));
    let dst16 = out16.as_mut().map(|u| SendPtr(u.ptr()));
    let (php, pwp) = (ph + 2 * out_pad, pw + 2 * out_pad);

    strip_tasks(batch, ph, MIN_STRIP_ROWS).into_par_iter().for_each(|(b, s0, s1)| {
        with_scratch(scratch_rows * row_len, |scratch| {
            // A pool row in f32 on its way to the bf16 map, where the f32 map is not kept.
            let mut pooled = if dst.is_none() { vec![MaybeUninit::<f32>::uninit(); pw * cout] } else { Vec::new() };
            let mut y0 = s0;
            while y0 < s1 {
                let y1 = (y0 + band).min(s1);
                // The window: padded stem rows 2·y0 ..= 2·y1 (image rows 2·y0 − 1 ..= 2·y1 − 1), at
                // scratch rows margin .. margin + 2·(y1 − y0) + 1. Row 2·y0 rolled over from the band
                // before, except in a strip's first band.
                let top = (2 * y0) as isize - margin as isize;
                let first = if y0 == s0 { (2 * y0).saturating_sub(1) } else { 2 * y0 };
                let last = (2 * y1).min(oh);
                conv_rows(b, first..last, top, scratch);
                // The pool reads the border as zero padding: the side columns and the rows above
                // and below the image.
                zero_window_padding(scratch, (oh, ow, cout), margin, 2 * y0, 2 * (y1 - y0) + 1);
                for y in y0..y1 {
                    let src = [0, 1, 2].map(|dy| (margin + 2 * (y - y0) + dy) * row_len);
                    let o = ((b * php + y + out_pad) * pwp + out_pad) * cout;
                    // SAFETY: output row (b, y) is this task's alone (strips do not overlap) and its
                    // interior lies inside both maps (same layout); `max_row` writes all of it.
                    let row = match dst {
                        Some(d) => unsafe { std::slice::from_raw_parts_mut(d.at(o).cast::<MaybeUninit<f32>>(), pw * cout) },
                        None => &mut pooled[..],
                    };
                    max_row(row, scratch, src, cout);
                    if let Some(d16) = dst16 {
                        // SAFETY: `max_row` wrote every value of `row`; the bf16 row as above.
                        unsafe {
                            let row16 = std::slice::from_raw_parts_mut(d16.at(o).cast::<MaybeUninit<u16>>(), pw * cout);
                            round_to_bf16_into(row16, std::slice::from_raw_parts(row.as_ptr().cast::<f32>(), pw * cout));
                        }
                    }
                }
                // Roll the window's last row (padded 2·y1) to the top for the next band.
                let from = (margin + 2 * (y1 - y0)) * row_len;
                scratch.copy_within(from..from + row_len, margin * row_len);
                y0 = y1;
            }
        });
    });
    // SAFETY: every output row of every image was written above (the strips cover 0..ph).
    let out = out.map(|u| unsafe { PaddedNhwc::assume_filled(u, batch, ph, pw, cout, out_pad) });
    let out16 = out16.map(|u| unsafe { Bf16Map::assume_filled(u, batch, ph, pw, cout, out_pad) });
    Ok((out, out16))
}
