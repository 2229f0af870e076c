//! The conv weights (`ConvWeights`, shared by every kernel) and NHWC f32 convolution as GEMM
//! (the `gemm` crate, AVX-512 kernels picked at run time), with the epilogue fused per tile and
//! the work split into tiles over output pixels so both threads stay busy. Where the CPU has
//! AVX-512 or AVX2 with FMA, `forward` runs our own kernels instead — Winograd F(2×2, 3×3) for 3×3/1 convs on
//! even maps (`conv_winograd`, log entry 63), the direct kernel for the rest (`conv_direct`,
//! 7–10 % faster than this GEMM on the trunk, log entry 54); this GEMM path is the fallback
//! (`forward_gemm`).
//!
//! Two ways to feed the GEMM:
//! - **3×3, stride 1, padding 1 (most of the FLOPs): no im2col at all.** On the padded NHWC
//!   input, the three taps (dx = 0, 1, 2) of one kernel row dy are 3·Cin *consecutive* floats,
//!   and stepping one pixel along the flat padded grid moves them by Cin. So for each dy the
//!   im2col matrix is a strided view of the input itself (row stride Cin, overlapping rows),
//!   and the conv is three accumulating GEMMs with K = 3·Cin. Computing over the flat grid
//!   makes the two border columns (and rows between images) junk; written at offset
//!   `Wp + 1`, exactly those junk values land on the output's border, which is then zeroed,
//!   and the output is already the padded input of the next conv.
//! - **Anything else** (7×7/2 stem, 3×3/2, 1×1/2 shortcuts, the 3-channel stem): im2col of one
//!   tile into a buffer that stays in cache (each tap row is one `copy_from_slice` of k·Cin
//!   floats), one GEMM, then the epilogue writes into the padded output.

use std::mem::MaybeUninit;

use candle_core::{bail, Result, Tensor};
use rayon::prelude::*;

use super::epilogue::{apply_in_place, apply_into, Epilogue};
use super::nhwc::PaddedNhwc;

/// Conv weights repacked for the GEMM: `[k·k·Cin, Cout]` row-major, K ordered (dy, dx, ci) so
/// that one kernel row matches one contiguous run of the NHWC input.
#[derive(Clone, Debug)]
pub struct ConvWeights {
    pub(super) w: Vec<f32>,
    pub(super) bias: Option<Vec<f32>>,
    /// The same weights as AMX bf16 tiles, once `enable_bf16` ran (see `conv_bf16`).
    pub(super) bf16: Option<super::conv_bf16::Bf16Tiles>,
    /// The same weights as the direct f32 kernel's panels, where it runs this conv (see
    /// `conv_direct`); `None`: the GEMM path below.
    pub(super) direct: Option<super::conv_direct::F32Panels>,
    /// The same weights transformed for F(2×2, 3×3), where that runs this conv (3×3/1 convs,
    /// see `conv_winograd`); `None`: the direct kernel or the GEMM.
    pub(super) winograd: Option<super::conv_winograd::WinogradWeights>,
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    pub stride: usize,
    pub padding: usize,
}

/// Rows of output pixels per tile when there is plenty of work (tile of the im2col view in L2).
const MAX_TILE_ROWS: usize = 256;
/// Below this many input channels the implicit path's K = 3·Cin is too short for the GEMM.
const MIN_IMPLICIT_CIN: usize = 16;

/// A raw pointer into an output map that may cross into rayon tasks; each task writes a
/// disjoint set of pixels (also the JPEG strip decoder's rows, `server::jpeg_strips`).
pub(crate) struct SendPtr<T = f32>(pub(crate) *mut T);
unsafe impl<T> Send for SendPtr<T> {}
unsafe impl<T> Sync for SendPtr<T> {}

impl<T> Clone for SendPtr<T> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<T> Copy for SendPtr<T> {}

impl<T> SendPtr<T> {
    /// A method (not field access) so closures capture the whole `Send` wrapper.
    pub(super) fn at(self, offset: usize) -> *mut T {
        self.0.wrapping_add(offset)
    }
}

