//! One served stream: a receiver thread that takes every frame, a worker
//! thread that runs the engine, and the warm-start policy.
//!
//! Threads per stream:
//! - `scv-rx-<stream>` sleeps on a WaitSet attached to the frames event.
//!   When woken it drains the frames queue: each frame is validated (an
//!   invalid one is answered at once with an error status) and put into a
//!   one-frame slot. A frame still waiting in the slot when a newer one
//!   arrives is answered `dropped` (newest wins) and released.
//! - `scv-stream-<stream>` takes the frame from the slot, decides warm or
//!   cold, lets the engine read the pixels in place from the frames sample
//!   and write the disparity into a loaned disparity sample, and publishes.
//!
//! Every frame taken gets exactly one answer on `answers` (and `Ok` ones
//! also on `disparity`). Frames overwritten in the queue before the
//! receiver took them are named by the next answer to the same camera
//! (`taken_sequence_delta`, from `highest_sequence_by_camera`). Per-frame
//! errors are logged only here.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use scv_client::clock::monotonic_nanos;
use scv_client::ipc::{self, IpcError, Open, StreamQos};
use scv_client::mapped::Mappings;
use scv_client::protocol::{
    AnswerStatus, DisparityHeader, ENGINE_ERROR_CODE, EVENT_ANSWER_READY, EVENT_SHUTDOWN,
    FLAG_RESET_WARM_START, FrameError, FrameGeometry, FrameHeader, FrameLimits, OUTPUT_CONFIDENCE,
    OUTPUT_DEPTH, OUTPUT_DEPTH_MM, OUTPUT_DISPARITY, OUTPUT_POINTS, ResetReason, StartKind,
    StreamName, StreamStatus, validate_frame,
};
use scv_client::wait::{SpinPolicy, Waiter, Wake, port_fd};
use scv_kernels::{
    Capture, Engine, EngineOptions, ImageRef, InferRequest, InputScale, Model, WarmStart, WarmState,
};

use crate::outputs::{CalibratedOutputs, ConfidenceOutput, StreamCalibration};
use crate::warm::{CameraWarm, FrameFacts, MatchWarning, Outcome, Plan, WarmConfig};

use crate::alloc_count::{large_transport_allocations, outside_transport, transport_section};

mod receiver;
mod worker;

use receiver::Receiver;
use worker::Worker;

use crate::service::Ipc;

/// How a stream computes and when its warm start resets.
#[derive(Debug, Clone)]
pub struct StreamConfig {
    /// The stream.
    pub name: StreamName,
    /// Iterations of a cold start.
    pub cold_iters: usize,
    /// Iterations of a warm start.
    pub warm_iters: usize,
    /// The warm-start policy ([`crate::warm`]): resets, divergence, keyframes.
    pub warm: WarmConfig,
    /// Frame limits.
    pub limits: FrameLimits,
    /// QoS of the stream's services.
    pub qos: StreamQos,
    /// Engine threads.
    pub threads: usize,
    /// Resolution the network runs at, relative to the frames.
    pub input_scale: InputScale,
    /// Steps of the sub-pixel refinement (0: off).
    pub refine_iters: usize,
    /// Disparity values the disparity segment is first sized for (grows).
    pub initial_pixels: usize,
    /// Rerun logging (`--rerun`), when on.
    pub telemetry: Option<crate::telemetry::TelemetryHandle>,
    /// How long the receiver may spin around a steady camera's predicted
    /// next frame while the engine is idle ([`scv_client::wait`]).
    pub spin: SpinPolicy,
    /// The stream's stereo calibration: raw frames are rectified with it and depth, the point
    /// cloud and the rectified left image are published ([`crate::outputs`]).
    pub calibration: Option<Arc<StreamCalibration>>,
    /// Depth, depth in millimetres and points are invalid where the confidence is below this
    /// (`--min-confidence`, 0..=1); 0: no threshold.
    pub min_confidence: f32,
}

/// Counters shared by the stream's threads and the status publisher.
#[derive(Debug, Default)]
pub struct Counters {
    taken: AtomicU64,
    ok: AtomicU64,
    dropped: AtomicU64,
    invalid: AtomicU64,
    failed: AtomicU64,
    warm: AtomicU64,
    cold: AtomicU64,
    unseen: AtomicU64,
    warned: AtomicU64,
    last_warning_code: AtomicU32,
    last_sequence: AtomicU64,
    window: Mutex<Window>,
    /// The previous period's window, swapped in by [`Counters::snapshot`] so that neither
    /// allocates after the first period.
    spare: Mutex<Window>,
}

