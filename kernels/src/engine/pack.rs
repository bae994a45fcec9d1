//! Weight packing: every layer's PyTorch tensors laid out once for the SIMD kernels.

use crate::ModelConfig;
use crate::layers::{Conv, Layers};
use crate::ops::conv::winograd;

/// A convolution's weights packed for the kernels: `[tap][ci][co_pad]`, bias `[co_pad]`.
pub(super) struct PackedConv {
    pub(super) weights: Vec<f32>,
    /// `[tap][ci]` for single-output convolutions, else empty.
    pub(super) weights_t: Vec<f32>,
    /// Winograd F(4, 3) weights (see [`PackedConv::with_winograd`]), else empty.
    pub(super) wino: Vec<f32>,
    /// The 2-D Winograd F(4x4, 3x3) weights of the same convolutions, else empty.
    pub(super) wino2: Vec<f32>,
    pub(super) bias: Vec<f32>,
    pub(super) co: usize,
    pub(super) co_pad: usize,
    pub(super) k: usize,
    pub(super) stride: usize,
}

impl PackedConv {
    /// Packs `co` outputs over `ci` inputs of a `k x k` convolution; `w(o, i, ky, kx)`, `b(o)`.
    fn new(
        co: usize,
        ci: usize,
        k: usize,
        stride: usize,
        w: impl Fn(usize, usize, usize, usize) -> f32,
        b: impl Fn(usize) -> f32,
    ) -> Self {
        let co_pad = co.div_ceil(16) * 16;
        let mut weights = vec![0.0; k * k * ci * co_pad];
        for ky in 0..k {
            for kx in 0..k {
                for i in 0..ci {
                    for o in 0..co {
                        weights[((ky * k + kx) * ci + i) * co_pad + o] = w(o, i, ky, kx);
                    }
                }
            }
        }
        let mut bias = vec![0.0; co_pad];
        for (o, v) in bias.iter_mut().enumerate().take(co) {
            *v = b(o);
        }
        let weights_t = if co == 1 {
            (0..k * k * ci).map(|i| weights[i * co_pad]).collect()
        } else {
            Vec::new()
        };
        Self {
            weights,
            weights_t,
            wino: Vec::new(),
            wino2: Vec::new(),
            bias,
            co,
            co_pad,
            k,
            stride,
        }
    }

    /// Writes all `co_pad` outputs (the padded ones are `act(0)`, i.e. 0 under ReLU): the
    /// output map then has `co_pad` channels per pixel and every tile takes the full-vector
    /// epilogue; consumers read the first `co` channels of each pixel.
    fn with_padded_outputs(mut self) -> Self {
        self.co = self.co_pad;
        self
    }

    /// Adds the Winograd transforms when `enabled` and the shape takes them (3x3, stride 1,
    /// within the kernel's channel limits); the convolution then runs by Winograd wherever it
    /// is called without a GRU epilogue.
    fn with_winograd(mut self, enabled: bool) -> Self {
        let ci = self.weights.len() / (self.k * self.k * self.co_pad);
        if enabled
            && let Some((wino, wino2)) = winograd::wino_transforms(
                &self.weights,
                self.k,
                self.stride,
                ci,
                self.co,
                self.co_pad,
            )
        {
            (self.wino, self.wino2) = (wino, wino2);
        }
        self
    }

    /// A plain PyTorch `[co][ci][k][k]` tensor with output rows `co_range` and input columns
    /// `ci_map[i]` (original input index of packed input `i`); bias optional.
    fn from_torch(
        w: &[f32],
        b: Option<&[f32]>,
        ci_orig: usize,
        k: usize,
        stride: usize,
        co_range: std::ops::Range<usize>,
        ci_map: &[usize],
    ) -> Self {
        let co0 = co_range.start;
        Self::new(
            co_range.len(),
            ci_map.len(),
            k,
            stride,
            |o, i, ky, kx| w[(((co0 + o) * ci_orig + ci_map[i]) * k + ky) * k + kx],
            |o| b.map_or(0.0, |b| b[co0 + o]),
        )
    }
}

