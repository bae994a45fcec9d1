//! SIMD kernels: written once against the [`Simd`] trait, instantiated per ISA, and gathered
//! into a [`Kernels`] table of safe function pointers built once per engine.
//!
//! This module (with its `x86` child) and the mapping in `weights` are the only places with
//! `unsafe`: raw-pointer loads and stores whose bounds are checked at each kernel's entry, and
//! calls into `#[target_feature]` functions that are reachable only after the CPU feature was
//! detected.
#![expect(
    unsafe_code,
    reason = "SIMD intrinsics, unaligned vector loads/stores and target-feature entry points"
)]

mod remap;
#[cfg(target_arch = "x86_64")]
mod x86;

pub(crate) use remap::{RemapJob, remap};

use crate::Isa;

/// A vector instruction set: a zero-sized token whose existence proves the ISA is usable.
pub(crate) trait Simd: Copy {
    /// f32 lanes per vector.
    const LANES: usize;
    /// One vector of `LANES` f32.
    type V: Copy;
    fn splat(self, x: f32) -> Self::V;
    /// # Safety
    /// `p` must be valid for reading `LANES` f32 (no alignment needed).
    unsafe fn load(self, p: *const f32) -> Self::V;
    /// # Safety
    /// `p` must be valid for writing `LANES` f32 (no alignment needed).
    unsafe fn store(self, p: *mut f32, v: Self::V);
    fn add(self, a: Self::V, b: Self::V) -> Self::V;
    fn sub(self, a: Self::V, b: Self::V) -> Self::V;
    fn mul(self, a: Self::V, b: Self::V) -> Self::V;
    fn div(self, a: Self::V, b: Self::V) -> Self::V;
    fn max(self, a: Self::V, b: Self::V) -> Self::V;
    fn min(self, a: Self::V, b: Self::V) -> Self::V;
    /// `a * b + c`, fused.
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// Round to nearest integer (ties to even).
    fn round(self, a: Self::V) -> Self::V;
    /// `2^n` for integral `n` in `-126..=127`.
    fn pow2i(self, n: Self::V) -> Self::V;
    /// The largest lane.
    fn hmax(self, a: Self::V) -> f32;
    /// The sum of the lanes.
    fn hsum(self, a: Self::V) -> f32 {
        let mut tmp = [0f32; 16];
        // SAFETY: `tmp` holds 16 >= LANES values.
        unsafe { self.store(tmp.as_mut_ptr(), a) };
        tmp[..Self::LANES].iter().sum()
    }
    /// Bit `i` set where lane `i` equals `x`.
    fn eq_mask(self, a: Self::V, x: f32) -> u32;
    /// Round toward negative infinity (exact for |x| < 2^23; larger values are integers).
    fn floor(self, a: Self::V) -> Self::V;
    /// `a` with the lanes whose bit is set in `mask` replaced by `x`.
    fn set_lanes(self, a: Self::V, mask: u32, x: f32) -> Self::V;
    /// `acc + x` in the lanes where `a == b`, `acc` (unchanged, bit for bit) elsewhere.
    fn add_where_eq(self, acc: Self::V, a: Self::V, b: Self::V, x: Self::V) -> Self::V;
}

/// The portable tier: 8-lane arrays the compiler vectorises for the baseline target.
#[derive(Clone, Copy)]
pub(crate) struct Portable;

impl Simd for Portable {
    const LANES: usize = 8;
    type V = [f32; 8];
    #[inline(always)]
    fn splat(self, x: f32) -> Self::V {
        [x; 8]
    }
    #[inline(always)]
    unsafe fn load(self, p: *const f32) -> Self::V {
        // SAFETY: the caller guarantees 8 readable f32 at `p`; read_unaligned needs no alignment.
        unsafe { p.cast::<[f32; 8]>().read_unaligned() }
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32, v: Self::V) {
        // SAFETY: the caller guarantees 8 writable f32 at `p`.
        unsafe { p.cast::<[f32; 8]>().write_unaligned(v) }
    }
    #[inline(always)]
    fn add(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] + b[i])
    }
    #[inline(always)]
    fn sub(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] - b[i])
    }
    #[inline(always)]
    fn mul(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] * b[i])
    }
    #[inline(always)]
    fn div(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| a[i] / b[i])
    }
    #[inline(always)]
    fn max(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| if a[i] > b[i] { a[i] } else { b[i] })
    }
    #[inline(always)]
    fn min(self, a: Self::V, b: Self::V) -> Self::V {
        std::array::from_fn(|i| if a[i] < b[i] { a[i] } else { b[i] })
    }
    #[inline(always)]
    fn fma(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V {
        // Separate multiply and add: the baseline target has no FMA instruction, and
        // `f32::mul_add` would become a slow library call there.
        std::array::from_fn(|i| a[i] * b[i] + c[i])
    }
    #[inline(always)]
    fn round(self, a: Self::V) -> Self::V {
        // Adding and subtracting 1.5 * 2^23 rounds to nearest-even for |x| < 2^22 (all that
        // `exp` needs) without a libm call on the baseline target.
        const MAGIC: f32 = 12_582_912.0;
        std::array::from_fn(|i| (a[i] + MAGIC) - MAGIC)
    }
    #[inline(always)]
    fn pow2i(self, n: Self::V) -> Self::V {
        std::array::from_fn(|i| f32::from_bits((((n[i] as i32) + 127) as u32) << 23))
    }
    #[inline(always)]
    fn hmax(self, a: Self::V) -> f32 {
        a.iter().copied().fold(f32::NEG_INFINITY, f32::max)
    }
    #[inline(always)]
    fn eq_mask(self, a: Self::V, x: f32) -> u32 {
        a.iter()
            .enumerate()
            .fold(0, |m, (i, &v)| m | (u32::from(v == x) << i))
    }
    #[inline(always)]
    fn floor(self, a: Self::V) -> Self::V {
        // Truncate, then step down where that rounded up (no libm call on the baseline
        // target); |x| >= 2^23 is already integral and kept as is.
        std::array::from_fn(|i| {
            let x = a[i];
            if x.abs() >= 8_388_608.0 || x.is_nan() {
                return x;
            }
            let t = x as i32 as f32;
            if t > x { t - 1.0 } else { t }
        })
    }
    #[inline(always)]
    fn set_lanes(self, a: Self::V, mask: u32, x: f32) -> Self::V {
        std::array::from_fn(|i| if mask >> i & 1 != 0 { x } else { a[i] })
    }
    #[inline(always)]
    fn add_where_eq(self, acc: Self::V, a: Self::V, b: Self::V, x: Self::V) -> Self::V {
        std::array::from_fn(|i| if a[i] == b[i] { acc[i] + x[i] } else { acc[i] })
    }
}

/// Activation applied in a convolution's epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Act {
    None,
    Relu,
    Sigmoid,
    Tanh,
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// `exp(x)`, Cephes-style: range reduction by `ln 2`, degree-5 polynomial, input clamped to
/// `[-87.3, 88.3]` (about 2 ulp in that range).
#[inline(always)]
pub(crate) fn exp<S: Simd>(s: S, x: S::V) -> S::V {
    let x = s.min(s.max(x, s.splat(-87.3)), s.splat(88.3));
    let n = s.round(s.mul(x, s.splat(LOG2E)));
    let r = s.fma(n, s.splat(-LN2_HI), x);
    let r = s.fma(n, s.splat(-LN2_LO), r);
    let mut p = s.splat(1.987_569_1e-4);
    p = s.fma(p, r, s.splat(1.398_199_9e-3));
    p = s.fma(p, r, s.splat(8.333_452e-3));
    p = s.fma(p, r, s.splat(4.166_579_6e-2));
    p = s.fma(p, r, s.splat(1.666_666_5e-1));
    p = s.fma(p, r, s.splat(0.5));
    let r2 = s.mul(r, r);
    let y = s.fma(p, r2, s.add(r, s.splat(1.0)));
    s.mul(y, s.pow2i(n))
}

