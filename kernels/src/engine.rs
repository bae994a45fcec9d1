//! The engine: packed weights, a reused scratch arena, a named thread pool, and the forward pass
//! of docs/model.md over channels-last (HWC) maps.

use std::sync::Arc;
use std::time::{Duration, Instant};

use rayon::prelude::*;

use crate::match_check::{MatchCheck, check_matches};
use crate::ops::conv::winograd as simd;
use crate::ops::conv::{ConvJob, Epi, Seg};
use crate::ops::{Kernels, cost::CostRow, splat::SplatJob, upsample::UpRow};
use crate::simd::Act;
use crate::{EngineError, ImageRef, InferError, Isa, MAX_ITERS, Model, ModelConfig};

/// How an engine is built.
#[derive(Debug, Clone, Default)]
pub struct EngineOptions {
    /// Worker threads of the engine's own rayon pool (0: one per available core).
    pub threads: usize,
    /// Instruction set; `None` takes `SCV_ISA` if set, else the best this CPU has.
    pub isa: Option<Isa>,
    /// Prefix of the pool's thread names (`<prefix>-<n>`); empty gives `scv-kernel`.
    pub thread_name: String,
    /// Run every 3x3 stride-1 convolution directly instead of by Winograd (F(4x4, 3x3), F(4, 3)
    /// for leftover rows): the baseline of the benchmarks; results differ by rounding only.
    pub direct_convolutions: bool,
    /// Resolution the network runs at, relative to the input images.
    pub input_scale: InputScale,
}

/// Resolution the network runs at, relative to the input images: a factor from 1 to 4 in
/// steps of 1/4 (`"1"`, `"1.5"`, `"2"`, ... as text).
///
/// Above 1 the engine resizes both images to `scaled_len(width) x scaled_len(height)`
/// (bilinear on OpenCV's `INTER_LINEAR` grid, `image::resize_horizontal_rows` then
/// `image::resize_vertical_rows`), runs the network at that
/// size, and averages the result back over each input pixel's footprint (`image::AreaAxis`),
/// converted to input pixels: more compute (about the factor squared) for finer sub-pixel
/// matching on images whose texture is finer than the network was trained on. The network keeps
/// its trained search range on the resized grid, so it covers `max_disparity_px / factor` input
/// pixels (a wider range there finds spurious far candidates the network never learned to
/// reject). Warm state and [`Internals`] live on the resized grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct InputScale {
    quarters: u32,
}

impl Default for InputScale {
    fn default() -> Self {
        Self::ONE
    }
}

impl InputScale {
    /// The network sees the images as they are.
    pub const ONE: Self = Self { quarters: 4 };
    /// The network sees the images upsampled 2x in each direction.
    pub const TWO: Self = Self { quarters: 8 };
    /// The largest factor, 4.
    pub const MAX: Self = Self { quarters: 16 };

    /// The factor `quarters / 4`, for `quarters` in `4..=16`.
    pub fn from_quarters(quarters: u32) -> Option<Self> {
        (Self::ONE.quarters..=Self::MAX.quarters)
            .contains(&quarters)
            .then_some(Self { quarters })
    }

    /// The factor in quarters (4 is 1x).
    pub fn quarters(self) -> u32 {
        self.quarters
    }

    /// The factor.
    pub fn factor(self) -> f64 {
        f64::from(self.quarters) / 4.0
    }

    /// A length in input pixels on the network's grid: `len * factor`, rounded half up.
    pub fn scaled_len(self, len: usize) -> usize {
        (len * self.quarters as usize + 2) / 4
    }
}

impl std::fmt::Display for InputScale {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.factor())
    }
}

impl std::str::FromStr for InputScale {
    type Err = crate::InputScaleError;

    /// `"1"`, `"1.25"`, `"1.5"`, ... `"4"`.
    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let err = || crate::InputScaleError {
            text: text.to_owned(),
        };
        let value: f64 = text.trim().parse().map_err(|_| err())?;
        let quarters = value * 4.0;
        if !quarters.is_finite() || quarters.fract() != 0.0 {
            return Err(err());
        }
        Self::from_quarters(quarters as u32).ok_or_else(err)
    }
}

/// Where the recurrent state of a frame comes from.
#[derive(Debug, Clone, Copy)]
pub enum WarmStart<'a> {
    /// `D = 0`, `h = h0` from the context network.
    Cold,
    /// The engine's state after its previous frame (which must have the same size).
    Previous,
    /// A state supplied by the caller (same size as this frame).
    Explicit(&'a WarmState),
}

/// One inference request.
#[derive(Debug, Clone, Copy)]
pub struct InferRequest<'a> {
    /// GRU iterations (1 ..= [`MAX_ITERS`]).
    pub iters: usize,
    /// Initial state.
    pub warm: WarmStart<'a>,
    /// Which [`Internals`] to record (each costs a copy on the inference path).
    pub capture: Capture,
    /// GRU iteration (1-based) whose encoded displacement features a capture records
    /// ([`Internals::encoded_cost`]): 0 is taken as 1, and anything past the frame's last
    /// iteration as its last (`usize::MAX`: always the last).
    pub encoded_cost_iteration: usize,
}

/// Which of the network's intermediates a frame records in [`Internals`].
///
/// Each captured tensor is a channels-first copy made during inference, so a frame that captures
/// takes longer: at 640x480 (`fast`, input scale 1.25, a 200x150 quarter grid) [`Capture::All`]
/// copies about 26.9 MB and [`Capture::Matching`] about 7.7 MB. Tensors a level leaves out are empty.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Capture {
    /// Nothing: no copies.
    #[default]
    None,
    /// What shows how the matching went: the top-K candidate disparities and their costs, the
    /// encoded displacement features of one iteration ([`InferRequest::encoded_cost_iteration`])
    /// and the disparity after each iteration.
    Matching,
    /// [`Capture::Matching`] plus the features, the context and the hidden states before and
    /// after the iterations (every tensor of the reference trace).
    All,
}

impl Capture {
    /// Whether anything is captured.
    pub fn any(self) -> bool {
        self != Capture::None
    }

