//! The network's kernel families, each written once against [`Simd`](crate::simd::Simd) in its
//! own module with its job, the job's checks and one `dispatch!` line for its entry points,
//! and the [`Kernels`] table the engine calls them through.
//!
//! Every kernel follows the same contract: the job's `check` panics unless every buffer is large
//! enough for the described work (a programming error of the caller, never an input-dependent
//! condition), and only then does the `unsafe fn` body, whose raw-pointer loads and stores rely
//! on those bounds, run.
#![expect(
    unsafe_code,
    reason = "unaligned vector loads/stores whose bounds each job's check validates"
)]

pub(crate) mod conv;
pub(crate) mod cost;
pub(crate) mod probe;
pub(crate) mod splat;
pub(crate) mod upsample;

use crate::Isa;
use conv::ConvJob;
use cost::CostRow;
use splat::SplatJob;
use upsample::UpRow;

/// The kernels of one ISA, as safe function pointers. Built once per engine.
#[derive(Clone, Copy)]
pub(crate) struct Kernels {
    pub isa: Isa,
    /// Output rows `oy0 ..` of a convolution into `out`.
    pub conv_rows: fn(&ConvJob<'_>, usize, &mut [f32]),
    /// Dot products and top-K of one quarter row.
    pub cost_row: fn(&CostRow<'_>, &mut [f32], &mut [f32]),
    /// Convex upsampling of one quarter row.
    pub upsample_row: fn(&UpRow<'_>, &mut [f32]),
    /// The displacement splat of a run of pixels.
    pub splat: fn(&SplatJob<'_>, &mut [f32]),
}

impl std::fmt::Debug for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Kernels").field("isa", &self.isa).finish()
    }
}

impl Kernels {
    /// The table for `isa`, or `None` if this CPU lacks it.
    pub fn new(isa: Isa) -> Option<Self> {
        isa.is_available().then(|| Self {
            isa,
            conv_rows: conv::conv_rows_entry(isa),
            cost_row: cost::cost_row_entry(isa),
            upsample_row: upsample::upsample_row_entry(isa),
            splat: splat::splat_entry(isa),
        })
    }
}
