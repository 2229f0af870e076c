//! Both ResNet18 trunks on the fast CPU kernels (`model::kernels`), built from a folded
//! candle net: weights repacked once, activations in padded NHWC from the stem to the last
//! block. Inference only; the candle net stays the reference and the training path.

use candle_core::{bail, Device, Result, Tensor};

use super::cifar_resnet::{BasicBlock, CifarResNet18};
use super::conv_bn::ConvBn;
use super::imagenet_resnet::ImageNetResNet18;
use crate::model::kernels::{pool, Bf16Map, ConvWeights, DepthwiseWeights, Epilogue, PaddedNhwc};

/// Conv → [CBS depthwise] → + bias, with the epilogue after the last linear op.
struct FastUnit {
    conv: ConvWeights,
    cbs: Option<DepthwiseWeights>,
}

impl FastUnit {
    fn new(u: &ConvBn) -> Result<Self> {
        let Some(f) = u.folded_weights()? else { bail!("fast extractor: fold BatchNorm before building it") };
        Ok(match f.cbs {
            // BN sits after the CBS kernel, so the conv has no bias of its own.
            Some(k) => Self {
                conv: ConvWeights::from_oihw(f.conv, None, f.stride, f.padding)?,
                cbs: Some(DepthwiseWeights::from_kernel(k, &f.bias)?),
            },
            None => Self { conv: ConvWeights::from_oihw(f.conv, Some(&f.bias), f.stride, f.padding)?, cbs: None },
        })
    }

    /// `xb`: `x` rounded to bf16, given when some unit reading `x` computes in bf16.
    fn forward(&self, x: &PaddedNhwc, xb: Option<&Bf16Map>, ep: Epilogue, out_pad: usize) -> Result<PaddedNhwc> {
        let conv = |ep, pad| match xb {
            Some(xb) if self.conv.has_bf16() => self.conv.forward_bf16(x, xb, ep, pad),
            _ => self.conv.forward(x, ep, pad),
        };
        match &self.cbs {
            None => conv(ep, out_pad),
            Some(dw) => {
                let y = conv(Epilogue::default(), 1)?;
                dw.forward(&y, ep, out_pad)
            }
        }
    }

    /// bf16 where the conv can (output channels a multiple of 16); the CBS depthwise kernel
    /// stays f32 (it is memory-bound, bf16 would only add rounding).
    fn set_precision(&mut self, p: Precision) -> Result<()> {
        match p {
            Precision::F32 => self.conv.disable_bf16(),
            Precision::Bf16 if self.conv.cout % 16 == 0 => self.conv.enable_bf16()?,
            Precision::Bf16 => {}
        }
        Ok(())
    }
}

/// `x` rounded to bf16 if any of `units` will read it in bf16.
fn bf16_input(x: &PaddedNhwc, units: &[Option<&FastUnit>]) -> Option<Bf16Map> {
    units.iter().flatten().any(|u| u.conv.has_bf16()).then(|| Bf16Map::from_f32(x))
}

struct FastBlock {
    conv1: FastUnit,
    conv2: FastUnit,
    shortcut: Option<FastUnit>,
}

impl FastBlock {
    fn new(b: &BasicBlock) -> Result<Self> {
        Ok(Self {
            conv1: FastUnit::new(&b.conv1)?,
            conv2: FastUnit::new(&b.conv2)?,
            shortcut: b.shortcut.as_ref().map(FastUnit::new).transpose()?,
        })
    }

    /// Every map between blocks has a border of 1: what the 3×3 convs read as padding.
    fn forward(&self, x: &PaddedNhwc) -> Result<PaddedNhwc> {
        // conv1 and the shortcut read the same map: round it once.
        let xb = bf16_input(x, &[Some(&self.conv1), self.shortcut.as_ref()]);
        let h = self.conv1.forward(x, xb.as_ref(), Epilogue { residual: None, relu: true }, 1)?;
        let s;
        let residual = match &self.shortcut {
            Some(sc) => {
                s = sc.forward(x, xb.as_ref(), Epilogue::default(), 1)?;
                &s
            }
            None => x,
        };
        drop(xb);
        let hb = bf16_input(&h, &[Some(&self.conv2)]);
        self.conv2.forward(&h, hb.as_ref(), Epilogue { residual: Some(residual), relu: true }, 1)
    }