    /// Whether the features, context and hidden states are captured.
    fn everything(self) -> bool {
        self == Capture::All
    }
}

/// The recurrent state after a frame, at the padded quarter size.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WarmState {
    /// Image width the state belongs to.
    pub width: usize,
    /// Image height the state belongs to.
    pub height: usize,
    /// Padded quarter-grid width `w`.
    pub quarter_width: usize,
    /// Padded quarter-grid height `h`.
    pub quarter_height: usize,
    /// Hidden channels `Hc`.
    pub hidden_channels: usize,
    /// Quarter-resolution disparity `D`, `[h, w]` row-major, in quarter pixels.
    pub disparity: Vec<f32>,
    /// Hidden state, channels last: `[h, w, Hc]`.
    pub hidden: Vec<f32>,
}

impl WarmState {
    /// The hidden state in `[Hc, h, w]` (channels-first) order.
    pub fn hidden_chw(&self) -> Vec<f32> {
        hwc_to_chw(
            &self.hidden,
            self.quarter_height * self.quarter_width,
            self.hidden_channels,
        )
    }

    /// Builds a state from a channels-first `[Hc, h, w]` hidden state.
    pub fn from_chw(
        width: usize,
        height: usize,
        disparity: Vec<f32>,
        hidden_chw: &[f32],
        hidden_channels: usize,
    ) -> Self {
        let (quarter_height, quarter_width) = quarter_size(height, width);
        let pixels = quarter_height * quarter_width;
        let mut hidden = vec![0.0; pixels * hidden_channels];
        for c in 0..hidden_channels {
            for p in 0..pixels {
                hidden[p * hidden_channels + c] =
                    hidden_chw.get(c * pixels + p).copied().unwrap_or(0.0);
            }
        }
        Self {
            width,
            height,
            quarter_width,
            quarter_height,
            hidden_channels,
            disparity,
            hidden,
        }
    }
}

/// Network intermediates of one frame, channels first (`[C, h, w]`), as named in the fixtures.
#[derive(Debug, Clone, Default)]
pub struct Internals {
    /// Padded quarter-grid height.
    pub quarter_height: usize,
    /// Padded quarter-grid width.
    pub quarter_width: usize,
    /// `features.left` `[F, h, w]` (normalised).
    pub features_left: Vec<f32>,
    /// `features.right` `[F, h, w]`.
    pub features_right: Vec<f32>,
    /// `context` `[Cc, h, w]`.
    pub context: Vec<f32>,
    /// `hidden.init` `[Hc, h, w]`.
    pub hidden_init: Vec<f32>,
    /// `topk.cost` `[K, h, w]`.
    pub topk_cost: Vec<f32>,
    /// `topk.disp` `[K, h, w]`.
    pub topk_disp: Vec<f32>,
    /// `corr.iter{i}` `[L*(2*dmax+1), h, w]`: the encoded displacement features that iteration
    /// `i` = [`Self::encoded_cost_iteration`] took in.
    pub encoded_cost: Vec<f32>,
    /// Which iteration (1-based) `encoded_cost` belongs to.
    pub encoded_cost_iteration: usize,
    /// `disp.iter{i}` `[h, w]` for each iteration.
    pub disp_iters: Vec<Vec<f32>>,
    /// `hidden.final` `[Hc, h, w]`.
    pub hidden_final: Vec<f32>,
    /// Buffers of `disp_iters` beyond the last frame's iteration count, kept for reuse.
    spare: Vec<Vec<f32>>,
    /// What the last frame captured.
    capture: Capture,
}

impl Internals {
    /// What these internals hold (the [`Capture`] of the frame that filled them).
    pub fn capture(&self) -> Capture {
        self.capture
    }

    /// Every tensor but the per-iteration disparities ([`Self::disp_iters`]), named as in the
    /// fixtures (`corr.iter` for [`Self::encoded_cost`]); those the frame's capture left out
    /// are empty.
    pub fn tensors(&self) -> [(&'static str, &Vec<f32>); 8] {
        [
            ("features.left", &self.features_left),
            ("features.right", &self.features_right),
            ("context", &self.context),
            ("hidden.init", &self.hidden_init),
            ("topk.cost", &self.topk_cost),
            ("topk.disp", &self.topk_disp),
            ("corr.iter", &self.encoded_cost),
            ("hidden.final", &self.hidden_final),
        ]
    }
}

/// Wall time of each stage of one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTimings {
    /// Both encoders (stem to normalised features).
    pub encode: Duration,
    /// Context, initial hidden state and the GRU context precomputation.
    pub context: Duration,
    /// Dot products and top-K.
    pub cost_volume: Duration,
    /// All GRU iterations.
    pub iterations: Duration,
    /// Mask head and convex upsampling.
    pub upsample: Duration,
    /// Resizing of the input pair and averaging of the output at an input scale above 1 (zero
    /// at [`InputScale::ONE`]).
    pub resample: Duration,
    /// The whole call.
    pub total: Duration,
}

/// What one `infer` call did.
#[derive(Debug, Clone, Copy)]
pub struct InferReport {
    /// Iterations run.
    pub iters_run: usize,
    residuals: [f32; MAX_ITERS],
    /// Per-stage timings.
    pub timings: StageTimings,
    /// The ISA that ran.
    pub isa: Isa,
}

impl InferReport {
    /// `mean |ΔD|` over the padded quarter grid, one per iteration.
    pub fn residuals(&self) -> &[f32] {
        &self.residuals[..self.iters_run]
    }
}

/// `(h, w)` of the padded quarter grid for an `height x width` image.
pub fn quarter_size(height: usize, width: usize) -> (usize, usize) {
    (height.div_ceil(8) * 2, width.div_ceil(8) * 2)
}

/// [`hwc_to_chw`] into `dst`, reusing its allocation.
fn hwc_to_chw_into(src: &[f32], pixels: usize, channels: usize, dst: &mut Vec<f32>) {
    dst.clear();
    dst.resize(pixels * channels, 0.0);
    for p in 0..pixels {
        for c in 0..channels {
            dst[c * pixels + p] = src[p * channels + c];
        }
    }
}

