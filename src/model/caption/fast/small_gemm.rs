//! `y = x W + b` for a few rows (a beam step has 5 per sample) against a fixed weight. At that
//! shape the product is bound by reading the weight, not by arithmetic: the decoder streams
//! ~3.7 MB of weights per layer per step. A general GEMM re-packs the weight on every call,
//! which doubles that traffic; here it is packed once, at load, into panels of 64 columns
//! (`[panel][k][64]`, contiguous), and an AVX-512 kernel keeps up to 6 rows × 64 outputs in
//! registers while it reads each panel once, front to back. With AVX2 (16 registers of 8
//! lanes; log entry 90) it keeps 6 rows × 16 outputs and passes over a panel four times, one
//! 64-byte line of each panel row per pass, so memory still delivers each panel once.
//!
//! Reduced precision (`--precision bf16`, issue #8) keeps a second copy of the panels in IEEE
//! half precision (f16): half the bytes to stream, widened to f32 in registers
//! (`VCVTPH2PS`), products and sums still f32. f16 rather than bf16 because only the weight is
//! rounded here, and f16 keeps 3 more mantissa bits (relative error ≤ 2⁻¹¹) at the same cost;
//! weights of a trained decoder are far inside its range (checked when the copy is made).

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::team::PanelTeam;

/// Output columns per panel: four 16-lane registers.
pub const PANEL: usize = 64;
/// Rows kept in registers at once (6 × 4 accumulators + 4 weight registers ≤ 32).
const MAX_ROWS: usize = 6;

/// A `[k, n]` weight packed in column panels, the last one zero-padded.
#[derive(Debug, Clone)]
pub struct PackedWeight {
    data: Vec<f32>,
    /// The same panels as f16 bits, once [`Self::enable_half`] ran; used instead of `data`.
    half: Option<Vec<u16>>,
    k: usize,
    n: usize,
}

/// With AVX-512, weights of at least this many values (1 MiB in f32) are split over two
/// threads. Measured on Sapphire Rapids (docs/PERFORMANCE.md, log entries 17 and 33): the
/// default model's products (≤ 256 × 768) gained nothing from two threads, even in lockstep
/// (`team`), while the paper widths' (512 × 512 and up) gain 1.4–2×.
pub const PARALLEL_MIN_WEIGHTS: usize = 1 << 18;
/// With AVX2 the threshold is 32 Ki values (128 KiB in f32). Half the lanes per instruction
/// make each product twice the instructions, so the split's 1–3 µs is a small share even of
/// the default model's 256 × 256 products: in lockstep they cut its beam search from 14.3 to
/// 8.9–10.4 ms p50 (AMD EPYC Zen 3, log entry 93). Below 32 Ki values (5 rows: ≈ 3–5 µs of
/// arithmetic) the split would cost what it saves.
pub const PARALLEL_MIN_WEIGHTS_AVX2: usize = 1 << 15;

/// The split threshold of this CPU's kernel.
fn parallel_min_weights() -> usize {
    use crate::model::kernels::simd::{simd_level, SimdLevel};
    if simd_level() == SimdLevel::Avx512 {
        PARALLEL_MIN_WEIGHTS
    } else {
        PARALLEL_MIN_WEIGHTS_AVX2
    }
}

/// Largest finite f16 value: a weight beyond it cannot be stored in half precision.
const F16_MAX: f32 = 65504.0;

impl PackedWeight {
    /// From `Wᵀ` `[k, n]` row-major.
    pub fn new(wt: &[f32], k: usize, n: usize) -> Self {
        assert_eq!(wt.len(), k * n);
        let panels = n.div_ceil(PANEL);
        let mut data = vec![0f32; panels * k * PANEL];
        for p in 0..panels {
            let cols = (n - p * PANEL).min(PANEL);
            for row in 0..k {
                let dst = &mut data[(p * k + row) * PANEL..(p * k + row) * PANEL + cols];
                dst.copy_from_slice(&wt[row * n + p * PANEL..row * n + p * PANEL + cols]);
            }
        }
        Self { data, half: None, k, n }
    }

