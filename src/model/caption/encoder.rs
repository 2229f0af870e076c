//! Caption encoder (SPEC §4.3): input projection (with the CBS smoothing of the authors'
//! `MemoryAugmentedEncoder_CBS`, or the plain variant), the region pad mask, and three
//! self-attention layers whose outputs are all kept for the meshed decoder.

use candle_core::{bail, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::attention::{mask_to_bias, MultiHeadAttention};
use super::layers::{Linear, dropout, linear, BiasInit, LayerNorm, PositionWiseFeedForward};
use crate::model::cbs;
use crate::model::config::{CaptionConfig, EncoderMask};

/// σ of the caption kernel at the start of training (SPEC §2.2).
pub const INITIAL_SIGMA: f64 = 1.0;
/// Size of the caption kernel along the feature axis (`kernel_sizex`).
pub const KERNEL_SIZE: usize = 3;

/// `H ← LN_2(A + FF(A))`, `A = LN_1(H + MHA(H, H, H))` (M2's `EncoderLayer`).
#[derive(Debug, Clone)]
pub(crate) struct EncoderLayer {
    pub(crate) mhatt: MultiHeadAttention,
    pub(crate) pwff: PositionWiseFeedForward,
}

impl EncoderLayer {
    fn new(vb: &VarBuilder, cfg: &CaptionConfig) -> Result<Self> {
        Ok(Self {
            mhatt: MultiHeadAttention::new(&vb.pp("mhatt"), cfg.d_model, cfg.heads)?,
            pwff: PositionWiseFeedForward::new(&vb.pp("pwff"), cfg.d_model, cfg.d_ff)?,
        })
    }

    fn forward(&self, h: &Tensor, bias: &Tensor, train: bool) -> Result<Tensor> {
        let a = self.mhatt.forward(h, h, h, bias, train)?;
        self.pwff.forward(&a, train)
    }
}

#[derive(Debug, Clone)]
pub struct CaptionEncoder {
    pub(crate) fc: Linear,
    /// Applied after the kernel and again after ReLU/dropout (the authors reuse one module).
    pub(crate) layer_norm: LayerNorm,
    /// Depthwise `[regions, 1, k]` kernel along the feature axis; `None` = plain variant.
    pub(crate) kernel: Option<Tensor>,
    pub(crate) layers: Vec<EncoderLayer>,
    pub(crate) mask_mode: EncoderMask,
    pub(crate) regions: usize,
    pub(crate) d_in: usize,
    pub(crate) d_model: usize,
}

impl CaptionEncoder {
    /// `vb` at `caption.encoder`.
    pub fn new(cfg: &CaptionConfig, d_in: usize, vb: &VarBuilder) -> Result<Self> {
        let kernel = if cfg.cbs {
            let name = "kernel1.weight";
            // Stored kernels are used as they are, never rebuilt from σ (SPEC §2.3). A fresh
            // model gets a variable too (zeros here), so that the kernel is saved with the
            // weights and the curriculum can rewrite it in place: `model::init` installs the
            // σ = 1 kernel into every fresh CBS variable. It is excluded from the optimiser.
            let k = vb.get_with_hints((cfg.regions, 1, KERNEL_SIZE), name, candle_nn::Init::Const(0.0))?;
            Some(k.detach())
        } else {
            None
        };
        let ml = vb.pp("MLencoder").pp("layers");
        let layers = (0..cfg.encoder_layers)
            .map(|i| EncoderLayer::new(&ml.pp(i), cfg))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            fc: linear(&vb.pp("fc"), d_in, cfg.d_model, Some(BiasInit::TorchDefault))?,
            layer_norm: LayerNorm::new(&vb.pp("layer_norm"), cfg.d_model)?,
            kernel,
            layers,
            mask_mode: cfg.encoder_mask,
            regions: cfg.regions,
            d_in,
            d_model: cfg.d_model,
        })
    }

    /// The CBS kernel in use (`None` for the plain variant).
    pub fn kernel(&self) -> Option<&Tensor> {
        self.kernel.as_ref()
    }

    /// Replaces the CBS kernel (ignored by the plain variant, which has none).
    pub fn set_kernel(&mut self, kernel: Tensor) {
        if self.kernel.is_some() {
            self.kernel = Some(kernel.detach());
        }
    }

    /// `feats` `[B, regions, d_in]` → levels `[B, layers, regions, d_model]`, mask `[B,1,1,regions]` (u8).
    pub fn forward(&self, feats: &Tensor, n_boxes: &[usize], train: bool) -> Result<(Tensor, Tensor)> {
        let (_, r, d) = feats.dims3()?;
        if r != self.regions || d != self.d_in {
            bail!("caption encoder: features have shape {:?}, expected [B, {}, {}]", feats.dims(), self.regions, self.d_in);
        }
        let x = self.fc.forward(feats)?;
        let h = match &self.kernel {
            // H = LN(Dropout(ReLU(LN(K ∗ fc(X))))): regions are the conv channels, the kernel
            // runs along the feature axis (SPEC §4.3, §9.6).
            Some(k) => {
                let smoothed = cbs::depthwise_conv1d(&x, k)?;
                if smoothed.dim(D::Minus1)? != self.d_model {
                    bail!("caption encoder: CBS kernel {:?} changes the feature length (use size 3 or 5)", k.dims());
                }
                let inner = self.layer_norm.forward(&smoothed)?.relu()?;
                self.layer_norm.forward(&dropout(&inner, train)?)?
            }
            None => self.layer_norm.forward(&dropout(&x.relu()?, train)?)?,
        };
        let mask = self.pad_mask(&h, n_boxes)?;
        let bias = mask_to_bias(&mask)?;
        let mut levels = Vec::with_capacity(self.layers.len());
        let mut out = h;
        for layer in &self.layers {
            out = layer.forward(&out, &bias, train)?;
            levels.push(out.clone());
        }
        Ok((Tensor::stack(&levels, 1)?, mask))
    }

    fn pad_mask(&self, h: &Tensor, n_boxes: &[usize]) -> Result<Tensor> {
        let (b, r, _) = h.dims3()?;
        match self.mask_mode {
            // The reference tests the post-LayerNorm rows for an exact zero sum, which in
            // practice masks nothing; reproduced for parity (SPEC §9.3).
            EncoderMask::Reference => h.sum(D::Minus1)?.eq(0f64)?.reshape((b, 1, 1, r)),
            EncoderMask::BoxCount => Tensor::from_vec(box_count_mask(n_boxes, b, r)?, (b, 1, 1, r), h.device()),
        }
    }
}

/// The box-count padding mask, `[b·r]` row-major: 1 for the region slots past each sample's
/// `n_boxes` (shared by the candle and the fast encoder).
pub(crate) fn box_count_mask(n_boxes: &[usize], b: usize, r: usize) -> Result<Vec<u8>> {
    if n_boxes.len() != b {
        bail!("caption encoder: n_boxes has {} entries for a batch of {b}", n_boxes.len());
    }
    let mut m = Vec::with_capacity(b * r);
    for (i, &n) in n_boxes.iter().enumerate() {
        if n == 0 || n > r {
            bail!("caption encoder: n_boxes[{i}] = {n}, must be in 1..={r}");
        }
        m.extend((0..r).map(|j| u8::from(j >= n)));
    }
    Ok(m)
}
