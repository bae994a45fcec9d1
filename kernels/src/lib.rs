//! SCV-Stereo forward pass on the CPU: weights, SIMD kernels, engine. Numbers only.
//!
//! Brief overview: a [`Model`] is loaded once ([`Model::load`] maps the safetensors file and
//! validates it against docs/model.md), shared in an `Arc`, and run by one [`Engine`] per
//! stream. An engine owns its packed weights, a scratch arena reused for every frame of a size,
//! the warm-start [`WarmState`], and a named rayon pool; the SIMD tier ([`Isa`]) is chosen at
//! run time (`EngineOptions::isa`, else `SCV_ISA`, else the best the CPU has).
//!
//! [`jpeg`] encodes 8-bit images as baseline JPEG with the same per-ISA compilation (the daemon
//! logs its input frames with it); [`maps`] turns a disparity into the quantised disparity, depth and
//! error maps it logs.
//!
//! ```no_run
//! use std::sync::Arc;
//! use scv_kernels::*;
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let model = Arc::new(Model::load("models/fast.safetensors")?);
//! let mut engine = Engine::new(model, EngineOptions { threads: 2, ..Default::default() })?;
//! let (w, h) = (640, 480);
//! let (l, r) = (vec![0u8; w * h * 3], vec![0u8; w * h * 3]);
//! let left = ImageRef::new(&l, w, h, w * 3, PixelFormat::Rgb8)?;
//! let right = ImageRef::new(&r, w, h, w * 3, PixelFormat::Rgb8)?;
//! let mut disparity = vec![0f32; w * h];
//! let request = InferRequest {
//!     iters: 8,
//!     warm: WarmStart::Cold,
//!     capture: Capture::None,
//!     encoded_cost_iteration: 1,
//! };
//! let report = engine.infer(left, right, &request, &mut disparity)?;
//! println!("{} iterations, residuals {:?}", report.iters_run, report.residuals());
//! # Ok(()) }
//! ```

pub mod confidence;
mod config;
mod copy;
mod engine;
mod error;
mod image;
mod isa;
pub mod jpeg;
mod layers;
pub mod maps;
pub mod match_check;
mod ops;
pub mod rectify;
pub mod refine;
mod remap;
pub mod reproject;
mod simd;
mod weights;

#[cfg(any(test, feature = "reference"))]
pub mod reference;
#[cfg(any(test, feature = "testing"))]
pub mod testing;

pub use config::ModelConfig;
pub use engine::{
    Capture, Engine, EngineOptions, InferReport, InferRequest, InputScale, Internals, StageTimings,
    WarmStart, WarmState, quarter_size,
};
pub use error::{EngineError, ImageError, InferError, InputScaleError, WeightsError};
pub use image::{ImageRef, PixelFormat};
pub use isa::{Isa, ParseIsaError};
pub use weights::{Header, MAX_HEADER_BYTES, Model, TensorEntry, parse_header};

/// The most GRU iterations one call may run.
pub const MAX_ITERS: usize = 32;

/// Largest side, in pixels, of the network's grid at an input scale above 1 (`scaled_len` of the
/// frame's width and height): a larger frame is refused with `InferError::ResizedTooLarge`
/// before anything is allocated for it.
pub const MAX_RESIZED_SIDE_PX: usize = 8192;

/// Single kernels with an explicit ISA, for conformance tests and benchmarks.
///
/// Each function runs one kernel of the engine on caller-provided HWC buffers, with the SIMD tier
/// given (returns `None` if the CPU lacks it).
pub mod kernels {
    use crate::Isa;
    use crate::ops::conv::{ConvJob, Epi, Seg, winograd};
    use crate::ops::{Kernels, cost::CostRow, probe, splat::SplatJob, upsample::UpRow};
    use crate::simd::Act;

