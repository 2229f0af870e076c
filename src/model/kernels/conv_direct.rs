//! f32 convolution on AVX-512 or AVX2 with our own register-blocked kernel instead of a GEMM
//! library: the default f32 path wherever the CPU has AVX-512, or AVX2 with FMA, and the output
//! channels are a multiple of 16 (every conv of both trunks); the GEMM path of `conv` stays as
//! the fallback.
//!
//! AVX2 (log entry 89) has 16 vector registers of 8 lanes, so its unit is 6 (or 5) pixels × one
//! 16-channel tile, 12 accumulators, the classic SGEMM kernel's shape; the rest — panels, plan,
//! tasks, epilogue — is the same code over `simd::Lanes16`. The description below is AVX-512's.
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
use super::conv_direct_asm::{k_steps_12x32, k_steps_14x32, k_steps_5x16, k_steps_6x16};
#[cfg(target_arch = "x86_64")]
use super::simd::{Lanes16, Ymm2};
use super::simd::{simd_level, SimdLevel};
use super::segments::{channel_split, Segment, SegmentPlan};
use super::nhwc::PaddedNhwc;

/// Output pixels per work unit with AVX-512: 14, or 12 where rows cut into 12s recompute fewer
/// pixels (`unit_pixels`; `conv_direct_asm` has both units and the register budget).
const UNIT_PIXELS: [usize; 2] = [12, 14];
/// The same with AVX2 (16 vector registers, one 16-channel tile per unit): 6, or 5.
const UNIT_PIXELS_AVX2: [usize; 2] = [5, 6];
/// K steps per iteration of the inner loop.
const UNROLL: usize = 4;
/// Output channels per panel and per accumulator vector.
const N_TILE: usize = 16;
/// Panels up to this size per task run pixels outer: half of a core's L2 (1 MiB on Sapphire
/// Rapids, 256 KiB on Zen 3), read once from sysfs; 1 MiB where it says nothing.
fn panels_resident_bytes() -> usize {
    static BYTES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *BYTES.get_or_init(|| {
        let size = std::fs::read_to_string("/sys/devices/system/cpu/cpu0/cache/index2/size").ok();
        let kib = size.and_then(|s| s.trim().strip_suffix('K').and_then(|k| k.parse::<usize>().ok()));
        kib.map_or(1 << 20, |k| k * 1024 / 2)
    })
}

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

/// Whether this CPU runs the direct kernel: AVX-512 Foundation (units of 12–14 pixels × 32
/// channels) or AVX2 with FMA (5–6 pixels × 16 channels).
pub fn available() -> bool {
    simd_level() != SimdLevel::Baseline
}

/// Whether `forward` takes the direct kernel for a conv of `k`×`k`, `stride`, `cin` input
/// channels on this CPU, where it can: wherever it has AVX-512 or AVX2. (Log entry 91 first
/// kept most AVX2 convs on the `gemm` crate, measured faster then; that measurement was of a
/// build whose lane operations were out-of-line calls, entry 92. With those inlined the AVX2
/// direct kernel beat `gemm` on every layer of the 640×512 trunk, `examples/conv_layers`.)
/// The arguments stay for a rule per shape, should a CPU need one.
pub fn chosen_for(_k: usize, _stride: usize, _cin: usize) -> bool {
    available()
}

/// The unit widths `[narrow, wide]` and the 16-channel tiles per unit on this CPU.
fn unit_shape() -> ([usize; 2], usize) {
    if simd_level() == SimdLevel::Avx512 {
        (UNIT_PIXELS, 2)
    } else {
        (UNIT_PIXELS_AVX2, 1)
    }
}

impl ConvWeights {
    /// The panels for this conv, where the direct kernel can run it (AVX-512 or AVX2, output
    /// channels a multiple of 16) and is the faster path (`chosen_for`); `None` leaves the conv
    /// on the GEMM path.
    pub(super) fn pack_direct(&self) -> Option<F32Panels> {
        chosen_for(self.k, self.stride, self.cin).then(|| self.pack_direct_anyway()).flatten()
    }

