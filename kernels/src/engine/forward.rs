//! The forward pass of docs/model.md over channels-last (HWC) maps, stage by stage: encoder
//! and context, cost volume, GRU iterations, upsampling.

use std::time::Instant;

use rayon::prelude::*;

use super::api::{InferReport, Internals, WarmState, hwc_to_chw_into, rows_chw_to_chw_into};
use super::bands::band_rows;
use super::pack::{Packed, PackedConv, motion_stride};
use super::scratch::{Geom, Scratch};
use crate::ops::conv::{ConvJob, Epi, Seg};
use crate::ops::{Kernels, cost::CostRow, splat::SplatJob, upsample::UpRow};
use crate::simd::Act;
use crate::{ImageRef, ModelConfig};

/// Borrowed pieces of an engine for one forward pass.
pub(super) struct Forward<'a> {
    pub(super) cfg: &'a ModelConfig,
    pub(super) p: &'a Packed,
    pub(super) k: Kernels,
    pub(super) g: Geom,
    pub(super) threads: usize,
}

/// The convolution `pc` over `segs` (each an `in_h x in_w` HWC map), zero padding `k / 2`.
fn conv_job<'a>(
    pc: &'a PackedConv,
    segs: &'a [Seg<'a>],
    in_h: usize,
    in_w: usize,
    act: Act,
    addend: Option<&'a [f32]>,
    epi: Epi<'a>,
) -> ConvJob<'a> {
    let pad = pc.k / 2;
    ConvJob {
        segs,
        in_h,
        in_w,
        out_h: (in_h + 2 * pad - pc.k) / pc.stride + 1,
        out_w: (in_w + 2 * pad - pc.k) / pc.stride + 1,
        k: pc.k,
        stride: pc.stride,
        pad,
        weights: &pc.weights,
        weights_t: &pc.weights_t,
        wino: &pc.wino,
        wino2: &pc.wino2,
        bias: &pc.bias,
        co: pc.co,
        co_pad: pc.co_pad,
        act,
        addend,
        epi,
    }
}

