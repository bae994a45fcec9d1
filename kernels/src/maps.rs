//! Per-pixel maps for visualising a disparity: quantised disparity, depth from disparity,
//! and the error against a ground truth, with the same per-ISA compilation as the network's
//! kernels (the daemon logs these maps every frame); and the streaming copy the daemon hands
//! each frame's buffers to its logger with.
//!
//! Every function takes its output slice from the caller and checks the lengths; the values
//! follow the rules written on each function, identically on every ISA (the tests compare
//! each tier with a per-pixel reference written from those rules).

use crate::Isa;
use crate::simd::{Simd, dispatch};

/// Why a map could not be computed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum MapError {
    #[error("the {what} holds {actual} values, but the map needs {expected}")]
    Length {
        what: &'static str,
        expected: usize,
        actual: usize,
    },
    #[error("a map of width {width} cannot hold {values} values in whole rows")]
    Width { width: usize, values: usize },
}

/// Sums over the pixels of an error map (see [`MapKernels::error_u8`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ErrorSums {
    /// Sum of `|d − gt|` over the valid pixels, pixels.
    pub abs_error_sum_px: f64,
    /// Pixels with a valid ground truth and a finite disparity.
    pub valid: u64,
    /// Valid pixels whose error exceeds the threshold.
    pub bad: u64,
}

impl ErrorSums {
    /// Mean error in pixels and the fraction of bad pixels; `None` without valid pixels.
    #[expect(
        clippy::cast_precision_loss,
        reason = "pixel counts are far below 2^52"
    )]
    pub fn mean_and_bad_fraction(&self) -> Option<(f64, f64)> {
        (self.valid > 0).then(|| {
            (
                self.abs_error_sum_px / self.valid as f64,
                self.bad as f64 / self.valid as f64,
            )
        })
    }
}

impl std::ops::AddAssign for ErrorSums {
    fn add_assign(&mut self, other: Self) {
        self.abs_error_sum_px += other.abs_error_sum_px;
        self.valid += other.valid;
        self.bad += other.bad;
    }
}

/// One map computation, as the per-ISA entry points ([`map_job_entry`]) receive it.
enum MapJob<'a> {
    Quantize {
        values: &'a [f32],
        steps_per_unit: f32,
        out: &'a mut [u16],
    },
    Depth {
        disparity: &'a [f32],
        width: usize,
        stride: usize,
        focal_baseline_px_m: f32,
        disparity_offset_px: f32,
        steps_per_meter: f32,
        out: &'a mut [u16],
    },
    Error {
        disparity: &'a [f32],
        truth: &'a [f32],
        steps_per_px: f32,
        bad_threshold_px: f32,
        out: &'a mut [u8],
        sums: &'a mut ErrorSums,
    },
}

/// The map functions compiled for one vector tier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapKernels {
    isa: Isa,
}

impl Default for MapKernels {
    fn default() -> Self {
        Self::new()
    }
}

impl MapKernels {
    /// The best tier this CPU has.
    pub fn new() -> Self {
        Self { isa: Isa::best() }
    }

    /// The tier `isa`; one this CPU lacks falls back to [`Isa::Scalar`] (see [`Self::isa`]).
    pub fn with_isa(isa: Isa) -> Self {
        Self {
            isa: if isa.is_available() { isa } else { Isa::Scalar },
        }
    }

    /// The tier in use.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// `out[i] = round(values[i] · steps_per_unit)` (halves round up), saturating at
    /// `u16::MAX`; values that are not finite or not above 0 give 0.
    pub fn quantize_u16(
        &self,
        values: &[f32],
        steps_per_unit: f32,
        out: &mut [u16],
    ) -> Result<(), MapError> {
        check_len("output", values.len(), out.len())?;
        let mut job = MapJob::Quantize {
            values,
            steps_per_unit,
            out,
        };
        map_job_entry(self.isa)(&mut job);
        Ok(())
    }