/// Latencies since the last status, at most [`WINDOW_CAPACITY`] of each.
#[derive(Debug, Default)]
struct Window {
    latency_nanos: Vec<u64>,
    compute_nanos: Vec<u64>,
    handoff_nanos: Vec<u64>,
}

/// Appends `value` unless `samples` is full; reserves the whole capacity on first use.
fn push_bounded(samples: &mut Vec<u64>, value: u64) {
    if samples.capacity() < WINDOW_CAPACITY {
        samples.reserve_exact(WINDOW_CAPACITY - samples.len());
    }
    if samples.len() < WINDOW_CAPACITY {
        samples.push(value);
    }
}

/// Latency samples kept per status period (more are not recorded).
const WINDOW_CAPACITY: usize = 4096;

/// Longest sleep of the receiver before it re-checks its stop flag (a stop
/// request also wakes it through the frames event).
const RECEIVER_WAKE_PERIOD: Duration = Duration::from_secs(1);

impl Counters {
    /// Records a published frame's take -> publish latency and compute time (its hand-off was
    /// recorded when it was taken).
    fn record_latency(&self, latency: u64, compute: u64) {
        if let Ok(mut w) = self.window.lock() {
            push_bounded(&mut w.latency_nanos, latency);
            push_bounded(&mut w.compute_nanos, compute);
        }
    }

    fn record_handoff(&self, handoff: u64) {
        if let Ok(mut w) = self.window.lock() {
            push_bounded(&mut w.handoff_nanos, handoff);
        }
    }

    /// A status snapshot; empties the latency window (latencies read 0 for a period without
    /// frames).
    pub fn snapshot(&self, stream: &StreamName, uptime_nanos: u64) -> StreamStatus {
        use scv_client::stats::percentile;
        let mut spare = match self.spare.lock() {
            Ok(spare) => spare,
            Err(poisoned) => poisoned.into_inner(),
        };
        spare.latency_nanos.clear();
        spare.compute_nanos.clear();
        spare.handoff_nanos.clear();
        if let Ok(mut w) = self.window.lock() {
            std::mem::swap(&mut *w, &mut *spare);
        }
        let Window {
            latency_nanos: latency,
            compute_nanos: compute,
            handoff_nanos: handoff,
        } = &mut *spare;
        let load = |c: &AtomicU64| c.load(Ordering::Relaxed);
        StreamStatus {
            protocol_version: scv_client::protocol::PROTOCOL_VERSION,
            daemon_pid: std::process::id(),
            frames_taken: load(&self.taken),
            frames_ok: load(&self.ok),
            frames_dropped: load(&self.dropped),
            frames_invalid: load(&self.invalid),
            frames_failed: load(&self.failed),
            frames_warm: load(&self.warm),
            frames_cold: load(&self.cold),
            frames_overwritten: load(&self.unseen),
            last_sequence: load(&self.last_sequence),
            latency_p50_nanos: percentile(latency, 50.0).unwrap_or(0),
            latency_p99_nanos: percentile(latency, 99.0).unwrap_or(0),
            compute_p50_nanos: percentile(compute, 50.0).unwrap_or(0),
            handoff_p50_nanos: percentile(handoff, 50.0).unwrap_or(0),
            handoff_p99_nanos: percentile(handoff, 99.0).unwrap_or(0),
            transport_large_allocations: large_transport_allocations(),
            uptime_nanos,
            stream: stream.to_field(),
            frames_warned: load(&self.warned),
            last_warning_code: self.last_warning_code.load(Ordering::Relaxed),
            reserved: 0,
        }
    }
}

/// Failures while setting a stream up.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// iceoryx2 plumbing failed.
    #[error("stream {stream}: {source}")]
    Ipc {
        /// The stream.
        stream: String,
        /// The failure.
        source: IpcError,
    },
    /// Another live daemon serves the stream.
    #[error(
        "stream {stream} is already served by scvd pid {pid} (one daemon per stream and domain)"
    )]
    AlreadyServed {
        /// The stream.
        stream: String,
        /// The serving daemon's process id (from its status).
        pid: u32,
    },
    /// The engine could not be built.
    #[error("stream {stream}: cannot build the engine: {source}")]
    Engine {
        /// The stream.
        stream: String,
        /// The failure.
        source: scv_kernels::EngineError,
    },
    /// The mapping table every frame is checked against cannot be read.
    #[error("stream {stream}: {source}")]
    Mappings {
        /// The stream.
        stream: String,
        /// The failure.
        source: scv_client::mapped::MappingsError,
    },
    /// A thread could not be started.
    #[error("stream {stream}: cannot start thread {thread}: {source}")]
    Thread {
        /// The stream.
        stream: String,
        /// The thread name.
        thread: String,
        /// The OS error.
        source: std::io::Error,
    },
}