    /// The panels wherever the direct kernel can run this conv, chosen or not.
    fn pack_direct_anyway(&self) -> Option<F32Panels> {
        (available() && self.cout.is_multiple_of(N_TILE)).then(|| F32Panels::pack(&self.w, self.k * self.k * self.cin, self.cout))
    }

    /// The direct kernel for `forward` wherever it can run this conv, also where the `gemm`
    /// path is faster (`chosen_for`): for tests and for timing the two side by side. No-op
    /// while the conv computes in bf16.
    pub fn force_direct(&mut self) {
        if self.direct.is_none() && self.bf16.is_none() {
            self.direct = self.pack_direct_anyway();
        }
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
            candle_core::Error::Msg("direct f32 conv: no panels (no AVX-512 or AVX2, output channels not a multiple of 16, or bf16 enabled)".into())
        })
    }

    /// The direct kernel's segment plan for input `x` and an output of `(oh, ow)` pixels and
    /// border `out_pad`: 14-pixel units, or 12 where a row plan's rows take fewer in 12s (with
    /// AVX2: 6, or 5).
    pub(super) fn direct_plan(&self, x: &PaddedNhwc, (oh, ow, out_pad): (usize, usize, usize)) -> SegmentPlan {
        let widths = unit_shape().0;
        let width = if SegmentPlan::is_flat(self, x.wp(), x.pad, (ow, out_pad)) { widths[1] } else { unit_pixels(ow, widths) };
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
/// end at the row's end): of `widths` (`[narrow, wide]`) the one that computes fewer pixels per
/// row of `ow`, the wide one on a tie. A flat plan's run spans the whole image, so it takes
/// the wide one.
fn unit_pixels(ow: usize, widths: [usize; 2]) -> usize {
    let computed = |r: usize| if ow <= r { ow } else { ow.div_ceil(r) * r };
    if computed(widths[0]) < computed(widths[1]) {
        widths[0]
    } else {
        widths[1]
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
    /// The segments `segs` for the 16-channel tiles `nts` (pairs from its start with AVX-512,
    /// one by one with AVX2).
    ///
    /// # Safety
    /// `available()`; the segments come from the plan made for this conv, input and output;
    /// no other thread writes these pixels' channels of `nts` now.
    unsafe fn run(&self, segs: &[Segment], nts: std::ops::Range<usize>) {
        macro_rules! by_rows {
            ($run:ident, $max:expr, $($r:literal)*) => {
                match self.rows {
                    // SAFETY: this function's contract, and the CPU has the unit's features.
                    $($r => unsafe { self.$run::<$r>(segs, nts) },)*
                    r => unreachable!("segments of {r} pixels (at most {})", $max),
                }
            };
        }
        match simd_level() {
            SimdLevel::Avx512 => by_rows!(run_units_avx512, UNIT_PIXELS[1], 1 2 3 4 5 6 7 8 9 10 11 12 13 14),
            SimdLevel::Avx2 => by_rows!(run_units_avx2, UNIT_PIXELS_AVX2[1], 1 2 3 4 5 6),
            SimdLevel::Baseline => unreachable!("the direct conv runs only where `available()`"),
        }
    }

    /// `run` for segments of `R` pixels, AVX-512.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run_units_avx512<const R: usize>(&self, segs: &[Segment], nts: std::ops::Range<usize>) {
        // SAFETY: `run`'s contract; the CPU has AVX-512.
        unsafe { self.run_units::<std::arch::x86_64::__m512, R>(segs, nts) }
    }

    /// `run` for segments of `R` pixels, AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_units_avx2<const R: usize>(&self, segs: &[Segment], nts: std::ops::Range<usize>) {
        // SAFETY: `run`'s contract; the CPU has AVX2 and FMA.
        unsafe { self.run_units::<Ymm2, R>(segs, nts) }
    }

    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn run_units_avx512<const R: usize>(&self, _: &[Segment], _: std::ops::Range<usize>) {
        unreachable!("the direct conv runs only where `available()`")
    }

    #[cfg(not(target_arch = "x86_64"))]
    unsafe fn run_units_avx2<const R: usize>(&self, _: &[Segment], _: std::ops::Range<usize>) {
        unreachable!("the direct conv runs only where `available()`")
    }

    /// `run` for segments of `R` pixels in lanes `L`, inlined into the caller that has `L`'s
    /// instruction set.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn run_units<L: DirectLanes, const R: usize>(&self, segs: &[Segment], nts: std::ops::Range<usize>) {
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
        let pixels_outer = nts.len() * self.panels.k_len * N_TILE * 4 <= panels_resident_bytes();
        // `one_unit` is called directly, not through a closure: a closure does not take this
        // function's target features, so the lane operations inlined into it became calls
        // (seen in the disassembly).
        if pixels_outer {
            for seg in segs {
                for nt in nts.clone().step_by(L::TILES) {
                    // SAFETY: the caller's contract.
                    unsafe { self.one_unit::<L, R>(units, nt, seg, nts.end) };
                }
            }
        } else {
            // Channels outer. With AVX2, over groups of segments whose inputs stay in L2 beside
            // one panel, so the input is read from L3 once per group instead of once per tile
            // (log entry 89: the paper crop's 3×3/2 layers 19.2 / 20.8 / 14.1 → 13.9 / 12.3 /
            // 11.7 ms); AVX-512 keeps one group, the order it was measured with.
            let group = if L::TILES == 1 {
                let seg_input = conv.k * ((R - 1) * conv.stride + conv.k) * conv.cin * 4;
                (panels_resident_bytes() / 2 / seg_input.max(1)).max(1)
            } else {
                segs.len().max(1)
            };
            for chunk in segs.chunks(group) {
                for nt in nts.clone().step_by(L::TILES) {
                    for seg in chunk {
                        // SAFETY: the caller's contract.
                        unsafe { self.one_unit::<L, R>(units, nt, seg, nts.end) };
                    }
                }
            }
        }
    }
}

