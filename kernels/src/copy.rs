//! Copies with non-temporal stores: the copy does not pull the destination into the copying
//! core's caches (nor read it first). The portable tier copies plainly.
#![expect(
    unsafe_code,
    reason = "non-temporal store intrinsics and the byte view of f32 slices"
)]

use crate::Isa;
#[cfg(target_arch = "x86_64")]
use crate::simd::{Avx2, Avx512};
use crate::simd::{Portable, dispatch};
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

/// `dst.copy_from_slice(src)` (equal lengths, checked by the caller) with the non-temporal
/// stores of `isa` where it has them.
pub(crate) fn stream_copy_u8(isa: Isa, src: &[u8], dst: &mut [u8]) {
    assert_eq!(src.len(), dst.len(), "stream copy of unequal lengths");
    stream_copy_entry(isa)(src, dst);
}

/// As [`stream_copy_u8`], for f32.
pub(crate) fn stream_copy_f32(isa: Isa, src: &[f32], dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len(), "stream copy of unequal lengths");
    // SAFETY: f32 has no padding and every byte pattern is a valid u8 (and the bytes written
    // back are those of valid f32 values); the byte views cover exactly the two slices, which
    // cannot overlap (`dst` is borrowed mutably).
    let (src_bytes, dst_bytes) = unsafe {
        (
            std::slice::from_raw_parts(src.as_ptr().cast::<u8>(), std::mem::size_of_val(src)),
            std::slice::from_raw_parts_mut(
                dst.as_mut_ptr().cast::<u8>(),
                std::mem::size_of_val(dst),
            ),
        )
    };
    stream_copy_u8(isa, src_bytes, dst_bytes);
}

/// A tier's copy: its widest non-temporal store, or a plain copy.
trait StreamCopy: Copy {
    /// Copies `src` into `dst` (of the same length).
    fn stream_copy(self, src: &[u8], dst: &mut [u8]);
}

impl StreamCopy for Portable {
    #[inline(always)]
    fn stream_copy(self, src: &[u8], dst: &mut [u8]) {
        dst.copy_from_slice(src);
    }
}

#[cfg(target_arch = "x86_64")]
impl StreamCopy for Avx2 {
    #[inline(always)]
    fn stream_copy(self, src: &[u8], dst: &mut [u8]) {
        // SAFETY: `stream_copy_blocks` passes 32 readable bytes at `s` and 32 writable bytes at
        // `d`, 32-byte aligned (as `_mm256_stream_si256` requires); AVX2 is available (token).
        stream_copy_blocks::<32>(src, dst, |s, d| unsafe {
            _mm256_stream_si256(d.cast(), _mm256_loadu_si256(s.cast()));
        });
    }
}

#[cfg(target_arch = "x86_64")]
impl StreamCopy for Avx512 {
    #[inline(always)]
    fn stream_copy(self, src: &[u8], dst: &mut [u8]) {
        // SAFETY: `stream_copy_blocks` passes 64 readable bytes at `s` and 64 writable bytes at
        // `d`, 64-byte aligned (as `_mm512_stream_si512` requires); AVX-512F is available
        // (token).
        stream_copy_blocks::<64>(src, dst, |s, d| unsafe {
            _mm512_stream_si512(d.cast(), _mm512_loadu_si512(s.cast()));
        });
    }
}

dispatch!(fn stream_copy_entry(src: &[u8], dst: &mut [u8]) = StreamCopy::stream_copy);

/// Copies `src` into `dst` (the shorter length): plain copies up to the first `BLOCK`-byte
/// boundary of `dst` and after the last whole block, `stream_block(src, dst)` for each
/// `BLOCK`-byte block in between (an unaligned load and an aligned non-temporal store), then a
/// store fence, which orders those stores before whatever publishes the buffer.
#[cfg(target_arch = "x86_64")]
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