/// `out[rows, cout] (+)= x[rows, k] · w[k, cout]` on one thread, all row-major, where row `r`
/// of `x` starts at `x + r·x_stride` (the implicit conv's overlapping views) and `out` is
/// contiguous. Handed to `gemm` transposed, `outᵀ = wᵀ·xᵀ`: as its left operand the NHWC
/// activations (row stride Cin) would be packed into column-major micro-panels one float at a
/// time; as the right operand with unit row stride they are read in place, and the left one is
/// the weight, already column-major as `wᵀ` (packed with vector copies). ≈ 5 % faster on the
/// 640×512 trunk, neutral on 224² crops (docs/PERFORMANCE.md, log entry 15).
///
/// # Safety
/// `x` must be readable for `(rows − 1)·x_stride + k` floats, `w` for `k·cout`, `out` writable
/// for `rows·cout`.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_nhwc(rows: usize, cout: usize, k: usize, out: *mut f32, accumulate: bool, x: *const f32, x_stride: usize, w: *const f32) {
    gemm::gemm(
        cout,
        rows,
        k,
        out,
        cout as isize,
        1,
        accumulate,
        w,
        cout as isize,
        1,
        x,
        x_stride as isize,
        1,
        1.0,
        1.0,
        false,
        false,
        false,
        gemm::Parallelism::None,
    );
}

impl ConvWeights {
    /// Weight values (`k·k·Cin·Cout`); times the element size, the bytes a kernel streams on
    /// each pass over the weights.
    pub fn weight_count(&self) -> usize {
        self.k * self.k * self.cin * self.cout
    }

    /// From candle's `[Cout, Cin, k, k]` weight and an optional `[Cout]` bias.
    pub fn from_oihw(weight: &Tensor, bias: Option<&Tensor>, stride: usize, padding: usize) -> Result<Self> {
        let (cout, cin, k, k2) = weight.dims4()?;
        if k != k2 {
            bail!("fast conv: square kernels only, got {k}×{k2}");
        }
        if stride == 0 {
            bail!("fast conv: stride must be ≥ 1");
        }
        // [Cout, Cin, ky, kx] → [ky, kx, Cin, Cout].
        let w = weight.permute((2, 3, 1, 0))?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let bias = match bias {
            Some(b) => {
                let v = b.flatten_all()?.to_vec1::<f32>()?;
                if v.len() != cout {
                    bail!("fast conv: bias has {} values for {cout} output channels", v.len());
                }
                Some(v)
            }
            None => None,
        };
        let mut conv = Self { w, bias, bf16: None, direct: None, winograd: None, cin, cout, k, stride, padding };
        conv.direct = conv.pack_direct();
        conv.winograd = conv.pack_winograd();
        Ok(conv)
    }

    /// Output size for an `h × w` input.
    pub fn out_size(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let (hp, wp) = (h + 2 * self.padding, w + 2 * self.padding);
        if hp < self.k || wp < self.k {
            bail!("fast conv: input {h}×{w} (padding {}) is smaller than the {}×{} kernel", self.padding, self.k, self.k);
        }
        Ok(((hp - self.k) / self.stride + 1, (wp - self.k) / self.stride + 1))
    }

    fn kk(&self) -> usize {
        self.k * self.k * self.cin
    }

    fn uses_implicit(&self, x: &PaddedNhwc, out_pad: usize) -> bool {
        self.k == 3 && self.stride == 1 && self.padding == 1 && x.pad == 1 && out_pad == 1 && self.cin >= MIN_IMPLICIT_CIN
    }

    /// `act(conv(x) + bias + residual)` into a new map with `out_pad` zero border pixels.
    /// Only the output's border is zeroed first: both paths write every interior value (a
    /// zero-fill pass over a multi-MB map that does not fit in cache is as slow as a copy).
    pub fn forward(&self, x: &PaddedNhwc, ep: Epilogue, out_pad: usize) -> Result<PaddedNhwc> {
        self.forward_on(x, ep, out_pad, self.direct.as_ref())
    }

    /// Whether `forward` runs the direct kernel (`conv_direct`, AVX-512 or AVX2) rather than the GEMM.
    pub fn is_direct(&self) -> bool {
        self.direct.is_some()
    }

    /// Back to the GEMM path for `forward` (frees the direct kernel's panels and the Winograd
    /// weights, until the next `disable_bf16`): for comparing the two, and for testing the
    /// fallback on a CPU that has AVX-512 or AVX2. (`enable_bf16` frees them too: a bf16 conv runs on
    /// its tiles.)
    pub fn disable_direct(&mut self) {
        self.direct = None;
        self.winograd = None;
    }

