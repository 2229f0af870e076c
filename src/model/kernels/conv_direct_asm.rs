//! The direct f32 conv's main work unit in assembly: 12 output pixels × 32 output channels,
//! the 24 accumulators pinned to `zmm0`–`zmm23` (docs/PERFORMANCE.md, log entries 54 and 58).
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
//! One K step: load the two 16-channel weight rows (`zmm24`, `zmm25`), then per pixel broadcast
//! its input value (`zmm26`) into two FMAs. Pixel `p`'s input run is `b[p / 3] + (p % 3)·stride`:
//! four base registers and one index register scaled ×1 or ×2, so every address is one
//! addressing mode and the integer work is six pointer increments per four steps.

use std::arch::asm;
use std::arch::x86_64::__m512;

/// One pixel of a K step: broadcast its input value (base register `$base`, index `$idx`, byte
/// offset `$a`) into `zmm26`, then one FMA into each of its two accumulators.
macro_rules! pixel {
    ($base:literal, $idx:literal, $a:literal, $acc0:literal, $acc1:literal) => {
        concat!(
            "vbroadcastss zmm26, dword ptr [{", $base, "}", $idx, " + ", $a, "]\n",
            "vfmadd231ps zmm", $acc0, ", zmm24, zmm26\n",
            "vfmadd231ps zmm", $acc1, ", zmm25, zmm26\n",
        )
    };
}

/// One K step at byte offset `$w` into the weight rows and `$a` into the input runs: load the
/// two weight rows, then the 12 pixels (`b[p / 3] + (p % 3)·stride`, accumulators `2p`, `2p + 1`).
macro_rules! step {
    ($w:literal, $a:literal) => {
        concat!(
            "vmovaps zmm24, [{w0} + ", $w, "]\n",
            "vmovaps zmm25, [{w1} + ", $w, "]\n",
            pixel!("b0", "", $a, "0", "1"),
            pixel!("b0", " + {s}*1", $a, "2", "3"),
            pixel!("b0", " + {s}*2", $a, "4", "5"),
            pixel!("b1", "", $a, "6", "7"),
            pixel!("b1", " + {s}*1", $a, "8", "9"),
            pixel!("b1", " + {s}*2", $a, "10", "11"),
            pixel!("b2", "", $a, "12", "13"),
            pixel!("b2", " + {s}*1", $a, "14", "15"),
            pixel!("b2", " + {s}*2", $a, "16", "17"),
            pixel!("b3", "", $a, "18", "19"),
            pixel!("b3", " + {s}*1", $a, "20", "21"),
            pixel!("b3", " + {s}*2", $a, "22", "23"),
        )
    };
}

/// `acc[2p + v] += Σ_q x_p[q] · w_v[q]` over `steps` consecutive K values, where pixel `p`'s
/// values start at byte `p·stride_bytes` from `a` and tile `v`'s weight rows (16 values each,
/// 64-byte aligned) at `w0`, `w1`.
///
/// # Safety
/// AVX-512F; for every `p < 12` the `steps` values from `a + p·stride_bytes` and the
/// `16·steps` values from `w0` and `w1` are readable, and `w0`, `w1` are 64-byte aligned.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn k_steps_12x32(acc: &mut [__m512; 24], a: *const f32, stride_bytes: usize, w0: *const f32, w1: *const f32, steps: usize) {
    let b: [*const f32; 4] = std::array::from_fn(|j| a.wrapping_byte_add(3 * j * stride_bytes));
    // SAFETY: the caller's bounds: `steps / 4` iterations of four steps, then `steps % 4` of one.
    unsafe {
        asm!(
            "test {groups}, {groups}",
            "jz 3f",
            "2:",
            step!("0", "0"),
            step!("64", "4"),
            step!("128", "8"),
            step!("192", "12"),
            "add {b0}, 16",
            "add {b1}, 16",
            "add {b2}, 16",
            "add {b3}, 16",
            "add {w0}, 256",
            "add {w1}, 256",
            "dec {groups}",
            "jnz 2b",
            "3:",
            "test {rest}, {rest}",
            "jz 5f",
            "4:",
            step!("0", "0"),
            "add {b0}, 4",
            "add {b1}, 4",
            "add {b2}, 4",
            "add {b3}, 4",
            "add {w0}, 64",
            "add {w1}, 64",
            "dec {rest}",
            "jnz 4b",
            "5:",
            b0 = inout(reg) b[0] => _,
            b1 = inout(reg) b[1] => _,
            b2 = inout(reg) b[2] => _,
            b3 = inout(reg) b[3] => _,
            w0 = inout(reg) w0 => _,
            w1 = inout(reg) w1 => _,
            s = in(reg) stride_bytes,
            groups = inout(reg) steps / 4 => _,
            rest = inout(reg) steps % 4 => _,
            inout("zmm0") acc[0], inout("zmm1") acc[1], inout("zmm2") acc[2], inout("zmm3") acc[3],
            inout("zmm4") acc[4], inout("zmm5") acc[5], inout("zmm6") acc[6], inout("zmm7") acc[7],
            inout("zmm8") acc[8], inout("zmm9") acc[9], inout("zmm10") acc[10], inout("zmm11") acc[11],
            inout("zmm12") acc[12], inout("zmm13") acc[13], inout("zmm14") acc[14], inout("zmm15") acc[15],
            inout("zmm16") acc[16], inout("zmm17") acc[17], inout("zmm18") acc[18], inout("zmm19") acc[19],
            inout("zmm20") acc[20], inout("zmm21") acc[21], inout("zmm22") acc[22], inout("zmm23") acc[23],
            out("zmm24") _, out("zmm25") _, out("zmm26") _,
            options(nostack, readonly),
        );
    }
}
