//! What follows a conv inside a ResNet: + bias (the folded BatchNorm), + the residual, ReLU.
//! Applied to a tile right after its GEMM, while it is still in cache, instead of as three
//! passes over the whole map.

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
    /// the padded output).
    pub fn apply_into(dst: &mut [f32], acc: &[f32], bias: Option<&[f32]>, res: Option<&[f32]>, relu: bool) {
        dst.copy_from_slice(acc);
        let c = dst.len();
        if let Some(b) = bias {
            for px in dst.chunks_exact_mut(b.len()) {
                for (v, b) in px.iter_mut().zip(b) {
                    *v += *b;
                }
            }
        }
        if let Some(r) = res {
            for (v, r) in dst.iter_mut().zip(&r[..c]) {
                *v += *r;
            }
        }
        if relu {
            for v in dst.iter_mut() {
                *v = v.max(0.0);
            }
        }
    }
}