/// The publishing side, shared by receiver and worker.
struct Outputs {
    stream: StreamName,
    disparity: Publisher<Ipc, [f32], DisparityHeader>,
    answers: Publisher<Ipc, DisparityHeader, ()>,
    notifier: Notifier<Ipc>,
}

impl Outputs {
    /// Publishes an answer on `answers` (and notifies); an `ok` answer keeps the
    /// `publish_time_nanos` its disparity sample was stamped with, others are stamped now.
    fn answer(&self, mut header: DisparityHeader) {
        header.stream = self.stream.to_field();
        if header.publish_time_nanos == 0 {
            header.publish_time_nanos = monotonic_nanos();
        }
        if let Err(err) = self.answers.send_copy(header) {
            eprintln!(
                "scvd: stream {}: cannot publish the answer to frame {}: {err:?}",
                self.stream, header.sequence
            );
        }
        self.notify();
    }

    fn notify(&self) {
        if let Err(err) = self.notifier.notify() {
            eprintln!(
                "scvd: stream {}: cannot notify subscribers: {err:?}",
                self.stream
            );
        }
    }
}

/// A validated frame waiting for or in the engine.
struct Taken {
    sample: Sample<Ipc, [u8], FrameHeader>,
    geometry: FrameGeometry,
    header: FrameHeader,
    receive_time_nanos: u64,
    /// [`DisparityHeader::taken_sequence_delta`] of this frame.
    taken_sequence_delta: u32,
    /// The largest `taken_sequence_delta` among this frame and the frames it replaced in the
    /// slot (newest wins): how far the camera's sequence jumped between two frames the daemon
    /// took since the engine's last frame. Frames the daemon took and dropped itself do not
    /// widen it, so an overloaded daemon keeps its warm start.
    max_sequence_step: u64,
    /// The frame comes from a camera the stream has not seen before.
    new_camera: bool,
    /// The camera (publisher) that sent it.
    camera: u128,
}

impl Taken {
    fn base_answer(&self) -> DisparityHeader {
        answer_for(
            &self.header,
            self.receive_time_nanos,
            self.taken_sequence_delta,
        )
    }
}

fn answer_for(
    header: &FrameHeader,
    receive_time_nanos: u64,
    taken_sequence_delta: u32,
) -> DisparityHeader {
    DisparityHeader {
        sequence: header.sequence,
        taken_sequence_delta,
        capture_time_nanos: header.capture_time_nanos,
        frame_send_time_nanos: header.send_time_nanos,
        receive_time_nanos,
        width: header.width,
        height: header.height,
        ..DisparityHeader::default()
    }
}

#[derive(Default)]
struct SlotState {
    pending: Option<Taken>,
    closed: bool,
}

/// The one-frame hand-over between receiver and worker.
#[derive(Default)]
struct Slot {
    state: Mutex<SlotState>,
    ready: Condvar,
    /// The worker is computing a frame (a frame taken now would wait for it,
    /// so the receiver does not spin for it).
    busy: AtomicBool,
}

/// A running stream.
pub struct RunningStream {
    /// The stream.
    pub name: StreamName,
    /// Its counters.
    pub counters: Arc<Counters>,
    shutdown_notifier: Notifier<Ipc>,
    stop: Arc<AtomicBool>,
    receiver: Option<JoinHandle<()>>,
    worker: Option<JoinHandle<()>>,
    status: Publisher<Ipc, StreamStatus, ()>,
    _services: Services,
}

/// Keeps the stream's services open for the daemon's lifetime.
#[expect(dead_code, reason = "held only to keep the services alive")]
struct Services {
    frames: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, [u8], FrameHeader>,
    frames_event: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    disparity: iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        Ipc,
        [f32],
        DisparityHeader,
    >,
    disparity_event: iceoryx2::service::port_factory::event::PortFactory<Ipc>,
    answers:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, DisparityHeader, ()>,
    status: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Ipc, StreamStatus, ()>,
}

fn ipc_err(stream: &StreamName) -> impl Fn(IpcError) -> StreamError + '_ {
    move |source| StreamError::Ipc {
        stream: stream.to_string(),
        source,
    }
}

fn port_err<E: std::fmt::Debug>(
    stream: &StreamName,
    port: &'static str,
    service: String,
) -> impl FnOnce(E) -> StreamError {
    let stream = stream.to_string();
    move |e| StreamError::Ipc {
        stream,
        source: IpcError::Port {
            port,
            service,
            details: format!("{e:?}"),
        },
    }
}