/// `[h][channels][w]` (each row channel-major) to `[channels][h][w]`.
fn rows_chw_to_chw_into(src: &[f32], h: usize, w: usize, channels: usize, dst: &mut Vec<f32>) {
    dst.clear();
    dst.resize(h * w * channels, 0.0);
    for y in 0..h {
        for c in 0..channels {
            let row = &src[(y * channels + c) * w..(y * channels + c + 1) * w];
            dst[(c * h + y) * w..(c * h + y + 1) * w].copy_from_slice(row);
        }
    }
}

fn hwc_to_chw(src: &[f32], pixels: usize, channels: usize) -> Vec<f32> {
    let mut out = vec![0.0; pixels * channels];
    for p in 0..pixels {
        for c in 0..channels {
            out[c * pixels + p] = src[p * channels + c];
        }
    }
    out
}

/// A convolution's weights packed for the kernels: `[tap][ci][co_pad]`, bias `[co_pad]`.
struct PackedConv {
    weights: Vec<f32>,
    /// `[tap][ci]` for single-output convolutions, else empty.
    weights_t: Vec<f32>,
    /// Winograd F(4, 3) weights (see [`PackedConv::with_winograd`]), else empty.
    wino: Vec<f32>,
    /// The 2-D Winograd F(4x4, 3x3) weights of the same convolutions, else empty.
    wino2: Vec<f32>,
    bias: Vec<f32>,
    co: usize,
    co_pad: usize,
    k: usize,
    stride: usize,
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
            && let Some((wino, wino2)) =
                simd::wino_transforms(&self.weights, self.k, self.stride, ci, self.co, self.co_pad)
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

struct Packed {
    stem: PackedConv,
    down: PackedConv,
    res: Vec<(PackedConv, PackedConv)>,
    head: PackedConv,
    ctx_h: PackedConv,
    ctx_c: PackedConv,
    corr: PackedConv,
    motion: PackedConv,
    zr_ctx: PackedConv,
    zr: PackedConv,
    q_ctx: PackedConv,
    q: PackedConv,
    head1: PackedConv,
    head2: PackedConv,
    up1: PackedConv,
    up2: PackedConv,
    scale: f32,
}

fn tensor<'m>(model: &'m Model, name: &str) -> &'m [f32] {
    // Model validation guarantees every tensor of the configuration exists.
    model.tensor_data(name).unwrap_or_default()
}

impl Packed {
    /// Packs every layer; `winograd` adds the Winograd transforms to the plain convolutions
    /// that take them (the GRU's, fused with their epilogues, always run directly).
    fn new(model: &Model, winograd: bool) -> Self {
        let c = *model.config();
        let conv = |name: &str, ci: usize, k: usize, stride: usize, co: std::ops::Range<usize>| {
            let w = tensor(model, &format!("{name}.weight"));
            let b = tensor(model, &format!("{name}.bias"));
            let map: Vec<usize> = (0..ci).collect();
            PackedConv::from_torch(w, Some(b), ci, k, stride, co, &map)
        };
        let plain = |name: &str, ci: usize, k: usize, stride: usize, co: std::ops::Range<usize>| {
            conv(name, ci, k, stride, co).with_winograd(winograd)
        };
        let stem_w = tensor(model, "enc.stem.weight");
        let stem_b = tensor(model, "enc.stem.bias");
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
        let gate = |name: &str| {
            (
                tensor(model, &format!("upd.gru.{name}.weight")),
                tensor(model, &format!("upd.gru.{name}.bias")),
            )
        };
        let ((zw, zb), (rw, rb), (qw, qb)) = (gate("z"), gate("r"), gate("q"));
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
        let res = (0..c.res_blocks)
            .map(|i| {
                let t = c.trunk_channels;
                (
                    plain(&format!("enc.res{i}.conv1"), t, 3, 1, 0..t),
                    plain(&format!("enc.res{i}.conv2"), t, 3, 1, 0..t),
                )
            })
            .collect();
        let scale = tensor(model, "cost.log_scale")
            .first()
            .copied()
            .unwrap_or(0.0)
            .exp();
        Self {
            stem,
            down: plain("enc.down", c.stem_channels, 3, 2, 0..c.trunk_channels),
            res,
            head: plain("enc.head", c.trunk_channels, 1, 1, 0..c.feature_channels),
            ctx_h: plain("ctx.conv", c.trunk_channels, 1, 1, 0..hc),
            ctx_c: plain("ctx.conv", c.trunk_channels, 1, 1, hc..hc + cc),
            corr: plain("upd.corr", c.corr_channels(), 1, 1, 0..m),
            motion: conv("upd.motion", m + 1, 3, 1, 0..m - 1)
                .with_padded_outputs()
                .with_winograd(winograd),
            zr_ctx: zr_pick(&ctx_map, true),
            zr: zr_pick(&main_map, false),
            q_ctx: PackedConv::from_torch(qw, Some(qb), gin, g, 1, 0..hc, &ctx_map),
            q: PackedConv::from_torch(qw, None, gin, g, 1, 0..hc, &main_map),
            head1: plain("upd.head1", hc, 3, 1, 0..c.head_channels),
            head2: plain("upd.head2", c.head_channels, 3, 1, 0..1),
            up1: plain("up.conv1", hc, 3, 1, 0..c.upsample_channels),
            up2: plain("up.conv2", c.upsample_channels, 1, 1, 0..144),
            scale,
        }
    }
}

/// Buffers for one frame size; allocated on the first frame of a size, then reused.
#[derive(Default)]
struct Scratch {
    width: usize,
    height: usize,
    stem_out: Vec<f32>,
    /// Per band, the stem's window of three mapped input rows (each behind one zero pixel).
    stem_rows: Vec<f32>,
    trunk: [Vec<f32>; 3],
    feat_l: Vec<f32>,
    feat_r: Vec<f32>,
    right_t: Vec<f32>,
    ctx: Vec<f32>,
    zr_ctx: Vec<f32>,
    q_ctx: Vec<f32>,
    top_cost: Vec<f32>,
    top_disp: Vec<f32>,
    corr: Vec<f32>,
    cbuf: Vec<f32>,
    mbuf: Vec<f32>,
    zr: Vec<f32>,
    u: Vec<f32>,
    delta: Vec<f32>,
    v: Vec<f32>,
    /// One quarter row of upsampling-mask channels per band.
    mask: Vec<f32>,
}

