//! The two poolings of the ResNets in NHWC: the ImageNet stem's 3×3/2 max-pool (padding 1)
//! and the CIFAR net's global average pool.

use candle_core::{bail, Device, Result, Tensor};
use rayon::prelude::*;

use std::mem::MaybeUninit;

use super::conv::SendPtr;
use super::conv_bf16::{round_to_bf16_into, Bf16Map};
use super::nhwc::PaddedNhwc;
use super::simd::simd_fn;

/// Max-pool 3×3, stride 2, padding 1 of a post-ReLU map (values ≥ 0, so its zero border gives
/// the same maxima as PyTorch's -inf padding).
pub fn max_pool_3x3_s2(x: &PaddedNhwc, out_pad: usize) -> Result<PaddedNhwc> {
    Ok(max_pool_maybe_rounded(x, out_pad, false)?.0)
}

/// [`max_pool_3x3_s2`], and its output rounded to bf16 row by row while the row is in cache
/// (equal to `Bf16Map::from_f32` of it): the ImageNet trunk's first bf16 input.
pub fn max_pool_3x3_s2_and_round(x: &PaddedNhwc, out_pad: usize) -> Result<(PaddedNhwc, Bf16Map)> {
    let (out, rounded) = max_pool_maybe_rounded(x, out_pad, true)?;
    Ok((out, rounded.expect("rounding asked for")))
}

fn max_pool_maybe_rounded(x: &PaddedNhwc, out_pad: usize, round: bool) -> Result<(PaddedNhwc, Option<Bf16Map>)> {
    if x.pad < 1 {
        bail!("fast max-pool: input needs a zero border of at least 1");
    }
    let (oh, ow) = ((x.h - 1) / 2 + 1, (x.w - 1) / 2 + 1);
    let (batch, c) = (x.batch, x.c);
    // Only the borders are zeroed: every interior value is written below.
    let mut out = PaddedNhwc::unfilled(batch, oh, ow, c, out_pad);
    let mut rounded = round.then(|| Bf16Map::unfilled(batch, oh, ow, c, out_pad));
    let dst = SendPtr(out.ptr());
    let dst16 = rounded.as_mut().map(|u| SendPtr(u.ptr()));
    let (ohp, owp) = (oh + 2 * out_pad, ow + 2 * out_pad);
    (0..batch * oh).into_par_iter().for_each(|r| {
        let (b, y) = (r / oh, r % oh);
        let iy = 2 * y + x.pad - 1;
        let src = [0, 1, 2].map(|dy| x.offset(b, iy + dy, x.pad - 1));
        let o = ((b * ohp + y + out_pad) * owp + out_pad) * c;
        // SAFETY: the interior of output row (b, y), in both maps (same layout), is this
        // task's alone and lies inside them; `max_row` writes all of it.
        unsafe {
            let row = std::slice::from_raw_parts_mut(dst.at(o).cast::<MaybeUninit<f32>>(), ow * c);
            max_row(row, &x.data, src, c);
            if let Some(d16) = dst16 {
                let row16 = std::slice::from_raw_parts_mut(d16.at(o).cast::<MaybeUninit<u16>>(), ow * c);
                round_to_bf16_into(row16, std::slice::from_raw_parts(dst.at(o), ow * c));
            }
        }
    });
    // SAFETY: every interior row was written above.
    let out = unsafe { PaddedNhwc::assume_filled(out, batch, oh, ow, c, out_pad) };
    let rounded = rounded.map(|u| unsafe { Bf16Map::assume_filled(u, batch, oh, ow, c, out_pad) });
    Ok((out, rounded))
}

simd_fn! {
    /// One output row: per pixel, per run of up to 16 channels, the maximum of its 9 taps in
    /// registers, written once. `src`: where the three input rows start (at the padded column
    /// left of the first pixel's window) in `x`.
    pub(super) fn max_row(dst: &mut [MaybeUninit<f32>], x: &[f32], src: [usize; 3], c: usize) {
        if c.is_multiple_of(16) {
            // Every run is 16 channels: as fixed-size arrays each tap is one vector maximum.
            // Over runs of run-time length (below) the stem's pool took as long as its conv
            // (log entry 65).
            for (ox, px) in dst.chunks_exact_mut(c).enumerate() {
                for (c0, out) in (0..c).step_by(16).zip(px.chunks_exact_mut(16)) {
                    let mut m = [f32::NEG_INFINITY; 16];
                    for &s in &src {
                        for dx in 0..3 {
                            let o = s + (2 * ox + dx) * c + c0;
                            let a: &[f32; 16] = x[o..o + 16].try_into().expect("16 channels");
                            for i in 0..16 {
                                m[i] = m[i].max(a[i]);
                            }
                        }
                    }
                    for (d, v) in out.iter_mut().zip(m) {
                        d.write(v);
                    }
                }
            }
            return;
        }
        for (ox, px) in dst.chunks_exact_mut(c).enumerate() {
            for c0 in (0..c).step_by(16) {
                let n = (c - c0).min(16);
                let mut m = [f32::NEG_INFINITY; 16];
                for &s in &src {
                    for dx in 0..3 {
                        let o = s + (2 * ox + dx) * c + c0;
                        for (v, a) in m[..n].iter_mut().zip(&x[o..o + n]) {
                            *v = v.max(*a);
                        }
                    }
                }
                for (d, v) in px[c0..c0 + n].iter_mut().zip(&m[..n]) {
                    d.write(*v);
                }
            }
        }
    }
}

/// Mean over the valid pixels: `[B, C]`.
pub fn global_avg_pool(x: &PaddedNhwc, device: &Device) -> Result<Tensor> {
    let c = x.c;
    let mut out = vec![0f32; x.batch * c];
    out.par_chunks_mut(c).enumerate().for_each(|(b, acc)| {
        for y in 0..x.h {
            let o = x.offset(b, y + x.pad, x.pad);
            sum_rows(acc, &x.data[o..o + x.w * c]);
        }
        let n = (x.h * x.w) as f32;
        for v in acc.iter_mut() {
            *v /= n;
        }
    });
    Tensor::from_vec(out, (x.batch, c), device)
}

simd_fn! {
    fn sum_rows(acc: &mut [f32], rows: &[f32]) {
        for px in rows.chunks_exact(acc.len()) {
            for (a, v) in acc.iter_mut().zip(px) {
                *a += *v;
            }
        }
    }
}
