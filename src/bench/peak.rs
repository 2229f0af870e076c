//! The machine's arithmetic limits, measured in the same run as the model so that "GFLOP/s of
//! the extractor as a share of peak" compares like with like (same clocks, same load):
//!
//! - fp32 FMA peak: a register-only loop of 12 independent `vfmadd231ps` chains (AVX-512, else
//!   AVX2+FMA), per thread, all threads at once. Written in inline asm so the figure does not
//!   depend on the optimisation level of the build.
//! - fp32 matmul: candle's `matmul` on `n×n` matrices (what the model's kernels can reach today).
//! - AMX bf16: a 2×2-tile `TDPBF16PS` micro-kernel that reloads its A and B tiles from L1 each
//!   step (`TILELOADD`), after asking Linux for the tile state (`arch_prctl(ARCH_REQ_XCOMP_PERM,
//!   XFEATURE_XTILEDATA)`). It is the ceiling of any AMX bf16 matmul on this core, not a matmul.
//!   Its tiles hold dense non-zero values: on zero tiles the same loop runs ≈ 20 % faster.
//!
//! A peak that cannot be measured here (no such ISA, OS refused the tile state, not x86-64)
//! is reported with `gflops: None` and the reason — never an assumed number.

use std::time::{Duration, Instant};

use serde::Serialize;

/// One measured (or unmeasurable) peak.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Peak {
    /// What was run, e.g. "AVX-512 fp32 FMA loop".
    pub what: String,
    /// Best of the trials, GFLOP/s over all threads; `None`: not measured (see `note`).
    pub gflops: Option<f64>,
    pub threads: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
}

impl Peak {
    fn not_measured(what: &str, threads: usize, why: impl Into<String>) -> Self {
        Peak { what: what.into(), gflops: None, threads, note: Some(why.into()) }
    }
}

/// All the peaks `bench model` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Peaks {
    pub fp32_fma: Peak,
    pub fp32_matmul_candle: Peak,
    pub amx_bf16: Peak,
}

/// How long each peak runs per trial, and the matmul side.
#[derive(Debug, Clone, Copy)]
pub struct PeakOptions {
    pub threads: usize,
    pub trial: Duration,
    pub trials: usize,
    pub matmul_size: usize,
}

pub fn measure_all(o: PeakOptions) -> Peaks {
    Peaks { fp32_fma: fp32_fma_peak(o), fp32_matmul_candle: candle_matmul_peak(o), amx_bf16: amx_bf16_peak(o) }
}

