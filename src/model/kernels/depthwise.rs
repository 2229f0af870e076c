//! The CBS depthwise 3×3 kernel (zero padding 1, stride 1) in NHWC, with the folded BN scale
//! already in its taps and the epilogue (bias, residual, ReLU) fused. Vectorised across
//! channels: each output pixel is nine multiply-adds of whole channel rows.

use candle_core::{bail, Result, Tensor};
use rayon::prelude::*;

use std::mem::MaybeUninit;

use super::amx::{bf16_to_f32, f32_to_bf16};
use super::conv::SendPtr;
use super::conv_bf16::{Bf16Map, Bf16Outputs};
use super::epilogue::{Epilogue, ResidualRun};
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
            if r.geometry() != (batch, h, w, c, out_pad) {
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
            // SAFETY: the interior of output row (b, oy), in both maps (same layout), is this
            // task's alone and lies inside them.
            unsafe { self.write_row(&x.data, src, ep, w, o, dst, dst16) };
        });
        // SAFETY: every interior row was written above.
        let out = out.map(|u| unsafe { PaddedNhwc::assume_filled(u, batch, h, w, c, out_pad) });
        let out16 = out16.map(|u| unsafe { Bf16Map::assume_filled(u, batch, h, w, c, out_pad) });
        Ok((out, out16))
    }

    /// One output row of `w` pixels from `x`, whose input rows `oy - 1 ..= oy + 1` (column -1
    /// on) start at `src`: into `dst` / `dst16` (each where given) at offset `o`, where the
    /// residual is read too. `x` is a padded map's values, or a band of its rows
    /// (`conv_smoothed`).
    ///
    /// # Safety
    /// The `w · c` values from `o` are inside the memory `dst` / `dst16` address, and no other
    /// thread touches them now.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn write_row(&self, x: &[f32], src: [usize; 3], ep: Epilogue, w: usize, o: usize, dst: Option<SendPtr>, dst16: Option<SendPtr<u16>>) {
        let c = self.c;
        let res = ep.residual.map(|r| r.run(o, w * c));
        // SAFETY: in bounds and this call's alone (the contract).
        let row = dst.map(|d| unsafe { std::slice::from_raw_parts_mut(d.at(o).cast::<MaybeUninit<f32>>(), w * c) });
        let row16 = dst16.map(|d| unsafe { std::slice::from_raw_parts_mut(d.at(o).cast::<MaybeUninit<u16>>(), w * c) });
        depthwise_row(row, row16, x, src, &self.taps, &self.bias, res, ep.relu, c);
    }
}

simd_fn! {
    /// One output row: `src[dy]` is where input row `oy + dy - 1`, column -1 starts. Pixels
    /// outer (four at a time where the channels are a multiple of 16), runs of 16 channels
    /// (then 8, then 1) inner, so the residual, the input rows and
    /// the outputs are walked in address order (channel runs outer strided them by the pixel
    /// and stalled on the residual, `perf`, log entry 28). Per value `bias (+ residual)`, then
    /// the nine taps fused multiply-added row by row, then ReLU: the order of the f32 reference.
    #[allow(clippy::too_many_arguments)]
    fn depthwise_row(dst: Option<&mut [MaybeUninit<f32>]>, dst16: Option<&mut [MaybeUninit<u16>]>, x: &[f32], src: [usize; 3], taps: &[f32], bias: &[f32], res: Option<ResidualRun>, relu: bool, c: usize) {
        let w = dst.as_ref().map_or_else(|| dst16.as_ref().map_or(0, |d| d.len()), |d| d.len()) / c;
        // Every read and write below is in bounds: checked here once per row, so the loops
        // index without checks.
        assert!(src.iter().all(|&s| s + (w + 2) * c <= x.len()), "depthwise: input rows too short");
        assert!(taps.len() >= 9 * c && bias.len() >= c && res.is_none_or(|r| r.len() >= w * c));
        assert!(dst.as_ref().is_none_or(|d| d.len() >= w * c) && dst16.as_ref().is_none_or(|d| d.len() >= w * c));
        let k = Kernel {
            x: src.map(|s| x[s..].as_ptr()),
            taps: taps.as_ptr(),
            bias: bias.as_ptr(),
            res: res.map(ResidualPtr::new),
            dst: dst.map(|d| d.as_mut_ptr().cast::<f32>()),
            dst16: dst16.map(|d| d.as_mut_ptr().cast::<u16>()),
            relu,
            c,
        };
        // Four pixels at a time where the channels come in runs of 16: see `Kernel::run4`.
        let mut ox = 0;
        if c % 16 == 0 {
            while ox + 4 <= w {
                for c0 in (0..c).step_by(16) {
                    // SAFETY: pixels ox..ox + 4 ≤ w and channels c0 + 16 ≤ c: inside the
                    // bounds asserted above.
                    unsafe { k.run4::<16>(ox, c0) };
                }
                ox += 4;
            }
        }
        for ox in ox..w {
            let mut c0 = 0;
            // SAFETY: pixel ox < w and channels c0 + N ≤ c: inside the bounds asserted above.
            unsafe {
                while c0 + 16 <= c {
                    k.run::<16>(ox, c0);
                    c0 += 16;
                }
                if c0 + 8 <= c {
                    k.run::<8>(ox, c0);
                    c0 += 8;
                }
                while c0 < c {
                    k.run::<1>(ox, c0);
                    c0 += 1;
                }
            }
        }
    }
}

