//! Convex upsampling of the quarter-resolution disparity ([`UpRow`]).

use crate::simd::{Simd, dispatch, exp};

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

dispatch!(
    /// The upsampling entry point of `isa`.
    pub(super) fn upsample_row_entry(row: &UpRow<'_>, out: &mut [f32]) = unsafe upsample_row,
    after row.check(out)
);