impl Job<'_> {
    /// Segment `seg` for the 16-channel tile `nt` (and `nt + 1` where the unit takes two and
    /// it is below `end`).
    ///
    /// # Safety
    /// As `run`; the CPU has `L`'s instruction set.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn one_unit<L: DirectLanes, const R: usize>(&self, units: Units, nt: usize, seg: &Segment, end: usize) {
        let o = seg.o + nt * N_TILE;
        let b0 = self.panels.panel(nt);
        let bias = self.conv.bias.as_deref().map(|b| b[nt * N_TILE..].as_ptr());
        // SAFETY: the segment's A runs lie inside `x` (the plan's windows: `R` pixels
        // `stride·Cin` apart, `k` rows of `k·Cin` values); panels `nt`, `nt + 1` exist when
        // used; output and residual values `o + p·cout + 0..16·NV` are this task's pixels and
        // channels, inside maps of the output's geometry.
        unsafe {
            let a = self.x.data.as_ptr().add(seg.a);
            let out = self.dst.at(o);
            let r = self.residual.map(|r| r.data.as_ptr().add(o));
            if L::TILES == 2 && nt + 1 < end {
                units.unit::<L, R, 2>(a, [b0, self.panels.panel(nt + 1)], bias, r, out);
            } else {
                units.unit::<L, R, 1>(a, [b0], bias, r, out);
            }
        }
    }
}

/// The lanes of one instruction set as the direct kernel uses them: how many 16-channel tiles
/// a main unit takes and its assembly loop.
#[cfg(target_arch = "x86_64")]
pub(super) trait DirectLanes: Lanes16 {
    /// 16-channel tiles per unit: two with AVX-512's 32 registers, one with AVX2's 16.
    const TILES: usize;

