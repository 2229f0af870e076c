//! f32 3×3 stride-1 convolution by Winograd's minimal filtering F(2×2, 3×3): the f32 path of
//! every 3×3/1 conv of both trunks where the CPU has AVX-512 or AVX2 (≈ 88 % of the paper crop
//! variant's multiply-adds), the direct kernel (`conv_direct`) for every other conv.
//!
//! With AVX2 (log entry 89) a block is 12 tiles, and its products run on the direct kernel's
//! 6 × 16 AVX2 unit, one 16-channel tile of the pair at a time; the transforms are the same
//! code over `simd::Lanes16`. The description below is AVX-512's.
//!
//! Why: the direct kernel already runs at ≈ 76 % of the FMA loop's rate (docs/PERFORMANCE.md,
//! log entries 54–59), so no register blocking can take much more off it. F(2×2, 3×3) computes
//! each 2×2 block of output pixels from a 4×4 block of input with 16 products per (input,
//! output) channel pair instead of 36: 2.25× fewer multiply-adds, paid with two small
//! transforms of additions.
//!
//! - **Weights**, once, at load: `U = G·g·Gᵀ` per (output, input) channel, in f64 rounded
//!   once to f32, as 16 panels `[Cin][16]` per 16 output channels — the direct kernel's panel
//!   layout, so its assembly unit (`conv_direct_asm`, 14 pixels × 32 channels) runs the
//!   products unchanged: "pixels" are now 14 tiles, the K steps their input channels.
//! - **Per block of 14 tiles** (consecutive in the flat order of all images' tiles), on one
//!   thread: the input transform `V = Bᵀ·d·B` for every input channel into a per-thread
//!   scratch (`[16][14][Cin]`, ≤ 460 KB at 512 channels, in L2); then for each pair of
//!   16-channel output tiles, the 16 products `M_ξ = V_ξ·U_ξ` in registers (kept in a
//!   28 KB stack block) and the output transform `Y = Aᵀ·M·A` with the bias, residual and ReLU
//!   applied on the way out — the output is written once.
//! - **Tasks** take a range of blocks with every output channel, so each block's input is
//!   transformed once; only where the blocks are fewer than four per thread do tasks also split
//!   the output-channel pairs (each range re-doing its blocks' transform). A first version kept
//!   each task's `U` within 1 MB so it would stay in L2 (at 512 channels, one pair: the
//!   transform re-done 16 times, 37 % of the conv's cycles); streaming all of `U` from L3 for
//!   every block was faster: 512 → 512 on 28² 9.3 → 6.8 ms, 256 → 256 on 56² 6.8 → 6.2
//!   (docs/PERFORMANCE.md, log entry 63).
//!
//! Arithmetic: the transforms have coefficients 0, ±1 (and ±½ in `G`, exact in binary), so the
//! only change from the direct conv is the order of the sums; the results differ from it by a
//! few units in the last place of the largest values (`tests/fast_kernels.rs` bounds it at 1e-5
//! relative; the model's 1e-4 parity is kept). F(4×4, 3×3) would save more (4×) but its
//! transforms' coefficients (up to 8) cost accuracy, and the 2×2 tiles fit every even map.
//! Only even-sized maps run here (all of both trunks' maps at their usual sizes); an odd one
//! stays on the direct kernel.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::buffers::{with_scratch, AlignedF32};
use super::conv::{ConvWeights, SendPtr};
#[cfg(target_arch = "x86_64")]
use super::conv_direct_asm::{k_steps_14x32, k_steps_6x16};
#[cfg(target_arch = "x86_64")]
use super::simd::{Lanes16, Ymm2};
use super::simd::{simd_level, SimdLevel};
use super::nhwc::PaddedNhwc;