#[inline(always)]
fn activate<S: Simd>(s: S, act: Act, v: S::V) -> S::V {
    match act {
        Act::None => v,
        Act::Relu => s.max(v, s.splat(0.0)),
        Act::Sigmoid => {
            let e = exp(s, s.sub(s.splat(0.0), v));
            s.div(s.splat(1.0), s.add(s.splat(1.0), e))
        }
        Act::Tanh => {
            let e = exp(s, s.add(v, v));
            s.sub(s.splat(1.0), s.div(s.splat(2.0), s.add(s.splat(1.0), e)))
        }
    }
}

/// Loads `n <= LANES` f32 from `p`, zero-filling the rest.
///
/// # Safety
/// `p` must be valid for reading `n` f32.
#[inline(always)]
unsafe fn load_partial<S: Simd>(s: S, p: *const f32, n: usize) -> S::V {
    let mut tmp = [0f32; 16];
    // SAFETY: `n <= LANES <= 16` values are readable at `p` (caller), `tmp` holds 16.
    unsafe {
        std::ptr::copy_nonoverlapping(p, tmp.as_mut_ptr(), n.min(S::LANES));
        s.load(tmp.as_ptr())
    }
}

/// Stores the first `n <= LANES` lanes of `v` at `p`.
///
/// # Safety
/// `p` must be valid for writing `n` f32.
#[inline(always)]
unsafe fn store_partial<S: Simd>(s: S, p: *mut f32, v: S::V, n: usize) {
    let mut tmp = [0f32; 16];
    // SAFETY: `tmp` holds 16 >= LANES values; `n` values are writable at `p` (caller).
    unsafe {
        s.store(tmp.as_mut_ptr(), v);
        std::ptr::copy_nonoverlapping(tmp.as_ptr(), p, n.min(S::LANES));
    }
}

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
    /// ([`wino_weights`]), or empty: then the direct convolution runs.
    pub wino: &'a [f32],
    /// The same weights for the 2-D F(4x4, 3x3) ([`wino2_weights`]), used for runs of four
    /// output rows; empty with `wino` empty.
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

// ---------------------------------------------------------------------------------------------
// Winograd F(4, 3) along rows
// ---------------------------------------------------------------------------------------------
//
// A 3x3 stride-1 convolution is three 1-D correlations along x (one per kernel row `ky`),
// summed. Each runs as Winograd's minimal filtering F(4, 3) (interpolation points 0, 1, -1, 2,
// -2, infinity): four outputs `y = A^T [(G g) . (B^T d)]` from six inputs `d` and three taps
// `g`, 6 multiplications instead of 12. Per tile of four output pixels the six transformed
// positions `j` are six small GEMMs `M_j[tile][co] = sum over (ky, ci) of V_j[tile][ky, ci]
// U_j[ky, ci][co]`, which run on the same register-blocked micro-kernel shape as the direct
// convolution (outputs in vectors times a run of tiles). Rows stay independent, so callers that
// compute one output row at a time (the GRU pass) keep doing so.

/// Tiles of four output pixels transformed together (a multiple of every ISA's tile run).
const WINO_NT: usize = 24;
/// Largest reduction `3 * ci` the Winograd path takes (its buffers live on the stack).
pub(crate) const WINO_MAX_K: usize = 192;
/// Largest `co_pad` the Winograd path takes.
pub(crate) const WINO_MAX_CO: usize = 64;
/// Tiles of 4x4 output pixels transformed together on the 2-D path.
const WINO2_NT: usize = 12;
/// Floats of each stack buffer (the larger of the two paths' needs).
const WINO_BUF: usize = {
    let a = 6 * WINO_NT * WINO_MAX_K;
    let b = 36 * WINO2_NT * WINO_MAX_CO;
    if a > b { a } else { b }
};
const _: () = assert!(36 * WINO2_NT * (WINO_MAX_K / 3) <= WINO_BUF);
const _: () = assert!(6 * WINO_NT * WINO_MAX_CO <= WINO_BUF);

/// The filter transform `G` of F(4, 3).
const WINO_G: [[f64; 3]; 6] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Whether a 3x3 convolution of `ci` inputs and `co` outputs (`co_pad` padded) at `stride`
/// takes the Winograd path when its weights are packed.
fn wino_shape_ok(k: usize, stride: usize, ci: usize, co: usize, co_pad: usize) -> bool {
    k == 3 && stride == 1 && co > 1 && 3 * ci <= WINO_MAX_K && co_pad <= WINO_MAX_CO
}

/// The `(F(4, 3), F(4x4, 3x3))` weights ([`wino_weights`], [`wino2_weights`]) of a convolution
/// packed directly as `[tap][ci][co_pad]`, or `None` when its shape does not take Winograd.
pub(crate) fn wino_transforms(
    direct: &[f32],
    k: usize,
    stride: usize,
    ci: usize,
    co: usize,
    co_pad: usize,
) -> Option<(Vec<f32>, Vec<f32>)> {
    wino_shape_ok(k, stride, ci, co, co_pad).then(|| {
        (
            wino_weights(direct, ci, co_pad),
            wino2_weights(direct, ci, co_pad),
        )
    })
}

/// Winograd weights `U[j][ky][ci][co_pad] = sum over kx of G[j][kx] w[ky][kx][ci][co]` from
/// the direct packing `[tap = ky * 3 + kx][ci][co_pad]` (computed in f64, rounded once).
fn wino_weights(direct: &[f32], ci: usize, co_pad: usize) -> Vec<f32> {
    assert!(direct.len() >= 9 * ci * co_pad);
    let mut u = vec![0f32; 6 * 3 * ci * co_pad];
    for (j, g) in WINO_G.iter().enumerate() {
        for ky in 0..3 {
            for i in 0..ci {
                for o in 0..co_pad {
                    let v: f64 = (0..3)
                        .map(|kx| g[kx] * f64::from(direct[((ky * 3 + kx) * ci + i) * co_pad + o]))
                        .sum();
                    u[((j * 3 + ky) * ci + i) * co_pad + o] = v as f32;
                }
            }
        }
    }
    u
}

/// 2-D Winograd weights `U[j1 * 6 + j2][ci][co_pad] = sum over (ky, kx) of G[j1][ky]
/// G[j2][kx] w[ky][kx][ci][co]` from the direct packing (computed in f64, rounded once).
fn wino2_weights(direct: &[f32], ci: usize, co_pad: usize) -> Vec<f32> {
    assert!(direct.len() >= 9 * ci * co_pad);
    let mut u = vec![0f32; 36 * ci * co_pad];
    for (j1, g1) in WINO_G.iter().enumerate() {
        for (j2, g2) in WINO_G.iter().enumerate() {
            for i in 0..ci {
                for o in 0..co_pad {
                    let mut v = 0f64;
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let w = f64::from(direct[((ky * 3 + kx) * ci + i) * co_pad + o]);
                            v += g1[ky] * g2[kx] * w;
                        }
                    }
                    u[((j1 * 6 + j2) * ci + i) * co_pad + o] = v as f32;
                }
            }
        }
    }
    u
}

/// Whether `job` runs on the Winograd path: transformed weights given, no GRU epilogue, HWC
/// inputs, and within the stack buffers' limits.
fn wino_applies(job: &ConvJob<'_>) -> bool {
    !job.wino.is_empty()
        && matches!(job.epi, Epi::None)
        && job.segs.iter().all(|sg| sg.channel_stride == 1)
        && 3 * job.ci_total() <= WINO_MAX_K
        && job.co_pad <= WINO_MAX_CO
}