impl Forward<'_> {
    /// Runs `f(first_row, rows_chunk)` over `out` split into bands of whole rows.
    fn par_rows<F>(&self, out: &mut [f32], row_len: usize, f: F)
    where
        F: Fn(usize, &mut [f32]) + Sync + Send,
    {
        let rows = out.len() / row_len.max(1);
        let band = band_rows(rows, self.threads);
        out.par_chunks_mut(band * row_len)
            .enumerate()
            .for_each(|(b, chunk)| f(b * band, chunk));
    }

    /// A convolution over `segs` (each an `in_h x in_w` HWC map) into `out`.
    #[expect(
        clippy::too_many_arguments,
        reason = "one call site per layer reads clearest flat"
    )]
    fn conv(
        &self,
        pc: &PackedConv,
        segs: &[Seg<'_>],
        in_h: usize,
        in_w: usize,
        act: Act,
        addend: Option<&[f32]>,
        out: &mut [f32],
    ) {
        self.conv_epi(pc, segs, in_h, in_w, act, addend, Epi::None, out);
    }

    /// [`Self::conv`] with an epilogue step after the activation.
    #[expect(
        clippy::too_many_arguments,
        reason = "one call site per layer reads clearest flat"
    )]
    fn conv_epi(
        &self,
        pc: &PackedConv,
        segs: &[Seg<'_>],
        in_h: usize,
        in_w: usize,
        act: Act,
        addend: Option<&[f32]>,
        epi: Epi<'_>,
        out: &mut [f32],
    ) {
        let job = conv_job(pc, segs, in_h, in_w, act, addend, epi);
        let (out_h, out_w) = (job.out_h, job.out_w);
        let kern = self.k.conv_rows;
        let out = &mut out[..out_h * out_w * pc.co];
        self.par_rows(out, out_w * pc.co, |oy0, chunk| kern(&job, oy0, chunk));
    }

    /// Encoder up to the trunk (into `trunk[0]`) and normalised features.
    fn encode(&self, img: ImageRef<'_>, s: &mut Scratch, feat: FeatSlot) {
        let c = self.cfg;
        let g = self.g;
        let p = self.p;
        // Stem: a 3x3 stride-2 convolution read from u8 rows mapped three at a time (virtual
        // replicate padding to the multiple of 8, zero padding of the convolution).
        let mut lut = [0f32; 256];
        for (v, l) in lut.iter_mut().enumerate() {
            *l = 2.0 * (v as f32 / 255.0) - 1.0;
        }
        let stem_row = g.w2 * p.stem.co;
        let row_len = g.stem_row_len();
        let in_w = row_len / 3;
        let band = band_rows(g.h2, self.threads);
        let kern = self.k.conv_rows;
        s.stem_out
            .par_chunks_mut(band * stem_row)
            .zip(s.stem_rows.par_chunks_mut(3 * row_len))
            .enumerate()
            .for_each(|(b, (out, window))| {
                // `window` holds input rows 2 oy - 1 ..= 2 oy + 1 of output row `oy`, each
                // behind one zero pixel (the convolution's left padding; row -1 is all zero),
                // so the stem is a 3x3 stride-2 convolution without padding over it. The
                // packed 1x1 weights over the 27 window values `(ky * 3 + kx) * 3 + c` are
                // laid out exactly as those of that convolution.
                let map_row = |iy: i64, dst: &mut [f32]| {
                    dst[..3].fill(0.0);
                    if iy < 0 {
                        dst.fill(0.0);
                    } else {
                        img.map_row_rgb_clamped(iy as usize, &lut, &mut dst[3..]);
                    }
                };
                let rows = out.len() / stem_row;
                for r in 0..rows {
                    let oy = b * band + r;
                    let top = 2 * oy as i64 - 1;
                    if r == 0 {
                        for (ky, dst) in window.chunks_exact_mut(row_len).enumerate() {
                            map_row(top + ky as i64, dst);
                        }
                    } else {
                        // Row 2 oy - 1 was the previous window's last row.
                        window.copy_within(2 * row_len..3 * row_len, 0);
                        let (_, next) = window.split_at_mut(row_len);
                        let (mid, last) = next.split_at_mut(row_len);
                        map_row(top + 1, mid);
                        map_row(top + 2, last);
                    }
                    let seg = [Seg {
                        data: window,
                        stride: 3,
                        channels: 3,
                        channel_stride: 1,
                    }];
                    let job = ConvJob {
                        segs: &seg,
                        in_h: 3,
                        in_w,
                        out_h: 1,
                        out_w: g.w2,
                        k: 3,
                        stride: 2,
                        pad: 0,
                        weights: &p.stem.weights,
                        weights_t: &[],
                        wino: &[],
                        wino2: &[],
                        bias: &p.stem.bias,
                        co: p.stem.co,
                        co_pad: p.stem.co_pad,
                        act: Act::Relu,
                        addend: None,
                        epi: Epi::None,
                    };
                    kern(&job, 0, &mut out[r * stem_row..(r + 1) * stem_row]);
                }
            });
        let [t0, t1, t2] = &mut s.trunk;
        let c0 = c.stem_channels;
        let c1 = c.trunk_channels;
        self.conv(
            &p.down,
            &[seg(&s.stem_out, c0)],
            g.h2,
            g.w2,
            Act::Relu,
            None,
            t0,
        );
        for (conv1, conv2) in &p.res {
            self.conv(conv1, &[seg(t0, c1)], g.h, g.w, Act::Relu, None, t1);
            self.conv(conv2, &[seg(t1, c1)], g.h, g.w, Act::Relu, Some(t0), t2);
            std::mem::swap(t0, t2);
        }
        let f = c.feature_channels;
        let feat = match feat {
            FeatSlot::Left => &mut s.feat_l,
            FeatSlot::Right => &mut s.feat_r,
        };
        self.conv(&p.head, &[seg(t0, c1)], g.h, g.w, Act::None, None, feat);
        self.par_rows(feat, g.w * f, |_, chunk| {
            for px in chunk.chunks_exact_mut(f) {
                // Eight interleaved partial sums (vectorisable; the naive reference sums in
                // channel order, a difference of a few ulp).
                let mut partial = [0f32; 8];
                let mut lanes = px.chunks_exact(8);
                for lane in &mut lanes {
                    for (acc, v) in partial.iter_mut().zip(lane) {
                        *acc += v * v;
                    }
                }
                let tail: f32 = lanes.remainder().iter().map(|v| v * v).sum();
                let norm = (partial.iter().sum::<f32>() + tail).sqrt().max(1e-6);
                for v in px {
                    *v /= norm;
                }
            }
        });
    }

    /// The whole network on one pair: features and context, the cost volume, `iters` GRU
    /// iterations from the state in `state` (cold: from the context network's `h0` and `D = 0`),
    /// and the upsampled disparity into `out`. Records the stages' wall times in `report` and the
    /// captured intermediates in `internals`.
    #[expect(
        clippy::too_many_arguments,
        reason = "the engine's split borrows, passed once"
    )]
    pub(super) fn run(
        &self,
        left: ImageRef<'_>,
        right: ImageRef<'_>,
        cold: bool,
        iters: usize,
        s: &mut Scratch,
        state: &mut WarmState,
        mut internals: Option<&mut Internals>,
        report: &mut InferReport,
        out: &mut [f32],
    ) {
        self.encode_pair(left, right, cold, s, state, report);
        if let Some(int) = internals.as_deref_mut() {
            self.capture_encoding(s, state, int);
        }
        self.cost_volume(s, report);
        if let Some(int) = internals.as_deref_mut() {
            let (np, kk) = (self.g.pixels(), self.cfg.top_k);
            hwc_to_chw_into(&s.top_cost, np, kk, &mut int.topk_cost);
            hwc_to_chw_into(&s.top_disp, np, kk, &mut int.topk_disp);
        }
        self.iterations(iters, s, state, internals.as_deref_mut(), report);
        self.upsample(s, state, report, out);
        if let Some(int) = internals
            && int.capture.everything()
        {
            let hc = self.cfg.hidden_channels;
            hwc_to_chw_into(&state.hidden, self.g.pixels(), hc, &mut int.hidden_final);
        }
    }

    /// Both encoders and, from the left trunk, the context, its GRU precomputations and (cold)
    /// the initial state.
    fn encode_pair(
        &self,
        left: ImageRef<'_>,
        right: ImageRef<'_>,
        cold: bool,
        s: &mut Scratch,
        state: &mut WarmState,
        report: &mut InferReport,
    ) {
        let c = self.cfg;
        let p = self.p;
        let cc = c.context_channels;
        let (h, w) = (self.g.h, self.g.w);
        let t = Instant::now();
        self.encode(left, s, FeatSlot::Left);
        // Context from the left trunk (trunk[0] holds it until the right image is encoded).
        let t_ctx = Instant::now();
        let trunk = seg(&s.trunk[0], c.trunk_channels);
        if cold {
            self.conv(&p.ctx_h, &[trunk], h, w, Act::Tanh, None, &mut state.hidden);
            state.disparity.fill(0.0);
        }
        self.conv(&p.ctx_c, &[trunk], h, w, Act::Relu, None, &mut s.ctx);
        let ctx_seg = [seg(&s.ctx, cc)];
        self.conv(&p.zr_ctx, &ctx_seg, h, w, Act::None, None, &mut s.zr_ctx);
        self.conv(&p.q_ctx, &ctx_seg, h, w, Act::None, None, &mut s.q_ctx);
        let ctx_time = t_ctx.elapsed();
        self.encode(right, s, FeatSlot::Right);
        report.timings.encode = t.elapsed() - ctx_time;
        report.timings.context = ctx_time;
    }

    /// Records the features, the context and the initial hidden state (under [`Capture::All`])
    /// and readies the per-iteration buffers.
    ///
    /// [`Capture::All`]: crate::Capture::All
    fn capture_encoding(&self, s: &Scratch, state: &WarmState, int: &mut Internals) {
        let c = self.cfg;
        let (hc, cc) = (c.hidden_channels, c.context_channels);
        let np = self.g.pixels();
        let (h, w) = (self.g.h, self.g.w);
        int.quarter_height = h;
        int.quarter_width = w;
        if int.capture.everything() {
            hwc_to_chw_into(&s.feat_l, np, c.feature_channels, &mut int.features_left);
            hwc_to_chw_into(&s.feat_r, np, c.feature_channels, &mut int.features_right);
            hwc_to_chw_into(&s.ctx, np, cc, &mut int.context);
            hwc_to_chw_into(&state.hidden, np, hc, &mut int.hidden_init);
        }
        let Internals {
            disp_iters, spare, ..
        } = int;
        spare.append(disp_iters);
    }

    /// Top-K of the dense cost volume of the normalised features.
    fn cost_volume(&self, s: &mut Scratch, report: &mut InferReport) {
        let c = self.cfg;
        let g = self.g;
        let p = self.p;
        let (h, w) = (g.h, g.w);
        // Cost volume: transpose the right features per row behind `pre` zero columns.
        let t = Instant::now();
        let f = c.feature_channels;
        let rt_row = f * (g.pre + w);
        let feat_r = &s.feat_r;
        self.par_rows(&mut s.right_t, rt_row, |y0, chunk| {
            for (r, rows) in chunk.chunks_exact_mut(rt_row).enumerate() {
                let y = y0 + r;
                for ch in 0..f {
                    let dst = &mut rows[ch * (g.pre + w)..(ch + 1) * (g.pre + w)];
                    dst[..g.pre].fill(0.0);
                    for x in 0..w {
                        dst[g.pre + x] = feat_r[(y * w + x) * f + ch];
                    }
                }
            }
        });
        let kk = c.top_k;
        let band = band_rows(h, self.threads);
        let kern = self.k.cost_row;
        let (feat_l, right_t) = (&s.feat_l, &s.right_t);
        let scale = p.cost_scale;
        let dq = c.num_candidates();
        s.top_cost
            .par_chunks_mut(band * w * kk)
            .zip(s.top_disp.par_chunks_mut(band * w * kk))
            .enumerate()
            .for_each(|(b, (tc, td))| {
                let rows = tc.len() / (w * kk);
                for r in 0..rows {
                    let y = b * band + r;
                    let row = CostRow {
                        left: &feat_l[y * w * f..(y + 1) * w * f],
                        right_t: &right_t[y * rt_row..(y + 1) * rt_row],
                        w,
                        f,
                        pre: g.pre,
                        dq,
                        k: kk,
                        scale,
                    };
                    let span = r * w * kk..(r + 1) * w * kk;
                    kern(&row, &mut tc[span.clone()], &mut td[span]);
                }
            });
        report.timings.cost_volume = t.elapsed();
    }

    /// `iters` GRU iterations: displacement encoding, GRU update and disparity head, each
    /// iteration's residual into `report`.
    fn iterations(
        &self,
        iters: usize,
        s: &mut Scratch,
        state: &mut WarmState,
        mut internals: Option<&mut Internals>,
        report: &mut InferReport,
    ) {
        let (h, w) = (self.g.h, self.g.w);
        let np = self.g.pixels();
        let t = Instant::now();
        let nc = self.cfg.corr_channels();
        for it in 0..iters {
            self.encode_displacements(s, state);
            if let Some(int) = internals.as_deref_mut()
                && it + 1 == int.encoded_cost_iteration
            {
                rows_chw_to_chw_into(&s.corr, h, w, nc, &mut int.encoded_cost);
            }
            if self.p.zr.k == 1 && self.p.q.k == 1 {
                self.gru_update_1x1(s, state);
            } else {
                self.gru_update(s, state);
            }
            report.residuals[it] = self.update_disparity(s, state, np);
            if let Some(int) = internals.as_deref_mut() {
                let mut d = int.spare.pop().unwrap_or_default();
                d.clear();
                d.extend_from_slice(&state.disparity);
                int.disp_iters.push(d);
            }
        }
        report.timings.iterations = t.elapsed();
    }

    /// The sparse displacement encoding of the top-K around the current disparity and its 1x1
    /// convolution `c = relu(conv(corr))`, into `s.corr` and `s.cbuf`.
    fn encode_displacements(&self, s: &mut Scratch, state: &WarmState) {
        let c = self.cfg;
        let p = self.p;
        let (h, w) = (self.g.h, self.g.w);
        let kk = c.top_k;
        let nc = c.corr_channels();
        // Splat and c = relu(conv1x1(corr)) row by row: each row's `L * (2 dmax + 1)` encoded
        // channels are read back by the 1x1 convolution while still in cache.
        {
            let (tc, td, disp) = (&s.top_cost, &s.top_disp, &state.disparity);
            let (splat, conv_rows) = (self.k.splat, self.k.conv_rows);
            let (levels, radius) = (c.levels, c.radius);
            let pc = &p.corr;
            let band = band_rows(h, self.threads);
            let cm = pc.co;
            s.corr
                .par_chunks_mut(band * w * nc)
                .zip(s.cbuf[..h * w * cm].par_chunks_mut(band * w * cm))
                .enumerate()
                .for_each(|(b, (corr, cout))| {
                    for (r, (crow, orow)) in corr
                        .chunks_exact_mut(w * nc)
                        .zip(cout.chunks_exact_mut(w * cm))
                        .enumerate()
                    {
                        let p0 = (b * band + r) * w;
                        let job = SplatJob {
                            cost: &tc[p0 * kk..(p0 + w) * kk],
                            cand: &td[p0 * kk..(p0 + w) * kk],
                            disp: &disp[p0..p0 + w],
                            k: kk,
                            levels,
                            radius,
                        };
                        splat(&job, crow);
                        // The row's encoded costs, channel-major (`[nc][w]`).
                        let segs = [Seg {
                            data: crow,
                            stride: 1,
                            channels: nc,
                            channel_stride: w,
                        }];
                        let job = conv_job(pc, &segs, 1, w, Act::Relu, None, Epi::None);
                        conv_rows(&job, 0, orow);
                    }
                });
        }
    }

    /// Channels of the GRU's state `Hc`, of the motion features `M`, and per pixel of the
    /// motion features' buffer.
    fn gru_channels(&self) -> (usize, usize, usize) {
        let c = self.cfg;
        (c.hidden_channels, c.motion_channels, motion_stride(c))
    }

    /// One GRU update with 1x1 gates, row by row.
    fn gru_update_1x1(&self, s: &mut Scratch, state: &mut WarmState) {
        let p = self.p;
        let (hc, m, ms) = self.gru_channels();
        let (h, w) = (self.g.h, self.g.w);
        // 1x1 GRU: motion features, z/r gates and the candidate row by row, so each
        // row's motion features and `[z, r * h]` are read back while still in cache.
        // Row y's state is read by its gates before its update overwrites it; other
        // rows are untouched. The motion convolution reads the encoded costs and the
        // disparity, which no task writes here.
        let (cbuf, disp) = (&s.cbuf, &state.disparity);
        let (zr_ctx, q_ctx) = (&s.zr_ctx, &s.q_ctx);
        let conv_rows = self.k.conv_rows;
        let (pzr, pq) = (&p.zr, &p.q);
        let band = band_rows(h, self.threads);
        let motion_segs = [seg(cbuf, m), seg(disp, 1)];
        let motion_job = conv_job(&p.motion, &motion_segs, h, w, Act::Relu, None, Epi::None);
        state.hidden[..h * w * hc]
            .par_chunks_mut(band * w * hc)
            .zip(s.zr[..h * w * 2 * hc].par_chunks_mut(band * w * 2 * hc))
            .zip(s.mbuf[..h * w * ms].par_chunks_mut(band * w * ms))
            .enumerate()
            .for_each(|(b, ((hid, zr), mb))| {
                let rows = mb.len() / (w * ms);
                for (r, (hrow, zrow)) in hid
                    .chunks_exact_mut(w * hc)
                    .zip(zr.chunks_exact_mut(w * 2 * hc))
                    .enumerate()
                {
                    let y = b * band + r;
                    let p0 = y * w;
                    // Motion features four rows at a time (the 2-D Winograd tile).
                    if r % 4 == 0 {
                        let n = (rows - r).min(4);
                        conv_rows(&motion_job, y, &mut mb[r * w * ms..(r + n) * w * ms]);
                    }
                    let mrow_out = &mb[r * w * ms..(r + 1) * w * ms];
                    let mrow = Seg {
                        data: mrow_out,
                        stride: ms,
                        channels: m - 1,
                        channel_stride: 1,
                    };
                    let drow = &disp[p0..p0 + w];
                    {
                        let segs = [seg(hrow, hc), mrow, seg(drow, 1)];
                        let job = conv_job(
                            pzr,
                            &segs,
                            1,
                            w,
                            Act::Sigmoid,
                            Some(&zr_ctx[p0 * 2 * hc..(p0 + w) * 2 * hc]),
                            Epi::MulUpper {
                                other: hrow,
                                split: hc,
                            },
                        );
                        conv_rows(&job, 0, zrow);
                    }
                    let rh = Seg {
                        data: &zrow[hc..],
                        stride: 2 * hc,
                        channels: hc,
                        channel_stride: 1,
                    };
                    let segs = [rh, mrow, seg(drow, 1)];
                    let job = conv_job(
                        pq,
                        &segs,
                        1,
                        w,
                        Act::Tanh,
                        Some(&q_ctx[p0 * hc..(p0 + w) * hc]),
                        Epi::Blend {
                            z: zrow,
                            z_stride: 2 * hc,
                        },
                    );
                    conv_rows(&job, 0, hrow);
                }
            });
    }

    /// One GRU update with `g x g` gates, one convolution over the whole map at a time.
    fn gru_update(&self, s: &mut Scratch, state: &mut WarmState) {
        let p = self.p;
        let (hc, m, ms) = self.gru_channels();
        let (h, w) = (self.g.h, self.g.w);
        let dseg = seg(&state.disparity, 1);
        self.conv(
            &p.motion,
            &[seg(&s.cbuf, m), dseg],
            h,
            w,
            Act::Relu,
            None,
            &mut s.mbuf,
        );
        let mseg = Seg {
            data: &s.mbuf,
            stride: ms,
            channels: m - 1,
            channel_stride: 1,
        };
        // [z, r * h] in one pass: sigmoid gates, the r half multiplied by h in the epilogue.
        self.conv_epi(
            &p.zr,
            &[seg(&state.hidden, hc), mseg, dseg],
            h,
            w,
            Act::Sigmoid,
            Some(&s.zr_ctx),
            Epi::MulUpper {
                other: &state.hidden,
                split: hc,
            },
            &mut s.zr,
        );
        // q = tanh(conv([r * h, m, D]) + ctx part), and h = (1 - z) h + z q in place.
        let rh = Seg {
            data: &s.zr[hc..],
            stride: 2 * hc,
            channels: hc,
            channel_stride: 1,
        };
        self.conv_epi(
            &p.q,
            &[rh, mseg, dseg],
            h,
            w,
            Act::Tanh,
            Some(&s.q_ctx),
            Epi::Blend {
                z: &s.zr,
                z_stride: 2 * hc,
            },
            &mut state.hidden,
        );
    }

    /// The disparity head: `D += head(h)`; returns `mean |ΔD|` over the `np` quarter cells.
    fn update_disparity(&self, s: &mut Scratch, state: &mut WarmState, np: usize) -> f32 {
        let c = self.cfg;
        let p = self.p;
        let hc = c.hidden_channels;
        let (h, w) = (self.g.h, self.g.w);
        self.conv(
            &p.head1,
            &[seg(&state.hidden, hc)],
            h,
            w,
            Act::Relu,
            None,
            &mut s.u,
        );
        self.conv(
            &p.head2,
            &[seg(&s.u, c.head_channels)],
            h,
            w,
            Act::None,
            None,
            &mut s.delta,
        );
        let mut sum = 0f64;
        for (d, &dd) in state.disparity.iter_mut().zip(&s.delta) {
            *d += dd;
            sum += f64::from(dd.abs());
        }
        (sum / np as f64) as f32
    }

    /// The mask head and convex upsampling of the disparity into `out`.
    fn upsample(
        &self,
        s: &mut Scratch,
        state: &WarmState,
        report: &mut InferReport,
        out: &mut [f32],
    ) {
        let c = self.cfg;
        let g = self.g;
        let p = self.p;
        let hc = c.hidden_channels;
        let (h, w) = (g.h, g.w);
        let t = Instant::now();
        self.conv(
            &p.up1,
            &[seg(&state.hidden, hc)],
            h,
            w,
            Act::Relu,
            None,
            &mut s.v,
        );
        // The mask head and the convex upsampling quarter row by quarter row: each row's 144
        // mask channels are read back while still in cache.
        let (kern, conv_rows) = (self.k.upsample_row, self.k.conv_rows);
        let disp = &state.disparity;
        let width = g.width;
        let band = band_rows(h, self.threads);
        let v_seg = [seg(&s.v, c.upsample_channels)];
        let mask_job = conv_job(&p.up2, &v_seg, h, w, Act::None, None, Epi::None);
        out.par_chunks_mut(band * 4 * width)
            .zip(s.mask.par_chunks_mut(w * 144))
            .enumerate()
            .for_each(|(b, (rows, mask))| {
                for (r, chunk) in rows.chunks_mut(4 * width).enumerate() {
                    let y = b * band + r;
                    conv_rows(&mask_job, y, mask);
                    let row = UpRow {
                        mask,
                        disp,
                        h,
                        w,
                        y,
                        width,
                    };
                    kern(&row, chunk);
                }
            });
        report.timings.upsample = t.elapsed();
    }
}

/// Which feature buffer an encoder pass writes.
#[derive(Clone, Copy)]
enum FeatSlot {
    Left,
    Right,
}

/// A whole HWC map of `channels` channels as one input segment.
fn seg(data: &[f32], channels: usize) -> Seg<'_> {
    Seg {
        data,
        stride: channels,
        channels,
        channel_stride: 1,
    }
}
