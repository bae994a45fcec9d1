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
    crate::jpeg::encode_strip(Avx2(()), job);
}

/// As `jpeg_strip_avx2_tf` with BMI1/BMI2/LZCNT: the bit packer's variable shifts become
/// single-µop `shlx`/`shrx` and the magnitude categories `lzcnt` (about 6% of an encoding).
#[target_feature(enable = "avx2,fma,bmi1,bmi2,lzcnt")]
fn jpeg_strip_avx2_bmi_tf(job: &mut crate::jpeg::StripJob<'_>) {
    crate::jpeg::encode_strip(Avx2(()), job);
}

// AVX-512F implies AVX2 and FMA: the 8-wide block transform is the AVX2 one (a block is one
// 256-bit register per row), with the rest of the strip compiled for AVX-512.
#[target_feature(enable = "avx512f")]
fn jpeg_strip_avx512_tf(job: &mut crate::jpeg::StripJob<'_>) {
    crate::jpeg::encode_strip(Avx2(()), job);
}

#[target_feature(enable = "avx512f,bmi1,bmi2,lzcnt")]
fn jpeg_strip_avx512_bmi_tf(job: &mut crate::jpeg::StripJob<'_>) {
    crate::jpeg::encode_strip(Avx2(()), job);
}

/// Whether the CPU has the bit-manipulation extensions every AVX2 CPU has in practice (but a
/// virtual machine may hide).
fn has_bmi() -> bool {
    is_x86_feature_detected!("bmi1")
        && is_x86_feature_detected!("bmi2")
        && is_x86_feature_detected!("lzcnt")
}

/// One JPEG strip compiled for `isa` (which the caller checked is available).
pub(super) fn jpeg_strip(isa: Isa, job: &mut crate::jpeg::StripJob<'_>) {
    match isa {
        // SAFETY: the caller checked `isa.is_available()`; `has_bmi` checked the rest.
        Isa::Avx512 if has_bmi() => unsafe { jpeg_strip_avx512_bmi_tf(job) },
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx512 => unsafe { jpeg_strip_avx512_tf(job) },
        // SAFETY: the caller checked `isa.is_available()`; `has_bmi` checked the rest.
        Isa::Avx2Fma if has_bmi() => unsafe { jpeg_strip_avx2_bmi_tf(job) },
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx2Fma => unsafe { jpeg_strip_avx2_tf(job) },
        Isa::Scalar => crate::jpeg::encode_strip(crate::jpeg::ArrayTransform, job),
    }
}

#[cfg(any(test, feature = "reference"))]
#[target_feature(enable = "avx2,fma")]
fn jpeg_block_avx2_tf(
    block: &[f32; 64],
    tables: &crate::jpeg::ComponentTables,
    zz: &mut [i32; 64],
) {
    crate::jpeg::BlockTransform::transform(Avx2(()), block, 8, 0, 0, tables, zz);
}

/// One block through the transform of `isa`'s strips (which the caller checked is available).
#[cfg(any(test, feature = "reference"))]
pub(super) fn jpeg_block(
    isa: Isa,
    block: &[f32; 64],
    tables: &crate::jpeg::ComponentTables,
    zz: &mut [i32; 64],
) {
    match isa {
        // SAFETY: the caller checked `isa.is_available()`; both tiers use the AVX2 transform.
        Isa::Avx512 | Isa::Avx2Fma => unsafe { jpeg_block_avx2_tf(block, tables, zz) },
        Isa::Scalar => crate::jpeg::transform(block, tables, zz),
    }
}

/// One pass of the AAN DCT down eight rows of eight lanes (the same operations, in the same
/// order, as `crate::jpeg::aan_columns`, so the results are bit-identical).
#[inline(always)]
fn aan_pass(d: [__m256; 8]) -> [__m256; 8] {
    const C4: f32 = std::f32::consts::FRAC_1_SQRT_2;
    const C6: f32 = 0.382_683_43;
    const C2_MINUS_C6: f32 = 0.541_196_1;
    const C2_PLUS_C6: f32 = 1.306_562_9;
    // SAFETY: only reached from functions compiled with AVX2 (the `Avx2` token's contract).
    unsafe {
        let add = |a, b| _mm256_add_ps(a, b);
        let sub = |a, b| _mm256_sub_ps(a, b);
        let mul = |a, b| _mm256_mul_ps(a, b);
        let s07 = add(d[0], d[7]);
        let t07 = sub(d[0], d[7]);
        let s16 = add(d[1], d[6]);
        let t16 = sub(d[1], d[6]);
        let s25 = add(d[2], d[5]);
        let t25 = sub(d[2], d[5]);
        let s34 = add(d[3], d[4]);
        let t34 = sub(d[3], d[4]);
        let e0 = add(s07, s34);
        let e3 = sub(s07, s34);
        let e1 = add(s16, s25);
        let e2 = sub(s16, s25);
        let z1 = mul(add(e2, e3), _mm256_set1_ps(C4));
        let o0 = add(t34, t25);
        let o1 = add(t25, t16);
        let o2 = add(t16, t07);
        let z5 = mul(sub(o0, o2), _mm256_set1_ps(C6));
        let z2 = add(mul(_mm256_set1_ps(C2_MINUS_C6), o0), z5);
        let z4 = add(mul(_mm256_set1_ps(C2_PLUS_C6), o2), z5);
        let z3 = mul(o1, _mm256_set1_ps(C4));
        let z11 = add(t07, z3);
        let z13 = sub(t07, z3);
        [
            add(e0, e1),
            add(z11, z4),
            add(e3, z1),
            sub(z13, z2),
            sub(e0, e1),
            add(z13, z2),
            sub(e3, z1),
            sub(z11, z4),
        ]
    }
}

