//! Naive oracles written straight from docs/model.md: channels-first (`[C, H, W]`) loops with
//! no blocking, no SIMD and no sharing of code with the engine. Used by tests and as the
//! benchmarks' baseline.

use crate::layers::{Conv, Layers};
use crate::{ImageRef, Model, WeightsError};

/// A `[c, h, w]` map.
#[derive(Debug, Clone, PartialEq)]
pub struct Map {
    /// Channels.
    pub c: usize,
    /// Height.
    pub h: usize,
    /// Width.
    pub w: usize,
    /// Values, channels first.
    pub data: Vec<f32>,
}

impl Map {
    /// A zero map.
    pub fn zeros(c: usize, h: usize, w: usize) -> Self {
        Self {
            c,
            h,
            w,
            data: vec![0.0; c * h * w],
        }
    }

    /// Value at `(c, y, x)`.
    pub fn at(&self, c: usize, y: usize, x: usize) -> f32 {
        self.data[(c * self.h + y) * self.w + x]
    }

    /// Channels `a..b`.
    pub fn channels(&self, a: usize, b: usize) -> Self {
        let n = self.h * self.w;
        Self {
            c: b - a,
            h: self.h,
            w: self.w,
            data: self.data[a * n..b * n].to_vec(),
        }
    }

    /// Concatenation along channels.
    pub fn cat(parts: &[&Map]) -> Self {
        let mut out = Map::zeros(0, parts[0].h, parts[0].w);
        for p in parts {
            out.c += p.c;
            out.data.extend_from_slice(&p.data);
        }
        out
    }

    /// Applies `f` to every value.
    pub fn map(mut self, f: impl Fn(f32) -> f32) -> Self {
        for v in &mut self.data {
            *v = f(*v);
        }
        self
    }

    /// Converts to channels-last `[h, w, c]`.
    pub fn to_hwc(&self) -> Vec<f32> {
        let n = self.h * self.w;
        let mut out = vec![0.0; self.data.len()];
        for c in 0..self.c {
            for p in 0..n {
                out[p * self.c + c] = self.data[c * n + p];
            }
        }
        out
    }

    /// From channels-last `[h, w, c]`.
    pub fn from_hwc(c: usize, h: usize, w: usize, hwc: &[f32]) -> Self {
        let mut m = Map::zeros(c, h, w);
        for ch in 0..c {
            for p in 0..h * w {
                m.data[ch * h * w + p] = hwc[p * c + ch];
            }
        }
        m
    }
}

/// `k x k` convolution with stride, zero padding `k / 2`, and bias; `weight [co][ci][k][k]`.
pub fn conv2d(x: &Map, weight: &[f32], bias: &[f32], co: usize, k: usize, stride: usize) -> Map {
    let pad = k / 2;
    let oh = (x.h + 2 * pad - k) / stride + 1;
    let ow = (x.w + 2 * pad - k) / stride + 1;
    let mut out = Map::zeros(co, oh, ow);
    for o in 0..co {
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = f64::from(bias[o]);
                for i in 0..x.c {
                    for ky in 0..k {
                        for kx in 0..k {
                            let iy = (oy * stride + ky) as isize - pad as isize;
                            let ix = (ox * stride + kx) as isize - pad as isize;
                            if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                                continue;
                            }
                            let wv = weight[((o * x.c + i) * k + ky) * k + kx];
                            acc += f64::from(wv) * f64::from(x.at(i, iy as usize, ix as usize));
                        }
                    }
                }
                out.data[(o * oh + oy) * ow + ox] = acc as f32;
            }
        }
    }
    out
}

/// `1 / (1 + e^-x)`.
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

fn relu(x: f32) -> f32 {
    x.max(0.0)
}

/// Top-K of the dense cost volume: `(cost [K, h, w], disp [K, h, w])`, costs
/// `s * <fl(x,y), fr(x-d,y)>` (0 where `x - d < 0`), sorted descending, ties to lower `d`.
pub fn cost_topk(fl: &Map, fr: &Map, dq: usize, k: usize, scale: f32) -> (Map, Map) {
    let (h, w) = (fl.h, fl.w);
    let mut cost = Map::zeros(k, h, w);
    let mut disp = Map::zeros(k, h, w);
    for y in 0..h {
        for x in 0..w {
            let mut cands: Vec<(f32, usize)> = (0..dq)
                .map(|d| {
                    if x < d {
                        return (0.0, d);
                    }
                    let dot: f32 = (0..fl.c).map(|c| fl.at(c, y, x) * fr.at(c, y, x - d)).sum();
                    (scale * dot, d)
                })
                .collect();
            // Stable sort: equal costs keep ascending d.
            cands.sort_by(|a, b| b.0.total_cmp(&a.0));
            for (j, &(c, d)) in cands.iter().take(k).enumerate() {
                cost.data[(j * h + y) * w + x] = c;
                disp.data[(j * h + y) * w + x] = d as f32;
            }
        }
    }
    (cost, disp)
}