impl RunningStream {
    /// Creates the stream's services and ports and starts its threads.
    pub fn start(
        node: &Node<Ipc>,
        config: StreamConfig,
        model: Arc<Model>,
    ) -> Result<Self, StreamError> {
        let name = config.name.clone();
        let err = ipc_err(&name);
        let mode = Open::CreateWith(&config.qos);
        let frames = ipc::frames_service(node, &name, mode).map_err(&err)?;
        let frames_event = ipc::frames_event(node, &name, mode).map_err(&err)?;
        let disparity = ipc::disparity_service(node, &name, mode).map_err(&err)?;
        let disparity_event = ipc::disparity_event(node, &name, mode).map_err(&err)?;
        let answers = ipc::answers_service(node, &name, mode).map_err(&err)?;
        let status = ipc::status_service(node, &name, mode).map_err(&err)?;

        let subscriber = create_frame_subscriber(node, &frames, &name)?;
        let listener = frames_event.listener_builder().create().map_err(port_err(
            &name,
            "listener",
            name.frames_service(),
        ))?;
        let shutdown_notifier = frames_event
            .notifier_builder()
            .default_event_id(EventId::new(EVENT_SHUTDOWN))
            .create()
            .map_err(port_err(&name, "notifier", name.frames_service()))?;
        let disparity_publisher = disparity
            .publisher_builder()
            .initial_max_slice_len(config.initial_pixels.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(port_err(&name, "publisher", name.disparity_service()))?;
        let answers_publisher = answers
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(port_err(&name, "publisher", name.answers_service()))?;
        let notifier = disparity_event
            .notifier_builder()
            .default_event_id(EventId::new(EVENT_ANSWER_READY))
            .create()
            .map_err(port_err(&name, "notifier", name.disparity_service()))?;
        let status_publisher = status
            .publisher_builder()
            .max_loaned_samples(1)
            .create()
            .map_err(port_err(&name, "publisher", name.status_service()))?;

        let engine = Engine::new(
            model,
            EngineOptions {
                threads: config.threads,
                isa: None,
                thread_name: format!("scv-kernel-{name}"),
                input_scale: config.input_scale,
                refine_iters: config.refine_iters,
                ..Default::default()
            },
        )
        .map_err(|source| StreamError::Engine {
            stream: name.to_string(),
            source,
        })?;

        let outputs = Arc::new(Mutex::new(Outputs {
            stream: name.clone(),
            disparity: disparity_publisher,
            answers: answers_publisher,
            notifier,
        }));
        let counters = Arc::new(Counters::default());
        let slot = Arc::new(Slot::default());
        let stop = Arc::new(AtomicBool::new(false));

        let receiver = Receiver {
            name: name.clone(),
            limits: config.limits,
            subscriber,
            outputs: outputs.clone(),
            counters: counters.clone(),
            slot: slot.clone(),
            stop: stop.clone(),
            last_sequence_by_camera: HashMap::new(),
            highest_sequence_by_camera: HashMap::new(),
            telemetry: config.telemetry.clone(),
            waiter: Waiter::new(config.spin),
            carried: HashMap::new(),
            mappings: Mappings::open().map_err(|source| StreamError::Mappings {
                stream: name.to_string(),
                source,
            })?,
            calibration: config.calibration.clone(),
        };
        let calibrated = config
            .calibration
            .clone()
            .map(|c| CalibratedOutputs::create(node, &name, c, &config.qos))
            .transpose()
            .map_err(&err)?;
        let confidence = ConfidenceOutput::create(node, &name, &config.qos).map_err(&err)?;
        let worker = Worker {
            config: config.clone(),
            engine,
            outputs,
            counters: counters.clone(),
            slot,
            cameras: HashMap::new(),
            camera_order: Vec::new(),
            engine_camera: None,
            max_cameras: config.qos.max_cameras.max(1),
            keyframe_warm: Vec::new(),
            keyframe_state: WarmState::default(),
            calibrated,
            confidence,
        };
        let spawn = |thread: String, f: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new()
                .name(thread.clone())
                .spawn(f)
                .map_err(|source| StreamError::Thread {
                    stream: name.to_string(),
                    thread,
                    source,
                })
        };
        let worker = spawn(format!("scv-stream-{name}"), Box::new(move || worker.run()))?;
        let receiver = spawn(
            format!("scv-rx-{name}"),
            Box::new(move || receiver.run(listener)),
        )?;
        Ok(Self {
            name: name.clone(),
            counters,
            shutdown_notifier,
            stop,
            receiver: Some(receiver),
            worker: Some(worker),
            status: status_publisher,
            _services: Services {
                frames,
                frames_event,
                disparity,
                disparity_event,
                answers,
                status,
            },
        })
    }

