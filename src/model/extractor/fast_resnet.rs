//! Both ResNet18 trunks on the fast CPU kernels (`model::kernels`), built from a folded
//! candle net: weights repacked once, activations in padded NHWC from the stem to the last
//! block. Inference only; the candle net stays the reference and the training path.

use candle_core::{bail, Device, Result, Tensor};

use super::cifar_resnet::{BasicBlock, CifarResNet18};
use super::conv_bn::ConvBn;
use super::imagenet_resnet::ImageNetResNet18;
use crate::model::kernels::{conv_pooled, conv_smoothed, pool, Bf16Map, Bf16Outputs, ConvWeights, DepthwiseWeights, Epilogue, PaddedNhwc, Residual};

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

    /// `act(unit(x) + bias + residual)` as the maps `want` names. A bf16 conv reads `x.bf16`
    /// and writes the rounded copy in its own epilogue; otherwise the f32 result is rounded
    /// after, where asked.
    fn forward(&self, x: &Act, ep: Epilogue, out_pad: usize, want: Want) -> Result<Act> {
        let xb = x.bf16.as_ref().filter(|_| self.conv.has_bf16());
        match (&self.cbs, xb) {
            (None, Some(xb)) => {
                let (f32, bf16) = self.conv.forward_bf16_to(xb, ep, out_pad, Bf16Outputs::new(want.f32, want.bf16))?;
                Ok(Act { f32, bf16 })
            }
            (None, None) => Ok(Act::from_f32(self.conv.forward(x.f32()?, ep, out_pad)?, want)),
            (Some(dw), Some(xb)) => {
                let (f32, bf16) = conv_smoothed::forward_bf16_smoothed(&self.conv, dw, xb, ep, out_pad, Bf16Outputs::new(want.f32, want.bf16))?;
                Ok(Act { f32, bf16 })
            }
            // f32 on the direct kernel, where the map is large: in row bands as well
            // (`conv_smoothed`, the same values).
            (Some(dw), None) if conv_smoothed::f32_bands_pay(&self.conv, x.f32()?) => {
                let (f32, bf16) = conv_smoothed::forward_smoothed(&self.conv, dw, x.f32()?, ep, out_pad, Bf16Outputs::new(want.f32, want.bf16))?;
                Ok(Act { f32, bf16 })
            }
            (Some(dw), None) => {
                let y = self.conv.forward(x.f32()?, Epilogue::default(), 1)?;
                let (f32, bf16) = dw.forward_to(&y, ep, out_pad, Bf16Outputs::new(want.f32, want.bf16))?;
                Ok(Act { f32, bf16 })
            }
        }
    }

    /// `act(unit(xb) + bias + acc)` written over `acc` (bf16 only): the residual add in place.
    fn forward_onto(&self, xb: &Bf16Map, relu: bool, acc: Bf16Map) -> Result<Bf16Map> {
        match &self.cbs {
            None => self.conv.forward_bf16_onto(xb, relu, acc),
            Some(dw) => conv_smoothed::forward_bf16_smoothed_onto(&self.conv, dw, xb, relu, acc),
        }
    }

    fn reads_bf16(&self) -> bool {
        self.conv.has_bf16()
    }

    /// bf16 where the conv can (output channels a multiple of 16); the CBS depthwise kernel
    /// stays f32 (it is memory-bound, bf16 would only add rounding).
    fn set_precision(&mut self, p: Precision) -> Result<()> {
        match p {
            Precision::F32 => self.conv.disable_bf16(),
            Precision::Bf16 if self.conv.cout.is_multiple_of(16) => self.conv.enable_bf16()?,
            Precision::Bf16 => {}
        }
        Ok(())
    }
}

/// One activation map as its consumers need it: f32 (f32 convs, f32 residuals, the max-pool,
/// the trunk's output), bf16 (the input of bf16 convs, bf16 residuals), or both. Dropping the
/// f32 copy of a map only bf16 readers use (a block's inner map; in bf16 every map between
/// blocks) saves writing it; the bf16 values are the same either way.
struct Act {
    f32: Option<PaddedNhwc>,
    bf16: Option<Bf16Map>,
}

/// Which forms of a map its consumers read.
#[derive(Clone, Copy)]
struct Want {
    f32: bool,
    bf16: bool,
}

impl Act {
    /// An f32 result (the input, the max-pool's output, an f32 conv's or CBS unit's), rounded
    /// to bf16 where wanted.
    fn from_f32(y: PaddedNhwc, want: Want) -> Self {
        let bf16 = want.bf16.then(|| Bf16Map::from_f32(&y));
        Self { f32: Some(y), bf16 }
    }

    fn f32(&self) -> Result<&PaddedNhwc> {
        self.f32.as_ref().ok_or_else(|| candle_core::Error::Msg("fast extractor: an f32 map was needed but only its bf16 copy was kept".into()))
    }

