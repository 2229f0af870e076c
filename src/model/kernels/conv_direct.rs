//! f32 convolution on AVX-512 with our own register-blocked kernel instead of a GEMM library:
//! the default f32 path wherever the CPU has AVX-512 and the output channels are a multiple
//! of 16 (every conv of both trunks); the GEMM path of `conv` stays as the fallback.
//!
//! Why not `gemm`: called per tile on views of the NHWC map, it re-packs its operands on every
//! call (for a 512-channel 3×3 conv, 9.4 MB of weights per tile), writes its product to memory
//! and the epilogue reads it back; ONNX Runtime's direct NCHWc convolution was ≈ 25 % faster
//! per conv (docs/PERFORMANCE.md, log entry 54). Here the weights are packed once, at load,
//! into one panel per 16 output channels (`[k·k·Cin][16]`, 64-byte rows), and the output is
//! written once, from registers, with the bias, residual and ReLU applied there.
//!
//! The same implicit GEMM as the bf16 AMX conv, on the same `SegmentPlan`: for an output pixel
//! and kernel row `dy`, the taps are `k·Cin` consecutive values of the padded NHWC input (any
//! stride), and the next pixel's run starts `stride·Cin` values later. A work unit is one
//! segment of 14 (or 12, `unit_pixels`) pixels × two 16-channel tiles: 28 (24) accumulators and
//! two weight vectors in the 32 vector registers; each K step loads two weight vectors and
//! broadcasts one input value per pixel for 28 (24) FMAs, four K steps per loop iteration (log
//! entry 54: one step per iteration left the pixels' address arithmetic on the FMA ports, 69 %
//! of the FMA loop's rate per thread; four, 77–80 %). Those units' loops are in assembly
//! (`conv_direct_asm`, log entries 58 and 59); the other units (short segments, a last single
//! tile) use intrinsics. Tasks split pixels,
//! or output channels where the weights outweigh the input map (`channel_split`, as the bf16
//! conv); within a task the units run pixels outer when the task's panels fit in L2, channels
//! outer otherwise.

use std::mem::MaybeUninit;

use rayon::prelude::*;

use super::buffers::AlignedF32;
use super::conv::{ConvWeights, SendPtr};
#[cfg(target_arch = "x86_64")]
use super::conv_direct_asm::{k_steps_12x32, k_steps_14x32};
use super::segments::{channel_split, Segment, SegmentPlan};
use super::nhwc::PaddedNhwc;

/// Output pixels per work unit: 14, or 12 where rows cut into 12s recompute fewer pixels
/// (`unit_pixels`; `conv_direct_asm` has both units and the register budget).
const UNIT_PIXELS: [usize; 2] = [12, 14];
/// K steps per iteration of the inner loop.
const UNROLL: usize = 4;
/// Output channels per panel and per accumulator vector.
const N_TILE: usize = 16;
/// Panels up to this size per task run pixels outer (half of a Sapphire Rapids core's L2).
const PANELS_RESIDENT_BYTES: usize = 1 << 20;

/// The weights as one panel per 16 output channels: `[k·k·Cin][16]`, each row one 64-byte line
/// (the kernel's aligned loads need it).
#[derive(Clone, Debug)]
pub struct F32Panels {
    buf: AlignedF32,
    /// Rows per panel: k·k·Cin.
    k_len: usize,
}

impl F32Panels {
    /// From the `[k·k·Cin, Cout]` row-major weights of `ConvWeights`.
    fn pack(w: &[f32], k_len: usize, cout: usize) -> Self {
        let n_tiles = cout / N_TILE;
        let mut buf = AlignedF32::zeros(n_tiles * k_len * N_TILE);
        for (nt, panel) in buf.as_mut_slice().chunks_exact_mut(k_len * N_TILE).enumerate() {
            for (q, row) in panel.chunks_exact_mut(N_TILE).enumerate() {
                row.copy_from_slice(&w[q * cout + nt * N_TILE..][..N_TILE]);
            }
        }
        Self { buf, k_len }
    }

    fn panel(&self, nt: usize) -> *const f32 {
        self.buf.as_slice()[nt * self.k_len * N_TILE..].as_ptr()
    }