/// Sparse displacement encoding: `corr [levels * (2 * radius + 1), h, w]`.
pub fn splat(cost: &Map, disp: &Map, d: &Map, radius: usize, levels: usize) -> Map {
    let bins = 2 * radius + 1;
    let mut out = Map::zeros(levels * bins, d.h, d.w);
    for y in 0..d.h {
        for x in 0..d.w {
            for k in 0..cost.c {
                for l in 0..levels {
                    let r = (disp.at(k, y, x) - d.at(0, y, x)) / 2f32.powi(l as i32);
                    let b0 = r.floor();
                    let a = r - b0;
                    for (b, wgt) in [(b0 as i64, 1.0 - a), (b0 as i64 + 1, a)] {
                        if b.unsigned_abs() as usize <= radius {
                            let ch = l * bins + (b + radius as i64) as usize;
                            out.data[(ch * d.h + y) * d.w + x] += wgt * cost.at(k, y, x);
                        }
                    }
                }
            }
        }
    }
    out
}

/// Convex upsampling (`mask [144, h, w]`, `d [1, h, w]`) cropped to `height x width`.
pub fn convex_upsample(mask: &Map, d: &Map, height: usize, width: usize) -> Vec<f32> {
    let mut out = vec![0.0; height * width];
    for yo in 0..height {
        for xo in 0..width {
            let (y, i, x, j) = (yo / 4, yo % 4, xo / 4, xo % 4);
            let logits: Vec<f32> = (0..9).map(|n| mask.at(n * 16 + i * 4 + j, y, x)).collect();
            let mx = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let e: Vec<f32> = logits.iter().map(|l| (l - mx).exp()).collect();
            let sum: f32 = e.iter().sum();
            let mut acc = 0.0;
            for (n, en) in e.iter().enumerate() {
                let (dy, dx) = (n as isize / 3 - 1, n as isize % 3 - 1);
                let yy = (y as isize + dy).clamp(0, d.h as isize - 1) as usize;
                let xx = (x as isize + dx).clamp(0, d.w as isize - 1) as usize;
                acc += en / sum * 4.0 * d.at(0, yy, xx);
            }
            out[yo * width + xo] = acc;
        }
    }
    out
}

/// Every intermediate of one frame, channels first, named as in the fixtures.
#[derive(Debug, Clone)]
pub struct Trace {
    /// `features.left`.
    pub features_left: Map,
    /// `features.right`.
    pub features_right: Map,
    /// `context`.
    pub context: Map,
    /// `hidden.init`.
    pub hidden_init: Map,
    /// `topk.cost`.
    pub topk_cost: Map,
    /// `topk.disp`.
    pub topk_disp: Map,
    /// `corr.iter1`.
    pub corr_iter1: Map,
    /// `disp.iter{i}`.
    pub disp_iters: Vec<Map>,
    /// `hidden.final`.
    pub hidden_final: Map,
    /// `disp.full` `[H, W]`.
    pub disp_full: Vec<f32>,
}

/// The convolution `layer` over `x` with `stride`.
fn layer(layer: &Conv<&[f32]>, x: &Map, stride: usize) -> Map {
    conv2d(
        x,
        layer.weight,
        layer.bias,
        layer.out_channels,
        layer.kernel,
        stride,
    )
}

/// The tensors of a validated model.
///
/// # Panics
///
/// If `model` lacks a tensor its configuration names, which [`Model`]'s validation rules out.
fn layers(model: &Model) -> Layers<&[f32]> {
    Layers::of_model(model).unwrap_or_else(|e| panic!("{e}"))
}