/// One row's operands and destinations, as pointers whose bounds `depthwise_row` checked.
struct Kernel {
    /// Input rows `oy - 1 ..= oy + 1`, from column -1.
    x: [*const f32; 3],
    /// `[9, c]`, tap-major.
    taps: *const f32,
    bias: *const f32,
    res: Option<ResidualPtr>,
    dst: Option<*mut f32>,
    dst16: Option<*mut u16>,
    relu: bool,
    c: usize,
}

/// `N` values from `p + o`.
///
/// # Safety
/// In bounds.
#[inline(always)]
unsafe fn lane<const N: usize>(p: *const f32, o: usize) -> [f32; N] {
    unsafe { p.add(o).cast::<[f32; N]>().read_unaligned() }
}

/// Where a row's residual starts, in f32 or bf16 (`epilogue::Residual`).
#[derive(Clone, Copy)]
enum ResidualPtr {
    F32(*const f32),
    Bf16(*const u16),
}

impl ResidualPtr {
    fn new(r: ResidualRun) -> Self {
        match r {
            ResidualRun::F32(r) => Self::F32(r.as_ptr()),
            ResidualRun::Bf16(r) => Self::Bf16(r.as_ptr()),
        }
    }

    /// `N` values from `o`, as f32.
    ///
    /// # Safety
    /// In bounds.
    #[inline(always)]
    unsafe fn lane<const N: usize>(self, o: usize) -> [f32; N] {
        match self {
            Self::F32(p) => unsafe { lane::<N>(p, o) },
            Self::Bf16(p) => unsafe { p.add(o).cast::<[u16; N]>().read_unaligned() }.map(bf16_to_f32),
        }
    }
}

impl Kernel {
    /// Channels `c0..c0 + N` of pixels `ox..ox + 4`. One pixel at a time (`run`) waits on its
    /// nine dependent multiply-adds and loads every input vector three times, once for each
    /// window that shares it; here the four pixels' chains run side by side, each of the six
    /// input columns of a row is loaded once, and each tap once for the four pixels. The pass
    /// alone on a one-crop 224² × 64 map: −30 % (log entry 39); where it waits on memory (six
    /// crops, or inside the bf16 unit, `conv_smoothed`) it gains nothing. Every value's
    /// arithmetic and its order are `run`'s, so the results are the same bits (tested).
    ///
    /// # Safety
    /// `ox + 4 ≤` the row's pixels and `c0 + N ≤ c`.
    #[inline(always)]
    unsafe fn run4<const N: usize>(&self, ox: usize, c0: usize) {
        let c = self.c;
        // SAFETY: within the bounds `depthwise_row` asserted (this function's contract).
        unsafe {
            let mut v = [lane::<N>(self.bias, c0); 4];
            if let Some(r) = self.res {
                for (p, vp) in v.iter_mut().enumerate() {
                    let r = r.lane::<N>((ox + p) * c + c0);
                    for i in 0..N {
                        vp[i] += r[i];
                    }
                }
            }
            for (dy, &row) in self.x.iter().enumerate() {
                let cols: [[f32; N]; 6] = std::array::from_fn(|k| lane::<N>(row, (ox + k) * c + c0));
                for dx in 0..3 {
                    let tap = lane::<N>(self.taps, (dy * 3 + dx) * c + c0);
                    for (p, vp) in v.iter_mut().enumerate() {
                        for i in 0..N {
                            vp[i] = cols[p + dx][i].mul_add(tap[i], vp[i]);
                        }
                    }
                }
            }
            for (p, vp) in v.iter_mut().enumerate() {
                if self.relu {
                    for vi in vp.iter_mut() {
                        *vi = vi.max(0.0);
                    }
                }
                let o = (ox + p) * c + c0;
                if let Some(d) = self.dst {
                    d.add(o).cast::<[f32; N]>().write_unaligned(*vp);
                }
                if let Some(d) = self.dst16 {
                    d.add(o).cast::<[u16; N]>().write_unaligned(vp.map(f32_to_bf16));
                }
            }
        }
    }

