//! The sparse displacement encoding of the top-K costs ([`SplatJob`]).

use crate::simd::{Simd, dispatch};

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

dispatch!(
    /// The splat entry point of `isa`.
    pub(super) fn splat_entry(job: &SplatJob<'_>, out: &mut [f32]) = unsafe splat_rows,
    after job.check(out)
);
