//! Both ResNet18 trunks on the fast CPU kernels (`model::kernels`), built from a folded
//! candle net: weights repacked once, activations in padded NHWC from the stem to the last
//! block. Inference only; the candle net stays the reference and the training path.

use candle_core::{bail, Device, Result, Tensor};

use super::cifar_resnet::{BasicBlock, CifarResNet18};
use super::conv_bn::ConvBn;
use super::imagenet_resnet::ImageNetResNet18;
use crate::model::kernels::{pool, ConvWeights, DepthwiseWeights, Epilogue, PaddedNhwc};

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

    fn forward(&self, x: &PaddedNhwc, ep: Epilogue, out_pad: usize) -> Result<PaddedNhwc> {
        match &self.cbs {
            None => self.conv.forward(x, ep, out_pad),
            Some(dw) => {
                let y = self.conv.forward(x, Epilogue::default(), 1)?;
                dw.forward(&y, ep, out_pad)
            }
        }
    }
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
        let h = self.conv1.forward(x, Epilogue { residual: None, relu: true }, 1)?;
        let s;
        let residual = match &self.shortcut {
            Some(sc) => {
                s = sc.forward(x, Epilogue::default(), 1)?;
                &s
            }
            None => x,
        };
        self.conv2.forward(&h, Epilogue { residual: Some(residual), relu: true }, 1)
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
}

impl FastResNet18 {
    pub fn from_cifar(net: &CifarResNet18) -> Result<Self> {
        Ok(Self { stem_kind: Stem::Cifar, stem: FastUnit::new(&net.stem)?, blocks: Self::blocks(&net.blocks)? })
    }

    pub fn from_imagenet(net: &ImageNetResNet18) -> Result<Self> {
        Ok(Self { stem_kind: Stem::ImageNet, stem: FastUnit::new(&net.stem)?, blocks: Self::blocks(&net.blocks)? })
    }

    fn blocks(blocks: &[BasicBlock]) -> Result<Vec<FastBlock>> {
        blocks.iter().map(FastBlock::new).collect()
    }

    /// `x [B, 3, H, W]` → the last block's output, padded NHWC.
    pub fn trunk(&self, x: &Tensor) -> Result<PaddedNhwc> {
        let mut h = PaddedNhwc::from_nchw(x, self.stem.conv.padding)?;
        h = self.stem.forward(&h, Epilogue { residual: None, relu: true }, 1)?;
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