    /// Stream the weight as f16 from now on (see the module docs). Fails, changing nothing,
    /// if a weight is outside f16's range.
    pub fn enable_half(&mut self) -> Result<(), String> {
        if let Some(v) = self.data.iter().find(|v| v.is_nan() || v.abs() > F16_MAX) {
            return Err(format!("a weight ({v}) is outside half precision's range (±{F16_MAX})"));
        }
        self.half = Some(self.data.iter().map(|&v| half::f16::from_f32(v).to_bits()).collect());
        Ok(())
    }

    /// Whether [`Self::forward`] splits this weight over two threads (when the pool has them).
    pub fn splits(&self) -> bool {
        self.splits_from(parallel_min_weights())
    }

    /// Whether this weight would split with any CPU's kernel ([`PARALLEL_MIN_WEIGHTS`], the
    /// higher threshold): the paper widths' products.
    pub fn splits_on_any_cpu(&self) -> bool {
        self.splits_from(PARALLEL_MIN_WEIGHTS)
    }

    fn splits_from(&self, min_weights: usize) -> bool {
        self.k * self.n >= min_weights && self.n.div_ceil(PANEL) >= 2
    }

    /// Back to the f32 panels (kept all along, so this is exact).
    pub fn disable_half(&mut self) {
        self.half = None;
    }

    pub fn is_half(&self) -> bool {
        self.half.is_some()
    }

    /// Whether this CPU runs the packed kernel (else the caller uses a general GEMM): AVX-512,
    /// or AVX2 with FMA and F16C (every AVX2 CPU with FMA has F16C; checked all the same).
    pub fn available() -> bool {
        use crate::model::kernels::simd::{simd_level, SimdLevel};
        match simd_level() {
            SimdLevel::Avx512 => true,
            #[cfg(target_arch = "x86_64")]
            SimdLevel::Avx2 => std::arch::is_x86_feature_detected!("f16c"),
            _ => false,
        }
    }

    /// `out[m, n] = x[m, k] W + bias` (bias `[n]` or none). Only call when [`Self::available`].
    /// A weight of at least [`PARALLEL_MIN_WEIGHTS`] values ([`PARALLEL_MIN_WEIGHTS_AVX2`] with
    /// AVX2), with several rayon threads, is split in two halves of its panels, one per thread
    /// (each streams half the weight); a smaller one runs on the calling thread. Call it from
    /// inside the pool: a join from outside costs a thread hand-off each time (the beam search
    /// uses [`Self::forward_in`] with a team instead).
    pub fn forward(&self, x: &[f32], m: usize, bias: Option<&[f32]>, out: &mut [f32]) {
        self.forward_in(x, m, bias, out, None)
    }

    /// [`Self::forward`], a weight that [`Self::splits`] shared between a [`PanelTeam`]'s
    /// two threads (half the panels each) instead of a `rayon::join`. Each panel's arithmetic
    /// is the same on either thread.
    pub fn forward_in(&self, x: &[f32], m: usize, bias: Option<&[f32]>, out: &mut [f32], team: Option<&PanelTeam>) {
        assert!(Self::available(), "packed kernel needs AVX-512 or AVX2");
        assert_eq!(x.len(), m * self.k);
        assert_eq!(out.len(), m * self.n);
        if let Some(b) = bias {
            assert_eq!(b.len(), self.n);
        }
        let panels = self.n.div_ceil(PANEL);
        let dst = OutPtr(out.as_mut_ptr());
        // SAFETY (all arms): AVX-512 or AVX2 is available and the sizes are as the kernel expects
        // (asserted above); the two halves write disjoint column ranges of `out`.
        let half = panels / 2;
        if let (true, Some(team)) = (self.splits(), team) {
            team.split(2, |i| unsafe { self.panels(x, m, bias, dst, if i == 0 { 0..half } else { half..panels }) });
        } else if self.splits() && rayon::current_num_threads() > 1 {
            rayon::join(|| unsafe { self.panels(x, m, bias, dst, 0..half) }, || unsafe { self.panels(x, m, bias, dst, half..panels) });
        } else {
            unsafe { self.panels(x, m, bias, dst, 0..panels) }
        }
    }

