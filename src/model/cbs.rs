//! Curriculum-by-smoothing kernels (SPEC §2.1): the fixed depthwise Gaussian / LoG filters that
//! the extractor, the caption encoder and the graph edge function apply in training *and* at
//! inference. Values are computed in f64 and stored as f32 tensors in the authors' layouts
//! (`[C,1,k,k]` for 2-D, `[C,1,k]` for 1-D), so a freshly built kernel can replace a loaded one.
//!
//! At inference the kernels come from the checkpoint (SPEC §2.3); these builders exist for
//! training (rebuilt from σ every epoch) and for models created from scratch.

use candle_core::{bail, Device, Result, Tensor, D};

/// Zero padding the authors use for a kernel of size `k`: 1 for 3, 2 for 5, **0 otherwise**
/// (any other size shrinks the output and breaks the model downstream; kept for parity).
pub fn padding(k: usize) -> usize {
    match k {
        3 => 1,
        5 => 2,
        _ => 0,
    }
}

fn check(sigma: f64, k: usize) -> Result<()> {
    if !(sigma.is_finite() && sigma > 0.0) {
        bail!("CBS kernel: sigma must be finite and > 0, got {sigma}");
    }
    if k == 0 {
        bail!("CBS kernel: kernel size must be at least 1");
    }
    Ok(())
}

/// Squared distances of the grid points {0..k-1} to the centre (k-1)/2, along one axis.
fn axis_sq(k: usize) -> Vec<f64> {
    let m = (k as f64 - 1.0) / 2.0;
    (0..k).map(|x| (x as f64 - m).powi(2)).collect()
}

fn normalise(raw: Vec<f64>, what: &str, sigma: f64) -> Result<Vec<f64>> {
    let sum: f64 = raw.iter().sum();
    if sum == 0.0 || !sum.is_finite() {
        bail!("CBS kernel: {what} at sigma {sigma} has sum {sum}, cannot normalise");
    }
    Ok(raw.into_iter().map(|v| v / sum).collect())
}

/// Un-normalised Gaussian exp(-r²/2σ²) (the 1/(2πσ²) constant cancels in the normalisation).
fn gauss(r2: f64, sigma: f64) -> f64 {
    (-r2 / (2.0 * sigma * sigma)).exp()
}

/// The paper's eq. (3) LoG, including its negative constant: the normalisation by the (for
/// k = 3 negative) sum flips the sign, as in the authors' code (SPEC §2.1).
fn log(r2: f64, sigma: f64) -> f64 {
    let s2 = sigma * sigma;
    -(1.0 / (std::f64::consts::PI * s2 * s2)) * (1.0 - r2 / (2.0 * s2)) * (-r2 / (2.0 * s2)).exp()
}

fn grid_2d(k: usize, f: impl Fn(f64) -> f64) -> Vec<f64> {
    let sq = axis_sq(k);
    let mut out = Vec::with_capacity(k * k);
    for y in &sq {
        for x in &sq {
            out.push(f(x + y));
        }
    }
    out
}

/// 2-D Gaussian taps, row-major k×k, summing to 1.
pub fn gaussian_2d_values(sigma: f64, k: usize) -> Result<Vec<f64>> {
    check(sigma, k)?;
    normalise(grid_2d(k, |r2| gauss(r2, sigma)), "2-D Gaussian", sigma)
}

/// 2-D LoG taps, row-major k×k, divided by their own sum (so they sum to +1).
pub fn log_2d_values(sigma: f64, k: usize) -> Result<Vec<f64>> {
    check(sigma, k)?;
    normalise(grid_2d(k, |r2| log(r2, sigma)), "2-D LoG", sigma)
}

/// 1-D Gaussian taps (the middle row of the 2-D grid), summing to 1.
pub fn gaussian_1d_values(sigma: f64, k: usize) -> Result<Vec<f64>> {
    check(sigma, k)?;
    normalise(axis_sq(k).into_iter().map(|d2| gauss(d2, sigma)).collect(), "1-D Gaussian", sigma)
}

/// 1-D LoG taps (the middle row of the 2-D grid), divided by their own sum.
pub fn log_1d_values(sigma: f64, k: usize) -> Result<Vec<f64>> {
    check(sigma, k)?;
    normalise(axis_sq(k).into_iter().map(|d2| log(d2, sigma)).collect(), "1-D LoG", sigma)
}

/// Repeats one set of taps for every channel (depthwise: groups = channels).
fn per_channel(values: &[f64], channels: usize, tail: &[usize], device: &Device) -> Result<Tensor> {
    let taps: Vec<f32> = values.iter().map(|&v| v as f32).collect();
    let mut shape = vec![1usize, 1];
    shape.extend_from_slice(tail);
    let one = Tensor::from_vec(taps, shape.as_slice(), device)?;
    let mut full = vec![channels, 1];
    full.extend_from_slice(tail);
    one.broadcast_as(full.as_slice())?.contiguous()
}

