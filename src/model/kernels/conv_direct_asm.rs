//! The direct f32 conv's main work units in assembly: with AVX-512, 12 or 14 output pixels × 32
//! output channels, the 24 or 28 accumulators pinned to `zmm0`–`zmm27` (docs/PERFORMANCE.md,
//! log entries 54, 58, 59); with AVX2, 5 or 6 pixels × 16 channels in `ymm0`–`ymm11` (log
//! entry 89, at the end of this file).
//!
//! Why assembly: written with intrinsics, the same loop ran at full speed or at half of it
//! depending on how LLVM allocated the 32 vector registers. With four K steps per iteration it
//! kept every accumulator in a register, but two or three steps, one prefetch more, or a change
//! elsewhere in the crate that did not touch the loop (the panels' `Clone`, the segment plan's
//! move to its own module: one of the two, not bisected) made it spill accumulators to the
//! stack, and the loop became a chain of stores and reloads: the whole f32 trunk 2× slower
//! (seen in the disassembly and in `compare.sh`). Here nothing is left to the register
//! allocator; the speed is that of the good intrinsics build.
//!
//! Why two widths (log entry 59): a row of output pixels is cut into units of one width, the
//! last moved back to end at the row's end, so it recomputes what the unit before it did. The
//! stride-2 layers' rows of 112, 56 and 28 pixels (the paper crop variant) are whole 14-pixel
//! units, where 12-pixel ones recomputed up to 8 of every 28; rows of 32 or 20 are the other way
//! round. The 14-pixel unit (28 accumulators beside the two weight rows and the broadcast: 31 of
//! the 32 registers) also loads each weight row for 14 pixels instead of 12.
//!
//! One K step: load the two 16-channel weight rows (`zmm28`, `zmm29`), then per pixel broadcast
//! its input value (`zmm30`) into two FMAs. Pixel `p`'s input run is `b[p / 3] + (p % 3)·stride`:
//! a base register per three pixels and one index register scaled ×1 or ×2, so every address
//! is one addressing mode and the integer work is one pointer increment per base and weight
//! tile per four steps.

use std::arch::asm;
use std::arch::x86_64::{__m256, __m512};

/// One pixel of a K step on vector registers `$v` (`"zmm"` or `"ymm"`): broadcast its input
/// value (base register `$base`, index `$idx`, byte offset `$a`) into register `$x`, then one
/// FMA with each of the weight registers `$w0`, `$w1` into its two accumulators.
macro_rules! pixel {
    ($v:literal, $w0:literal, $w1:literal, $x:literal; $base:literal, $idx:literal, $a:literal, $acc0:literal, $acc1:literal) => {
        concat!(
            "vbroadcastss ", $v, $x, ", dword ptr [{", $base, "}", $idx, " + ", $a, "]\n",
            "vfmadd231ps ", $v, $acc0, ", ", $v, $w0, ", ", $v, $x, "\n",
            "vfmadd231ps ", $v, $acc1, ", ", $v, $w1, ", ", $v, $x, "\n",
        )
    };
}

/// The three pixels of base register `$base` (its own address, then one and two strides on),
/// with accumulators `$acc`: two per pixel (registers as for `pixel!`).
macro_rules! pixels3 {
    ($v:literal, $w0:literal, $w1:literal, $x:literal; $base:literal, $a:literal, $a0:literal, $a1:literal, $a2:literal, $a3:literal, $a4:literal, $a5:literal) => {
        concat!(
            pixel!($v, $w0, $w1, $x; $base, "", $a, $a0, $a1),
            pixel!($v, $w0, $w1, $x; $base, " + {s}*1", $a, $a2, $a3),
            pixel!($v, $w0, $w1, $x; $base, " + {s}*2", $a, $a4, $a5),
        )
    };
}

/// One K step at byte offset `$w` into the weight rows and `$a` into the input runs: load the
/// two weight rows (`zmm28`, `zmm29`), then the pixels (`b[p / 3] + (p % 3)·stride`,
/// accumulators `2p`, `2p + 1`): 12, or with `14` two more.
macro_rules! step {
    (12, $w:literal, $a:literal) => {
        concat!(
            "vmovaps zmm28, [{w0} + ", $w, "]\n",
            "vmovaps zmm29, [{w1} + ", $w, "]\n",
            pixels3!("zmm", "28", "29", "30"; "b0", $a, "0", "1", "2", "3", "4", "5"),
            pixels3!("zmm", "28", "29", "30"; "b1", $a, "6", "7", "8", "9", "10", "11"),
            pixels3!("zmm", "28", "29", "30"; "b2", $a, "12", "13", "14", "15", "16", "17"),
            pixels3!("zmm", "28", "29", "30"; "b3", $a, "18", "19", "20", "21", "22", "23"),
        )
    };
    (14, $w:literal, $a:literal) => {
        concat!(step!(12, $w, $a), pixel!("zmm", "28", "29", "30"; "b4", "", $a, "24", "25"), pixel!("zmm", "28", "29", "30"; "b4", " + {s}*1", $a, "26", "27"))
    };
}

