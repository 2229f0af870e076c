//! The CBS depthwise 3×3 kernel (zero padding 1, stride 1) in NHWC, with the folded BN scale
//! already in its taps and the epilogue (bias, residual, ReLU) fused. Vectorised across
//! channels: each output pixel is nine multiply-adds of whole channel rows.

use candle_core::{bail, Result, Tensor};
use rayon::prelude::*;

use std::mem::MaybeUninit;

use super::amx::{bf16_to_f32, f32_to_bf16};
use super::conv::SendPtr;
use super::conv_bf16::{Bf16Map, Bf16Outputs};
use super::epilogue::{Accumulate, Epilogue, ResidualRun};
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
            unsafe { self.write_row(&x.data, src, ep, Accumulate::No, w, o, dst, dst16) };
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
    /// thread touches them now. With `Accumulate::Onto` (the residual is what `dst16` holds)
    /// `ep.residual` is None and those values are initialised.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn write_row(&self, x: &[f32], src: [usize; 3], ep: Epilogue, onto: Accumulate, w: usize, o: usize, dst: Option<SendPtr>, dst16: Option<SendPtr<u16>>) {
        let c = self.c;
        let res = ep.residual.map(|r| r.run(o, w * c));
        // SAFETY: in bounds and this call's alone (the contract).
        let row = dst.map(|d| unsafe { std::slice::from_raw_parts_mut(d.at(o).cast::<MaybeUninit<f32>>(), w * c) });
        let row16 = dst16.map(|d| unsafe { std::slice::from_raw_parts_mut(d.at(o).cast::<MaybeUninit<u16>>(), w * c) });
        depthwise_row(row, row16, x, src, &self.taps, &self.bias, res, onto, ep.relu, c);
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
    fn depthwise_row(dst: Option<&mut [MaybeUninit<f32>]>, dst16: Option<&mut [MaybeUninit<u16>]>, x: &[f32], src: [usize; 3], taps: &[f32], bias: &[f32], res: Option<ResidualRun>, onto: Accumulate, relu: bool, c: usize) {
        let w = dst.as_ref().map_or_else(|| dst16.as_ref().map_or(0, |d| d.len()), |d| d.len()) / c;
        // Every read and write below is in bounds: checked here once per row, so the loops
        // index without checks.
        assert!(src.iter().all(|&s| s + (w + 2) * c <= x.len()), "depthwise: input rows too short");
        assert!(taps.len() >= 9 * c && bias.len() >= c && res.is_none_or(|r| r.len() >= w * c));
        assert!(dst.as_ref().is_none_or(|d| d.len() >= w * c) && dst16.as_ref().is_none_or(|d| d.len() >= w * c));
        assert!(onto == Accumulate::No || (res.is_none() && dst16.is_some()), "depthwise: onto a bf16 output, with no other residual");
        let dst16 = dst16.map(|d| d.as_mut_ptr().cast::<u16>());
        let k = Kernel {
            x: src.map(|s| x[s..].as_ptr()),
            taps: taps.as_ptr(),
            bias: bias.as_ptr(),
            // Onto the output: each pixel's residual is read before that pixel is stored
            // (`Kernel::run4`, `Kernel::run`), through the pointer that stores it.
            res: match onto {
                Accumulate::No => res.map(ResidualPtr::new),
                Accumulate::Onto => dst16.map(|d| ResidualPtr::Bf16(d.cast_const())),
            },
            dst: dst.map(|d| d.as_mut_ptr().cast::<f32>()),
            dst16,
            relu,
            c,
        };
        #[cfg(target_arch = "x86_64")]
        if c.is_multiple_of(16) && super::simd::simd_level() == super::simd::SimdLevel::Avx512 {
            // SAFETY: the CPU has AVX-512 (checked), and AVX512-BF16 where that is taken
            // (`rounds_by_instruction`); `k`'s bounds were asserted above.
            return unsafe {
                if k.dst16.is_some() && rounds_by_instruction() {
                    pixels_rounding_by_instruction(&k, w)
                } else {
                    pixels_avx512(&k, w)
                }
            };
        }
        // SAFETY: `k`'s bounds were asserted above for these `w` pixels.
        unsafe { pixels::<false, 0, ANY, ANY>(&k, w) }
    }
}

