//! Scaled dot-product attention of one query row over a handful of keys (≤ 20 cached decoder
//! steps, 6 regions), all heads. At these sizes a GEMM call costs more than the arithmetic, so
//! it is a plain loop; keys/values are reached through a closure so the decoder can read its
//! per-step caches through the beam's ancestry without gathering them first.

use super::ops::softmax_in_place;

/// `out = softmax(q kᵀ · scale + bias) v` per head, heads side by side in `q`, `out` and each
/// key/value row (`[heads · d_k]`). `kv(j)` gives key j's projected key and value rows,
/// `bias(j)` its additive mask (0 or −∞). `scale` is `1/√d_k` as candle applies it (an f32
/// multiply after the dot product). Keys are the outer loop, so each row is fetched once for
/// all heads; `scores` is scratch space.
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
    // scores[h · n_keys + j]
    scores.clear();
    scores.resize(heads * n_keys, 0.0);
    for j in 0..n_keys {
        let (k, _) = kv(j);
        let b = bias(j);
        for h in 0..heads {
            scores[h * n_keys + j] = dot(&q[h * d_k..(h + 1) * d_k], &k[h * d_k..(h + 1) * d_k]) * scale + b;
        }
    }
    for h in 0..heads {
        softmax_in_place(&mut scores[h * n_keys..(h + 1) * n_keys]);
    }
    out.fill(0.0);
    for j in 0..n_keys {
        let (_, v) = kv(j);
        for h in 0..heads {
            let w = scores[h * n_keys + j];
            for (o, &v) in out[h * d_k..(h + 1) * d_k].iter_mut().zip(&v[h * d_k..(h + 1) * d_k]) {
                *o += w * v;
            }
        }
    }
}

/// Dot product in 8 interleaved partial sums, so it vectorises (a different summation order
/// from candle's matmul: rounding-level differences only).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}
