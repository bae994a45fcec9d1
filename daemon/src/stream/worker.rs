//! The compute thread of a stream: runs the engine on each handed-over frame with the
//! camera's warm-start plan, publishes disparity, confidence and the calibrated outputs, and
//! answers.

use super::*;

pub(super) struct Worker {
    pub(super) config: StreamConfig,
    pub(super) engine: Engine,
    pub(super) outputs: Arc<Mutex<Outputs>>,
    pub(super) counters: Arc<Counters>,
    pub(super) slot: Arc<Slot>,
    /// The warm-start policy's memory of each camera (at most `--max-cameras` plus the ones
    /// it evicts least recently used).
    pub(super) cameras: HashMap<u128, CameraWarm>,
    /// Use order of `cameras`, most recent last.
    pub(super) camera_order: Vec<u128>,
    /// The camera whose state the engine holds.
    pub(super) engine_camera: Option<u128>,
    /// Cameras remembered at most.
    pub(super) max_cameras: usize,
    /// A keyframe's warm result and the state after it (reused between keyframes).
    pub(super) keyframe_warm: Vec<f32>,
    pub(super) keyframe_state: WarmState,
    /// The outputs of a calibrated stream besides disparity.
    pub(super) calibrated: Option<CalibratedOutputs>,
    /// The confidence output (every stream).
    pub(super) confidence: ConfidenceOutput,
}