/// Output channels per panel and per vector.
const N_TILE: usize = 16;
/// Tiles per block with AVX-512: the rows of the direct kernel's 14-pixel unit.
const BLOCK_TILES: usize = 14;
/// Tiles per block with AVX2: two of its 6-pixel units.
const BLOCK_TILES_AVX2: usize = 12;
/// Tiles per AVX2 product unit.
const AVX2_UNIT: usize = 6;

/// Tiles per block on this CPU.
fn block_tiles() -> usize {
    if simd_level() == SimdLevel::Avx512 {
        BLOCK_TILES
    } else {
        BLOCK_TILES_AVX2
    }
}
/// Transformed values per tile (4×4).
const XI: usize = 16;

/// The transformed weights: per 16 output channels, 16 panels (one per ξ = 4i + j of the 4×4
/// tile) of `[Cin][16]`, each row one 64-byte line.
#[derive(Clone, Debug)]
pub struct WinogradWeights {
    buf: AlignedF32,
    cin: usize,
    cout: usize,
}

/// `G·g·Gᵀ` for one 3×3 kernel `g[ky][kx]`, in f64: `G = [[1, 0, 0], [½, ½, ½], [½, −½, ½],
/// [0, 0, 1]]`.
fn transform_kernel(g: [[f64; 3]; 3]) -> [[f64; 4]; 4] {
    let col = |v: [f64; 3]| [v[0], (v[0] + v[1] + v[2]) / 2.0, (v[0] - v[1] + v[2]) / 2.0, v[2]];
    // Rows first: t[ky] = G·g[ky] over kx; then columns over ky.
    let t: [[f64; 4]; 3] = std::array::from_fn(|ky| col(g[ky]));
    let mut u = [[0.0; 4]; 4];
    for j in 0..4 {
        let c = col([t[0][j], t[1][j], t[2][j]]);
        for i in 0..4 {
            u[i][j] = c[i];
        }
    }
    u
}

impl WinogradWeights {
    /// From the `[3·3·Cin, Cout]` row-major weights of `ConvWeights` (K ordered ky, kx, ci).
    fn pack(w: &[f32], cin: usize, cout: usize) -> Self {
        let n_tiles = cout / N_TILE;
        let mut buf = AlignedF32::zeros(n_tiles * XI * cin * N_TILE);
        let out = buf.as_mut_slice();
        for ci in 0..cin {
            for co in 0..cout {
                let g: [[f64; 3]; 3] = std::array::from_fn(|ky| std::array::from_fn(|kx| w[((ky * 3 + kx) * cin + ci) * cout + co] as f64));
                let u = transform_kernel(g);
                for (xi, &v) in u.iter().flatten().enumerate() {
                    out[((co / N_TILE * XI + xi) * cin + ci) * N_TILE + co % N_TILE] = v as f32;
                }
            }
        }
        Self { buf, cin, cout }
    }

    /// Panel ξ of the 16 output channels `nt`.
    fn panel(&self, nt: usize, xi: usize) -> *const f32 {
        self.buf.as_slice()[(nt * XI + xi) * self.cin * N_TILE..].as_ptr()
    }
}

/// Whether this CPU runs the Winograd conv (its products are the direct kernel's units: AVX-512
/// or AVX2).
pub fn available() -> bool {
    super::conv_direct::available()
}

/// Whether a 3×3/1 conv of `cin` input channels runs as F(2×2, 3×3) on this CPU: wherever
/// the kernel is available, with AVX-512 and with AVX2, at every width it takes (`cin` is
/// kept for the day a width needs the direct kernel again). With AVX2 the transforms cost more
/// per product than with AVX-512 (twice the instructions per 16 channels, a quarter of the
/// registers), and before entry 92 the direct kernel won at 64 channels. Since then
/// F(2×2, 3×3) takes about half the direct kernel's time at every width (AMD EPYC Zen 3,
/// `examples/conv_layers`, min of 5 or 7, log entry 93): 224² at 64 channels 11.0 / 19.4 ms,
/// 640×512 at 128 / 256 / 512 channels 5.1 / 10.2, 4.6 / 8.4, 6.3 / 11.4, and 1280×1024 at
/// base width 16, 32 channels, 1.24 / 1.97.
pub fn chosen_for(_cin: usize) -> bool {
    available()
}

