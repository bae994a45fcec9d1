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
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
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
    OUTPUT_DEPTH, OUTPUT_DEPTH_MM, OUTPUT_DISPARITY, OUTPUT_POINTS, PixelFormat, ResetReason,
    StartKind, StreamName, StreamStatus, validate_frame,
};
use scv_client::wait::{SpinPolicy, Waiter, Wake, port_fd};
use scv_kernels::{
    Capture, Engine, EngineOptions, ImageRef, InferRequest, InputScale, Model, WarmStart, WarmState,
};

use crate::outputs::{CalibratedOutputs, ConfidenceOutput, StreamCalibration};
use crate::warm::{CameraWarm, FrameFacts, MatchWarning, Outcome, Plan, WarmConfig};

use crate::alloc_count::{large_transport_allocations, outside_transport, transport_section};

/// The iceoryx2 service variant of the daemon: ports and samples cross
/// threads (receiver -> worker).
pub type Ipc = ipc_threadsafe::Service;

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

struct Receiver {
    name: StreamName,
    limits: FrameLimits,
    subscriber: Subscriber<Ipc, [u8], FrameHeader>,
    outputs: Arc<Mutex<Outputs>>,
    counters: Arc<Counters>,
    slot: Arc<Slot>,
    stop: Arc<AtomicBool>,
    /// Sequence of each camera's last valid frame (the backwards check).
    last_sequence_by_camera: HashMap<u128, u64>,
    /// Highest sequence taken from each camera, valid or not: frames
    /// overwritten before the daemon took them are the gaps above it (an
    /// invalid frame was taken and answered, so it is not a gap).
    highest_sequence_by_camera: HashMap<u128, u64>,
    telemetry: Option<crate::telemetry::TelemetryHandle>,
    /// Sleeps on the frames event, spinning around predicted arrivals.
    waiter: Waiter,
    /// What waiting frames released before newer ones were received knew (their
    /// `max_sequence_step` and `new_camera`), per camera: the camera's next valid frame taken
    /// inherits it, as it would have by replacing that frame in the slot. Another camera's
    /// frames never do (each camera has its own warm state).
    carried: HashMap<u128, (u64, bool)>,
    /// The process's mapping table: the bound every frame is checked against.
    mappings: Mappings,
    /// The stream's calibration (raw frames need one; it may fix the frame size).
    calibration: Option<Arc<StreamCalibration>>,
}

impl Receiver {
    fn run(mut self, listener: Listener<Ipc>) {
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
struct TakenGap {
    /// [`DisparityHeader::taken_sequence_delta`]: the sequence minus the
    /// highest sequence taken before from the camera, 0 for its first frame
    /// or one not above it, saturated at `u32::MAX`.
    taken_sequence_delta: u32,
    /// Sequence numbers skipped between the two (not saturated): frames
    /// overwritten in the queue if the camera numbers consecutively.
    overwritten_frames: u64,
}

/// Records that a frame with `sequence` was taken from `camera` (valid or
/// not: a taken frame is answered, so it is never a gap) and returns what
/// lies between it and the camera's highest frame taken before.
fn note_taken(highest_by_camera: &mut HashMap<u128, u64>, camera: u128, sequence: u64) -> TakenGap {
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

struct Worker {
    config: StreamConfig,
    engine: Engine,
    outputs: Arc<Mutex<Outputs>>,
    counters: Arc<Counters>,
    slot: Arc<Slot>,
    /// The warm-start policy's memory of each camera (at most `--max-cameras` plus the ones
    /// it evicts least recently used).
    cameras: HashMap<u128, CameraWarm>,
    /// Use order of `cameras`, most recent last.
    camera_order: Vec<u128>,
    /// The camera whose state the engine holds.
    engine_camera: Option<u128>,
    /// Cameras remembered at most.
    max_cameras: usize,
    /// A keyframe's warm result and the state after it (reused between keyframes).
    keyframe_warm: Vec<f32>,
    keyframe_state: WarmState,
    /// The outputs of a calibrated stream besides disparity.
    calibrated: Option<CalibratedOutputs>,
    /// The confidence output (every stream).
    confidence: ConfidenceOutput,
}

/// The left and right images of a taken frame, as the frame lays them out.
fn frame_images(taken: &Taken) -> Result<(ImageRef<'_>, ImageRef<'_>), String> {
    let geometry = taken.geometry;
    let payload = taken.sample.payload();
    let (left_bytes, right_bytes) = payload.split_at(geometry.right_offset_bytes);
    let format = match geometry.pixel_format {
        PixelFormat::Rgb8 => scv_kernels::PixelFormat::Rgb8,
        PixelFormat::Bgr8 => scv_kernels::PixelFormat::Bgr8,
        PixelFormat::Gray8 => scv_kernels::PixelFormat::Gray8,
    };
    let image = |bytes| {
        ImageRef::new(
            bytes,
            geometry.width as usize,
            geometry.height as usize,
            geometry.row_stride_bytes as usize,
            format,
        )
        .map_err(|e| format!("the engine rejects the image: {e}"))
    };
    Ok((image(left_bytes)?, image(right_bytes)?))
}

/// Outcome of the engine on one frame.
struct Computed {
    start: StartKind,
    reset: ResetReason,
    /// Iterations of the published result (a keyframe's or a recomputed divergence's cold run).
    iterations: usize,
    final_residual: f32,
    compute_nanos: u64,
    /// The camera's current match verdict and its message.
    warning: Option<(MatchWarning, String)>,
}

impl Worker {
    fn run(mut self) {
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
                .map_err(|e| e.to_string()),
            Err(_) => Err("output lock poisoned".to_owned()),
        };
        let mut sample = match loaned {
            Ok(sample) => sample,
            Err(err) => {
                self.fail(taken, &format!("cannot loan the disparity sample: {err}"));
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
            Err(message) => {
                drop(sample);
                self.camera(taken.camera).failed();
                if self.engine_camera == Some(taken.camera) {
                    self.engine_camera = None;
                }
                self.fail(taken, &message);
                return;
            }
        };

        let (computed, prepared) = computed;
        let mut header = taken.base_answer();
        header.status = AnswerStatus::Ok as u32;
        if let Some((warning, message)) = &computed.warning {
            header.error_code = warning.code();
            header.set_message(message);
        }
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
    ) -> Result<(Computed, crate::outputs::Prepared), String> {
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
            let prepared = calibrated
                .prepare(&self.engine, &taken.header, &geometry, &left, &right)
                .map_err(|e| e.to_string())?;
            let computed = if prepared.rectified {
                let (w, h) = (geometry.width as usize, geometry.height as usize);
                let format = left.format();
                let stride = w * format.bytes_per_pixel();
                let image = |bytes| {
                    ImageRef::new(bytes, w, h, stride, format)
                        .map_err(|e| format!("the engine rejects the rectified image: {e}"))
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
    ) -> Result<Computed, String> {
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
                .map_err(|e| format!("engine failed: {e}"))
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
                    Ok::<_, String>(match (warm_support, cold_support) {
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

    fn fail(&self, taken: Taken, message: &str) {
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
        answer.set_message(message);
        if let Ok(outputs) = self.outputs.lock() {
            outputs.answer(answer);
        }
    }
}

#[cfg(test)]
mod tests {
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
