//! The two places where a loaned shared-memory sample becomes a plain slice.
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
