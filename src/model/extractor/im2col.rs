//! Convolution as im2col (shifted views of the padded input, built from candle ops) times
//! the weight matrix. Its backward is that of `narrow`/`cat`/`matmul`, which candle runs
//! fast; candle's own conv2d backward (a convolution with output-sized kernels for the
//! weight gradient) made training ~8× slower than this. Checked against candle's conv2d.

use candle_core::{Result, Tensor};

/// Rows `off, off + s, …` (`n` of them) of axis `dim`, from a tensor long enough.
fn strided(x: &Tensor, dim: usize, off: usize, n: usize, s: usize) -> Result<Tensor> {
    if s == 1 {
        return x.narrow(dim, off, n);
    }
    let v = x.narrow(dim, off, n * s)?.contiguous()?;
    let mut shape = v.dims().to_vec();
    shape[dim] = n;
    shape.insert(dim + 1, s);
    v.reshape(shape)?.narrow(dim + 1, 0, 1)?.squeeze(dim + 1)
}

/// `conv2d(x [B, C, H, W], w [O, C, k, k], padding, stride)`, no bias, no groups.
pub fn conv2d(x: &Tensor, w: &Tensor, padding: usize, stride: usize) -> Result<Tensor> {
    let (b, c, h, wd) = x.dims4()?;
    let (o, cw, kh, kw) = w.dims4()?;
    if cw != c {
        candle_core::bail!("im2col conv: weight {:?} does not fit input {:?}", w.dims(), x.dims());
    }
    let ho = (h + 2 * padding - kh) / stride + 1;
    let wo = (wd + 2 * padding - kw) / stride + 1;
    // Pad so that every tap can take `stride · out` elements from its offset.
    let need_h = (kh - 1) + stride * ho;
    let need_w = (kw - 1) + stride * wo;
    let xp = x
        .pad_with_zeros(2, padding, need_h.saturating_sub(h + padding))?
        .pad_with_zeros(3, padding, need_w.saturating_sub(wd + padding))?;
    let mut taps = Vec::with_capacity(kh * kw);
    for dy in 0..kh {
        let rows = strided(&xp, 2, dy, ho, stride)?;
        for dx in 0..kw {
            taps.push(strided(&rows, 3, dx, wo, stride)?);
        }
    }
    let cols = Tensor::stack(&taps, 2)?.reshape((b, c * kh * kw, ho * wo))?;
    w.reshape((o, c * kh * kw))?.broadcast_matmul(&cols)?.reshape((b, o, ho, wo))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn equals_candle_conv2d() {
        let dev = Device::Cpu;
        for (c, o, k, s, p, h, w) in [(3, 4, 7, 2, 3, 17, 22), (4, 6, 3, 1, 1, 9, 8), (4, 6, 3, 2, 1, 9, 8), (5, 3, 1, 2, 0, 7, 10), (2, 2, 3, 2, 1, 8, 8)] {
            let x = Tensor::randn(0f32, 1f32, (2, c, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1f32, (o, c, k, k), &dev).unwrap();
            let a = conv2d(&x, &wt, p, s).unwrap();
            let b = x.conv2d(&wt, p, s, 1, 1).unwrap();
            assert_eq!(a.dims(), b.dims());
            let d = (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(d < 1e-4, "k{k} s{s}: {d}");
        }
    }
}
