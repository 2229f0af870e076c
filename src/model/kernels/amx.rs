//! Intel AMX (Advanced Matrix Extensions) plumbing shared by the bf16 convolution and the
//! peak benchmark: CPU detection, the per-process tile permission Linux requires, and the
//! tile configuration block.
//!
//! Why hand-written: candle has no bf16 matmul on the CPU, and Rust's AMX intrinsics are
//! still unstable, so the few tile instructions are issued with `asm!` (stable). Tile
//! registers are not allocated by the compiler: a sequence of `asm!` statements may leave
//! values in them between statements as long as nothing in between executes tile code.

use std::sync::OnceLock;

/// CPUID.(EAX=7, ECX=0):EDX bits 22 (AMX-BF16) and 24 (AMX-TILE).
// `__cpuid` became safe in newer Rust; the MSRV (1.89) still needs the block.
#[cfg(target_arch = "x86_64")]
#[allow(unused_unsafe)]
pub fn cpu_has_amx_bf16() -> bool {
    // SAFETY: CPUID exists on every x86-64 CPU; leaf 7 is read only if max leaf ≥ 7.
    let max_leaf = unsafe { std::arch::x86_64::__cpuid(0) }.eax;
    if max_leaf < 7 {
        return false;
    }
    let edx = unsafe { std::arch::x86_64::__cpuid_count(7, 0) }.edx;
    edx & (1 << 22) != 0 && edx & (1 << 24) != 0
}

#[cfg(not(target_arch = "x86_64"))]
pub fn cpu_has_amx_bf16() -> bool {
    false
}

/// Ask Linux for permission to use the AMX tile data state (needed once per process before
/// the first tile instruction, else it faults): `arch_prctl(ARCH_REQ_XCOMP_PERM,
/// XFEATURE_XTILEDATA)`, issued directly (x86-64 syscall 158) to keep libc out of the
/// dependency list for one call. The permission is process-wide (every thread).
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
pub fn request_permission() -> Result<(), String> {
    use std::arch::asm;
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: u64 = 0x1023;
    const XFEATURE_XTILEDATA: u64 = 18;
    let ret: i64;
    // SAFETY: arch_prctl with integer arguments only; the kernel clobbers rcx and r11.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    if ret == 0 {
        Ok(())
    } else {
        Err(format!("arch_prctl(ARCH_REQ_XCOMP_PERM, XTILEDATA) refused: {}", std::io::Error::from_raw_os_error((-ret) as i32)))
    }
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
pub fn request_permission() -> Result<(), String> {
    Err("AMX tiles are only used on x86-64 Linux".into())
}

/// Whether AMX bf16 can be used in this process: the CPU has it and the OS granted the tile
/// state. Checked once; the error says which of the two failed.
pub fn available() -> Result<(), String> {
    static STATE: OnceLock<Result<(), String>> = OnceLock::new();
    STATE
        .get_or_init(|| {
            if !cpu_has_amx_bf16() {
                return Err("the CPU reports no AMX-TILE/AMX-BF16".into());
            }
            request_permission()
        })
        .clone()
}

/// Palette-1 tile configuration (the 64-byte block `LDTILECFG` reads): per tile register, its
/// rows and bytes per row.
#[repr(C, align(64))]
pub struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

impl TileConfig {
    /// All of `tiles` unset; set each used register with [`TileConfig::set`].
    pub fn new() -> Self {
        Self { palette: 1, start_row: 0, reserved: [0; 14], colsb: [0; 16], rows: [0; 16] }
    }

    /// Tile register `t`: `rows` rows (≤ 16) of `bytes` bytes (≤ 64).
    pub fn set(&mut self, t: usize, rows: usize, bytes: usize) -> &mut Self {
        assert!(t < 8 && (1..=16).contains(&rows) && (1..=64).contains(&bytes), "tile {t}: {rows} rows × {bytes} bytes");
        self.rows[t] = rows as u8;
        self.colsb[t] = bytes as u16;
        self
    }
}

impl Default for TileConfig {
    fn default() -> Self {
        Self::new()
    }
}

/// The tile instructions of the bf16 GEMM (`conv_bf16`). Register use is fixed: `tmm0..3`
/// are the 2×2 f32 accumulators (A row tile × B column tile: 0 = A0·B0, 1 = A0·B1,
/// 2 = A1·B0, 3 = A1·B1), `tmm4/5` the A tiles, `tmm6/7` the B tiles.
///
/// # Safety (all of them)
/// `available()` must have returned `Ok`; pointers must be valid for what the loaded tile
/// configuration reads or writes; call `load_config` first in the same thread and `release`
/// when done.
#[cfg(target_arch = "x86_64")]
mod ops {
    use std::arch::asm;