    /// Runs an `R` × `NV` unit's products in assembly, where `conv_direct_asm` has that shape:
    /// `rows` kernel rows of `steps` K values each, row `r`'s runs `r·row_bytes` after row 0's
    /// (pixel `p`'s at `a + p·stride_bytes`), the weight rows of all kernel rows one after
    /// another from `w[v]`. `false`: it has no such loop, and nothing ran.
    ///
    /// # Safety
    /// As the assembly loops'; the CPU has this instruction set.
    #[allow(clippy::too_many_arguments)]
    unsafe fn asm_steps<const R: usize, const NV: usize>(acc: &mut [[Self; NV]; R], a: *const f32, stride_bytes: usize, w: [*const f32; NV], steps: usize, rows: usize, row_bytes: usize) -> bool;
}

#[cfg(target_arch = "x86_64")]
impl DirectLanes for std::arch::x86_64::__m512 {
    const TILES: usize = 2;

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn asm_steps<const R: usize, const NV: usize>(acc: &mut [[Self; NV]; R], a: *const f32, stride_bytes: usize, w: [*const f32; NV], steps: usize, rows: usize, row_bytes: usize) -> bool {
        use std::arch::x86_64::__m512;
        if !matches!((R, NV), (14, 2) | (12, 2)) {
            return false;
        }
        // One call per kernel row, the order these loops were measured with.
        for dy in 0..rows {
            // SAFETY: `[[__m512; 2]; R]` and `[__m512; 2·R]` have one layout; the caller's bounds.
            unsafe {
                let (a, w0, w1) = (a.byte_add(dy * row_bytes), w[0].add(dy * steps * N_TILE), w[NV - 1].add(dy * steps * N_TILE));
                if R == 14 {
                    k_steps_14x32(&mut *acc.as_mut_ptr().cast::<[__m512; 28]>(), a, stride_bytes, w0, w1, steps);
                } else {
                    k_steps_12x32(&mut *acc.as_mut_ptr().cast::<[__m512; 24]>(), a, stride_bytes, w0, w1, steps);
                }
            }
        }
        true
    }
}

