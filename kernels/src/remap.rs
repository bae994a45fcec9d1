//! The fixed-point bilinear remap of 8-bit images (`crate::rectify::RemapPlan`): a portable
//! kernel and an AVX2 one (gathers of the four taps, `vpmaddwd` of tap pairs with their i16
//! weights), which the AVX-512 tier runs too. Both compute exactly
//! `out = (w_tl·tl + w_tr·tr + w_bl·bl + w_br·br + 2^14) >> 15` per channel.
#![expect(
    unsafe_code,
    reason = "AVX2 gathers and unaligned loads/stores of the remap"
)]

#[cfg(target_arch = "x86_64")]
use crate::simd::{Avx2, Avx512};
use crate::simd::{Portable, dispatch};

/// Rows of a remap as the kernels receive them; the plan made every offset and weight.
pub(crate) struct RemapJob<'a> {
    /// The source image's bytes.
    pub src: &'a [u8],
    pub row_stride_bytes: usize,
    /// Bytes per pixel: 1 or 3.
    pub channels: usize,
    /// Per output pixel, the byte offset of its block's top-left tap; the block's four taps lie
    /// inside `src`.
    pub offsets: &'a [u32],
    pub top_weights: &'a [u32],
    pub bottom_weights: &'a [u32],
}

impl RemapJob<'_> {
    /// Panics unless every tap of every block lies inside `src` and `out` holds one pixel per
    /// offset: the contract the kernels' unchecked loads rely on.
    fn check(&self, out: &[u8]) {
        let c = self.channels;
        assert!(c == 1 || c == 3, "remap of {c} channels");
        assert_eq!(out.len(), self.offsets.len() * c, "remap output length");
        assert!(
            self.offsets.len() == self.top_weights.len()
                && self.offsets.len() == self.bottom_weights.len(),
            "remap plan arrays differ in length"
        );
        assert!(
            self.src.len() <= i32::MAX as usize,
            "remap source above 2 GiB"
        );
        if let Some(&max) = self.offsets.iter().max() {
            assert!(
                max as usize + self.row_stride_bytes + 2 * c <= self.src.len(),
                "remap tap outside the source image"
            );
        }
    }
}

#[inline(always)]
fn weight_pair(pair: u32) -> (i32, i32) {
    (
        i32::from(pair as u16 as i16),
        i32::from((pair >> 16) as u16 as i16),
    )
}

/// Pixels `range` of the job, one by one (the portable kernel, and the vector kernels' edges).
#[inline(always)]
fn remap_span<const C: usize>(job: &RemapJob<'_>, range: std::ops::Range<usize>, out: &mut [u8]) {
    let s = job.row_stride_bytes;
    let src = job.src;
    for i in range {
        let o = job.offsets[i] as usize;
        let (w0, w1) = weight_pair(job.top_weights[i]);
        let (w2, w3) = weight_pair(job.bottom_weights[i]);
        for c in 0..C {
            let v = i32::from(src[o + c]) * w0
                + i32::from(src[o + C + c]) * w1
                + i32::from(src[o + s + c]) * w2
                + i32::from(src[o + s + C + c]) * w3;
            out[i * C + c] = ((v + (1 << 14)) >> 15) as u8;
        }
    }
}

