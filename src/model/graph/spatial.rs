//! The 16-d spatial edge features of VS-GAT as the authors compute them (SPEC §5.2, §9.8).

use crate::model::config::SpatialMode;

const EPS: f64 = 1e-6;

/// Features of the ordered pair (i = source, j = destination) for inclusive pixel boxes.
///
/// `Reference` keeps the inherited quirks: (W, H) swapped — the code's constant (1024, 1280)
/// for 1280×1024 frames, here generalised to (frame height, frame width) — widths without +1,
/// and the precedence bug `cx_i − cx_j / W`. `Fixed` uses (W, H) = frame size and
/// `(cx_i − cx_j) / W`. Zero widths are rejected before this is called (they give ln 0).
pub fn pair_features(bi: [i64; 4], bj: [i64; 4], frame_w: u32, frame_h: u32, mode: SpatialMode) -> [f32; 16] {
    let (w_img, h_img) = match mode {
        SpatialMode::Reference => (frame_h as f64, frame_w as f64),
        SpatialMode::Fixed => (frame_w as f64, frame_h as f64),
    };
    let f = |b: [i64; 4]| b.map(|v| v as f64);
    let (a, b) = (f(bi), f(bj));
    let (wi, hi) = (a[2] - a[0], a[3] - a[1]);
    let (wj, hj) = (b[2] - b[0], b[3] - b[1]);
    let (cxi, cyi) = ((a[0] + a[2]) / 2.0, (a[1] + a[3]) / 2.0);
    let (cxj, cyj) = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0);
    let (dcx, dcy) = match mode {
        SpatialMode::Reference => (cxi - cxj / w_img, cyi - cyj / h_img),
        SpatialMode::Fixed => ((cxi - cxj) / w_img, (cyi - cyj) / h_img),
    };
    let v = [
        a[0] / (w_img + EPS),
        a[1] / (h_img + EPS),
        a[2] / (w_img + EPS),
        a[3] / (h_img + EPS),
        wi * hi / (w_img * h_img + EPS),
        b[0] / (w_img + EPS),
        b[1] / (h_img + EPS),
        b[2] / (w_img + EPS),
        b[3] / (h_img + EPS),
        wj * hj / (w_img * h_img + EPS),
        (a[0] - b[0]) / (wj + EPS),
        (a[1] - b[1]) / (hj + EPS),
        (wi / (wj + EPS)).ln(),
        (hi / (hj + EPS)).ln(),
        dcx,
        dcy,
    ];
    v.map(|x| x as f32)
}

/// Features of every ordered pair (i, j), i ≠ j, i outer and j inner: the message-passing
/// edge order of SPEC §5.1. Returns `N(N−1) × 16` values, row-major.
pub fn all_pairs(boxes: &[[i64; 4]], frame_w: u32, frame_h: u32, mode: SpatialMode) -> Vec<f32> {
    let mut out = Vec::with_capacity(boxes.len() * boxes.len().saturating_sub(1) * 16);
    for (i, bi) in boxes.iter().enumerate() {
        for (j, bj) in boxes.iter().enumerate() {
            if i != j {
                out.extend(pair_features(*bi, *bj, frame_w, frame_h, mode));
            }
        }
    }
    out
}