/// Run `kernel(iters)` (returning FLOPs done) on `threads` threads at once, after sizing
/// `iters` so one call lasts about `trial`; best GFLOP/s of `trials` runs.
fn parallel_rate(threads: usize, trial: Duration, trials: usize, kernel: fn(u64) -> f64) -> f64 {
    let threads = threads.max(1);
    // Calibrate on one thread: grow the count until a call takes ≥ 5 ms.
    let mut iters = 1024u64;
    let per_iter = loop {
        let t = Instant::now();
        kernel(iters);
        let e = t.elapsed();
        if e >= Duration::from_millis(5) || iters >= 1 << 40 {
            break e.as_secs_f64() / iters as f64;
        }
        iters *= 4;
    };
    let iters = ((trial.as_secs_f64() / per_iter.max(1e-12)) as u64).max(1);
    let mut best = 0.0f64;
    for _ in 0..trials.max(1) {
        // Each thread times its own run; the rate is all FLOPs over the span from the first
        // start to the last end. (A clock started by this thread after the barrier read 141
        // TFLOP/s once on a loaded host: the workers had finished before it was scheduled.)
        let barrier = std::sync::Barrier::new(threads);
        let (flops, secs) = std::thread::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|_| {
                    s.spawn(|| {
                        barrier.wait();
                        let start = Instant::now();
                        let flops = kernel(iters);
                        (flops, start, Instant::now())
                    })
                })
                .collect();
            let runs: Vec<(f64, Instant, Instant)> = handles.into_iter().map(|h| h.join().expect("peak thread")).collect();
            let first = runs.iter().map(|r| r.1).min().expect("at least one thread");
            let last = runs.iter().map(|r| r.2).max().expect("at least one thread");
            (runs.iter().map(|r| r.0).sum::<f64>(), (last - first).as_secs_f64())
        });
        best = best.max(flops / secs / 1e9);
    }
    best
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::asm;

    /// FLOPs per loop iteration: 12 FMAs × lanes × 2.
    pub const CHAINS: f64 = 12.0;

    /// # Safety
    /// The CPU must support AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn fma_avx512(iters: u64) {
        asm!(
            "vxorps xmm0, xmm0, xmm0", "vxorps xmm1, xmm1, xmm1", "vxorps xmm2, xmm2, xmm2",
            "vxorps xmm3, xmm3, xmm3", "vxorps xmm4, xmm4, xmm4", "vxorps xmm5, xmm5, xmm5",
            "vxorps xmm6, xmm6, xmm6", "vxorps xmm7, xmm7, xmm7", "vxorps xmm8, xmm8, xmm8",
            "vxorps xmm9, xmm9, xmm9", "vxorps xmm10, xmm10, xmm10", "vxorps xmm11, xmm11, xmm11",
            "vxorps xmm14, xmm14, xmm14", "vxorps xmm15, xmm15, xmm15",
            "2:",
            "vfmadd231ps zmm0, zmm14, zmm15", "vfmadd231ps zmm1, zmm14, zmm15", "vfmadd231ps zmm2, zmm14, zmm15",
            "vfmadd231ps zmm3, zmm14, zmm15", "vfmadd231ps zmm4, zmm14, zmm15", "vfmadd231ps zmm5, zmm14, zmm15",
            "vfmadd231ps zmm6, zmm14, zmm15", "vfmadd231ps zmm7, zmm14, zmm15", "vfmadd231ps zmm8, zmm14, zmm15",
            "vfmadd231ps zmm9, zmm14, zmm15", "vfmadd231ps zmm10, zmm14, zmm15", "vfmadd231ps zmm11, zmm14, zmm15",
            "dec {n}",
            "jnz 2b",
            n = inout(reg) iters => _,
            out("zmm0") _, out("zmm1") _, out("zmm2") _, out("zmm3") _, out("zmm4") _, out("zmm5") _,
            out("zmm6") _, out("zmm7") _, out("zmm8") _, out("zmm9") _, out("zmm10") _, out("zmm11") _,
            out("zmm14") _, out("zmm15") _,
            options(nostack, nomem),
        );
    }

    /// # Safety
    /// The CPU must support AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn fma_avx2(iters: u64) {
        asm!(
            "vxorps ymm0, ymm0, ymm0", "vxorps ymm1, ymm1, ymm1", "vxorps ymm2, ymm2, ymm2",
            "vxorps ymm3, ymm3, ymm3", "vxorps ymm4, ymm4, ymm4", "vxorps ymm5, ymm5, ymm5",
            "vxorps ymm6, ymm6, ymm6", "vxorps ymm7, ymm7, ymm7", "vxorps ymm8, ymm8, ymm8",
            "vxorps ymm9, ymm9, ymm9", "vxorps ymm10, ymm10, ymm10", "vxorps ymm11, ymm11, ymm11",
            "vxorps ymm14, ymm14, ymm14", "vxorps ymm15, ymm15, ymm15",
            "2:",
            "vfmadd231ps ymm0, ymm14, ymm15", "vfmadd231ps ymm1, ymm14, ymm15", "vfmadd231ps ymm2, ymm14, ymm15",
            "vfmadd231ps ymm3, ymm14, ymm15", "vfmadd231ps ymm4, ymm14, ymm15", "vfmadd231ps ymm5, ymm14, ymm15",
            "vfmadd231ps ymm6, ymm14, ymm15", "vfmadd231ps ymm7, ymm14, ymm15", "vfmadd231ps ymm8, ymm14, ymm15",
            "vfmadd231ps ymm9, ymm14, ymm15", "vfmadd231ps ymm10, ymm14, ymm15", "vfmadd231ps ymm11, ymm14, ymm15",
            "dec {n}",
            "jnz 2b",
            n = inout(reg) iters => _,
            out("ymm0") _, out("ymm1") _, out("ymm2") _, out("ymm3") _, out("ymm4") _, out("ymm5") _,
            out("ymm6") _, out("ymm7") _, out("ymm8") _, out("ymm9") _, out("ymm10") _, out("ymm11") _,
            out("ymm14") _, out("ymm15") _,
            options(nostack, nomem),
        );
    }

    use crate::model::kernels::amx::TileConfig;

    #[repr(C, align(64))]
    struct TileData([u8; 4 * 1024]);

    /// FLOPs of one TDPBF16PS on 16×64-byte tiles: 16 × 16 × 32 multiply-adds.
    pub const FLOP_PER_TDP: f64 = 2.0 * 16.0 * 16.0 * 32.0;

    /// Four 1 KB tiles of bf16 values with magnitudes in `[0.5, 1)` from a fixed linear
    /// congruential sequence; the sign is the sequence's lowest bit, which alternates.
    pub(super) fn random_bf16_tiles() -> [u8; 4 * 1024] {
        let mut bytes = [0u8; 4 * 1024];
        let mut state: u32 = 0x2545_f491;
        for pair in bytes.chunks_exact_mut(2) {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            let magnitude = 0.5 + (state >> 9) as f32 / (1u32 << 24) as f32;
            let value = if state & 1 == 0 { magnitude } else { -magnitude };
            pair.copy_from_slice(&((value.to_bits() >> 16) as u16).to_le_bytes());
        }
        bytes
    }

    /// 2×2 register-blocked bf16 micro-kernel: per step load 2 A and 2 B tiles, 4 TDPBF16PS.
    ///
    /// # Safety
    /// The CPU must support AMX-TILE and AMX-BF16 and `kernels::amx::available()` must have
    /// succeeded in this process.
    pub unsafe fn amx_bf16_kernel(iters: u64) {
        let mut cfg = TileConfig::new();
        for t in 0..8 {
            cfg.set(t, 16, 64);
        }
        // Dense pseudo-random bf16 operands, magnitudes in [0.5, 1), none of them zero. The rate of
        // TDPBF16PS depends on the values: on all-zero tiles this loop read 6.0–6.1 TFLOP/s on
        // 2 threads, on these 4.8–5.0 in the same minutes (docs/PERFORMANCE.md, log entry 70),
        // so zero tiles would give a ceiling no real matmul reaches.
        let data = TileData(random_bf16_tiles());
        let base = data.0.as_ptr();
        asm!(
            "ldtilecfg [{cfg}]",
            "2:",
            "tileloadd tmm4, [{a0} + {stride}*1]",
            "tileloadd tmm5, [{a1} + {stride}*1]",
            "tileloadd tmm6, [{b0} + {stride}*1]",
            "tileloadd tmm7, [{b1} + {stride}*1]",
            "tdpbf16ps tmm0, tmm4, tmm6",
            "tdpbf16ps tmm1, tmm4, tmm7",
            "tdpbf16ps tmm2, tmm5, tmm6",
            "tdpbf16ps tmm3, tmm5, tmm7",
            "dec {n}",
            "jnz 2b",
            "tilerelease",
            cfg = in(reg) &cfg as *const TileConfig,
            a0 = in(reg) base,
            a1 = in(reg) base.add(1024),
            b0 = in(reg) base.add(2048),
            b1 = in(reg) base.add(3072),
            stride = in(reg) 64usize,
            n = inout(reg) iters => _,
            options(nostack),
        );
        std::hint::black_box(&data);
    }
}