/// `img` resized to `dst_width x dst_height` from the definition of the engine's input scale:
/// output pixel `(X, Y)` samples the input bilinearly at `((X + 1/2) * width / dst_width - 1/2,
/// (Y + 1/2) * height / dst_height - 1/2)` (OpenCV's `INTER_LINEAR` grid), positions clamped to
/// the image, each axis' weight rounded half up to a multiple of 1/2048 (OpenCV's 8-bit
/// fixed point), the value rounded half up; returned in `img`'s pixel format with a row stride
/// of `dst_width * bytes_per_pixel`.
pub fn resize_bilinear(img: &ImageRef<'_>, dst_width: usize, dst_height: usize) -> Vec<u8> {
    let (w, h) = (img.width(), img.height());
    let bpp = img.format().bytes_per_pixel();
    let (bytes, stride) = (img.bytes(), img.row_stride_bytes());
    // (first pixel, second pixel, weight of the second) along one axis.
    let taps = |o: usize, src: usize, dst: usize| -> (usize, usize, f64) {
        let pos = (o as f64 + 0.5) * src as f64 / dst as f64 - 0.5;
        if pos <= 0.0 {
            return (0, 0, 0.0);
        }
        if pos >= (src - 1) as f64 {
            return (src - 1, src - 1, 0.0);
        }
        let lo = pos.floor();
        // The fraction from exact integers: ((2o + 1) src - dst) mod 2 dst over 2 dst.
        let num = ((2 * o + 1) * src - dst) as f64;
        let frac = num - 2.0 * dst as f64 * lo;
        let weight = ((frac * 1024.0 / dst as f64) + 0.5).floor() / 2048.0;
        (lo as usize, lo as usize + 1, weight)
    };
    let at = |x: usize, y: usize, c: usize| f64::from(bytes[y * stride + x * bpp + c]);
    let mut out = vec![0u8; dst_width * dst_height * bpp];
    for yo in 0..dst_height {
        let (y0, y1, fy) = taps(yo, h, dst_height);
        for xo in 0..dst_width {
            let (x0, x1, fx) = taps(xo, w, dst_width);
            for c in 0..bpp {
                let v = (1.0 - fy) * ((1.0 - fx) * at(x0, y0, c) + fx * at(x1, y0, c))
                    + fy * ((1.0 - fx) * at(x0, y1, c) + fx * at(x1, y1, c));
                out[(yo * dst_width + xo) * bpp + c] = (v + 0.5).floor() as u8;
            }
        }
    }
    out
}

/// The input-scale output: `full` (`src_width x src_height` disparities on the network's grid)
/// reduced to `width x height` by averaging it over each output pixel's footprint (the
/// rectangle `[x, x + 1) * src_width / width` by `[y, y + 1) * src_height / height`, partly
/// covered pixels weighted by their overlap) and converted to input pixels (times
/// `width / src_width`).
pub fn area_downsample_disparity(
    full: &[f32],
    (src_width, src_height): (usize, usize),
    (width, height): (usize, usize),
) -> Vec<f32> {
    let (sx, sy) = (
        src_width as f64 / width as f64,
        src_height as f64 / height as f64,
    );
    let overlap = |a0: f64, a1: f64, j: usize| (a1.min(j as f64 + 1.0) - a0.max(j as f64)).max(0.0);
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        let (b0, b1) = (y as f64 * sy, (y + 1) as f64 * sy);
        for x in 0..width {
            let (a0, a1) = (x as f64 * sx, (x + 1) as f64 * sx);
            let mut acc = 0.0;
            for j in b0.floor() as usize..(b1.ceil() as usize).min(src_height) {
                for i in a0.floor() as usize..(a1.ceil() as usize).min(src_width) {
                    acc += overlap(a0, a1, i)
                        * overlap(b0, b1, j)
                        * f64::from(full[j * src_width + i]);
                }
            }
            out.push((acc / (sx * sy) / sx) as f32);
        }
    }
    out
}

/// The padded, normalised input `[3, H_pad, W_pad]`.
pub fn input(img: &ImageRef<'_>) -> Map {
    let hp = img.height().div_ceil(8) * 8;
    let wp = img.width().div_ceil(8) * 8;
    let mut m = Map::zeros(3, hp, wp);
    for y in 0..hp {
        for x in 0..wp {
            let px = img.rgb_clamped(x, y);
            for (c, &v) in px.iter().enumerate() {
                m.data[(c * hp + y) * wp + x] = 2.0 * (f32::from(v) / 255.0) - 1.0;
            }
        }
    }
    m
}

/// Encoder: `(trunk, normalised features)`.
///
/// # Panics
///
/// If `model` lacks a tensor its configuration names, which [`Model`]'s validation rules out.
pub fn encode(model: &Model, img: &ImageRef<'_>) -> (Map, Map) {
    encode_with(&layers(model), img)
}

