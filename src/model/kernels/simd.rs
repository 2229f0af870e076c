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

/// Sixteen f32 lanes, the channel tile of every f32 kernel: one `__m512` with AVX-512, two
/// `__m256` with AVX2 (`Ymm2`). The Winograd transforms and the direct conv's epilogue are
/// written once over this and compiled per instruction set by a `#[target_feature]` caller;
/// every method is `#[inline(always)]` so it is inlined into that caller and takes its features.
///
/// # Safety
/// Every method may only run where the CPU has the instruction set of the implementation;
/// `load`/`store` pointers must be valid for 16 values.
#[cfg(target_arch = "x86_64")]
pub(crate) trait Lanes16: Copy {
    unsafe fn zero() -> Self;
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(p: *mut f32, v: Self);
    unsafe fn splat(x: f32) -> Self;
    unsafe fn add(a: Self, b: Self) -> Self;
    unsafe fn sub(a: Self, b: Self) -> Self;
    unsafe fn max(a: Self, b: Self) -> Self;
    /// `a·b + c`, fused.
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self;
}

#[cfg(target_arch = "x86_64")]
impl Lanes16 for std::arch::x86_64::__m512 {
    #[inline(always)]
    unsafe fn zero() -> Self {
        unsafe { std::arch::x86_64::_mm512_setzero_ps() }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        unsafe { std::arch::x86_64::_mm512_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: Self) {
        unsafe { std::arch::x86_64::_mm512_storeu_ps(p, v) }
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        unsafe { std::arch::x86_64::_mm512_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn add(a: Self, b: Self) -> Self {
        unsafe { std::arch::x86_64::_mm512_add_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn sub(a: Self, b: Self) -> Self {
        unsafe { std::arch::x86_64::_mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn max(a: Self, b: Self) -> Self {
        unsafe { std::arch::x86_64::_mm512_max_ps(a, b) }
    }
    #[inline(always)]
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self {
        unsafe { std::arch::x86_64::_mm512_fmadd_ps(a, b, c) }
    }
}

/// Sixteen lanes as two AVX2 vectors (channels 0–7, 8–15).
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
#[repr(transparent)]
pub(crate) struct Ymm2(pub(crate) [std::arch::x86_64::__m256; 2]);

#[cfg(target_arch = "x86_64")]
impl Lanes16 for Ymm2 {
    #[inline(always)]
    unsafe fn zero() -> Self {
        unsafe { Self([std::arch::x86_64::_mm256_setzero_ps(); 2]) }
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        use std::arch::x86_64::_mm256_loadu_ps;
        unsafe { Self([_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))]) }
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: Self) {
        use std::arch::x86_64::_mm256_storeu_ps;
        unsafe {
            _mm256_storeu_ps(p, v.0[0]);
            _mm256_storeu_ps(p.add(8), v.0[1]);
        }
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        unsafe { Self([std::arch::x86_64::_mm256_set1_ps(x); 2]) }
    }
    #[inline(always)]
    unsafe fn add(a: Self, b: Self) -> Self {
        use std::arch::x86_64::_mm256_add_ps;
        unsafe { Self([_mm256_add_ps(a.0[0], b.0[0]), _mm256_add_ps(a.0[1], b.0[1])]) }
    }
    #[inline(always)]
    unsafe fn sub(a: Self, b: Self) -> Self {
        use std::arch::x86_64::_mm256_sub_ps;
        unsafe { Self([_mm256_sub_ps(a.0[0], b.0[0]), _mm256_sub_ps(a.0[1], b.0[1])]) }
    }
    #[inline(always)]
    unsafe fn max(a: Self, b: Self) -> Self {
        use std::arch::x86_64::_mm256_max_ps;
        unsafe { Self([_mm256_max_ps(a.0[0], b.0[0]), _mm256_max_ps(a.0[1], b.0[1])]) }
    }
    #[inline(always)]
    unsafe fn mul_add(a: Self, b: Self, c: Self) -> Self {
        use std::arch::x86_64::_mm256_fmadd_ps;
        unsafe { Self([_mm256_fmadd_ps(a.0[0], b.0[0], c.0[0]), _mm256_fmadd_ps(a.0[1], b.0[1], c.0[1])]) }
    }
}