    fn bytes(&self) -> usize {
        self.buf.as_slice().len() * 4
    }
}

/// Whether this CPU runs the direct kernel (AVX-512 Foundation).
pub fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

impl ConvWeights {
    /// The panels for this conv, where the direct kernel can run it (AVX-512, output channels
    /// a multiple of 16); `None` leaves the conv on the GEMM path.
    pub(super) fn pack_direct(&self) -> Option<F32Panels> {
        (available() && self.cout.is_multiple_of(N_TILE)).then(|| F32Panels::pack(&self.w, self.k * self.k * self.cin, self.cout))
    }

    /// `act(conv(x) + bias + residual)` on the direct kernel into a new map with `out_pad`
    /// zero border pixels (`(oh, ow)` interior, checked by the caller).
    pub(super) fn forward_direct(&self, panels: &F32Panels, x: &PaddedNhwc, residual: Option<&PaddedNhwc>, relu: bool, (oh, ow): (usize, usize), out_pad: usize) -> PaddedNhwc {
        let cout = self.cout;
        let mut out = PaddedNhwc::unfilled(x.batch, oh, ow, cout, out_pad);
        let dst = SendPtr(out.ptr());
        let plan = self.direct_plan(x, (oh, ow, out_pad));
        let threads = rayon::current_num_threads().max(1);
        let n_tiles = cout / N_TILE;
        let job = Job { conv: self, panels, x, residual, relu, rows: plan.rows, dst };
        if let Some(ranges) = channel_split(n_tiles, panels.bytes(), x.data.len() * 4, 4 * threads) {
            // SAFETY: the tasks write disjoint output channels of every pixel (`channel_split`);
            // otherwise as below.
            ranges.into_par_iter().for_each(|nts| unsafe { job.run(&plan.segments, nts) });
        } else {
            // SAFETY: the plan's tasks write disjoint pixels (`SegmentPlan::tasks`) of the map
            // `dst` points at; the plan was made for this conv, `x` and this output.
            plan.tasks(4 * threads).into_par_iter().for_each(|segs| unsafe { job.run(segs, 0..n_tiles) });
        }
        // SAFETY: the segments cover every interior output pixel (`SegmentPlan::with_rows`) and
        // the units every 16-channel tile of each.
        let mut out = unsafe { PaddedNhwc::assume_filled(out, x.batch, oh, ow, cout, out_pad) };
        if plan.flat {
            // The flat plan wrote junk on the side borders between rows: the next conv reads
            // them as padding.
            out.zero_border();
        }
        out
    }
}

impl ConvWeights {
    /// The direct kernel's panels, or an error saying why this conv has none.
    pub(super) fn direct_panels(&self) -> candle_core::Result<&F32Panels> {
        self.direct.as_ref().ok_or_else(|| {
            candle_core::Error::Msg("direct f32 conv: no panels (no AVX-512, output channels not a multiple of 16, or bf16 enabled)".into())
        })
    }

    /// The direct kernel's segment plan for input `x` and an output of `(oh, ow)` pixels and
    /// border `out_pad`: 14-pixel units, or 12 where a row plan's rows take fewer in 12s.
    pub(super) fn direct_plan(&self, x: &PaddedNhwc, (oh, ow, out_pad): (usize, usize, usize)) -> SegmentPlan {
        let width = if SegmentPlan::is_flat(self, x.wp(), x.pad, (ow, out_pad)) { UNIT_PIXELS[1] } else { unit_pixels(ow) };
        SegmentPlan::with_rows(self, (x.batch, x.hp(), x.wp(), x.pad), (oh, ow, out_pad), width)
    }