/// `B^T d` of F(4, 3).
#[inline(always)]
fn wino_bt<S: Simd>(s: S, d: &[S::V; 6]) -> [S::V; 6] {
    let (four, five, two) = (s.splat(4.0), s.splat(-5.0), s.splat(2.0));
    [
        s.fma(four, d[0], s.fma(five, d[2], d[4])),
        s.fma(s.splat(-4.0), s.add(d[1], d[2]), s.add(d[3], d[4])),
        s.fma(four, s.sub(d[1], d[2]), s.sub(d[4], d[3])),
        s.fma(two, s.sub(d[3], d[1]), s.sub(d[4], d[2])),
        s.fma(two, s.sub(d[1], d[3]), s.sub(d[4], d[2])),
        s.fma(four, d[1], s.fma(five, d[3], d[5])),
    ]
}

/// `A^T m` of F(4, 3).
#[inline(always)]
fn wino_at<S: Simd>(s: S, m: &[S::V; 6]) -> [S::V; 4] {
    let (p12, m12) = (s.add(m[1], m[2]), s.sub(m[1], m[2]));
    let (p34, m34) = (s.add(m[3], m[4]), s.sub(m[3], m[4]));
    [
        s.add(s.add(m[0], p12), p34),
        s.fma(s.splat(2.0), m34, m12),
        s.fma(s.splat(4.0), p34, p12),
        s.add(s.fma(s.splat(8.0), m34, m12), m[5]),
    ]
}

/// Output rows `oy0 ..` of a 3x3 stride-1 convolution by Winograd F(4, 3) along rows.
///
/// # Safety
/// `job.check(oy0, out)` must have passed and `wino_applies(job)` must hold.
#[inline(always)]
unsafe fn wino_rows<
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
    let kdim = 3 * job.ci_total();
    let rows = out.len() / (job.out_w * job.co);
    let tiles = job.out_w.div_ceil(4);
    // V[j][t][k] at `(j * WINO_NT + t) * kdim + k`; M[j][t][c] at `(j * WINO_NT + t) * co_pad
    // + c`. Every value read was written before in the same group (never zero-initialised:
    // these are written in full for every group of every row).
    // The 2-D path (four rows at a time) uses the same buffers as
    // V[p][t][ci] at `(p * WINO2_NT + t) * ci + c` and M[p][t][c] at `(p * WINO2_NT + t) *
    // co_pad + c`, `p = j1 * 6 + j2`.
    let mut vbuf = std::mem::MaybeUninit::<[f32; WINO_BUF]>::uninit();
    let mut mbuf = std::mem::MaybeUninit::<[f32; WINO_BUF]>::uninit();
    let vp = vbuf.as_mut_ptr().cast::<f32>();
    let mp = mbuf.as_mut_ptr().cast::<f32>();
    let row_len = job.out_w * job.co;
    let g = WinoGemm {
        u: job.wino,
        positions: 6,
        group: WINO_NT,
        kdim,
        co_pad: job.co_pad,
    };
    let mut r = 0;
    while r < rows {
        // 2-D tiles cover output rows `4i .. 4i + 4` (fixed by the row index, not by where the
        // call starts, so a row's result does not depend on how callers split the rows).
        if (oy0 + r).is_multiple_of(4) && r + 4 <= rows {
            // SAFETY: forwarded caller contract; four whole output rows.
            unsafe {
                wino2_rows4::<S, MAXCV, NR1, NR2, NR3, NR4>(
                    s,
                    job,
                    oy0 + r,
                    &mut out[r * row_len..(r + 4) * row_len],
                    vp,
                    mp,
                )
            };
            r += 4;
            continue;
        }
        let oy = oy0 + r;
        let out_row = &mut out[r * row_len..(r + 1) * row_len];
        r += 1;
        let mut t0 = 0;
        while t0 < tiles {
            let nt = (tiles - t0).min(WINO_NT);
            // SAFETY: the buffers hold `6 * WINO_NT * kdim` and `6 * WINO_NT * co_pad` values
            // (`wino_applies` bounds both); `check` validated the job's own buffers.
            unsafe {
                wino_input(s, job, oy, t0, nt, kdim, vp);
                wino_gemm_blocks::<S, MAXCV, NR1, NR2, NR3, NR4>(s, &g, job.co, nt, vp, mp);
                wino_output(s, job, oy, t0, nt, mp, out_row);
            }
            t0 += nt;
        }
    }
}

/// Input transform of tiles `t0 .. t0 + nt` of output row `oy` into `vp` (`V[j][t][ky, ci]`;
/// rows and columns outside the input read as zero).
///
/// # Safety
/// As [`wino_rows`]; `vp` is valid for `6 * WINO_NT * kdim` writes and `nt <= WINO_NT`.
#[inline(always)]
unsafe fn wino_input<S: Simd>(
    s: S,
    job: &ConvJob<'_>,
    oy: usize,
    t0: usize,
    nt: usize,
    kdim: usize,
    vp: *mut f32,
) {
    let lanes = S::LANES;
    let ci_total = job.ci_total();
    let in_w = job.in_w as isize;
    // SAFETY: input offsets are row `iy < in_h`, columns `0 <= x < in_w`, channels below the
    // segment's (validated by `check`); V offsets are below `6 * WINO_NT * kdim` (caller).
    unsafe {
        for ky in 0..3 {
            let iy = oy as isize + ky as isize - 1;
            if iy < 0 || iy >= job.in_h as isize {
                for j in 0..6 {
                    for t in 0..nt {
                        let q = vp.add((j * WINO_NT + t) * kdim + ky * ci_total);
                        std::ptr::write_bytes(q, 0, ci_total);
                    }
                }
                continue;
            }
            let iy = iy as usize;
            let mut ci_off = 0;
            for sg in job.segs {
                let row = sg.data.as_ptr().add(iy * job.in_w * sg.stride);
                let base = ky * ci_total + ci_off;
                for t in 0..nt {
                    let x0 = 4 * (t0 + t) as isize - 1;
                    let inside = |i: usize| {
                        let x = x0 + i as isize;
                        x >= 0 && x < in_w
                    };
                    let mut c = 0;
                    while c + lanes <= sg.channels {
                        let mut d = [s.splat(0.0); 6];
                        for (i, dv) in d.iter_mut().enumerate() {
                            if inside(i) {
                                *dv = s.load(row.add((x0 + i as isize) as usize * sg.stride + c));
                            }
                        }
                        let v = wino_bt(s, &d);
                        for (j, vv) in v.iter().enumerate() {
                            s.store(vp.add((j * WINO_NT + t) * kdim + base + c), *vv);
                        }
                        c += lanes;
                    }
                    // Remaining channels (e.g. the one-channel disparity) one at a time.
                    while c < sg.channels {
                        let mut d = [0f32; 6];
                        for (i, dv) in d.iter_mut().enumerate() {
                            if inside(i) {
                                *dv = *row.add((x0 + i as isize) as usize * sg.stride + c);
                            }
                        }
                        let v = wino_bt_scalar(&d);
                        for (j, vv) in v.iter().enumerate() {
                            *vp.add((j * WINO_NT + t) * kdim + base + c) = *vv;
                        }
                        c += 1;
                    }
                }
                ci_off += sg.channels;
            }
        }
    }
}

/// The GEMMs of one group of tiles: per transformed position `p`, `M_p[t][co] = sum over k
/// of V_p[t][k] U_p[k][co]`.
struct WinoGemm<'a> {
    /// `U[p][k][co_pad]`.
    u: &'a [f32],
    /// Transformed positions (6 for F(4, 3), 36 for F(4x4, 3x3)).
    positions: usize,
    /// Tiles per position in the V and M buffers.
    group: usize,
    /// Reduction length.
    kdim: usize,
    co_pad: usize,
}

