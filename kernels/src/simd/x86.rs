//! x86-64 tiers: AVX2 + FMA (8 lanes) and AVX-512F (16 lanes).

use std::arch::x86_64::*;

use super::{ConvJob, CostRow, Kernels, Portable, Simd, SplatJob, UpRow};
use crate::Isa;

/// Token for AVX2 + FMA; only constructed inside `#[target_feature(enable = "avx2,fma")]`
/// functions, which are only called after the features were detected.
#[derive(Clone, Copy)]
pub(crate) struct Avx2(());

/// Token for AVX-512F; only constructed inside `#[target_feature(enable = "avx512f")]`
/// functions, which are only called after the feature was detected.
#[derive(Clone, Copy)]
pub(crate) struct Avx512(());

impl Simd for Avx2 {
    const LANES: usize = 8;
    type V = __m256;
    #[inline(always)]
    fn splat(self, x: f32) -> __m256 {
        // SAFETY: an `Avx2` token exists only where AVX2 and FMA are available.
        unsafe { _mm256_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> __m256 {
        // SAFETY: caller guarantees 8 readable f32; AVX available (token).
        unsafe { _mm256_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: __m256) {
        // SAFETY: caller guarantees 8 writable f32; AVX available (token).
        unsafe { _mm256_storeu_ps(p, v) }
    }
    #[inline(always)]
    fn add(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_div_ps(a, b) }
    }
    #[inline(always)]
    fn max(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_max_ps(a, b) }
    }
    #[inline(always)]
    fn min(self, a: __m256, b: __m256) -> __m256 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_min_ps(a, b) }
    }
    #[inline(always)]
    fn fma(self, a: __m256, b: __m256, c: __m256) -> __m256 {
        // SAFETY: FMA available (token).
        unsafe { _mm256_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn round(self, a: __m256) -> __m256 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a) }
    }
    #[inline(always)]
    fn pow2i(self, n: __m256) -> __m256 {
        // SAFETY: AVX2 available (token).
        unsafe {
            let i = _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127));
            _mm256_castsi256_ps(_mm256_slli_epi32::<23>(i))
        }
    }
    #[inline(always)]
    fn hmax(self, a: __m256) -> f32 {
        // SAFETY: AVX available (token).
        unsafe {
            let m = _mm_max_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
            let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
            let m = _mm_max_ss(m, _mm_shuffle_ps::<0b01>(m, m));
            _mm_cvtss_f32(m)
        }
    }
    #[inline(always)]
    fn hsum(self, a: __m256) -> f32 {
        // SAFETY: AVX available (token).
        unsafe {
            let m = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
            let m = _mm_add_ps(m, _mm_movehl_ps(m, m));
            let m = _mm_add_ss(m, _mm_shuffle_ps::<0b01>(m, m));
            _mm_cvtss_f32(m)
        }
    }
    #[inline(always)]
    fn eq_mask(self, a: __m256, x: f32) -> u32 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_EQ_OQ>(a, _mm256_set1_ps(x))) as u32 }
    }
    #[inline(always)]
    fn floor(self, a: __m256) -> __m256 {
        // SAFETY: AVX available (token).
        unsafe { _mm256_floor_ps(a) }
    }
    #[inline(always)]
    fn set_lanes(self, a: __m256, mask: u32, x: f32) -> __m256 {
        // SAFETY: AVX2 available (token).
        unsafe {
            let bits = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
            let sel = _mm256_and_si256(_mm256_set1_epi32(mask as i32), bits);
            let sel = _mm256_castsi256_ps(_mm256_cmpeq_epi32(sel, bits));
            _mm256_blendv_ps(a, _mm256_set1_ps(x), sel)
        }
    }
    #[inline(always)]
    fn add_where_eq(self, acc: __m256, a: __m256, b: __m256, x: __m256) -> __m256 {
        // SAFETY: AVX available (token). Blending after the add keeps the other lanes' bits.
        unsafe {
            _mm256_blendv_ps(
                acc,
                _mm256_add_ps(acc, x),
                _mm256_cmp_ps::<_CMP_EQ_OQ>(a, b),
            )
        }
    }
}

