//! OpenCV's uint8 `INTER_LINEAR` resize, bit-exactly (SPEC §1.3, §11.1).
//!
//! The reference crops every box and resizes it with `cv2.resize`; its 11-bit fixed-point
//! arithmetic is deterministic, so we reproduce it instead of using a float bilinear filter
//! (which differs by one grey level at ~10 % of pixels and moves scores by ~2.5e-4).

use std::sync::Mutex;

use image::RgbImage;

use crate::model::kernels::threads::share_parts;

/// Outputs of at least this many pixels (a resized frame, not a 224×224 crop) are made in row
/// bands on every thread: 1280×1024 → 320×256 took ≈ 0.8 ms on one (log entry 62).
const PARALLEL_MIN_PIXELS: usize = 64 * 1024;

/// Fixed-point scale of the interpolation weights (OpenCV `INTER_RESIZE_COEF_BITS` = 11).
const COEF_SCALE: f32 = 2048.0;

/// Per destination index: the source index and the two integer weights.
struct Tap {
    s0: usize,
    s1: usize,
    w0: i32,
    w1: i32,
}

fn taps(src_len: usize, dst_len: usize, zero_fraction_at_borders: bool) -> Vec<Tap> {
    let scale = src_len as f64 / dst_len as f64;
    (0..dst_len)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let mut s = f.floor() as i64;
            let mut frac = f - s as f32;
            let last = src_len as i64 - 1;
            if zero_fraction_at_borders {
                if s < 0 {
                    s = 0;
                    frac = 0.0;
                }
                if s >= last {
                    s = last;
                    frac = 0.0;
                }
            }
            let w1 = (frac * COEF_SCALE).round_ties_even() as i32;
            let s0 = s.clamp(0, last) as usize;
            let s1 = (s + 1).clamp(0, last) as usize;
            Tap { s0, s1, w0: 2048 - w1, w1 }
        })
        .collect()
}

/// Resize an interleaved RGB buffer (`src_w × src_h × 3`) to `dst_w × dst_h`.
pub fn resize_linear_u8(src: &[u8], src_w: usize, src_h: usize, dst_w: usize, dst_h: usize) -> Vec<u8> {
    assert_eq!(src.len(), src_w * src_h * 3, "source buffer size");
    resize_region(src, src_w, [0, 0, src_w, src_h], dst_w, dst_h)
}

/// Resize the `[x, y, w, h]` region of an interleaved RGB buffer `stride` pixels wide to
/// `dst_w × dst_h`, reading it in place (no crop copy). Same bytes as OpenCV: the horizontal
/// pass runs once per source row the vertical pass needs, into two reused row buffers (the
/// rows advance monotonically), with per-pixel taps precomputed — about 3× the speed of a
/// per-row-allocating version, and bit-identical to it (`tests/reference_parity.rs`).
pub fn resize_region(src: &[u8], stride: usize, region: [usize; 4], dst_w: usize, dst_h: usize) -> Vec<u8> {
    let [x0, y0, w, h] = region;
    assert!(w > 0 && h > 0 && x0 + w <= stride && (y0 + h) * stride * 3 <= src.len(), "region {region:?} outside the buffer");
    // Byte offsets of the two source pixels, and their weights, per destination pixel.
    let xt: Vec<(usize, usize, i32, i32)> = taps(w, dst_w, true).into_iter().map(|t| ((x0 + t.s0) * 3, (x0 + t.s1) * 3, t.w0, t.w1)).collect();
    let yt = taps(h, dst_h, false);
    let row_len = dst_w * 3;
    let horizontal = |y: usize, out: &mut [i32]| {
        let line = &src[(y0 + y) * stride * 3..(y0 + y + 1) * stride * 3];
        for (o, &(a, b, w0, w1)) in out.chunks_exact_mut(3).zip(&xt) {
            let (p, q) = (&line[a..a + 3], &line[b..b + 3]);
            o[0] = p[0] as i32 * w0 + q[0] as i32 * w1;
            o[1] = p[1] as i32 * w0 + q[1] as i32 * w1;
            o[2] = p[2] as i32 * w0 + q[2] as i32 * w1;
        }
    };
    // Rows in bands, one per thread for a frame-sized output: each band keeps its own two row
    // buffers, and every row's arithmetic is the same as in one pass, so the bytes are too.
    let bands = if dst_w * dst_h >= PARALLEL_MIN_PIXELS { rayon::current_num_threads().min(dst_h) } else { 1 };
    let band_rows = dst_h.div_ceil(bands);
    let band = |yt: &[Tap], dst: &mut [u8]| {
        // `upper`/`lower` hold the horizontal pass of source rows `have_upper`/`have_lower`.
        let (mut upper, mut lower) = (vec![0i32; row_len], vec![0i32; row_len]);
        let (mut have_upper, mut have_lower) = (usize::MAX, usize::MAX);
        for (t, out) in yt.iter().zip(dst.chunks_exact_mut(row_len)) {
            if have_upper != t.s0 {
                if have_lower == t.s0 {
                    std::mem::swap(&mut upper, &mut lower);
                    std::mem::swap(&mut have_upper, &mut have_lower);
                } else {
                    horizontal(t.s0, &mut upper);
                    have_upper = t.s0;
                }
            }
            if have_lower != t.s1 {
                if have_upper == t.s1 {
                    lower.copy_from_slice(&upper);
                } else {
                    horizontal(t.s1, &mut lower);
                }
                have_lower = t.s1;
            }
            let (b0, b1) = (t.w0, t.w1);
            for ((o, &a), &b) in out.iter_mut().zip(&upper).zip(&lower) {
                let v = ((b0 * (a >> 4)) >> 16) + ((b1 * (b >> 4)) >> 16) + 2;
                *o = (v >> 2).clamp(0, 255) as u8;
            }
        }
    };
    let mut dst = vec![0u8; row_len * dst_h];
    if bands > 1 {
        // This thread and whichever pool workers are free (the preparer resizes beside the
        // model's work on the pool: `share_parts` never makes it wait for that).
        let bands: Vec<Mutex<(&[Tap], &mut [u8])>> = yt.chunks(band_rows).zip(dst.chunks_mut(band_rows * row_len)).map(Mutex::new).collect();
        share_parts(bands.len(), |i| {
            let mut guard = bands[i].lock().unwrap_or_else(|p| p.into_inner());
            let (t, d) = &mut *guard;
            band(t, d);
        });
    } else {
        band(&yt, &mut dst);
    }
    dst
}