/// The GEMMs of a group for output channels `blk .. blk + CV * LANES`, into `mp`.
///
/// # Safety
/// `vp` holds the group's transformed input (`positions * group * kdim` values), `mp` is
/// valid for `positions * group * co_pad` writes, `g.u` holds `positions * kdim * co_pad`
/// values, `nt <= group` and `blk + CV * LANES <= co_pad`.
#[inline(always)]
unsafe fn wino_gemm<S: Simd, const CV: usize, const NR: usize>(
    s: S,
    g: &WinoGemm<'_>,
    blk: usize,
    nt: usize,
    vp: *const f32,
    mp: *mut f32,
) {
    let (kdim, co_pad) = (g.kdim, g.co_pad);
    // SAFETY: offsets within the extents of the contract above.
    unsafe {
        for j in 0..g.positions {
            let u = g.u.as_ptr().add(j * kdim * co_pad + blk);
            let vj = vp.add(j * g.group * kdim);
            let mj = mp.add(j * g.group * co_pad + blk);
            let mut t = 0;
            while t + NR <= nt {
                wino_tile::<S, CV, NR>(s, u, vj.add(t * kdim), kdim, co_pad, mj.add(t * co_pad));
                t += NR;
            }
            // The group's ragged end: runs of 4 tiles, then single tiles.
            while NR > 4 && t + 4 <= nt {
                wino_tile::<S, CV, 4>(s, u, vj.add(t * kdim), kdim, co_pad, mj.add(t * co_pad));
                t += 4;
            }
            while t < nt {
                wino_tile::<S, CV, 1>(s, u, vj.add(t * kdim), kdim, co_pad, mj.add(t * co_pad));
                t += 1;
            }
        }
    }
}

/// [`wino_gemm`] over every output vector covering `co`, in blocks of at most `MAXCV` vectors
/// (split evenly, as the direct convolution splits them).
///
/// # Safety
/// As [`wino_gemm`] for every block.
#[inline(always)]
unsafe fn wino_gemm_blocks<
    S: Simd,
    const MAXCV: usize,
    const NR1: usize,
    const NR2: usize,
    const NR3: usize,
    const NR4: usize,
>(
    s: S,
    g: &WinoGemm<'_>,
    co: usize,
    nt: usize,
    vp: *const f32,
    mp: *mut f32,
) {
    let lanes = S::LANES;
    let nv_total = co.div_ceil(lanes);
    let nblocks = nv_total.div_ceil(MAXCV);
    let cv_per = nv_total.div_ceil(nblocks);
    let mut v0 = 0;
    while v0 < nv_total {
        let cv = cv_per.min(nv_total - v0);
        let blk = v0 * lanes;
        // SAFETY: forwarded contract; `blk + cv * LANES <= nv_total * LANES <= co_pad`.
        unsafe {
            match cv {
                1 => wino_gemm::<S, 1, NR1>(s, g, blk, nt, vp, mp),
                2 => wino_gemm::<S, 2, NR2>(s, g, blk, nt, vp, mp),
                3 => wino_gemm::<S, 3, NR3>(s, g, blk, nt, vp, mp),
                _ => wino_gemm::<S, 4, NR4>(s, g, blk, nt, vp, mp),
            }
        }
        v0 += cv;
    }
}

/// `NR` tiles times `CV` output vectors of one transformed position: `kdim` rank-1 updates.
///
/// # Safety
/// `u` readable for `kdim` rows of `co_pad` (from its offset, `CV * LANES` used), `v` for `NR`
/// rows of `kdim`, `m` writable for `NR` rows of `co_pad` (`CV * LANES` used).
#[inline(always)]
unsafe fn wino_tile<S: Simd, const CV: usize, const NR: usize>(
    s: S,
    u: *const f32,
    v: *const f32,
    kdim: usize,
    co_pad: usize,
    m: *mut f32,
) {
    let lanes = S::LANES;
    let mut acc = [[s.splat(0.0); CV]; NR];
    // SAFETY: offsets as in the contract above.
    unsafe {
        for k in 0..kdim {
            let mut wv = [s.splat(0.0); CV];
            for (c, w) in wv.iter_mut().enumerate() {
                *w = s.load(u.add(k * co_pad + c * lanes));
            }
            for (p, accp) in acc.iter_mut().enumerate() {
                let a = s.splat(*v.add(p * kdim + k));
                for c in 0..CV {
                    accp[c] = s.fma(a, wv[c], accp[c]);
                }
            }
        }
        for (p, accp) in acc.iter().enumerate() {
            for (c, a) in accp.iter().enumerate() {
                s.store(m.add(p * co_pad + c * lanes), *a);
            }
        }
    }
}

/// Output transform of a group, bias, addend and activation into `out_row`.
///
/// # Safety
/// As [`wino_rows`]; `mp` holds the group's GEMM results for every output vector.
#[inline(always)]
unsafe fn wino_output<S: Simd>(
    s: S,
    job: &ConvJob<'_>,
    oy: usize,
    t0: usize,
    nt: usize,
    mp: *const f32,
    out_row: &mut [f32],
) {
    let lanes = S::LANES;
    let (co, co_pad) = (job.co, job.co_pad);
    // SAFETY: M offsets below the group's extent and channel vectors below
    // `co.div_ceil(LANES) * LANES <= co_pad` (all computed); outputs and addends at columns
    // below `out_w`, channels below `co` (partial accesses at the tail).
    unsafe {
        for t in 0..nt {
            let xb = 4 * (t0 + t);
            let nx = (job.out_w - xb).min(4);
            let mut c0 = 0;
            while c0 < co {
                let n = (co - c0).min(lanes);
                let mut m = [s.splat(0.0); 6];
                for (j, mv) in m.iter_mut().enumerate() {
                    *mv = s.load(mp.add((j * WINO_NT + t) * co_pad + c0));
                }
                let y = wino_at(s, &m);
                let b = s.load(job.bias.as_ptr().add(c0));
                for (i, yv) in y.iter().enumerate().take(nx) {
                    let x = xb + i;
                    let mut val = s.add(*yv, b);
                    if let Some(add) = job.addend {
                        let ap = add.as_ptr().add((oy * job.out_w + x) * co + c0);
                        let addv = if n == lanes {
                            s.load(ap)
                        } else {
                            load_partial(s, ap, n)
                        };
                        val = s.add(val, addv);
                    }
                    val = activate(s, job.act, val);
                    let op = out_row.as_mut_ptr().add(x * co + c0);
                    if n == lanes {
                        s.store(op, val);
                    } else {
                        store_partial(s, op, val, n);
                    }
                }
                c0 += lanes;
            }
        }
    }
}

/// `B^T d` of F(4, 3) on scalars.
#[inline(always)]
fn wino_bt_scalar(d: &[f32; 6]) -> [f32; 6] {
    [
        4.0 * d[0] - 5.0 * d[2] + d[4],
        -4.0 * (d[1] + d[2]) + (d[3] + d[4]),
        4.0 * (d[1] - d[2]) + (d[4] - d[3]),
        2.0 * (d[3] - d[1]) + (d[4] - d[2]),
        2.0 * (d[1] - d[3]) + (d[4] - d[2]),
        4.0 * d[1] - 5.0 * d[3] + d[5],
    ]
}

/// Output rows `oy .. oy + 4` by the 2-D Winograd F(4x4, 3x3): per tile of 4x4 outputs, 36
/// GEMMs over the input channels (`36 / 16` multiplications per output and input channel,
/// against 9 direct and `18 / 4` for F(4, 3) along rows).
///
/// # Safety
/// As [`wino_rows`]; `out` holds four output rows; `vp` and `mp` are valid for `WINO_BUF`
/// values each.
#[inline(always)]
unsafe fn wino2_rows4<
    S: Simd,
    const MAXCV: usize,
    const NR1: usize,
    const NR2: usize,
    const NR3: usize,
    const NR4: usize,
>(
    s: S,
    job: &ConvJob<'_>,
    oy: usize,
    out: &mut [f32],
    vp: *mut f32,
    mp: *mut f32,
) {
    let ci = job.ci_total();
    let tiles = job.out_w.div_ceil(4);
    let g = WinoGemm {
        u: job.wino2,
        positions: 36,
        group: WINO2_NT,
        kdim: ci,
        co_pad: job.co_pad,
    };
    let mut t0 = 0;
    while t0 < tiles {
        let nt = (tiles - t0).min(WINO2_NT);
        // SAFETY: `36 * WINO2_NT * ci` and `36 * WINO2_NT * co_pad` fit the buffers
        // (`wino_applies` bounds `ci` and `co_pad`); `check` validated the job's buffers.
        unsafe {
            wino2_input(s, job, oy, t0, nt, vp);
            wino_gemm_blocks::<S, MAXCV, NR1, NR2, NR3, NR4>(s, &g, job.co, nt, vp, mp);
            wino2_output(s, job, oy, t0, nt, mp, out);
        }
        t0 += nt;
    }
}