    /// Depth of every `stride`-th pixel in x and y of a `width`-wide disparity map:
    /// `round(focal_baseline_px_m / (d − disparity_offset_px) · steps_per_meter)` (e.g.
    /// millimetres with 1000 steps per metre; the offset is the rectified principal points'
    /// `cx − right_cx`, 0 for most rigs); 0 (unknown) where `d − disparity_offset_px` is not
    /// finite or not above 0, or where the depth reaches `u16::MAX` steps. `out` holds `ceil(width / stride) · ceil(rows / stride)`
    /// values, row by row.
    #[expect(
        clippy::too_many_arguments,
        reason = "the map's layout and the rig's three numbers, each used once"
    )]
    pub fn depth_u16(
        &self,
        disparity: &[f32],
        width: usize,
        stride: usize,
        focal_baseline_px_m: f32,
        disparity_offset_px: f32,
        steps_per_meter: f32,
        out: &mut [u16],
    ) -> Result<(), MapError> {
        let stride = stride.max(1);
        if width == 0 || !disparity.len().is_multiple_of(width) {
            return Err(MapError::Width {
                width,
                values: disparity.len(),
            });
        }
        let rows = disparity.len() / width;
        let expected = width.div_ceil(stride) * rows.div_ceil(stride);
        check_len("output", expected, out.len())?;
        let mut job = MapJob::Depth {
            disparity,
            width,
            stride,
            focal_baseline_px_m,
            disparity_offset_px,
            steps_per_meter,
            out,
        };
        map_job_entry(self.isa)(&mut job);
        Ok(())
    }

    /// The error map of `disparity` against `truth`: where the truth is valid (finite and
    /// at least 0) and the disparity finite, `out[i] = round(|d − gt| · steps_per_px)`
    /// (halves up, saturating at 255), else 0; and the sums of the valid pixels' errors,
    /// their count, and how many exceed `bad_threshold_px`. The error sum is kept in f32 over
    /// blocks of 4096 pixels and in f64 across blocks (errors near `f32::MAX` overflow it).
    pub fn error_u8(
        &self,
        disparity: &[f32],
        truth: &[f32],
        steps_per_px: f32,
        bad_threshold_px: f32,
        out: &mut [u8],
    ) -> Result<ErrorSums, MapError> {
        check_len("ground truth", disparity.len(), truth.len())?;
        check_len("output", disparity.len(), out.len())?;
        let mut sums = ErrorSums::default();
        let mut job = MapJob::Error {
            disparity,
            truth,
            steps_per_px,
            bad_threshold_px,
            out,
            sums: &mut sums,
        };
        map_job_entry(self.isa)(&mut job);
        Ok(sums)
    }

    /// Copies `src` into `dst` (equal lengths). On the vector tiers the stores are
    /// non-temporal: the copy does not pull `dst` into this core's caches (nor read it first),
    /// which makes handing a frame's buffers to another thread cheaper for the thread that
    /// copies; the copy is complete and visible to other threads once this returns and the
    /// buffer is handed over with the usual synchronisation (a channel, a mutex).
    pub fn copy_f32(&self, src: &[f32], dst: &mut [f32]) -> Result<(), MapError> {
        check_len("copy's destination", src.len(), dst.len())?;
        crate::copy::stream_copy_f32(self.isa, src, dst);
        Ok(())
    }

    /// As [`Self::copy_f32`], for bytes.
    pub fn copy_u8(&self, src: &[u8], dst: &mut [u8]) -> Result<(), MapError> {
        check_len("copy's destination", src.len(), dst.len())?;
        crate::copy::stream_copy_u8(self.isa, src, dst);
        Ok(())
    }
}

fn check_len(what: &'static str, expected: usize, actual: usize) -> Result<(), MapError> {
    if expected == actual {
        Ok(())
    } else {
        Err(MapError::Length {
            what,
            expected,
            actual,
        })
    }
}

/// Runs `job` with plain loops, compiled for the tier of `_tier` (which selects the
/// compilation only).
#[inline(always)]
fn run_job<S: Simd>(_tier: S, job: &mut MapJob<'_>) {
    match job {
        MapJob::Quantize {
            values,
            steps_per_unit,
            out,
        } => quantize(values, *steps_per_unit, out),
        MapJob::Depth {
            disparity,
            width,
            stride,
            focal_baseline_px_m,
            disparity_offset_px,
            steps_per_meter,
            out,
        } => depth(
            disparity,
            *width,
            *stride,
            *focal_baseline_px_m * *steps_per_meter,
            *disparity_offset_px,
            out,
        ),
        MapJob::Error {
            disparity,
            truth,
            steps_per_px,
            bad_threshold_px,
            out,
            sums,
        } => **sums = error(disparity, truth, *steps_per_px, *bad_threshold_px, out),
    }
}

