//! What follows a conv inside a ResNet: + bias (the folded BatchNorm), + the residual, ReLU.
//! Applied to a tile right after its GEMM, while it is still in cache, instead of as three
//! passes over the whole map.

use std::mem::MaybeUninit;

use super::simd::simd_fn;

/// The optional parts of the epilogue; the bias belongs to the weights.
#[derive(Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// Added element by element; must have the output's geometry (batch, size, channels, padding).
    pub residual: Option<&'a super::nhwc::PaddedNhwc>,
    pub relu: bool,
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
