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
//! warps of their neighbours' windows). Every stage is a loop over rows, compiled for each
//! vector tier by [`dispatch!`](crate::simd::dispatch) and run in row bands on the caller's
//! rayon pool. Images are kept interleaved (`[y][x][c]`): one warp reads all channels of `R`
//! and `Rx` at a pixel's two taps from one place, and one blur pass covers every channel.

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
    /// `(width, height, channels)` the buffers are laid out for.
    shape: (usize, usize, usize),
    /// `Lc`, `[y][x][c]`.
    left_centred: Vec<f32>,
    /// `R` and `Rx` of each pixel side by side, `[y][x][R c.., Rx c..]`.
    right: Vec<f32>,
    /// Each band's row rings ([`ring_len`] values per band).
    rings: Vec<f32>,
    /// `D0`.
    initial: Vec<f32>,
    /// The disparity at the start of the current step.
    previous: Vec<f32>,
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
            rings: Vec::new(),
            initial: Vec::new(),
            previous: Vec::new(),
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
            &self.rings,
            &self.initial,
            &self.previous,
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
        self.prepare(width, height, channels, threads);
        let band = band_rows(height, threads);
        let run = self.run;
        let taps = &self.taps;
        let row_len = width * channels;

        // Once per frame: R and Rx side by side; Lc = L - G(L), streamed down each band.
        par_rows(&mut self.right, 2 * row_len, band, |y0, out| {
            run(&mut Job::Right {
                img: right,
                y0,
                out,
            });
        });
        let bands = threads.max(1).min(height);
        let rows_per_band = height.div_ceil(bands);
        let ring_len = ring_len(width, channels);
        self.left_centred
            .par_chunks_mut(rows_per_band * row_len)
            .zip(self.rings.par_chunks_mut(ring_len))
            .enumerate()
            .for_each(|(i, (out, ring))| {
                run(&mut Job::LeftCentred(LeftBand {
                    img: left,
                    taps,
                    y0: i * rows_per_band,
                    out,
                    ring,
                }));
            });
        self.initial.copy_from_slice(disparity);

        // Each step streams down its band of rows: the warp, both blurs and the update of a row
        // run while the rows they read are still in cache (see `step_band`), reading the step's
        // starting disparity from `previous`.
        for _ in 0..iters {
            self.previous.copy_from_slice(disparity);
            let (src, lc, d_old, d0) = (
                &self.right[..],
                &self.left_centred[..],
                &self.previous[..],
                &self.initial[..],
            );
            disparity
                .par_chunks_mut(rows_per_band * width)
                .zip(self.rings.par_chunks_mut(ring_len))
                .enumerate()
                .for_each(|(i, (out, ring))| {
                    run(&mut Job::Step(StepBand {
                        right: src,
                        left_centred: lc,
                        previous: d_old,
                        initial: d0,
                        width,
                        height,
                        channels,
                        taps,
                        y0: i * rows_per_band,
                        out,
                        ring,
                    }));
                });
        }
        Ok(())
    }

    fn prepare(&mut self, width: usize, height: usize, channels: usize, threads: usize) {
        let bands = threads.max(1).min(height);
        if self.shape == (width, height, channels)
            && self.rings.len() == bands * ring_len(width, channels)
        {
            return;
        }
        self.shape = (width, height, channels);
        let (plane, image) = (width * height, width * height * channels);
        for (v, len) in [
            (&mut self.left_centred, image),
            (&mut self.right, 2 * image),
            (&mut self.rings, bands * ring_len(width, channels)),
            (&mut self.initial, plane),
            (&mut self.previous, plane),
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

/// Runs `f(first_row, rows)` on bands of `band` rows (of `row_len` values) of `out` in parallel.
fn par_rows(out: &mut [f32], row_len: usize, band: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    out.par_chunks_mut(band * row_len)
        .enumerate()
        .for_each(|(i, chunk)| f(i * band, chunk));
}

/// One stage's loop over a band of rows.
#[derive(Debug)]
enum Job<'a> {
    /// Rows `y0..` of the right image as `[x][R c.., Rx c..]`, `Rx = (R(x + 1) - R(x - 1)) / 2`.
    Right {
        img: ImageRef<'a>,
        y0: usize,
        out: &'a mut [f32],
    },
    /// `Lc = L - G(L)` over a band of rows.
    LeftCentred(LeftBand<'a>),
    /// One step over a band of rows.
    Step(StepBand<'a>),
}

/// Runs `job` with plain loops, compiled for the tier of `_tier` (which selects the
/// compilation only).
#[inline(always)]
fn run_job<S: Simd>(_tier: S, job: &mut Job<'_>) {
    match job {
        Job::Right { img, y0, out } => right_rows(*img, *y0, out),
        Job::LeftCentred(band) => left_centred_band(band),
        Job::Step(band) => match band.channels {
            1 => step_band::<1>(band),
            _ => step_band::<3>(band),
        },
    }
}

dispatch!(
    /// The refinement's entry point of `isa`.
    fn job_entry(job: &mut Job<'_>) = run_job
);

#[inline(always)]
fn right_rows(img: ImageRef<'_>, y0: usize, out: &mut [f32]) {
    let (width, c) = (img.width(), img.format().bytes_per_pixel());
    let (stride, bytes) = (img.row_stride_bytes(), img.bytes());
    for (r, o) in out.chunks_exact_mut(2 * c * width).enumerate() {
        let row = &bytes[(y0 + r) * stride..(y0 + r) * stride + width * c];
        for x in 0..width {
            let (prev, next) = (x.saturating_sub(1), (x + 1).min(width - 1));
            let px = &mut o[x * 2 * c..(x + 1) * 2 * c];
            for ch in 0..c {
                px[ch] = f32::from(row[x * c + ch]);
                px[c + ch] = 0.5 * (f32::from(row[next * c + ch]) - f32::from(row[prev * c + ch]));
            }
        }
    }
}

/// `Lc = L - G(L)` over output rows `y0..` of `out`: the horizontal passes of rows
/// `y0 - R .. y1 + R` (clamped to the image) go into a ring, and row `u` is finished once the
/// ring holds `u - R ..= u + R`.
#[derive(Debug)]
struct LeftBand<'a> {
    img: ImageRef<'a>,
    taps: &'a [f32; TAPS],
    y0: usize,
    out: &'a mut [f32],
    /// At least `(RING + 1) * width * channels` values.
    ring: &'a mut [f32],
}

#[inline(always)]
fn left_centred_band(job: &mut LeftBand<'_>) {
    let (w, h) = (job.img.width(), job.img.height());
    let row_len = w * job.img.format().bytes_per_pixel();
    let (stride, bytes) = (job.img.row_stride_bytes(), job.img.bytes());
    let r = RADIUS_PX as isize;
    let (y0, y1) = (job.y0 as isize, (job.y0 + job.out.len() / row_len) as isize);
    let (ring, row) = job.ring.split_at_mut(RING * row_len);
    let row = &mut row[..row_len];
    let slot = |v: isize| v.rem_euclid(RING as isize) as usize;
    let real = |v: isize| v.clamp(0, h as isize - 1) as usize;
    let read = |y: usize, out: &mut [f32]| {
        for (o, &v) in out.iter_mut().zip(&bytes[y * stride..y * stride + row_len]) {
            *o = f32::from(v);
        }
    };
    for v in y0 - r..y1 + r {
        read(real(v), row);
        let sv = slot(v);
        blur_rows(
            row,
            row_len,
            row_len / w,
            job.taps,
            &mut ring[sv * row_len..(sv + 1) * row_len],
        );
        let u = v - r;
        if u < y0 {
            continue;
        }
        let ou = (u - y0) as usize;
        let out = &mut job.out[ou * row_len..(ou + 1) * row_len];
        vertical(ring, row_len, u, job.taps, out);
        read(u as usize, row);
        for (o, &l) in out.iter_mut().zip(row.iter()) {
            *o = l - *o;
        }
    }
}

#[inline(always)]
fn blur_rows(src: &[f32], row_len: usize, step: usize, taps: &[f32; TAPS], out: &mut [f32]) {
    let r = RADIUS_PX * step;
    for (s, o) in src.chunks_exact(row_len).zip(out.chunks_exact_mut(row_len)) {
        let clamped = |e: usize, o: &mut f32| {
            // Element `e` is channel `e % step` of pixel `e / step`; its neighbours clamp to the
            // row's first and last pixel of that channel.
            let (first, last) = (e % step, row_len - step + e % step);
            let mut acc = 0.0;
            for (k, &w) in taps.iter().enumerate() {
                let i = (e + k * step).saturating_sub(r).max(first).min(last);
                acc += w * s[i];
            }
            *o = acc;
        };
        if row_len <= 2 * r {
            for (e, o) in o.iter_mut().enumerate() {
                clamped(e, o);
            }
            continue;
        }
        // Each output sums its nine taps in a register (the loop over outputs vectorises).
        let interior = &mut o[r..row_len - r];
        let n = interior.len();
        let src: [&[f32]; TAPS] = std::array::from_fn(|k| &s[k * step..k * step + n]);
        for (e, o) in interior.iter_mut().enumerate() {
            let mut acc = 0.0;
            for k in 0..TAPS {
                acc += taps[k] * src[k][e];
            }
            *o = acc;
        }
        for e in (0..r).chain(row_len - r..row_len) {
            clamped(e, &mut o[e]);
        }
    }
}

/// The left tap and the weight of the right one for sampling a row of `width` pixels at `x`,
/// linear between samples and clamped to the row's ends: `(i, f)` with `i + 1 < width` (for
/// `width >= 2`) and the value `(1 - f) p[i] + f p[i + 1]`.
#[inline(always)]
fn tap(x: f32, width: usize) -> (usize, f32) {
    let last = width as f32 - 1.0;
    // `max`/`min` also map NaN to 0; the clamped position is exact within the row.
    let xc = x.max(0.0).min(last);
    let i = (xc as usize).min(width.saturating_sub(2));
    (i, xc - i as f32)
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

/// Rows each ring holds: one window.
const RING: usize = TAPS;

/// Values of one band's rings: `Rw`, `g` and `G_rows(Rw)` rows of `width * channels`, the
/// horizontal passes of `a` and `b`, and one row each of `a`, `b`, `G(Rw)`, `A` and `B`.
fn ring_len(width: usize, channels: usize) -> usize {
    3 * RING * width * channels + 2 * RING * width + 4 * width + width * channels
}

/// One step of the refinement over output rows `y0..` of `out` (the new disparity).
///
/// Streams down virtual rows `v = y0 - 2R .. y1 + 2R` (clamped to the image for reading, as the
/// blurs' clamped edges are): row `v`'s warp `Rw`, `g` and the horizontal pass of `G(Rw)` go
/// into rings; row `u = v - R` then has `G(Rw)` complete, hence `a`, `b` and their horizontal
/// passes; row `t = u - R` then has `A`, `B` complete and gets its update. Rows above or below
/// the image take the `a`, `b` passes of the nearest image row (the blur's clamped edge).
#[derive(Debug)]
struct StepBand<'a> {
    /// `[y][x][R c.., Rx c..]`.
    right: &'a [f32],
    /// `Lc`, `[y][x][c]`.
    left_centred: &'a [f32],
    /// The disparity at the start of the step.
    previous: &'a [f32],
    /// `D0`.
    initial: &'a [f32],
    width: usize,
    height: usize,
    channels: usize,
    taps: &'a [f32; TAPS],
    y0: usize,
    out: &'a mut [f32],
    /// [`ring_len`] values.
    ring: &'a mut [f32],
}

#[inline(always)]
fn step_band<const C: usize>(job: &mut StepBand<'_>) {
    let (w, h, taps) = (job.width, job.height, job.taps);
    let row_len = w * C;
    let r = RADIUS_PX as isize;
    let (y0, y1) = (job.y0 as isize, (job.y0 + job.out.len() / w) as isize);
    let (rw, rest) = job.ring.split_at_mut(RING * row_len);
    let (g, rest) = rest.split_at_mut(RING * row_len);
    let (hrw, rest) = rest.split_at_mut(RING * row_len);
    let (ha, rest) = rest.split_at_mut(RING * w);
    let (hb, rest) = rest.split_at_mut(RING * w);
    let (a, rest) = rest.split_at_mut(w);
    let (b, rest) = rest.split_at_mut(w);
    let (big_a, rest) = rest.split_at_mut(w);
    let (big_b, grw) = rest.split_at_mut(w);
    let slot = |v: isize| v.rem_euclid(RING as isize) as usize;
    let real = |v: isize| v.clamp(0, h as isize - 1) as usize;
    for v in y0 - 2 * r..y1 + 2 * r {
        // Row v: Rw and g at x - d, then the horizontal pass of G(Rw).
        let y = real(v);
        let sv = slot(v);
        warp_row::<C>(
            &job.right[y * 2 * row_len..(y + 1) * 2 * row_len],
            &job.previous[y * w..(y + 1) * w],
            &mut rw[sv * row_len..(sv + 1) * row_len],
            &mut g[sv * row_len..(sv + 1) * row_len],
        );
        blur_rows(
            &rw[sv * row_len..(sv + 1) * row_len],
            row_len,
            C,
            taps,
            &mut hrw[sv * row_len..(sv + 1) * row_len],
        );
        // Row u: a and b and their horizontal passes.
        let u = v - r;
        if u < y0 - r {
            continue;
        }
        let su = slot(u);
        if (0..h as isize).contains(&u) {
            vertical(hrw, row_len, u, taps, grw);
            let yu = u as usize;
            products_row::<C>(
                &job.left_centred[yu * row_len..(yu + 1) * row_len],
                &rw[su * row_len..(su + 1) * row_len],
                grw,
                &g[su * row_len..(su + 1) * row_len],
                a,
                b,
            );
            blur_rows(a, w, 1, taps, &mut ha[su * w..(su + 1) * w]);
            blur_rows(b, w, 1, taps, &mut hb[su * w..(su + 1) * w]);
            if u == 0 {
                // The rows above the image are row 0 (the blur's clamped edge).
                for above in (y0 - r).max(-r)..0 {
                    let sa = slot(above);
                    ha.copy_within(su * w..(su + 1) * w, sa * w);
                    hb.copy_within(su * w..(su + 1) * w, sa * w);
                }
            }
        } else if u >= h as isize {
            // Below the image: the last row's.
            let sl = slot(h as isize - 1);
            ha.copy_within(sl * w..(sl + 1) * w, su * w);
            hb.copy_within(sl * w..(sl + 1) * w, su * w);
        } else {
            // Above the image: filled when row 0 is done.
            continue;
        }
        // Row t: A and B complete; the update.
        let t = u - r;
        if t < y0 || t >= y1 || t < 0 {
            continue;
        }
        vertical(ha, w, t, taps, big_a);
        vertical(hb, w, t, taps, big_b);
        let (yt, ot) = (t as usize, (t - y0) as usize);
        job.out[ot * w..(ot + 1) * w].copy_from_slice(&job.previous[yt * w..(yt + 1) * w]);
        update(
            big_a,
            big_b,
            &job.initial[yt * w..(yt + 1) * w],
            &mut job.out[ot * w..(ot + 1) * w],
        );
    }
}

/// The vertical pass of `G` for ring row `u` (its window `u - R ..= u + R` is in `ring`).
#[inline(always)]
fn vertical(ring: &[f32], row_len: usize, u: isize, taps: &[f32; TAPS], out: &mut [f32]) {
    let rows: [&[f32]; TAPS] = std::array::from_fn(|k| {
        let s = (u - RADIUS_PX as isize + k as isize).rem_euclid(RING as isize) as usize;
        &ring[s * row_len..(s + 1) * row_len]
    });
    for (x, o) in out[..row_len].iter_mut().enumerate() {
        let mut acc = 0.0;
        for k in 0..TAPS {
            acc += taps[k] * rows[k][x];
        }
        *o = acc;
    }
}

/// One row of `Rw` and `g` at `x - d`, from the row's `[x][R c.., Rx c..]`.
#[inline(always)]
fn warp_row<const C: usize>(src: &[f32], d: &[f32], out: &mut [f32], out_dx: &mut [f32]) {
    let width = d.len();
    if width == 1 {
        out.copy_from_slice(&src[..C]);
        out_dx.copy_from_slice(&src[C..2 * C]);
        return;
    }
    for (x, ((o, odx), &dx)) in out
        .chunks_exact_mut(C)
        .zip(out_dx.chunks_exact_mut(C))
        .zip(d)
        .enumerate()
    {
        let dx = if dx.is_finite() { dx } else { 0.0 };
        let (i, f) = tap(x as f32 - dx, width);
        // Both taps' R and Rx; `tap` keeps `i + 1` inside the row.
        let p = &src[i * 2 * C..i * 2 * C + 4 * C];
        for c in 0..C {
            o[c] = (1.0 - f) * p[c] + f * p[2 * C + c];
            odx[c] = (1.0 - f) * p[C + c] + f * p[3 * C + c];
        }
    }
}

/// One row of `a = sum_c (Lc - (Rw - G(Rw))) g` and `b = sum_c g g`.
#[inline(always)]
fn products_row<const C: usize>(
    lc: &[f32],
    rw: &[f32],
    grw: &[f32],
    g: &[f32],
    a: &mut [f32],
    b: &mut [f32],
) {
    let n = a.len();
    let (lc, rw, grw, g) = (&lc[..n * C], &rw[..n * C], &grw[..n * C], &g[..n * C]);
    for i in 0..n {
        let (mut sa, mut sb) = (0.0, 0.0);
        for c in 0..C {
            let e = i * C + c;
            sa += (lc[e] - (rw[e] - grw[e])) * g[e];
            sb += g[e] * g[e];
        }
        a[i] = sa;
        b[i] = sb;
    }
}
