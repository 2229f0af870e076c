//! RoIAlign as torchvision's `roi_align(aligned=True)`, written as a sparse-in-spirit
//! sampling matrix times the feature map, so candle's matmul gives the exact backward for
//! training for free.
//!
//! For every RoI and output bin, the bilinear sample points of torchvision (a
//! `sampling_ratio × sampling_ratio` grid per bin, averaged) become weights over the H·W
//! positions of the map; `out[n, bin, c] = Σ_p M[n·bins + bin, p] · F[c, p]`.

use candle_core::{Result, Tensor};

/// The two neighbouring indices along an axis of length `n` and the fraction towards the
/// second, with torchvision's rule: clamp below at 0, and at the last index both taps coincide.
fn axis_taps(v: f32, n: usize) -> (usize, usize, f32) {
    let v = v.max(0.0);
    let lo = v as usize;
    if lo >= n - 1 {
        (n - 1, n - 1, 0.0)
    } else {
        (lo, lo + 1, v - lo as f32)
    }
}

/// Accumulate the bilinear weights of the point (y, x) on an `h × w` map into `row`,
/// with torchvision's border rules.
fn add_bilinear(row: &mut [f32], h: usize, w: usize, y: f32, x: f32, weight: f32) {
    if y < -1.0 || y > h as f32 || x < -1.0 || x > w as f32 {
        return;
    }
    let (y0, y1, ly) = axis_taps(y, h);
    let (x0, x1, lx) = axis_taps(x, w);
    let (hy, hx) = (1.0 - ly, 1.0 - lx);
    row[y0 * w + x0] += weight * hy * hx;
    row[y0 * w + x1] += weight * hy * lx;
    row[y1 * w + x0] += weight * ly * hx;
    row[y1 * w + x1] += weight * ly * lx;
}

/// The sampling matrix `[N·out², H·W]` for boxes `(x1, y1, x2, y2)` in input-image
/// coordinates (continuous, i.e. an inclusive pixel box maps to `(x1, y1, x2 + 1, y2 + 1)`).
pub fn sampling_matrix(
    boxes: &[[f32; 4]],
    h: usize,
    w: usize,
    spatial_scale: f32,
    out: usize,
    sampling_ratio: usize,
) -> Vec<f32> {
    let bins = out * out;
    let mut m = vec![0f32; boxes.len() * bins * h * w];
    for (n, b) in boxes.iter().enumerate() {
        // aligned=True: shift by half a pixel, no minimum RoI size.
        let x1 = b[0] * spatial_scale - 0.5;
        let y1 = b[1] * spatial_scale - 0.5;
        let x2 = b[2] * spatial_scale - 0.5;
        let y2 = b[3] * spatial_scale - 0.5;
        let (bin_h, bin_w) = ((y2 - y1) / out as f32, (x2 - x1) / out as f32);
        let g = sampling_ratio.max(1);
        let weight = 1.0 / (g * g) as f32;
        for ph in 0..out {
            for pw in 0..out {
                let row_idx = (n * bins + ph * out + pw) * h * w;
                let row = &mut m[row_idx..row_idx + h * w];
                for iy in 0..g {
                    let y = y1 + ph as f32 * bin_h + (iy as f32 + 0.5) * bin_h / g as f32;
                    for ix in 0..g {
                        let x = x1 + pw as f32 * bin_w + (ix as f32 + 0.5) * bin_w / g as f32;
                        add_bilinear(row, h, w, y, x, weight);
                    }
                }
            }
        }
    }
    m
}

/// RoIAlign of `features [C, H, W]` (one frame) → per-bin features `[N, out², C]`.
pub fn roi_align(features: &Tensor, boxes: &[[f32; 4]], spatial_scale: f32, out: usize, sampling_ratio: usize) -> Result<Tensor> {
    let (c, h, w) = features.dims3()?;
    let rows = features.reshape((c, h * w))?.t()?.contiguous()?;
    roi_align_rows(&rows, (h, w), boxes, spatial_scale, out, sampling_ratio)
}

/// [`roi_align`] of the map given as pixel rows `[H·W, C]` (contiguous; the fast NHWC trunk's
/// layout, `FastResNet18::feature_rows`): the same product, so the same values bit for bit.
pub fn roi_align_rows(rows: &Tensor, (h, w): (usize, usize), boxes: &[[f32; 4]], spatial_scale: f32, out: usize, sampling_ratio: usize) -> Result<Tensor> {
    let (hw, c) = rows.dims2()?;
    if hw != h * w {
        candle_core::bail!("roi_align: {hw} pixel rows for a {h}×{w} map");
    }
    let m = sampling_matrix(boxes, h, w, spatial_scale, out, sampling_ratio);
    let m = Tensor::from_vec(m, (boxes.len() * out * out, h * w), rows.device())?.to_dtype(rows.dtype())?;
    m.matmul(rows)?.reshape((boxes.len(), out * out, c))
}

/// RoIAlign averaged over the bins → one vector per box `[N, C]`.
pub fn roi_features(features: &Tensor, boxes: &[[f32; 4]], spatial_scale: f32, out: usize, sampling_ratio: usize) -> Result<Tensor> {
    roi_align(features, boxes, spatial_scale, out, sampling_ratio)?.mean(1)
}

/// [`roi_features`] of the map given as pixel rows (see [`roi_align_rows`]).
pub fn roi_features_rows(rows: &Tensor, hw: (usize, usize), boxes: &[[f32; 4]], spatial_scale: f32, out: usize, sampling_ratio: usize) -> Result<Tensor> {
    roi_align_rows(rows, hw, boxes, spatial_scale, out, sampling_ratio)?.mean(1)
}
