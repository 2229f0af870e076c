//! The CBS depthwise 3×3 kernel (zero padding 1, stride 1) in NHWC, with the folded BN scale
//! already in its taps and the epilogue (bias, residual, ReLU) fused. Vectorised across
//! channels: each output pixel is nine multiply-adds of whole channel rows.

use candle_core::{bail, Result, Tensor};
use rayon::prelude::*;

use std::mem::MaybeUninit;

use super::amx::f32_to_bf16;
use super::conv::SendPtr;
use super::conv_bf16::{Bf16Map, Bf16Outputs};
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
        let (f32, _) = self.forward_to(x, ep, out_pad, Bf16Outputs::F32)?;
        Ok(f32.expect("the f32 map was asked for"))
    }

    /// [`forward`](Self::forward) as the maps `outputs` names: the f32 result, its bf16
    /// rounding (the next bf16 conv's input, equal to `Bf16Map::from_f32` of the f32 result), or
    /// both, each value written once from registers. A map only bf16 convs read (a block's
    /// inner map) is then never written in f32, and neither map is zero-filled first: at the
    /// paper crop variant's 224² × 64 maps this pass is bound by memory traffic (issue #8,
    /// log entry 28).
    pub fn forward_to(&self, x: &PaddedNhwc, ep: Epilogue, out_pad: usize, outputs: Bf16Outputs) -> Result<(Option<PaddedNhwc>, Option<Bf16Map>)> {
        if x.c != self.c || x.pad < 1 {
            bail!("fast depthwise: input has {} channels and border {}, need {} and ≥ 1", x.c, x.pad, self.c);
        }
        let (batch, h, w, c) = (x.batch, x.h, x.w, x.c);
        if let Some(r) = ep.residual {
            if (r.batch, r.h, r.w, r.c, r.pad) != (batch, h, w, c, out_pad) {
                bail!("fast depthwise: residual geometry differs from the output's");
            }
        }
        // Only the borders are zeroed: every interior value is written below.
        let mut out = outputs.f32().then(|| PaddedNhwc::unfilled(batch, h, w, c, out_pad));
        let mut out16 = outputs.bf16().then(|| Bf16Map::unfilled(batch, h, w, c, out_pad));
        let dst = out.as_mut().map(|u| SendPtr(u.ptr()));
        let dst16 = out16.as_mut().map(|u| SendPtr(u.ptr()));
        let (ohp, owp) = (h + 2 * out_pad, w + 2 * out_pad);
        (0..batch * h).into_par_iter().for_each(|r| {
            let (b, oy) = (r / h, r % h);
            let src = [0, 1, 2].map(|dy| x.offset(b, oy + dy + x.pad - 1, x.pad - 1));
            let o = ((b * ohp + oy + out_pad) * owp + out_pad) * c;
            let res = ep.residual.map(|rm| &rm.data[o..o + w * c]);
            // SAFETY: the interior of output row (b, oy), in both maps (same layout), is this
            // task's alone and lies inside them; `depthwise_row` writes all of it.
            let row = dst.map(|d| unsafe { std::slice::from_raw_parts_mut(d.at(o).cast::<MaybeUninit<f32>>(), w * c) });
            let row16 = dst16.map(|d| unsafe { std::slice::from_raw_parts_mut(d.at(o).cast::<MaybeUninit<u16>>(), w * c) });
            depthwise_row(row, row16, &x.data, src, &self.taps, &self.bias, res, ep.relu, c);
        });
        // SAFETY: every interior row was written above.
        let out = out.map(|u| unsafe { PaddedNhwc::assume_filled(u, batch, h, w, c, out_pad) });
        let out16 = out16.map(|u| unsafe { Bf16Map::assume_filled(u, batch, h, w, c, out_pad) });
        Ok((out, out16))
    }
}

simd_fn! {
    /// One output row: `src[dy]` is where input row `oy + dy - 1`, column -1 starts. Channel
    /// runs of 16 (then 8, then 1) outer, so a run's nine taps and bias stay in registers while
    /// the row's pixels pass; per value `bias (+ residual)`, then the nine taps fused
    /// multiply-added row by row, then ReLU — the order of the f32 reference.
    #[allow(clippy::too_many_arguments)]
    fn depthwise_row(dst: Option<&mut [MaybeUninit<f32>]>, dst16: Option<&mut [MaybeUninit<u16>]>, x: &[f32], src: [usize; 3], taps: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, c: usize) {
        let mut row = RowOut { dst, dst16 };
        let mut c0 = 0;
        while c0 + 16 <= c {
            channel_run::<16>(&mut row, x, src, taps, bias, res, relu, c, c0);
            c0 += 16;
        }
        if c0 + 8 <= c {
            channel_run::<8>(&mut row, x, src, taps, bias, res, relu, c, c0);
            c0 += 8;
        }
        while c0 < c {
            channel_run::<1>(&mut row, x, src, taps, bias, res, relu, c, c0);
            c0 += 1;
        }
    }
}

/// The destinations of one output row: its f32 values, their bf16 rounding, or both.
struct RowOut<'a> {
    dst: Option<&'a mut [MaybeUninit<f32>]>,
    dst16: Option<&'a mut [MaybeUninit<u16>]>,
}

/// Channels `c0..c0 + N` of every pixel of the row (inlined into `depthwise_row`'s
/// instruction-set variants, where `[f32; N]` is one vector register for N = 16).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn channel_run<const N: usize>(row: &mut RowOut, x: &[f32], src: [usize; 3], taps: &[f32], bias: &[f32], res: Option<&[f32]>, relu: bool, c: usize, c0: usize) {
    let lane = |s: &[f32], o: usize| -> [f32; N] { s[o..o + N].try_into().expect("N values") };
    let t: [[f32; N]; 9] = std::array::from_fn(|k| lane(taps, k * c + c0));
    let b = lane(bias, c0);
    let w = row.dst.as_ref().map_or_else(|| row.dst16.as_ref().map_or(0, |d| d.len()), |d| d.len()) / c;
    for ox in 0..w {
        let mut v = b;
        if let Some(r) = res {
            let r = lane(r, ox * c + c0);
            for i in 0..N {
                v[i] += r[i];
            }
        }
        for (dy, &s) in src.iter().enumerate() {
            for dx in 0..3 {
                let a = lane(x, s + (ox + dx) * c + c0);
                let tap = &t[dy * 3 + dx];
                for i in 0..N {
                    v[i] = a[i].mul_add(tap[i], v[i]);
                }
            }
        }
        if relu {
            for vi in v.iter_mut() {
                *vi = vi.max(0.0);
            }
        }
        let o = ox * c + c0;
        if let Some(d) = row.dst.as_deref_mut() {
            for (d, vi) in d[o..o + N].iter_mut().zip(&v) {
                d.write(*vi);
            }
        }
        if let Some(d) = row.dst16.as_deref_mut() {
            for (d, vi) in d[o..o + N].iter_mut().zip(&v) {
                d.write(f32_to_bf16(*vi));
            }
        }
    }
}
