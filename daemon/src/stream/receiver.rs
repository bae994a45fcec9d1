//! The transport thread of a stream: takes frames from the frames queue, validates them
//! against the bytes actually mapped and the limits, answers what it refuses, and hands the rest
//! to the worker (newest wins).

use super::*;

pub(super) struct Receiver {
    pub(super) name: StreamName,
    pub(super) limits: FrameLimits,
    pub(super) subscriber: Subscriber<Ipc, [u8], FrameHeader>,
    pub(super) outputs: Arc<Mutex<Outputs>>,
    pub(super) counters: Arc<Counters>,
    pub(super) slot: Arc<Slot>,
    pub(super) stop: Arc<AtomicBool>,
    /// Sequence of each camera's last valid frame (the backwards check).
    pub(super) last_sequence_by_camera: HashMap<u128, u64>,
    /// Highest sequence taken from each camera, valid or not: frames
    /// overwritten before the daemon took them are the gaps above it (an
    /// invalid frame was taken and answered, so it is not a gap).
    pub(super) highest_sequence_by_camera: HashMap<u128, u64>,
    pub(super) telemetry: Option<crate::telemetry::TelemetryHandle>,
    /// Sleeps on the frames event, spinning around predicted arrivals.
    pub(super) waiter: Waiter,
    /// What waiting frames released before newer ones were received knew (their
    /// `max_sequence_step` and `new_camera`), per camera: the camera's next valid frame taken
    /// inherits it, as it would have by replacing that frame in the slot. Another camera's
    /// frames never do (each camera has its own warm state).
    pub(super) carried: HashMap<u128, (u64, bool)>,
    /// The process's mapping table: the bound every frame is checked against.
    pub(super) mappings: Mappings,
    /// The stream's calibration (raw frames need one; it may fix the frame size).
    pub(super) calibration: Option<Arc<StreamCalibration>>,
}

impl Receiver {
    pub(super) fn run(mut self, listener: Listener<Ipc>) {
        if let Err(err) = self.wait_loop(&listener) {
            eprintln!("scvd: stream {}: receiver stopped: {err}", self.name);
        }
        // Close the slot: the worker answers a waiting frame `dropped` and
        // finishes the one it is computing.
        if let Ok(mut state) = self.slot.state.lock() {
            state.closed = true;
            if let Some(taken) = state.pending.take() {
                drop(state);
                self.answer_dropped(taken, "daemon shutting down before computing this frame");
            }
        }
        self.slot.ready.notify_all();
    }

    fn wait_loop(&mut self, listener: &Listener<Ipc>) -> Result<(), String> {
        // Frames sent before the daemon attached are taken right away.
        self.drain();
        while !self.stop.load(Ordering::SeqCst) {
            // Spin for the next frame only while the engine is idle: a frame
            // taken early would wait for the engine anyway.
            let engine_idle = !self.slot.busy.load(Ordering::Acquire);
            let (subscriber, stop) = (&self.subscriber, &self.stop);
            let wake = self
                .waiter
                .wait(
                    port_fd(listener),
                    RECEIVER_WAKE_PERIOD,
                    engine_idle,
                    || subscriber.has_samples().unwrap_or(false) || stop.load(Ordering::SeqCst),
                    || {
                        listener.try_wait(|_| {}).ok();
                    },
                )
                .map_err(|e| format!("waiting on the frames event failed: {e}"))?;
            if wake == Wake::Event {
                // Consume the notifications, else the next wait sees them again.
                listener
                    .try_wait(|_| {})
                    .map_err(|e| format!("listener failed: {e:?}"))?;
            }
            if self.stop.load(Ordering::SeqCst) {
                break;
            }
            self.drain();
        }
        Ok(())
    }

