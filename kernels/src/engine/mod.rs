//! The engine: one per stream, running the network of docs/model.md on a rectified pair.
//!
//! [`Engine`] owns a named thread pool, the [`Runner`] (packed weights, scratch arena, warm
//! state, captures) that runs the network at the size it is given, and the [`Resampler`] that
//! resizes the pair to the network's grid and the disparity back at an input scale above 1.

mod api;
mod bands;
mod forward;
mod pack;
mod resample;
mod runner;
mod scratch;

use std::sync::Arc;
use std::time::Instant;

use rayon::prelude::*;

pub use api::{
    Capture, EngineOptions, InferReport, InferRequest, InputScale, Internals, StageTimings,
    WarmStart, WarmState, quarter_size,
};
use bands::band_rows;
use resample::Resampler;
use runner::Runner;
use scratch::shrink_if_oversized;

use crate::match_check::{MatchCheck, check_matches};
use crate::ops::Kernels;
use crate::{EngineError, ImageRef, InferError, Isa, MAX_ITERS, Model};

/// Left and right features of the last frame, `h`, `w`, channels.
type LastFeatures<'a> = (&'a [f32], &'a [f32], usize, usize, usize);

/// One inference engine (one per stream): owns the packed weights, scratch, state and pool.
pub struct Engine {
    model: Arc<Model>,
    pool: rayon::ThreadPool,
    threads: usize,
    input_scale: InputScale,
    runner: Runner,
    resampler: Resampler,
    refiner: crate::refine::Refiner,
    refine_iters: usize,
    /// The quarter-grid confidence of [`Engine::confidence`], its upsampling tables and one
    /// quarter row per band.
    confidence_quarter: Vec<f32>,
    confidence_axes: [crate::confidence::UpsampleAxis; 2],
    confidence_rows: Vec<f32>,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field("model", &self.model.name())
            .field("isa", &self.runner.kernels.isa)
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
        if options.refine_iters > crate::refine::MAX_ITERS {
            return Err(EngineError::RefineIters {
                iters: options.refine_iters,
                max: crate::refine::MAX_ITERS,
            });
        }
        let runner = Runner::new(&model, kernels, threads, !options.direct_convolutions)?;
        Ok(Self {
            model,
            pool,
            threads,
            input_scale: options.input_scale,
            runner,
            resampler: Resampler::default(),
            refiner: crate::refine::Refiner::new(isa),
            refine_iters: options.refine_iters,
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
        self.runner.kernels.isa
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
        &self.runner.state
    }

    /// Bytes held by the scratch arena and the warm-start state for the current frame size.
    pub fn scratch_bytes(&self) -> usize {
        let state = &self.runner.state;
        self.runner.scratch.capacity_bytes()
            + (state.disparity.capacity() + state.hidden.capacity()) * size_of::<f32>()
            + self.resampler.capacity_bytes()
            + self.refiner.capacity_bytes()
    }

    /// Steps of the sub-pixel refinement each frame gets (0: none).
    pub fn refine_iters(&self) -> usize {
        self.refine_iters
    }

    /// Whether [`WarmStart::Previous`] is usable for a frame of this (input) size.
    pub fn has_state_for(&self, width: usize, height: usize) -> bool {
        let s = self.input_scale;
        self.runner.state_valid
            && self.runner.state.width == s.scaled_len(width)
            && self.runner.state.height == s.scaled_len(height)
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
            self.runner.cfg.num_candidates(),
            step,
        ))
    }

    /// The last frame's left and right features (`[h, w, channels]`) with `h`, `w`, `channels`;
    /// `None` before a frame.
    fn last_features(&self) -> Option<LastFeatures<'_>> {
        if !self.runner.state_valid {
            return None;
        }
        let st = &self.runner.state;
        let (h, w, f) = (
            st.quarter_height,
            st.quarter_width,
            self.runner.cfg.feature_channels,
        );
        let s = &self.runner.scratch;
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
        let st = &self.runner.state;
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
            self.runner.state.quarter_width,
            self.runner.state.quarter_height,
            self.runner.cfg.top_k,
        );
        let s = &self.runner.scratch;
        if !self.runner.state_valid
            || !self.has_state_for(width, height)
            || s.top_cost.len() < qw * qh * k
            || s.top_disp.len() < qw * qh * k
        {
            return Err(InferError::NoFrameToRate { width, height });
        }
        let factor = self.runner.state.width as f32 / width as f32;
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
        if self.runner.internals_valid {
            self.runner.internals.as_ref()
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
        let mut report = if self.input_scale != InputScale::ONE {
            self.infer_resized(left, right, request, out, t_start)?
        } else {
            self.runner
                .infer(&self.pool, left, right, request, out, t_start)?
        };
        if self.refine_iters > 0 {
            let t = Instant::now();
            let (refiner, iters, threads) = (&mut self.refiner, self.refine_iters, self.threads);
            self.pool
                .install(|| refiner.refine(left, right, out, iters, threads))?;
            report.timings.refine = t.elapsed();
            report.timings.total = t_start.elapsed();
        }
        Ok(report)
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
        let scale = self.input_scale;
        let grid_px = (
            scale.scaled_len(left.width()),
            scale.scaled_len(left.height()),
        );
        let t = Instant::now();
        let pair = self
            .resampler
            .upsample(&self.pool, self.threads, left, right, grid_px)?;
        let mut resample = t.elapsed();
        let mut report = self.runner.infer(
            &self.pool,
            pair.left,
            pair.right,
            request,
            pair.disparity,
            t_start,
        )?;
        let t = Instant::now();
        self.resampler.downsample(&self.pool, self.threads, out);
        resample += t.elapsed();
        report.timings.resample = resample;
        report.timings.total = t_start.elapsed();
        Ok(report)
    }
}