#[cfg(target_arch = "x86_64")]
impl DirectLanes for Ymm2 {
    const TILES: usize = 1;

    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    unsafe fn asm_steps<const R: usize, const NV: usize>(acc: &mut [[Self; NV]; R], a: *const f32, stride_bytes: usize, w: [*const f32; NV], steps: usize, rows: usize, row_bytes: usize) -> bool {
        use std::arch::x86_64::__m256;
        // All kernel rows in one call (the accumulators stay in registers): after a row's
        // `4·steps` bytes, the next row starts `row_bytes − 4·steps` on.
        let skip = row_bytes as isize - 4 * steps as isize;
        // SAFETY: `Ymm2` is a transparent `[__m256; 2]`, so `[[Ymm2; 1]; R]` is `[__m256; 2·R]`;
        // the caller's bounds; `rows ≥ 1` (a kernel has a row).
        unsafe {
            match (R, NV) {
                (6, 1) => k_steps_6x16(&mut *acc.as_mut_ptr().cast::<[__m256; 12]>(), a, stride_bytes, w[0], steps, rows, skip),
                (5, 1) => k_steps_5x16(&mut *acc.as_mut_ptr().cast::<[__m256; 10]>(), a, stride_bytes, w[0], steps, rows, skip),
                _ => return false,
            }
        }
        true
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
    /// The CPU has `L`'s instruction set; `a` is pixel 0's first run (`Job::run_units`); `b[v]`
    /// a panel of this conv; `bias[v]`, `res + p·cout + v·16` and `out + p·cout + v·16`
    /// readable / writable for 16 values each.
    #[inline(always)]
    unsafe fn unit<L: DirectLanes, const R: usize, const NV: usize>(self, a: *const f32, b: [*const f32; NV], bias: Option<*const f32>, res: Option<*const f32>, out: *mut f32) {
        // SAFETY: the caller's bounds, row by row.
        unsafe {
            let mut acc = [[L::zero(); NV]; R];
            // The main units in assembly (`conv_direct_asm`: with intrinsics their speed
            // depended on the register allocator), the other shapes (maps narrower than a unit,
            // a last single tile) with intrinsics, kernel row by kernel row.
            if !L::asm_steps(&mut acc, a, self.a_stride * 4, b, self.run, self.k, self.dy_step * 4) {
                for dy in 0..self.k {
                    let ar = a.add(dy * self.dy_step);
                    let rows: [*const f32; NV] = std::array::from_fn(|v| b[v].add(dy * self.run * N_TILE));
                    self.accumulate_row(&mut acc, ar, rows);
                }
            }
            self.finish(&acc, bias, res, out);
        }
    }

    /// One kernel row of [`unit`](Self::unit)'s products with intrinsics: `ar` the first
    /// pixel's run, `rows[v]` tile `v`'s weight rows for it.
    ///
    /// # Safety
    /// As `unit`.
    #[inline(always)]
    unsafe fn accumulate_row<L: Lanes16, const R: usize, const NV: usize>(self, acc: &mut [[L; NV]; R], ar: *const f32, rows: [*const f32; NV]) {
        // Four steps per iteration: their addresses differ by constants, so the pixels'
        // address arithmetic is paid once per four steps.
        let whole = self.run / UNROLL * UNROLL;
        // SAFETY (both loops): the caller's bounds.
        for q in (0..whole).step_by(UNROLL) {
            for u in 0..UNROLL {
                unsafe { self.k_step(acc, ar, rows, q + u) };
            }
        }
        for q in whole..self.run {
            unsafe { self.k_step(acc, ar, rows, q) };
        }
    }

    /// One K step `q` of `accumulate_row`: one weight vector per tile, one broadcast per pixel.
    /// A method, not a closure, for the caller's target features (see `Job::run_units`).
    ///
    /// # Safety
    /// As `unit`.
    #[inline(always)]
    unsafe fn k_step<L: Lanes16, const R: usize, const NV: usize>(self, acc: &mut [[L; NV]; R], ar: *const f32, rows: [*const f32; NV], q: usize) {
        // SAFETY: the caller's bounds.
        unsafe {
            let mut w = [L::zero(); NV];
            for v in 0..NV {
                w[v] = L::load(rows[v].add(q * N_TILE));
            }
            for (p, acc_p) in acc.iter_mut().enumerate() {
                let xv = L::splat(*ar.add(p * self.a_stride + q));
                for v in 0..NV {
                    acc_p[v] = L::mul_add(xv, w[v], acc_p[v]);
                }
            }
        }
    }

    /// `act(acc + bias + residual)` (the order of `epilogue::apply_in_place`) to `out`.
    ///
    /// # Safety
    /// As `unit`.
    #[inline(always)]
    unsafe fn finish<L: Lanes16, const R: usize, const NV: usize>(self, acc: &[[L; NV]; R], bias: Option<*const f32>, res: Option<*const f32>, out: *mut f32) {
        // SAFETY: the caller's bounds.
        unsafe {
            let zero = L::zero();
            for (p, acc_p) in acc.iter().enumerate() {
                // `v` also places the bias and output vectors; kept as the index loop the
                // kernel's codegen was measured with.
                #[allow(clippy::needless_range_loop)]
                for v in 0..NV {
                    let at = p * self.cout + v * N_TILE;
                    let mut y = acc_p[v];
                    if let Some(bias) = bias {
                        y = L::add(y, L::load(bias.add(v * N_TILE)));
                    }
                    if let Some(r) = res {
                        y = L::add(y, L::load(r.add(at)));
                    }
                    if self.relu {
                        y = L::max(y, zero);
                    }
                    L::store(out.add(at).cast::<MaybeUninit<f32>>().cast(), y);
                }
            }
        }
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
            assert_eq!(unit_pixels(ow, UNIT_PIXELS), want, "rows of {ow}");
        }
        // AVX2: 14 → 15 pixels in 5s, 18 in 6s; 28 → 30 both; 112 → 115 vs 114; 20 → 20 vs 24.
        for (ow, want) in [(14, 5), (28, 6), (56, 6), (112, 6), (20, 5), (7, 5), (4, 6)] {
            assert_eq!(unit_pixels(ow, UNIT_PIXELS_AVX2), want, "AVX2 rows of {ow}");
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