    /// [`forward`](Self::forward) through the `gemm` crate: where the direct kernel cannot run
    /// (no AVX-512 or AVX2, output channels not a multiple of 16).
    pub fn forward_gemm(&self, x: &PaddedNhwc, ep: Epilogue, out_pad: usize) -> Result<PaddedNhwc> {
        self.forward_on(x, ep, out_pad, None)
    }

    /// The checks both paths share, then the direct kernel where given its panels, else the GEMM.
    fn forward_on(&self, x: &PaddedNhwc, ep: Epilogue, out_pad: usize, direct: Option<&super::conv_direct::F32Panels>) -> Result<PaddedNhwc> {
        let (oh, ow) = self.check_output(x.batch, x.h, x.w, x.c, x.pad, ep, out_pad)?;
        let residual = ep.residual.map(|r| r.f32("fast conv")).transpose()?;
        // Winograd only where the direct kernel would run: `forward_gemm` (no panels) keeps
        // the GEMM path.
        if let Some(u) = self.winograd.as_ref().filter(|_| direct.is_some() && self.uses_winograd(x)) {
            return Ok(self.forward_winograd(u, x, residual, ep.relu, out_pad));
        }
        if let Some(panels) = direct {
            return Ok(self.forward_direct(panels, x, residual, ep.relu, (oh, ow), out_pad));
        }
        let geometry = (x.batch, oh, ow, self.cout, out_pad);
        let mut out = PaddedNhwc::unfilled(x.batch, oh, ow, self.cout, out_pad);
        let dst = SendPtr(out.ptr());
        let implicit = self.uses_implicit(x, out_pad);
        if implicit {
            self.forward_implicit(x, residual, ep.relu, dst);
        } else {
            self.forward_im2col(x, residual, ep.relu, dst, geometry);
        }
        // SAFETY: the implicit path wrote every flat position from the first interior pixel to
        // the last (side borders between them included), the im2col path every interior pixel;
        // `unfilled` zeroed the rest.
        let mut out = unsafe { PaddedNhwc::assume_filled(out, x.batch, oh, ow, self.cout, out_pad) };
        if implicit {
            // The flat positions wrote junk on the side borders: the next conv reads them as
            // padding.
            out.zero_border();
        }
        Ok(out)
    }

