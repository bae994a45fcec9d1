//! The per-frame-size scratch arena and the frame geometry it is sized for.

use super::bands::band_rows;
use super::pack::motion_stride;
use crate::{ModelConfig, quarter_size};

/// Buffers for one frame size; allocated on the first frame of a size, then reused.
#[derive(Default)]
pub(super) struct Scratch {
    pub(super) width: usize,
    pub(super) height: usize,
    pub(super) stem_out: Vec<f32>,
    /// Per band, the stem's window of three mapped input rows (each behind one zero pixel).
    pub(super) stem_rows: Vec<f32>,
    pub(super) trunk: [Vec<f32>; 3],
    pub(super) feat_l: Vec<f32>,
    pub(super) feat_r: Vec<f32>,
    pub(super) right_t: Vec<f32>,
    pub(super) ctx: Vec<f32>,
    pub(super) zr_ctx: Vec<f32>,
    pub(super) q_ctx: Vec<f32>,
    pub(super) top_cost: Vec<f32>,
    pub(super) top_disp: Vec<f32>,
    pub(super) corr: Vec<f32>,
    pub(super) cbuf: Vec<f32>,
    pub(super) mbuf: Vec<f32>,
    pub(super) zr: Vec<f32>,
    pub(super) u: Vec<f32>,
    pub(super) delta: Vec<f32>,
    pub(super) v: Vec<f32>,
    /// One quarter row of upsampling-mask channels per band.
    pub(super) mask: Vec<f32>,
}

impl Scratch {
    /// Sizes every buffer for frames of geometry `g` split into bands for `threads` threads;
    /// keeps the buffers as they are when the last frame had the same size.
    pub(super) fn prepare(&mut self, g: Geom, c: &ModelConfig, threads: usize) {
        let p = g.pixels();
        if self.width == g.width && self.height == g.height && !self.stem_out.is_empty() {
            return;
        }
        self.width = g.width;
        self.height = g.height;
        resize(&mut self.stem_out, g.h2 * g.w2 * c.stem_channels);
        let bands = g.h2.div_ceil(band_rows(g.h2, threads));
        resize(&mut self.stem_rows, bands * 3 * g.stem_row_len());
        for t in &mut self.trunk {
            resize(t, p * c.trunk_channels);
        }
        resize(&mut self.feat_l, p * c.feature_channels);
        resize(&mut self.feat_r, p * c.feature_channels);
        resize(&mut self.right_t, g.h * c.feature_channels * (g.pre + g.w));
        resize(&mut self.ctx, p * c.context_channels);
        resize(&mut self.zr_ctx, p * 2 * c.hidden_channels);
        resize(&mut self.q_ctx, p * c.hidden_channels);
        resize(&mut self.top_cost, p * c.top_k);
        resize(&mut self.top_disp, p * c.top_k);
        resize(&mut self.corr, p * c.corr_channels());
        resize(&mut self.cbuf, p * c.motion_channels);
        resize(&mut self.mbuf, p * motion_stride(c));
        resize(&mut self.zr, p * 2 * c.hidden_channels);
        resize(&mut self.u, p * c.head_channels);
        resize(&mut self.delta, p);
        resize(&mut self.v, p * c.upsample_channels);
        resize(
            &mut self.mask,
            g.h.div_ceil(band_rows(g.h, threads)) * g.w * 144,
        );
    }

    /// Bytes the buffers hold.
    pub(super) fn capacity_bytes(&self) -> usize {
        let bufs = [
            &self.stem_out,
            &self.stem_rows,
            &self.trunk[0],
            &self.trunk[1],
            &self.trunk[2],
            &self.feat_l,
            &self.feat_r,
            &self.right_t,
            &self.ctx,
            &self.zr_ctx,
            &self.q_ctx,
            &self.top_cost,
            &self.top_disp,
            &self.corr,
            &self.cbuf,
            &self.mbuf,
            &self.zr,
            &self.u,
            &self.delta,
            &self.v,
            &self.mask,
        ];
        bufs.iter().map(|b| b.capacity() * size_of::<f32>()).sum()
    }
}

/// Makes `v` `n` zeros; gives memory back when it holds more than eight times that (a frame
/// size change to a much smaller one: the arena follows the current size instead of the largest
/// ever, while cameras alternating between sizes within 8x in pixels reuse it).
pub(super) fn resize(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
    shrink_if_oversized(v);
}

pub(super) fn shrink_if_oversized<T>(v: &mut Vec<T>) {
    if v.capacity() > 8 * v.len() + 1024 {
        v.shrink_to_fit();
    }
}

/// Geometry of one frame size: the image in pixels, and the padded half- and quarter-resolution
/// grids in cells of those grids.
#[derive(Debug, Clone, Copy)]
pub(super) struct Geom {
    /// Image width in pixels.
    pub(super) width: usize,
    /// Image height in pixels.
    pub(super) height: usize,
    /// Rows of the half-resolution grid (the stem's output).
    pub(super) h2: usize,
    /// Columns of the half-resolution grid.
    pub(super) w2: usize,
    /// Rows of the padded quarter grid.
    pub(super) h: usize,
    /// Columns of the padded quarter grid.
    pub(super) w: usize,
    /// Leading zero columns of the transposed right features.
    pub(super) pre: usize,
}

impl Geom {
    pub(super) fn new(width: usize, height: usize, cfg: &ModelConfig) -> Self {
        let (h, w) = quarter_size(height, width);
        Self {
            width,
            height,
            h2: 2 * h,
            w2: 2 * w,
            h,
            w,
            pre: cfg.num_candidates().div_ceil(16) * 16,
        }
    }

    /// Cells of the quarter grid.
    pub(super) fn pixels(&self) -> usize {
        self.h * self.w
    }

    /// Floats of one mapped stem input row: a zero pixel, then the padded width's RGB triples.
    pub(super) fn stem_row_len(&self) -> usize {
        3 * (2 * self.w2 + 1)
    }
}