/// Makes `v` `n` zeros; gives memory back when it holds more than eight times that (a frame
/// size change to a much smaller one: the arena follows the current size instead of the largest
/// ever, while cameras alternating between sizes within 8x in pixels reuse it).
fn resize(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
    shrink_if_oversized(v);
}

fn shrink_if_oversized<T>(v: &mut Vec<T>) {
    if v.capacity() > 8 * v.len() + 1024 {
        v.shrink_to_fit();
    }
}

/// Geometry of one frame size.
#[derive(Debug, Clone, Copy)]
struct Geom {
    width: usize,
    height: usize,
    h2: usize,
    w2: usize,
    h: usize,
    w: usize,
    /// Leading zero columns of the transposed right features.
    pre: usize,
}

impl Geom {
    fn new(width: usize, height: usize, cfg: &ModelConfig) -> Self {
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
    fn pixels(&self) -> usize {
        self.h * self.w
    }
}

/// Left and right features of the last frame, `h`, `w`, channels.
type LastFeatures<'a> = (&'a [f32], &'a [f32], usize, usize, usize);

/// One inference engine (one per stream): owns the packed weights, scratch, state and pool.
pub struct Engine {
    model: Arc<Model>,
    cfg: ModelConfig,
    packed: Packed,
    kernels: Kernels,
    pool: rayon::ThreadPool,
    threads: usize,
    scratch: Scratch,
    state: WarmState,
    state_valid: bool,
    internals: Option<Internals>,
    internals_valid: bool,
    input_scale: InputScale,
    /// The resized pair, the network's output at that size, and the resampling tables (input
    /// scale above 1).
    up_left: Vec<u8>,
    up_right: Vec<u8>,
    up_out: Vec<f32>,
    /// The horizontal pass of the resize, one image at a time.
    up_rows: Vec<u32>,
    up_tables: ResizeTables,
    /// The quarter-grid confidence of [`Engine::confidence`], its upsampling tables and one
    /// quarter row per band.
    confidence_quarter: Vec<f32>,
    confidence_axes: [crate::confidence::UpsampleAxis; 2],
    confidence_rows: Vec<f32>,
}

/// Sampling tables between the input and the network's grid for one frame size.
#[derive(Debug, Default)]
struct ResizeTables {
    up_x: crate::image::BilinearAxis,
    up_y: crate::image::BilinearAxis,
    down_x: crate::image::AreaAxis,
    down_y: crate::image::AreaAxis,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("model", &self.model.name())
            .field("isa", &self.kernels.isa)
            .field("threads", &self.threads)
            .finish_non_exhaustive()
    }
}

impl Engine {
    /// Builds an engine: resolves the ISA, packs the weights, starts the named pool.
    pub fn new(model: Arc<Model>, options: EngineOptions) -> Result<Self, EngineError> {
        let isa = match options.isa {
            Some(isa) => isa,
            None => Isa::from_env_or_best()?,
        };
        let kernels = Kernels::new(isa).ok_or_else(|| EngineError::IsaUnavailable {
            isa,
            available: Isa::available()
                .iter()
                .map(|i| i.name())
                .collect::<Vec<_>>()
                .join(", "),
        })?;
        let threads = if options.threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            options.threads
        };
        let prefix = if options.thread_name.is_empty() {
            "scv-kernel".to_owned()
        } else {
            options.thread_name.clone()
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(move |i| format!("{prefix}-{i}"))
            .build()?;
        let cfg = *model.config();
        let packed = Packed::new(&model, !options.direct_convolutions);
        Ok(Self {
            model,
            cfg,
            packed,
            kernels,
            pool,
            threads,
            scratch: Scratch::default(),
            state: WarmState::default(),
            state_valid: false,
            internals: None,
            internals_valid: false,
            input_scale: options.input_scale,
            up_left: Vec::new(),
            up_right: Vec::new(),
            up_out: Vec::new(),
            up_rows: Vec::new(),
            up_tables: ResizeTables::default(),
            confidence_quarter: Vec::new(),
            confidence_axes: Default::default(),
            confidence_rows: Vec::new(),
        })
    }

    /// The resolution the network runs at, relative to the input.
    pub fn input_scale(&self) -> InputScale {
        self.input_scale
    }

    /// The model this engine runs.
    pub fn model(&self) -> &Arc<Model> {
        &self.model
    }

    /// The instruction set in use.
    pub fn isa(&self) -> Isa {
        self.kernels.isa
    }