    /// Takes every queued frame.
    fn drain(&mut self) {
        loop {
            let _section = transport_section();
            // Release a frame still waiting for the worker before taking a
            // newer one: the newest wins, and the daemon never holds more
            // than two frames (one waiting, one in the engine).
            match self.subscriber.has_samples() {
                Ok(true) => {
                    let replaced = self
                        .slot
                        .state
                        .lock()
                        .ok()
                        .and_then(|mut s| s.pending.take());
                    if let Some(taken) = replaced {
                        self.carry(&taken);
                        self.answer_dropped(taken, "replaced by a newer frame (newest wins)");
                    }
                }
                Ok(false) => return,
                Err(err) => {
                    eprintln!(
                        "scvd: stream {}: frames queue unreadable: {err:?}",
                        self.name
                    );
                    return;
                }
            }
            match self.subscriber.receive() {
                Ok(Some(sample)) => self.take(sample),
                Ok(None) => return,
                Err(err) => {
                    eprintln!("scvd: stream {}: cannot take a frame: {err:?}", self.name);
                    return;
                }
            }
        }
    }

    /// Checks the sample against the memory really mapped for it, before anything of it is
    /// read: its user header must lie inside one mapping, and its claimed payload length (the
    /// sender's word) must end inside the same mapping. `None`: even the header is outside
    /// mapped memory, so the frame cannot be read, let alone answered.
    fn check_mapped(
        &mut self,
        sample: &Sample<Ipc, [u8], FrameHeader>,
    ) -> Option<Result<(), FrameError>> {
        let header_address = std::ptr::from_ref(sample.user_header()) as usize;
        // `payload()` only builds the slice from iceoryx2's pointer and the claimed length; no
        // byte of it is read before the length is checked here.
        let payload = sample.payload();
        let (payload_address, claimed_bytes) = (payload.as_ptr() as usize, payload.len());
        let mapping = match self.mappings.containing(header_address) {
            Ok(mapping) => mapping,
            Err(err) => {
                eprintln!("scvd: stream {}: {err}", self.name);
                None
            }
        };
        let mapping = mapping.filter(|m| {
            header_address
                .checked_add(std::mem::size_of::<FrameHeader>())
                .is_some_and(|end| end <= m.end)
        })?;
        let mapped_bytes = if payload_address >= mapping.start {
            mapping.end.saturating_sub(payload_address)
        } else {
            0
        };
        Some(if claimed_bytes <= mapped_bytes {
            Ok(())
        } else {
            Err(FrameError::OutsideMapping {
                claimed_bytes: claimed_bytes as u64,
                mapped_bytes: mapped_bytes as u64,
            })
        })
    }

    fn take(&mut self, sample: Sample<Ipc, [u8], FrameHeader>) {
        let receive_time_nanos = monotonic_nanos();
        let Some(mapped) = self.check_mapped(&sample) else {
            drop(sample);
            self.counters.taken.fetch_add(1, Ordering::Relaxed);
            self.counters.invalid.fetch_add(1, Ordering::Relaxed);
            eprintln!(
                "scvd: stream {}: a frame whose header lies outside the memory mapped for it was dropped unanswered (its sequence cannot be read)",
                self.name
            );
            return;
        };
        let header = *sample.user_header();
        let sent = header.send_time_nanos;
        self.waiter.observe(
            if sent > 0 && sent <= receive_time_nanos && receive_time_nanos - sent < 1_000_000_000 {
                sent
            } else {
                receive_time_nanos
            },
        );
        self.counters.taken.fetch_add(1, Ordering::Relaxed);
        self.counters
            .last_sequence
            .store(header.sequence, Ordering::Relaxed);
        self.counters
            .record_handoff(receive_time_nanos.saturating_sub(header.send_time_nanos));

        let camera = sample.origin().value();
        let previous = self.last_sequence_by_camera.get(&camera).copied();
        let gap = note_taken(
            &mut self.highest_sequence_by_camera,
            camera,
            header.sequence,
        );
        if gap.overwritten_frames > 0 {
            self.counters
                .unseen
                .fetch_add(gap.overwritten_frames, Ordering::Relaxed);
        }
        let result = mapped
            .and_then(|()| {
                validate_frame(&header, sample.payload().len(), &self.name, &self.limits)
            })
            .and_then(|geometry| match previous {
                Some(previous) if header.sequence <= previous => {
                    Err(FrameError::SequenceBackwards {
                        sequence: header.sequence,
                        previous,
                    })
                }
                _ => Ok(geometry),
            })
            .and_then(|geometry| {
                StreamCalibration::check_frame(self.calibration.as_deref(), &self.name, &header)
                    .map(|()| geometry)
            });
        let geometry = match result {
            Ok(geometry) => geometry,
            Err(error) => {
                drop(sample);
                self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                eprintln!(
                    "scvd: stream {}: frame {} rejected: {error}",
                    self.name, header.sequence
                );
                if let Some(t) = &self.telemetry {
                    t.log_text(
                        Some(self.name.as_str()),
                        "ERROR",
                        format!("frame {} rejected: {error}", header.sequence),
                    );
                }
                let mut answer = answer_for(&header, receive_time_nanos, gap.taken_sequence_delta);
                answer.status = AnswerStatus::InvalidFrame as u32;
                answer.error_code = error.code();
                answer.set_message(&error.to_string());
                self.publish(answer);
                return;
            }
        };
        self.last_sequence_by_camera.insert(camera, header.sequence);
        let (carried_step, carried_new_camera) = self.carried.remove(&camera).unwrap_or((0, false));
        let taken = Taken {
            sample,
            geometry,
            header,
            receive_time_nanos,
            taken_sequence_delta: gap.taken_sequence_delta,
            max_sequence_step: u64::from(gap.taken_sequence_delta).max(carried_step),
            new_camera: previous.is_none() || carried_new_camera,
            camera,
        };
        let replaced = match self.slot.state.lock() {
            Ok(mut state) => {
                let mut taken = taken;
                if let Some(old) = state.pending.as_ref().filter(|old| old.camera == camera) {
                    taken.max_sequence_step = taken.max_sequence_step.max(old.max_sequence_step);
                    taken.new_camera |= old.new_camera;
                }
                state.pending.replace(taken)
            }
            Err(_) => None,
        };
        self.slot.ready.notify_one();
        if let Some(old) = replaced {
            if old.camera != camera {
                self.carry(&old);
            }
            self.answer_dropped(old, "replaced by a newer frame (newest wins)");
        }
    }

