//! The cost volume of one quarter-resolution row: banded dot products of left and right
//! features and their top-K ([`CostRow`]).

use crate::simd::{Simd, dispatch};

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

dispatch!(
    /// The cost-row entry point of `isa`.
    pub(super) fn cost_row_entry(row: &CostRow<'_>, top_cost: &mut [f32], top_disp: &mut [f32])
        = unsafe cost_row,
    after row.check(top_cost, top_disp)
);