    /// Output rows `rows` of image `b` of the border-1 output map `plan` was made for (`(oh,
    /// ow)` interior pixels), `act(conv(x) + bias)`, into `scratch`: a window of that map's
    /// padded rows from padded row `top` on (`SegmentPlan::rows_in_window`), on this thread.
    /// The direct kernel's counterpart of the bf16 `run_rows_into`, for the banded passes.
    ///
    /// # Safety
    /// `panels` are this conv's (`direct_panels`), and `plan` was made for this conv and `x`
    /// (`direct_plan`, output border 1).
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn direct_rows_into(&self, panels: &F32Panels, x: &PaddedNhwc, relu: bool, plan: &SegmentPlan, b: usize, rows: std::ops::Range<usize>, (oh, ow): (usize, usize), top: isize, scratch: &mut [f32]) {
        let (segs, base) = plan.rows_in_window(self.cout, b, rows, (oh, ow), top, scratch.len());
        if segs.is_empty() {
            return;
        }
        let dst = SendPtr(scratch.as_mut_ptr().wrapping_offset(-base));
        let job = Job { conv: self, panels, x, residual: None, relu, rows: plan.rows, dst };
        // SAFETY: the caller's conditions; every chosen segment writes inside `scratch`
        // (`rows_in_window` asserts it), which this call holds exclusively.
        unsafe { job.run(segs, 0..self.cout / N_TILE) };
    }
}

/// The unit width for a row plan (its rows cut one by one, the last unit of each moved back to
/// end at the row's end): the one that computes fewer pixels per row of `ow`, 14 on a tie. A
/// flat plan's run spans the whole image, so it takes 14.
fn unit_pixels(ow: usize) -> usize {
    let computed = |r: usize| if ow <= r { ow } else { ow.div_ceil(r) * r };
    if computed(UNIT_PIXELS[0]) < computed(UNIT_PIXELS[1]) {
        UNIT_PIXELS[0]
    } else {
        UNIT_PIXELS[1]
    }
}

/// One direct conv's operands, shared by its tasks.
struct Job<'a> {
    conv: &'a ConvWeights,
    panels: &'a F32Panels,
    x: &'a PaddedNhwc,
    residual: Option<&'a PaddedNhwc>,
    relu: bool,
    /// Pixels per segment of the plan.
    rows: usize,
    dst: SendPtr,
}

// SAFETY: `dst` is only written through disjoint pixels/channels by the tasks (see `run`).
unsafe impl Sync for Job<'_> {}

impl Job<'_> {
    /// The segments `segs` for the 16-channel tiles `nts` (pairs from its start).
    ///
    /// # Safety
    /// `available()`; the segments come from the plan made for this conv, input and output;
    /// no other thread writes these pixels' channels of `nts` now.
    unsafe fn run(&self, segs: &[Segment], nts: std::ops::Range<usize>) {
        macro_rules! by_rows {
            ($($r:literal)*) => {
                match self.rows {
                    // SAFETY: this function's contract.
                    $($r => unsafe { self.run_units::<$r>(segs, nts) },)*
                    r => unreachable!("segments of {r} pixels (at most {})", UNIT_PIXELS[1]),
                }
            };
        }
        by_rows!(1 2 3 4 5 6 7 8 9 10 11 12 13 14);
    }

    /// `run` for segments of `R` pixels.
    #[cfg_attr(target_arch = "x86_64", target_feature(enable = "avx512f"))]
    unsafe fn run_units<const R: usize>(&self, segs: &[Segment], nts: std::ops::Range<usize>) {
        let conv = self.conv;
        let (cout, k) = (conv.cout, conv.k);
        let units = Units {
            a_stride: conv.stride * conv.cin,
            dy_step: self.x.wp() * conv.cin,
            k,
            run: k * conv.cin,
            cout,
            relu: self.relu,
        };
        let xin = self.x.data.as_ptr();
        let res = self.residual.map(|r| r.data.as_ptr());
        let pixels_outer = nts.len() * self.panels.k_len * N_TILE * 4 <= PANELS_RESIDENT_BYTES;
        let one = |nt: usize, seg: &Segment| {
            let o = seg.o + nt * N_TILE;
            let b0 = self.panels.panel(nt);
            let bias = conv.bias.as_deref().map(|b| b[nt * N_TILE..].as_ptr());
            // SAFETY: the segment's A runs lie inside `x` (the plan's windows: `R` pixels
            // `stride·Cin` apart, `k` rows of `k·Cin` values); panels `nt`, `nt + 1` exist when
            // used; output and residual values `o + p·cout + 0..16·NV` are this task's pixels
            // and channels, inside maps of the output's geometry.
            unsafe {
                let a = xin.add(seg.a);
                let out = self.dst.at(o);
                let r = res.map(|r| r.add(o));
                if nt + 1 < nts.end {
                    units.unit::<R, 2>(a, [b0, self.panels.panel(nt + 1)], bias, r, out);
                } else {
                    units.unit::<R, 1>(a, [b0], bias, r, out);
                }
            }
        };
        if pixels_outer {
            for seg in segs {
                for nt in nts.clone().step_by(2) {
                    one(nt, seg);
                }
            }
        } else {
            for nt in nts.clone().step_by(2) {
                for seg in segs {
                    one(nt, seg);
                }
            }
        }
    }
}

