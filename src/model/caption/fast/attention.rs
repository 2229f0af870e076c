//! Scaled dot-product attention of one query row over a handful of keys (≤ 20 cached decoder
//! steps, 6 regions), all heads. At these sizes a GEMM call costs more than the arithmetic, so
//! it is a plain loop; keys/values are reached through a closure so the decoder can read its
//! per-step caches through the beam's ancestry without gathering them first.

use super::ops::softmax_in_place;

/// `out = softmax(q kᵀ · scale + bias) v` per head, heads side by side in `q`, `out` and each
/// key/value row (`[heads · d_k]`). `kv(j)` gives key j's projected key and value rows,
/// `bias(j)` its additive mask (0 or −∞). `scale` is `1/√d_k` as candle applies it (an f32
/// multiply after the dot product).
#[allow(clippy::too_many_arguments)]
pub fn attend_row<'a>(
    q: &[f32],
    n_keys: usize,
    kv: impl Fn(usize) -> (&'a [f32], &'a [f32]),
    bias: impl Fn(usize) -> f32,
    heads: usize,
    scale: f32,
    scores: &mut Vec<f32>,
    out: &mut [f32],
) {
    let d_k = q.len() / heads;
    out.fill(0.0);
    scores.resize(n_keys, 0.0);
    for h in 0..heads {
        let span = h * d_k..(h + 1) * d_k;
        let qh = &q[span.clone()];
        for (j, s) in scores.iter_mut().enumerate() {
            let kh = &kv(j).0[span.clone()];
            let dot: f32 = qh.iter().zip(kh).map(|(a, b)| a * b).sum();
            *s = dot * scale + bias(j);
        }
        softmax_in_place(scores);
        let oh = &mut out[span.clone()];
        for (j, &w) in scores.iter().enumerate() {
            let vh = &kv(j).1[span.clone()];
            for (o, &v) in oh.iter_mut().zip(vh) {
                *o += w * v;
            }
        }
    }
}
