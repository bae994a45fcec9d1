//! The block transform of the x86 tiers in AVX2 intrinsics: eight rows of eight lanes and a
//! register transpose, the same operations in the same order as the portable transform.
#![expect(
    unsafe_code,
    reason = "AVX2 intrinsics and unaligned loads/stores of the block"
)]

use std::arch::x86_64::*;

use super::{BlockTransform, ComponentTables};
use crate::simd::{Avx2, Avx512};

/// One pass of the AAN DCT down eight rows of eight lanes (the same operations, in the same
/// order, as `super::aan_columns`, so the results are bit-identical).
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

impl BlockTransform for Avx2 {
    #[inline(always)]
    fn transform(
        self,
        rows: &[f32],
        row_len: usize,
        row0: usize,
        col0: usize,
        tables: &ComponentTables,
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
        // as `super::round_to_i32` does.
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
            super::zigzag_from_dct(&q, zz);
        }
    }
}

/// AVX-512F implies AVX2 and FMA: a block is one 256-bit register per row on both tiers.
impl BlockTransform for Avx512 {
    #[inline(always)]
    fn transform(
        self,
        rows: &[f32],
        row_len: usize,
        row0: usize,
        col0: usize,
        tables: &ComponentTables,
        zz: &mut [i32; 64],
    ) {
        self.avx2().transform(rows, row_len, row0, col0, tables, zz);
    }
}
