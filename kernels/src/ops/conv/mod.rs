//! Direct convolution over HWC maps ([`ConvJob`]): register-blocked tiles of output pixels
//! times output-channel vectors, with the bias, addend, activation and GRU epilogues fused;
//! 3x3 stride-1 jobs with transformed weights run by Winograd ([`winograd`]).

pub(crate) mod winograd;

use crate::simd::{Act, Portable, Simd, activate, dispatch, load_partial, store_partial};
#[cfg(target_arch = "x86_64")]
use crate::simd::{Avx2, Avx512};
use winograd::{wino_applies, wino_rows};

/// One input of a convolution: a map of `in_h x in_w` pixels, `channels` values per pixel;
/// pixel `p`'s channel `c` is `data[p * stride + c * channel_stride]` (HWC: `channel_stride`
/// 1; one row stored channel-major: `stride` 1, `channel_stride` the row's width). Several
/// segments are concatenated along channels.
#[derive(Clone, Copy)]
pub(crate) struct Seg<'a> {
    pub data: &'a [f32],
    pub stride: usize,
    pub channels: usize,
    pub channel_stride: usize,
}

/// A convolution over HWC maps with zero padding, fused bias, optional addend and activation.
///
/// Weights are packed `[tap = ky * k + kx][ci over all segments][co_pad]`, `co_pad` a multiple
/// of 16 with zero columns; `bias` has `co_pad` entries. The output is dense HWC with `co`
/// channels; `addend`, if present, has the output's shape and is added before the activation.
pub(crate) struct ConvJob<'a> {
    pub segs: &'a [Seg<'a>],
    pub in_h: usize,
    pub in_w: usize,
    pub out_h: usize,
    pub out_w: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub weights: &'a [f32],
    /// For `co == 1`: the weights as `[tap][ci]` (empty otherwise).
    pub weights_t: &'a [f32],
    /// The same 3x3 stride-1 weights transformed for Winograd F(4, 3) along rows
    /// ([`winograd::wino_transforms`]), or empty: then the direct convolution runs.
    pub wino: &'a [f32],
    /// The same weights for the 2-D F(4x4, 3x3) ([`winograd::wino_transforms`]), used for runs
    /// of four output rows; empty with `wino` empty.
    pub wino2: &'a [f32],
    pub bias: &'a [f32],
    pub co: usize,
    pub co_pad: usize,
    pub act: Act,
    pub addend: Option<&'a [f32]>,
    /// Applied after the activation (GRU fusion); only for `co > 1`.
    pub epi: Epi<'a>,
}

/// A convolution epilogue step after the activation, over the output's pixel `px` and
/// channel `c`.
#[derive(Clone, Copy)]
pub(crate) enum Epi<'a> {
    /// Nothing more.
    None,
    /// `out[px][c] *= other[px * split + c - split]` for `c >= split` (the GRU's `r * h`).
    MulUpper { other: &'a [f32], split: usize },
    /// `out[px][c] = (1 - z) * old + z * out` with `z = z[px * z_stride + c]` and `old` the
    /// value in the output buffer before the call (the GRU's state update, in place).
    Blend { z: &'a [f32], z_stride: usize },
}

impl ConvJob<'_> {
    fn ci_total(&self) -> usize {
        self.segs.iter().map(|s| s.channels).sum()
    }

    /// Panics if any buffer is too small for the described convolution (a programming error in
    /// the caller, never an input-dependent condition).
    fn check(&self, oy0: usize, out: &[f32]) {
        let pixels = self.in_h * self.in_w;
        for seg in self.segs {
            assert!(pixels > 0 && seg.channels > 0 && seg.channel_stride > 0);
            assert!(seg.channel_stride > 1 || seg.channels <= seg.stride);
            // The single-output path and the interior fast path read channels as vectors.
            assert!(seg.channel_stride == 1 || self.co > 1);
            assert!(
                seg.data.len()
                    > (pixels - 1) * seg.stride + (seg.channels - 1) * seg.channel_stride
            );
        }
        assert!(self.co_pad.is_multiple_of(16) && self.co <= self.co_pad && self.co > 0);
        assert!(self.weights.len() >= self.k * self.k * self.ci_total() * self.co_pad);
        assert!(self.bias.len() >= self.co_pad);
        if self.co == 1 {
            assert!(self.weights_t.len() >= self.k * self.k * self.ci_total());
        }
        if !self.wino.is_empty() {
            assert!(self.k == 3 && self.stride == 1 && self.pad == 1 && self.co > 1);
            assert!(self.out_w == self.in_w && self.out_h == self.in_h);
            assert!(self.wino.len() >= 6 * 3 * self.ci_total() * self.co_pad);
            assert!(self.wino2.len() >= 36 * self.ci_total() * self.co_pad);
        }
        let row = self.out_w * self.co;
        assert!(row > 0 && out.len().is_multiple_of(row));
        assert!(oy0 + out.len() / row <= self.out_h);
        if let Some(a) = self.addend {
            assert!(a.len() >= self.out_h * row);
        }
        let px = self.out_h * self.out_w;
        match self.epi {
            Epi::None => {}
            Epi::MulUpper { other, split } => {
                assert!(self.co > 1 && split <= self.co);
                assert!(other.len() >= px * split);
            }
            Epi::Blend { z, z_stride } => {
                assert!(self.co > 1 && z_stride >= self.co);
                assert!(z.len() >= (px - 1) * z_stride + self.co);
            }
        }
        assert!(self.stride >= 1 && self.k >= 1);
    }
}

