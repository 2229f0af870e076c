//! Run-time choice of vector width for our element-wise loops. The crate is built for the
//! x86-64 baseline (SSE2), so a loop compiled only that way leaves AVX-512 unused; each loop
//! below is compiled three times (AVX-512, AVX2+FMA, baseline) and picked by CPU detection.
//! The GEMM does its own dispatch (the `gemm` crate with `x86-v4`).

use std::sync::OnceLock;

/// The widest instruction set this CPU offers among those we compile for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SimdLevel {
    Avx512,
    Avx2,
    Baseline,
}

pub fn simd_level() -> SimdLevel {
    static LEVEL: OnceLock<SimdLevel> = OnceLock::new();
    *LEVEL.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return SimdLevel::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                return SimdLevel::Avx2;
            }
        }
        SimdLevel::Baseline
    })
}

/// `simd_fn! { pub fn name(args) { body } }`: `name` runs `body` compiled for the widest
/// available instruction set. The body must be safe code; only the dispatch is unsafe (sound
/// because each variant is called only after its features were detected).
macro_rules! simd_fn {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) {
            #[inline(always)]
            fn body($($arg: $ty),*) $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
                unsafe fn avx512($($arg: $ty),*) { body($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { body($($arg),*) }
                match $crate::model::kernels::simd::simd_level() {
                    // SAFETY: the CPU has the features these variants were compiled for.
                    $crate::model::kernels::simd::SimdLevel::Avx512 => return unsafe { avx512($($arg),*) },
                    $crate::model::kernels::simd::SimdLevel::Avx2 => return unsafe { avx2($($arg),*) },
                    $crate::model::kernels::simd::SimdLevel::Baseline => {}
                }
            }
            body($($arg),*)
        }
    };
}
pub(crate) use simd_fn;
