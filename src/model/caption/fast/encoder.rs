//! The caption encoder (SPEC §4.3) in eval mode on row-major buffers: input projection, CBS
//! smoothing along the feature axis, the region pad mask and three self-attention layers over
//! the 6 regions. Same operations, in the same order, as `caption::encoder`; a few dozen
//! candle ops on 6-row tensors become 4 GEMMs per layer and plain loops.

use candle_core::{bail, Result, Tensor, D};

use super::attention::attend_row;
use super::ops::{relu_in_place, values, Dense, Norm};
use crate::model::caption::encoder::{CaptionEncoder, EncoderLayer};
use crate::model::cbs;
use crate::model::config::EncoderMask;

/// The layers run after the mask is taken, so they use the few-row kernel (rounding-level
/// differences from candle); the input stage before the mask does not (see `pad_mask`).
#[derive(Debug, Clone)]
struct FastEncoderLayer {
    /// `fc_q | fc_k | fc_v` of `mhatt`.
    qkv: Dense,
    o: Dense,
    att_norm: Norm,
    ff1: Dense,
    ff2: Dense,
    ff_norm: Norm,
    heads: usize,
}

impl FastEncoderLayer {
    fn new(layer: &EncoderLayer) -> Result<Self> {
        let a = &layer.mhatt.attention;
        Ok(Self {
            qkv: Dense::concat(&[&a.fc_q, &a.fc_k, &a.fc_v])?.packed(),
            o: Dense::new(&a.fc_o)?.packed(),
            att_norm: Norm::new(&layer.mhatt.layer_norm)?,
            ff1: Dense::new(&layer.pwff.fc1)?.packed(),
            ff2: Dense::new(&layer.pwff.fc2)?.packed(),
            ff_norm: Norm::new(&layer.pwff.layer_norm)?,
            heads: a.heads,
        })
    }

    /// `h` `[B·R, d]` in place: `A = LN(h + MHA(h, h, h))`, `h ← LN(A + FF(A))`.
    fn forward(&self, h: &mut [f32], b: usize, r: usize, bias: &[f32]) {
        let d = h.len() / (b * r);
        let mut qkv = Vec::new();
        self.qkv.forward(h, b * r, &mut qkv);
        let mut att = vec![0f32; b * r * d];
        let mut scores = Vec::new();
        let scale = (1.0 / ((d / self.heads) as f64).sqrt()) as f32;
        for s in 0..b {
            let rows = &qkv[s * r * 3 * d..(s + 1) * r * 3 * d];
            let kv = |j: usize| (&rows[j * 3 * d + d..j * 3 * d + 2 * d], &rows[j * 3 * d + 2 * d..(j + 1) * 3 * d]);
            for i in 0..r {
                let q = &rows[i * 3 * d..i * 3 * d + d];
                let out = &mut att[(s * r + i) * d..(s * r + i + 1) * d];
                attend_row(q, r, kv, |j| bias[s * r + j], self.heads, scale, &mut scores, out);
            }
        }
        let mut o = Vec::new();
        self.o.forward(&att, b * r, &mut o);
        self.att_norm.add_apply(h, &o, None);
        let mut f = Vec::new();
        self.ff1.forward(h, b * r, &mut f);
        relu_in_place(&mut f);
        self.ff2.forward(&f, b * r, &mut o);
        self.ff_norm.add_apply(h, &o, None);
    }
}

/// An eval-mode copy of a [`CaptionEncoder`]'s parameters.
#[derive(Debug, Clone)]
pub struct FastEncoder {
    fc: Dense,
    layer_norm: Norm,
    /// `[regions, k]` CBS taps; `None` = plain variant.
    kernel: Option<(Vec<f32>, usize)>,
    layers: Vec<FastEncoderLayer>,
    mask_mode: EncoderMask,
    regions: usize,
    d_in: usize,
    d_model: usize,
}

impl FastEncoder {
    pub fn new(enc: &CaptionEncoder) -> Result<Self> {
        let mut fast = Self {
            fc: Dense::new(&enc.fc)?,
            layer_norm: Norm::new(&enc.layer_norm)?,
            kernel: None,
            layers: enc.layers.iter().map(FastEncoderLayer::new).collect::<Result<_>>()?,
            mask_mode: enc.mask_mode,
            regions: enc.regions,
            d_in: enc.d_in,
            d_model: enc.d_model,
        };
        if let Some(k) = &enc.kernel {
            fast.set_kernel(k)?;
        }
        Ok(fast)
    }