dispatch!(
    /// The map entry point of `isa`.
    fn map_job_entry(job: &mut MapJob<'_>) = run_job
);

/// `floor(x + 0.5)` clamped to `[0, limit]` (NaN gives 0), for `limit < 2^22`.
///
/// Written so that every tier vectorises it and none calls libm: Rust's saturating `as` casts
/// of floats become scalar code per lane, so the nearest whole number is read from the bits of
/// `y + 2^23` (exact below 2^22) and corrected down by one where it rounded up.
#[inline(always)]
fn round_clamped(x: f32, limit: f32) -> u32 {
    const TWO_POW_23: f32 = 8_388_608.0;
    // `max` returns 0 for NaN.
    let y = (x + 0.5).max(0.0).min(limit);
    let shifted = y + TWO_POW_23;
    let nearest = shifted.to_bits() - TWO_POW_23.to_bits();
    nearest - u32::from(shifted - TWO_POW_23 > y)
}

#[inline(always)]
fn quantize(values: &[f32], steps_per_unit: f32, out: &mut [u16]) {
    for (o, &v) in out.iter_mut().zip(values) {
        // `v > 0` is false for NaN; `v < inf` drops +inf.
        let keep = v > 0.0 && v < f32::INFINITY;
        #[expect(clippy::cast_possible_truncation, reason = "at most 65535")]
        let q = round_clamped(v * steps_per_unit, 65535.0) as u16;
        *o = if keep { q } else { 0 };
    }
}

#[inline(always)]
fn depth(
    disparity: &[f32],
    width: usize,
    stride: usize,
    steps_per_px: f32,
    offset_px: f32,
    out: &mut [u16],
) {
    let out_width = width.div_ceil(stride);
    for (out_row, row) in out
        .chunks_exact_mut(out_width)
        .zip(disparity.chunks_exact(width).step_by(stride))
    {
        if stride == 1 {
            for (o, &d) in out_row.iter_mut().zip(row) {
                *o = depth_steps(d - offset_px, steps_per_px);
            }
        } else if stride == 2 {
            // Pairs vectorise (a shuffle keeps the first of each); `step_by` does not.
            let (pairs, last) = row.as_chunks::<2>();
            for (o, pair) in out_row.iter_mut().zip(pairs) {
                *o = depth_steps(pair[0] - offset_px, steps_per_px);
            }
            if let (Some(o), Some(&d)) = (out_row.get_mut(pairs.len()), last.first()) {
                *o = depth_steps(d - offset_px, steps_per_px);
            }
        } else {
            for (o, &d) in out_row.iter_mut().zip(row.iter().step_by(stride)) {
                *o = depth_steps(d - offset_px, steps_per_px);
            }
        }
    }
}

#[inline(always)]
fn depth_steps(d: f32, steps_per_px: f32) -> u16 {
    let keep = d > 0.0 && d < f32::INFINITY;
    let steps = steps_per_px / d;
    // Also false for NaN (0 · inf) and +inf (a tiny disparity).
    let near = steps + 0.5 < 65535.0;
    #[expect(clippy::cast_possible_truncation, reason = "at most 65535")]
    let q = round_clamped(steps, 65535.0) as u16;
    if keep && near { q } else { 0 }
}

#[inline(always)]
fn error(
    disparity: &[f32],
    truth: &[f32],
    steps_per_px: f32,
    bad_threshold_px: f32,
    out: &mut [u8],
) -> ErrorSums {
    /// Independent accumulators let the loop vectorise (one sum would be a serial chain).
    const LANES: usize = 16;
    /// Pixels per block: keeps the f32 lane sums short (accurate) and the counts small.
    const BLOCK: usize = 4096;
    let mut total = ErrorSums::default();
    for ((o, d), g) in out
        .chunks_mut(BLOCK)
        .zip(disparity.chunks(BLOCK))
        .zip(truth.chunks(BLOCK))
    {
        let mut sums = [0.0f32; LANES];
        let mut valid = [0u32; LANES];
        let mut bad = [0u32; LANES];
        let whole = o.len() / LANES * LANES;
        let (o_body, o_tail) = o.split_at_mut(whole);
        let (d_body, d_tail) = d.split_at(whole);
        let (g_body, g_tail) = g.split_at(whole);
        for ((o, d), g) in o_body
            .chunks_exact_mut(LANES)
            .zip(d_body.chunks_exact(LANES))
            .zip(g_body.chunks_exact(LANES))
        {
            for lane in 0..LANES {
                let (e, ok, is_bad, q) =
                    error_pixel(d[lane], g[lane], steps_per_px, bad_threshold_px);
                sums[lane] += e;
                valid[lane] += u32::from(ok);
                bad[lane] += u32::from(is_bad);
                o[lane] = q;
            }
        }
        for (lane, ((o, &d), &g)) in o_tail.iter_mut().zip(d_tail).zip(g_tail).enumerate() {
            let (e, ok, is_bad, q) = error_pixel(d, g, steps_per_px, bad_threshold_px);
            sums[lane] += e;
            valid[lane] += u32::from(ok);
            bad[lane] += u32::from(is_bad);
            *o = q;
        }
        total.abs_error_sum_px += sums.iter().map(|&v| f64::from(v)).sum::<f64>();
        total.valid += valid.iter().map(|&v| u64::from(v)).sum::<u64>();
        total.bad += bad.iter().map(|&v| u64::from(v)).sum::<u64>();
    }
    total
}

/// `(error, valid, bad, quantised error)` of one pixel.
#[inline(always)]
fn error_pixel(d: f32, gt: f32, steps_per_px: f32, bad_threshold_px: f32) -> (f32, bool, bool, u8) {
    // `gt >= 0` is false for NaN; `gt < inf` and `|d| < inf` drop infinities (and NaN).
    let ok = (0.0..f32::INFINITY).contains(&gt) && d.abs() < f32::INFINITY;
    let e = if ok { (d - gt).abs() } else { 0.0 };
    #[expect(clippy::cast_possible_truncation, reason = "at most 255")]
    let q = round_clamped(e * steps_per_px, 255.0) as u8;
    (e, ok, e > bad_threshold_px, q)
}