    use super::TileConfig;

    /// Load `cfg` as this thread's tile configuration (zeroes every tile register).
    ///
    /// # Safety
    /// `available()` must have returned `Ok` (else `LDTILECFG` faults), and no tile values of
    /// this thread may still be needed: loading a configuration discards them.
    #[inline(always)]
    pub unsafe fn load_config(cfg: &TileConfig) {
        asm!("ldtilecfg [{}]", in(reg) cfg as *const TileConfig, options(nostack, readonly, preserves_flags));
    }

    /// Return the tile state to its initial (unconfigured) state.
    ///
    /// # Safety
    /// `available()` must have returned `Ok`; no tile instruction may run afterwards until
    /// `load_config` is called again.
    #[inline(always)]
    pub unsafe fn release() {
        asm!("tilerelease", options(nostack, nomem, preserves_flags));
    }

    /// Zero the accumulators `tmm0..3`.
    ///
    /// # Safety
    /// `available()` must have returned `Ok`, and this thread must have loaded (`load_config`)
    /// a configuration that sets `tmm0..3`.
    #[inline(always)]
    pub unsafe fn zero_accumulators() {
        asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem, preserves_flags));
    }

    /// The four accumulators to `dst`, one after another, rows of 64 bytes (16 f32).
    ///
    /// # Safety
    /// As for [`zero_accumulators`], with `tmm0..3` configured as rows of 64 bytes; `dst` must
    /// be valid for writes of 4 × 256 f32 (tile `t`'s rows at `dst + 256·t`).
    #[inline(always)]
    pub unsafe fn store_accumulators(dst: *mut f32) {
        asm!(
            "tilestored [{d0} + {s}*1], tmm0",
            "tilestored [{d1} + {s}*1], tmm1",
            "tilestored [{d2} + {s}*1], tmm2",
            "tilestored [{d3} + {s}*1], tmm3",
            d0 = in(reg) dst,
            d1 = in(reg) dst.add(256),
            d2 = in(reg) dst.add(512),
            d3 = in(reg) dst.add(768),
            s = in(reg) 64usize,
            options(nostack, preserves_flags),
        );
    }

    /// Accumulator tile `t` (0–3) straight to `dst`, its rows `stride` bytes apart: where a
    /// conv's output needs no epilogue (an f32 map with no bias, residual or ReLU).
    ///
    /// # Safety
    /// As for [`zero_accumulators`] (any `t` above 3 stores `tmm3`); `dst` must be valid for
    /// writes of tile `t`'s configured rows of bytes, row `r` at `r·stride` bytes past `dst`.
    #[inline(always)]
    pub unsafe fn store_accumulator(t: usize, dst: *mut f32, stride: usize) {
        match t {
            0 => asm!("tilestored [{d} + {s}*1], tmm0", d = in(reg) dst, s = in(reg) stride, options(nostack, preserves_flags)),
            1 => asm!("tilestored [{d} + {s}*1], tmm1", d = in(reg) dst, s = in(reg) stride, options(nostack, preserves_flags)),
            2 => asm!("tilestored [{d} + {s}*1], tmm2", d = in(reg) dst, s = in(reg) stride, options(nostack, preserves_flags)),
            _ => asm!("tilestored [{d} + {s}*1], tmm3", d = in(reg) dst, s = in(reg) stride, options(nostack, preserves_flags)),
        }
    }

    /// One K step: load A0 (and A1 if `two_m`) with row stride `a_stride` bytes, B0 (and B1
    /// if `two_n`, 64-byte rows), and accumulate the products.
    ///
    /// The B tiles are loaded with `TILELOADDT1`, the non-temporal hint: a weight tile is used
    /// once per unit and comes back only a whole K loop later, while the lines of an A tile are
    /// read again within a few steps (chunk `j + Cin/32` of a segment is chunk `j` one pixel
    /// on). Kept out of L1, the weights stop evicting them: most 3×3 convs of the crop trunk
    /// 7–17 % faster alone, the frame trunk's extractor 5–8 %, bit-identical (docs/PERFORMANCE.md,
    /// log entry 69).
    ///
    /// # Safety
    /// `available()` must have returned `Ok`, and the loaded configuration must set every tile
    /// used (`tmm4`, `tmm6`, `tmm0`; `tmm5`, `tmm2` with `two_m`; `tmm7`, `tmm1` with `two_n`;
    /// `tmm3` with both) to shapes `TDPBF16PS` accepts (A rows = accumulator rows, A bytes per
    /// row = 4 × B rows, B bytes per row = accumulator bytes per row). `a0` (and `a1` with
    /// `two_m`) must be valid for reads of its A tile's rows `a_stride` bytes apart, `b0` (and
    /// `b1` with `two_n`) for reads of its B tile's rows 64 bytes apart.
    #[inline(always)]
    pub unsafe fn step(a0: *const u16, a1: *const u16, a_stride: usize, b0: *const u16, b1: *const u16, two_m: bool, two_n: bool) {
        match (two_m, two_n) {
            (true, true) => asm!(
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloaddt1 tmm6, [{b0} + {sb}*1]",
                "tileloadd tmm5, [{a1} + {sa}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tileloaddt1 tmm7, [{b1} + {sb}*1]",
                "tdpbf16ps tmm2, tmm5, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                "tdpbf16ps tmm3, tmm5, tmm7",
                a0 = in(reg) a0, a1 = in(reg) a1, b0 = in(reg) b0, b1 = in(reg) b1,
                sa = in(reg) a_stride, sb = in(reg) 64usize,
                options(nostack, readonly, preserves_flags),
            ),
            (true, false) => asm!(
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloaddt1 tmm6, [{b0} + {sb}*1]",
                "tileloadd tmm5, [{a1} + {sa}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm2, tmm5, tmm6",
                a0 = in(reg) a0, a1 = in(reg) a1, b0 = in(reg) b0,
                sa = in(reg) a_stride, sb = in(reg) 64usize,
                options(nostack, readonly, preserves_flags),
            ),
            (false, true) => asm!(
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloaddt1 tmm6, [{b0} + {sb}*1]",
                "tileloaddt1 tmm7, [{b1} + {sb}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                "tdpbf16ps tmm1, tmm4, tmm7",
                a0 = in(reg) a0, b0 = in(reg) b0, b1 = in(reg) b1,
                sa = in(reg) a_stride, sb = in(reg) 64usize,
                options(nostack, readonly, preserves_flags),
            ),
            (false, false) => asm!(
                "tileloadd tmm4, [{a0} + {sa}*1]",
                "tileloaddt1 tmm6, [{b0} + {sb}*1]",
                "tdpbf16ps tmm0, tmm4, tmm6",
                a0 = in(reg) a0, b0 = in(reg) b0,
                sa = in(reg) a_stride, sb = in(reg) 64usize,
                options(nostack, readonly, preserves_flags),
            ),
        }
    }
}