    fn units_mut(&mut self) -> impl Iterator<Item = &mut FastUnit> {
        [Some(&mut self.conv1), Some(&mut self.conv2), self.shortcut.as_mut()].into_iter().flatten()
    }
}

/// Arithmetic of the fast convolutions: f32 throughout, or bf16 products with f32
/// accumulation on AMX (opt-in; see `kernels::conv_bf16`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Precision {
    F32,
    Bf16,
}

impl Precision {
    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }
}

/// Which stem: the CIFAR net's 3×3/1 conv, or the ImageNet 7×7/2 conv + 3×3/2 max-pool.
enum Stem {
    Cifar,
    ImageNet,
}

pub struct FastResNet18 {
    stem_kind: Stem,
    stem: FastUnit,
    blocks: Vec<FastBlock>,
    precision: Precision,
}

impl FastResNet18 {
    pub fn from_cifar(net: &CifarResNet18) -> Result<Self> {
        Ok(Self { stem_kind: Stem::Cifar, stem: FastUnit::new(&net.stem)?, blocks: Self::blocks(&net.blocks)?, precision: Precision::F32 })
    }

    pub fn from_imagenet(net: &ImageNetResNet18) -> Result<Self> {
        Ok(Self { stem_kind: Stem::ImageNet, stem: FastUnit::new(&net.stem)?, blocks: Self::blocks(&net.blocks)?, precision: Precision::F32 })
    }

    fn blocks(blocks: &[BasicBlock]) -> Result<Vec<FastBlock>> {
        blocks.iter().map(FastBlock::new).collect()
    }

    /// Switch every conv to `p`. bf16 needs AMX (`kernels::amx::available`); on failure the
    /// net is left in f32 and the error says why.
    pub fn set_precision(&mut self, p: Precision) -> Result<()> {
        let mut result = self.units_mut().try_for_each(|u| u.set_precision(p));
        if result.is_ok() && p == Precision::Bf16 && !self.units_mut().any(|u| u.conv.has_bf16()) {
            result = Err(candle_core::Error::Msg("bf16: no conv of this net has a multiple of 16 output channels (an AMX tile's width)".into()));
        }
        if result.is_err() {
            self.units_mut().for_each(|u| u.conv.disable_bf16());
            self.precision = Precision::F32;
        } else {
            self.precision = p;
        }
        result
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    fn units_mut(&mut self) -> impl Iterator<Item = &mut FastUnit> {
        std::iter::once(&mut self.stem).chain(self.blocks.iter_mut().flat_map(FastBlock::units_mut))
    }

    /// `x [B, 3, H, W]` → the last block's output, padded NHWC.
    pub fn trunk(&self, x: &Tensor) -> Result<PaddedNhwc> {
        let mut h = PaddedNhwc::from_nchw(x, self.stem.conv.padding)?;
        let hb = bf16_input(&h, &[Some(&self.stem)]);
        h = self.stem.forward(&h, hb.as_ref(), Epilogue { residual: None, relu: true }, 1)?;
        if let Stem::ImageNet = self.stem_kind {
            h = pool::max_pool_3x3_s2(&h, 1)?;
        }
        for b in &self.blocks {
            h = b.forward(&h)?;
        }
        Ok(h)
    }

    /// CIFAR variant: pooled features `[B, C]`.
    pub fn pooled(&self, x: &Tensor, device: &Device) -> Result<Tensor> {
        pool::global_avg_pool(&self.trunk(x)?, device)
    }

    /// ImageNet variant: the stride-32 map `[B, C, H/32, W/32]`, for RoIAlign.
    pub fn feature_map(&self, x: &Tensor, device: &Device) -> Result<Tensor> {
        self.trunk(x)?.to_nchw(device)
    }
}