    /// Runs `f` on the engine's pool (rayon calls inside it use the engine's threads): for the
    /// per-frame work around the network, such as rectification and reprojection.
    pub fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }

    /// Worker threads of the pool.
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// The state after the last successful frame (empty before the first).
    pub fn state(&self) -> &WarmState {
        &self.state
    }

    /// Bytes held by the scratch arena and the warm-start state for the current frame size.
    pub fn scratch_bytes(&self) -> usize {
        let s = &self.scratch;
        let bufs = [
            &s.stem_out,
            &s.stem_rows,
            &s.trunk[0],
            &s.trunk[1],
            &s.trunk[2],
            &s.feat_l,
            &s.feat_r,
            &s.right_t,
            &s.ctx,
            &s.zr_ctx,
            &s.q_ctx,
            &s.top_cost,
            &s.top_disp,
            &s.corr,
            &s.cbuf,
            &s.mbuf,
            &s.zr,
            &s.u,
            &s.delta,
            &s.v,
            &s.mask,
            &self.state.disparity,
            &self.state.hidden,
            &self.up_out,
        ];
        let up_rows = self.up_rows.capacity() * 4;
        bufs.iter().map(|b| b.capacity() * 4).sum::<usize>()
            + self.up_left.capacity()
            + self.up_right.capacity()
            + up_rows
    }

    /// Whether [`WarmStart::Previous`] is usable for a frame of this (input) size.
    pub fn has_state_for(&self, width: usize, height: usize) -> bool {
        let s = self.input_scale;
        self.state_valid
            && self.state.width == s.scaled_len(width)
            && self.state.height == s.scaled_len(height)
    }

    /// How the last frame's features match across the views ([`crate::match_check`]), on every
    /// `step`-th quarter-grid row and column; `None` before the first frame. Costs about
    /// `2 x candidates x feature channels` multiply-adds per sampled pixel, on the calling thread.
    pub fn match_check(&self, step: usize) -> Option<MatchCheck> {
        let (left, right, h, w, f) = self.last_features()?;
        Some(check_matches(
            left,
            right,
            h,
            w,
            f,
            self.cfg.num_candidates(),
            step,
        ))
    }

    /// The last frame's left and right features (`[h, w, channels]`) with `h`, `w`, `channels`;
    /// `None` before a frame.
    fn last_features(&self) -> Option<LastFeatures<'_>> {
        if !self.state_valid {
            return None;
        }
        let st = &self.state;
        let (h, w, f) = (
            st.quarter_height,
            st.quarter_width,
            self.cfg.feature_channels,
        );
        let s = &self.scratch;
        (s.feat_l.len() >= h * w * f && s.feat_r.len() >= h * w * f).then_some((
            &s.feat_l[..],
            &s.feat_r[..],
            h,
            w,
            f,
        ))
    }

    /// How well `disparity` (a full-resolution map of the last frame, input pixels, as
    /// [`Engine::infer`] writes it) is supported by that frame's features
    /// ([`crate::match_check::support`]); `None` before a frame or for a map of another size.
    /// Of two estimates of the same frame, the higher one agrees better with the images.
    pub fn support(&self, disparity: &[f32], width: usize, height: usize) -> Option<f32> {
        if disparity.len() != width * height || width == 0 || height == 0 {
            return None;
        }
        let (left, right, h, w, f) = self.last_features()?;
        let st = &self.state;
        // Quarter pixel (y, x) sits on the network grid's pixel (4y, 4x); the map is on the input
        // grid, `factor` times smaller, in input pixels.
        let factor = st.width as f32 / width as f32;
        let at = |y: usize, x: usize| {
            let xi = ((4 * x) as f32 / factor).round() as usize;
            let yi = ((4 * y) as f32 / factor).round() as usize;
            disparity[yi.min(height - 1) * width + xi.min(width - 1)] * factor / 4.0
        };
        Some(crate::match_check::support(left, right, h, w, f, at))
    }

    /// The per-pixel confidence in `[0, 1]` ([`crate::confidence`]) of `disparity`, an answer to
    /// the last frame (`width x height` input pixels, as [`Engine::infer`] writes it, or another
    /// estimate of the same frame), into `out` (`width * height`), on the engine's pool.
    pub fn confidence(
        &mut self,
        disparity: &[f32],
        width: usize,
        height: usize,
        out: &mut [f32],
    ) -> Result<(), InferError> {
        for found in [disparity.len(), out.len()] {
            if found != width * height {
                return Err(InferError::OutputLength {
                    expected: width * height,
                    found,
                });
            }
        }
        let (qw, qh, k) = (
            self.state.quarter_width,
            self.state.quarter_height,
            self.cfg.top_k,
        );
        let s = &self.scratch;
        if !self.state_valid
            || !self.has_state_for(width, height)
            || s.top_cost.len() < qw * qh * k
            || s.top_disp.len() < qw * qh * k
        {
            return Err(InferError::NoFrameToRate { width, height });
        }
        let factor = self.state.width as f32 / width as f32;
        let candidates = crate::confidence::Candidates {
            cost: &s.top_cost[..qw * qh * k],
            disparity: &s.top_disp[..qw * qh * k],
            k,
            width: qw,
            height: qh,
        };
        let quarter = &mut self.confidence_quarter;
        quarter.resize(qw * qh, 0.0);
        shrink_if_oversized(quarter);
        let [x_axis, y_axis] = &mut self.confidence_axes;
        x_axis.prepare(qw, width, factor);
        y_axis.prepare(qh, height, factor);
        let rows = band_rows(height, self.threads);
        let band_buffers = &mut self.confidence_rows;
        band_buffers.resize(height.div_ceil(rows) * qw, 0.0);
        shrink_if_oversized(band_buffers);
        self.pool.install(|| {
            crate::confidence::quarter_confidence(
                &candidates,
                disparity,
                width,
                height,
                factor,
                quarter,
            );
            let (quarter, x_axis, y_axis) = (&*quarter, &*x_axis, &*y_axis);
            out.par_chunks_mut(rows * width)
                .zip(band_buffers.par_chunks_mut(qw.max(1)))
                .enumerate()
                .for_each(|(i, (chunk, row))| {
                    crate::confidence::upsample_rows(
                        quarter,
                        qw,
                        qh,
                        x_axis,
                        y_axis,
                        i * rows,
                        row,
                        chunk,
                    );
                });
        });
        Ok(())
    }

    /// Internals of the last frame, when it was run with a [`Capture`] other than `None`.
    pub fn internals(&self) -> Option<&Internals> {
        if self.internals_valid {
            self.internals.as_ref()
        } else {
            None
        }
    }

    /// Runs the network on a rectified pair and writes the full-resolution disparity (row-major
    /// `height x width`, in pixels) into `out`.
    pub fn infer(
        &mut self,
        left: ImageRef<'_>,
        right: ImageRef<'_>,
        request: &InferRequest<'_>,
        out: &mut [f32],
    ) -> Result<InferReport, InferError> {
        let t_start = Instant::now();
        let (width, height) = (left.width(), left.height());
        if right.width() != width || right.height() != height {
            return Err(InferError::SizeMismatch {
                left_width: width,
                left_height: height,
                right_width: right.width(),
                right_height: right.height(),
            });
        }
        if out.len() != width * height {
            return Err(InferError::OutputLength {
                expected: width * height,
                found: out.len(),
            });
        }
        if request.iters == 0 || request.iters > MAX_ITERS {
            return Err(InferError::Iters {
                iters: request.iters,
                max: MAX_ITERS,
            });
        }
        let scale = self.input_scale;
        let (scaled_width, scaled_height) = (scale.scaled_len(width), scale.scaled_len(height));
        if scale != InputScale::ONE && scaled_width.max(scaled_height) > crate::MAX_RESIZED_SIDE_PX
        {
            return Err(InferError::ResizedTooLarge {
                width,
                height,
                scale,
                scaled_width,
                scaled_height,
                max: crate::MAX_RESIZED_SIDE_PX,
            });
        }
        if matches!(request.warm, WarmStart::Previous) && !self.has_state_for(width, height) {
            // Named in input pixels whatever grid the state lives on.
            return Err(InferError::NoPreviousState { width, height });
        }
        if self.input_scale != InputScale::ONE {
            return self.infer_resized(left, right, request, out, t_start);
        }
        self.infer_native(left, right, request, out, t_start)
    }

    /// Input scale above 1: resize the pair, run at that size, average the output back.
    fn infer_resized(
        &mut self,
        left: ImageRef<'_>,
        right: ImageRef<'_>,
        request: &InferRequest<'_>,
        out: &mut [f32],
        t_start: Instant,
    ) -> Result<InferReport, InferError> {
        let (width, height) = (left.width(), left.height());
        let (up_w, up_h) = (
            self.input_scale.scaled_len(width),
            self.input_scale.scaled_len(height),
        );
        let l_stride = up_w * left.format().bytes_per_pixel();
        let r_stride = up_w * right.format().bytes_per_pixel();
        let t = Instant::now();
        let tables = &mut self.up_tables;
        tables.up_x.prepare(width, up_w);
        tables.up_y.prepare(height, up_h);
        tables.down_x.prepare(up_w, width);
        tables.down_y.prepare(up_h, height);
        // Taken out of `self` for the call below and put back whatever it returns.
        let mut up_left = std::mem::take(&mut self.up_left);
        let mut up_right = std::mem::take(&mut self.up_right);
        let mut up_out = std::mem::take(&mut self.up_out);
        up_left.resize(l_stride * up_h, 0);
        up_right.resize(r_stride * up_h, 0);
        up_out.resize(up_w * up_h, 0.0);
        let up_rows = &mut self.up_rows;
        up_rows.resize(l_stride.max(r_stride) * height, 0);
        shrink_if_oversized(&mut up_left);
        shrink_if_oversized(&mut up_right);
        shrink_if_oversized(&mut up_out);
        shrink_if_oversized(up_rows);
        let (src_band, band) = (
            band_rows(height, self.threads),
            band_rows(up_h, self.threads),
        );
        let tables = &self.up_tables;
        self.pool.install(|| {
            for (img, dst, row_len) in [
                (left, &mut up_left, l_stride),
                (right, &mut up_right, r_stride),
            ] {
                // Horizontal pass over the source rows, then vertical over the output rows.
                let horizontal = &mut up_rows[..row_len * height];
                horizontal
                    .par_chunks_mut(src_band * row_len)
                    .enumerate()
                    .for_each(|(i, chunk)| {
                        let y0 = i * src_band;
                        let rows = y0..y0 + chunk.len() / row_len;
                        crate::image::resize_horizontal_rows(img, &tables.up_x, rows, chunk);
                    });
                let horizontal = &*horizontal;
                dst.par_chunks_mut(band * row_len)
                    .enumerate()
                    .for_each(|(i, chunk)| {
                        let y0 = i * band;
                        let rows = y0..y0 + chunk.len() / row_len;
                        crate::image::resize_vertical_rows(
                            horizontal,
                            row_len,
                            &tables.up_y,
                            rows,
                            chunk,
                        );
                    });
            }
        });
        let mut resample = t.elapsed();
        let result = (|| {
            let l = ImageRef::new(&up_left, up_w, up_h, l_stride, left.format())?;
            let r = ImageRef::new(&up_right, up_w, up_h, r_stride, right.format())?;
            let mut report = self.infer_native(l, r, request, &mut up_out, t_start)?;
            let t = Instant::now();
            let rows = band_rows(height, self.threads);
            let (src, tables) = (&up_out, &self.up_tables);
            self.pool.install(|| {
                out.par_chunks_mut(rows * width)
                    .enumerate()
                    .for_each(|(i, chunk)| {
                        let y0 = i * rows;
                        crate::image::area_downsample_disparity_rows(
                            src,
                            up_w,
                            &tables.down_x,
                            &tables.down_y,
                            y0..y0 + chunk.len() / width,
                            chunk,
                        );
                    });
            });
            resample += t.elapsed();
            report.timings.resample = resample;
            report.timings.total = t_start.elapsed();
            Ok(report)
        })();
        self.up_left = up_left;
        self.up_right = up_right;
        self.up_out = up_out;
        result
    }

    fn infer_native(
        &mut self,
        left: ImageRef<'_>,
        right: ImageRef<'_>,
        request: &InferRequest<'_>,
        out: &mut [f32],
        t_start: Instant,
    ) -> Result<InferReport, InferError> {
        let (width, height) = (left.width(), left.height());
        let geom = Geom::new(width, height, &self.cfg);
        let hc = self.cfg.hidden_channels;
        match request.warm {
            WarmStart::Cold => {}
            WarmStart::Previous => {
                let ok =
                    self.state_valid && self.state.width == width && self.state.height == height;
                if !ok {
                    return Err(InferError::NoPreviousState { width, height });
                }
            }
            WarmStart::Explicit(s) => {
                let ok = s.quarter_width == geom.w
                    && s.quarter_height == geom.h
                    && s.hidden_channels == hc
                    && s.disparity.len() == geom.pixels()
                    && s.hidden.len() == geom.pixels() * hc;
                if !ok {
                    return Err(InferError::WarmState {
                        expected_width: geom.w,
                        expected_height: geom.h,
                        expected_hidden: hc,
                        found_width: s.quarter_width,
                        found_height: s.quarter_height,
                        found_hidden: s.hidden_channels,
                    });
                }
            }
        }
        self.prepare(geom);
        if let WarmStart::Explicit(s) = request.warm {
            self.state.disparity.copy_from_slice(&s.disparity);
            self.state.hidden.copy_from_slice(&s.hidden);
        }
        let cold = matches!(request.warm, WarmStart::Cold);
        if !cold {
            // A warm start begins inside the searched range `0 ..= candidates` (quarter pixels),
            // whatever the previous frame or the caller's state ended at.
            let max = self.cfg.num_candidates() as f32;
            for d in &mut self.state.disparity {
                *d = if d.is_nan() { 0.0 } else { d.clamp(0.0, max) };
            }
        }
        self.state_valid = false;
        self.internals_valid = false;
        let mut report = InferReport {
            iters_run: request.iters,
            residuals: [0.0; MAX_ITERS],
            timings: StageTimings::default(),
            isa: self.kernels.isa,
        };
        let capture = request.capture;
        if capture.any() && self.internals.is_none() {
            self.internals = Some(Internals::default());
        }
        let pool = &self.pool;
        let fwd = Forward {
            cfg: &self.cfg,
            p: &self.packed,
            k: self.kernels,
            g: geom,
            threads: self.threads,
        };
        let scratch = &mut self.scratch;
        let state = &mut self.state;
        let internals = match self.internals.as_mut() {
            Some(int) if capture.any() => {
                int.capture = capture;
                int.encoded_cost_iteration = request.encoded_cost_iteration.clamp(1, request.iters);
                if !capture.everything() {
                    // Left empty rather than holding an earlier frame's tensors.
                    for v in [
                        &mut int.features_left,
                        &mut int.features_right,
                        &mut int.context,
                        &mut int.hidden_init,
                        &mut int.hidden_final,
                    ] {
                        v.clear();
                    }
                }
                Some(int)
            }
            _ => None,
        };
        pool.install(|| {
            fwd.run(
                left,
                right,
                cold,
                request.iters,
                scratch,
                state,
                internals,
                &mut report,
                out,
            )
        });
        self.state_valid = true;
        self.internals_valid = capture.any();
        report.timings.total = t_start.elapsed();
        Ok(report)
    }

    fn prepare(&mut self, g: Geom) {
        let c = self.cfg;
        let s = &mut self.scratch;
        let p = g.pixels();
        if s.width != g.width || s.height != g.height || s.stem_out.is_empty() {
            s.width = g.width;
            s.height = g.height;
            resize(&mut s.stem_out, g.h2 * g.w2 * c.stem_channels);
            let bands = g.h2.div_ceil(band_rows(g.h2, self.threads));
            resize(&mut s.stem_rows, bands * 3 * stem_row_len(g));
            for t in &mut s.trunk {
                resize(t, p * c.trunk_channels);
            }
            resize(&mut s.feat_l, p * c.feature_channels);
            resize(&mut s.feat_r, p * c.feature_channels);
            resize(&mut s.right_t, g.h * c.feature_channels * (g.pre + g.w));
            resize(&mut s.ctx, p * c.context_channels);
            resize(&mut s.zr_ctx, p * 2 * c.hidden_channels);
            resize(&mut s.q_ctx, p * c.hidden_channels);
            resize(&mut s.top_cost, p * c.top_k);
            resize(&mut s.top_disp, p * c.top_k);
            resize(&mut s.corr, p * c.corr_channels());
            resize(&mut s.cbuf, p * c.motion_channels);
            resize(&mut s.mbuf, p * motion_stride(&c));
            resize(&mut s.zr, p * 2 * c.hidden_channels);
            resize(&mut s.u, p * c.head_channels);
            resize(&mut s.delta, p);
            resize(&mut s.v, p * c.upsample_channels);
            resize(
                &mut s.mask,
                g.h.div_ceil(band_rows(g.h, self.threads)) * g.w * 144,
            );
        }
        let st = &mut self.state;
        if st.width != g.width || st.height != g.height || st.disparity.len() != p {
            *st = WarmState {
                width: g.width,
                height: g.height,
                quarter_width: g.w,
                quarter_height: g.h,
                hidden_channels: c.hidden_channels,
                disparity: vec![0.0; p],
                hidden: vec![0.0; p * c.hidden_channels],
            };
            self.state_valid = false;
        }
    }
}