/// Whether bf16 outputs of 16 channels are rounded by `VCVTNEPS2BF16` (AVX512-BF16, which
/// every AMX CPU has) instead of six integer vector operations (`amx::f32_to_bf16`). Those six
/// and the nine multiply-adds share the same two 512-bit ports: by count, about a third of
/// those ports' operations for a bf16 output. The instruction gives the same bits for every finite
/// value but a denormal one, which it flushes to zero (the AMX products reading the map treat
/// bf16 denormals as zero anyway), and it keeps NaNs quiet.
#[cfg(target_arch = "x86_64")]
fn rounds_by_instruction() -> bool {
    static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *HAS.get_or_init(|| {
        super::simd::simd_level() == super::simd::SimdLevel::Avx512 && std::arch::is_x86_feature_detected!("avx512bf16")
    })
}

/// `pixels_fixed::<true>` compiled with AVX512-BF16.
///
/// # Safety
/// The CPU has AVX512-BF16 and AVX-512, and `pixels`' contract holds.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512bf16,avx2,fma")]
unsafe fn pixels_rounding_by_instruction(k: &Kernel, w: usize) {
    // SAFETY: this function's contract.
    unsafe { pixels_fixed::<true>(k, w) }
}

/// `pixels_fixed::<false>` compiled with AVX-512 (f32 outputs, or no AVX512-BF16).
///
/// # Safety
/// The CPU has AVX-512, and `pixels`' contract holds.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn pixels_avx512(k: &Kernel, w: usize) {
    // SAFETY: this function's contract.
    unsafe { pixels_fixed::<false>(k, w) }
}

/// `pixels` with the channel count and epilogue as constants where they are the paper crop
/// variant's (else as `pixels` reads them).
///
/// # Safety
/// `pixels`' contract; with `BY_INSTRUCTION` the caller is compiled with AVX512-BF16.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn pixels_fixed<const BY_INSTRUCTION: bool>(k: &Kernel, w: usize) {
    // The paper crop variant's channel counts and epilogues as constants: with the channel count
    // known, every load of a row's six columns and nine taps is an immediate offset from one
    // base, and the epilogue needs no branch per vector. Before, the loop spilled its many
    // per-column addresses and the epilogue's flags to the stack and reloaded them (`perf
    // annotate`: a third of the samples on scalar moves).
    macro_rules! fixed {
        ($($c:literal)*) => {
            // SAFETY: this function's contract; each arm's RES matches `k.res`.
            unsafe {
                match (k.c, k.res, k.relu) {
                    $(
                        ($c, None, false) => pixels::<BY_INSTRUCTION, $c, RES_NONE, RELU_OFF>(k, w),
                        ($c, None, true) => pixels::<BY_INSTRUCTION, $c, RES_NONE, RELU_ON>(k, w),
                        ($c, Some(ResidualPtr::Bf16(_)), true) => pixels::<BY_INSTRUCTION, $c, RES_BF16, RELU_ON>(k, w),
                        ($c, Some(ResidualPtr::F32(_)), true) => pixels::<BY_INSTRUCTION, $c, RES_F32, RELU_ON>(k, w),
                    )*
                    _ => pixels::<BY_INSTRUCTION, 0, ANY, ANY>(k, w),
                }
            }
        };
    }
    fixed!(64 128 256 512)
}

/// The row's `w` pixels: four at a time where the channels come in runs of 16 (see
/// `Kernel::run4`), the rest one at a time. `BY_INSTRUCTION`: 16-channel bf16 outputs rounded by
/// `VCVTNEPS2BF16` (only inside `pixels_rounding_by_instruction`).
///
/// # Safety
/// `k`'s pointers address `w` pixels of `k.c` channels (checked by `depthwise_row`).
#[inline(always)]
unsafe fn pixels<const BY_INSTRUCTION: bool, const C: usize, const RES: u8, const RELU: u8>(k: &Kernel, w: usize) {
    let c = if C == 0 { k.c } else { C };
    let mut ox = 0;
    if c % 16 == 0 {
        while ox + 4 <= w {
            for c0 in (0..c).step_by(16) {
                // SAFETY: pixels ox..ox + 4 ≤ w and channels c0 + 16 ≤ c: inside the bounds of
                // this function's contract.
                unsafe { k.run4::<16, BY_INSTRUCTION, C, RES, RELU>(ox, c0) };
            }
            ox += 4;
        }
    }
    for ox in ox..w {
        let mut c0 = 0;
        // SAFETY: pixel ox < w and channels c0 + N ≤ c: inside the bounds of the contract.
        unsafe {
            while c0 + 16 <= c {
                k.run::<16, BY_INSTRUCTION>(ox, c0);
                c0 += 16;
            }
            if c0 + 8 <= c {
                k.run::<8, false>(ox, c0);
                c0 += 8;
            }
            while c0 < c {
                k.run::<1, false>(ox, c0);
                c0 += 1;
            }
        }
    }
}