    /// Panel by panel, and within a panel all row blocks, so a product of more rows than
    /// [`MAX_ROWS`] (the cross-attention output's 3 levels × 5 beams) reads each panel from
    /// memory once and from L1 for the later blocks (a panel is ≤ 64 KB at k = 256).
    unsafe fn panels(&self, x: &[f32], m: usize, bias: Option<&[f32]>, out: OutPtr, panels: std::ops::Range<usize>) {
        for p in panels {
            let mut r0 = 0;
            while r0 < m {
                let rows = (m - r0).min(MAX_ROWS);
                let xs = &x[r0 * self.k..(r0 + rows) * self.k];
                let o = out.0.add(r0 * self.n);
                #[cfg(target_arch = "x86_64")]
                if self.half.is_some() {
                    self.rows_dispatch::<true>(rows, xs, bias, o, p);
                } else {
                    self.rows_dispatch::<false>(rows, xs, bias, o, p);
                }
                r0 += rows;
            }
        }
    }

    #[cfg(target_arch = "x86_64")]
    unsafe fn rows_dispatch<const HALF: bool>(&self, rows: usize, xs: &[f32], bias: Option<&[f32]>, o: *mut f32, p: usize) {
        if crate::model::kernels::simd::simd_level() != crate::model::kernels::simd::SimdLevel::Avx512 {
            return match rows {
                6 => self.rows_avx2::<6, HALF>(xs, bias, o, p),
                5 => self.rows_avx2::<5, HALF>(xs, bias, o, p),
                4 => self.rows_avx2::<4, HALF>(xs, bias, o, p),
                3 => self.rows_avx2::<3, HALF>(xs, bias, o, p),
                2 => self.rows_avx2::<2, HALF>(xs, bias, o, p),
                _ => self.rows_avx2::<1, HALF>(xs, bias, o, p),
            };
        }
        match rows {
            6 => self.rows_avx512::<6, HALF>(xs, bias, o, p),
            5 => self.rows_avx512::<5, HALF>(xs, bias, o, p),
            4 => self.rows_avx512::<4, HALF>(xs, bias, o, p),
            3 => self.rows_avx512::<3, HALF>(xs, bias, o, p),
            2 => self.rows_avx512::<2, HALF>(xs, bias, o, p),
            _ => self.rows_avx512::<1, HALF>(xs, bias, o, p),
        }
    }

    /// `R` rows (`x` `[R, k]`, `out` their `[R, n]` output rows) through panel `p`, reading
    /// the f16 panels when `HALF` (the caller checked `self.half` is there).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn rows_avx512<const R: usize, const HALF: bool>(&self, x: &[f32], bias: Option<&[f32]>, out: *mut f32, p: usize) {
        let k = self.k;
        let mut tile = [0f32; MAX_ROWS * PANEL];
        let half = self.half.as_deref().unwrap_or(&[]);
        let w = self.data.as_ptr().add(p * k * PANEL);
        let wh = half.as_ptr().wrapping_add(p * k * PANEL);
        let mut acc = [[_mm512_setzero_ps(); 4]; R];
        for kk in 0..k {
            let (w0, w1, w2, w3) = if HALF {
                let wk = wh.add(kk * PANEL) as *const __m256i;
                (
                    _mm512_cvtph_ps(_mm256_loadu_si256(wk)),
                    _mm512_cvtph_ps(_mm256_loadu_si256(wk.add(1))),
                    _mm512_cvtph_ps(_mm256_loadu_si256(wk.add(2))),
                    _mm512_cvtph_ps(_mm256_loadu_si256(wk.add(3))),
                )
            } else {
                let wk = w.add(kk * PANEL);
                (_mm512_loadu_ps(wk), _mm512_loadu_ps(wk.add(16)), _mm512_loadu_ps(wk.add(32)), _mm512_loadu_ps(wk.add(48)))
            };
            for (r, a) in acc.iter_mut().enumerate() {
                let xb = _mm512_set1_ps(*x.get_unchecked(r * k + kk));
                a[0] = _mm512_fmadd_ps(xb, w0, a[0]);
                a[1] = _mm512_fmadd_ps(xb, w1, a[1]);
                a[2] = _mm512_fmadd_ps(xb, w2, a[2]);
                a[3] = _mm512_fmadd_ps(xb, w3, a[3]);
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let t = tile.as_mut_ptr().add(r * PANEL);
            for (j, v) in a.iter().enumerate() {
                _mm512_storeu_ps(t.add(16 * j), *v);
            }
        }
        self.store_tile::<R>(&tile, bias, out, p);
    }