/// `fn $name(acc, a, stride_bytes, w0, w1, steps)` for units of `$pixels` pixels: the base
/// registers `$b` (index `$i` in `b`) and the accumulators `$reg` (index `$k` in `acc`).
macro_rules! k_steps {
    ($(#[$doc:meta])* $name:ident, $pixels:tt, [$($b:ident $i:literal),*], [$($reg:tt $k:literal),*]) => {
        $(#[$doc])*
        ///
        /// `acc[2p + v] += Σ_q x_p[q] · w_v[q]` over `steps` consecutive K values, where pixel
        /// `p`'s values start at byte `p·stride_bytes` from `a` and tile `v`'s weight rows (16
        /// values each, 64-byte aligned) at `w0`, `w1`.
        ///
        /// # Safety
        /// AVX-512F; for every pixel `p` the `steps` values from `a + p·stride_bytes` and the
        /// `16·steps` values from `w0` and `w1` are readable, and `w0`, `w1` are 64-byte aligned.
        #[target_feature(enable = "avx512f")]
        pub(super) unsafe fn $name(acc: &mut [__m512; 2 * $pixels], a: *const f32, stride_bytes: usize, w0: *const f32, w1: *const f32, steps: usize) {
            let b: [*const f32; ($pixels as usize).div_ceil(3)] = std::array::from_fn(|j| a.wrapping_byte_add(3 * j * stride_bytes));
            // SAFETY: the caller's bounds: `steps / 4` iterations of four steps, then `steps % 4` of one.
            unsafe {
                asm!(
                    "test {groups}, {groups}",
                    "jz 3f",
                    "2:",
                    step!($pixels, "0", "0"),
                    step!($pixels, "64", "4"),
                    step!($pixels, "128", "8"),
                    step!($pixels, "192", "12"),
                    $(concat!("add {", stringify!($b), "}, 16"),)*
                    "add {w0}, 256",
                    "add {w1}, 256",
                    "dec {groups}",
                    "jnz 2b",
                    "3:",
                    "test {rest}, {rest}",
                    "jz 5f",
                    "4:",
                    step!($pixels, "0", "0"),
                    $(concat!("add {", stringify!($b), "}, 4"),)*
                    "add {w0}, 64",
                    "add {w1}, 64",
                    "dec {rest}",
                    "jnz 4b",
                    "5:",
                    $($b = inout(reg) b[$i] => _,)*
                    w0 = inout(reg) w0 => _,
                    w1 = inout(reg) w1 => _,
                    s = in(reg) stride_bytes,
                    groups = inout(reg) steps / 4 => _,
                    rest = inout(reg) steps % 4 => _,
                    $(inout($reg) acc[$k],)*
                    out("zmm28") _, out("zmm29") _, out("zmm30") _,
                    options(nostack, readonly),
                );
            }
        }
    };
}

k_steps!(
    /// The 12-pixel unit.
    k_steps_12x32, 12, [b0 0, b1 1, b2 2, b3 3],
    ["zmm0" 0, "zmm1" 1, "zmm2" 2, "zmm3" 3, "zmm4" 4, "zmm5" 5, "zmm6" 6, "zmm7" 7, "zmm8" 8, "zmm9" 9, "zmm10" 10, "zmm11" 11,
     "zmm12" 12, "zmm13" 13, "zmm14" 14, "zmm15" 15, "zmm16" 16, "zmm17" 17, "zmm18" 18, "zmm19" 19, "zmm20" 20, "zmm21" 21, "zmm22" 22, "zmm23" 23]
);

k_steps!(
    /// The 14-pixel unit.
    k_steps_14x32, 14, [b0 0, b1 1, b2 2, b3 3, b4 4],
    ["zmm0" 0, "zmm1" 1, "zmm2" 2, "zmm3" 3, "zmm4" 4, "zmm5" 5, "zmm6" 6, "zmm7" 7, "zmm8" 8, "zmm9" 9, "zmm10" 10, "zmm11" 11,
     "zmm12" 12, "zmm13" 13, "zmm14" 14, "zmm15" 15, "zmm16" 16, "zmm17" 17, "zmm18" 18, "zmm19" 19, "zmm20" 20, "zmm21" 21, "zmm22" 22, "zmm23" 23,
     "zmm24" 24, "zmm25" 25, "zmm26" 26, "zmm27" 27]
);

/// One AVX2 K step: the weight row's two halves (`ymm12`, `ymm13`), then 6 or 5 pixels.
macro_rules! step_ymm {
    (6, $w:literal, $a:literal) => {
        concat!(
            "vmovaps ymm12, [{w} + ", $w, "]\n",
            "vmovaps ymm13, [{w} + ", $w, " + 32]\n",
            pixels3!("ymm", "12", "13", "14"; "b0", $a, "0", "1", "2", "3", "4", "5"),
            pixels3!("ymm", "12", "13", "14"; "b1", $a, "6", "7", "8", "9", "10", "11"),
        )
    };
    (5, $w:literal, $a:literal) => {
        concat!(
            "vmovaps ymm12, [{w} + ", $w, "]\n",
            "vmovaps ymm13, [{w} + ", $w, " + 32]\n",
            pixels3!("ymm", "12", "13", "14"; "b0", $a, "0", "1", "2", "3", "4", "5"),
            pixel!("ymm", "12", "13", "14"; "b1", "", $a, "6", "7"),
            pixel!("ymm", "12", "13", "14"; "b1", " + {s}*1", $a, "8", "9"),
        )
    };
}

/// `fn $name(acc, a, stride_bytes, w, steps, rows, row_skip_bytes)`: the AVX2 units, `$pixels`
/// pixels × one 16-channel tile. AVX2 has 16 vector registers: 2·6 accumulators, the weight
/// row's two halves and the broadcast take 15 (the classic 6 × 16 SGEMM kernel's shape).
///
/// Unlike the AVX-512 loops these also walk the kernel rows (`rows` runs of `steps` values, the
/// next run `row_skip_bytes` past the end of the last), so the accumulators stay in registers
/// for the whole unit: with a short run per row (the 3-channel stems: 21 or 9 values), loading
/// and storing 12 accumulators around every row cost a third of the stem's time (log entry 89).
macro_rules! k_steps_ymm {
    ($(#[$doc:meta])* $name:ident, $pixels:tt, [$($b:ident $i:literal),*], [$($reg:tt $k:literal),*]) => {
        $(#[$doc])*
        ///
        /// `acc[2p + h] += Σ_r Σ_q x_{p,r}[q] · w[r·steps + q][8h..8h + 8]` over `rows` runs of
        /// `steps` consecutive K values, where pixel `p`'s run `r` starts at byte
        /// `p·stride_bytes + r·(4·steps + row_skip_bytes)` from `a` and the weight rows (16
        /// values each, 64-byte aligned, one after another over all runs) at `w`.
        ///
        /// # Safety
        /// AVX2 and FMA; `rows ≥ 1`; for every pixel and run the `steps` values are readable,
        /// and the `16·steps·rows` values from `w`, which is 32-byte aligned.
        #[target_feature(enable = "avx2,fma")]
        #[allow(clippy::too_many_arguments)]
        pub(super) unsafe fn $name(acc: &mut [__m256; 2 * $pixels], a: *const f32, stride_bytes: usize, w: *const f32, steps: usize, rows: usize, row_skip_bytes: isize) {
            debug_assert!(rows >= 1);
            let b: [*const f32; 2] = std::array::from_fn(|j| a.wrapping_byte_add(3 * j * stride_bytes));
            // SAFETY: the caller's bounds: per run, `steps / 4` iterations of four steps, then
            // `steps % 4` of one.
            unsafe {
                asm!(
                    "6:",
                    "mov {groups}, {g0}",
                    "mov {rest}, {r0}",
                    "test {groups}, {groups}",
                    "jz 3f",
                    "2:",
                    step_ymm!($pixels, "0", "0"),
                    step_ymm!($pixels, "64", "4"),
                    step_ymm!($pixels, "128", "8"),
                    step_ymm!($pixels, "192", "12"),
                    $(concat!("add {", stringify!($b), "}, 16"),)*
                    "add {w}, 256",
                    "dec {groups}",
                    "jnz 2b",
                    "3:",
                    "test {rest}, {rest}",
                    "jz 5f",
                    "4:",
                    step_ymm!($pixels, "0", "0"),
                    $(concat!("add {", stringify!($b), "}, 4"),)*
                    "add {w}, 64",
                    "dec {rest}",
                    "jnz 4b",
                    "5:",
                    $(concat!("add {", stringify!($b), "}, {skip}"),)*
                    "dec {rows}",
                    "jnz 6b",
                    $($b = inout(reg) b[$i] => _,)*
                    w = inout(reg) w => _,
                    s = in(reg) stride_bytes,
                    g0 = in(reg) steps / 4,
                    r0 = in(reg) steps % 4,
                    skip = in(reg) row_skip_bytes,
                    rows = inout(reg) rows => _,
                    groups = out(reg) _,
                    rest = out(reg) _,
                    $(inout($reg) acc[$k],)*
                    out("ymm12") _, out("ymm13") _, out("ymm14") _,
                    options(nostack, readonly),
                );
            }
        }
    };
}

k_steps_ymm!(
    /// The 6-pixel AVX2 unit.
    k_steps_6x16, 6, [b0 0, b1 1],
    ["ymm0" 0, "ymm1" 1, "ymm2" 2, "ymm3" 3, "ymm4" 4, "ymm5" 5, "ymm6" 6, "ymm7" 7, "ymm8" 8, "ymm9" 9, "ymm10" 10, "ymm11" 11]
);

k_steps_ymm!(
    /// The 5-pixel AVX2 unit.
    k_steps_5x16, 5, [b0 0, b1 1],
    ["ymm0" 0, "ymm1" 1, "ymm2" 2, "ymm3" 3, "ymm4" 4, "ymm5" 5, "ymm6" 6, "ymm7" 7, "ymm8" 8, "ymm9" 9]
);