/// 2-D input transform `B^T d B` of tiles `t0 .. t0 + nt` (output rows `oy .. oy + 4`) into
/// `vp`; rows and columns outside the input read as zero.
///
/// # Safety
/// As [`wino2_rows4`].
#[inline(always)]
unsafe fn wino2_input<S: Simd>(
    s: S,
    job: &ConvJob<'_>,
    oy: usize,
    t0: usize,
    nt: usize,
    vp: *mut f32,
) {
    let lanes = S::LANES;
    let ci = job.ci_total();
    let (in_w, in_h) = (job.in_w as isize, job.in_h as isize);
    // SAFETY: input reads at rows `0 <= iy < in_h`, columns `0 <= x < in_w` and channels
    // below the segment's (validated by `check`); V writes below `36 * WINO2_NT * ci`.
    unsafe {
        let mut ci_off = 0;
        for sg in job.segs {
            let base = sg.data.as_ptr();
            for t in 0..nt {
                let x0 = 4 * (t0 + t) as isize - 1;
                let y0 = oy as isize - 1;
                let at = |a: usize, b: usize| -> Option<usize> {
                    let (y, x) = (y0 + a as isize, x0 + b as isize);
                    (y >= 0 && y < in_h && x >= 0 && x < in_w)
                        .then(|| (y as usize * job.in_w + x as usize) * sg.stride)
                };
                let mut c = 0;
                while c + lanes <= sg.channels {
                    // Rows first: cols[j2][a] = (B^T along x of input row a)[j2].
                    let mut cols = [[s.splat(0.0); 6]; 6];
                    for a in 0..6 {
                        let mut d = [s.splat(0.0); 6];
                        for (b, dv) in d.iter_mut().enumerate() {
                            if let Some(off) = at(a, b) {
                                *dv = s.load(base.add(off + c));
                            }
                        }
                        for (col, v) in cols.iter_mut().zip(wino_bt(s, &d)) {
                            col[a] = v;
                        }
                    }
                    for (j2, col) in cols.iter().enumerate() {
                        let v = wino_bt(s, col);
                        for (j1, vv) in v.iter().enumerate() {
                            let p = j1 * 6 + j2;
                            s.store(vp.add((p * WINO2_NT + t) * ci + ci_off + c), *vv);
                        }
                    }
                    c += lanes;
                }
                while c < sg.channels {
                    let mut cols = [[0f32; 6]; 6];
                    for a in 0..6 {
                        let mut d = [0f32; 6];
                        for (b, dv) in d.iter_mut().enumerate() {
                            if let Some(off) = at(a, b) {
                                *dv = *base.add(off + c);
                            }
                        }
                        for (col, v) in cols.iter_mut().zip(wino_bt_scalar(&d)) {
                            col[a] = v;
                        }
                    }
                    for (j2, col) in cols.iter().enumerate() {
                        let v = wino_bt_scalar(col);
                        for (j1, vv) in v.iter().enumerate() {
                            let p = j1 * 6 + j2;
                            *vp.add((p * WINO2_NT + t) * ci + ci_off + c) = *vv;
                        }
                    }
                    c += 1;
                }
            }
            ci_off += sg.channels;
        }
    }
}

/// 2-D output transform `A^T M A` of a group, bias, addend and activation into the four
/// output rows `out` (starting at row `oy`).
///
/// # Safety
/// As [`wino2_rows4`]; `mp` holds the group's GEMM results for every output vector.
#[inline(always)]
unsafe fn wino2_output<S: Simd>(
    s: S,
    job: &ConvJob<'_>,
    oy: usize,
    t0: usize,
    nt: usize,
    mp: *const f32,
    out: &mut [f32],
) {
    let lanes = S::LANES;
    let (co, co_pad) = (job.co, job.co_pad);
    let row_len = job.out_w * co;
    // SAFETY: M reads below the group's extent and `co.div_ceil(LANES) * LANES <= co_pad`;
    // output and addend accesses at rows `oy .. oy + 4 <= out_h`, columns below `out_w`,
    // channels below `co` (partial at the tail).
    unsafe {
        for t in 0..nt {
            let xb = 4 * (t0 + t);
            let nx = (job.out_w - xb).min(4);
            let mut c0 = 0;
            while c0 < co {
                let n = (co - c0).min(lanes);
                // Along x first: cols[i2][j1] = (A^T over j2 of row j1)[i2].
                let mut cols = [[s.splat(0.0); 6]; 4];
                for j1 in 0..6 {
                    let mut m = [s.splat(0.0); 6];
                    for (j2, mv) in m.iter_mut().enumerate() {
                        *mv = s.load(mp.add(((j1 * 6 + j2) * WINO2_NT + t) * co_pad + c0));
                    }
                    for (col, v) in cols.iter_mut().zip(wino_at(s, &m)) {
                        col[j1] = v;
                    }
                }
                let b = s.load(job.bias.as_ptr().add(c0));
                for (i2, col) in cols.iter().enumerate().take(nx) {
                    let y = wino_at(s, col);
                    for (i1, yv) in y.iter().enumerate() {
                        let x = xb + i2;
                        let mut val = s.add(*yv, b);
                        if let Some(add) = job.addend {
                            let ap = add.as_ptr().add(((oy + i1) * job.out_w + x) * co + c0);
                            let addv = if n == lanes {
                                s.load(ap)
                            } else {
                                load_partial(s, ap, n)
                            };
                            val = s.add(val, addv);
                        }
                        val = activate(s, job.act, val);
                        let op = out.as_mut_ptr().add(i1 * row_len + x * co + c0);
                        if n == lanes {
                            s.store(op, val);
                        } else {
                            store_partial(s, op, val, n);
                        }
                    }
                }
                c0 += lanes;
            }
        }
    }
}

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

/// The banded dot products of one quarter-resolution row and their top-K.
///
/// `left` is the row's normalised left features `[w][f]`; `right_t` the row's right features
/// transposed to `[f][pre + w]` with `pre` leading zeros (`pre >= round_up(dq, 16)`), so that
/// candidate `d` of column `x` reads column `pre + x - d`. Writes `top_cost`/`top_disp`
/// `[w][k]`: costs `scale * <l, r>` (0 where `x - d < 0`) sorted descending, ties to lower `d`.
pub(crate) struct CostRow<'a> {
    pub left: &'a [f32],
    pub right_t: &'a [f32],
    pub w: usize,
    pub f: usize,
    pub pre: usize,
    pub dq: usize,
    pub k: usize,
    pub scale: f32,
}

impl CostRow<'_> {
    fn check(&self, top_cost: &[f32], top_disp: &[f32]) {
        assert!(self.left.len() >= self.w * self.f);
        assert!(self.right_t.len() >= self.f * (self.pre + self.w));
        assert!(self.pre >= self.dq.div_ceil(16) * 16);
        assert!(self.k >= 1 && self.k <= self.dq && self.dq <= 1024);
        assert!(top_cost.len() >= self.w * self.k && top_disp.len() >= self.w * self.k);
    }
}