    /// This map as a residual: its bf16 copy where `bf16`, else its f32 values.
    fn residual(&self, bf16: bool) -> Result<Residual<'_>> {
        if bf16 {
            let b = self.bf16.as_ref().ok_or_else(|| candle_core::Error::Msg("fast extractor: a bf16 residual was needed but only the f32 map was kept".into()))?;
            Ok(Residual::Bf16(b))
        } else {
            Ok(Residual::F32(self.f32()?))
        }
    }

    fn into_f32(self) -> Result<PaddedNhwc> {
        self.f32.ok_or_else(|| candle_core::Error::Msg("fast extractor: the trunk's output was not kept in f32".into()))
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

    /// Every map between blocks has a border of 1: what the 3×3 convs read as padding. `want`:
    /// the forms of the output the next block (or the trunk's end) reads. Where conv2 computes
    /// in bf16 it adds the residual in bf16 too: the identity residual is then the bf16 map
    /// conv1 reads anyway, and no map between blocks is kept in f32 (half the bytes of the
    /// memory-bound residual add; docs/PERFORMANCE.md, log entry 47). Where conv2 is a plain
    /// bf16 conv and only bf16 readers follow, it writes its sum over the residual's own map
    /// (the block's input, or the shortcut's output), which nothing reads after it.
    fn forward(&self, x: Act, want: Want) -> Result<Act> {
        let inner = Want { f32: !self.conv2.reads_bf16(), bf16: self.conv2.reads_bf16() };
        let h = self.conv1.forward(&x, Epilogue { residual: None, relu: true }, 1, inner)?;
        let bf16_residual = self.adds_bf16_residual();
        let mut residual = match &self.shortcut {
            Some(sc) => sc.forward(&x, Epilogue::default(), 1, Want { f32: !bf16_residual, bf16: bf16_residual })?,
            None => x,
        };
        let onto = bf16_residual && !want.f32 && h.bf16.is_some() && residual.bf16.is_some();
        if onto {
            let (hb, acc) = (h.bf16.as_ref().expect("checked above"), residual.bf16.take().expect("checked above"));
            return Ok(Act { f32: None, bf16: Some(self.conv2.forward_onto(hb, true, acc)?) });
        }
        self.conv2.forward(&h, Epilogue { residual: Some(residual.residual(bf16_residual)?), relu: true }, 1, want)
    }

    /// The forms of its input this block reads: bf16 where conv1 or the shortcut computes in
    /// bf16 or where the identity residual is added in bf16, f32 where one of them does not.
    fn input_wants(&self) -> Want {
        let units = || [Some(&self.conv1), self.shortcut.as_ref()].into_iter().flatten();
        let identity = self.shortcut.is_none();
        Want {
            f32: units().any(|u| !u.reads_bf16()) || (identity && !self.adds_bf16_residual()),
            bf16: units().any(FastUnit::reads_bf16) || (identity && self.adds_bf16_residual()),
        }
    }

    /// Whether conv2 adds the residual in bf16: wherever it computes in bf16.
    fn adds_bf16_residual(&self) -> bool {
        self.conv2.reads_bf16()
    }

    fn units_mut(&mut self) -> impl Iterator<Item = &mut FastUnit> {
        [Some(&mut self.conv1), Some(&mut self.conv2), self.shortcut.as_mut()].into_iter().flatten()
    }
}

/// Arithmetic of the fast convolutions: f32 throughout, or bf16 products with f32
/// accumulation on AMX, every map between convs (the residual stream included) rounded to
/// bf16 (opt-in; see `kernels::conv_bf16` and `FastBlock::forward`).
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
    /// Whether the f32 3×3/1 convs may run as F(2×2, 3×3) (`kernels::conv_winograd`); off
    /// only to compare with the direct kernel (`SURGSCENE_CONV=direct`).
    winograd: bool,
}

impl FastResNet18 {
    pub fn from_cifar(net: &CifarResNet18) -> Result<Self> {
        Ok(Self { stem_kind: Stem::Cifar, stem: FastUnit::new(&net.stem)?, blocks: Self::blocks(&net.blocks)?, precision: Precision::F32, winograd: true })
    }

    pub fn from_imagenet(net: &ImageNetResNet18) -> Result<Self> {
        Ok(Self { stem_kind: Stem::ImageNet, stem: FastUnit::new(&net.stem)?, blocks: Self::blocks(&net.blocks)?, precision: Precision::F32, winograd: true })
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
        // Back in f32 the convs transformed their weights again; keep the choice of `set_winograd`.
        self.set_winograd(self.winograd);
        result
    }

