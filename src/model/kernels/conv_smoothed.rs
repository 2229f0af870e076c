//! The paper crop variant's unit — conv → CBS depthwise → bias, residual, ReLU — in row bands,
//! so the conv's f32 output never leaves the cache: in bf16 (the AMX conv) and in f32 (the
//! direct kernel).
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
//! bf16: 10–25 % faster than the two passes (docs/PERFORMANCE.md, log entry 29); f32: log entry 60.

use candle_core::{bail, Result};
use rayon::prelude::*;

use super::buffers::with_scratch;
use super::conv::{ConvWeights, SendPtr};
use super::conv_bf16::{strip_tasks, zero_window_padding, Bf16Map, Bf16Outputs};
use super::nhwc::PaddedNhwc;
use super::segments::{BandRows, SegmentPlan};
use super::depthwise::DepthwiseWeights;
use super::epilogue::{Accumulate, Epilogue};

/// Scratch per task: the band's conv rows, kept well inside a core's 2 MB L2 beside the input
/// rows and weights the conv streams.
const SCRATCH_BYTES: usize = 640 << 10;
/// Weights this large cannot stay in a core's L2 (2 MB) from one band to the next: each band
/// streams all of them from L3 again.
const STREAMED_WEIGHT_BYTES: usize = 2 << 20;
/// The scratch where the weights stream: bands of more rows, so fewer passes over the weights,
/// at the cost of the input rows' and the scratch's room in L2. The paper crop variant's
/// 512-channel layer (4.7 MB of bf16 weights, 28-row maps in 14-row strips) then runs a strip
/// in one band instead of three: its conv + CBS unit ≈ 16 % faster with six crops (9.2 → 7.7
/// ms); 1.5 MB measured the same, bigger bands for 1.2 MB of weights nothing (log entry 85).
const STREAMING_SCRATCH_BYTES: usize = 1152 << 10;

/// The scratch of a band pass over a conv with `weight_bytes` of weights (as its kernel reads
/// them).
fn band_scratch_bytes(weight_bytes: usize) -> usize {
    if weight_bytes > STREAMED_WEIGHT_BYTES {
        STREAMING_SCRATCH_BYTES
    } else {
        SCRATCH_BYTES
    }
}
/// Strips have at least this many rows (each strip recomputes one or two conv rows).
const MIN_STRIP_ROWS: usize = 16;

/// `act(depthwise(conv(x)) + bias + residual)` from `xb` (the input rounded to bf16), as the
/// maps `outputs` names; the same values as `conv.forward_bf16` (no bias, no epilogue, border 1)
/// followed by `dw.forward_to`.
pub fn forward_bf16_smoothed(conv: &ConvWeights, dw: &DepthwiseWeights, xb: &Bf16Map, ep: Epilogue, out_pad: usize, outputs: Bf16Outputs) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
    bf16_bands(conv, dw, xb, ep, out_pad, Dest::New(outputs))
}

/// [`forward_bf16_smoothed`] with `acc` as the residual and the output written over it (a
/// bf16 map of the output's geometry), which it returns: the same bits as a bf16 output with
/// `acc` as a bf16 residual, without a fresh map (`ConvWeights::forward_bf16_onto` says why).
pub fn forward_bf16_smoothed_onto(conv: &ConvWeights, dw: &DepthwiseWeights, xb: &Bf16Map, relu: bool, mut acc: Bf16Map) -> Result<Bf16Map> {
    let out_pad = acc.geometry().4;
    bf16_bands(conv, dw, xb, Epilogue { residual: None, relu }, out_pad, Dest::Onto(&mut acc))?;
    Ok(acc)
}

/// The bands with the AMX conv's rows.
fn bf16_bands(conv: &ConvWeights, dw: &DepthwiseWeights, xb: &Bf16Map, ep: Epilogue, out_pad: usize, dest: Dest<'_>) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
    let tiles = conv.bf16_tiles()?;
    let (batch, h, w, c, pad) = xb.geometry();
    let (oh, ow) = conv.check_output(batch, h, w, c, pad, Epilogue::default(), 1)?;
    let plan = SegmentPlan::new(conv, xb, (oh, ow, 1));
    banded(conv, dw, (batch, oh, ow), ep, out_pad, dest, conv.weight_count() * 2, &|b, rows, top, scratch| {
        // SAFETY: `tiles` are this conv's and `plan` was made for it and `xb`.
        unsafe { conv.run_rows_into(tiles, xb, Epilogue::default(), &plan, b, rows, (oh, ow), top, scratch) }
    })
}

/// Where a banded pass writes: new maps (the forms named), or over a bf16 map that is also
/// the residual.
enum Dest<'a> {
    New(Bf16Outputs),
    Onto(&'a mut Bf16Map),
}

/// Whether [`forward_smoothed`] beats the two passes for `conv` on `x`: only where the conv's
/// f32 map is too large for the caches to keep between the passes (≥ 32 MB) and its weights
/// small enough to stay in L2 while every band re-runs them (≤ 1 MB). In f32 the conv, not the
/// memory traffic, dominates (log entry 60: six crops' layer 1 −3 %, layer 2 −1 %; one crop's
/// layer 1 +4 %, the 512-channel layer of six crops +6 %).
pub fn f32_bands_pay(conv: &ConvWeights, x: &PaddedNhwc) -> bool {
    let Ok((oh, ow)) = conv.out_size(x.h, x.w) else { return false };
    let map_bytes = x.batch * (oh + 2) * (ow + 2) * conv.cout * 4;
    let weight_bytes = conv.weight_count() * 4;
    conv.is_direct() && !conv.uses_winograd(x) && map_bytes >= 32 << 20 && weight_bytes <= 1 << 20
}

