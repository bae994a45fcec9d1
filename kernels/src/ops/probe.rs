//! Kernels for tests and benchmarks: the vector `exp` over a slice, and the FMA throughput
//! probe.

use crate::Isa;
use crate::simd::{Simd, dispatch, exp, load_partial, store_partial};

#[inline(always)]
fn exp_slice_generic<S: Simd>(s: S, values: &mut [f32]) {
    for chunk in values.chunks_mut(S::LANES) {
        let n = chunk.len();
        // SAFETY: `chunk` holds `n <= LANES` values, read and written through partial helpers.
        unsafe {
            let v = load_partial(s, chunk.as_ptr(), n);
            store_partial(s, chunk.as_mut_ptr(), exp(s, v), n);
        }
    }
}

dispatch!(
    /// `exp` of each value with the given ISA's vector code (the portable one where this CPU
    /// lacks the ISA).
    pub(crate) fn exp_slice_entry(values: &mut [f32]) = exp_slice_generic
);

/// Runs `rounds` rounds of 24 independent vector FMA chains; returns a value that depends on
/// all of them (so the work cannot be removed). Performs `rounds * 24 * LANES * 2` flops.
#[inline(always)]
fn fma_chains<S: Simd>(s: S, rounds: usize) -> f32 {
    let mut acc = [s.splat(0.0); 24];
    let a = s.splat(0.999_999);
    let b = s.splat(1e-7);
    for _ in 0..rounds {
        for v in acc.iter_mut() {
            *v = s.fma(*v, a, b);
        }
    }
    let mut sum = s.splat(0.0);
    for v in acc {
        sum = s.add(sum, v);
    }
    let mut out = [0f32; 16];
    // SAFETY: `out` holds 16 >= LANES values.
    unsafe { s.store(out.as_mut_ptr(), sum) };
    out.iter().sum()
}

dispatch!(fn fma_chains_entry(rounds: usize) -> f32 = fma_chains);

/// The fp32 FMA throughput probe of one ISA: `(flops performed, checksum)`, or `None` where
/// this CPU lacks the ISA.
pub(crate) fn fma_peak(isa: Isa, rounds: usize) -> Option<(f64, f32)> {
    isa.is_available().then(|| {
        let flops = (rounds * 24 * isa.lanes() * 2) as f64;
        (flops, fma_chains_entry(isa)(rounds))
    })
}