/// Borrowed pieces of an engine for one forward pass.
struct Forward<'a> {
    cfg: &'a ModelConfig,
    p: &'a Packed,
    k: Kernels,
    g: Geom,
    threads: usize,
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

/// Floats of one mapped stem input row: a zero pixel, then the padded width's RGB triples.
fn stem_row_len(g: Geom) -> usize {
    3 * (2 * g.w2 + 1)
}

/// Rows per parallel task for `rows` rows: about four tasks per thread, in whole multiples of
/// four rows, so that the Winograd F(4x4, 3x3) tiles (rows `4i .. 4i + 4`) never straddle two
/// tasks and every row takes the same path, hence the same bits, at any thread count.
///
/// Of the band heights from that size down to half of it (still multiples of four), the one
/// whose busiest thread gets the fewest rows when the bands are dealt out evenly; ties keep the
/// taller band (fewer tasks, fewer band edges).
fn band_rows(rows: usize, threads: usize) -> usize {
    let tallest = tallest_band_rows(rows, threads);
    if threads <= 1 {
        return tallest;
    }
    let mut best = (busiest_thread_rows(rows, tallest, threads), tallest);
    let mut band = tallest;
    while band >= 8 && (band - 4) * 2 >= tallest {
        band -= 4;
        let load = busiest_thread_rows(rows, band, threads);
        if load < best.0 {
            best = (load, band);
        }
    }
    best.1
}