    /// Channels `c0..c0 + N` of pixel `ox` (inlined into `depthwise_row`'s instruction-set
    /// variants, where `[f32; N]` is one vector register for N = 16).
    ///
    /// # Safety
    /// `ox` is a pixel of the row and `c0 + N ≤ c`.
    #[inline(always)]
    unsafe fn run<const N: usize>(&self, ox: usize, c0: usize) {
        let c = self.c;
        let o = ox * c + c0;
        // SAFETY: within the bounds `depthwise_row` asserted (this function's contract).
        unsafe {
            let mut v = lane::<N>(self.bias, c0);
            if let Some(r) = self.res {
                let r = r.lane::<N>(o);
                for i in 0..N {
                    v[i] += r[i];
                }
            }
            for (dy, &row) in self.x.iter().enumerate() {
                for dx in 0..3 {
                    let a = lane::<N>(row, (ox + dx) * c + c0);
                    let tap = lane::<N>(self.taps, (dy * 3 + dx) * c + c0);
                    for i in 0..N {
                        v[i] = a[i].mul_add(tap[i], v[i]);
                    }
                }
            }
            if self.relu {
                for vi in v.iter_mut() {
                    *vi = vi.max(0.0);
                }
            }
            if let Some(d) = self.dst {
                d.add(o).cast::<[f32; N]>().write_unaligned(v);
            }
            if let Some(d) = self.dst16 {
                d.add(o).cast::<[u16; N]>().write_unaligned(v.map(f32_to_bf16));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in [-1, 1), some exactly zero (so ReLU and bf16 ties are exercised).
    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                if s % 11 == 0 { 0.0 } else { (s >> 8) as f32 / (1u32 << 23) as f32 - 1.0 }
            })
            .collect()
    }

    /// `run4` gives the same bits as four calls of `run` (the one-pixel path, which
    /// `tests/fast_kernels.rs` checks against candle): with and without residual and ReLU, into
    /// the f32 map, the bf16 map and both.
    #[test]
    fn four_pixels_at_once_give_the_one_pixel_bits() {
        let (c, w) = (48, 9);
        let x = values(3 * (w + 2) * c, 1);
        let taps = values(9 * c, 2);
        let bias = values(c, 3);
        let res = values(w * c, 4);
        for (with_res, relu) in [(false, false), (true, false), (false, true), (true, true)] {
            let run = |four: bool| {
                let (mut d32, mut d16) = (vec![f32::NAN; w * c], vec![0xffffu16; w * c]);
                let k = Kernel {
                    x: [0, 1, 2].map(|dy| x[dy * (w + 2) * c..].as_ptr()),
                    taps: taps.as_ptr(),
                    bias: bias.as_ptr(),
                    res: with_res.then(|| ResidualPtr::F32(res.as_ptr())),
                    dst: Some(d32.as_mut_ptr()),
                    dst16: Some(d16.as_mut_ptr()),
                    relu,
                    c,
                };
                for c0 in (0..c).step_by(16) {
                    // SAFETY: pixels 1..5 and 16 channels from c0 lie inside every buffer above.
                    unsafe {
                        if four {
                            k.run4::<16>(1, c0);
                        } else {
                            (1..5).for_each(|ox| k.run::<16>(ox, c0));
                        }
                    }
                }
                (d32.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), d16)
            };
            let (one, four) = (run(false), run(true));
            assert!(one == four, "residual {with_res}, relu {relu}: four pixels at once differ from one at a time");
            // Pixels 1..5 were written, the others not.
            assert!(four.1[c..5 * c].iter().all(|&v| v != 0xffff) && four.1[5 * c..].iter().all(|&v| v == 0xffff));
        }
    }
}