impl ConvWeights {
    /// The transformed weights, where this conv can run as F(2×2, 3×3): 3×3, stride 1,
    /// padding 1, input channels a multiple of 16 and output channels a multiple of 32, and
    /// [`chosen_for`] its input channels.
    pub(super) fn pack_winograd(&self) -> Option<WinogradWeights> {
        let shape = self.k == 3 && self.stride == 1 && self.padding == 1 && self.cin.is_multiple_of(N_TILE) && self.cout.is_multiple_of(2 * N_TILE);
        (shape && chosen_for(self.cin)).then(|| WinogradWeights::pack(&self.w, self.cin, self.cout))
    }

    /// Whether `forward` runs this conv on `x` as F(2×2, 3×3): weights transformed and an even
    /// map (the tiles cover it exactly).
    pub fn uses_winograd(&self, x: &PaddedNhwc) -> bool {
        self.winograd.is_some() && x.h.is_multiple_of(2) && x.w.is_multiple_of(2) && x.pad >= 1 && x.h > 0 && x.w > 0
    }

    /// Back to the direct kernel for `forward` on every map (frees the transformed weights):
    /// for comparing the two. `disable_bf16` and `enable_winograd` transform them again.
    pub fn disable_winograd(&mut self) {
        self.winograd = None;
    }

    /// F(2×2, 3×3) again where this conv can run it, unless it computes in bf16.
    pub fn enable_winograd(&mut self) {
        if self.winograd.is_none() && self.bf16.is_none() {
            self.winograd = self.pack_winograd();
        }
    }

    /// `act(conv(x) + bias + residual)` as F(2×2, 3×3) into a new map with `out_pad` zero
    /// border pixels; `uses_winograd(x)` and the geometry checked by the caller.
    pub(super) fn forward_winograd(&self, u: &WinogradWeights, x: &PaddedNhwc, residual: Option<&PaddedNhwc>, relu: bool, out_pad: usize) -> PaddedNhwc {
        let (oh, ow, cout) = (x.h, x.w, self.cout);
        let mut out = PaddedNhwc::unfilled(x.batch, oh, ow, cout, out_pad);
        let job = Job {
            u,
            x,
            residual,
            bias: self.bias.as_deref(),
            relu,
            dst: SendPtr(out.ptr()),
            out_pad,
            tiles_x: ow / 2,
            tiles_per_image: (oh / 2) * (ow / 2),
        };
        let tiles = x.batch * job.tiles_per_image;
        let block_tiles = block_tiles();
        let blocks = tiles.div_ceil(block_tiles);
        let pairs = cout / (2 * N_TILE);
        // At least four tasks per thread: blocks first; where the blocks are fewer, ranges of
        // output-channel pairs too (each range re-does its blocks' input transform).
        let want = 4 * rayon::current_num_threads().max(1);
        let groups = want.min(blocks);
        let pairs_per_range = pairs.div_ceil(want.div_ceil(groups).min(pairs));
        let ranges = pairs.div_ceil(pairs_per_range);
        let per_group = blocks.div_ceil(groups);
        let tasks: Vec<(std::ops::Range<usize>, std::ops::Range<usize>)> = (0..ranges)
            .flat_map(|r| {
                let pr = r * pairs_per_range..((r + 1) * pairs_per_range).min(pairs);
                (0..blocks).step_by(per_group).map(move |b0| (pr.clone(), b0..(b0 + per_group).min(blocks)))
            })
            .collect();
        tasks.into_par_iter().for_each(|(pr, br)| {
            with_scratch(XI * block_tiles * self.cin, |v| {
                // SAFETY: `available()` (the weights exist, so the CPU has the features of
                // `simd_level`); the blocks' tiles are inside the maps (even sizes, border ≥ 1);
                // this task alone writes their channels of pairs `pr` (tasks split blocks ×
                // pairs); `v` holds a block's transformed input.
                unsafe {
                    match simd_level() {
                        SimdLevel::Avx512 => job.run_avx512(br, pr, tiles, v),
                        SimdLevel::Avx2 => job.run_avx2(br, pr, tiles, v),
                        SimdLevel::Baseline => unreachable!("the Winograd conv runs only where `available()`"),
                    }
                }
            })
        });
        // SAFETY: the blocks cover every tile, and the pairs every output channel of each tile's
        // four pixels: every interior value is written.
        unsafe { PaddedNhwc::assume_filled(out, x.batch, oh, ow, cout, out_pad) }
    }
}