/// A tier's remap kernel.
trait Remap: Copy {
    /// The remap of `job` into `out`.
    ///
    /// # Safety
    /// `job.check(out)` must have passed.
    unsafe fn remap(self, job: &RemapJob<'_>, out: &mut [u8]);
}

impl Remap for Portable {
    #[inline(always)]
    unsafe fn remap(self, job: &RemapJob<'_>, out: &mut [u8]) {
        let n = job.offsets.len();
        match job.channels {
            1 => remap_span::<1>(job, 0..n, out),
            _ => remap_span::<3>(job, 0..n, out),
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl Remap for Avx2 {
    #[inline(always)]
    unsafe fn remap(self, job: &RemapJob<'_>, out: &mut [u8]) {
        match job.channels {
            // SAFETY: AVX2 is available (token); the caller's `check` passed.
            1 => unsafe { x86::remap_vec::<1>(job, out) },
            // SAFETY: as above.
            _ => unsafe { x86::remap_vec::<3>(job, out) },
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl Remap for Avx512 {
    #[inline(always)]
    unsafe fn remap(self, job: &RemapJob<'_>, out: &mut [u8]) {
        // SAFETY: forwarded caller contract.
        unsafe { self.avx2().remap(job, out) }
    }
}

dispatch!(
    /// The remap entry point of `isa`.
    pub(crate) fn remap_entry(job: &RemapJob<'_>, out: &mut [u8]) = unsafe Remap::remap,
    after job.check(out)
);

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{RemapJob, remap_span};
    use std::arch::x86_64::*;

    /// A `pshufb` mask that moves byte `from` of each 32-bit lane to byte `to` and zeroes the
    /// other three.
    #[inline(always)]
    fn byte_mask(from: i32, to: i32) -> __m256i {
        let lane = |j: i32| -> i32 {
            let mut v = -1i32 as u32; // 0x80 in every byte: zero
            v &= !(0xffu32 << (8 * to));
            v |= ((4 * j + from) as u32) << (8 * to);
            v as i32
        };
        let l = [lane(0), lane(1), lane(2), lane(3)];
        // SAFETY: AVX2 is available in every caller (`remap_vec`'s contract).
        unsafe { _mm256_setr_epi32(l[0], l[1], l[2], l[3], l[0], l[1], l[2], l[3]) }
    }

    /// # Safety
    /// AVX2 must be available and `job.check(out)` must have passed.
    #[inline(always)]
    pub(super) unsafe fn remap_vec<const C: usize>(job: &RemapJob<'_>, out: &mut [u8]) {
        let n = job.offsets.len();
        // A gather reads 4 bytes at a tap's offset (and, for 3 channels, 4 more at offset + 2):
        // the last byte read is offset + stride + (C == 3 ? 5 : 3); blocks beyond `limit` are
        // done one pixel at a time.
        let reach = job.row_stride_bytes + if C == 3 { 6 } else { 4 };
        let Some(limit) = job.src.len().checked_sub(reach) else {
            remap_span::<C>(job, 0..n, out);
            return;
        };
        // The store of 8 pixels writes 16 bytes twice (3 channels) or 8 bytes (1 channel).
        let store_bytes = if C == 3 { 28 } else { 8 };
        let base = job.src.as_ptr();
        // SAFETY: AVX2 is enabled; every load below reads inside the job's slices (8 values
        // from index i with i + 8 <= n), every gather reads 4 bytes at offsets <= limit (checked
        // per group of 8), every store writes inside `out` (checked by `store_bytes`).
        unsafe {
            let limit_v = _mm256_set1_epi32(limit as i32);
            let stride_v = _mm256_set1_epi32(job.row_stride_bytes as i32);
            let round = _mm256_set1_epi32(1 << 14);
            let mut i = 0;
            while i + 8 <= n && i * C + store_bytes <= out.len() {
                let off = _mm256_loadu_si256(job.offsets.as_ptr().add(i).cast());
                if _mm256_movemask_epi8(_mm256_cmpgt_epi32(off, limit_v)) != 0 {
                    remap_span::<C>(job, i..i + 8, out);
                    i += 8;
                    continue;
                }
                let w_top = _mm256_loadu_si256(job.top_weights.as_ptr().add(i).cast());
                let w_bottom = _mm256_loadu_si256(job.bottom_weights.as_ptr().add(i).cast());
                let off_b = _mm256_add_epi32(off, stride_v);
                let t0 = _mm256_i32gather_epi32::<1>(base.cast(), off);
                let b0 = _mm256_i32gather_epi32::<1>(base.cast(), off_b);
                let blend = |pair_top: __m256i, pair_bottom: __m256i| {
                    let v = _mm256_add_epi32(
                        _mm256_madd_epi16(pair_top, w_top),
                        _mm256_madd_epi16(pair_bottom, w_bottom),
                    );
                    _mm256_srai_epi32::<15>(_mm256_add_epi32(v, round))
                };
                if C == 3 {
                    // t1 = bytes offset + 2 .. + 6: the top-right pixel's channel c is byte c + 1.
                    let t1 = _mm256_i32gather_epi32::<1>(base.add(2).cast(), off);
                    let b1 = _mm256_i32gather_epi32::<1>(base.add(2).cast(), off_b);
                    let mut rgb = _mm256_setzero_si256();
                    for c in 0..3 {
                        let lo = byte_mask(c, 0);
                        let hi = byte_mask(c + 1, 2);
                        let top = _mm256_or_si256(
                            _mm256_shuffle_epi8(t0, lo),
                            _mm256_shuffle_epi8(t1, hi),
                        );
                        let bottom = _mm256_or_si256(
                            _mm256_shuffle_epi8(b0, lo),
                            _mm256_shuffle_epi8(b1, hi),
                        );
                        let v = blend(top, bottom);
                        rgb = _mm256_or_si256(rgb, _mm256_sllv_epi32(v, _mm256_set1_epi32(8 * c)));
                    }
                    // Each 128-bit lane: 4 pixels of 4 bytes -> 12 bytes at its start.
                    let pack = _mm256_setr_epi8(
                        0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, -1, -1, -1, -1, 0, 1, 2, 4, 5, 6,
                        8, 9, 10, 12, 13, 14, -1, -1, -1, -1,
                    );
                    let packed = _mm256_shuffle_epi8(rgb, pack);
                    let dst = out.as_mut_ptr().add(i * 3);
                    _mm_storeu_si128(dst.cast(), _mm256_castsi256_si128(packed));
                    _mm_storeu_si128(dst.add(12).cast(), _mm256_extracti128_si256::<1>(packed));
                } else {
                    let top = _mm256_or_si256(
                        _mm256_shuffle_epi8(t0, byte_mask(0, 0)),
                        _mm256_shuffle_epi8(t0, byte_mask(1, 2)),
                    );
                    let bottom = _mm256_or_si256(
                        _mm256_shuffle_epi8(b0, byte_mask(0, 0)),
                        _mm256_shuffle_epi8(b0, byte_mask(1, 2)),
                    );
                    let v = blend(top, bottom);
                    let words = _mm256_packus_epi32(v, v);
                    let bytes = _mm256_packus_epi16(words, words);
                    let dst = out.as_mut_ptr().add(i);
                    let lo = _mm_cvtsi128_si32(_mm256_castsi256_si128(bytes));
                    let hi = _mm_cvtsi128_si32(_mm256_extracti128_si256::<1>(bytes));
                    dst.cast::<i32>().write_unaligned(lo);
                    dst.add(4).cast::<i32>().write_unaligned(hi);
                }
                i += 8;
            }
            remap_span::<C>(job, i..n, out);
        }
    }
}
