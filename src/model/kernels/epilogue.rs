//! What follows a conv inside a ResNet: + bias (the folded BatchNorm), + the residual, ReLU.
//! Applied to a tile right after its GEMM, while it is still in cache, instead of as three
//! passes over the whole map.

use std::mem::MaybeUninit;

use super::amx::bf16_to_f32;
use super::conv_bf16::Bf16Map;
use super::nhwc::PaddedNhwc;
use super::simd::simd_fn;

/// The optional parts of the epilogue; the bias belongs to the weights.
#[derive(Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// Added element by element; must have the output's geometry (batch, size, channels, padding).
    pub residual: Option<Residual<'a>>,
    pub relu: bool,
}

/// A residual map, in f32 or rounded to bf16. The bf16 trunk keeps its residual stream in
/// bf16: the map a block reads as its first conv's input is the very map it adds at its end,
/// so no f32 copy of it is written or read (half the bytes of a memory-bound add; log entry
/// 47). The f32 kernels take only f32 residuals; the bf16 ones take either.
#[derive(Clone, Copy)]
pub enum Residual<'a> {
    F32(&'a PaddedNhwc),
    Bf16(&'a Bf16Map),
}

impl<'a> Residual<'a> {
    /// (batch, h, w, channels, border).
    pub fn geometry(self) -> (usize, usize, usize, usize, usize) {
        match self {
            Residual::F32(r) => (r.batch, r.h, r.w, r.c, r.pad),
            Residual::Bf16(r) => r.geometry(),
        }
    }

    /// Values `o .. o + len` of the map's padded layout (the same in both forms).
    pub(super) fn run(self, o: usize, len: usize) -> ResidualRun<'a> {
        match self {
            Residual::F32(r) => ResidualRun::F32(&r.data[o..o + len]),
            Residual::Bf16(r) => ResidualRun::Bf16(&r.values()[o..o + len]),
        }
    }

    /// The f32 map, or an error naming `kernel`, which adds f32 residuals only.
    pub(super) fn f32(self, kernel: &str) -> candle_core::Result<&'a PaddedNhwc> {
        match self {
            Residual::F32(r) => Ok(r),
            Residual::Bf16(_) => candle_core::bail!("{kernel}: a bf16 residual needs a bf16 kernel; this one adds f32 residuals only"),
        }
    }
}

/// Whether a kernel adds its output onto the bf16 map it writes, which is then the residual
/// (`ConvWeights::forward_bf16_onto`, `conv_smoothed::forward_bf16_smoothed_onto`): each value
/// is read just before it is overwritten, through the pointer that writes it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Accumulate {
    No,
    Onto,
}

/// A run of residual values (`Residual::run`).
#[derive(Clone, Copy)]
pub(super) enum ResidualRun<'a> {
    F32(&'a [f32]),
    Bf16(&'a [u16]),
}

impl ResidualRun<'_> {
    pub(super) fn len(self) -> usize {
        match self {
            ResidualRun::F32(r) => r.len(),
            ResidualRun::Bf16(r) => r.len(),
        }
    }

    /// The `N` values from `i`, widened to f32 (a bf16 value is the top half of an f32).
    #[inline(always)]
    pub(super) fn load<const N: usize>(self, i: usize) -> [f32; N] {
        match self {
            ResidualRun::F32(r) => r[i..i + N].try_into().expect("N residuals"),
            ResidualRun::Bf16(r) => {
                let r: &[u16; N] = r[i..i + N].try_into().expect("N residuals");
                std::array::from_fn(|k| bf16_to_f32(r[k]))
            }
        }
    }
}

simd_fn! {
    /// In place over `dst` (whole pixels of `c` channels): `dst = act(dst + bias + res)`.
    pub fn apply_in_place(dst: &mut [f32], c: usize, bias: Option<&[f32]>, res: Option<&[f32]>, relu: bool) {
        for (i, px) in dst.chunks_exact_mut(c).enumerate() {
            if let Some(b) = bias {
                for (v, b) in px.iter_mut().zip(b) {
                    *v += *b;
                }
            }
            if let Some(r) = res {
                for (v, r) in px.iter_mut().zip(&r[i * c..(i + 1) * c]) {
                    *v += *r;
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

simd_fn! {
    /// One pixel run: `dst = act(acc + bias + res)` (the generic conv writes from a tile into
    /// the padded output, whose interior is not initialised before), in the order of
    /// `apply_in_place`: + bias, + residual, then ReLU.
    pub fn apply_into(dst: &mut [MaybeUninit<f32>], acc: &[f32], bias: Option<&[f32]>, res: Option<&[f32]>, relu: bool) {
        assert!(acc.len() >= dst.len() && res.is_none_or(|r| r.len() >= dst.len()));
        let act = |v: f32| if relu { v.max(0.0) } else { v };
        // Pixel by pixel (the bias repeats per pixel); each arm one straight loop that the
        // compiler vectorises.
        let c = bias.map_or(dst.len(), <[f32]>::len).max(1);
        for (i, (d, a)) in dst.chunks_mut(c).zip(acc.chunks(c)).enumerate() {
            let r = res.map(|r| &r[i * c..i * c + d.len()]);
            match (bias, r) {
                (Some(b), Some(r)) => d.iter_mut().zip(a).zip(b).zip(r).for_each(|(((d, &a), &b), &r)| {
                    d.write(act(a + b + r));
                }),
                (Some(b), None) => d.iter_mut().zip(a).zip(b).for_each(|((d, &a), &b)| {
                    d.write(act(a + b));
                }),
                (None, Some(r)) => d.iter_mut().zip(a).zip(r).for_each(|((d, &a), &r)| {
                    d.write(act(a + r));
                }),
                (None, None) => d.iter_mut().zip(a).for_each(|(d, &a)| {
                    d.write(act(a));
                }),
            }
        }
    }
}