/// fp32 FMA peak: AVX-512 where the CPU has it, else AVX2+FMA.
pub fn fp32_fma_peak(o: PeakOptions) -> Peak {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            fn k(n: u64) -> f64 {
                // SAFETY: avx512f was detected at run time above.
                unsafe { x86::fma_avx512(n) };
                n as f64 * x86::CHAINS * 16.0 * 2.0
            }
            let g = parallel_rate(o.threads, o.trial, o.trials, k);
            return Peak { what: "AVX-512 fp32 FMA loop (12 chains, registers only)".into(), gflops: Some(g), threads: o.threads, note: None };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            fn k(n: u64) -> f64 {
                // SAFETY: avx2 and fma were detected at run time above.
                unsafe { x86::fma_avx2(n) };
                n as f64 * x86::CHAINS * 8.0 * 2.0
            }
            let g = parallel_rate(o.threads, o.trial, o.trials, k);
            return Peak { what: "AVX2 fp32 FMA loop (12 chains, registers only)".into(), gflops: Some(g), threads: o.threads, note: None };
        }
        Peak::not_measured("fp32 FMA loop", o.threads, "the CPU has neither AVX-512F nor AVX2+FMA")
    }
    #[cfg(not(target_arch = "x86_64"))]
    Peak::not_measured("fp32 FMA loop", o.threads, "the FMA loop is written for x86-64 only")
}