/// Transposes an 8x8 block held as eight rows.
#[inline(always)]
fn transpose8(r: [__m256; 8]) -> [__m256; 8] {
    // SAFETY: only reached from functions compiled with AVX2 (the `Avx2` token's contract).
    unsafe {
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        let t4 = _mm256_unpacklo_ps(r[4], r[5]);
        let t5 = _mm256_unpackhi_ps(r[4], r[5]);
        let t6 = _mm256_unpacklo_ps(r[6], r[7]);
        let t7 = _mm256_unpackhi_ps(r[6], r[7]);
        let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
        let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
        let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
        let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
        let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
        let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
        let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
        let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
        [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ]
    }
}

impl crate::jpeg::BlockTransform for Avx2 {
    #[inline(always)]
    fn transform(
        self,
        rows: &[f32],
        row_len: usize,
        row0: usize,
        col0: usize,
        tables: &crate::jpeg::ComponentTables,
        zz: &mut [i32; 64],
    ) {
        let first = row0 * row_len + col0;
        assert!(
            col0 + 8 <= row_len && first + 7 * row_len + 8 <= rows.len(),
            "JPEG block at row {row0}, column {col0} is outside rows of {row_len} x {}",
            rows.len() / row_len.max(1)
        );
        // SAFETY: the assertion keeps every row's eight samples inside `rows`; AVX2 is available
        // (token). `_mm256_cvtps_epi32` rounds to nearest, ties to even (the default MXCSR mode),
        // as `crate::jpeg::round_to_i32` does.
        unsafe {
            let p = rows.as_ptr().add(first);
            let d: [__m256; 8] = std::array::from_fn(|r| _mm256_loadu_ps(p.add(r * row_len)));
            let t = aan_pass(transpose8(aan_pass(d)));
            let mut q = [0i32; 64];
            for (u, v) in t.iter().enumerate() {
                let scale = _mm256_loadu_ps(tables.scale.as_ptr().add(u * 8));
                let rounded = _mm256_cvtps_epi32(_mm256_mul_ps(*v, scale));
                _mm256_storeu_si256(q.as_mut_ptr().add(u * 8).cast(), rounded);
            }
            crate::jpeg::zigzag_from_dct(&q, zz);
        }
    }
}

/// Copies `src` into `dst` (the shorter length): plain copies up to the first `BLOCK`-byte
/// boundary of `dst` and after the last whole block, `stream_block(src, dst)` for each
/// `BLOCK`-byte block in between (an unaligned load and an aligned non-temporal store), then a
/// store fence, which orders those stores before whatever publishes the buffer.
#[inline(always)]
fn stream_copy_blocks<const BLOCK: usize>(
    src: &[u8],
    dst: &mut [u8],
    stream_block: impl Fn(*const u8, *mut u8),
) {
    let len = src.len().min(dst.len());
    let head = dst.as_ptr().align_offset(BLOCK).min(len);
    dst[..head].copy_from_slice(&src[..head]);
    let body = (len - head) / BLOCK * BLOCK;
    let (s, d) = (src[head..].as_ptr(), dst[head..].as_mut_ptr());
    for offset in (0..body).step_by(BLOCK) {
        // SAFETY: `head + body <= len`, so the block at `offset` lies inside both slices.
        stream_block(unsafe { s.add(offset) }, unsafe { d.add(offset) });
    }
    // SAFETY: SSE is part of x86-64.
    unsafe { _mm_sfence() };
    dst[head + body..len].copy_from_slice(&src[head + body..len]);
}

#[target_feature(enable = "avx2")]
fn stream_copy_avx2_tf(src: &[u8], dst: &mut [u8]) {
    // SAFETY: `stream_copy_blocks` passes 32 readable bytes at `s` and 32 writable bytes at
    // `d`, 32-byte aligned (as `_mm256_stream_si256` requires); AVX2 is enabled here.
    stream_copy_blocks::<32>(src, dst, |s, d| unsafe {
        _mm256_stream_si256(d.cast(), _mm256_loadu_si256(s.cast()));
    });
}

#[target_feature(enable = "avx512f")]
fn stream_copy_avx512_tf(src: &[u8], dst: &mut [u8]) {
    // SAFETY: `stream_copy_blocks` passes 64 readable bytes at `s` and 64 writable bytes at
    // `d`, 64-byte aligned (as `_mm512_stream_si512` requires); AVX-512F is enabled here.
    stream_copy_blocks::<64>(src, dst, |s, d| unsafe {
        _mm512_stream_si512(d.cast(), _mm512_loadu_si512(s.cast()));
    });
}

/// A copy with `isa`'s non-temporal stores (which the caller checked is available).
pub(super) fn stream_copy(isa: Isa, src: &[u8], dst: &mut [u8]) {
    match isa {
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx512 => unsafe { stream_copy_avx512_tf(src, dst) },
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx2Fma => unsafe { stream_copy_avx2_tf(src, dst) },
        Isa::Scalar => dst.copy_from_slice(src),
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
fn reproject_job_avx2_tf(job: &mut crate::reproject::ReprojectJob<'_>) {
    crate::reproject::run_job(job);
}

#[target_feature(enable = "avx512f")]
fn reproject_job_avx512_tf(job: &mut crate::reproject::ReprojectJob<'_>) {
    crate::reproject::run_job(job);
}

/// One reprojection compiled for `isa` (which the caller checked is available).
pub(super) fn reproject_job(isa: Isa, job: &mut crate::reproject::ReprojectJob<'_>) {
    match isa {
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx512 => unsafe { reproject_job_avx512_tf(job) },
        // SAFETY: the caller checked `isa.is_available()`.
        Isa::Avx2Fma => unsafe { reproject_job_avx2_tf(job) },
        Isa::Scalar => crate::reproject::run_job(job),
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