/// The tallest band [`band_rows`] considers: about four bands per thread, rounded up to four rows.
fn tallest_band_rows(rows: usize, threads: usize) -> usize {
    rows.div_ceil(threads * 4).next_multiple_of(4).max(4)
}

/// Rows of the busiest of `threads` threads when `rows` rows are cut into bands of `band` rows
/// (the last one possibly shorter) and the bands are shared as evenly as whole bands allow.
fn busiest_thread_rows(rows: usize, band: usize, threads: usize) -> usize {
    if rows == 0 {
        return 0;
    }
    let bands = rows.div_ceil(band);
    let last = rows - (bands - 1) * band;
    if bands % threads == 1 {
        // One thread takes one band more than the others: the short one.
        (bands / threads) * band + last
    } else {
        bands.div_ceil(threads) * band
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
        let row_len = stem_row_len(g);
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

    #[expect(
        clippy::too_many_arguments,
        reason = "the engine's split borrows, passed once"
    )]
    fn run(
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
        let c = self.cfg;
        let g = self.g;
        let p = self.p;
        let (hc, m, cc) = (c.hidden_channels, c.motion_channels, c.context_channels);
        let ms = motion_stride(c);
        let np = g.pixels();
        let (h, w) = (g.h, g.w);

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

        if let Some(int) = internals.as_deref_mut() {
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
        let scale = p.scale;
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
        if let Some(int) = internals.as_deref_mut() {
            hwc_to_chw_into(&s.top_cost, np, kk, &mut int.topk_cost);
            hwc_to_chw_into(&s.top_disp, np, kk, &mut int.topk_disp);
        }

        // GRU iterations.
        let t = Instant::now();
        let nc = c.corr_channels();
        for it in 0..iters {
            // Splat and c = relu(conv1x1(corr)) row by row: each row's 45 encoded channels are
            // read back by the 1x1 convolution while still in cache.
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
            if let Some(int) = internals.as_deref_mut()
                && it + 1 == int.encoded_cost_iteration
            {
                rows_chw_to_chw_into(&s.corr, h, w, nc, &mut int.encoded_cost);
            }
            let dseg = seg(&state.disparity, 1);
            if p.zr.k == 1 && p.q.k == 1 {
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
                let motion_job =
                    conv_job(&p.motion, &motion_segs, h, w, Act::Relu, None, Epi::None);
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
            } else {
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
            report.residuals[it] = (sum / np as f64) as f32;
            if let Some(int) = internals.as_deref_mut() {
                let mut d = int.spare.pop().unwrap_or_default();
                d.clear();
                d.extend_from_slice(&state.disparity);
                int.disp_iters.push(d);
            }
        }
        report.timings.iterations = t.elapsed();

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
        if let Some(int) = internals
            && int.capture.everything()
        {
            hwc_to_chw_into(&state.hidden, np, hc, &mut int.hidden_final);
        }
    }
}

#[derive(Clone, Copy)]
enum FeatSlot {
    Left,
    Right,
}

/// Channels per pixel of the motion features' buffer: `upd.motion`'s outputs padded to whole
/// vectors ([`PackedConv::with_padded_outputs`]).
fn motion_stride(c: &ModelConfig) -> usize {
    (c.motion_channels - 1).div_ceil(16) * 16
}

fn seg(data: &[f32], channels: usize) -> Seg<'_> {
    Seg {
        data,
        stride: channels,
        channels,
        channel_stride: 1,
    }
}