/// Store `N` values as bf16 at `dst`, rounded by `VCVTNEPS2BF16` when `BY_INSTRUCTION` (and
/// `N == 16`), else by `amx::f32_to_bf16`.
///
/// # Safety
/// `dst` addresses `N` values; with `BY_INSTRUCTION` the CPU has AVX512-BF16 (the caller is
/// compiled with it: `pixels_rounding_by_instruction`).
#[inline(always)]
unsafe fn store_bf16<const N: usize, const BY_INSTRUCTION: bool>(dst: *mut u16, v: &[f32; N]) {
    #[cfg(target_arch = "x86_64")]
    if BY_INSTRUCTION && N == 16 {
        // SAFETY: 16 values at `v` and `dst` (N == 16); the feature is this function's contract.
        return unsafe { store_bf16_by_instruction(dst, v.as_ptr()) };
    }
    // SAFETY: `dst` addresses N values (the contract).
    unsafe { dst.cast::<[u16; N]>().write_unaligned(v.map(f32_to_bf16)) }
}

/// # Safety
/// 16 values at `src` and at `dst`; the CPU has AVX512-BF16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx512bf16")]
#[inline]
unsafe fn store_bf16_by_instruction(dst: *mut u16, src: *const f32) {
    use std::arch::x86_64::{__m256bh, __m256i, _mm256_storeu_si256, _mm512_cvtneps_pbh, _mm512_loadu_ps};
    // SAFETY: the contract.
    unsafe {
        let b = _mm512_cvtneps_pbh(_mm512_loadu_ps(src));
        _mm256_storeu_si256(dst.cast::<__m256i>(), std::mem::transmute::<__m256bh, __m256i>(b));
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

/// What a specialised `run4` knows at compile time (`pixels_rounding_by_instruction`): the
/// residual (none, f32 or bf16) and whether ReLU applies; `ANY` reads them from the `Kernel`.
const ANY: u8 = 0;
const RES_NONE: u8 = 1;
const RES_F32: u8 = 2;
const RES_BF16: u8 = 3;
const RELU_OFF: u8 = 1;
const RELU_ON: u8 = 2;

impl Kernel {
    /// `N` residual values at `o`, where `RES` says which residual the kernel has (`ANY`: as
    /// `self.res` says). With `RES` fixed the variant is known, so `ResidualPtr::lane` reads it
    /// without a branch.
    ///
    /// # Safety
    /// In bounds; a `RES` other than `ANY` matches `self.res`.
    #[inline(always)]
    unsafe fn residual<const N: usize, const RES: u8>(&self, o: usize) -> Option<[f32; N]> {
        // SAFETY: the contract.
        unsafe {
            match (RES, self.res) {
                (RES_NONE, _) | (ANY, None) => None,
                (RES_F32, Some(r @ ResidualPtr::F32(_))) | (RES_BF16, Some(r @ ResidualPtr::Bf16(_))) | (ANY, Some(r)) => Some(r.lane::<N>(o)),
                _ => std::hint::unreachable_unchecked(),
            }
        }
    }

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
    unsafe fn run4<const N: usize, const BY_INSTRUCTION: bool, const C: usize, const RES: u8, const RELU: u8>(&self, ox: usize, c0: usize) {
        let c = if C == 0 { self.c } else { C };
        // SAFETY: within the bounds `depthwise_row` asserted (this function's contract).
        unsafe {
            let mut v = [lane::<N>(self.bias, c0); 4];
            if RES != RES_NONE {
                for (p, vp) in v.iter_mut().enumerate() {
                    let Some(r) = self.residual::<N, RES>((ox + p) * c + c0) else { break };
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
                if RELU == RELU_ON || (RELU == ANY && self.relu) {
                    for vi in vp.iter_mut() {
                        *vi = vi.max(0.0);
                    }
                }
                let o = (ox + p) * c + c0;
                if let Some(d) = self.dst {
                    d.add(o).cast::<[f32; N]>().write_unaligned(*vp);
                }
                if let Some(d) = self.dst16 {
                    store_bf16::<N, BY_INSTRUCTION>(d.add(o), vp);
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
    unsafe fn run<const N: usize, const BY_INSTRUCTION: bool>(&self, ox: usize, c0: usize) {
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
                store_bf16::<N, BY_INSTRUCTION>(d.add(o), &v);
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
                if s.is_multiple_of(11) { 0.0 } else { (s >> 8) as f32 / (1u32 << 23) as f32 - 1.0 }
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
                    res: with_res.then_some(ResidualPtr::F32(res.as_ptr())),
                    dst: Some(d32.as_mut_ptr()),
                    dst16: Some(d16.as_mut_ptr()),
                    relu,
                    c,
                };
                for c0 in (0..c).step_by(16) {
                    // SAFETY: pixels 1..5 and 16 channels from c0 lie inside every buffer above.
                    unsafe {
                        if four {
                            k.run4::<16, false, 0, ANY, ANY>(1, c0);
                        } else {
                            (1..5).for_each(|ox| k.run::<16, false>(ox, c0));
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

    /// `VCVTNEPS2BF16` gives `amx::f32_to_bf16`'s bits for every normal and infinite value
    /// (random bit patterns and the rounding ties), ±0 for denormals and a NaN for a NaN; and a
    /// whole row rounded by it equals the row rounded by `f32_to_bf16`.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn rounding_by_instruction_gives_the_scalar_bits() {
        if !rounds_by_instruction() {
            eprintln!("skipped: no AVX512-BF16 on this CPU");
            return;
        }
        let mut state = 0x9e37_79b9u32;
        let mut bits: Vec<u32> = (0..1 << 16)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                state
            })
            .collect();
        // Ties to even both ways, the largest finite, infinities, zeros, a denormal, NaNs.
        bits.extend([0x3f80_8000, 0x3f81_8000, 0x7f7f_ffff, 0x7f80_0000, 0xff80_0000, 0, 0x8000_0000, 0x0000_0001, 0x7f80_0001, 0xffc0_0000]);
        bits.resize(bits.len().next_multiple_of(16), 0x3f80_0000);
        for chunk in bits.chunks(16) {
            let v: [f32; 16] = std::array::from_fn(|i| f32::from_bits(chunk[i]));
            let mut got = [0u16; 16];
            // SAFETY: 16 values each way; the CPU has AVX512-BF16 (checked above).
            unsafe { store_bf16_by_instruction(got.as_mut_ptr(), v.as_ptr()) };
            for (x, g) in v.iter().zip(got) {
                let exp = (x.to_bits() >> 23) & 0xff;
                match exp {
                    0 => assert_eq!(g, (x.to_bits() >> 16) as u16 & 0x8000, "denormal {x:e} flushes to a signed zero"),
                    0xff if x.is_nan() => assert!(bf16_to_f32(g).is_nan(), "NaN {:#x} stays NaN, got {g:#x}", x.to_bits()),
                    _ => assert_eq!(g, f32_to_bf16(*x), "{x:e} ({:#x})", x.to_bits()),
                }
            }
        }
        #[derive(Clone, Copy)]
        enum Path {
            Instruction,
            Avx512,
            Generic,
        }
        // Whole rows, on the generic path (32 channels) and the specialised ones (64: every
        // residual and ReLU the crop variant uses, and one it does not, which takes the generic
        // arm), into bf16 alone and into both maps.
        for c in [32, 64] {
            let w = 11;
            let x = values(3 * (w + 2) * c, 5);
            let taps = values(9 * c, 6);
            let bias = values(c, 7);
            let res32 = values(w * c, 8);
            let res16: Vec<u16> = res32.iter().map(|&v| f32_to_bf16(v)).collect();
            for (res, relu, with_f32) in [(0, false, false), (0, true, false), (1, true, false), (2, true, false), (2, true, true), (1, false, false)] {
                let row = |path: Path| {
                    let (mut d32, mut d16) = (vec![f32::NAN; w * c], vec![0xffffu16; w * c]);
                    let k = Kernel {
                        x: [0, 1, 2].map(|dy| x[dy * (w + 2) * c..].as_ptr()),
                        taps: taps.as_ptr(),
                        bias: bias.as_ptr(),
                        res: match res {
                            1 => Some(ResidualPtr::F32(res32.as_ptr())),
                            2 => Some(ResidualPtr::Bf16(res16.as_ptr())),
                            _ => None,
                        },
                        dst: with_f32.then_some(d32.as_mut_ptr()),
                        dst16: Some(d16.as_mut_ptr()),
                        relu,
                        c,
                    };
                    // SAFETY: w pixels of c channels in every buffer above; the feature was checked.
                    unsafe {
                        match path {
                            Path::Instruction => pixels_rounding_by_instruction(&k, w),
                            Path::Avx512 => pixels_avx512(&k, w),
                            Path::Generic => pixels::<false, 0, ANY, ANY>(&k, w),
                        }
                    }
                    (d32.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), d16)
                };
                let (a, b) = (row(Path::Instruction), row(Path::Generic));
                assert!(a == b, "c {c}, residual {res}, relu {relu}, f32 out {with_f32}: the rows differ");
                assert!(row(Path::Avx512) == b, "c {c}, residual {res}, relu {relu}, f32 out {with_f32}: the AVX-512 rows differ");
                assert!(a.1.iter().all(|&v| v != 0xffff), "every value written");
            }
        }
    }
}