    /// Activation of a convolution epilogue.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Activation {
        /// Identity.
        None,
        /// `max(x, 0)`.
        Relu,
        /// `1 / (1 + e^-x)`.
        Sigmoid,
        /// `tanh(x)`.
        Tanh,
    }

    /// A convolution problem over HWC maps (PyTorch-layout weights), zero padding `k / 2`.
    #[derive(Debug, Clone)]
    pub struct Conv2d<'a> {
        /// Input segments, concatenated along channels: `(data [in_h*in_w*c], c)`.
        pub inputs: Vec<(&'a [f32], usize)>,
        /// Input height.
        pub in_h: usize,
        /// Input width.
        pub in_w: usize,
        /// Weight `[co][ci][k][k]`.
        pub weight: &'a [f32],
        /// Bias `[co]`.
        pub bias: &'a [f32],
        /// Output channels.
        pub co: usize,
        /// Kernel size.
        pub k: usize,
        /// Stride.
        pub stride: usize,
        /// Epilogue activation.
        pub act: Activation,
        /// Added before the activation, output-shaped HWC.
        pub addend: Option<&'a [f32]>,
    }

    impl Conv2d<'_> {
        /// Output `(height, width)`.
        pub fn out_size(&self) -> (usize, usize) {
            let pad = self.k / 2;
            (
                (self.in_h + 2 * pad - self.k) / self.stride + 1,
                (self.in_w + 2 * pad - self.k) / self.stride + 1,
            )
        }

        /// Multiply-adds of the convolution.
        pub fn macs(&self) -> usize {
            let (oh, ow) = self.out_size();
            let ci: usize = self.inputs.iter().map(|i| i.1).sum();
            oh * ow * self.co * ci * self.k * self.k
        }
    }

    /// Weights packed once for [`conv2d`] (`[tap][ci][co_pad]`, plus the Winograd transform
    /// where it applies).
    #[derive(Debug, Clone)]
    pub struct PackedWeights {
        weights: Vec<f32>,
        weights_t: Vec<f32>,
        wino: Vec<f32>,
        wino2: Vec<f32>,
        bias: Vec<f32>,
        co_pad: usize,
    }

    impl PackedWeights {
        /// Whether [`conv2d`] runs this convolution by Winograd (3x3, stride 1, within the
        /// kernel's channel limits: F(4x4, 3x3) for runs of four output rows, F(4, 3) along
        /// the leftover rows), as the engine does.
        pub fn is_winograd(&self) -> bool {
            !self.wino.is_empty()
        }
    }

    /// Packs a problem's weights as the engine does: 3x3 stride-1 convolutions within the
    /// limits run by Winograd, all others directly.
    pub fn pack(p: &Conv2d<'_>) -> PackedWeights {
        let mut packed = pack_direct(p);
        let ci: usize = p.inputs.iter().map(|i| i.1).sum();
        if let Some((wino, wino2)) =
            winograd::wino_transforms(&packed.weights, p.k, p.stride, ci, p.co, packed.co_pad)
        {
            (packed.wino, packed.wino2) = (wino, wino2);
        }
        packed
    }

    /// Packs a problem's weights for the direct convolution only (the baseline of the
    /// Winograd path).
    pub fn pack_direct(p: &Conv2d<'_>) -> PackedWeights {
        let ci: usize = p.inputs.iter().map(|i| i.1).sum();
        let co_pad = p.co.div_ceil(16) * 16;
        let k = p.k;
        let mut weights = vec![0.0; k * k * ci * co_pad];
        for tap in 0..k * k {
            for i in 0..ci {
                for o in 0..p.co {
                    weights[(tap * ci + i) * co_pad + o] = p.weight[(o * ci + i) * k * k + tap];
                }
            }
        }
        let mut bias = vec![0.0; co_pad];
        bias[..p.co].copy_from_slice(&p.bias[..p.co]);
        let weights_t = if p.co == 1 {
            (0..k * k * ci).map(|i| weights[i * co_pad]).collect()
        } else {
            Vec::new()
        };
        PackedWeights {
            weights,
            weights_t,
            wino: Vec::new(),
            wino2: Vec::new(),
            bias,
            co_pad,
        }
    }

    /// A GRU epilogue fused into a convolution, applied after the activation.
    #[derive(Debug, Clone, Copy)]
    pub enum GruEpilogue<'a> {
        /// `out[p][c] *= h[p * split + c - split]` for `c >= split` (`[z, r * h]`).
        MulUpper {
            /// `h`, `[pixels][split]`.
            h: &'a [f32],
            /// First multiplied channel.
            split: usize,
        },
        /// `out[p][c] = (1 - z) * old + z * out[p][c]`, `old` being `out` before the call.
        Blend {
            /// `z[p * z_stride + c]`.
            z: &'a [f32],
            /// Pixel stride of `z`.
            z_stride: usize,
        },
    }

    /// Runs the convolution with `isa` (single thread) into `out` (`[out_h*out_w*co]`).
    pub fn conv2d(isa: Isa, p: &Conv2d<'_>, packed: &PackedWeights, out: &mut [f32]) -> Option<()> {
        conv2d_gru(isa, p, packed, None, out)
    }

    /// [`conv2d`] with an optional fused GRU epilogue (`co > 1`).
    pub fn conv2d_gru(
        isa: Isa,
        p: &Conv2d<'_>,
        packed: &PackedWeights,
        epilogue: Option<GruEpilogue<'_>>,
        out: &mut [f32],
    ) -> Option<()> {
        let k = Kernels::new(isa)?;
        let segs: Vec<Seg<'_>> = p
            .inputs
            .iter()
            .map(|&(data, c)| Seg {
                data,
                stride: c,
                channels: c,
                channel_stride: 1,
            })
            .collect();
        let (out_h, out_w) = p.out_size();
        let job = ConvJob {
            segs: &segs,
            in_h: p.in_h,
            in_w: p.in_w,
            out_h,
            out_w,
            k: p.k,
            stride: p.stride,
            pad: p.k / 2,
            weights: &packed.weights,
            weights_t: &packed.weights_t,
            wino: &packed.wino,
            wino2: &packed.wino2,
            bias: &packed.bias,
            co: p.co,
            co_pad: packed.co_pad,
            act: match p.act {
                Activation::None => Act::None,
                Activation::Relu => Act::Relu,
                Activation::Sigmoid => Act::Sigmoid,
                Activation::Tanh => Act::Tanh,
            },
            addend: p.addend,
            epi: match epilogue {
                None => Epi::None,
                Some(GruEpilogue::MulUpper { h, split }) => Epi::MulUpper { other: h, split },
                Some(GruEpilogue::Blend { z, z_stride }) => Epi::Blend { z, z_stride },
            },
        };
        (k.conv_rows)(&job, 0, &mut out[..out_h * out_w * p.co]);
        Some(())
    }

    /// Banded dot products plus top-K for a whole `h x w` map of normalised HWC features
    /// `[h*w*f]`; writes `[h*w*k]` costs and candidate disparities.
    #[expect(clippy::too_many_arguments, reason = "mirrors the kernel's parameters")]
    pub fn cost_topk(
        isa: Isa,
        left: &[f32],
        right: &[f32],
        h: usize,
        w: usize,
        f: usize,
        dq: usize,
        k: usize,
        scale: f32,
        top_cost: &mut [f32],
        top_disp: &mut [f32],
    ) -> Option<()> {
        let kern = Kernels::new(isa)?;
        let pre = dq.div_ceil(16) * 16;
        let mut rt = vec![0.0; f * (pre + w)];
        for y in 0..h {
            for ch in 0..f {
                for x in 0..w {
                    rt[ch * (pre + w) + pre + x] = right[(y * w + x) * f + ch];
                }
            }
            let row = CostRow {
                left: &left[y * w * f..(y + 1) * w * f],
                right_t: &rt,
                w,
                f,
                pre,
                dq,
                k,
                scale,
            };
            (kern.cost_row)(
                &row,
                &mut top_cost[y * w * k..(y + 1) * w * k],
                &mut top_disp[y * w * k..(y + 1) * w * k],
            );
        }
        Some(())
    }

    /// The sparse displacement encoding of `n` pixels: `cost`/`cand` `[n*k]` (HWC top-K),
    /// `disp [n]`; writes `out [levels * (2 * radius + 1)][n]` (channel-major).
    #[expect(clippy::too_many_arguments, reason = "mirrors the kernel's parameters")]
    pub fn splat(
        isa: Isa,
        cost: &[f32],
        cand: &[f32],
        disp: &[f32],
        k: usize,
        levels: usize,
        radius: usize,
        out: &mut [f32],
    ) -> Option<()> {
        let kern = Kernels::new(isa)?;
        let job = SplatJob {
            cost,
            cand,
            disp,
            k,
            levels,
            radius,
        };
        (kern.splat)(&job, out);
        Some(())
    }

    /// Convex upsampling of a whole map: `mask [h*w*144]` HWC, `disp [h*w]`, output
    /// `[height*width]` with `height <= 4h`, `width <= 4w`.
    #[expect(clippy::too_many_arguments, reason = "mirrors the kernel's parameters")]
    pub fn convex_upsample(
        isa: Isa,
        mask: &[f32],
        disp: &[f32],
        h: usize,
        w: usize,
        height: usize,
        width: usize,
        out: &mut [f32],
    ) -> Option<()> {
        let kern = Kernels::new(isa)?;
        for (y, chunk) in out[..height * width].chunks_mut(4 * width).enumerate() {
            let row = UpRow {
                mask: &mask[y * w * 144..(y + 1) * w * 144],
                disp,
                h,
                w,
                y,
                width,
            };
            (kern.upsample_row)(&row, chunk);
        }
        Some(())
    }

    /// The machine's fp32 ceiling for one ISA on the calling thread: runs independent FMA chains
    /// for `rounds` rounds and returns `(flops, seconds)`.
    pub fn fma_peak(isa: Isa, rounds: usize) -> Option<(f64, f64)> {
        let t = std::time::Instant::now();
        let (flops, check) = probe::fma_peak(isa, rounds)?;
        let secs = t.elapsed().as_secs_f64();
        std::hint::black_box(check);
        Some((flops, secs))
    }

    /// `exp` of every value with the ISA's vector polynomial.
    pub fn exp(isa: Isa, values: &mut [f32]) -> Option<()> {
        isa.is_available()
            .then(|| probe::exp_slice_entry(isa)(values))
    }
}
