//! The two poolings of the ResNets in NHWC: the ImageNet stem's 3×3/2 max-pool (padding 1)
//! and the CIFAR net's global average pool.

use candle_core::{bail, Device, Result, Tensor};
use rayon::prelude::*;

use super::conv_bf16::{bf16_rows, round_to_bf16, Bf16Map};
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
    let mut out = PaddedNhwc::zeros(x.batch, oh, ow, x.c, out_pad);
    let (c, ohp) = (x.c, out.hp());
    let row_len = out.wp() * c;
    let mut rounded = round.then(|| Bf16Map::zeros(x.batch, oh, ow, x.c, out_pad));
    let rows16 = bf16_rows(rounded.as_mut(), row_len, out.data.len() / row_len);
    out.data.par_chunks_mut(row_len).zip(rows16.into_par_iter()).enumerate().for_each(|(r, (row, row16))| {
        let (b, y) = (r / ohp, r % ohp);
        if y < out_pad || y >= out_pad + oh {
            return;
        }
        let iy = 2 * (y - out_pad) + x.pad - 1;
        let src = [0, 1, 2].map(|dy| x.offset(b, iy + dy, x.pad - 1));
        let dst = &mut row[out_pad * c..(out_pad + ow) * c];
        max_row(dst, &x.data, src, c);
        if let Some(row16) = row16 {
            round_to_bf16(&mut row16[out_pad * c..(out_pad + ow) * c], dst);
        }
    });
    Ok((out, rounded))
}

simd_fn! {
    fn max_row(dst: &mut [f32], x: &[f32], src: [usize; 3], c: usize) {
        for (ox, px) in dst.chunks_exact_mut(c).enumerate() {
            px.fill(f32::NEG_INFINITY);
            for &s in &src {
                for dx in 0..3 {
                    let o = s + (2 * ox + dx) * c;
                    for (v, a) in px.iter_mut().zip(&x[o..o + c]) {
                        *v = v.max(*a);
                    }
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