/// [`forward_bf16_smoothed`] in f32, on the direct kernel: the same values as `conv.forward`
/// (no epilogue, border 1) followed by `dw.forward_to`. The conv must run on the direct kernel
/// (`ConvWeights::is_direct`).
pub fn forward_smoothed(conv: &ConvWeights, dw: &DepthwiseWeights, x: &PaddedNhwc, ep: Epilogue, out_pad: usize, outputs: Bf16Outputs) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
    let panels = conv.direct_panels()?;
    let (oh, ow) = conv.check_output(x.batch, x.h, x.w, x.c, x.pad, Epilogue::default(), 1)?;
    let plan = conv.direct_plan(x, (oh, ow, 1));
    banded(conv, dw, (x.batch, oh, ow), ep, out_pad, Dest::New(outputs), conv.weight_count() * 4, &|b, rows, top, scratch| {
        // SAFETY: `panels` are this conv's and `plan` was made for it and `x`.
        unsafe { conv.direct_rows_into(panels, x, false, &plan, b, rows, (oh, ow), top, scratch) }
    })
}

/// The bands of both precisions: the conv's rows from `conv_rows`, the depthwise and the
/// epilogue on them, into `dest` (new maps are returned). `weight_bytes`: the conv's weights as
/// its kernel reads them (bf16 or f32).
#[allow(clippy::too_many_arguments)]
fn banded(conv: &ConvWeights, dw: &DepthwiseWeights, (batch, oh, ow): (usize, usize, usize), ep: Epilogue, out_pad: usize, dest: Dest<'_>, weight_bytes: usize, conv_rows: &BandRows<'_>) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
    let cout = conv.cout;
    if dw.c != cout {
        bail!("smoothed conv: the depthwise kernel has {} channels, the conv {cout}", dw.c);
    }
    let residual = match &dest {
        Dest::New(_) => ep.residual.map(|r| r.geometry()),
        Dest::Onto(acc) => Some(acc.geometry()),
    };
    if residual.is_some_and(|g| g != (batch, oh, ow, cout, out_pad)) {
        bail!("smoothed conv: residual geometry differs from the output's");
    }
    // The conv's (unsmoothed) map as the two-pass path lays it out: border 1. Its segments'
    // output offsets are in that layout; the scratch holds a window of its rows.
    let owp1 = ow + 2;
    let row_len = owp1 * cout;
    // A segment covers at most 16 flat positions, so one chosen for a row range writes at
    // most 15 pixels either side of it: `margin` rows of slack above and below the window.
    let margin = 15usize.div_ceil(owp1);
    let scratch_bytes = band_scratch_bytes(weight_bytes);
    let band = (scratch_bytes / (row_len * 4)).saturating_sub(2 + 2 * margin).clamp(1, oh);
    let scratch_rows = band + 2 + 2 * margin;

    let (outputs, onto) = match dest {
        Dest::New(outputs) => (Some(outputs), None),
        Dest::Onto(acc) => (None, Some(SendPtr(acc.as_mut_ptr()))),
    };
    let mut out = outputs.filter(|o| o.f32()).map(|_| PaddedNhwc::unfilled(batch, oh, ow, cout, out_pad));
    let mut out16 = outputs.filter(|o| o.bf16()).map(|_| Bf16Map::unfilled(batch, oh, ow, cout, out_pad));
    let dst = out.as_mut().map(|u| SendPtr(u.ptr()));
    let dst16 = onto.or_else(|| out16.as_mut().map(|u| SendPtr(u.ptr())));
    let accumulate = if onto.is_some() { Accumulate::Onto } else { Accumulate::No };
    let (ohp, owp) = (oh + 2 * out_pad, ow + 2 * out_pad);

    strip_tasks(batch, oh, MIN_STRIP_ROWS).into_par_iter().for_each(|(b, s0, s1)| {
        with_scratch(scratch_rows * row_len, |scratch| {
            let mut y0 = s0;
            while y0 < s1 {
                let y1 = (y0 + band).min(s1);
                // The window: padded conv rows y0 ..= y1 + 1 (image rows y0 - 1 ..= y1), at scratch
                // rows margin .. margin + (y1 - y0) + 2. Rows y0, y0 + 1 rolled over from the band
                // before, except in a strip's first band.
                let top = y0 as isize - margin as isize;
                let first = if y0 == s0 { y0.saturating_sub(1) } else { y0 + 1 };
                let last = (y1 + 1).min(oh);
                conv_rows(b, first..last, top, scratch);
                // The depthwise reads the border as zero padding: the side columns (the flat plan
                // writes junk there) and the rows above and below the image.
                zero_window_padding(scratch, (oh, ow, cout), margin, y0, y1 - y0 + 2);
                for y in y0..y1 {
                    let src = [0, 1, 2].map(|dy| (margin + y - y0 + dy) * row_len);
                    let o = ((b * ohp + y + out_pad) * owp + out_pad) * cout;
                    // SAFETY: output row (b, y) is this task's alone (strips do not overlap) and
                    // inside both maps.
                    unsafe { dw.write_row(scratch, src, ep, accumulate, ow, o, dst, dst16) };
                }
                // Roll the window's last two rows (padded y1, y1 + 1) to the top for the next band.
                let from = (margin + y1 - y0) * row_len;
                scratch.copy_within(from..from + 2 * row_len, margin * row_len);
                y0 = y1;
            }
        });
    });
    // SAFETY: every output row of every image was written above (the strips cover 0..oh).
    let out = out.map(|u| unsafe { PaddedNhwc::assume_filled(u, batch, oh, ow, cout, out_pad) });
    let out16 = out16.map(|u| unsafe { Bf16Map::assume_filled(u, batch, oh, ow, cout, out_pad) });
    Ok((out, out16))
}
