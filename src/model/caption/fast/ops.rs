//! Row-major f32 building blocks of the fast caption path: a linear layer as one `gemm` call
//! with the bias pre-loaded into the output, and the row-wise LayerNorm / softmax /
//! log-softmax / sigmoid loops compiled for the widest vector unit (`simd_fn!`). They follow
//! candle's CPU kernels' arithmetic (single-pass LayerNorm, max-subtracted softmax) so the two
//! paths agree to rounding.

use candle_core::{DType, Result, Tensor};

use super::small_gemm::PackedWeight;
use super::team::PanelTeam;
use crate::model::caption::layers::{LayerNorm, Linear, LN_EPS};
use crate::model::kernels::simd::simd_fn;

/// Products of at least this many multiply-adds are split over rayon's threads; below it the
/// fork/join costs more than it saves (a beam step's 5-row GEMMs are ~0.3–1 M).
const PARALLEL_MIN_MACS: usize = 1 << 20;

/// A tensor's values as a flat f32 vector.
pub fn values(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_dtype(DType::F32)?.to_vec1()
}

/// `y = x W + b` on row-major buffers: `Wᵀ` `[k, n]` contiguous, bias `[n]`; optionally
/// with the weight packed for the few-row kernel ([`Dense::packed`]).
#[derive(Debug, Clone)]
pub struct Dense {
    /// Empty once packed.
    wt: Vec<f32>,
    bias: Option<Vec<f32>>,
    k: usize,
    n: usize,
    packed: Option<PackedWeight>,
}

impl Dense {
    /// Several linear layers over the same input as one, their outputs side by side (e.g.
    /// `fc_q | fc_k | fc_v`): one GEMM instead of three.
    pub fn concat(parts: &[&Linear]) -> Result<Self> {
        let mut cols = Vec::with_capacity(parts.len());
        let mut k = None;
        for p in parts {
            let wt = p.weight_t()?;
            let (pk, pn) = wt.dims2()?;
            if k.is_some_and(|k| k != pk) {
                candle_core::bail!("fast caption: fused linear layers take inputs of different widths");
            }
            k = Some(pk);
            let b = match p.bias() {
                Some(b) => values(b)?,
                None => vec![0.0; pn],
            };
            cols.push((values(&wt)?, b, pn, p.bias().is_some()));
        }
        let Some(k) = k else { candle_core::bail!("fast caption: no linear layer to fuse") };
        let n: usize = cols.iter().map(|c| c.2).sum();
        let mut wt = Vec::with_capacity(k * n);
        for row in 0..k {
            for (w, _, pn, _) in &cols {
                wt.extend_from_slice(&w[row * pn..(row + 1) * pn]);
            }
        }
        let any_bias = cols.iter().any(|c| c.3);
        let bias = any_bias.then(|| cols.iter().flat_map(|c| c.1.iter().copied()).collect());
        Ok(Self { wt, bias, k, n, packed: None })
    }

    /// The same layer on the few-row kernel of [`small_gemm`](super::small_gemm) where this
    /// CPU has it (AVX-512 or AVX2). Its sums are ordered differently from `gemm`'s, so results differ
    /// from candle's by rounding: fine for the decoder, not for the encoder, whose outputs feed
    /// the reference mask's exact-zero test (see `encoder.rs`).
    pub fn packed(mut self) -> Self {
        if PackedWeight::available() {
            self.packed = Some(PackedWeight::new(&self.wt, self.k, self.n));
            self.wt = Vec::new();
        }
        self
    }

    pub fn new(linear: &Linear) -> Result<Self> {
        Self::concat(&[linear])
    }

    /// Stream a packed weight in f16 (`on`) or f32 (see `small_gemm`). Returns whether the
    /// layer now streams f16: `false` where it runs on `gemm` (not packed: no AVX-512 or AVX2).
    pub fn set_half(&mut self, on: bool) -> Result<bool> {
        match &mut self.packed {
            Some(p) if on => p.enable_half().map_err(|e| candle_core::Error::Msg(format!("fast caption: {e}")))?,
            Some(p) => p.disable_half(),
            None => return Ok(false),
        }
        Ok(on)
    }

    /// Whether a product splits over two threads (packed, and a large weight: `small_gemm`).
    pub fn splits(&self) -> bool {
        self.packed.as_ref().is_some_and(PackedWeight::splits)
    }