/// One Winograd conv's operands, shared by its tasks.
struct Job<'a> {
    u: &'a WinogradWeights,
    x: &'a PaddedNhwc,
    residual: Option<&'a PaddedNhwc>,
    bias: Option<&'a [f32]>,
    relu: bool,
    dst: SendPtr,
    out_pad: usize,
    tiles_x: usize,
    tiles_per_image: usize,
}

// SAFETY: `dst` is only written through disjoint pixels/channels by the tasks.
unsafe impl Sync for Job<'_> {}

impl Job<'_> {
    /// Tile `t` of the flat order: (image, first output row, first output column).
    fn tile(&self, t: usize) -> (usize, usize, usize) {
        let (b, r) = (t / self.tiles_per_image, t % self.tiles_per_image);
        (b, 2 * (r / self.tiles_x), 2 * (r % self.tiles_x))
    }

    /// Blocks `br` (of `tiles` in all) for output-channel pairs `pr`, AVX-512.
    ///
    /// # Safety
    /// AVX-512F; `forward_winograd`'s task conditions; `v` holds 16·14·Cin values.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run_avx512(&self, br: std::ops::Range<usize>, pr: std::ops::Range<usize>, tiles: usize, v: &mut [f32]) {
        // SAFETY: this function's contract.
        unsafe { self.run_blocks::<std::arch::x86_64::__m512>(BLOCK_TILES, br, pr, tiles, v, |t0, n, pair, v| self.products_and_output_avx512(t0, n, pair, v)) }
    }

    /// Blocks `br` (of `tiles` in all) for output-channel pairs `pr`, AVX2.
    ///
    /// # Safety
    /// AVX2 and FMA; `forward_winograd`'s task conditions; `v` holds 16·12·Cin values.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2(&self, br: std::ops::Range<usize>, pr: std::ops::Range<usize>, tiles: usize, v: &mut [f32]) {
        // SAFETY: this function's contract.
        unsafe { self.run_blocks::<Ymm2>(BLOCK_TILES_AVX2, br, pr, tiles, v, |t0, n, pair, v| self.products_and_output_avx2(t0, n, pair, v)) }
    }

    /// Blocks `br` of `block` tiles each: the input transform in lanes `L`, then `products(t0,
    /// n, pair, v)` for every pair of `pr`; inlined into the `run_*` caller that has `L`'s
    /// instruction set.
    ///
    /// # Safety
    /// As the `run_*` callers'.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn run_blocks<L: Lanes16>(&self, block: usize, br: std::ops::Range<usize>, pr: std::ops::Range<usize>, tiles: usize, v: &mut [f32], products: impl Fn(usize, usize, usize, &[f32])) {
        for b in br {
            let t0 = b * block;
            let n = block.min(tiles - t0);
            // SAFETY: the caller's contract.
            unsafe { self.transform_input::<L>(t0, n, block, v) };
            for pair in pr.clone() {
                products(t0, n, pair, v);
            }
        }
    }

    /// `V = Bᵀ·d·B` of tiles `t0..t0 + n` into `v` (`[16][block][Cin]`), `Bᵀ = [[1, 0, −1, 0],
    /// [0, 1, 1, 0], [0, −1, 1, 0], [0, 1, 0, −1]]`, 16 channels at a time.
    ///
    /// # Safety
    /// The CPU has `L`'s instruction set; the tiles lie in the map (even size, border ≥ 1); `v`
    /// holds 16·block·Cin values.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn transform_input<L: Lanes16>(&self, t0: usize, n: usize, block: usize, v: &mut [f32]) {
        let (x, cin) = (self.x, self.u.cin);
        debug_assert!(v.len() >= XI * block * cin);
        let (src, dst) = (x.data.as_ptr(), v.as_mut_ptr());
        for p in 0..block {
            if p >= n {
                // The block's last tiles beyond the map: zeros, so their (discarded) products
                // stay finite.
                for xi in 0..XI {
                    // SAFETY: inside `v` (above); through `dst`, the one pointer this
                    // function writes `v` by.
                    unsafe { std::ptr::write_bytes(dst.add((xi * block + p) * cin), 0, cin) };
                }
                continue;
            }
            let (b, oy, ox) = self.tile(t0 + p);
            // The tile's input: padded rows oy − 1 + pad .. + 4, columns likewise.
            let o = x.offset(b, oy + x.pad - 1, ox + x.pad - 1);
            let (row, col) = (x.wp() * cin, cin);
            for c in (0..cin).step_by(N_TILE) {
                // SAFETY: the 4×4 input pixels of this tile are inside the padded map; `v`'s
                // bounds (above); `L`'s instruction set (the caller's).
                unsafe {
                    // Loops, not `array::from_fn`: its closures do not take the caller's target
                    // features, and with AVX2's doubled operations LLVM left some of them out of
                    // line, every lane operation a call (seen in the disassembly).
                    let mut d = [[L::zero(); 4]; 4];
                    for (i, d_i) in d.iter_mut().enumerate() {
                        for (j, d_ij) in d_i.iter_mut().enumerate() {
                            *d_ij = L::load(src.add(o + i * row + j * col + c));
                        }
                    }
                    // t = Bᵀ·d (over rows), then V = t·B (over columns).
                    let mut t = [[L::zero(); 4]; 4];
                    for (j, t_j) in t.iter_mut().enumerate() {
                        let (d0, d1, d2, d3) = (d[0][j], d[1][j], d[2][j], d[3][j]);
                        *t_j = [L::sub(d0, d2), L::add(d1, d2), L::sub(d2, d1), L::sub(d1, d3)];
                    }
                    // Column `i` of all four rows of `t`, and `i` places the stores: an index
                    // loop, as in the rest of this hot transform.
                    #[allow(clippy::needless_range_loop)]
                    for i in 0..4 {
                        let (t0, t1, t2, t3) = (t[0][i], t[1][i], t[2][i], t[3][i]);
                        let row_i = [L::sub(t0, t2), L::add(t1, t2), L::sub(t2, t1), L::sub(t1, t3)];
                        for (j, val) in row_i.into_iter().enumerate() {
                            L::store(dst.add(((4 * i + j) * block + p) * cin + c), val);
                        }
                    }
                }
            }
        }
    }

    /// The 16 products of output-channel pair `pair` for the block in `v` on AVX-512's 14 × 32
    /// unit, then the output transform.
    ///
    /// # Safety
    /// As `run_avx512`, after `transform_input` ran for this block; this task alone writes
    /// these channels of these tiles.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn products_and_output_avx512(&self, t0: usize, n: usize, pair: usize, v: &[f32]) {
        use std::arch::x86_64::{__m512, _mm512_setzero_ps};
        let cin = self.u.cin;
        let (nt0, nt1) = (2 * pair, 2 * pair + 1);
        // SAFETY: AVX-512 (the caller's).
        let mut m = [[unsafe { _mm512_setzero_ps() }; 2 * BLOCK_TILES]; XI];
        for (xi, acc) in m.iter_mut().enumerate() {
            // SAFETY: `v`'s block ξ is 14 runs of `cin` values, `cin * 4` bytes apart; the
            // panels hold `cin` 64-byte aligned rows.
            unsafe { k_steps_14x32(acc, v.as_ptr().add(xi * BLOCK_TILES * cin), cin * 4, self.u.panel(nt0, xi), self.u.panel(nt1, xi), cin) };
        }
        // SAFETY: the caller's.
        unsafe { self.output::<__m512>(t0, n, pair, |xi, p, half| m[xi][2 * p + half]) };
    }

    /// The same on AVX2: per 16-channel tile of the pair and per ξ, the block's two 6-tile
    /// units on the 6 × 16 kernel.
    ///
    /// # Safety
    /// As `run_avx2`, after `transform_input` ran for this block; this task alone writes these
    /// channels of these tiles.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn products_and_output_avx2(&self, t0: usize, n: usize, pair: usize, v: &[f32]) {
        use std::arch::x86_64::{__m256, _mm256_setzero_ps};
        let cin = self.u.cin;
        // SAFETY: AVX2 (the caller's).
        let zero = unsafe { _mm256_setzero_ps() };
        // m[ξ][half][unit]: 2·6 accumulators of one unit, the kernel's layout.
        let mut m = [[[[zero; 2 * AVX2_UNIT]; BLOCK_TILES_AVX2 / AVX2_UNIT]; 2]; XI];
        for (xi, per_half) in m.iter_mut().enumerate() {
            for (half, units) in per_half.iter_mut().enumerate() {
                let w = self.u.panel(2 * pair + half, xi);
                for (u, acc) in units.iter_mut().enumerate().take(n.div_ceil(AVX2_UNIT)) {
                    // SAFETY: `v`'s block ξ is 12 runs of `cin` values, `cin * 4` bytes apart
                    // (tiles 6u..6u + 6); the panel holds `cin` 64-byte aligned rows.
                    unsafe { k_steps_6x16(acc, v.as_ptr().add((xi * BLOCK_TILES_AVX2 + u * AVX2_UNIT) * cin), cin * 4, w, cin, 1, 0) };
                }
            }
        }
        let at = |xi: usize, p: usize, half: usize| {
            let acc: &[__m256; 2 * AVX2_UNIT] = &m[xi][half][p / AVX2_UNIT];
            Ymm2([acc[2 * (p % AVX2_UNIT)], acc[2 * (p % AVX2_UNIT) + 1]])
        };
        // SAFETY: the caller's.
        unsafe { self.output::<Ymm2>(t0, n, pair, at) };
    }

    /// `Y = Aᵀ·M·A` (`Aᵀ = [[1, 1, 1, 0], [0, 1, −1, −1]]`) of tiles `t0..t0 + n` for the two
    /// 16-channel tiles of `pair`, with bias, residual and ReLU, to the output; `m(ξ, p, half)`
    /// is product ξ of tile `t0 + p` for tile `half` of the pair.
    ///
    /// # Safety
    /// The CPU has `L`'s instruction set; this task alone writes these channels of these tiles.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn output<L: Lanes16>(&self, t0: usize, n: usize, pair: usize, m: impl Fn(usize, usize, usize) -> L) {
        let (out, cout) = (self.dst, self.u.cout);
        // SAFETY: `L`'s instruction set (the caller's).
        let zero = unsafe { L::zero() };
        let (owp, ohp) = (self.x.w + 2 * self.out_pad, self.x.h + 2 * self.out_pad);
        for p in 0..n {
            let (b, oy, ox) = self.tile(t0 + p);
            for half in 0..2 {
                let ch = (2 * pair + half) * N_TILE;
                let mv = |i: usize, j: usize| m(4 * i + j, p, half);
                // SAFETY: `L`'s instruction set; the bias has `cout` values.
                unsafe {
                    // s = Aᵀ·M (over rows i), then Y = s·A (over columns j).
                    // Loops rather than `array::from_fn` / `Option::map` closures, as in
                    // `transform_input`.
                    let mut s = [[L::zero(); 4]; 2];
                    #[allow(clippy::needless_range_loop)]
                    for j in 0..4 {
                        s[0][j] = L::add(L::add(mv(0, j), mv(1, j)), mv(2, j));
                        s[1][j] = L::sub(L::sub(mv(1, j), mv(2, j)), mv(3, j));
                    }
                    #[allow(clippy::manual_map)]
                    let bias = match self.bias {
                        Some(b) => Some(L::load(b[ch..].as_ptr())),
                        None => None,
                    };
                    for (i, s_i) in s.iter().enumerate() {
                        let y = [L::add(L::add(s_i[0], s_i[1]), s_i[2]), L::sub(L::sub(s_i[1], s_i[2]), s_i[3])];
                        for (j, mut y) in y.into_iter().enumerate() {
                            let at = ((b * ohp + oy + i + self.out_pad) * owp + ox + j + self.out_pad) * cout + ch;
                            // Pixel (b, oy + i, ox + j) is interior (even map); its channels
                            // `ch..ch + 16` are this task's; the residual has the output's
                            // geometry (`check_output`).
                            if let Some(bias) = bias {
                                y = L::add(y, bias);
                            }
                            if let Some(r) = self.residual {
                                y = L::add(y, L::load(r.data.as_ptr().add(at)));
                            }
                            if self.relu {
                                y = L::max(y, zero);
                            }
                            L::store(out.at(at).cast::<MaybeUninit<f32>>().cast(), y);
                        }
                    }
                }
            }
        }
    }

    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn run_avx512(&self, _: std::ops::Range<usize>, _: std::ops::Range<usize>, _: usize, _: &mut [f32]) {
        unreachable!("the Winograd conv runs only where `available()`")
    }

    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn run_avx2(&self, _: std::ops::Range<usize>, _: std::ops::Range<usize>, _: usize, _: &mut [f32]) {
        unreachable!("the Winograd conv runs only where `available()`")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `G·g·Gᵀ`, then the tile transforms, give the 2×2 outputs of a 3×3 correlation: the
    /// identity the kernel relies on, checked in f64 on one channel.
    #[test]
    fn the_transforms_compute_a_3x3_correlation() {
        let g: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| (i * 3 + j) as f64 * 0.37 - 1.1));
        let d: [[f64; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| ((i * 7 + j * 3) % 5) as f64 - 2.3));
        let u = transform_kernel(g);
        let bt = [[1.0, 0.0, -1.0, 0.0], [0.0, 1.0, 1.0, 0.0], [0.0, -1.0, 1.0, 0.0], [0.0, 1.0, 0.0, -1.0]];
        let at = [[1.0, 1.0, 1.0, 0.0], [0.0, 1.0, -1.0, -1.0]];
        let mut v = [[0.0; 4]; 4];
        for i in 0..4 {
            for j in 0..4 {
                for a in 0..4 {
                    for b in 0..4 {
                        v[i][j] += bt[i][a] * d[a][b] * bt[j][b];
                    }
                }
            }
        }
        for oy in 0..2 {
            for ox in 0..2 {
                let mut y = 0.0;
                for i in 0..4 {
                    for j in 0..4 {
                        y += at[oy][i] * u[i][j] * v[i][j] * at[ox][j];
                    }
                }
                let direct: f64 = (0..3).flat_map(|ky| (0..3).map(move |kx| (ky, kx))).map(|(ky, kx)| g[ky][kx] * d[oy + ky][ox + kx]).sum();
                assert!((y - direct).abs() < 1e-12, "output ({oy}, {ox}): {y} vs {direct}");
            }
        }
    }
}
