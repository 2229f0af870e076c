//! OpenCV's uint8 `INTER_LINEAR` resize, bit-exactly (SPEC §1.3, §11.1).
//!
//! The reference crops every box and resizes it with `cv2.resize`; its 11-bit fixed-point
//! arithmetic is deterministic, so we reproduce it instead of using a float bilinear filter
//! (which differs by one grey level at ~10 % of pixels and moves scores by ~2.5e-4).

use image::RgbImage;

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
    let xt = taps(src_w, dst_w, true);
    let yt = taps(src_h, dst_h, false);
    // Horizontal pass for every source row that the vertical pass needs (cache by row).
    let mut rows: Vec<Option<Vec<i32>>> = vec![None; src_h];
    let hrow = |y: usize, rows: &mut Vec<Option<Vec<i32>>>| {
        if rows[y].is_none() {
            let line = &src[y * src_w * 3..(y + 1) * src_w * 3];
            let mut out = Vec::with_capacity(dst_w * 3);
            for t in &xt {
                for c in 0..3 {
                    let p0 = line[t.s0 * 3 + c] as i32;
                    let p1 = line[t.s1 * 3 + c] as i32;
                    out.push(p0 * t.w0 + p1 * t.w1);
                }
            }
            rows[y] = Some(out);
        }
    };
    let mut dst = Vec::with_capacity(dst_w * dst_h * 3);
    for t in &yt {
        hrow(t.s0, &mut rows);
        hrow(t.s1, &mut rows);
        let r0 = rows[t.s0].as_ref().unwrap();
        let r1 = rows[t.s1].as_ref().unwrap();
        for i in 0..dst_w * 3 {
            let v = ((t.w0 * (r0[i] >> 4)) >> 16) + ((t.w1 * (r1[i] >> 4)) >> 16) + 2;
            dst.push((v >> 2).clamp(0, 255) as u8);
        }
    }
    dst
}

/// Crop the inclusive box `[xmin, ymin, xmax, ymax]` out of `image` and resize it to
/// `size × size` (SPEC §1.3). The box must lie inside the image (validated upstream).
pub fn crop_resize(image: &RgbImage, bbox: [i64; 4], size: usize) -> Vec<u8> {
    let (w, _h) = image.dimensions();
    let [x0, y0, x1, y1] = bbox.map(|v| v as usize);
    let cw = x1 - x0 + 1;
    let ch = y1 - y0 + 1;
    let raw = image.as_raw();
    let mut crop = Vec::with_capacity(cw * ch * 3);
    for y in y0..=y1 {
        let start = (y * w as usize + x0) * 3;
        crop.extend_from_slice(&raw[start..start + cw * 3]);
    }
    resize_linear_u8(&crop, cw, ch, size, size)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_size_is_a_copy() {
        let src: Vec<u8> = (0..5 * 4 * 3).map(|i| (i * 7 % 256) as u8).collect();
        assert_eq!(resize_linear_u8(&src, 5, 4, 5, 4), src);
    }

    #[test]
    fn constant_image_stays_constant() {
        let src = vec![200u8; 7 * 3 * 3];
        assert!(resize_linear_u8(&src, 7, 3, 224, 224).iter().all(|&v| v == 200));
    }
}
