//! The shared feature extractor: one 512-d (8 × base width) vector per box, from either the
//! paper's per-crop CIFAR ResNet18 (`crop`) or one ImageNet ResNet18 pass over the frame
//! followed by RoIAlign (`frame`). Both heads consume its output.

pub mod cifar_resnet;
pub mod conv_bn;
pub mod fast_resnet;
pub use fast_resnet::Precision;
pub mod im2col;
pub mod imagenet_resnet;
pub mod resize;
pub mod roi_align;

use candle_core::{Device, Result, Tensor};
use candle_nn::VarBuilder;
use image::RgbImage;

use crate::model::config::{ExtractorConfig, Variant};

/// `fast`: the same net on our NHWC kernels (`model::kernels`), built from the folded
/// weights by `fold_batchnorm` and used for eval-mode forwards on the CPU.
pub enum Extractor {
    Crop { net: cifar_resnet::CifarResNet18, crop_size: usize, fast: Option<fast_resnet::FastResNet18> },
    Frame { net: imagenet_resnet::ImageNetResNet18, cfg: ExtractorConfig, fast: Option<fast_resnet::FastResNet18> },
}

/// Which convolution code runs the folded (inference) extractor on the CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvBackend {
    /// Our NHWC kernels (the default): f32 3×3/1 convs as Winograd F(2×2, 3×3), the other
    /// f32 convs on the direct AVX-512 or AVX2 kernel (or GEMM), bf16 on AMX.
    Fast,
    /// The same kernels without Winograd: every f32 conv direct (to compare the two).
    Direct,
    /// candle's conv2d on NCHW tensors: the reference, and the path on other devices.
    Candle,
}

impl ConvBackend {
    /// The environment variable that picks the backend at load time.
    pub const ENV: &'static str = "SURGSCENE_CONV";

    /// `SURGSCENE_CONV=candle` picks candle's conv2d, `direct` our kernels without Winograd;
    /// unset or `fast` our kernels; anything else is an error, so a typo does not silently
    /// measure the wrong path.
    pub fn from_env() -> Result<Self> {
        use ConvBackend::*;
        crate::model::env_choice(Self::ENV, Fast, &[("fast", Fast), ("direct", Direct), ("candle", Candle)])
    }

}

/// Bytes to f32 in [0, 1] (RGB, no normalisation: SPEC §9.11) in one pass: the values of
/// candle's `to_dtype(F32)` then `affine(1/255, 0)` (which computes `v · f32(1/255) + 0`),
/// without their two intermediate tensors (for a 320×256 frame, min of 200 in a throwaway
/// loop: 0.50 → 0.31 ms; p50 0.54 → 0.44 ms, the rest being the allocator).
fn unit_range(bytes: &[u8]) -> Vec<f32> {
    bytes.iter().map(|&b| unit_value(b)).collect()
}

/// One byte of the network input as the value the network reads (`unit_range`'s formula): the
/// fast trunk applies it as it lays out its first map from a pixel input (`preprocess_pixels`).
#[inline]
pub fn unit_value(b: u8) -> f32 {
    b as f32 * (1.0f64 / 255.0) as f32 + 0.0
}

impl Extractor {
    /// `vb` at prefix `feature_extractor`.
    pub fn new(variant: Variant, cfg: &ExtractorConfig, vb: VarBuilder) -> Result<Self> {
        Ok(match variant {
            Variant::Crop => {
                Extractor::Crop { net: cifar_resnet::CifarResNet18::new(cfg.base_width, cfg.cbs, vb)?, crop_size: cfg.crop_size, fast: None }
            }
            Variant::Frame => {
                Extractor::Frame { net: imagenet_resnet::ImageNetResNet18::new(cfg.base_width, vb)?, cfg: cfg.clone(), fast: None }
            }
        })
    }

    /// Fold BatchNorm into the convs for inference, and on the CPU build the fast kernels'
    /// copy of the folded net unless `SURGSCENE_CONV=candle`.
    pub fn fold_batchnorm(&mut self) -> Result<()> {
        for u in self.units_mut() {
            u.fold()?;
        }
        self.set_conv_backend(ConvBackend::from_env()?)
    }

    pub fn unfold_batchnorm(&mut self) {
        for u in self.units_mut() {
            u.unfold();
        }
    }

