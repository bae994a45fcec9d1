//! Full-resolution sub-pixel refinement of a disparity map: the engine's last stage
//! (docs/model.md section 9; the reference is `training/scv/refine.py`).
//!
//! The network's disparity `D0` is refined by a few Gauss-Newton steps on the photometric
//! residual between the left image and the right image warped by the current disparity, in a
//! Gaussian window, with both images made zero-mean in that window (a gain or offset between the
//! two cameras does not bias the step):
//!
//! ```text
//! G(p)    separable Gaussian blur, sigma SIGMA_PX, taps -RADIUS_PX..=RADIUS_PX, edges clamped
//! Lc      = L - G(L)                                   per channel, once per frame
//! Rx(x)   = (R(x + 1) - R(x - 1)) / 2                   per channel, edges clamped, once
//! each step:
//!   Rw, g = R and Rx sampled at x - d, linearly along the row (edges clamped)
//!   a     = sum_c (Lc - (Rw - G(Rw))) * g,   b = sum_c g * g
//!   A, B  = G(a), G(b)
//!   step  = -A / B where B > MIN_ENERGY, else 0
//!   d     = clamp(d + clamp(step, ±MAX_STEP_PX), D0 - MAX_STEP_PX, D0 + MAX_STEP_PX)
//! ```
//!
//! Channels are summed, so RGB and BGR give the same result; a grey image is one channel.
//! Pixels whose `D0` is not finite are left as they are (and sampled at disparity 0 by the
//! warps of their neighbours' windows). Every stage is a loop over rows,
//! compiled for each vector tier by [`dispatch!`](crate::simd::dispatch) and run in row bands on
//! the caller's rayon pool.

use rayon::prelude::*;

use crate::simd::{Simd, dispatch};
use crate::{ImageRef, Isa};

/// Standard deviation of the window, in pixels.
pub const SIGMA_PX: f32 = 1.5;
/// Half width of the window's taps, in pixels.
pub const RADIUS_PX: usize = 4;
/// The largest change of a pixel's disparity, per step and in all, in pixels.
pub const MAX_STEP_PX: f32 = 1.0;
/// Windowed gradient energy (grey levels squared per pixel squared) below which a pixel keeps
/// its disparity: there is no texture to match.
pub const MIN_ENERGY: f32 = 1.0;
/// Steps the engine runs unless told otherwise.
pub const DEFAULT_ITERS: usize = 3;
/// The most steps a caller may ask for.
pub const MAX_ITERS: usize = 8;

const TAPS: usize = 2 * RADIUS_PX + 1;

/// Why a refinement was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RefineError {
    /// The two images differ in size.
    #[error(
        "the left image is {left_width}x{left_height} but the right image is \
         {right_width}x{right_height}; the refinement needs a pair of one size"
    )]
    SizeMismatch {
        /// Left width.
        left_width: usize,
        /// Left height.
        left_height: usize,
        /// Right width.
        right_width: usize,
        /// Right height.
        right_height: usize,
    },
    /// The two images have different channel counts.
    #[error("the left image has {left} channels but the right image has {right}")]
    ChannelMismatch {
        /// Channels of the left image.
        left: usize,
        /// Channels of the right image.
        right: usize,
    },
    /// The disparity map does not hold one value per pixel.
    #[error(
        "the disparity map holds {found} values but the {width}x{height} pair needs {expected}"
    )]
    DisparityLength {
        /// Pair width.
        width: usize,
        /// Pair height.
        height: usize,
        /// Values needed.
        expected: usize,
        /// Values given.
        found: usize,
    },
    /// Too many steps.
    #[error("{iters} refinement steps asked for; the most is {max}")]
    Iters {
        /// Steps asked for.
        iters: usize,
        /// The most allowed.
        max: usize,
    },
}

/// The normalised Gaussian taps of the window.
pub fn gaussian_taps() -> [f32; TAPS] {
    let mut w = [0f64; TAPS];
    let mut sum = 0.0;
    for (i, v) in w.iter_mut().enumerate() {
        let k = i as f64 - RADIUS_PX as f64;
        *v = (-k * k / (2.0 * f64::from(SIGMA_PX) * f64::from(SIGMA_PX))).exp();
        sum += *v;
    }
    w.map(|v| (v / sum) as f32)
}