    /// Publishes a status snapshot.
    pub fn publish_status(&self, uptime_nanos: u64) -> StreamStatus {
        let status = self.counters.snapshot(&self.name, uptime_nanos);
        if let Err(err) = self.status.send_copy(status) {
            eprintln!("scvd: stream {}: cannot publish status: {err:?}", self.name);
        }
        status
    }

    /// Asks the threads to stop: the receiver stops taking frames, a frame
    /// waiting in the slot is answered `dropped`, the frame in the engine is
    /// finished and published.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Err(err) = self.shutdown_notifier.notify() {
            eprintln!(
                "scvd: stream {}: cannot wake the receiver: {err:?}",
                self.name
            );
        }
    }

    /// Waits for both threads; returns whether they ended without a panic.
    pub fn join(mut self) -> bool {
        let mut clean = true;
        for handle in [self.receiver.take(), self.worker.take()]
            .into_iter()
            .flatten()
        {
            clean &= handle.join().is_ok();
        }
        clean
    }

    /// Whether a thread of the stream has ended (it only ends on a stop
    /// request or a fatal error).
    pub fn is_finished(&self) -> bool {
        self.receiver.as_ref().is_none_or(JoinHandle::is_finished)
            || self.worker.as_ref().is_none_or(JoinHandle::is_finished)
    }
}

/// Creates the frames subscriber; a subscriber left by a daemon that was
/// killed is cleaned up first when the service is full.
fn create_frame_subscriber(
    node: &Node<Ipc>,
    frames: &iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        Ipc,
        [u8],
        FrameHeader,
    >,
    name: &StreamName,
) -> Result<Subscriber<Ipc, [u8], FrameHeader>, StreamError> {
    let mut attempts = 0;
    loop {
        match frames.subscriber_builder().create() {
            Ok(subscriber) => return Ok(subscriber),
            Err(err) if attempts < 50 => {
                if attempts == 0
                    && let Some(pid) = serving_daemon(node, name)
                {
                    return Err(StreamError::AlreadyServed {
                        stream: name.to_string(),
                        pid,
                    });
                }
                attempts += 1;
                let _ = err;
                node.blocking_cleanup_dead_nodes(Duration::from_millis(100));
                frames.blocking_cleanup_dead_nodes(Duration::from_millis(100));
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(err) => {
                return Err(port_err(name, "subscriber", name.frames_service())(err));
            }
        }
    }
}

/// The pid of another live daemon whose status the stream's status service holds, if any.
fn serving_daemon(node: &Node<Ipc>, name: &StreamName) -> Option<u32> {
    let status = ipc::read_status(node, name, Duration::from_millis(300)).ok()??;
    let pid = status.daemon_pid;
    let alive = std::path::Path::new(&format!("/proc/{pid}")).exists();
    (pid != 0 && pid != std::process::id() && alive).then_some(pid)
}

#[cfg(test)]
mod tests {
    use super::receiver::{TakenGap, note_taken};
    use super::*;

    #[test]
    fn taken_sequence_delta_counts_from_the_cameras_highest_frame_taken() {
        let mut highest = HashMap::new();
        let gap = |delta, overwritten| TakenGap {
            taken_sequence_delta: delta,
            overwritten_frames: overwritten,
        };
        // First frame of camera 1, then consecutive, then 3 overwritten.
        assert_eq!(note_taken(&mut highest, 1, 7), gap(0, 0));
        assert_eq!(note_taken(&mut highest, 1, 8), gap(1, 0));
        assert_eq!(note_taken(&mut highest, 1, 12), gap(4, 3));
        // Another camera starts afresh and does not disturb camera 1.
        assert_eq!(note_taken(&mut highest, 2, 100), gap(0, 0));
        assert_eq!(note_taken(&mut highest, 1, 13), gap(1, 0));
        // A frame that goes backwards (answered invalid) or repeats has
        // delta 0 and leaves the highest as it is.
        assert_eq!(note_taken(&mut highest, 1, 5), gap(0, 0));
        assert_eq!(note_taken(&mut highest, 1, 13), gap(0, 0));
        assert_eq!(note_taken(&mut highest, 1, 15), gap(2, 1));
        // Saturation.
        assert_eq!(
            note_taken(&mut highest, 1, 15 + (1 << 40)),
            gap(u32::MAX, (1 << 40) - 1)
        );
    }
}