#[cfg(test)]
mod band_tests {
    use super::{band_rows, busiest_thread_rows, tallest_band_rows};

    /// The busiest thread's rows under the best assignment of whole bands, by enumeration.
    fn busiest_by_enumeration(rows: usize, band: usize, threads: usize) -> usize {
        let bands = rows.div_ceil(band);
        let last = rows - (bands - 1) * band;
        let mut best = usize::MAX;
        // Full bands per thread (counts summing to bands - 1), the short band on thread `j`.
        let mut counts = vec![0usize; threads];
        loop {
            if counts.iter().sum::<usize>() == bands - 1 {
                for j in 0..threads {
                    let load = (0..threads)
                        .map(|i| counts[i] * band + if i == j { last } else { 0 })
                        .max()
                        .unwrap_or(0);
                    best = best.min(load);
                }
            }
            let mut i = 0;
            while i < threads && counts[i] == bands - 1 {
                counts[i] = 0;
                i += 1;
            }
            if i == threads {
                return best;
            }
            counts[i] += 1;
        }
    }

    #[test]
    fn busiest_thread_rows_is_the_best_even_deal() {
        for threads in 2..=3_usize {
            for band in [4, 8, 12, 20_usize] {
                for rows in 1..=(band * 9) {
                    assert_eq!(
                        busiest_thread_rows(rows, band, threads),
                        busiest_by_enumeration(rows, band, threads),
                        "{rows} rows, bands of {band}, {threads} threads"
                    );
                }
            }
        }
    }

    #[test]
    fn bands_are_multiples_of_four_and_share_rows_evenly() {
        assert_eq!(band_rows(0, 2), 4);
        for threads in 1..=4_usize {
            for rows in 1..=600_usize {
                let tallest = tallest_band_rows(rows, threads);
                let band = band_rows(rows, threads);
                assert_eq!(band % 4, 0, "{rows} rows, {threads} threads");
                assert!(band <= tallest && band * 2 >= tallest, "{rows}: {band}");
                assert!(
                    busiest_thread_rows(rows, band, threads)
                        <= busiest_thread_rows(rows, tallest, threads),
                    "{rows} rows, {threads} threads"
                );
            }
        }
        // The quarter grids of 1863x563 and 1552x469 (x1.5 and x1.25 of 1242x375) on 2 threads:
        // 141 rows in bands of 20 left one thread 80 rows and the other 61; in bands of 12, 72/69.
        assert_eq!(band_rows(141, 2), 12);
        assert_eq!(busiest_thread_rows(141, 12, 2), 72);
        assert_eq!(band_rows(118, 2), 12);
        // 1242x375's quarter grid keeps its bands.
        assert_eq!(band_rows(94, 2), 12);
    }
}