/// The interior output columns `x_lo..x_hi`: every tap of their pixels lands inside the input
/// row.
fn interior_cols(job: &ConvJob<'_>) -> (usize, usize) {
    let lo = job.pad.div_ceil(job.stride).min(job.out_w);
    let hi = if job.in_w + job.pad >= job.k {
        ((job.in_w + job.pad - job.k) / job.stride + 1).min(job.out_w)
    } else {
        0
    };
    (lo, hi.max(lo))
}

/// Computes output rows `oy0 ..` into `out` (whole rows of `out_w * co` values).
///
/// # Safety
/// `job.check(oy0, out)` must have passed.
#[inline(always)]
unsafe fn conv_rows<
    S: Simd,
    const MAXCV: usize,
    const NR1: usize,
    const NR2: usize,
    const NR3: usize,
    const NR4: usize,
>(
    s: S,
    job: &ConvJob<'_>,
    oy0: usize,
    out: &mut [f32],
) {
    let lanes = S::LANES;
    let nv_total = job.co.div_ceil(lanes);
    let nblocks = nv_total.div_ceil(MAXCV);
    let cv_per = nv_total.div_ceil(nblocks);
    let rows = out.len() / (job.out_w * job.co);
    if wino_applies(job) {
        // SAFETY: forwarded caller contract; `wino_applies` checked the Winograd limits.
        unsafe { wino_rows::<S, MAXCV, NR1, NR2, NR3, NR4>(s, job, oy0, out) };
        return;
    }
    if job.co == 1 {
        for r in 0..rows {
            // SAFETY: forwarded caller contract.
            unsafe {
                conv_single_output(
                    s,
                    job,
                    oy0 + r,
                    &mut out[r * job.out_w..(r + 1) * job.out_w],
                )
            };
        }
        return;
    }
    let (x_lo, x_hi) = interior_cols(job);
    for r in 0..rows {
        let oy = oy0 + r;
        let out_row = &mut out[r * job.out_w * job.co..(r + 1) * job.out_w * job.co];
        let mut v0 = 0;
        while v0 < nv_total {
            let cv = cv_per.min(nv_total - v0);
            let blk = v0 * lanes;
            // SAFETY: bounds validated by `check` (caller contract); x ranges are within out_w.
            unsafe {
                match cv {
                    1 => conv_block::<S, 1, NR1>(s, job, oy, blk, x_lo, x_hi, out_row),
                    2 => conv_block::<S, 2, NR2>(s, job, oy, blk, x_lo, x_hi, out_row),
                    3 => conv_block::<S, 3, NR3>(s, job, oy, blk, x_lo, x_hi, out_row),
                    _ => conv_block::<S, 4, NR4>(s, job, oy, blk, x_lo, x_hi, out_row),
                }
            }
            v0 += cv;
        }
    }
}