    /// [`rows_avx512`](Self::rows_avx512) with AVX2: the panel in four passes of 16 columns
    /// (12 accumulators, two weight vectors and the broadcast in the 16 registers). Pass `j`
    /// reads the `j`-th 64-byte line of every panel row.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn rows_avx2<const R: usize, const HALF: bool>(&self, x: &[f32], bias: Option<&[f32]>, out: *mut f32, p: usize) {
        let k = self.k;
        let mut tile = [0f32; MAX_ROWS * PANEL];
        let half = self.half.as_deref().unwrap_or(&[]);
        let w = self.data.as_ptr().add(p * k * PANEL);
        let wh = half.as_ptr().wrapping_add(p * k * PANEL);
        for j in 0..PANEL / 16 {
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            for kk in 0..k {
                let (w0, w1) = if HALF {
                    let wk = wh.add(kk * PANEL + 16 * j) as *const __m128i;
                    (_mm256_cvtph_ps(_mm_loadu_si128(wk)), _mm256_cvtph_ps(_mm_loadu_si128(wk.add(1))))
                } else {
                    let wk = w.add(kk * PANEL + 16 * j);
                    (_mm256_loadu_ps(wk), _mm256_loadu_ps(wk.add(8)))
                };
                for (r, a) in acc.iter_mut().enumerate() {
                    let xb = _mm256_set1_ps(*x.get_unchecked(r * k + kk));
                    a[0] = _mm256_fmadd_ps(xb, w0, a[0]);
                    a[1] = _mm256_fmadd_ps(xb, w1, a[1]);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let t = tile.as_mut_ptr().add(r * PANEL + 16 * j);
                _mm256_storeu_ps(t, a[0]);
                _mm256_storeu_ps(t.add(8), a[1]);
            }
        }
        self.store_tile::<R>(&tile, bias, out, p);
    }

    /// `R` rows of panel `p`'s products (`tile`, `[R][64]`) plus the bias to their columns of
    /// `out`, leaving the zero-padded columns past `n`.
    unsafe fn store_tile<const R: usize>(&self, tile: &[f32; MAX_ROWS * PANEL], bias: Option<&[f32]>, out: *mut f32, p: usize) {
        let n = self.n;
        let c0 = p * PANEL;
        let cols = (n - c0).min(PANEL);
        for r in 0..R {
            let dst = std::slice::from_raw_parts_mut(out.add(r * n + c0), cols);
            let src = &tile[r * PANEL..r * PANEL + cols];
            match bias {
                Some(b) => {
                    for ((d, &s), &b) in dst.iter_mut().zip(src).zip(&b[c0..c0 + cols]) {
                        *d = s + b;
                    }
                }
                None => dst.copy_from_slice(src),
            }
        }
    }
}

