//! Our `frame` extractor: the standard ImageNet-stem ResNet18 trunk (7×7/2 conv, 3×3/2
//! max-pool, layers at strides 4–32), keys as torchvision (`downsample.0/1`), run once over
//! the whole frame. Boxes get their 512-d feature by RoIAlign on the last map.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::cifar_resnet::{resnet18_layers, BasicBlock};
use super::conv_bn::{ConvBn, ConvSpec};

pub struct ImageNetResNet18 {
    pub stem: ConvBn,
    pub blocks: Vec<BasicBlock>,
}

impl ImageNetResNet18 {
    pub fn new(base_width: usize, vb: VarBuilder) -> Result<Self> {
        let stem = ConvBn::new(ConvSpec { cin: 3, cout: base_width, k: 7, stride: 2, padding: 3 }, vb.pp("conv1"), None, vb.pp("bn1"))?;
        Ok(Self { stem, blocks: resnet18_layers(base_width, false, "downsample", &vb)? })
    }

    /// `x [B, 3, H, W]` in [0, 1] RGB → the stride-32 feature map `[B, 8·base_width, H/32, W/32]`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.stem.forward_t(x, train)?.relu()?;
        // Max-pool 3×3/2 with padding 1: after ReLU every value is ≥ 0, so zero padding gives
        // the same maxima as PyTorch's -inf padding.
        let mut h = if train { max_pool_3x3_s2(&h)? } else { h.pad_with_zeros(2, 1, 1)?.pad_with_zeros(3, 1, 1)?.max_pool2d_with_stride(3, 2)? };
        for b in &self.blocks {
            h = b.forward_t(&h, train)?;
        }
        Ok(h)
    }

    pub fn units_mut(&mut self) -> Vec<&mut ConvBn> {
        let mut v = vec![&mut self.stem];
        for b in &mut self.blocks {
            v.extend(b.units_mut());
        }
        v
    }
}

/// Max-pool 3×3 / stride 2 / padding 1 as the max of nine strided views, so it has a
/// backward pass (candle's max-pool backward needs kernel == stride). Inputs are post-ReLU
/// (≥ 0), so zero padding is exact.
pub fn max_pool_3x3_s2(x: &Tensor) -> Result<Tensor> {
    let (b, c, h, w) = x.dims4()?;
    let (oh, ow) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
    // Pad so that every tap can take 2·out elements starting at its offset.
    let xp = x.pad_with_zeros(2, 1, 2 * oh + 1 - h)?.pad_with_zeros(3, 1, 2 * ow + 1 - w)?;
    let mut out: Option<Tensor> = None;
    for dy in 0..3 {
        let rows = xp.narrow(2, dy, 2 * oh)?.contiguous()?.reshape((b, c, oh, 2, 2 * ow + 2))?.narrow(3, 0, 1)?.squeeze(3)?;
        for dx in 0..3 {
            let tap = rows.narrow(3, dx, 2 * ow)?.contiguous()?.reshape((b, c, oh, ow, 2))?.narrow(4, 0, 1)?.squeeze(4)?;
            out = Some(match out {
                None => tap,
                Some(m) => m.maximum(&tap)?,
            });
        }
    }
    Ok(out.expect("nine taps"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn differentiable_max_pool_equals_candle_max_pool() {
        for (h, w) in [(8, 10), (7, 9), (5, 4)] {
            let x = Tensor::rand(0f32, 1f32, (2, 3, h, w), &candle_core::Device::Cpu).unwrap();
            let a = max_pool_3x3_s2(&x).unwrap();
            let b = x.pad_with_zeros(2, 1, 1).unwrap().pad_with_zeros(3, 1, 1).unwrap().max_pool2d_with_stride(3, 2).unwrap();
            assert_eq!(a.dims(), b.dims());
            let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(d, 0.0);
        }
    }
}
