//! The paper's extractor: CIFAR-style ResNet18 with CBS kernels (SPEC §1.1), keys as the
//! authors' state_dict (`conv1`, `kernel1`, `bn1`, `layer{L}.{b}.{conv1,kernel1,bn1,conv2,
//! kernel2,bn2,shortcut.0,shortcut.1}`). No max-pool and a 3×3 stride-1 stem: layer1 runs at
//! the full 224² resolution.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::conv_bn::{global_avg_pool, ConvBn, ConvSpec};

/// The ResNet BasicBlock shared by both extractors: conv3×3 (stride) → [CBS] → BN → ReLU →
/// conv3×3 → [CBS] → BN, plus the identity or a 1×1 projection shortcut (`shortcut.0/1` in the
/// authors' CIFAR net, `downsample.0/1` in torchvision's).
pub struct BasicBlock {
    pub conv1: ConvBn,
    pub conv2: ConvBn,
    pub shortcut: Option<ConvBn>,
}

impl BasicBlock {
    pub fn with_shortcut_name(cin: usize, planes: usize, stride: usize, cbs: bool, shortcut_name: &str, vb: VarBuilder) -> Result<Self> {
        let k = |name: &str| if cbs { Some(vb.pp(name)) } else { None };
        let conv1 = ConvBn::new(
            ConvSpec { cin, cout: planes, k: 3, stride, padding: 1 },
            vb.pp("conv1"),
            k("kernel1"),
            vb.pp("bn1"),
        )?;
        let conv2 = ConvBn::new(
            ConvSpec { cin: planes, cout: planes, k: 3, stride: 1, padding: 1 },
            vb.pp("conv2"),
            k("kernel2"),
            vb.pp("bn2"),
        )?;
        let shortcut = if stride != 1 || cin != planes {
            Some(ConvBn::new(
                ConvSpec { cin, cout: planes, k: 1, stride, padding: 0 },
                vb.pp(format!("{shortcut_name}.0")),
                None,
                vb.pp(format!("{shortcut_name}.1")),
            )?)
        } else {
            None
        };
        Ok(Self { conv1, conv2, shortcut })
    }

    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.conv1.forward_t(x, train)?.relu()?;
        let h = self.conv2.forward_t(&h, train)?;
        let s = match &self.shortcut {
            Some(sc) => sc.forward_t(x, train)?,
            None => x.clone(),
        };
        (h + s)?.relu()
    }

    pub fn units_mut(&mut self) -> Vec<&mut ConvBn> {
        let mut v = vec![&mut self.conv1, &mut self.conv2];
        if let Some(s) = self.shortcut.as_mut() {
            v.push(s);
        }
        v
    }
}

/// The four ResNet18 layers (`layer1`–`layer4`, two BasicBlocks each, widths base·1/2/4/8,
/// stride 2 at the first block of layers 2–4): shared by both extractors.
pub fn resnet18_layers(base_width: usize, cbs: bool, shortcut_name: &str, vb: &VarBuilder) -> Result<Vec<BasicBlock>> {
    let mut blocks = vec![];
    let mut cin = base_width;
    for layer in 0..4 {
        let planes = base_width << layer;
        for b in 0..2 {
            let stride = if layer > 0 && b == 0 { 2 } else { 1 };
            blocks.push(BasicBlock::with_shortcut_name(cin, planes, stride, cbs, shortcut_name, vb.pp(format!("layer{}.{b}", layer + 1)))?);
            cin = planes;
        }
    }
    Ok(blocks)
}

pub struct CifarResNet18 {
    pub stem: ConvBn,
    pub blocks: Vec<BasicBlock>,
}

impl CifarResNet18 {
    pub fn new(base_width: usize, cbs: bool, vb: VarBuilder) -> Result<Self> {
        let stem = ConvBn::new(
            ConvSpec { cin: 3, cout: base_width, k: 3, stride: 1, padding: 1 },
            vb.pp("conv1"),
            cbs.then(|| vb.pp("kernel1")),
            vb.pp("bn1"),
        )?;
        Ok(Self { stem, blocks: resnet18_layers(base_width, cbs, "shortcut", &vb)? })
    }

    /// `x [B, 3, 224, 224]` in [0, 1] RGB → pooled features `[B, 8·base_width]` (post-ReLU).
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let mut h = self.stem.forward_t(x, train)?.relu()?;
        for b in &self.blocks {
            h = b.forward_t(&h, train)?;
        }
        global_avg_pool(&h)
    }

    /// Every conv unit: stem first, then blocks in order.
    pub fn units_mut(&mut self) -> Vec<&mut ConvBn> {
        let mut v = vec![&mut self.stem];
        for b in &mut self.blocks {
            v.extend(b.units_mut());
        }
        v
    }

    /// Install the CBS kernels of SPEC §2.2: LoG in the stem, Gaussian in every block.
    pub fn set_cbs_kernels(&mut self, stem_log: &Tensor, block_gauss: impl Fn(usize) -> Result<Tensor>) -> Result<()> {
        self.stem.set_cbs_kernel(stem_log.clone());
        for b in &mut self.blocks {
            let c = b.conv1.out_channels();
            b.conv1.set_cbs_kernel(block_gauss(c)?);
            b.conv2.set_cbs_kernel(block_gauss(c)?);
        }
        Ok(())
    }
}
