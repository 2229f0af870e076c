//! The CBS depthwise 3×3 kernel (zero padding 1, stride 1) in NHWC, with the folded BN scale
//! already in its taps and the epilogue (bias, residual, ReLU) fused. Vectorised across
//! channels: each output pixel is nine multiply-adds of whole channel rows.

use candle_core::{bail, Result, Tensor};
use rayon::prelude::*;

use super::conv_bf16::{bf16_rows, round_to_bf16, Bf16Map};
use super::epilogue::Epilogue;
use super::nhwc::PaddedNhwc;
use super::simd::simd_fn;

#[derive(Clone, Debug)]
pub struct DepthwiseWeights {
    /// `[9, C]`: tap-major so one tap is a contiguous channel row.
    taps: Vec<f32>,
    bias: Vec<f32>,
    pub c: usize,
}

impl DepthwiseWeights {
    /// From candle's `[C, 1, 3, 3]` kernel and a `[C]` bias.
    pub fn from_kernel(kernel: &Tensor, bias: &Tensor) -> Result<Self> {
        let (c, one, kh, kw) = kernel.dims4()?;
        if (one, kh, kw) != (1, 3, 3) {
            bail!("fast depthwise: expected a [C, 1, 3, 3] kernel, got {:?}", kernel.dims());
        }
        let taps = kernel.reshape((c, 9))?.t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let bias = bias.flatten_all()?.to_vec1::<f32>()?;
        if bias.len() != c {
            bail!("fast depthwise: bias has {} values for {c} channels", bias.len());
        }
        Ok(Self { taps, bias, c })
    }

    /// `act(depthwise(x) + bias + residual)`; `x` needs a border of at least 1 (zero, so the
    /// border acts as the zero padding).
    pub fn forward(&self, x: &PaddedNhwc, ep: Epilogue, out_pad: usize) -> Result<PaddedNhwc> {
        Ok(self.forward_maybe_rounded(x, ep, out_pad, false)?.0)
    }

    /// [`forward`](Self::forward), and the output rounded to bf16 row by row while the row is
    /// still in cache (equal to `Bf16Map::from_f32` of it, without that second pass over the
    /// map): the input of the next bf16 conv.
    pub fn forward_and_round(&self, x: &PaddedNhwc, ep: Epilogue, out_pad: usize) -> Result<(PaddedNhwc, Bf16Map)> {
        let (out, rounded) = self.forward_maybe_rounded(x, ep, out_pad, true)?;
        Ok((out, rounded.expect("rounding asked for")))
    }

    fn forward_maybe_rounded(&self, x: &PaddedNhwc, ep: Epilogue, out_pad: usize, round: bool) -> Result<(PaddedNhwc, Option<Bf16Map>)> {
        if x.c != self.c || x.pad < 1 {
            bail!("fast depthwise: input has {} channels and border {}, need {} and ≥ 1", x.c, x.pad, self.c);
        }
        let mut out = PaddedNhwc::zeros(x.batch, x.h, x.w, x.c, out_pad);
        if let Some(r) = ep.residual {
            if !r.same_geometry(&out) {
                bail!("fast depthwise: residual geometry differs from the output's");
            }
        }
        let (c, h, w, ohp) = (self.c, x.h, x.w, out.hp());
        let row_len = out.wp() * c;
        let mut rounded = round.then(|| Bf16Map::zeros(x.batch, x.h, x.w, x.c, out_pad));
        let rows16 = bf16_rows(rounded.as_mut(), row_len, out.data.len() / row_len);
        out.data.par_chunks_mut(row_len).zip(rows16.into_par_iter()).enumerate().for_each(|(r, (row, row16))| {
            let (b, y) = (r / ohp, r % ohp);
            if y < out_pad || y >= out_pad + h {
                return;
            }
            let oy = y - out_pad;
            let src = [0, 1, 2].map(|dy| x.offset(b, oy + dy + x.pad - 1, x.pad - 1));
            let dst = &mut row[out_pad * c..(out_pad + w) * c];
            let res = ep.residual.map(|rm| {
                let o = rm.offset(b, y, out_pad);
                &rm.data[o..o + w * c]
            });
            depthwise_row(dst, &x.data, src, &self.taps, &self.bias, res, ep.relu, c);
            if let Some(row16) = row16 {
                round_to_bf16(&mut row16[out_pad * c..(out_pad + w) * c], dst);
            }
        });
        Ok((out, rounded))
    }
}

simd_fn! {
    /// One output row: `src[dy]` is where input row `oy + dy - 1`, column -1 starts.
    #[allow(clippy::too_many_arguments)]
    fn depthwise_row(dst: &mut [f32], x: &[f32], src: [usize; 3], taps: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, c: usize) {
        for (ox, px) in dst.chunks_exact_mut(c).enumerate() {
            px.copy_from_slice(bias);
            if let Some(r) = res {
                for (v, r) in px.iter_mut().zip(&r[ox * c..(ox + 1) * c]) {
                    *v += *r;
                }
            }
            for (dy, &s) in src.iter().enumerate() {
                for dx in 0..3 {
                    let inp = &x[s + (ox + dx) * c..s + (ox + dx + 1) * c];
                    let tap = &taps[(dy * 3 + dx) * c..(dy * 3 + dx + 1) * c];
                    for ((v, a), t) in px.iter_mut().zip(inp).zip(tap) {
                        *v = a.mul_add(*t, *v);
                    }
                }
            }
            if relu {
                for v in px.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
    }
}