/// The refinement with its buffers: allocated on the first frame of a size, then reused (no
/// allocation per frame after that).
#[derive(Debug)]
pub struct Refiner {
    isa: Isa,
    run: fn(&mut Job<'_>),
    taps: [f32; TAPS],
    /// `(width, height, channels)` the planes are laid out for.
    shape: (usize, usize, usize),
    /// Per channel: `Lc`.
    left_centred: Vec<f32>,
    /// Per channel: `R` as f32.
    right: Vec<f32>,
    /// Per channel: `Rx`.
    right_dx: Vec<f32>,
    /// Per channel: `Rw`, then `Rw - G(Rw)`.
    warped: Vec<f32>,
    /// Per channel: `g`.
    warped_dx: Vec<f32>,
    /// `a` and `b`, then `A` and `B` (two planes each).
    sums: Vec<f32>,
    blurred: Vec<f32>,
    /// The horizontal pass of a blur.
    rows: Vec<f32>,
    /// `D0`.
    initial: Vec<f32>,
}

impl Refiner {
    /// A refiner for tier `isa`; one this CPU lacks falls back to [`Isa::Scalar`].
    pub fn new(isa: Isa) -> Self {
        let isa = if isa.is_available() { isa } else { Isa::Scalar };
        Self {
            isa,
            run: job_entry(isa),
            taps: gaussian_taps(),
            shape: (0, 0, 0),
            left_centred: Vec::new(),
            right: Vec::new(),
            right_dx: Vec::new(),
            warped: Vec::new(),
            warped_dx: Vec::new(),
            sums: Vec::new(),
            blurred: Vec::new(),
            rows: Vec::new(),
            initial: Vec::new(),
        }
    }

    /// The tier in use.
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Bytes the buffers hold.
    pub fn capacity_bytes(&self) -> usize {
        [
            &self.left_centred,
            &self.right,
            &self.right_dx,
            &self.warped,
            &self.warped_dx,
            &self.sums,
            &self.blurred,
            &self.rows,
            &self.initial,
        ]
        .iter()
        .map(|v| v.capacity() * size_of::<f32>())
        .sum()
    }

    /// Refines `disparity` (row-major `width x height` of the pair, pixels) in place with
    /// `iters` steps, in row bands sized for `threads` threads on the current rayon pool (run it
    /// inside `pool.install`). `iters == 0` leaves it unchanged.
    pub fn refine(
        &mut self,
        left: ImageRef<'_>,
        right: ImageRef<'_>,
        disparity: &mut [f32],
        iters: usize,
        threads: usize,
    ) -> Result<(), RefineError> {
        let (width, height) = (left.width(), left.height());
        if right.width() != width || right.height() != height {
            return Err(RefineError::SizeMismatch {
                left_width: width,
                left_height: height,
                right_width: right.width(),
                right_height: right.height(),
            });
        }
        let channels = left.format().bytes_per_pixel();
        if right.format().bytes_per_pixel() != channels {
            return Err(RefineError::ChannelMismatch {
                left: channels,
                right: right.format().bytes_per_pixel(),
            });
        }
        if disparity.len() != width * height {
            return Err(RefineError::DisparityLength {
                width,
                height,
                expected: width * height,
                found: disparity.len(),
            });
        }
        if iters > MAX_ITERS {
            return Err(RefineError::Iters {
                iters,
                max: MAX_ITERS,
            });
        }
        if iters == 0 || width == 0 || height == 0 {
            return Ok(());
        }
        self.prepare(width, height, channels);
        let plane = width * height;
        let band = band_rows(height, threads);
        let run = self.run;
        let taps = &self.taps;

        // Once per frame: R, Rx and Lc = L - G(L) (L staged in `warped`, G(L) in `blurred`).
        for c in 0..channels {
            let planes = c * plane..(c + 1) * plane;
            to_plane(right, c, &mut self.right[planes.clone()], band);
            to_plane(left, c, &mut self.warped[planes.clone()], band);
            let src = &self.right[planes.clone()];
            par_rows(
                &mut self.right_dx[planes.clone()],
                width,
                band,
                |y0, out| {
                    run(&mut Job::RowGradient {
                        src,
                        width,
                        y0,
                        out,
                    });
                },
            );
            blur(
                run,
                taps,
                &self.warped[planes.clone()],
                &mut self.rows,
                &mut self.blurred,
                width,
                height,
                band,
            );
            let (l, m) = (&self.warped[planes.clone()], &self.blurred[..]);
            par_rows(&mut self.left_centred[planes], width, band, |y0, out| {
                let range = y0 * width..y0 * width + out.len();
                run(&mut Job::Difference {
                    a: &l[range.clone()],
                    b: &m[range],
                    out,
                });
            });
        }
        self.initial.copy_from_slice(disparity);

        for _ in 0..iters {
            // Rw and g at x - d.
            for c in 0..channels {
                let planes = c * plane..(c + 1) * plane;
                let (src, dx, d) = (
                    &self.right[planes.clone()],
                    &self.right_dx[planes.clone()],
                    &*disparity,
                );
                self.warped[planes.clone()]
                    .par_chunks_mut(band * width)
                    .zip(self.warped_dx[planes.clone()].par_chunks_mut(band * width))
                    .enumerate()
                    .for_each(|(i, (out, out_dx))| {
                        run(&mut Job::Warp {
                            src,
                            src_dx: dx,
                            disparity: d,
                            width,
                            y0: i * band,
                            out,
                            out_dx,
                        });
                    });
                // Rw - G(Rw).
                blur(
                    run,
                    taps,
                    &self.warped[planes.clone()],
                    &mut self.rows,
                    &mut self.blurred,
                    width,
                    height,
                    band,
                );
                let m = &self.blurred[..];
                par_rows(&mut self.warped[planes], width, band, |y0, out| {
                    let range = y0 * width..y0 * width + out.len();
                    run(&mut Job::SubtractInPlace { b: &m[range], out });
                });
            }
            // a and b.
            let (lc, rw, g) = (&self.left_centred, &self.warped, &self.warped_dx);
            let (a_plane, b_plane) = self.sums.split_at_mut(plane);
            a_plane
                .par_chunks_mut(band * width)
                .zip(b_plane.par_chunks_mut(band * width))
                .enumerate()
                .for_each(|(i, (a, b))| {
                    run(&mut Job::Products {
                        left_centred: lc,
                        warped_centred: rw,
                        warped_dx: g,
                        plane,
                        start: i * band * width,
                        a,
                        b,
                    });
                });
            // A = G(a) into `blurred`, B = G(b) into the `a` plane (no longer needed).
            {
                let (a_plane, b_plane) = self.sums.split_at_mut(plane);
                blur(
                    run,
                    taps,
                    a_plane,
                    &mut self.rows,
                    &mut self.blurred,
                    width,
                    height,
                    band,
                );
                blur(
                    run,
                    taps,
                    b_plane,
                    &mut self.rows,
                    a_plane,
                    width,
                    height,
                    band,
                );
            }
            let (big_a, big_b, d0) = (&self.blurred[..], &self.sums[..plane], &self.initial);
            par_rows(disparity, width, band, |y0, out| {
                let range = y0 * width..y0 * width + out.len();
                run(&mut Job::Update {
                    big_a: &big_a[range.clone()],
                    big_b: &big_b[range.clone()],
                    initial: &d0[range],
                    out,
                });
            });
        }
        Ok(())
    }

