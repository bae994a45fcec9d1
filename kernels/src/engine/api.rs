//! The engine's public request, report and state types.

use std::time::Duration;

use crate::{Isa, MAX_ITERS};

/// How an engine is built.
#[derive(Debug, Clone)]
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
    /// Steps of the full-resolution sub-pixel refinement of the network's answer against the
    /// input pair ([`crate::refine`], `0..=refine::MAX_ITERS`; 0: the network's answer as it
    /// is). The warm state is the network's, never the refined map.
    pub refine_iters: usize,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            threads: 0,
            isa: None,
            thread_name: String::new(),
            direct_convolutions: false,
            input_scale: InputScale::ONE,
            refine_iters: crate::refine::DEFAULT_ITERS,
        }
    }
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
/// takes longer, [`Capture::All`] most. Tensors a level leaves out are empty.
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
    pub(super) fn everything(self) -> bool {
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
    pub(super) spare: Vec<Vec<f32>>,
    /// What the last frame captured.
    pub(super) capture: Capture,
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
    /// The sub-pixel refinement at the input size (zero when it is off).
    pub refine: Duration,
    /// The whole call.
    pub total: Duration,
}

/// What one `infer` call did.
#[derive(Debug, Clone, Copy)]
pub struct InferReport {
    /// Iterations run.
    pub iters_run: usize,
    pub(super) residuals: [f32; MAX_ITERS],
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
pub(super) fn hwc_to_chw_into(src: &[f32], pixels: usize, channels: usize, dst: &mut Vec<f32>) {
    dst.clear();
    dst.resize(pixels * channels, 0.0);
    for p in 0..pixels {
        for c in 0..channels {
            dst[c * pixels + p] = src[p * channels + c];
        }
    }
}

/// `[h][channels][w]` (each row channel-major) to `[channels][h][w]`.
pub(super) fn rows_chw_to_chw_into(
    src: &[f32],
    h: usize,
    w: usize,
    channels: usize,
    dst: &mut Vec<f32>,
) {
    dst.clear();
    dst.resize(h * w * channels, 0.0);
    for y in 0..h {
        for c in 0..channels {
            let row = &src[(y * channels + c) * w..(y * channels + c + 1) * w];
            dst[(c * h + y) * w..(c * h + y + 1) * w].copy_from_slice(row);
        }
    }
}

/// `[pixels][channels]` to `[channels][pixels]`.
fn hwc_to_chw(src: &[f32], pixels: usize, channels: usize) -> Vec<f32> {
    let mut out = Vec::new();
    hwc_to_chw_into(src, pixels, channels, &mut out);
    out
}