/// Why a taken frame got no disparity: answered with [`AnswerStatus::EngineError`] and this
/// message, logged once ([`Worker::fail`]).
#[derive(Debug, thiserror::Error)]
pub(super) enum FrameFailure {
    #[error("cannot loan the disparity sample: {0}")]
    Loan(#[source] IpcError),
    #[error("the stream's output ports are poisoned by a panic")]
    OutputsPoisoned,
    #[error("the engine rejects the image: {0}")]
    Image(#[source] scv_kernels::ImageError),
    #[error("the engine rejects the rectified image: {0}")]
    RectifiedImage(#[source] scv_kernels::ImageError),
    #[error(transparent)]
    Rectify(#[from] crate::outputs::OutputError),
    #[error("engine failed: {0}")]
    Engine(#[from] scv_kernels::InferError),
}

/// The left and right images of a taken frame, as the frame lays them out.
fn frame_images(taken: &Taken) -> Result<(ImageRef<'_>, ImageRef<'_>), FrameFailure> {
    let geometry = taken.geometry;
    let payload = taken.sample.payload();
    let (left_bytes, right_bytes) = payload.split_at(geometry.right_offset_bytes);
    let format = crate::outputs::kernel_format(geometry.pixel_format);
    let image = |bytes| {
        ImageRef::new(
            bytes,
            geometry.width as usize,
            geometry.height as usize,
            geometry.row_stride_bytes as usize,
            format,
        )
        .map_err(FrameFailure::Image)
    };
    Ok((image(left_bytes)?, image(right_bytes)?))
}

/// Outcome of the engine on one frame.
pub(super) struct Computed {
    pub(super) start: StartKind,
    pub(super) reset: ResetReason,
    /// Iterations of the published result (a keyframe's or a recomputed divergence's cold run).
    pub(super) iterations: usize,
    pub(super) final_residual: f32,
    pub(super) compute_nanos: u64,
    /// The camera's current match verdict and its message.
    pub(super) warning: Option<(MatchWarning, String)>,
}

impl Worker {
    pub(super) fn run(mut self) {
        loop {
            let taken = {
                let Ok(mut state) = self.slot.state.lock() else {
                    return;
                };
                loop {
                    if let Some(taken) = state.pending.take() {
                        break taken;
                    }
                    if state.closed {
                        return;
                    }
                    state = match self.slot.ready.wait(state) {
                        Ok(state) => state,
                        Err(_) => return,
                    };
                }
            };
            self.slot.busy.store(true, Ordering::Release);
            self.process(taken);
            self.slot.busy.store(false, Ordering::Release);
        }
    }

    fn process(&mut self, taken: Taken) {
        let section = transport_section();
        let geometry = taken.geometry;
        let pixels = geometry.pixels();
        let loaned = match self.outputs.lock() {
            Ok(outputs) => ipc::loan_disparity(&outputs.disparity, &self.config.name, pixels)
                .map_err(FrameFailure::Loan),
            Err(_) => Err(FrameFailure::OutputsPoisoned),
        };
        let mut sample = match loaned {
            Ok(sample) => sample,
            Err(failure) => {
                self.fail(taken, &failure);
                return;
            }
        };
        let facts = FrameFacts {
            sequence: taken.header.sequence,
            max_sequence_step: taken.max_sequence_step,
            width: geometry.width,
            height: geometry.height,
            capture_time_nanos: taken.header.capture_time_nanos,
            reset_flag: taken.header.flags & FLAG_RESET_WARM_START != 0,
            new_camera: taken.new_camera,
        };
        let computed =
            outside_transport(|| self.compute_frame(&taken, &facts, sample.payload_mut()));
        drop(section);
        let _section = transport_section();
        let computed = match computed {
            Ok(computed) => computed,
            Err(failure) => {
                drop(sample);
                self.camera(taken.camera).failed();
                if self.engine_camera == Some(taken.camera) {
                    self.engine_camera = None;
                }
                self.fail(taken, &failure);
                return;
            }
        };

        let (computed, prepared) = computed;
        let mut header = taken.base_answer();
        header.status = AnswerStatus::Ok as u32;
        if let Some((warning, message)) = &computed.warning {
            header.error_code = warning.code();
            header.set_message(message);
            self.counters.warned.fetch_add(1, Ordering::Relaxed);
        }
        self.counters
            .last_warning_code
            .store(header.error_code, Ordering::Relaxed);
        header.start = computed.start as u32;
        header.reset_reason = computed.reset as u32;
        header.iterations = computed.iterations as u32;
        header.final_residual = computed.final_residual;
        header.compute_nanos = computed.compute_nanos;
        header.stream = self.config.name.to_field();
        header.frame_flags = taken.header.flags;
        header.min_disparity_px = 0.0;
        header.max_disparity_px = self.engine.model().config().max_disparity_px as f32
            / self.engine.input_scale().factor() as f32;
        (
            header.valid_x,
            header.valid_y,
            header.valid_width,
            header.valid_height,
        ) = prepared.valid_window;
        header.outputs = OUTPUT_DISPARITY;
        header.min_confidence = self.config.min_confidence;
        let publish_time = monotonic_nanos();
        header.publish_time_nanos = publish_time;
        let name = self.config.name.clone();
        let sequence = header.sequence;
        let log =
            |e: &dyn std::fmt::Display| eprintln!("scvd: stream {name}: frame {sequence}: {e}");
        let mut calibrated_wanted = match &mut self.calibrated {
            Some(calibrated) => {
                calibrated.describe(&mut header);
                calibrated.ports.wanted()
            }
            None => 0,
        };
        let confidence_wanted = self.confidence.wanted();
        let threshold = self.config.min_confidence;
        let masks = OUTPUT_DEPTH | OUTPUT_DEPTH_MM | OUTPUT_POINTS;
        let needs_mask = threshold > 0.0 && calibrated_wanted & masks != 0;
        let mut rated = false;
        if confidence_wanted || needs_mask {
            let (w, h) = (geometry.width as usize, geometry.height as usize);
            let result = outside_transport(|| {
                self.confidence
                    .compute(&mut self.engine, sample.payload(), w, h)
            });
            match result {
                Ok(()) => rated = true,
                Err(e) => log(&e),
            }
        }
        if needs_mask && !rated {
            // Depth under a threshold that cannot be applied would be garbage: not published.
            calibrated_wanted &= !masks;
        }
        let confidence_bit = if confidence_wanted && rated {
            OUTPUT_CONFIDENCE
        } else {
            0
        };
        header.outputs |= calibrated_wanted | confidence_bit;
        let mut published = OUTPUT_DISPARITY;
        if confidence_bit != 0 {
            match outside_transport(|| self.confidence.publish(&header)) {
                Ok(()) => published |= OUTPUT_CONFIDENCE,
                Err(e) => log(&e),
            }
        }
        if let Some(calibrated) = &mut self.calibrated
            && calibrated_wanted != 0
        {
            published |= outside_transport(|| {
                let (left, _) = match frame_images(&taken) {
                    Ok(images) => images,
                    Err(_) => return 0,
                };
                let packed = crate::outputs::packed_left(&mut calibrated.left, &prepared, &left);
                let disparity = if needs_mask {
                    self.confidence.masked(sample.payload(), threshold)
                } else {
                    sample.payload()
                };
                calibrated.ports.publish(
                    &self.engine,
                    calibrated_wanted,
                    &header,
                    disparity,
                    packed,
                    left.format(),
                    |e| log(e),
                )
            });
        }
        header.outputs = published;
        drop(taken); // releases the frame back to the camera
        *sample.user_header_mut() = header;
        let Ok(outputs) = self.outputs.lock() else {
            return;
        };
        if let Err(err) = sample.send() {
            eprintln!(
                "scvd: stream {}: cannot publish the disparity of frame {}: {err:?}",
                self.config.name, header.sequence
            );
        }
        self.counters.ok.fetch_add(1, Ordering::Relaxed);
        let kind = if computed.start == StartKind::Warm {
            &self.counters.warm
        } else {
            &self.counters.cold
        };
        kind.fetch_add(1, Ordering::Relaxed);
        outputs.answer(header);
        drop(outputs);
        self.counters.record_latency(
            publish_time.saturating_sub(header.receive_time_nanos),
            computed.compute_nanos,
        );
    }

    /// Rectifies a raw frame of a calibrated stream, then runs the engine on the pair
    /// ([`Self::compute`]).
    fn compute_frame(
        &mut self,
        taken: &Taken,
        facts: &FrameFacts,
        out: &mut [f32],
    ) -> Result<(Computed, crate::outputs::Prepared), FrameFailure> {
        let (left, right) = frame_images(taken)?;
        let geometry = taken.geometry;
        let Some(mut calibrated) = self.calibrated.take() else {
            let computed = self.compute(taken, facts, out, left, right)?;
            let window = (0, 0, geometry.width, geometry.height);
            return Ok((
                computed,
                crate::outputs::Prepared {
                    rectified: false,
                    valid_window: window,
                },
            ));
        };
        let result = (|| {
            let prepared =
                calibrated.prepare(&self.engine, &taken.header, &geometry, &left, &right)?;
            let computed = if prepared.rectified {
                let (w, h) = (geometry.width as usize, geometry.height as usize);
                let format = left.format();
                let stride = w * format.bytes_per_pixel();
                let image = |bytes| {
                    ImageRef::new(bytes, w, h, stride, format).map_err(FrameFailure::RectifiedImage)
                };
                let (l, r) = (image(&calibrated.left)?, image(&calibrated.right)?);
                self.compute(taken, facts, out, l, r)?
            } else {
                self.compute(taken, facts, out, left, right)?
            };
            Ok((computed, prepared))
        })();
        self.calibrated = Some(calibrated);
        result
    }

    /// The policy's memory of `camera`, created (and the least recently used one evicted past
    /// `max_cameras`) on first use.
    fn camera(&mut self, camera: u128) -> &mut CameraWarm {
        if let Some(i) = self.camera_order.iter().position(|c| *c == camera) {
            self.camera_order.remove(i);
        } else if self.camera_order.len() >= self.max_cameras {
            let evicted = self.camera_order.remove(0);
            self.cameras.remove(&evicted);
            if self.engine_camera == Some(evicted) {
                self.engine_camera = None;
            }
        }
        self.camera_order.push(camera);
        self.cameras.entry(camera).or_default()
    }

    /// Runs the engine as the camera's warm-start plan says ([`crate::warm`]): warm from the
    /// camera's own state, cold, or a keyframe (both; the cold result is kept); a warm result
    /// that looks diverged is recomputed cold. Cold results are checked for a set-up fault.
    fn compute(
        &mut self,
        taken: &Taken,
        facts: &FrameFacts,
        out: &mut [f32],
        left: ImageRef<'_>,
        right: ImageRef<'_>,
    ) -> Result<Computed, FrameFailure> {
        let geometry = taken.geometry;
        let (width, height) = (geometry.width as usize, geometry.height as usize);
        let warm_config = self.config.warm;
        let camera = taken.camera;
        // The engine holds another camera's state: keep it for that camera's next frame.
        if let Some(other) = self.engine_camera.filter(|c| *c != camera) {
            if let Some(cam) = self.cameras.get_mut(&other) {
                let saved = cam.saved_state.get_or_insert_with(Default::default);
                saved.clone_from(self.engine.state());
            }
            self.engine_camera = None;
        }
        let engine_has_state =
            self.engine_camera == Some(camera) && self.engine.has_state_for(width, height);
        let cam = self.camera(camera);
        let mut plan = cam.plan(facts, &warm_config);
        let saved = cam.saved_state.take();
        let state_fits = engine_has_state
            || saved.as_ref().is_some_and(|s| {
                let scale = self.engine.input_scale();
                s.width == scale.scaled_len(width) && s.height == scale.scaled_len(height)
            });
        if !matches!(plan, Plan::Cold(_)) && !state_fits {
            plan = Plan::Cold(ResetReason::FirstFrame);
        }
        let warm_source = if engine_has_state {
            None
        } else {
            saved.as_ref()
        };
        let started = monotonic_nanos();
        let (warm_iters, cold_iters) = (self.config.warm_iters, self.config.cold_iters);
        let (capture, encoded_cost_iteration) = self
            .config
            .telemetry
            .as_ref()
            .map_or((Capture::None, 1), |t| {
                (t.capture(facts.sequence), t.encoded_cost_iteration())
            });
        let run = |engine: &mut Engine, warm: bool, out: &mut [f32]| {
            let request = InferRequest {
                iters: if warm { warm_iters } else { cold_iters },
                warm: match (warm, warm_source) {
                    (false, _) => WarmStart::Cold,
                    (true, Some(state)) => WarmStart::Explicit(state),
                    (true, None) => WarmStart::Previous,
                },
                capture,
                encoded_cost_iteration,
            };
            engine
                .infer(left, right, &request, out)
                .map_err(FrameFailure::Engine)
        };
        let final_of = |r: &scv_kernels::InferReport| r.residuals().last().copied().unwrap_or(0.0);
        let mut drift = None;
        let mut keep_warm_state = false;
        let (report, start, reset) = match plan {
            Plan::Cold(reason) => (run(&mut self.engine, false, out)?, StartKind::Cold, reason),
            Plan::Warm => {
                let report = run(&mut self.engine, true, out)?;
                let diverged = self
                    .cameras
                    .get(&camera)
                    .is_some_and(|c| c.diverged(final_of(&report), &warm_config));
                if diverged {
                    let report = run(&mut self.engine, false, out)?;
                    (report, StartKind::Cold, ResetReason::Diverged)
                } else {
                    (report, StartKind::Warm, ResetReason::None)
                }
            }
            Plan::Keyframe => {
                // Warm, then cold; the one the features support better is published and its
                // state kept (a cold start can be the worse one: far disparities converge over
                // frames).
                let mut warm_out = std::mem::take(&mut self.keyframe_warm);
                warm_out.resize(out.len(), 0.0);
                if warm_out.capacity() > 8 * warm_out.len() + 1024 {
                    warm_out.shrink_to_fit(); // after a much larger frame
                }
                let result = (|| {
                    let warm = run(&mut self.engine, true, &mut warm_out)?;
                    let warm_support = self.engine.support(&warm_out, width, height);
                    self.keyframe_state.clone_from(self.engine.state());
                    let cold = run(&mut self.engine, false, out)?;
                    let cold_support = self.engine.support(out, width, height);
                    drift = Some(crate::warm::mean_abs_difference(&warm_out, out));
                    Ok::<_, FrameFailure>(match (warm_support, cold_support) {
                        (Some(w), Some(c)) if w > c => {
                            out.copy_from_slice(&warm_out);
                            keep_warm_state = true;
                            (warm, StartKind::Warm, ResetReason::Keyframe)
                        }
                        _ => (cold, StartKind::Cold, ResetReason::Keyframe),
                    })
                })();
                self.keyframe_warm = warm_out;
                result?
            }
        };
        self.engine_camera = Some(camera);
        if keep_warm_state {
            // The engine holds the cold run's state: the camera's next frame starts from the
            // warm one instead.
            let kept = std::mem::take(&mut self.keyframe_state);
            let cam = self.camera(camera);
            let saved = cam.saved_state.get_or_insert_with(Default::default);
            saved.clone_from(&kept);
            self.keyframe_state = kept;
            self.engine_camera = None;
        }
        let final_residual = final_of(&report);
        let check = (start == StartKind::Cold || plan == Plan::Keyframe)
            .then(|| crate::warm::check_views(&self.engine, left, right))
            .flatten();
        let name = self.config.name.clone();
        let telemetry = self.config.telemetry.clone();
        let cam = self.camera(camera);
        if let Some(check) = check {
            let verdict = MatchWarning::from_check(&check);
            let changed = verdict != cam.match_warning.as_ref().map(|(w, _)| *w);
            cam.match_warning = verdict.map(|w| (w, w.message(&check)));
            if changed {
                let line = match &cam.match_warning {
                    Some((_, message)) => format!("frame {}: {message}", facts.sequence),
                    None => format!("frame {}: the views match again", facts.sequence),
                };
                eprintln!("scvd: stream {name}: {line}");
                if let Some(t) = &telemetry {
                    t.log_text(Some(name.as_str()), "WARN", line);
                }
            }
        }
        cam.computed(
            facts,
            Outcome {
                cold: start == StartKind::Cold,
                final_residual,
                keyframe_drift_px: drift,
            },
            &warm_config,
        );
        let warning = cam.match_warning.clone();
        if let Some(telemetry) = &self.config.telemetry {
            let model = self.engine.model().config();
            telemetry.submit_frame(&crate::telemetry::FrameView {
                stream: self.config.name.as_str(),
                sequence: facts.sequence,
                capture_time_nanos: facts.capture_time_nanos,
                left,
                right,
                disparity: out,
                ground_truth: None,
                report: &report,
                internals: self.engine.internals(),
                levels: model.levels,
                max_disparity_px: model.max_disparity_px as f32,
                warm: start == StartKind::Warm,
                reset_reason: (start == StartKind::Cold || reset == ResetReason::Keyframe)
                    .then(|| reset.name()),
                transport: None,
                total: None,
                calibration: self.config.calibration.as_ref().map(|c| {
                    crate::telemetry::Calibration {
                        focal_length_px: c.rig.fx_px as f32,
                        principal_point_px: [c.rig.cx_px as f32, c.rig.cy_px as f32],
                        baseline_meters: c.rig.baseline_m as f32,
                        disparity_offset_px: (c.rig.cx_px - c.rig.right_cx_px) as f32,
                    }
                }),
            });
        }
        Ok(Computed {
            start,
            reset,
            iterations: report.iters_run,
            final_residual,
            compute_nanos: monotonic_nanos().saturating_sub(started),
            warning,
        })
    }

    fn fail(&self, taken: Taken, failure: &FrameFailure) {
        let message = failure.to_string();
        let mut answer = taken.base_answer();
        drop(taken);
        eprintln!(
            "scvd: stream {}: frame {} failed: {message}",
            self.config.name, answer.sequence
        );
        self.counters.failed.fetch_add(1, Ordering::Relaxed);
        if let Some(t) = &self.config.telemetry {
            t.log_text(
                Some(self.config.name.as_str()),
                "ERROR",
                format!("frame {} failed: {message}", answer.sequence),
            );
        }
        answer.status = AnswerStatus::EngineError as u32;
        answer.error_code = ENGINE_ERROR_CODE;
        answer.set_message(&message);
        if let Ok(outputs) = self.outputs.lock() {
            outputs.answer(answer);
        }
    }
}