    /// Mutable access to the conv units; drops the fast copy (it would go stale), which the
    /// next `fold_batchnorm` rebuilds.
    pub fn units_mut(&mut self) -> Vec<&mut conv_bn::ConvBn> {
        match self {
            Extractor::Crop { net, fast, .. } => {
                *fast = None;
                net.units_mut()
            }
            Extractor::Frame { net, fast, .. } => {
                *fast = None;
                net.units_mut()
            }
        }
    }

    /// Switch the eval-mode path. `Fast` needs folded BatchNorm (`fold_batchnorm`) and stays
    /// on candle for weights that are not on the CPU.
    pub fn set_conv_backend(&mut self, backend: ConvBackend) -> Result<()> {
        let on_cpu = |u: &conv_bn::ConvBn| -> Result<bool> {
            match u.folded_weights()? {
                Some(f) => Ok(f.conv.device().is_cpu()),
                None => candle_core::bail!("the fast conv backend runs the folded net: call fold_batchnorm first"),
            }
        };
        match self {
            Extractor::Crop { net, fast, .. } => {
                *fast = match backend {
                    ConvBackend::Fast | ConvBackend::Direct if on_cpu(&net.stem)? => Some(fast_resnet::FastResNet18::from_cifar(net)?),
                    _ => None,
                };
            }
            Extractor::Frame { net, fast, .. } => {
                *fast = match backend {
                    ConvBackend::Fast | ConvBackend::Direct if on_cpu(&net.stem)? => Some(fast_resnet::FastResNet18::from_imagenet(net)?),
                    _ => None,
                };
            }
        }
        if let Extractor::Crop { fast: Some(f), .. } | Extractor::Frame { fast: Some(f), .. } = self {
            f.set_winograd(backend != ConvBackend::Direct);
        }
        Ok(())
    }

    /// The backend eval-mode forwards use now.
    pub fn conv_backend(&self) -> ConvBackend {
        match self {
            Extractor::Crop { fast: Some(f), .. } | Extractor::Frame { fast: Some(f), .. } => {
                if f.winograd() {
                    ConvBackend::Fast
                } else {
                    ConvBackend::Direct
                }
            }
            _ => ConvBackend::Candle,
        }
    }

    /// Arithmetic of the fast convolutions. `Bf16` needs the fast backend and AMX; where
    /// either is missing the extractor stays f32 and the error says why (callers that want
    /// "bf16 if possible" log it and go on: the f32 fallback the issue asks for).
    pub fn set_precision(&mut self, p: fast_resnet::Precision) -> Result<()> {
        match self {
            Extractor::Crop { fast: Some(f), .. } | Extractor::Frame { fast: Some(f), .. } => f.set_precision(p),
            _ if p == fast_resnet::Precision::F32 => Ok(()),
            _ => candle_core::bail!("bf16 runs on the fast CPU kernels only (the extractor uses candle's conv2d here)"),
        }
    }

    /// The precision eval-mode forwards use now (`F32` on the candle backend).
    pub fn precision(&self) -> fast_resnet::Precision {
        match self {
            Extractor::Crop { fast: Some(f), .. } | Extractor::Frame { fast: Some(f), .. } => f.precision(),
            _ => fast_resnet::Precision::F32,
        }
    }

    /// The network input for one frame: the crop batch `[N, 3, S, S]` (crop variant) or the
    /// resized frame `[1, 3, h, w]` (frame variant), f32 in [0, 1]. Separate from `features` so
    /// the preprocessing can be timed and cached on its own.
    pub fn preprocess(&self, image: &RgbImage, boxes: &[[i64; 4]], device: &Device) -> Result<Tensor> {
        let (pixels, shape) = self.input_pixels(image, boxes);
        // A view of the HWC pixels: the fast trunk reads it in place, row by row
        // (`PaddedNhwc::from_nchw`); a contiguous NCHW copy cost a strided pass of ≈ 4 ms for
        // six crops (log entry 51).
        Tensor::from_vec(unit_range(&pixels), shape, device)?.permute((0, 3, 1, 2))
    }

    /// `preprocess`'s input as its bytes (a u8 tensor of the same shape), for inference on the
    /// fast trunk, which converts them (`unit_value`) while laying out its first map: the f32
    /// tensor — 983 KB at 320×256, 3.6 MB for six crops — is never made (log entry 83).
    /// `features` reads either form, every backend the same values.
    pub fn preprocess_pixels(&self, image: &RgbImage, boxes: &[[i64; 4]], device: &Device) -> Result<Tensor> {
        let (pixels, shape) = self.input_pixels(image, boxes);
        Tensor::from_vec(pixels, shape, device)?.permute((0, 3, 1, 2))
    }