    /// Remembers what a waiting frame dropped without a successor of its own camera in the
    /// slot knew of that camera's sequence, for the camera's next frame taken.
    fn carry(&mut self, taken: &Taken) {
        let (step, new_camera) = self
            .carried
            .get(&taken.camera)
            .copied()
            .unwrap_or((0, false));
        self.carried.insert(
            taken.camera,
            (
                step.max(taken.max_sequence_step),
                new_camera || taken.new_camera,
            ),
        );
    }

    fn answer_dropped(&self, taken: Taken, why: &str) {
        let mut answer = taken.base_answer();
        drop(taken);
        if let Some(t) = &self.telemetry {
            t.log_text(
                Some(self.name.as_str()),
                "WARN",
                format!("frame {} dropped: {why}", answer.sequence),
            );
        }
        self.counters.dropped.fetch_add(1, Ordering::Relaxed);
        answer.status = AnswerStatus::Dropped as u32;
        answer.set_message(why);
        self.publish(answer);
    }

    fn publish(&self, answer: DisparityHeader) {
        if let Ok(outputs) = self.outputs.lock() {
            outputs.answer(answer);
        }
    }
}

/// What taking a frame says about the frames its camera sent before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct TakenGap {
    /// [`DisparityHeader::taken_sequence_delta`]: the sequence minus the
    /// highest sequence taken before from the camera, 0 for its first frame
    /// or one not above it, saturated at `u32::MAX`.
    pub(super) taken_sequence_delta: u32,
    /// Sequence numbers skipped between the two (not saturated): frames
    /// overwritten in the queue if the camera numbers consecutively.
    pub(super) overwritten_frames: u64,
}

/// Records that a frame with `sequence` was taken from `camera` (valid or
/// not: a taken frame is answered, so it is never a gap) and returns what
/// lies between it and the camera's highest frame taken before.
pub(super) fn note_taken(
    highest_by_camera: &mut HashMap<u128, u64>,
    camera: u128,
    sequence: u64,
) -> TakenGap {
    let highest = highest_by_camera.get(&camera).copied();
    let delta = match highest {
        None => 0,
        Some(highest) => sequence.saturating_sub(highest),
    };
    if highest.is_none_or(|highest| sequence > highest) {
        highest_by_camera.insert(camera, sequence);
    }
    TakenGap {
        taken_sequence_delta: u32::try_from(delta).unwrap_or(u32::MAX),
        overwritten_frames: delta.saturating_sub(1),
    }
}