    /// Whether it would split with any CPU's kernel (`PackedWeight::splits_on_any_cpu`).
    pub fn splits_on_any_cpu(&self) -> bool {
        self.packed.as_ref().is_some_and(PackedWeight::splits_on_any_cpu)
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn k(&self) -> usize {
        self.k
    }

    /// `out = x W + b` for the `m` rows of `x` (`[m, k]`); `out` is resized to `[m, n]`.
    pub fn forward(&self, x: &[f32], m: usize, out: &mut Vec<f32>) {
        self.forward_in(x, m, out, None)
    }

    /// [`Self::forward`], a packed weight's panels shared with a [`PanelTeam`]'s helper.
    pub fn forward_in(&self, x: &[f32], m: usize, out: &mut Vec<f32>, team: Option<&PanelTeam>) {
        assert_eq!(x.len(), m * self.k, "fast caption: linear input is not [{m}, {}]", self.k);
        if let Some(p) = &self.packed {
            out.clear();
            out.resize(m * self.n, 0.0);
            p.forward_in(x, m, self.bias.as_deref(), out, team);
            return;
        }
        out.clear();
        match &self.bias {
            Some(b) => (0..m).for_each(|_| out.extend_from_slice(b)),
            None => out.resize(m * self.n, 0.0),
        }
        if m == 0 {
            return;
        }
        let threads = rayon::current_num_threads();
        let par = if threads > 1 && m * self.k * self.n >= PARALLEL_MIN_MACS {
            gemm::Parallelism::Rayon(threads)
        } else {
            gemm::Parallelism::None
        };
        // SAFETY: `out` is [m, n], `x` is [m, k] and `wt` is [k, n], all row-major and
        // contiguous, so every pointer offset gemm forms from these strides is in bounds.
        unsafe {
            gemm::gemm(
                m,
                self.n,
                self.k,
                out.as_mut_ptr(),
                1,
                self.n as isize,
                self.bias.is_some(),
                x.as_ptr(),
                1,
                self.k as isize,
                self.wt.as_ptr(),
                1,
                self.n as isize,
                1.0,
                1.0,
                false,
                false,
                false,
                par,
            );
        }
    }
}

/// LayerNorm parameters as flat vectors.
#[derive(Debug, Clone)]
pub struct Norm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Norm {
    pub fn new(ln: &LayerNorm) -> Result<Self> {
        let (w, b) = ln.params();
        Ok(Self { weight: values(w)?, bias: values(b)? })
    }

    /// Every row of `x` (`[rows, d]`) normalised in place.
    pub fn apply(&self, x: &mut [f32]) {
        layer_norm_rows(x, &self.weight, &self.bias, LN_EPS as f32)
    }

    /// `x ← LN(x + y)` row by row (the residual sublayers); rows with `keep[r] == false` are
    /// then zeroed (the decoder's `<pad>` queries).
    pub fn add_apply(&self, x: &mut [f32], y: &[f32], keep: Option<&[bool]>) {
        add_in_place(x, y);
        self.apply(x);
        if let Some(keep) = keep {
            zero_rows(x, self.weight.len(), keep);
        }
    }
}

simd_fn! {
    /// candle's CPU LayerNorm: single pass for Σx and Σx², var = E[x²] − mean².
    fn layer_norm_rows(x: &mut [f32], w: &[f32], b: &[f32], eps: f32) {
        let d = w.len();
        for row in x.chunks_exact_mut(d) {
            let (mut sum, mut sum2) = (0f32, 0f32);
            for &v in row.iter() {
                sum += v;
                sum2 += v * v;
            }
            let mean = sum / d as f32;
            let var = sum2 / d as f32 - mean * mean;
            let inv_std = (var + eps).sqrt().recip();
            for ((v, &w), &b) in row.iter_mut().zip(w).zip(b) {
                *v = (*v - mean) * inv_std * w + b;
            }
        }
    }
}

simd_fn! {
    pub fn add_in_place(x: &mut [f32], y: &[f32]) {
        for (a, &b) in x.iter_mut().zip(y) {
            *a += b;
        }
    }
}

simd_fn! {
    pub fn relu_in_place(x: &mut [f32]) {
        for v in x.iter_mut() {
            *v = v.max(0.0);
        }
    }
}

/// Zeroes row `r` of `x` (`[rows, d]`) wherever `keep[r]` is false.
pub fn zero_rows(x: &mut [f32], d: usize, keep: &[bool]) {
    for (row, &k) in x.chunks_exact_mut(d).zip(keep) {
        if !k {
            row.fill(0.0);
        }
    }
}

/// In place: `x ← softmax(x)` (max subtracted first, like candle's kernel). All −∞ gives NaN,
/// as there.
pub fn softmax_in_place(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0f32;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in x.iter_mut() {
        *v /= sum;
    }
}

/// Row-wise `log_softmax` of `x` (`[rows, v]`) in place, as candle composes it:
/// `(x − max) − ln Σ exp(x − max)`.
pub fn log_softmax_rows(x: &mut [f32], v: usize) {
    for row in x.chunks_exact_mut(v) {
        let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let sum: f32 = row.iter().map(|&a| (a - max).exp()).sum();
        let log_sum = sum.ln();
        for a in row.iter_mut() {
            *a = (*a - max) - log_sum;
        }
    }
}

/// `mixed += c · σ(gate)` element-wise (one encoder level's term of the meshed sum).
pub fn add_gated(mixed: &mut [f32], c: &[f32], gate: &[f32]) {
    for ((m, &c), &g) in mixed.iter_mut().zip(c).zip(gate) {
        *m += c * (1.0 / (1.0 + (-g).exp()));
    }
}
