//! The places where a loaned shared-memory sample becomes a plain slice.
#![expect(
    unsafe_code,
    reason = "a loaned iceoryx2 slice is MaybeUninit; u8 and f32 samples are exposed as initialised slices"
)]

use std::fmt::Debug;
use std::mem::MaybeUninit;

use iceoryx2::prelude::ZeroCopySend;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use iceoryx2::service::Service;

/// Exposes a loaned byte sample as `&mut [u8]` without touching its bytes.
pub(crate) fn bytes_sample<S: Service, H: ZeroCopySend + Debug>(
    sample: SampleMutUninit<S, [MaybeUninit<u8>], H>,
) -> SampleMut<S, [u8], H> {
    // SAFETY: the payload lies in a shared-memory mapping made by the
    // publisher; the kernel hands out such pages zero-filled and afterwards
    // they only ever hold bytes written by earlier samples, so every byte has
    // a value, and u8 has no invalid bit pattern. The caller writes the pixels
    // before sending.
    unsafe { sample.assume_init() }
}

/// Exposes a loaned f32 sample as `&mut [f32]` without touching its values.
pub(crate) fn f32_sample<S: Service, H: ZeroCopySend + Debug>(
    sample: SampleMutUninit<S, [MaybeUninit<f32>], H>,
) -> SampleMut<S, [f32], H> {
    // SAFETY: as for `bytes_sample`: mapped shared memory holds zero pages
    // or earlier f32 values, every 32-bit pattern is a valid f32, and the
    // payload is aligned for f32 by iceoryx2 (slice of f32 elements). The
    // daemon overwrites every element before sending.
    unsafe { sample.assume_init() }
}

/// Element types of shared-memory slices that every bit pattern is a valid value of and that
/// hold no pointers: a loaned sample of them may be exposed before it is written.
///
/// # Safety
/// Implement only for types without invalid bit patterns, padding or pointers.
pub unsafe trait Plain: ZeroCopySend + Debug + Copy + 'static {}

// SAFETY: u8, u16 and f32 have no invalid bit patterns, no padding and no pointers.
unsafe impl Plain for u8 {}
// SAFETY: as above.
unsafe impl Plain for u16 {}
// SAFETY: as above.
unsafe impl Plain for f32 {}

/// Exposes a loaned sample of plain values as `&mut [T]` without touching them.
pub(crate) fn plain_sample<S: Service, T: Plain, H: ZeroCopySend + Debug>(
    sample: SampleMutUninit<S, [MaybeUninit<T>], H>,
) -> SampleMut<S, [T], H> {
    // SAFETY: as for `bytes_sample`: mapped shared memory holds zero pages or earlier values of
    // the segment's samples, every bit pattern is a valid `T` (the `Plain` contract), and
    // iceoryx2 aligns the payload for `T`. The daemon overwrites every element before sending.
    unsafe { sample.assume_init() }
}