fn encode_with(layers: &Layers<&[f32]>, img: &ImageRef<'_>) -> (Map, Map) {
    let x = input(img);
    let s = layer(&layers.stem, &x, 2).map(relu);
    let mut t = layer(&layers.down, &s, 2).map(relu);
    for block in &layers.res {
        let a = layer(&block.conv1, &t, 1).map(relu);
        let b = layer(&block.conv2, &a, 1);
        for (tv, bv) in t.data.iter_mut().zip(&b.data) {
            *tv = relu(*tv + bv);
        }
    }
    let mut f = layer(&layers.head, &t, 1);
    let n = f.h * f.w;
    for p in 0..n {
        let norm = (0..f.c)
            .map(|ch| f.data[ch * n + p].powi(2))
            .sum::<f32>()
            .sqrt()
            .max(1e-6);
        for ch in 0..f.c {
            f.data[ch * n + p] /= norm;
        }
    }
    (t, f)
}

/// The whole network on one pair. `warm` supplies `(D [1,h,w], h [Hc,h,w])`; cold otherwise.
///
/// # Panics
///
/// If `model` lacks a tensor its configuration names, which [`Model`]'s validation rules out
/// ([`try_forward`] returns that as an error).
pub fn forward(
    model: &Model,
    left: &ImageRef<'_>,
    right: &ImageRef<'_>,
    iters: usize,
    warm: Option<(&Map, &Map)>,
) -> Trace {
    try_forward(model, left, right, iters, warm).unwrap_or_else(|e| panic!("{e}"))
}

/// [`forward`], with an error naming a tensor the model lacks or holds at another shape.
pub fn try_forward(
    model: &Model,
    left: &ImageRef<'_>,
    right: &ImageRef<'_>,
    iters: usize,
    warm: Option<(&Map, &Map)>,
) -> Result<Trace, WeightsError> {
    let c = model.config();
    let layers = Layers::of_model(model)?;
    let (hc, cc) = (c.hidden_channels, c.context_channels);
    let (tl, fl) = encode_with(&layers, left);
    let (_, fr) = encode_with(&layers, right);
    let cv = layer(&layers.context, &tl, 1);
    let hidden_init_cold = cv.channels(0, hc).map(f32::tanh);
    let ctx = cv.channels(hc, hc + cc).map(relu);
    let scale = layers.cost_scale();
    let (tc, td) = cost_topk(&fl, &fr, c.num_candidates(), c.top_k, scale);
    let (mut d, mut h) = match warm {
        // A warm start begins inside the searched range [0, Dq] (NaN as 0), docs/model.md.
        Some((d, h)) => {
            let dq = c.num_candidates() as f32;
            (
                d.clone()
                    .map(|v| if v.is_nan() { 0.0 } else { v.clamp(0.0, dq) }),
                h.clone(),
            )
        }
        None => (Map::zeros(1, fl.h, fl.w), hidden_init_cold),
    };
    let hidden_init = h.clone();
    let mut disp_iters = Vec::new();
    let mut corr_iter1 = None;
    for _ in 0..iters {
        let corr = splat(&tc, &td, &d, c.radius, c.levels);
        let cm = layer(&layers.corr, &corr, 1).map(relu);
        corr_iter1.get_or_insert(corr);
        let m = layer(&layers.motion, &Map::cat(&[&cm, &d]), 1).map(relu);
        let x = Map::cat(&[&m, &d, &ctx]);
        let hx = Map::cat(&[&h, &x]);
        let z = layer(&layers.gru.z, &hx, 1).map(sigmoid);
        let r = layer(&layers.gru.r, &hx, 1).map(sigmoid);
        let mut rh = h.clone();
        for (v, rv) in rh.data.iter_mut().zip(&r.data) {
            *v *= rv;
        }
        let q = layer(&layers.gru.q, &Map::cat(&[&rh, &x]), 1).map(f32::tanh);
        for ((hv, zv), qv) in h.data.iter_mut().zip(&z.data).zip(&q.data) {
            *hv = (1.0 - zv) * *hv + zv * qv;
        }
        let u = layer(&layers.head1, &h, 1).map(relu);
        let dd = layer(&layers.head2, &u, 1);
        for (dv, ddv) in d.data.iter_mut().zip(&dd.data) {
            *dv += ddv;
        }
        disp_iters.push(d.clone());
    }
    let v = layer(&layers.up1, &h, 1).map(relu);
    let mask = layer(&layers.up2, &v, 1);
    let disp_full = convex_upsample(&mask, &d, left.height(), left.width());
    Ok(Trace {
        features_left: fl,
        features_right: fr,
        context: ctx,
        hidden_init,
        topk_cost: tc,
        topk_disp: td,
        corr_iter1: corr_iter1.unwrap_or_else(|| Map::zeros(0, 0, 0)),
        disp_iters,
        hidden_final: h,
        disp_full,
    })
}
