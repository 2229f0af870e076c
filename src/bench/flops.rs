//! Work of the extractor in multiply-accumulates, counted from the architecture (SPEC §1.1 and
//! the torchvision ResNet18 layout), so GFLOP/s figures need no profiler. Convolutions only:
//! the CBS depthwise 3×3 kernels (< 1 % of the work), BatchNorm (folded), ReLU and pooling are
//! left out, as in the usual ResNet counts (torchvision ResNet18 at 224² = 1.82 GMAC).

use crate::model::config::Variant;

/// Output side of a convolution along one axis.
fn out_len(len: usize, k: usize, stride: usize, pad: usize) -> usize {
    (len + 2 * pad - k) / stride + 1
}

/// MACs of one conv with `cin → cout` channels, a `k×k` kernel, on an output of `h × w`.
fn conv_macs(cin: usize, cout: usize, k: usize, h: usize, w: usize) -> u64 {
    (cin * cout * k * k) as u64 * (h * w) as u64
}

/// The four ResNet18 layers (two BasicBlocks each) on an input of `h × w` with `base` channels.
fn resnet18_layers_macs(base: usize, mut h: usize, mut w: usize) -> u64 {
    let mut total = 0;
    let mut cin = base;
    for layer in 0..4 {
        let planes = base << layer;
        for block in 0..2 {
            let stride = if layer > 0 && block == 0 { 2 } else { 1 };
            let (oh, ow) = (out_len(h, 3, stride, 1), out_len(w, 3, stride, 1));
            total += conv_macs(cin, planes, 3, oh, ow) + conv_macs(planes, planes, 3, oh, ow);
            if stride != 1 || cin != planes {
                total += conv_macs(cin, planes, 1, oh, ow);
            }
            (h, w, cin) = (oh, ow, planes);
        }
    }
    total
}

/// Convolution MACs of one extractor pass over one frame: `crops` crops of `width × height`
/// (crop variant), or the frame resized to `width × height` (frame variant; `crops` unused).
pub fn extractor_macs(variant: Variant, base_width: usize, width: usize, height: usize, crops: usize) -> u64 {
    match variant {
        Variant::Crop => {
            // CIFAR stem: 3×3 / 1, no max-pool.
            let per = conv_macs(3, base_width, 3, height, width) + resnet18_layers_macs(base_width, height, width);
            per * crops as u64
        }
        Variant::Frame => {
            let (h, w) = (out_len(height, 7, 2, 3), out_len(width, 7, 2, 3));
            let stem = conv_macs(3, base_width, 7, h, w);
            // 3×3 / 2 max-pool, padding 1.
            let (h, w) = (out_len(h, 3, 2, 1), out_len(w, 3, 2, 1));
            stem + resnet18_layers_macs(base_width, h, w)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gmac(v: u64) -> f64 {
        v as f64 / 1e9
    }

    #[test]
    fn matches_the_published_and_independently_counted_figures() {
        // torchvision resnet18 at 224×224: 1.814 GMAC without the fc layer.
        assert!((gmac(extractor_macs(Variant::Frame, 64, 224, 224, 1)) - 1.814).abs() < 0.001);
        // PERF_BASELINE.md (counted from the PyTorch modules): 27.22 GMAC a 224² crop,
        // 11.84 GMAC at 640×512, 47.37 GMAC at 1280×1024.
        assert!((gmac(extractor_macs(Variant::Crop, 64, 224, 224, 1)) - 27.22).abs() < 0.01);
        assert!((gmac(extractor_macs(Variant::Crop, 64, 224, 224, 6)) - 163.29).abs() < 0.05);
        assert!((gmac(extractor_macs(Variant::Frame, 64, 640, 512, 1)) - 11.84).abs() < 0.01);
        assert!((gmac(extractor_macs(Variant::Frame, 64, 1280, 1024, 1)) - 47.37).abs() < 0.01);
    }

    #[test]
    fn work_scales_with_width_squared_and_crop_count() {
        let one = extractor_macs(Variant::Crop, 8, 224, 224, 1);
        assert_eq!(extractor_macs(Variant::Crop, 8, 224, 224, 3), 3 * one);
        let wide = extractor_macs(Variant::Crop, 16, 224, 224, 1);
        // every conv but the 3-channel stem scales with base_width²
        assert!(wide > 3 * one && wide < 4 * one);
    }
}