/// # Safety
/// `row.check(top_cost, top_disp)` must have passed.
#[inline(always)]
unsafe fn cost_row<S: Simd>(s: S, row: &CostRow<'_>, top_cost: &mut [f32], top_disp: &mut [f32]) {
    let lanes = S::LANES;
    let nv = row.dq.div_ceil(lanes);
    let dq_pad = nv * lanes;
    let stride = row.pre + row.w;
    let mut costs = [0f32; 1024];
    let mut by_d = [0f32; 1024];
    let mut best_c = [0f32; 1024];
    let mut best_d = [0u32; 1024];
    if dq_pad <= 64 {
        // Padding lanes (candidates d >= dq) of the reversed layout: j' < dq_pad - dq.
        let pad = (1u64 << (dq_pad - row.dq)) - 1;
        // Two columns at a time (their top-K chains overlap), then the odd one out.
        let mut x = 0;
        while x < row.w {
            let cols = if x + 1 < row.w { 2 } else { 1 };
            let base = row.pre + x + 1 - dq_pad;
            // SAFETY: as below: columns `base ..= pre + x + cols - 1` exist in every feature row
            // of `right_t`, `left` holds `w * f`; `x * k .. (x + cols) * k` is inside the outputs.
            unsafe {
                let rp = row.right_t.as_ptr().add(base);
                let lp = row.left.as_ptr().add(x * row.f);
                let tc = &mut top_cost[x * row.k..(x + cols) * row.k];
                let td = &mut top_disp[x * row.k..(x + cols) * row.k];
                macro_rules! run {
                    ($nv:literal) => {
                        if cols == 2 {
                            let (tc0, tc1) = tc.split_at_mut(row.k);
                            let (td0, td1) = td.split_at_mut(row.k);
                            topk_regs::<S, $nv, 2>(
                                s,
                                row,
                                [lp, lp.add(row.f)],
                                [rp, rp.add(1)],
                                stride,
                                pad,
                                [tc0, tc1],
                                [td0, td1],
                            )
                        } else {
                            topk_regs::<S, $nv, 1>(s, row, [lp], [rp], stride, pad, [tc], [td])
                        }
                    };
                }
                match nv {
                    1 => run!(1),
                    2 => run!(2),
                    3 => run!(3),
                    4 => run!(4),
                    5 => run!(5),
                    6 => run!(6),
                    7 => run!(7),
                    _ => run!(8),
                }
            }
            x += cols;
        }
        return;
    }
    for x in 0..row.w {
        // Column j' of `costs` is candidate d = dq_pad - 1 - j'.
        let base = row.pre + x + 1 - dq_pad;
        let mut v0 = 0;
        while v0 < nv {
            let n = (nv - v0).min(8);
            // SAFETY: `check` guarantees `pre >= dq_pad`, so columns `base ..= pre + x` exist in
            // every feature row of `right_t`; `left` holds `w * f`; `costs` holds 1024 >= dq_pad.
            unsafe {
                let rp = row.right_t.as_ptr().add(base + v0 * lanes);
                let lp = row.left.as_ptr().add(x * row.f);
                let cp = costs.as_mut_ptr().add(v0 * lanes);
                match n {
                    1 => dots::<S, 1>(s, lp, rp, row.f, stride, cp),
                    2 => dots::<S, 2>(s, lp, rp, row.f, stride, cp),
                    3 => dots::<S, 3>(s, lp, rp, row.f, stride, cp),
                    4 => dots::<S, 4>(s, lp, rp, row.f, stride, cp),
                    5 => dots::<S, 5>(s, lp, rp, row.f, stride, cp),
                    6 => dots::<S, 6>(s, lp, rp, row.f, stride, cp),
                    7 => dots::<S, 7>(s, lp, rp, row.f, stride, cp),
                    _ => dots::<S, 8>(s, lp, rp, row.f, stride, cp),
                }
            }
            v0 += n;
        }
        // Candidates in d order (scaled), padding lanes at -inf; then K rounds of "take the
        // largest, lowest d first on ties, and knock it out".
        for d in 0..dq_pad {
            by_d[d] = if d < row.dq {
                costs[dq_pad - 1 - d] * row.scale
            } else {
                f32::NEG_INFINITY
            };
        }
        let k = row.k;
        for slot in 0..k {
            // SAFETY: `by_d` holds 1024 >= nv * LANES values.
            unsafe {
                let p = by_d.as_ptr();
                let mut mx = s.load(p);
                for v in 1..nv {
                    mx = s.max(mx, s.load(p.add(v * lanes)));
                }
                let best = s.hmax(mx);
                let mut d = 0;
                for v in 0..nv {
                    let mask = s.eq_mask(s.load(p.add(v * lanes)), best);
                    if mask != 0 {
                        d = v * lanes + mask.trailing_zeros() as usize;
                        break;
                    }
                }
                best_c[slot] = best;
                best_d[slot] = d as u32;
                by_d[d] = f32::NEG_INFINITY;
            }
        }
        top_cost[x * k..(x + 1) * k].copy_from_slice(&best_c[..k]);
        for (dst, &d) in top_disp[x * k..(x + 1) * k].iter_mut().zip(&best_d[..k]) {
            *dst = d as f32;
        }
    }
}

/// One column's dot products and top-K with all `NV * LANES <= 64` candidates held in
/// registers: lane `j'` of the concatenated vectors is candidate `d = NV * LANES - 1 - j'`, so
/// "lowest d on ties" is the highest set bit of the equality mask. Same values and the same
/// selection as the store-and-reload path.
///
/// # Safety
/// For every column: `l` readable for `row.f`, `r` readable for `(f-1)*stride + NV*LANES`;
/// `NV * LANES <= 64`, `NV * LANES >= dq`; `tc`/`td` hold `row.k <= dq` values.
#[expect(clippy::too_many_arguments, reason = "one call site per NV")]
#[inline(always)]
unsafe fn topk_regs<S: Simd, const NV: usize, const P: usize>(
    s: S,
    row: &CostRow<'_>,
    l: [*const f32; P],
    r: [*const f32; P],
    stride: usize,
    pad: u64,
    tc: [&mut [f32]; P],
    td: [&mut [f32]; P],
) {
    let lanes = S::LANES;
    let dq_pad = NV * lanes;
    let lane_bits = if lanes >= 32 {
        u32::MAX
    } else {
        (1u32 << lanes) - 1
    };
    // `P` columns side by side: each step is done for every column before the next step, so
    // the columns' dependency chains (the dot products, then K rounds of max + knock-out)
    // overlap; each column's operations are the same, in the same order, as with `P == 1`.
    let mut acc = [[s.splat(0.0); NV]; P];
    // SAFETY: offsets within the ranges stated in the function contract, for every column.
    unsafe {
        for c in 0..row.f {
            for (accp, (&lp, &rp0)) in acc.iter_mut().zip(l.iter().zip(&r)) {
                let a = s.splat(*lp.add(c));
                let rp = rp0.add(c * stride);
                for (v, accv) in accp.iter_mut().enumerate() {
                    *accv = s.fma(a, s.load(rp.add(v * lanes)), *accv);
                }
            }
        }
    }
    let scale = s.splat(row.scale);
    for accp in acc.iter_mut() {
        for (v, accv) in accp.iter_mut().enumerate() {
            let m = (pad >> (v * lanes)) as u32 & lane_bits;
            *accv = s.set_lanes(s.mul(*accv, scale), m, f32::NEG_INFINITY);
        }
    }
    for slot in 0..row.k {
        for (p, accp) in acc.iter_mut().enumerate() {
            let mut mx = accp[0];
            for accv in &accp[1..] {
                mx = s.max(mx, *accv);
            }
            let best = s.hmax(mx);
            let mut mask = 0u64;
            for (v, accv) in accp.iter().enumerate() {
                mask |= u64::from(s.eq_mask(*accv, best)) << (v * lanes);
            }
            // A NaN best matches nothing; take d = 0 then, as the reload path does.
            let jp = if mask == 0 {
                dq_pad - 1
            } else {
                63 - mask.leading_zeros() as usize
            };
            tc[p][slot] = best;
            td[p][slot] = (dq_pad - 1 - jp) as f32;
            let hit = 1u64 << jp;
            for (v, accv) in accp.iter_mut().enumerate() {
                let m = (hit >> (v * lanes)) as u32 & lane_bits;
                *accv = s.set_lanes(*accv, m, f32::NEG_INFINITY);
            }
        }
    }
}