/// Crop the inclusive box `[xmin, ymin, xmax, ymax]` out of `image` and resize it to
/// `size × size` (SPEC §1.3). The box must lie inside the image (validated upstream).
pub fn crop_resize(image: &RgbImage, bbox: [i64; 4], size: usize) -> Vec<u8> {
    let (w, _h) = image.dimensions();
    let [x0, y0, x1, y1] = bbox.map(|v| v as usize);
    resize_region(image.as_raw(), w as usize, [x0, y0, x1 - x0 + 1, y1 - y0 + 1], size, size)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_size_is_a_copy() {
        let src: Vec<u8> = (0..5 * 4 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_linear_u8(&src, 5, 4, 5, 4), src);
    }

    /// The straightforward form of SPEC §11.1: each output pixel from its two rows and
    /// columns, nothing cached. `resize_region` must give the same bytes.
    fn by_the_formula(src: &[u8], stride: usize, [x0, y0, w, h]: [usize; 4], dw: usize, dh: usize) -> Vec<u8> {
        let (xt, yt) = (taps(w, dw, true), taps(h, dh, false));
        let px = |x: usize, y: usize, c: usize| src[((y0 + y) * stride + x0 + x) * 3 + c] as i32;
        let mut out = Vec::new();
        for ty in &yt {
            for tx in &xt {
                for c in 0..3 {
                    let s0 = px(tx.s0, ty.s0, c) * tx.w0 + px(tx.s1, ty.s0, c) * tx.w1;
                    let s1 = px(tx.s0, ty.s1, c) * tx.w0 + px(tx.s1, ty.s1, c) * tx.w1;
                    let v = ((ty.w0 * (s0 >> 4)) >> 16) + ((ty.w1 * (s1 >> 4)) >> 16) + 2;
                    out.push((v >> 2).clamp(0, 255) as u8);
                }
            }
        }
        out
    }

    #[test]
    fn region_resize_matches_the_formula_for_up_down_and_odd_sizes() {
        let (sw, sh) = (97, 61);
        let src: Vec<u8> = (0..sw * sh * 3).map(|i| ((i * 2654435761usize) >> 7) as u8).collect();
        for (region, dw, dh) in [([0, 0, 97, 61], 320, 256), ([0, 0, 97, 61], 24, 16), ([5, 3, 40, 50], 224, 224), ([90, 60, 7, 1], 9, 4), ([0, 0, 1, 61], 3, 5)] {
            assert_eq!(resize_region(&src, sw, region, dw, dh), by_the_formula(&src, sw, region, dw, dh), "{region:?} -> {dw}x{dh}");
        }
        let full = resize_linear_u8(&src, sw, sh, 30, 20);
        assert_eq!(full, by_the_formula(&src, sw, [0, 0, sw, sh], 30, 20));
    }

    /// A frame-sized output is made in row bands on every thread (three here: bands of 86, 86
    /// and 84 rows): the same bytes as the formula.
    #[test]
    fn frame_resize_in_row_bands_matches_the_formula() {
        let (sw, sh) = (1280, 1024);
        let src: Vec<u8> = (0..sw * sh * 3).map(|i| ((i * 2654435761usize) >> 9) as u8).collect();
        let pool = rayon::ThreadPoolBuilder::new().num_threads(3).build().unwrap();
        const { assert!(320 * 256 >= PARALLEL_MIN_PIXELS) };
        let banded = pool.install(|| resize_linear_u8(&src, sw, sh, 320, 256));
        assert!(banded == by_the_formula(&src, sw, [0, 0, sw, sh], 320, 256));
    }

    #[test]
    fn constant_image_stays_constant() {
        let src = vec![200u8; 7 * 3 * 3];
        assert!(resize_linear_u8(&src, 7, 3, 224, 224).iter().all(|&v| v == 200));
    }
}
