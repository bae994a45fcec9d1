//! The Winograd paths of 3x3 stride-1 convolutions: F(4, 3) along rows and the 2-D
//! F(4x4, 3x3) for runs of four output rows.
//!
//! A 3x3 stride-1 convolution is three 1-D correlations along x (one per kernel row `ky`),
//! summed. Each runs as Winograd's minimal filtering F(4, 3) (interpolation points 0, 1, -1, 2,
//! -2, infinity): four outputs `y = A^T [(G g) . (B^T d)]` from six inputs `d` and three taps
//! `g`, 6 multiplications instead of 12. Per tile of four output pixels the six transformed
//! positions `j` are six small GEMMs `M_j[tile][co] = sum over (ky, ci) of V_j[tile][ky, ci]
//! U_j[ky, ci][co]`, which run on the same register-blocked micro-kernel shape as the direct
//! convolution (outputs in vectors times a run of tiles). Rows stay independent, so callers that
//! compute one output row at a time (the GRU pass) keep doing so.

use super::{ConvJob, Epi};
use crate::simd::{Simd, activate, load_partial, store_partial};

/// Tiles of four output pixels transformed together (a multiple of every ISA's tile run).
const WINO_NT: usize = 24;
/// Largest reduction `3 * ci` the Winograd path takes (its buffers live on the stack).
const WINO_MAX_K: usize = 192;
/// Largest `co_pad` the Winograd path takes.
const WINO_MAX_CO: usize = 64;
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
pub(super) fn wino_applies(job: &ConvJob<'_>) -> bool {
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
pub(super) unsafe fn wino_rows<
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