/// Off x86-64 `available()` is always `Err`, so these are never reached.
#[cfg(not(target_arch = "x86_64"))]
mod ops {
    use super::TileConfig;
    pub unsafe fn load_config(_: &TileConfig) {
        unreachable!("AMX is x86-64 only")
    }
    pub unsafe fn release() {}
    pub unsafe fn zero_accumulators() {}
    pub unsafe fn store_accumulators(_: *mut f32) {}
    pub unsafe fn store_accumulator(_: usize, _: *mut f32, _: usize) {}
    pub unsafe fn step(_: *const u16, _: *const u16, _: usize, _: *const u16, _: *const u16, _: bool, _: bool) {}
}

pub use ops::{load_config, release, step, store_accumulator, store_accumulators, zero_accumulators};

/// Scalar f32 → bf16 with round-to-nearest-even (what `VCVTNEPS2BF16` does for finite
/// values); written so the loops that call it vectorise.
#[inline(always)]
pub fn f32_to_bf16(v: f32) -> u16 {
    let b = v.to_bits();
    ((b + 0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// bf16 → f32 (exact).
#[inline(always)]
pub fn bf16_to_f32(v: u16) -> f32 {
    f32::from_bits((v as u32) << 16)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounding_is_nearest_even_and_round_trips_representable_values() {
        for v in [0.0f32, 1.0, -2.5, 3.140625, 1e-20, -7.0e10] {
            let r = bf16_to_f32(f32_to_bf16(v));
            assert!((r - v).abs() <= v.abs() * 2f32.powi(-8), "{v} → {r}");
        }
        // 1 + 2^-8 lies exactly between 1 and 1 + 2^-7: ties go to the even mantissa (1.0).
        assert_eq!(bf16_to_f32(f32_to_bf16(1.0 + 2f32.powi(-8))), 1.0);
        // 1 + 3·2^-8 lies between 1 + 2^-7 (odd) and 1 + 2^-6 (even): goes up to the even one.
        assert_eq!(bf16_to_f32(f32_to_bf16(1.0 + 3.0 * 2f32.powi(-8))), 1.0 + 2f32.powi(-6));
        assert_eq!(bf16_to_f32(f32_to_bf16(1.5)), 1.5);
    }

    #[test]
    fn availability_is_decided_and_explained() {
        match available() {
            Ok(()) => assert!(cpu_has_amx_bf16()),
            Err(why) => assert!(!why.is_empty()),
        }
    }
}