/// 2-D Gaussian kernel `[channels, 1, k, k]` (extractor blocks, SPEC §2.2).
pub fn gaussian_kernel_2d(sigma: f64, k: usize, channels: usize, device: &Device) -> Result<Tensor> {
    per_channel(&gaussian_2d_values(sigma, k)?, channels, &[k, k], device)
}

/// 2-D LoG kernel `[channels, 1, k, k]` (extractor stem).
pub fn log_kernel_2d(sigma: f64, k: usize, channels: usize, device: &Device) -> Result<Tensor> {
    per_channel(&log_2d_values(sigma, k)?, channels, &[k, k], device)
}

/// 1-D Gaussian kernel `[channels, 1, k]` (the 'gau' option of caption/graph).
pub fn gaussian_kernel_1d(sigma: f64, k: usize, channels: usize, device: &Device) -> Result<Tensor> {
    per_channel(&gaussian_1d_values(sigma, k)?, channels, &[k], device)
}

/// 1-D LoG kernel `[channels, 1, k]` (caption encoder with 6 channels, graph with 1).
pub fn log_kernel_1d(sigma: f64, k: usize, channels: usize, device: &Device) -> Result<Tensor> {
    per_channel(&log_1d_values(sigma, k)?, channels, &[k], device)
}

/// Depthwise 1-D cross-correlation (PyTorch `Conv1d(groups = C, bias = False, stride 1)`) of
/// `x` `[B, C, L]` with `kernel` `[C, 1, k]`, zero padding [`padding`]`(k)` on both sides.
/// Built from shifts and multiplies so it has a backward pass for training.
pub fn depthwise_conv1d(x: &Tensor, kernel: &Tensor) -> Result<Tensor> {
    let (_b, c, l) = x.dims3()?;
    let (kc, one, k) = kernel.dims3()?;
    if kc != c || one != 1 {
        bail!("CBS conv1d: kernel shape {:?} does not fit input {:?} (need [{c}, 1, k])", kernel.dims(), x.dims());
    }
    let p = padding(k);
    if l + 2 * p < k {
        bail!("CBS conv1d: input length {l} shorter than kernel {k}");
    }
    let out_len = l + 2 * p + 1 - k;
    let xp = if p > 0 { x.pad_with_zeros(D::Minus1, p, p)? } else { x.clone() };
    let kernel = kernel.to_dtype(x.dtype())?;
    let mut acc: Option<Tensor> = None;
    for j in 0..k {
        let tap = kernel.narrow(2, j, 1)?.reshape((1, c, 1))?;
        let term = xp.narrow(D::Minus1, j, out_len)?.broadcast_mul(&tap)?;
        acc = Some(match acc {
            None => term,
            Some(a) => (a + term)?,
        });
    }
    match acc {
        Some(a) => Ok(a),
        None => bail!("CBS conv1d: empty kernel"),
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop, clippy::type_complexity)] // index-explicit reference sums, table literals
mod tests {
    use super::*;
    use candle_core::DType;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1.5e-6
    }

    /// SPEC §2.1 table: 2-D LoG and 2-D Gaussian centre / edge / corner (σ = 0.9ⁿ exactly;
    /// near σ ≈ 0.5 the LoG sum is close to zero, so σ rounded to 6 digits is not enough).
    #[test]
    fn two_d_table() {
        let cases: &[(f64, [f64; 3], Option<[f64; 3]>)] = &[
            (1.0, [0.451863, 0.137034, 0.0], Some([0.204180, 0.123841, 0.075114])),
            (0.9f64.powi(5), [6.183617, -0.639655, -0.656249], Some([0.458572, 0.109304, 0.026053])),
            (0.9f64.powi(10), [1.268212, -0.064599, -0.002454], Some([0.937620, 0.015344, 0.000251])),
            (0.9, [0.644015, 0.132950, -0.043954], None),
            (0.81, [1.012668, 0.112443, -0.115610], None),
            (0.729, [1.801398, 0.041596, -0.241945], None),
            (0.6561, [3.580858, -0.181047, -0.464168], None),
            (0.531441, [5.534956, -0.726021, -0.407718], None),
            (0.9f64.powi(7), [3.372482, -0.449461, -0.143659], None),
            (0.9f64.powi(8), [2.159915, -0.246942, -0.043037], None),
            (0.9f64.powi(9), [1.568144, -0.130688, -0.011348], None),
        ];
        for (sigma, log_cec, gauss_cec) in cases {
            let l = log_2d_values(*sigma, 3).unwrap();
            // row-major 3×3: centre 4, edges 1/3/5/7, corners 0/2/6/8
            for (idx, want) in [(4usize, log_cec[0]), (1, log_cec[1]), (3, log_cec[1]), (0, log_cec[2]), (8, log_cec[2])] {
                assert!(close(l[idx], want), "LoG sigma {sigma} tap {idx}: {} vs {want}", l[idx]);
            }
            assert!(close(l.iter().sum::<f64>(), 1.0));
            if let Some(g_cec) = gauss_cec {
                let g = gaussian_2d_values(*sigma, 3).unwrap();
                for (idx, want) in [(4usize, g_cec[0]), (5, g_cec[1]), (7, g_cec[1]), (2, g_cec[2]), (6, g_cec[2])] {
                    assert!(close(g[idx], want), "Gauss sigma {sigma} tap {idx}: {} vs {want}", g[idx]);
                }
            }
        }
    }

    /// SPEC §2.1 table: 1-D LoG side / centre.
    #[test]
    fn one_d_log_table() {
        let cases: &[(f64, f64, f64)] = &[
            (1.0, 0.188770, 0.622459),
            (0.985f64.powi(20), 0.031794, 0.936413),
            (0.985f64.powi(24), -0.011969, 1.023938),
            (0.985f64.powi(52), -0.169746, 1.339492),
            (0.985f64.powi(57), -0.140094, 1.280188),
            (0.985f64.powi(62), -0.105153, 1.210306),
        ];
        for &(sigma, side, centre) in cases {
            let v = log_1d_values(sigma, 3).unwrap();
            assert!(close(v[0], side) && close(v[2], side), "sigma {sigma}: {v:?}");
            assert!(close(v[1], centre), "sigma {sigma}: {v:?}");
        }
    }

    #[test]
    fn one_d_gaussian_is_normalised_middle_row() {
        let v = gaussian_1d_values(1.0, 3).unwrap();
        let e = (-0.5f64).exp();
        assert!(close(v[0], e / (1.0 + 2.0 * e)) && close(v[1], 1.0 / (1.0 + 2.0 * e)));
        assert!(close(v.iter().sum::<f64>(), 1.0));
    }

    #[test]
    fn padding_rule() {
        assert_eq!((padding(3), padding(5), padding(7), padding(1)), (1, 2, 0, 0));
    }

    #[test]
    fn rejects_bad_sigma() {
        assert!(log_1d_values(0.0, 3).is_err());
        assert!(gaussian_2d_values(f64::NAN, 3).is_err());
    }

    #[test]
    fn tensor_shapes_and_values() {
        let dev = Device::Cpu;
        let k2 = log_kernel_2d(1.0, 3, 64, &dev).unwrap();
        assert_eq!(k2.dims(), &[64, 1, 3, 3]);
        assert_eq!(k2.dtype(), DType::F32);
        let row: Vec<f32> = k2.get(63).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert!((row[4] - 0.451863).abs() < 1e-6);
        let k1 = log_kernel_1d(1.0, 3, 6, &dev).unwrap();
        assert_eq!(k1.dims(), &[6, 1, 3]);
        let g1 = gaussian_kernel_1d(1.0, 5, 2, &dev).unwrap();
        assert_eq!(g1.dims(), &[2, 1, 5]);
        assert_eq!(gaussian_kernel_2d(1.0, 3, 3, &dev).unwrap().dims(), &[3, 1, 3, 3]);
    }

    #[test]
    fn depthwise_conv1d_matches_direct_sum() {
        let dev = Device::Cpu;
        let x = Tensor::new(&[[[1f32, 2., 3., 4.], [0., -1., 5., 2.]]], &dev).unwrap();
        let w = Tensor::new(&[[[0.25f32, 0.5, 0.125]], [[1., -2., 3.]]], &dev).unwrap();
        let y: Vec<Vec<f32>> = depthwise_conv1d(&x, &w).unwrap().squeeze(0).unwrap().to_vec2().unwrap();
        // y[c][i] = Σ_j w[c][j] · x[c][i + j - 1] with zeros outside.
        let xs = [[1f32, 2., 3., 4.], [0., -1., 5., 2.]];
        let ws = [[0.25f32, 0.5, 0.125], [1., -2., 3.]];
        for c in 0..2 {
            for i in 0..4 {
                let mut want = 0f32;
                for j in 0..3 {
                    let src = i as isize + j as isize - 1;
                    if (0..4).contains(&src) {
                        want += ws[c][j] * xs[c][src as usize];
                    }
                }
                assert!((y[c][i] - want).abs() < 1e-6, "c {c} i {i}: {} vs {want}", y[c][i]);
            }
        }
    }
}