    fn prepare(&mut self, width: usize, height: usize, channels: usize) {
        if self.shape == (width, height, channels) {
            return;
        }
        self.shape = (width, height, channels);
        let plane = width * height;
        for (v, len) in [
            (&mut self.left_centred, channels * plane),
            (&mut self.right, channels * plane),
            (&mut self.right_dx, channels * plane),
            (&mut self.warped, channels * plane),
            (&mut self.warped_dx, channels * plane),
            (&mut self.sums, 2 * plane),
            (&mut self.blurred, plane),
            (&mut self.rows, plane),
            (&mut self.initial, plane),
        ] {
            v.clear();
            v.resize(len, 0.0);
            v.shrink_to(len);
        }
    }
}

/// Rows per band: about four bands per thread.
fn band_rows(height: usize, threads: usize) -> usize {
    height.div_ceil(4 * threads.max(1)).max(1)
}

/// Runs `f(first_row, rows)` on bands of `band` rows of `out` in parallel.
fn par_rows(out: &mut [f32], width: usize, band: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    out.par_chunks_mut(band * width)
        .enumerate()
        .for_each(|(i, chunk)| f(i * band, chunk));
}

/// Channel `c` of `img` as f32 into `out` (`width x height`).
fn to_plane(img: ImageRef<'_>, c: usize, out: &mut [f32], band: usize) {
    let (width, bpp, stride, bytes) = (
        img.width(),
        img.format().bytes_per_pixel(),
        img.row_stride_bytes(),
        img.bytes(),
    );
    par_rows(out, width, band, |y0, chunk| {
        for (r, row) in chunk.chunks_exact_mut(width).enumerate() {
            let src = &bytes[(y0 + r) * stride..];
            for (x, o) in row.iter_mut().enumerate() {
                *o = f32::from(src[x * bpp + c]);
            }
        }
    });
}

/// `dst = G(src)` through `rows` (the horizontal pass), both `width x height`.
#[expect(clippy::too_many_arguments, reason = "the planes of one blur")]
fn blur(
    run: fn(&mut Job<'_>),
    taps: &[f32; TAPS],
    src: &[f32],
    rows: &mut [f32],
    dst: &mut [f32],
    width: usize,
    height: usize,
    band: usize,
) {
    par_rows(rows, width, band, |y0, out| {
        let range = y0 * width..y0 * width + out.len();
        run(&mut Job::BlurRows {
            src: &src[range],
            width,
            taps,
            out,
        });
    });
    let rows = &*rows;
    par_rows(dst, width, band, |y0, out| {
        run(&mut Job::BlurColumns {
            src: rows,
            width,
            height,
            y0,
            taps,
            out,
        });
    });
}

/// One stage's loop over a band of rows.
#[derive(Debug)]
enum Job<'a> {
    /// `out = (src(x + 1) - src(x - 1)) / 2` along rows `y0..` of the plane `src`.
    RowGradient {
        src: &'a [f32],
        width: usize,
        y0: usize,
        out: &'a mut [f32],
    },
    /// `out = a - b`.
    Difference {
        a: &'a [f32],
        b: &'a [f32],
        out: &'a mut [f32],
    },
    /// `out -= b`.
    SubtractInPlace { b: &'a [f32], out: &'a mut [f32] },
    /// The horizontal pass of `G` over whole rows (`src` and `out` hold the same rows).
    BlurRows {
        src: &'a [f32],
        width: usize,
        taps: &'a [f32; TAPS],
        out: &'a mut [f32],
    },
    /// The vertical pass of `G` into rows `y0..` of the plane `src`.
    BlurColumns {
        src: &'a [f32],
        width: usize,
        height: usize,
        y0: usize,
        taps: &'a [f32; TAPS],
        out: &'a mut [f32],
    },
    /// `out = src` and `out_dx = src_dx` sampled at `x - d` along rows `y0..`.
    Warp {
        src: &'a [f32],
        src_dx: &'a [f32],
        disparity: &'a [f32],
        width: usize,
        y0: usize,
        out: &'a mut [f32],
        out_dx: &'a mut [f32],
    },
    /// `a = sum_c (Lc - Rwc) g`, `b = sum_c g g` for the pixels `start..` of every channel plane.
    Products {
        left_centred: &'a [f32],
        warped_centred: &'a [f32],
        warped_dx: &'a [f32],
        plane: usize,
        start: usize,
        a: &'a mut [f32],
        b: &'a mut [f32],
    },
    /// The bounded step.
    Update {
        big_a: &'a [f32],
        big_b: &'a [f32],
        initial: &'a [f32],
        out: &'a mut [f32],
    },
}

/// Runs `job` with plain loops, compiled for the tier of `_tier` (which selects the
/// compilation only).
#[inline(always)]
fn run_job<S: Simd>(_tier: S, job: &mut Job<'_>) {
    match job {
        Job::RowGradient {
            src,
            width,
            y0,
            out,
        } => row_gradient(src, *width, *y0, out),
        Job::Difference { a, b, out } => {
            for ((o, &x), &y) in out.iter_mut().zip(a.iter()).zip(b.iter()) {
                *o = x - y;
            }
        }
        Job::SubtractInPlace { b, out } => {
            for (o, &y) in out.iter_mut().zip(b.iter()) {
                *o -= y;
            }
        }
        Job::BlurRows {
            src,
            width,
            taps,
            out,
        } => blur_rows(src, *width, taps, out),
        Job::BlurColumns {
            src,
            width,
            height,
            y0,
            taps,
            out,
        } => blur_columns(src, *width, *height, *y0, taps, out),
        Job::Warp {
            src,
            src_dx,
            disparity,
            width,
            y0,
            out,
            out_dx,
        } => warp(src, src_dx, disparity, *width, *y0, out, out_dx),
        Job::Products {
            left_centred,
            warped_centred,
            warped_dx,
            plane,
            start,
            a,
            b,
        } => products(
            left_centred,
            warped_centred,
            warped_dx,
            *plane,
            *start,
            a,
            b,
        ),
        Job::Update {
            big_a,
            big_b,
            initial,
            out,
        } => update(big_a, big_b, initial, out),
    }
}

dispatch!(
    /// The refinement's entry point of `isa`.
    fn job_entry(job: &mut Job<'_>) = run_job
);

#[inline(always)]
fn row_gradient(src: &[f32], width: usize, y0: usize, out: &mut [f32]) {
    for (r, o) in out.chunks_exact_mut(width).enumerate() {
        let s = &src[(y0 + r) * width..(y0 + r + 1) * width];
        if width == 1 {
            o[0] = 0.0;
            continue;
        }
        o[0] = 0.5 * (s[1] - s[0]);
        o[width - 1] = 0.5 * (s[width - 1] - s[width - 2]);
        for ((o, &a), &b) in o[1..width - 1].iter_mut().zip(&s[2..]).zip(&s[..width - 2]) {
            *o = 0.5 * (a - b);
        }
    }
}

#[inline(always)]
fn blur_rows(src: &[f32], width: usize, taps: &[f32; TAPS], out: &mut [f32]) {
    let r = RADIUS_PX;
    for (s, o) in src.chunks_exact(width).zip(out.chunks_exact_mut(width)) {
        let clamped = |x: usize, o: &mut f32| {
            let mut acc = 0.0;
            for (k, &w) in taps.iter().enumerate() {
                let xi = (x + k).saturating_sub(r).min(width - 1);
                acc += w * s[xi];
            }
            *o = acc;
        };
        if width <= 2 * r {
            for (x, o) in o.iter_mut().enumerate() {
                clamped(x, o);
            }
            continue;
        }
        let interior = &mut o[r..width - r];
        interior.fill(0.0);
        for (k, &w) in taps.iter().enumerate() {
            for (o, &v) in interior.iter_mut().zip(&s[k..]) {
                *o += w * v;
            }
        }
        for x in (0..r).chain(width - r..width) {
            clamped(x, &mut o[x]);
        }
    }
}

#[inline(always)]
fn blur_columns(
    src: &[f32],
    width: usize,
    height: usize,
    y0: usize,
    taps: &[f32; TAPS],
    out: &mut [f32],
) {
    for (i, o) in out.chunks_exact_mut(width).enumerate() {
        let y = y0 + i;
        o.fill(0.0);
        for (k, &w) in taps.iter().enumerate() {
            let yi = (y + k).saturating_sub(RADIUS_PX).min(height - 1);
            for (o, &v) in o.iter_mut().zip(&src[yi * width..(yi + 1) * width]) {
                *o += w * v;
            }
        }
    }
}

/// `p(x)` of a row, linear between samples, clamped to the row's ends.
#[inline(always)]
fn sample(row: &[f32], x: f32) -> f32 {
    let last = row.len() - 1;
    // Saturating casts: NaN gives 0, anything beyond the row clamps below.
    let t = x as i64;
    let x0 = t - i64::from((t as f32) > x);
    let f = x - x0 as f32;
    let i0 = x0.clamp(0, last as i64) as usize;
    let i1 = (x0 + 1).clamp(0, last as i64) as usize;
    (1.0 - f) * row[i0] + f * row[i1]
}

#[inline(always)]
fn warp(
    src: &[f32],
    src_dx: &[f32],
    disparity: &[f32],
    width: usize,
    y0: usize,
    out: &mut [f32],
    out_dx: &mut [f32],
) {
    for (r, (o, odx)) in out
        .chunks_exact_mut(width)
        .zip(out_dx.chunks_exact_mut(width))
        .enumerate()
    {
        let y = y0 + r;
        let (s, sdx) = (
            &src[y * width..(y + 1) * width],
            &src_dx[y * width..(y + 1) * width],
        );
        let d = &disparity[y * width..(y + 1) * width];
        for x in 0..width {
            let dx = if d[x].is_finite() { d[x] } else { 0.0 };
            let xs = x as f32 - dx;
            o[x] = sample(s, xs);
            odx[x] = sample(sdx, xs);
        }
    }
}

#[inline(always)]
fn products(
    left_centred: &[f32],
    warped_centred: &[f32],
    warped_dx: &[f32],
    plane: usize,
    start: usize,
    a: &mut [f32],
    b: &mut [f32],
) {
    a.fill(0.0);
    b.fill(0.0);
    let channels = left_centred.len() / plane;
    let n = a.len();
    for c in 0..channels {
        let range = c * plane + start..c * plane + start + n;
        let (lc, rw, g) = (
            &left_centred[range.clone()],
            &warped_centred[range.clone()],
            &warped_dx[range],
        );
        for i in 0..n {
            a[i] += (lc[i] - rw[i]) * g[i];
            b[i] += g[i] * g[i];
        }
    }
}

#[inline(always)]
fn update(big_a: &[f32], big_b: &[f32], initial: &[f32], out: &mut [f32]) {
    for (((o, &a), &b), &d0) in out.iter_mut().zip(big_a).zip(big_b).zip(initial) {
        if !d0.is_finite() {
            continue;
        }
        let step = if b > MIN_ENERGY { -a / b } else { 0.0 };
        let d = *o + step.clamp(-MAX_STEP_PX, MAX_STEP_PX);
        *o = d.clamp(d0 - MAX_STEP_PX, d0 + MAX_STEP_PX);
    }
}