/// The geometry every unit of one conv shares.
#[derive(Clone, Copy)]
struct Units {
    /// Values between the runs of neighbouring output pixels: stride·Cin.
    a_stride: usize,
    /// Values between kernel rows: the input's padded width · Cin.
    dy_step: usize,
    k: usize,
    /// Values per kernel row: k·Cin.
    run: usize,
    cout: usize,
    relu: bool,
}

#[cfg(target_arch = "x86_64")]
impl Units {
    /// `R` pixels × `NV` 16-channel tiles: accumulate in registers over every tap, then
    /// `act(acc + bias + residual)` (the order of `epilogue::apply_in_place`) straight to `out`.
    ///
    /// # Safety
    /// AVX-512F; `a` is pixel 0's first run (`Job::run_units`); `b[v]` a panel of this conv;
    /// `bias[v]`, `res + p·cout + v·16` and `out + p·cout + v·16` readable / writable for 16
    /// values each.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn unit<const R: usize, const NV: usize>(self, a: *const f32, b: [*const f32; NV], bias: Option<*const f32>, res: Option<*const f32>, out: *mut f32) {
        use std::arch::x86_64::*;
        let mut acc = [[_mm512_setzero_ps(); NV]; R];
        if NV == 2 && (R == 12 || R == 14) {
            // The main units, in assembly (`conv_direct_asm`: with intrinsics their speed
            // depended on the register allocator).
            // SAFETY: `[[__m512; 2]; R]` and `[__m512; 2·R]` have one layout; the caller's bounds.
            unsafe {
                for dy in 0..self.k {
                    let (off, a) = (dy * self.run * N_TILE, a.add(dy * self.dy_step));
                    let (stride, w0, w1) = (self.a_stride * 4, b[0].add(off), b[NV - 1].add(off));
                    if R == 14 {
                        k_steps_14x32(&mut *acc.as_mut_ptr().cast::<[__m512; 28]>(), a, stride, w0, w1, self.run);
                    } else {
                        k_steps_12x32(&mut *acc.as_mut_ptr().cast::<[__m512; 24]>(), a, stride, w0, w1, self.run);
                    }
                }
            }
        } else {
            // SAFETY: the caller's bounds.
            unsafe { self.accumulate(&mut acc, a, b) };
        }
        self.finish(&acc, bias, res, out);
    }

    /// [`unit`](Self::unit)'s products with intrinsics, for the other unit shapes (maps
    /// narrower than a unit, a last single 16-channel tile).
    ///
    /// # Safety
    /// As `unit`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn accumulate<const R: usize, const NV: usize>(self, acc: &mut [[std::arch::x86_64::__m512; NV]; R], a: *const f32, b: [*const f32; NV]) {
        use std::arch::x86_64::*;
        for dy in 0..self.k {
            // SAFETY: the caller's bounds, row by row.
            unsafe {
                let ar = a.add(dy * self.dy_step);
                let rows: [*const f32; NV] = std::array::from_fn(|v| b[v].add(dy * self.run * N_TILE));
                // One K step: two weight vectors, one broadcast per pixel.
                let step = |acc: &mut [[__m512; NV]; R], q: usize| {
                    let mut w = [_mm512_setzero_ps(); NV];
                    for v in 0..NV {
                        w[v] = _mm512_load_ps(rows[v].add(q * N_TILE));
                    }
                    for (p, acc_p) in acc.iter_mut().enumerate() {
                        let xv = _mm512_set1_ps(*ar.add(p * self.a_stride + q));
                        for v in 0..NV {
                            acc_p[v] = _mm512_fmadd_ps(xv, w[v], acc_p[v]);
                        }
                    }
                };
                // Four steps per iteration: their addresses differ by constants, so the
                // pixels' address arithmetic is paid once per four steps. (With 24
                // accumulators this loop spilled to the stack depending on LLVM's register
                // allocation — the reason the main units are in assembly.)
                let whole = self.run / UNROLL * UNROLL;
                for q in (0..whole).step_by(UNROLL) {
                    for u in 0..UNROLL {
                        step(acc, q + u);
                    }
                }
                for q in whole..self.run {
                    step(acc, q);
                }
            }
        }
    }

    /// `act(acc + bias + residual)` (the order of `epilogue::apply_in_place`) to `out`.
    ///
    /// # Safety
    /// As `unit`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn finish<const R: usize, const NV: usize>(self, acc: &[[std::arch::x86_64::__m512; NV]; R], bias: Option<*const f32>, res: Option<*const f32>, out: *mut f32) {
        use std::arch::x86_64::*;
        let zero = _mm512_setzero_ps();
        for (p, acc_p) in acc.iter().enumerate() {
            // `v` also places the bias and output vectors; kept as the index loop the kernel's
            // codegen was measured with.
            #[allow(clippy::needless_range_loop)]
            for v in 0..NV {
                let at = p * self.cout + v * N_TILE;
                // SAFETY: the caller's bounds.
                unsafe {
                    let mut y = acc_p[v];
                    if let Some(bias) = bias {
                        y = _mm512_add_ps(y, _mm512_loadu_ps(bias.add(v * N_TILE)));
                    }
                    if let Some(r) = res {
                        y = _mm512_add_ps(y, _mm512_loadu_ps(r.add(at)));
                    }
                    if self.relu {
                        y = _mm512_max_ps(y, zero);
                    }
                    _mm512_storeu_ps(out.add(at).cast::<MaybeUninit<f32>>().cast(), y);
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
impl Units {
    unsafe fn unit<const R: usize, const NV: usize>(self, _: *const f32, _: [*const f32; NV], _: Option<*const f32>, _: Option<*const f32>, _: *mut f32) {
        unreachable!("the direct conv runs only where `available()`")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rows take the unit width that recomputes fewer pixels, 14 on a tie.
    #[test]
    fn rows_take_the_unit_width_that_computes_fewer_pixels() {
        // (row width, width): 28 = 2 × 14; 32 → 36 pixels in 12s, 42 in 14s; 40 → 48 vs 42;
        // 20 → 24 vs 28; 84 → 84 both; a row narrower than both is one unit.
        for (ow, want) in [(28, 14), (56, 14), (112, 14), (32, 12), (20, 12), (40, 14), (84, 14), (13, 14), (9, 14)] {
            assert_eq!(unit_pixels(ow), want, "rows of {ow}");
        }
    }

    /// Panels start on a 64-byte boundary (the kernel's aligned loads), copies included: a
    /// derived `Clone` would copy the original's offset into a buffer aligned otherwise.
    #[test]
    fn panels_and_their_copies_start_on_64_byte_lines() {
        let (k_len, cout) = (27, 48);
        let w: Vec<f32> = (0..k_len * cout).map(|i| i as f32).collect();
        let panels = F32Panels::pack(&w, k_len, cout);
        let mut keep = Vec::new();
        for i in 0..32 {
            // Allocations of odd sizes in between move where the next copy lands.
            keep.push(vec![0u8; 4 * i + 1]);
            let copy = panels.clone();
            for nt in 0..cout / N_TILE {
                assert_eq!(copy.panel(nt) as usize % 64, 0, "copy {i}, panel {nt}");
                // SAFETY: `panel(nt)` starts `k_len` rows of 16 values inside the buffer.
                let rows = unsafe { std::slice::from_raw_parts(copy.panel(nt), k_len * N_TILE) };
                for (q, row) in rows.chunks_exact(N_TILE).enumerate() {
                    assert_eq!(row, &w[q * cout + nt * N_TILE..][..N_TILE], "copy {i}, panel {nt}, row {q}");
                }
            }
            keep.push(Vec::with_capacity(copy.buf.as_slice().len() % 7 + 3));
        }
    }
}
