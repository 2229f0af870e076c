//! Our `frame` extractor: the standard ImageNet-stem ResNet18 trunk (7×7/2 conv, 3×3/2
//! max-pool, layers at strides 4–32), keys as torchvision (`downsample.0/1`), run once over
//! the whole frame. Boxes get their 512-d feature by RoIAlign on the last map.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::conv_bn::{ConvBn, ConvSpec};

pub struct Block {
    conv1: ConvBn,
    conv2: ConvBn,
    downsample: Option<ConvBn>,
}

impl Block {
    fn new(cin: usize, planes: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let conv1 = ConvBn::new(ConvSpec { cin, cout: planes, k: 3, stride, padding: 1 }, vb.pp("conv1"), None, vb.pp("bn1"))?;
        let conv2 =
            ConvBn::new(ConvSpec { cin: planes, cout: planes, k: 3, stride: 1, padding: 1 }, vb.pp("conv2"), None, vb.pp("bn2"))?;
        let downsample = if stride != 1 || cin != planes {
            Some(ConvBn::new(
                ConvSpec { cin, cout: planes, k: 1, stride, padding: 0 },
                vb.pp("downsample.0"),
                None,
                vb.pp("downsample.1"),
            )?)
        } else {
            None
        };
        Ok(Self { conv1, conv2, downsample })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.conv1.forward_t(x, train)?.relu()?;
        let h = self.conv2.forward_t(&h, train)?;
        let s = match &self.downsample {
            Some(d) => d.forward_t(x, train)?,
            None => x.clone(),
        };
        (h + s)?.relu()
    }
}

pub struct ImageNetResNet18 {
    stem: ConvBn,
    blocks: Vec<Block>,
}

impl ImageNetResNet18 {
    pub fn new(base_width: usize, vb: VarBuilder) -> Result<Self> {
        let stem = ConvBn::new(ConvSpec { cin: 3, cout: base_width, k: 7, stride: 2, padding: 3 }, vb.pp("conv1"), None, vb.pp("bn1"))?;
        let mut blocks = vec![];
        let mut cin = base_width;
        for layer in 0..4 {
            let planes = base_width << layer;
            for b in 0..2 {
                let stride = if layer > 0 && b == 0 { 2 } else { 1 };
                blocks.push(Block::new(cin, planes, stride, vb.pp(format!("layer{}.{b}", layer + 1)))?);
                cin = planes;
            }
        }
        Ok(Self { stem, blocks })
    }

    /// `x [B, 3, H, W]` in [0, 1] RGB → the stride-32 feature map `[B, 8·base_width, H/32, W/32]`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.stem.forward_t(x, train)?.relu()?;
        // Max-pool 3×3/2 with padding 1: after ReLU every value is ≥ 0, so zero padding gives
        // the same maxima as PyTorch's -inf padding.
        let h = h.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?.max_pool2d_with_stride(3, 2)?;
        let mut h = h;
        for b in &self.blocks {
            h = b.forward_t(&h, train)?;
        }
        Ok(h)
    }

    pub fn units_mut(&mut self) -> Vec<&mut ConvBn> {
        let mut v = vec![&mut self.stem];
        for b in &mut self.blocks {
            v.push(&mut b.conv1);
            v.push(&mut b.conv2);
            if let Some(d) = b.downsample.as_mut() {
                v.push(d);
            }
        }
        v
    }
}
