//! The network at the size it is given: packed weights, scratch arena, warm state, captures.

use std::time::Instant;

use super::api::{InferReport, InferRequest, Internals, StageTimings, WarmStart, WarmState};
use super::forward::Forward;
use super::pack::Packed;
use super::scratch::{Geom, Scratch};
use crate::layers::Layers;
use crate::ops::Kernels;
use crate::{ImageRef, InferError, MAX_ITERS, Model, ModelConfig, WeightsError};

/// Runs the forward pass for an [`Engine`](super::Engine) and keeps what persists between its
/// frames.
pub(super) struct Runner {
    pub(super) cfg: ModelConfig,
    packed: Packed,
    pub(super) kernels: Kernels,
    /// Threads of the pool the runner is called on (band sizes follow it).
    threads: usize,
    pub(super) scratch: Scratch,
    pub(super) state: WarmState,
    /// Whether `state` (and the scratch's features and top-K) hold the last frame's.
    pub(super) state_valid: bool,
    pub(super) internals: Option<Internals>,
    /// Whether `internals` hold the last frame's.
    pub(super) internals_valid: bool,
}

impl Runner {
    /// Packs `model`'s weights for `kernels` (`winograd`: see `Packed::new`); an error names a
    /// tensor the model's configuration needs that it lacks or holds at another shape.
    pub(super) fn new(
        model: &Model,
        kernels: Kernels,
        threads: usize,
        winograd: bool,
    ) -> Result<Self, WeightsError> {
        let cfg = *model.config();
        let layers = Layers::of_model(model)?;
        Ok(Self {
            cfg,
            packed: Packed::new(&layers, &cfg, winograd),
            kernels,
            threads,
            scratch: Scratch::default(),
            state: WarmState::default(),
            state_valid: false,
            internals: None,
            internals_valid: false,
        })
    }

    /// Runs the network on `left` and `right` at their own size (the request already checked
    /// against the engine's limits) and writes the disparity into `out`.
    pub(super) fn infer(
        &mut self,
        pool: &rayon::ThreadPool,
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

    /// Sizes the scratch arena and the warm state for frames of geometry `g`.
    fn prepare(&mut self, g: Geom) {
        let c = self.cfg;
        self.scratch.prepare(g, &c, self.threads);
        let p = g.pixels();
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
