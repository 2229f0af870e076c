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
        let c = bias.map_or(dst.len(), <[f32]>::len);
        for (i, (d, a)) in dst.chunks_mut(c).zip(acc.chunks(c)).enumerate() {
            for (j, (d, &a)) in d.iter_mut().zip(a).enumerate() {
                let mut v = a;
                if let Some(b) = bias {
                    v += b[j];
                }
                if let Some(r) = res {
                    v += r[i * c + j];
                }
                if relu {
                    v = v.max(0.0);
                }
                d.write(v);
            }
        }
    }
}