/// `out[v*LANES + i] = sum_c l[c] * r[c*stride + v*LANES + i]` for `NV` vectors.
///
/// # Safety
/// `l` readable for `f`, `r` readable for `(f-1)*stride + NV*LANES`, `out` writable for
/// `NV*LANES`.
#[inline(always)]
unsafe fn dots<S: Simd, const NV: usize>(
    s: S,
    l: *const f32,
    r: *const f32,
    f: usize,
    stride: usize,
    out: *mut f32,
) {
    let mut acc = [s.splat(0.0); NV];
    // SAFETY: offsets within the ranges stated in the function contract.
    unsafe {
        for c in 0..f {
            let a = s.splat(*l.add(c));
            let rp = r.add(c * stride);
            for (v, accv) in acc.iter_mut().enumerate() {
                *accv = s.fma(a, s.load(rp.add(v * S::LANES)), *accv);
            }
        }
        for (v, accv) in acc.iter().enumerate() {
            s.store(out.add(v * S::LANES), *accv);
        }
    }
}

/// The sparse displacement encoding of a run of pixels (docs/model.md, the splat).
///
/// `cost`/`cand` are the pixels' top-K costs and candidate disparities `[n][k]`, `disp` their
/// current disparity `[n]`; writes `[levels * (2 * radius + 1)][n]` (channel-major: a row's
/// encoded costs are read by the 1x1 convolution that follows as a segment with channel stride
/// `n`, and written here as whole vectors). Each candidate adds
/// `(1 - a) * cost` to bin `floor(r)` and `a * cost` to the next (`r = (cand - disp) / 2^l`,
/// `a = r - floor(r)`), bins outside `-radius ..= radius` dropped; every bin sums its terms in
/// candidate order, as the reference does.
pub(crate) struct SplatJob<'a> {
    pub cost: &'a [f32],
    pub cand: &'a [f32],
    pub disp: &'a [f32],
    pub k: usize,
    pub levels: usize,
    pub radius: usize,
}

/// Accumulator slots of the splat (`levels * (2 * radius + 1)` at most).
const SPLAT_MAX_SLOTS: usize = 1024;
/// Candidates transposed per block in the splat.
const SPLAT_BLOCK: usize = 16;

impl SplatJob<'_> {
    fn check(&self, out: &[f32]) {
        let n = self.disp.len();
        assert!(self.k >= 1 && self.levels >= 1 && self.levels <= 32 && self.radius <= 1 << 20);
        assert!(self.cost.len() >= n * self.k && self.cand.len() >= n * self.k);
        assert!(self.levels * (2 * self.radius + 1) <= SPLAT_MAX_SLOTS);
        assert_eq!(out.len(), n * self.levels * (2 * self.radius + 1));
    }
}

/// One level of one candidate block of the splat, for [`splat_bins`].
struct SplatLevel<'a, V> {
    /// Current disparity of the group's pixels.
    d0: V,
    /// `2^-level`.
    inv: V,
    /// Candidate-major costs and candidate disparities, `kb` rows of LANES.
    cbuf: &'a [f32],
    dbuf: &'a [f32],
    kb: usize,
}

/// Adds the block's terms to `NB` consecutive bins, the first being bin `bin0`.
///
/// # Safety
/// `slots` holds `NB * LANES` values; `cbuf`/`dbuf` hold `kb * LANES`.
#[inline(always)]
unsafe fn splat_bins<S: Simd, const NB: usize>(
    s: S,
    lv: &SplatLevel<'_, S::V>,
    slots: &mut [f32],
    bin0: f32,
) {
    let lanes = S::LANES;
    debug_assert!(slots.len() >= NB * lanes && lv.cbuf.len() >= lv.kb * lanes);
    let one = s.splat(1.0);
    // SAFETY: the loads and stores stay within `slots`, `cbuf` and `dbuf`, as the function's
    // contract states.
    unsafe {
        let mut a: [S::V; NB] = std::array::from_fn(|b| s.load(slots.as_ptr().add(b * lanes)));
        for jj in 0..lv.kb {
            let c = s.load(lv.cbuf.as_ptr().add(jj * lanes));
            let dd = s.sub(s.load(lv.dbuf.as_ptr().add(jj * lanes)), lv.d0);
            let r = s.mul(dd, lv.inv);
            let fl = s.floor(r);
            let frac = s.sub(r, fl);
            let w0 = s.mul(s.sub(one, frac), c);
            let w1 = s.mul(frac, c);
            for (b, av) in a.iter_mut().enumerate() {
                let bin = bin0 + b as f32;
                *av = s.add_where_eq(*av, fl, s.splat(bin), w0);
                *av = s.add_where_eq(*av, fl, s.splat(bin - 1.0), w1);
            }
        }
        for (b, av) in a.iter().enumerate() {
            s.store(slots.as_mut_ptr().add(b * lanes), *av);
        }
    }
}

/// # Safety
/// `job.check(out)` must have passed.
///
/// Pixels go in the lanes: a group of `LANES` pixels is transposed to candidate-major order,
/// then every bin of every level compares each candidate's `floor(r)` with its own index and
/// adds `(1 - a) * cost` (equal) or `a * cost` (one below) under that mask. Bins outside the
/// range are never touched, so nothing is scattered; each bin still sums its terms in candidate
/// order with the reference's products, so the result is bit-identical to it.
#[inline(always)]
unsafe fn splat_rows<S: Simd>(s: S, job: &SplatJob<'_>, out: &mut [f32]) {
    let lanes = S::LANES;
    let (k, radius) = (job.k, job.radius);
    let bins = 2 * radius + 1;
    let nc = job.levels * bins;
    let n = job.disp.len();
    let mut acc = [0f32; SPLAT_MAX_SLOTS * 16];
    let mut cbuf = [0f32; SPLAT_BLOCK * 16];
    let mut dbuf = [0f32; SPLAT_BLOCK * 16];
    let mut dtmp = [0f32; 16];
    let mut g = 0;
    while g < n {
        let nv = (n - g).min(lanes);
        acc[..nc * lanes].fill(0.0);
        dtmp[..lanes].fill(0.0);
        dtmp[..nv].copy_from_slice(&job.disp[g..g + nv]);
        // SAFETY: `dtmp` holds 16 >= LANES values.
        let d0 = unsafe { s.load(dtmp.as_ptr()) };
        let mut j0 = 0;
        while j0 < k {
            let kb = (k - j0).min(SPLAT_BLOCK);
            // Transpose: lane `i` of block row `jj` is candidate `j0 + jj` of pixel `g + i`;
            // lanes past the group's end carry cost 0 and are never written out.
            if nv < lanes {
                cbuf.fill(0.0);
                dbuf.fill(0.0);
            }
            let cost = &job.cost[g * k..(g + nv) * k];
            let cand = &job.cand[g * k..(g + nv) * k];
            for i in 0..nv {
                let (cr, dr) = (
                    &cost[i * k + j0..i * k + j0 + kb],
                    &cand[i * k + j0..i * k + j0 + kb],
                );
                for jj in 0..kb {
                    cbuf[jj * lanes + i] = cr[jj];
                    dbuf[jj * lanes + i] = dr[jj];
                }
            }
            let mut inv = 1.0f32;
            for l in 0..job.levels {
                let lv = SplatLevel {
                    d0,
                    inv: s.splat(inv),
                    cbuf: &cbuf,
                    dbuf: &dbuf,
                    kb,
                };
                let slots = &mut acc[l * bins * lanes..(l + 1) * bins * lanes];
                if bins == 9 {
                    // SAFETY: `slots` holds 9 * LANES values.
                    unsafe { splat_bins::<S, 9>(s, &lv, slots, -(radius as f32)) };
                } else {
                    for (b0, chunk) in slots.chunks_mut(lanes).enumerate() {
                        // SAFETY: every chunk holds LANES values.
                        unsafe { splat_bins::<S, 1>(s, &lv, chunk, b0 as f32 - radius as f32) };
                    }
                }
                inv *= 0.5;
            }
            j0 += kb;
        }
        // Channel-major output: the group's lanes are consecutive pixels of channel `ch`.
        for ch in 0..nc {
            let src = &acc[ch * lanes..ch * lanes + nv];
            let dst = &mut out[ch * n + g..ch * n + g + nv];
            if nv == lanes {
                // SAFETY: both slices hold exactly LANES values.
                unsafe { s.store(dst.as_mut_ptr(), s.load(src.as_ptr())) };
            } else {
                dst.copy_from_slice(src);
            }
        }
        g += nv;
    }
}