/// The output pointer shared by the two halves of a split product (disjoint columns).
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: the halves write disjoint elements; `forward` outlives both (rayon::join).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic values in [-0.5, 0.5) (an LCG: no dependency for a unit test).
    fn uniform(seed: u32) -> impl FnMut() -> f32 {
        let mut state = seed;
        move || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) as f32 / (1u32 << 24) as f32 - 0.5
        }
    }

    /// Whether the packed kernel runs here (else the test says why it checks nothing).
    fn kernel_available() -> bool {
        let ok = PackedWeight::available();
        if !ok {
            eprintln!("no AVX-512 or AVX2 on this CPU: the packed kernel is not used here");
        }
        ok
    }

    /// An `m × k` input and a `k × n` weight, from `next`.
    fn random_case(next: &mut impl FnMut() -> f32, m: usize, k: usize, n: usize) -> (Vec<f32>, Vec<f32>) {
        ((0..m * k).map(|_| next()).collect(), (0..k * n).map(|_| next()).collect())
    }

    /// Against a plain triple loop, for row counts across the 6-row blocking and column counts
    /// that leave a partial panel (the vocabulary's 41).
    #[test]
    fn matches_naive_product() {
        if !kernel_available() {
            return;
        }
        let mut next = uniform(7);
        for (m, k, n) in [(1, 8, 41), (5, 256, 768), (7, 33, 64), (13, 64, 130), (6, 512, 256)] {
            let (x, wt) = random_case(&mut next, m, k, n);
            let bias: Vec<f32> = (0..n).map(|_| next()).collect();
            let packed = PackedWeight::new(&wt, k, n);
            for b in [None, Some(bias.as_slice())] {
                let mut out = vec![f32::NAN; m * n];
                packed.forward(&x, m, b, &mut out);
                for r in 0..m {
                    for c in 0..n {
                        let want: f64 = (0..k).map(|i| x[r * k + i] as f64 * wt[i * n + c] as f64).sum::<f64>() + b.map_or(0.0, |b| b[c] as f64);
                        let got = out[r * n + c] as f64;
                        assert!((got - want).abs() < 1e-4 * (1.0 + want.abs()), "m {m} k {k} n {n} [{r}, {c}]: {got} vs {want}");
                    }
                }
            }
        }
    }

    /// The f16 panels give exactly the product with the weight rounded to f16 (up to f32
    /// summation order), differ from the f32 product by that rounding, and switch back exactly.
    #[test]
    fn half_panels_equal_the_product_of_f16_rounded_weights() {
        if !kernel_available() {
            return;
        }
        let mut next = uniform(11);
        for (m, k, n) in [(5, 256, 768), (3, 40, 41), (6, 512, 256)] {
            let (x, wt) = random_case(&mut next, m, k, n);
            let mut packed = PackedWeight::new(&wt, k, n);
            let mut exact = vec![0f32; m * n];
            packed.forward(&x, m, None, &mut exact);
            packed.enable_half().unwrap();
            assert!(packed.is_half());
            let mut out = vec![f32::NAN; m * n];
            packed.forward(&x, m, None, &mut out);
            let mut max_rounding = 0f64;
            for r in 0..m {
                for c in 0..n {
                    let want: f64 = (0..k).map(|i| x[r * k + i] as f64 * half::f16::from_f32(wt[i * n + c]).to_f64()).sum();
                    let got = out[r * n + c] as f64;
                    assert!((got - want).abs() < 1e-4 * (1.0 + want.abs()), "m {m} k {k} n {n} [{r}, {c}]: {got} vs {want}");
                    max_rounding = max_rounding.max((got - exact[r * n + c] as f64).abs());
                }
            }
            // The rounding is there (the f16 panels are really used) and small.
            assert!(max_rounding > 0.0 && max_rounding < 1e-2, "m {m} k {k} n {n}: f16 vs f32 differ by {max_rounding}");
            packed.disable_half();
            let mut back = vec![f32::NAN; m * n];
            packed.forward(&x, m, None, &mut back);
            assert_eq!(back, exact);
        }
        let mut huge = PackedWeight::new(&[1.0, 1e6], 1, 2);
        assert!(huge.enable_half().is_err() && !huge.is_half());
    }
}