pub(super) struct Packed {
    pub(super) stem: PackedConv,
    pub(super) down: PackedConv,
    pub(super) res: Vec<(PackedConv, PackedConv)>,
    pub(super) head: PackedConv,
    pub(super) ctx_h: PackedConv,
    pub(super) ctx_c: PackedConv,
    pub(super) corr: PackedConv,
    pub(super) motion: PackedConv,
    pub(super) zr_ctx: PackedConv,
    pub(super) zr: PackedConv,
    pub(super) q_ctx: PackedConv,
    pub(super) q: PackedConv,
    pub(super) head1: PackedConv,
    pub(super) head2: PackedConv,
    pub(super) up1: PackedConv,
    pub(super) up2: PackedConv,
    /// `exp(cost.log_scale)`, the scale of the cost volume's dot products.
    pub(super) cost_scale: f32,
}

impl Packed {
    /// Packs every layer of a `c` network; `winograd` adds the Winograd transforms to the plain
    /// convolutions that take them (the GRU's, fused with their epilogues, always run directly).
    pub(super) fn new(layers: &Layers<&[f32]>, c: &ModelConfig, winograd: bool) -> Self {
        let conv = |layer: &Conv<&[f32]>, stride: usize, co: std::ops::Range<usize>| {
            let map: Vec<usize> = (0..layer.in_channels).collect();
            let (ci, k) = (layer.in_channels, layer.kernel);
            PackedConv::from_torch(layer.weight, Some(layer.bias), ci, k, stride, co, &map)
        };
        let plain = |layer: &Conv<&[f32]>, stride: usize| {
            conv(layer, stride, 0..layer.out_channels).with_winograd(winograd)
        };
        let (stem_w, stem_b) = (layers.stem.weight, layers.stem.bias);
        let stem = PackedConv::new(
            c.stem_channels,
            27,
            1,
            1,
            |o, i, _, _| {
                let (tap, ch) = (i / 3, i % 3);
                stem_w[((o * 3 + ch) * 3 + tap / 3) * 3 + tap % 3]
            },
            |o| stem_b[o],
        );
        let (hc, m, cc) = (c.hidden_channels, c.motion_channels, c.context_channels);
        let g = c.gru_kernel;
        let gin = hc + m + cc;
        let main_map: Vec<usize> = (0..hc + m).collect();
        let ctx_map: Vec<usize> = (hc + m..gin).collect();
        let gru = &layers.gru;
        let (zw, zb, rw, rb) = (gru.z.weight, gru.z.bias, gru.r.weight, gru.r.bias);
        let (qw, qb) = (gru.q.weight, gru.q.bias);
        let zr_pick = |map: &[usize], with_bias: bool| {
            let idx = |o: usize, i: usize, ky: usize, kx: usize| {
                let (w, o) = if o < hc { (zw, o) } else { (rw, o - hc) };
                w[((o * gin + map[i]) * g + ky) * g + kx]
            };
            PackedConv::new(2 * hc, map.len(), g, 1, idx, |o| {
                if !with_bias {
                    0.0
                } else if o < hc {
                    zb[o]
                } else {
                    rb[o - hc]
                }
            })
        };
        let res = layers
            .res
            .iter()
            .map(|block| (plain(&block.conv1, 1), plain(&block.conv2, 1)))
            .collect();
        Self {
            stem,
            down: plain(&layers.down, 2),
            res,
            head: plain(&layers.head, 1),
            ctx_h: conv(&layers.context, 1, 0..hc).with_winograd(winograd),
            ctx_c: conv(&layers.context, 1, hc..hc + cc).with_winograd(winograd),
            corr: plain(&layers.corr, 1),
            motion: conv(&layers.motion, 1, 0..m - 1)
                .with_padded_outputs()
                .with_winograd(winograd),
            zr_ctx: zr_pick(&ctx_map, true),
            zr: zr_pick(&main_map, false),
            q_ctx: PackedConv::from_torch(qw, Some(qb), gin, g, 1, 0..hc, &ctx_map),
            q: PackedConv::from_torch(qw, None, gin, g, 1, 0..hc, &main_map),
            head1: plain(&layers.head1, 1),
            head2: plain(&layers.head2, 1),
            up1: plain(&layers.up1, 1),
            up2: plain(&layers.up2, 1),
            cost_scale: layers.cost_scale(),
        }
    }
}

/// Channels per pixel of the motion features' buffer: `upd.motion`'s outputs padded to whole
/// vectors ([`PackedConv::with_padded_outputs`]).
pub(super) fn motion_stride(c: &ModelConfig) -> usize {
    (c.motion_channels - 1).div_ceil(16) * 16
}