    /// Whether the f32 3×3/1 convs run as F(2×2, 3×3) (the default) or on the direct kernel.
    /// bf16 convs are not affected.
    pub fn set_winograd(&mut self, on: bool) {
        self.winograd = on;
        for u in self.units_mut() {
            if on {
                u.conv.enable_winograd();
            } else {
                u.conv.disable_winograd();
            }
        }
    }

    pub fn winograd(&self) -> bool {
        self.winograd
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    fn units_mut(&mut self) -> impl Iterator<Item = &mut FastUnit> {
        std::iter::once(&mut self.stem).chain(self.blocks.iter_mut().flat_map(FastBlock::units_mut))
    }

    /// `x [B, 3, H, W]` → the last block's output, padded NHWC. In bf16 each map is rounded
    /// once, by the conv that writes it where it can, and kept in f32 only where something
    /// reads it in f32 (`Act`).
    pub fn trunk(&self, x: &Tensor) -> Result<PaddedNhwc> {
        // Every conv, pool and border pass is a parallel loop: from a worker (`in_pool`) they
        // do not each put the calling thread to sleep, and with the other workers kept awake
        // (`keep_pool_awake`) they do not each wake a sleeping one.
        crate::model::kernels::in_pool(|| crate::model::kernels::threads::keep_pool_awake(|| self.trunk_here(x)))
    }

    fn trunk_here(&self, x: &Tensor) -> Result<PaddedNhwc> {
        let stem_in = Want { f32: !self.stem.reads_bf16(), bf16: self.stem.reads_bf16() };
        let pad = self.stem.conv.padding;
        // A bf16 stem reads only the rounded input: made straight from the tensor.
        let x = if stem_in.f32 {
            Act::from_f32(PaddedNhwc::from_nchw(x, pad)?, stem_in)
        } else {
            Act { f32: None, bf16: Some(Bf16Map::from_nchw(x, pad)?) }
        };
        let output = Want { f32: true, bf16: false };
        let first_wants = self.blocks.first().map_or(output, FastBlock::input_wants);
        let stem_ep = Epilogue { residual: None, relu: true };
        let mut h = match self.stem_kind {
            // The stem's own output feeds only the max-pool (f32).
            // In bf16 the conv and the pool run together in row bands (the stem's 21 MB map at
            // 640×512 stays in cache), with the same values (`conv_pooled`), and the pool's map
            // is written only in the forms the first block reads.
            Stem::ImageNet if self.stem.cbs.is_none() && x.bf16.is_some() && self.stem.conv.has_bf16() => {
                let xb = x.bf16.as_ref().expect("checked just above");
                let (f32, bf16) = conv_pooled::forward_bf16_pooled(&self.stem.conv, xb, stem_ep, 1, Bf16Outputs::new(first_wants.f32, first_wants.bf16))?;
                Act { f32, bf16 }
            }
            // f32 on the direct kernel: the same bands (`conv_pooled::forward_pooled`).
            Stem::ImageNet if self.stem.cbs.is_none() && x.bf16.is_none() && self.stem.conv.is_direct() => {
                let (f32, bf16) = conv_pooled::forward_pooled(&self.stem.conv, x.f32()?, stem_ep, 1, Bf16Outputs::new(first_wants.f32, first_wants.bf16))?;
                Act { f32, bf16 }
            }
            Stem::ImageNet => {
                let y = self.stem.forward(&x, stem_ep, 1, output)?.into_f32()?;
                if first_wants.bf16 {
                    let (f32, bf16) = pool::max_pool_3x3_s2_and_round(&y, 1)?;
                    Act { f32: Some(f32), bf16: Some(bf16) }
                } else {
                    Act::from_f32(pool::max_pool_3x3_s2(&y, 1)?, first_wants)
                }
            }
            Stem::Cifar => self.stem.forward(&x, stem_ep, 1, first_wants)?,
        };
        drop(x);
        for (i, b) in self.blocks.iter().enumerate() {
            h = b.forward(h, self.blocks.get(i + 1).map_or(output, FastBlock::input_wants))?;
        }
        h.into_f32()
    }

    /// CIFAR variant: pooled features `[B, C]`.
    pub fn pooled(&self, x: &Tensor, device: &Device) -> Result<Tensor> {
        pool::global_avg_pool(&self.trunk(x)?, device)
    }

    /// ImageNet variant: the stride-32 map as RoIAlign reads it, pixel rows `[H/32 · W/32, C]`
    /// of one image, and its size `(H/32, W/32)`.
    pub fn feature_rows(&self, x: &Tensor, device: &Device) -> Result<(Tensor, (usize, usize))> {
        let map = self.trunk(x)?;
        if map.batch != 1 {
            bail!("fast extractor: feature rows are for one image, got a batch of {}", map.batch);
        }
        Ok((map.to_rows(device)?, (map.h, map.w)))
    }
}