    /// Takes a new CBS kernel `[regions, 1, k]` (the curriculum's); a kernel that would change
    /// the feature length is refused here, as the candle encoder refuses it at forward time.
    pub fn set_kernel(&mut self, kernel: &Tensor) -> Result<()> {
        let (c, one, k) = kernel.dims3()?;
        if c != self.regions || one != 1 {
            bail!("CBS conv1d: kernel shape {:?} does not fit {} regions (need [{}, 1, k])", kernel.dims(), self.regions, self.regions);
        }
        if 2 * cbs::padding(k) + 1 != k {
            bail!("caption encoder: CBS kernel {:?} changes the feature length (use size 3 or 5)", kernel.dims());
        }
        self.kernel = Some((values(kernel)?, k));
        Ok(())
    }

    /// `feats` `[B, regions, d_in]` → levels `[B, layers, regions, d_model]` and the key mask
    /// `[B, 1, 1, regions]` (u8, 1 = masked), as [`CaptionEncoder::forward`] in eval mode.
    pub fn forward(&self, feats: &Tensor, n_boxes: &[usize]) -> Result<(Tensor, Tensor)> {
        let (b, r, d_in) = feats.dims3()?;
        if r != self.regions || d_in != self.d_in {
            bail!("caption encoder: features have shape {:?}, expected [B, {}, {}]", feats.dims(), self.regions, self.d_in);
        }
        let d = self.d_model;
        let x_in = values(feats)?;
        let mut x = Vec::new();
        self.fc.forward(&x_in, b * r, &mut x);
        let mut h = match &self.kernel {
            // H = LN(ReLU(LN(K ∗ fc(X)))): regions are the conv channels, the kernel runs along
            // the feature axis, zero padding (SPEC §4.3, §9.6); taps summed in candle's order.
            Some((taps, k)) => {
                let p = cbs::padding(*k);
                let mut out = vec![0f32; b * r * d];
                for (row_idx, (src, dst)) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)).enumerate() {
                    let taps = &taps[(row_idx % r) * k..(row_idx % r + 1) * k];
                    for (j, o) in dst.iter_mut().enumerate() {
                        let mut acc = 0f32;
                        for (t, &w) in taps.iter().enumerate() {
                            let pos = j + t;
                            let v = if pos < p || pos - p >= d { 0.0 } else { src[pos - p] };
                            acc = if t == 0 { v * w } else { acc + v * w };
                        }
                        *o = acc;
                    }
                }
                self.layer_norm.apply(&mut out);
                relu_in_place(&mut out);
                self.layer_norm.apply(&mut out);
                out
            }
            None => {
                relu_in_place(&mut x);
                self.layer_norm.apply(&mut x);
                x
            }
        };
        let mask = self.pad_mask(&h, b, n_boxes)?;
        let bias: Vec<f32> = mask.iter().map(|&m| if m == 1 { f32::NEG_INFINITY } else { 0.0 }).collect();
        let levels = self.layers.len();
        let mut out = vec![0f32; b * levels * r * d];
        for (l, layer) in self.layers.iter().enumerate() {
            layer.forward(&mut h, b, r, &bias);
            for s in 0..b {
                out[(s * levels + l) * r * d..(s * levels + l + 1) * r * d].copy_from_slice(&h[s * r * d..(s + 1) * r * d]);
            }
        }
        let device = feats.device();
        Ok((Tensor::from_vec(out, (b, levels, r, d), device)?, Tensor::from_vec(mask, (b, 1, 1, r), device)?))
    }

    fn pad_mask(&self, h: &[f32], b: usize, n_boxes: &[usize]) -> Result<Vec<u8>> {
        let (r, d) = (self.regions, self.d_model);
        match self.mask_mode {
            // The reference's exact-zero row-sum test (SPEC §9.3). With trained LayerNorm
            // parameters it masks nothing; with fresh ones (weight 1, bias 0) a row sums to a
            // few ulps around 0 and rounding decides, so the sum is candle's own reduction.
            EncoderMask::Reference => {
                let sums = Tensor::from_slice(h, (b * r, d), &candle_core::Device::Cpu)?.sum(D::Minus1)?;
                Ok(values(&sums)?.iter().map(|&s| u8::from(s == 0.0)).collect())
            }
            EncoderMask::BoxCount => crate::model::caption::encoder::box_count_mask(n_boxes, b, r),
        }
    }
}