/// AMX bf16 micro-kernel rate, where the CPU and the OS allow tiles.
pub fn amx_bf16_peak(o: PeakOptions) -> Peak {
    const WHAT: &str = "AMX bf16 micro-kernel (2x2 tiles, TDPBF16PS + TILELOADD from L1, random operands)";
    #[cfg(target_arch = "x86_64")]
    {
        if let Err(e) = crate::model::kernels::amx::available() {
            return Peak::not_measured(WHAT, o.threads, e);
        }
        fn k(n: u64) -> f64 {
            // SAFETY: the CPU has AMX-TILE/AMX-BF16 and the OS granted the tile state (checked above).
            unsafe { x86::amx_bf16_kernel(n) };
            n as f64 * 4.0 * x86::FLOP_PER_TDP
        }
        let g = parallel_rate(o.threads, o.trial, o.trials, k);
        Peak { what: WHAT.into(), gflops: Some(g), threads: o.threads, note: None }
    }
    #[cfg(not(target_arch = "x86_64"))]
    Peak::not_measured(WHAT, o.threads, "AMX exists only on x86-64")
}

/// candle f32 matmul of two `n×n` matrices on the CPU (threads: candle's pool, sized by
/// `RAYON_NUM_THREADS`/`CANDLE_NUM_THREADS`, see `model::kernels::threads`).
pub fn candle_matmul_peak(o: PeakOptions) -> Peak {
    let n = o.matmul_size.max(16);
    let what = format!("candle f32 matmul {n}x{n}x{n}");
    let run = || -> candle_core::Result<f64> {
        let dev = candle_core::Device::Cpu;
        let a = candle_core::Tensor::randn(0f32, 1.0, (n, n), &dev)?;
        let b = candle_core::Tensor::randn(0f32, 1.0, (n, n), &dev)?;
        a.matmul(&b)?; // warm-up: page in, spin up the pool
        let flop = 2.0 * (n as f64).powi(3);
        let mut best = 0.0f64;
        let started = Instant::now();
        let mut k = 0;
        while k < o.trials.max(1) || started.elapsed() < o.trial {
            let t = Instant::now();
            let c = a.matmul(&b)?;
            std::hint::black_box(&c);
            best = best.max(flop / t.elapsed().as_secs_f64() / 1e9);
            k += 1;
            if k >= 50 {
                break;
            }
        }
        Ok(best)
    };
    match run() {
        Ok(g) => Peak { what, gflops: Some(g), threads: o.threads, note: None },
        Err(e) => Peak::not_measured(&what, o.threads, format!("candle matmul failed: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quick() -> PeakOptions {
        PeakOptions { threads: 1, trial: Duration::from_millis(10), trials: 1, matmul_size: 64 }
    }

    #[test]
    fn the_fma_peak_is_measured_on_x86_64_and_positive() {
        let p = fp32_fma_peak(quick());
        if cfg!(target_arch = "x86_64") && std::arch::is_x86_feature_detected!("avx2") {
            let g = p.gflops.expect("measured");
            // Any x86-64 with AVX2 does ≥ 1 GFLOP/s and no core does 10 TFLOP/s of fp32.
            assert!(g > 1.0 && g < 10_000.0, "{p:?}");
        } else {
            assert!(p.gflops.is_none() && p.note.is_some());
        }
    }

    #[test]
    fn amx_is_measured_or_says_why_not() {
        let p = amx_bf16_peak(quick());
        match p.gflops {
            Some(g) => assert!(g > 1.0 && p.note.is_none(), "{p:?}"),
            None => assert!(!p.note.as_deref().unwrap_or("").is_empty(), "{p:?}"),
        }
    }

    /// The AMX ceiling is measured on values a matmul could hold, not on zeros (which run faster).
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn the_amx_tiles_hold_dense_non_zero_values() {
        let bytes = x86::random_bf16_tiles();
        let values: Vec<f32> = bytes.chunks_exact(2).map(|p| f32::from_bits((u16::from_le_bytes([p[0], p[1]]) as u32) << 16)).collect();
        assert!(values.iter().all(|v| (0.5..=1.0).contains(&v.abs())), "a value outside ±[0.5, 1]");
        let negative = values.iter().filter(|v| **v < 0.0).count();
        assert!((values.len() / 3..2 * values.len() / 3).contains(&negative), "{negative} of {} negative", values.len());
        assert_eq!(bytes, x86::random_bf16_tiles(), "the same tiles every run");
    }

    #[test]
    fn candle_matmul_rate_is_positive() {
        let p = candle_matmul_peak(quick());
        assert!(p.gflops.unwrap() > 0.0, "{p:?}");
    }
}