/// Convex upsampling of one quarter row `y` (docs/model.md section 5).
///
/// `mask` is the row's `[w][144]` logits, `disp` the whole quarter disparity `[h][w]`; writes
/// full-resolution rows `4y .. 4y + out.len() / width` (cropped to `width` columns).
pub(crate) struct UpRow<'a> {
    pub mask: &'a [f32],
    pub disp: &'a [f32],
    pub h: usize,
    pub w: usize,
    pub y: usize,
    pub width: usize,
}

impl UpRow<'_> {
    fn check(&self, out: &[f32]) {
        assert!(self.mask.len() >= self.w * 144);
        assert!(self.disp.len() >= self.h * self.w && self.y < self.h);
        assert!(self.width <= 4 * self.w && self.width > 0);
        assert!(out.len().is_multiple_of(self.width) && out.len() / self.width <= 4);
    }
}

/// # Safety
/// `row.check(out)` must have passed.
#[inline(always)]
unsafe fn upsample_row<S: Simd>(s: S, row: &UpRow<'_>, out: &mut [f32]) {
    let (h, w, y) = (row.h, row.w, row.y);
    let rows_out = out.len() / row.width;
    let ys = [y.saturating_sub(1), y, (y + 1).min(h - 1)];
    let mut sub = [0f32; 16];
    for x in 0..w {
        let xs = [x.saturating_sub(1), x, (x + 1).min(w - 1)];
        let mut dn = [0f32; 9];
        for (a, &yy) in ys.iter().enumerate() {
            for (b, &xx) in xs.iter().enumerate() {
                dn[a * 3 + b] = 4.0 * row.disp[yy * w + xx];
            }
        }
        let mut c = 0;
        while c < 16 {
            // SAFETY: `check` guarantees 144 mask values per column; `c + LANES <= 16` since
            // LANES divides 16; `sub` holds 16.
            unsafe {
                let mp = row.mask.as_ptr().add(x * 144 + c);
                let mut m = [s.splat(0.0); 9];
                for (n, mv) in m.iter_mut().enumerate() {
                    *mv = s.load(mp.add(n * 16));
                }
                let mut mx = m[0];
                for mv in &m[1..] {
                    mx = s.max(mx, *mv);
                }
                let mut sum = s.splat(0.0);
                let mut acc = s.splat(0.0);
                for (n, mv) in m.iter().enumerate() {
                    let e = exp(s, s.sub(*mv, mx));
                    sum = s.add(sum, e);
                    acc = s.fma(e, s.splat(dn[n]), acc);
                }
                s.store(sub.as_mut_ptr().add(c), s.div(acc, sum));
            }
            c += S::LANES;
        }
        for i in 0..rows_out {
            for j in 0..4 {
                let xo = 4 * x + j;
                if xo < row.width {
                    out[i * row.width + xo] = sub[i * 4 + j];
                }
            }
        }
    }
}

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

fn conv_rows_portable(job: &ConvJob<'_>, oy0: usize, out: &mut [f32]) {
    job.check(oy0, out);
    // SAFETY: `check` passed.
    unsafe { conv_rows::<Portable, 2, 4, 3, 2, 2>(Portable, job, oy0, out) }
}

fn cost_row_portable(row: &CostRow<'_>, top_cost: &mut [f32], top_disp: &mut [f32]) {
    row.check(top_cost, top_disp);
    // SAFETY: `check` passed.
    unsafe { cost_row(Portable, row, top_cost, top_disp) }
}

fn upsample_row_portable(row: &UpRow<'_>, out: &mut [f32]) {
    row.check(out);
    // SAFETY: `check` passed.
    unsafe { upsample_row(Portable, row, out) }
}

fn splat_portable(job: &SplatJob<'_>, out: &mut [f32]) {
    job.check(out);
    // SAFETY: `check` passed.
    unsafe { splat_rows(Portable, job, out) }
}

impl Kernels {
    /// The table for `isa`, or `None` if this CPU lacks it.
    pub fn new(isa: Isa) -> Option<Self> {
        if !isa.is_available() {
            return None;
        }
        match isa {
            Isa::Scalar => Some(Self {
                isa,
                conv_rows: conv_rows_portable,
                cost_row: cost_row_portable,
                upsample_row: upsample_row_portable,
                splat: splat_portable,
            }),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2Fma => Some(x86::avx2_kernels()),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => Some(x86::avx512_kernels()),
            #[cfg(not(target_arch = "x86_64"))]
            Isa::Avx2Fma | Isa::Avx512 => None,
        }
    }
}

/// `exp` of each value with the given ISA's vector code (for tests and benches).
pub(crate) fn exp_slice(isa: Isa, values: &mut [f32]) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 if isa.is_available() => x86::exp_slice(isa, values),
        _ => exp_slice_generic(Portable, values),
    }
}

/// One strip of a JPEG encoding with the given ISA's compilation of the encoder's array loops.
pub(crate) fn jpeg_strip(isa: Isa, job: &mut crate::jpeg::StripJob<'_>) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 if isa.is_available() => x86::jpeg_strip(isa, job),
        _ => crate::jpeg::encode_strip(crate::jpeg::ArrayTransform, job),
    }
}

/// The block transform of one JPEG block as the encoder runs it on `isa` (for tests).
#[cfg(any(test, feature = "reference"))]
pub(crate) fn jpeg_block(
    isa: Isa,
    block: &[f32; 64],
    tables: &crate::jpeg::ComponentTables,
    zz: &mut [i32; 64],
) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 if isa.is_available() => x86::jpeg_block(isa, block, tables, zz),
        _ => crate::jpeg::transform(block, tables, zz),
    }
}

/// `dst.copy_from_slice(src)` (equal lengths, checked by the caller) with the non-temporal
/// stores of `isa` where it has them.
pub(crate) fn stream_copy_u8(isa: Isa, src: &[u8], dst: &mut [u8]) {
    assert_eq!(src.len(), dst.len(), "stream copy of unequal lengths");
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 if isa.is_available() => x86::stream_copy(isa, src, dst),
        _ => dst.copy_from_slice(src),
    }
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

/// One map computation (`crate::maps`) with the given ISA's compilation of its loops.
pub(crate) fn map_job(isa: Isa, job: &mut crate::maps::MapJob<'_>) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 if isa.is_available() => x86::map_job(isa, job),
        _ => crate::maps::run_job(job),
    }
}

/// One reprojection (`crate::reproject`) with the given ISA's compilation of its loops.
pub(crate) fn reproject_job(isa: Isa, job: &mut crate::reproject::ReprojectJob<'_>) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 if isa.is_available() => x86::reproject_job(isa, job),
        _ => crate::reproject::run_job(job),
    }
}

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

/// The fp32 FMA throughput probe of one ISA: `(flops performed, checksum)`.
pub(crate) fn fma_peak(isa: Isa, rounds: usize) -> Option<(f64, f32)> {
    if !isa.is_available() {
        return None;
    }
    let flops = |lanes: usize| (rounds * 24 * lanes * 2) as f64;
    match isa {
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2Fma | Isa::Avx512 => x86::fma_peak(isa, rounds).map(|v| (flops(isa.lanes()), v)),
        _ => Some((flops(8), fma_chains(Portable, rounds))),
    }
}