impl Simd for Avx512 {
    const LANES: usize = 16;
    type V = __m512;
    #[inline(always)]
    fn splat(self, x: f32) -> __m512 {
        // SAFETY: an `Avx512` token exists only where AVX-512F is available.
        unsafe { _mm512_set1_ps(x) }
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> __m512 {
        // SAFETY: caller guarantees 16 readable f32; AVX-512F available (token).
        unsafe { _mm512_loadu_ps(p) }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: __m512) {
        // SAFETY: caller guarantees 16 writable f32; AVX-512F available (token).
        unsafe { _mm512_storeu_ps(p, v) }
    }
    #[inline(always)]
    fn add(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_add_ps(a, b) }
    }
    #[inline(always)]
    fn sub(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_sub_ps(a, b) }
    }
    #[inline(always)]
    fn mul(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_mul_ps(a, b) }
    }
    #[inline(always)]
    fn div(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_div_ps(a, b) }
    }
    #[inline(always)]
    fn max(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_max_ps(a, b) }
    }
    #[inline(always)]
    fn min(self, a: __m512, b: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_min_ps(a, b) }
    }
    #[inline(always)]
    fn fma(self, a: __m512, b: __m512, c: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_fmadd_ps(a, b, c) }
    }
    #[inline(always)]
    fn round(self, a: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(a) }
    }
    #[inline(always)]
    fn pow2i(self, n: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe {
            let i = _mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127));
            _mm512_castsi512_ps(_mm512_slli_epi32::<23>(i))
        }
    }
    #[inline(always)]
    fn hmax(self, a: __m512) -> f32 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_reduce_max_ps(a) }
    }
    #[inline(always)]
    fn hsum(self, a: __m512) -> f32 {
        // Halves, then quarters, then pairs (what `_mm512_reduce_add_ps` does, written out so
        // that it inlines: the intrinsic stays an out-of-line call here).
        // SAFETY: AVX-512F available (token); AVX and SSE are implied by it.
        unsafe {
            let lo = _mm512_castps512_ps256(a);
            let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(a)));
            let h = _mm256_add_ps(lo, hi);
            let m = _mm_add_ps(_mm256_castps256_ps128(h), _mm256_extractf128_ps::<1>(h));
            let m = _mm_add_ps(m, _mm_movehl_ps(m, m));
            let m = _mm_add_ss(m, _mm_shuffle_ps::<0b01>(m, m));
            _mm_cvtss_f32(m)
        }
    }
    #[inline(always)]
    fn eq_mask(self, a: __m512, x: f32) -> u32 {
        // SAFETY: AVX-512F available (token).
        unsafe { u32::from(_mm512_cmpeq_ps_mask(a, _mm512_set1_ps(x))) }
    }
    #[inline(always)]
    fn floor(self, a: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(a) }
    }
    #[inline(always)]
    fn set_lanes(self, a: __m512, mask: u32, x: f32) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_mask_mov_ps(a, mask as u16, _mm512_set1_ps(x)) }
    }
    #[inline(always)]
    fn add_where_eq(self, acc: __m512, a: __m512, b: __m512, x: __m512) -> __m512 {
        // SAFETY: AVX-512F available (token).
        unsafe { _mm512_mask_add_ps(acc, _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(a, b), acc, x) }
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn conv_rows_avx2_tf(job: &ConvJob<'_>, oy0: usize, out: &mut [f32]) {
    // SAFETY: caller checked the job; this function runs with AVX2+FMA enabled.
    unsafe { super::conv_rows::<Avx2, 2, 8, 6, 4, 3>(Avx2(()), job, oy0, out) }
}

#[target_feature(enable = "avx512f")]
unsafe fn conv_rows_avx512_tf(job: &ConvJob<'_>, oy0: usize, out: &mut [f32]) {
    // SAFETY: caller checked the job; this function runs with AVX-512F enabled.
    unsafe { super::conv_rows::<Avx512, 4, 12, 12, 8, 6>(Avx512(()), job, oy0, out) }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn cost_row_avx2_tf(row: &CostRow<'_>, c: &mut [f32], d: &mut [f32]) {
    // SAFETY: caller checked the row; AVX2+FMA enabled.
    unsafe { super::cost_row(Avx2(()), row, c, d) }
}

#[target_feature(enable = "avx512f")]
unsafe fn cost_row_avx512_tf(row: &CostRow<'_>, c: &mut [f32], d: &mut [f32]) {
    // SAFETY: caller checked the row; AVX-512F enabled.
    unsafe { super::cost_row(Avx512(()), row, c, d) }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn upsample_row_avx2_tf(row: &UpRow<'_>, out: &mut [f32]) {
    // SAFETY: caller checked the row; AVX2+FMA enabled.
    unsafe { super::upsample_row(Avx2(()), row, out) }
}

#[target_feature(enable = "avx512f")]
unsafe fn upsample_row_avx512_tf(row: &UpRow<'_>, out: &mut [f32]) {
    // SAFETY: caller checked the row; AVX-512F enabled.
    unsafe { super::upsample_row(Avx512(()), row, out) }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn splat_avx2_tf(job: &SplatJob<'_>, out: &mut [f32]) {
    // SAFETY: caller checked the job; AVX2+FMA enabled.
    unsafe { super::splat_rows(Avx2(()), job, out) }
}

#[target_feature(enable = "avx512f")]
unsafe fn splat_avx512_tf(job: &SplatJob<'_>, out: &mut [f32]) {
    // SAFETY: caller checked the job; AVX-512F enabled.
    unsafe { super::splat_rows(Avx512(()), job, out) }
}

fn splat_avx2(job: &SplatJob<'_>, out: &mut [f32]) {
    job.check(out);
    // SAFETY: only reachable after AVX2+FMA detection; `check` passed.
    unsafe { splat_avx2_tf(job, out) }
}

fn splat_avx512(job: &SplatJob<'_>, out: &mut [f32]) {
    job.check(out);
    // SAFETY: only reachable after AVX-512F detection; `check` passed.
    unsafe { splat_avx512_tf(job, out) }
}

#[target_feature(enable = "avx2,fma")]
fn exp_slice_avx2_tf(values: &mut [f32]) {
    super::exp_slice_generic(Avx2(()), values);
}

#[target_feature(enable = "avx512f")]
fn exp_slice_avx512_tf(values: &mut [f32]) {
    super::exp_slice_generic(Avx512(()), values);
}

fn conv_rows_avx2(job: &ConvJob<'_>, oy0: usize, out: &mut [f32]) {
    job.check(oy0, out);
    // SAFETY: this function is only reachable through `avx2_kernels`, which `Kernels::new`
    // calls only after detecting AVX2 and FMA; `check` passed.
    unsafe { conv_rows_avx2_tf(job, oy0, out) }
}

fn conv_rows_avx512(job: &ConvJob<'_>, oy0: usize, out: &mut [f32]) {
    job.check(oy0, out);
    // SAFETY: only reachable through `avx512_kernels`, built after detecting AVX-512F; `check`
    // passed.
    unsafe { conv_rows_avx512_tf(job, oy0, out) }
}

fn cost_row_avx2(row: &CostRow<'_>, c: &mut [f32], d: &mut [f32]) {
    row.check(c, d);
    // SAFETY: only reachable after AVX2+FMA detection; `check` passed.
    unsafe { cost_row_avx2_tf(row, c, d) }
}

fn cost_row_avx512(row: &CostRow<'_>, c: &mut [f32], d: &mut [f32]) {
    row.check(c, d);
    // SAFETY: only reachable after AVX-512F detection; `check` passed.
    unsafe { cost_row_avx512_tf(row, c, d) }
}

fn upsample_row_avx2(row: &UpRow<'_>, out: &mut [f32]) {
    row.check(out);
    // SAFETY: only reachable after AVX2+FMA detection; `check` passed.
    unsafe { upsample_row_avx2_tf(row, out) }
}

fn upsample_row_avx512(row: &UpRow<'_>, out: &mut [f32]) {
    row.check(out);
    // SAFETY: only reachable after AVX-512F detection; `check` passed.
    unsafe { upsample_row_avx512_tf(row, out) }
}

/// The AVX2+FMA table. Call only after detecting AVX2 and FMA.
pub(super) fn avx2_kernels() -> Kernels {
    Kernels {
        isa: Isa::Avx2Fma,
        conv_rows: conv_rows_avx2,
        cost_row: cost_row_avx2,
        upsample_row: upsample_row_avx2,
        splat: splat_avx2,
    }
}

/// The AVX-512F table. Call only after detecting AVX-512F.
pub(super) fn avx512_kernels() -> Kernels {
    Kernels {
        isa: Isa::Avx512,
        conv_rows: conv_rows_avx512,
        cost_row: cost_row_avx512,
        upsample_row: upsample_row_avx512,
        splat: splat_avx512,
    }
}

/// `exp` with the vector code of `isa` (which the caller checked is available).
pub(super) fn exp_slice(isa: Isa, values: &mut [f32]) {
    match isa {
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx512 => unsafe { exp_slice_avx512_tf(values) },
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx2Fma => unsafe { exp_slice_avx2_tf(values) },
        Isa::Scalar => super::exp_slice_generic(Portable, values),
    }
}

#[target_feature(enable = "avx2,fma")]
fn jpeg_strip_avx2_tf(job: &mut crate::jpeg::StripJob<'_>) {
    crate::jpeg::encode_strip(job);
}

#[target_feature(enable = "avx512f")]
fn jpeg_strip_avx512_tf(job: &mut crate::jpeg::StripJob<'_>) {
    crate::jpeg::encode_strip(job);
}

/// One JPEG strip compiled for `isa` (which the caller checked is available).
pub(super) fn jpeg_strip(isa: Isa, job: &mut crate::jpeg::StripJob<'_>) {
    match isa {
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx512 => unsafe { jpeg_strip_avx512_tf(job) },
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx2Fma => unsafe { jpeg_strip_avx2_tf(job) },
        Isa::Scalar => crate::jpeg::encode_strip(job),
    }
}

#[target_feature(enable = "avx2,fma")]
fn map_job_avx2_tf(job: &mut crate::maps::MapJob<'_>) {
    crate::maps::run_job(job);
}

#[target_feature(enable = "avx512f")]
fn map_job_avx512_tf(job: &mut crate::maps::MapJob<'_>) {
    crate::maps::run_job(job);
}

/// One map computation compiled for `isa` (which the caller checked is available).
pub(super) fn map_job(isa: Isa, job: &mut crate::maps::MapJob<'_>) {
    match isa {
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx512 => unsafe { map_job_avx512_tf(job) },
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx2Fma => unsafe { map_job_avx2_tf(job) },
        Isa::Scalar => crate::maps::run_job(job),
    }
}

#[target_feature(enable = "avx2,fma")]
fn fma_avx2_tf(rounds: usize) -> f32 {
    super::fma_chains(Avx2(()), rounds)
}

#[target_feature(enable = "avx512f")]
fn fma_avx512_tf(rounds: usize) -> f32 {
    super::fma_chains(Avx512(()), rounds)
}

/// The FMA probe with the vector code of `isa` (which the caller checked is available).
pub(super) fn fma_peak(isa: Isa, rounds: usize) -> Option<f32> {
    match isa {
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx512 => Some(unsafe { fma_avx512_tf(rounds) }),
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx2Fma => Some(unsafe { fma_avx2_tf(rounds) }),
        Isa::Scalar => None,
    }
}