    /// The output size for an input of this geometry, once the input and the residual are
    /// checked against the weights.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn check_output(&self, batch: usize, h: usize, w: usize, c: usize, pad: usize, ep: Epilogue, out_pad: usize) -> Result<(usize, usize)> {
        if c != self.cin {
            bail!("fast conv: input has {c} channels, the weights expect {}", self.cin);
        }
        if pad < self.padding {
            bail!("fast conv: input border {pad} is narrower than the conv padding {}", self.padding);
        }
        let (oh, ow) = self.out_size(h, w)?;
        if let Some(r) = ep.residual {
            let (rb, rh, rw, rc, rp) = r.geometry();
            if (rb, rh, rw, rc, rp) != (batch, oh, ow, self.cout, out_pad) {
                bail!("fast conv: residual is {rb}×{rh}×{rw}×{rc} (pad {rp}), the output {batch}×{oh}×{ow}×{} (pad {out_pad})", self.cout);
            }
        }
        Ok((oh, ow))
    }

    /// Tile size: at most `MAX_TILE_ROWS`, and a whole number of tiles per thread.
    fn tile_rows(m: usize) -> usize {
        let threads = rayon::current_num_threads().max(1);
        let tiles = m.div_ceil(MAX_TILE_ROWS).max(threads).div_ceil(threads) * threads;
        m.div_ceil(tiles).max(1)
    }

    /// Into the output map (border 1, the input's geometry) at `dst`: every flat position from
    /// its first interior pixel to its last.
    fn forward_implicit(&self, x: &PaddedNhwc, residual: Option<&PaddedNhwc>, relu: bool, dst: SendPtr) {
        let (wp, cin, cout) = (x.wp(), self.cin, self.cout);
        // Flat padded positions m: the output of m goes to m + wp + 1, its tap row dy starts at
        // input position m + dy·wp. The last two positions would only be junk and read past
        // the end, so stop before them.
        let m_total = x.batch * x.hp() * wp - 2 * wp - 2;
        let base = (wp + 1) * cout;
        let tile = Self::tile_rows(m_total);
        let bias = self.bias.as_deref();
        let res = residual.map(|r| &r.data[base..base + m_total * cout]);
        let xin = x.data.as_ptr() as usize;
        let w = self.w.as_ptr() as usize;
        (0..m_total.div_ceil(tile)).into_par_iter().for_each(|t| {
            let m0 = t * tile;
            let rows = tile.min(m_total - m0);
            let out = dst.at(base + m0 * cout);
            for dy in 0..3 {
                // SAFETY: rows m0..m0+rows read input positions up to
                // m_total - 1 + 2·wp + 2 = batch·hp·wp - 1 (in bounds); the weight rows
                // dy·3·cin.. are in `w`; output rows m0..m0+rows are this task's own, inside
                // the map. The first GEMM writes them without reading (`accumulate` false).
                // Transposed (outᵀ = Wᵀ·Xᵀ, see `gemm_nhwc`).
                unsafe {
                    gemm_nhwc(rows, cout, 3 * cin, out, dy > 0, (xin as *const f32).add((m0 + dy * wp) * cin), cin, (w as *const f32).add(dy * 3 * cin * cout));
                }
            }
            // SAFETY: the GEMMs above wrote all of these values; this task's alone.
            let out = unsafe { std::slice::from_raw_parts_mut(out, rows * cout) };
            apply_in_place(out, cout, bias, res.map(|r| &r[m0 * cout..(m0 + rows) * cout]), relu);
        });
    }

    /// Into the output map of `geometry` (batch, h, w, channels, border) at `dst`: every
    /// interior pixel.
    fn forward_im2col(&self, x: &PaddedNhwc, residual: Option<&PaddedNhwc>, relu: bool, dst: SendPtr, (_, oh, ow, cout, op): (usize, usize, usize, usize, usize)) {
        let (cin, k, s) = (self.cin, self.k, self.stride);
        let kk = self.kk();
        let m_total = x.batch * oh * ow;
        let tile = Self::tile_rows(m_total);
        let off = x.pad - self.padding;
        let run = k * cin;
        let bias = self.bias.as_deref();
        let (ohp, owp) = (oh + 2 * op, ow + 2 * op);
        let n_tiles = m_total.div_ceil(tile);
        (0..n_tiles).into_par_iter().for_each_init(
            || (Vec::<f32>::new(), Vec::<f32>::new()),
            |(cols, acc), t| {
                let m0 = t * tile;
                let rows = tile.min(m_total - m0);
                cols.resize(rows * kk, 0.0);
                acc.resize(rows * cout, 0.0);
                for r in 0..rows {
                    let m = m0 + r;
                    let (b, oy, ox) = (m / (oh * ow), (m / ow) % oh, m % ow);
                    for dy in 0..k {
                        let src = x.offset(b, oy * s + dy + off, ox * s + off);
                        cols[r * kk + dy * run..r * kk + (dy + 1) * run].copy_from_slice(&x.data[src..src + run]);
                    }
                }
                // SAFETY: `cols` is rows × kk, `acc` rows × cout, `w` kk × cout, all row-major.
                unsafe {
                    gemm_nhwc(rows, cout, kk, acc.as_mut_ptr(), false, cols.as_ptr(), kk, self.w.as_ptr());
                }
                // Output rows are contiguous runs of pixels in the padded output: write run by run.
                let mut r = 0;
                while r < rows {
                    let m = m0 + r;
                    let (b, oy, ox) = (m / (oh * ow), (m / ow) % oh, m % ow);
                    let len = (ow - ox).min(rows - r);
                    let o = ((b * ohp + oy + op) * owp + ox + op) * cout;
                    // SAFETY: pixels (b, oy, ox..ox+len) belong to this tile only, inside the map.
                    let dst = unsafe { std::slice::from_raw_parts_mut(dst.at(o).cast::<MaybeUninit<f32>>(), len * cout) };
                    let res = residual.map(|rm| &rm.data[o..o + len * cout]);
                    apply_into(dst, &acc[r * cout..(r + len) * cout], bias, res, relu);
                    r += len;
                }
            },
        );
    }
}