/// The register blocking of a tier's convolution micro-kernels, sized to its vector registers:
/// at most `MAXCV` output vectors per tile, and `NR1 ..= NR4` output pixels (Winograd tiles on
/// that path) per tile of 1 ..= 4 vectors.
trait Blocking: Simd {
    /// [`conv_rows`] with this tier's blocking.
    ///
    /// # Safety
    /// `job.check(oy0, out)` must have passed.
    unsafe fn conv_rows_blocked(self, job: &ConvJob<'_>, oy0: usize, out: &mut [f32]);
}

impl Blocking for Portable {
    #[inline(always)]
    unsafe fn conv_rows_blocked(self, job: &ConvJob<'_>, oy0: usize, out: &mut [f32]) {
        // SAFETY: forwarded caller contract.
        unsafe { conv_rows::<Self, 2, 4, 3, 2, 2>(self, job, oy0, out) }
    }
}

#[cfg(target_arch = "x86_64")]
impl Blocking for Avx2 {
    #[inline(always)]
    unsafe fn conv_rows_blocked(self, job: &ConvJob<'_>, oy0: usize, out: &mut [f32]) {
        // SAFETY: forwarded caller contract.
        unsafe { conv_rows::<Self, 2, 8, 6, 4, 3>(self, job, oy0, out) }
    }
}

#[cfg(target_arch = "x86_64")]
impl Blocking for Avx512 {
    #[inline(always)]
    unsafe fn conv_rows_blocked(self, job: &ConvJob<'_>, oy0: usize, out: &mut [f32]) {
        // SAFETY: forwarded caller contract.
        unsafe { conv_rows::<Self, 4, 12, 12, 8, 6>(self, job, oy0, out) }
    }
}

dispatch!(
    /// The convolution entry point of `isa`.
    pub(super) fn conv_rows_entry(job: &ConvJob<'_>, oy0: usize, out: &mut [f32])
        = unsafe Blocking::conv_rows_blocked,
    after job.check(oy0, out)
);

/// One output channel: each pixel is a dot product over taps and input channels, vectorised
/// along the input channels (`weights_t` layout).
///
/// # Safety
/// As [`conv_rows`], with `job.co == 1`.
#[inline(always)]
unsafe fn conv_single_output<S: Simd>(s: S, job: &ConvJob<'_>, oy: usize, out_row: &mut [f32]) {
    let lanes = S::LANES;
    let ci_total = job.ci_total();
    // The pixel's sum over every tap and channel, one vector accumulator in (tap, channel)
    // order, then bias, addend and activation.
    // (The horizontal sum stays out of the closure: closures do not inherit the caller's
    // target features, so vector code in them would not inline.)
    let finish = |x: usize, sum: f32| -> f32 {
        let mut v = sum + job.bias[0];
        if let Some(add) = job.addend {
            v += add[oy * job.out_w + x];
        }
        match job.act {
            Act::None => v,
            Act::Relu => v.max(0.0),
            _ => {
                let mut tmp = [0f32; 16];
                // SAFETY: `tmp` holds 16 >= LANES values.
                unsafe { s.store(tmp.as_mut_ptr(), activate(s, job.act, s.splat(v))) };
                tmp[0]
            }
        }
    };
    // Interior fast path: one segment whose channels fill whole vectors, and a row whose taps
    // all land inside the input: tap offsets precomputed, four pixels at a time (independent
    // accumulators), the same operations per pixel in the same order as the general path.
    const MAX_TAPS: usize = 64;
    let fast = job.segs.len() == 1
        && job.segs[0].channels.is_multiple_of(lanes)
        && job.k * job.k * (job.segs[0].channels / lanes) <= MAX_TAPS
        && oy * job.stride >= job.pad
        && oy * job.stride - job.pad + job.k <= job.in_h;
    let (x_lo, x_hi) = if fast { interior_cols(job) } else { (0, 0) };
    let mut x_done = x_lo;
    if fast && x_hi > x_lo {
        let seg = &job.segs[0];
        let mut offs = [(0usize, 0usize); MAX_TAPS];
        let mut nt = 0;
        for ky in 0..job.k {
            for kx in 0..job.k {
                let mut c0 = 0;
                while c0 < seg.channels {
                    offs[nt] = (
                        (ky * job.in_w + kx) * seg.stride + c0,
                        (ky * job.k + kx) * ci_total + c0,
                    );
                    nt += 1;
                    c0 += lanes;
                }
            }
        }
        let row0 = (oy * job.stride - job.pad) * job.in_w;
        // SAFETY: for x in x_lo..x_hi and this row every tap is inside the input (checked
        // above), so `base(x) + offs[t].0 + LANES` stays within the segment's data (`check`);
        // `weights_t` holds `k*k*ci_total` values.
        unsafe {
            let base = |x: usize| {
                seg.data
                    .as_ptr()
                    .add((row0 + x * job.stride - job.pad) * seg.stride)
            };
            let wt = job.weights_t.as_ptr();
            let mut x = x_lo;
            while x + 4 <= x_hi {
                let b = [base(x), base(x + 1), base(x + 2), base(x + 3)];
                let mut acc = [s.splat(0.0); 4];
                for &(io, wo) in &offs[..nt] {
                    let w = s.load(wt.add(wo));
                    for (a, bp) in acc.iter_mut().zip(&b) {
                        *a = s.fma(s.load(bp.add(io)), w, *a);
                    }
                }
                for (i, a) in acc.iter().enumerate() {
                    out_row[x + i] = finish(x + i, s.hsum(*a));
                }
                x += 4;
            }
            x_done = x;
        }
    }
    // SAFETY: taps are range-checked per pixel; channel chunks stay within each segment's
    // `channels` (partial loads for tails); `weights_t` holds `k*k*ci_total` (checked).
    unsafe {
        for (x, o) in out_row.iter_mut().enumerate().take(job.out_w) {
            if fast && x >= x_lo && x < x_done {
                continue;
            }
            let mut acc = s.splat(0.0);
            let mut ci_off = 0;
            for seg in job.segs {
                for ky in 0..job.k {
                    let iy = (oy * job.stride + ky) as isize - job.pad as isize;
                    if iy < 0 || iy >= job.in_h as isize {
                        continue;
                    }
                    for kx in 0..job.k {
                        let ix = (x * job.stride + kx) as isize - job.pad as isize;
                        if ix < 0 || ix >= job.in_w as isize {
                            continue;
                        }
                        let ip = seg
                            .data
                            .as_ptr()
                            .add((iy as usize * job.in_w + ix as usize) * seg.stride);
                        let wp = job
                            .weights_t
                            .as_ptr()
                            .add((ky * job.k + kx) * ci_total + ci_off);
                        let mut c0 = 0;
                        while c0 < seg.channels {
                            let n = (seg.channels - c0).min(lanes);
                            let (a, w) = if n == lanes {
                                (s.load(ip.add(c0)), s.load(wp.add(c0)))
                            } else {
                                (
                                    load_partial(s, ip.add(c0), n),
                                    load_partial(s, wp.add(c0), n),
                                )
                            };
                            acc = s.fma(a, w, acc);
                            c0 += lanes;
                        }
                    }
                }
                ci_off += seg.channels;
            }
            *o = finish(x, s.hsum(acc));
        }
    }
}

/// # Safety
/// As [`conv_rows`]; `blk + CV * LANES` may exceed `co` only within `co_pad`.
#[inline(always)]
unsafe fn conv_block<S: Simd, const CV: usize, const NR: usize>(
    s: S,
    job: &ConvJob<'_>,
    oy: usize,
    blk: usize,
    x_lo: usize,
    x_hi: usize,
    out_row: &mut [f32],
) {
    // SAFETY: forwarded caller contract; each tile reads only taps inside the input.
    unsafe {
        for x in 0..x_lo {
            tile::<S, CV, 1, true>(s, job, oy, x, blk, out_row);
        }
        let mut x = x_lo;
        while x + NR <= x_hi {
            tile::<S, CV, NR, false>(s, job, oy, x, blk, out_row);
            x += NR;
        }
        while x < x_hi {
            tile::<S, CV, 1, false>(s, job, oy, x, blk, out_row);
            x += 1;
        }
        for x in x_hi.max(x_lo)..job.out_w {
            tile::<S, CV, 1, true>(s, job, oy, x, blk, out_row);
        }
    }
}

/// `NR` output pixels starting at column `x0` times `CV` vectors of output channels from
/// channel `blk`. With `CHECK` (only for `NR == 1`), taps outside the input are skipped.
///
/// # Safety
/// As [`conv_rows`]; without `CHECK`, every tap of the tile must be inside the input row.
#[inline(always)]
unsafe fn tile<S: Simd, const CV: usize, const NR: usize, const CHECK: bool>(
    s: S,
    job: &ConvJob<'_>,
    oy: usize,
    x0: usize,
    blk: usize,
    out_row: &mut [f32],
) {
    let lanes = S::LANES;
    let ci_total = job.ci_total();
    let co_pad = job.co_pad;
    let mut acc = [[s.splat(0.0); CV]; NR];
    let w_base = job.weights.as_ptr();
    let mut ci_off = 0;
    // SAFETY: all pointer offsets below stay within the buffers whose sizes `check` validated:
    // input rows `iy` and columns `ix` are range-checked (or interior by construction), weight
    // offsets are below `k*k*ci_total*co_pad`, bias below `co_pad`, outputs below `out_w*co`.
    unsafe {
        for seg in job.segs {
            let ip_base = seg.data.as_ptr();
            for ky in 0..job.k {
                let iy = (oy * job.stride + ky) as isize - job.pad as isize;
                if iy < 0 || iy >= job.in_h as isize {
                    continue;
                }
                let iy = iy as usize;
                for kx in 0..job.k {
                    let ix0 = (x0 * job.stride + kx) as isize - job.pad as isize;
                    if CHECK && (ix0 < 0 || ix0 >= job.in_w as isize) {
                        continue;
                    }
                    let ix0 = ix0 as usize;
                    let tap = ky * job.k + kx;
                    let wp = w_base.add((tap * ci_total + ci_off) * co_pad + blk);
                    let ip = ip_base.add((iy * job.in_w + ix0) * seg.stride);
                    let pstep = job.stride * seg.stride;
                    for ci in 0..seg.channels {
                        let mut wv = [s.splat(0.0); CV];
                        for (v, w) in wv.iter_mut().enumerate() {
                            *w = s.load(wp.add(ci * co_pad + v * lanes));
                        }
                        let ipc = ip.add(ci * seg.channel_stride);
                        for (p, accp) in acc.iter_mut().enumerate() {
                            let a = s.splat(*ipc.add(p * pstep));
                            for v in 0..CV {
                                accp[v] = s.fma(a, wv[v], accp[v]);
                            }
                        }
                    }
                }
            }
            ci_off += seg.channels;
        }
        let co = job.co;
        let full = blk + CV * lanes <= co
            && match job.epi {
                Epi::MulUpper { split, .. } => split % lanes == 0,
                _ => true,
            };
        if full {
            epilogue_full::<S, CV, NR>(s, job, oy, x0, blk, &acc, out_row);
            return;
        }
        for (p, accp) in acc.iter().enumerate() {
            let x = x0 + p;
            let px = oy * job.out_w + x;
            for (v, a) in accp.iter().enumerate() {
                let c0 = blk + v * lanes;
                if c0 >= co {
                    break;
                }
                let n = (co - c0).min(lanes);
                let mut val = s.add(*a, s.load(job.bias.as_ptr().add(c0)));
                if let Some(add) = job.addend {
                    let ap = add.as_ptr().add(px * co + c0);
                    let addv = if n == lanes {
                        s.load(ap)
                    } else {
                        load_partial(s, ap, n)
                    };
                    val = s.add(val, addv);
                }
                val = activate(s, job.act, val);
                let op = out_row.as_mut_ptr().add(x * co + c0);
                match job.epi {
                    Epi::None => {}
                    Epi::MulUpper { other, split } => {
                        if c0 >= split {
                            let hp = other.as_ptr().add(px * split + c0 - split);
                            let hv = if n == lanes {
                                s.load(hp)
                            } else {
                                load_partial(s, hp, n)
                            };
                            val = s.mul(val, hv);
                        } else if c0 + n > split {
                            let mut tmp = [0f32; 16];
                            s.store(tmp.as_mut_ptr(), val);
                            for (i, t) in tmp.iter_mut().enumerate().take(n) {
                                if c0 + i >= split {
                                    *t *= *other.as_ptr().add(px * split + c0 + i - split);
                                }
                            }
                            val = s.load(tmp.as_ptr());
                        }
                    }
                    Epi::Blend { z, z_stride } => {
                        let zp = z.as_ptr().add(px * z_stride + c0);
                        let (zv, old) = if n == lanes {
                            (s.load(zp), s.load(op))
                        } else {
                            (load_partial(s, zp, n), load_partial(s, op, n))
                        };
                        let keep = s.mul(s.sub(s.splat(1.0), zv), old);
                        val = s.add(keep, s.mul(zv, val));
                    }
                }
                if n == lanes {
                    s.store(op, val);
                } else {
                    store_partial(s, op, val, n);
                }
            }
        }
    }
}

/// The epilogue of a tile whose `CV` vectors are all inside `co` (and, for `MulUpper`, whose
/// split falls on a vector boundary): the same operations in the same order as the general
/// path in [`tile`], but each step over the whole tile, so the activations of independent
/// vectors overlap instead of running one dependency chain after another.
///
/// # Safety
/// As [`tile`], and `blk + CV * LANES <= job.co`.
#[inline(always)]
unsafe fn epilogue_full<S: Simd, const CV: usize, const NR: usize>(
    s: S,
    job: &ConvJob<'_>,
    oy: usize,
    x0: usize,
    blk: usize,
    acc: &[[S::V; CV]; NR],
    out_row: &mut [f32],
) {
    let lanes = S::LANES;
    let co = job.co;
    let px0 = oy * job.out_w + x0;
    // SAFETY: `blk + CV * lanes <= co <= co_pad` bounds every channel offset; pixels `x0..x0+NR`
    // are inside the row (caller contract), so `px * co + c` is inside `out_row`, the addend and
    // the `Blend` state, and `px * split + c - split` inside `other` (`c >= split`).
    unsafe {
        let mut bias = [s.splat(0.0); CV];
        for (v, b) in bias.iter_mut().enumerate() {
            *b = s.load(job.bias.as_ptr().add(blk + v * lanes));
        }
        // One pixel at a time, all steps on its CV vectors: CV independent chains per pixel
        // and no dependency between pixels, with the activation and epilogue chosen once.
        macro_rules! each_pixel {
            (|$p:ident, $val:ident| $act:expr) => {
                for ($p, accp) in acc.iter().enumerate() {
                    let mut $val = *accp;
                    for (a, b) in $val.iter_mut().zip(bias) {
                        *a = s.add(*a, b);
                    }
                    if let Some(add) = job.addend {
                        let ap = add.as_ptr().add((px0 + $p) * co + blk);
                        for (v, a) in $val.iter_mut().enumerate() {
                            *a = s.add(*a, s.load(ap.add(v * lanes)));
                        }
                    }
                    for a in $val.iter_mut() {
                        *a = $act(*a);
                    }
                    let op = out_row.as_mut_ptr().add((x0 + $p) * co + blk);
                    match job.epi {
                        Epi::None => {}
                        Epi::MulUpper { other, split } => {
                            for (v, a) in $val.iter_mut().enumerate() {
                                let c0 = blk + v * lanes;
                                if c0 >= split {
                                    let hp = other.as_ptr().add((px0 + $p) * split + c0 - split);
                                    *a = s.mul(*a, s.load(hp));
                                }
                            }
                        }
                        Epi::Blend { z, z_stride } => {
                            let zp = z.as_ptr().add((px0 + $p) * z_stride + blk);
                            for (v, a) in $val.iter_mut().enumerate() {
                                let zv = s.load(zp.add(v * lanes));
                                let keep = s.mul(s.sub(s.splat(1.0), zv), s.load(op.add(v * lanes)));
                                *a = s.add(keep, s.mul(zv, *a));
                            }
                        }
                    }
                    for (v, a) in $val.iter().enumerate() {
                        s.store(op.add(v * lanes), *a);
                    }
                }
            };
        }
        match job.act {
            Act::None => each_pixel!(|p, val| |a| a),
            Act::Relu => each_pixel!(|p, val| |a| s.max(a, s.splat(0.0))),
            Act::Sigmoid => each_pixel!(|p, val| |a| activate(s, Act::Sigmoid, a)),
            Act::Tanh => each_pixel!(|p, val| |a| activate(s, Act::Tanh, a)),
        }
    }
}