    /// Whether eval-mode `features` reads a pixel input as it is (the fast trunk); elsewhere it
    /// converts it to f32 first, and `preprocess` is the better input.
    pub fn reads_pixels(&self) -> bool {
        matches!(self, Extractor::Crop { fast: Some(_), .. } | Extractor::Frame { fast: Some(_), .. })
    }

    /// The network input's bytes, HWC, and their `[N, H, W, 3]` shape.
    fn input_pixels(&self, image: &RgbImage, boxes: &[[i64; 4]]) -> (Vec<u8>, (usize, usize, usize, usize)) {
        match self {
            Extractor::Crop { crop_size, .. } => {
                let s = *crop_size;
                let mut all = Vec::with_capacity(boxes.len() * s * s * 3);
                for b in boxes {
                    all.extend(resize::crop_resize(image, *b, s));
                }
                (all, (boxes.len(), s, s, 3))
            }
            Extractor::Frame { cfg, .. } => {
                let (w, h) = image.dimensions();
                let [fw, fh] = cfg.frame_size;
                (resize::resize_linear_u8(image.as_raw(), w as usize, h as usize, fw, fh), (1, fh, fw, 3))
            }
        }
    }

    /// Per-box features `[N, F]` from the preprocessed input of one frame. `frame_wh` is the
    /// original frame size (the frame variant maps boxes into the resized input).
    /// `input` is `preprocess`'s f32 tensor or `preprocess_pixels`' u8 one.
    pub fn features(&self, input: &Tensor, boxes: &[[i64; 4]], frame_wh: (u32, u32), train: bool) -> Result<Tensor> {
        let fast_reads_it = self.reads_pixels() && !train;
        if input.dtype() == candle_core::DType::U8 && !fast_reads_it {
            // The same values as `unit_range` (`unit_range_is_candles_affine_bit_for_bit`).
            return self.features(&input.to_dtype(candle_core::DType::F32)?.affine(1.0 / 255.0, 0.0)?, boxes, frame_wh, train);
        }
        match self {
            Extractor::Crop { fast: Some(f), .. } if !train => f.pooled(input, input.device()),
            Extractor::Crop { net, .. } => net.forward_t(input, train),
            Extractor::Frame { net, cfg, fast } => {
                let rois = frame_rois(boxes, frame_wh, cfg.frame_size);
                let (scale, out, ratio) = (1.0 / 32.0, cfg.roi_size, cfg.roi_sampling_ratio);
                match fast {
                    // The NHWC map's pixels are RoIAlign's rows as they are.
                    Some(f) if !train => {
                        let (rows, hw) = f.feature_rows(input, input.device())?;
                        roi_align::roi_features_rows(&rows, hw, &rois, scale, out, ratio)
                    }
                    _ => roi_align::roi_features(&net.forward_t(input, train)?.squeeze(0)?, &rois, scale, out, ratio),
                }
            }
        }
    }
}

/// Map inclusive pixel boxes of the original frame into continuous coordinates of the
/// resized network input: `(x1·sx, y1·sy, (x2+1)·sx, (y2+1)·sy)`.
pub fn frame_rois(boxes: &[[i64; 4]], frame_wh: (u32, u32), input_wh: [usize; 2]) -> Vec<[f32; 4]> {
    let sx = input_wh[0] as f32 / frame_wh.0 as f32;
    let sy = input_wh[1] as f32 / frame_wh.1 as f32;
    boxes
        .iter()
        .map(|b| [b[0] as f32 * sx, b[1] as f32 * sy, (b[2] + 1) as f32 * sx, (b[3] + 1) as f32 * sy])
        .collect()
}

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    /// The one-pass conversion gives candle's `to_dtype` + `affine` values bit for bit, for
    /// every byte value (the reference parity of preprocessing rests on it).
    #[test]
    fn unit_range_is_candles_affine_bit_for_bit() {
        let bytes: Vec<u8> = (0..=255).collect();
        let candle = Tensor::from_slice(&bytes, 256, &Device::Cpu).unwrap().to_dtype(DType::F32).unwrap().affine(1.0 / 255.0, 0.0).unwrap();
        let candle: Vec<u32> = candle.to_vec1::<f32>().unwrap().into_iter().map(f32::to_bits).collect();
        let ours: Vec<u32> = super::unit_range(&bytes).into_iter().map(f32::to_bits).collect();
        assert_eq!(ours, candle);
    }
}
