//! iceoryx2 plumbing shared by the daemon and every client: domains, the
//! services of a stream with their QoS, and the camera / subscriber ports.
//!
//! Everything is generic over the iceoryx2 service variant `S`, so the same
//! code runs over `ipc::Service` (processes), `ipc_threadsafe::Service` (the
//! daemon, whose ports cross threads) or `local::Service` (tests in one
//! process). The daemon *creates* the services (it owns the QoS); clients
//! only *open* them, waiting for the daemon when asked to.

use std::cell::Cell;
use std::fmt::Debug;
use std::time::{Duration, Instant};

use iceoryx2::node::Node;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::service::port_factory::event::PortFactory as EventService;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubService;

use crate::clock::monotonic_nanos;
use crate::protocol::{
    DisparityHeader, EVENT_FRAME_READY, EVENT_ID_MAX, FrameHeader, ImageOutput, PROTOCOL_VERSION,
    PixelFormat, StreamName, StreamStatus,
};
use crate::shm::bytes_sample;
use crate::wait::{SpinPolicy, SpinStats, Waiter, Wake, port_fd};

/// Domain used when none is given (`--domain`, `$SCV_DOMAIN`).
pub const DEFAULT_DOMAIN: &str = "scv";

/// How long a client sleeps between attempts to open a stream's services.
const OPEN_RETRY_PERIOD: Duration = Duration::from_millis(20);

/// Failures of the iceoryx2 plumbing. iceoryx2's own error is kept as text
/// in `details` (its error types are not `'static + Send` across variants).
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The domain name cannot be used as an iceoryx2 prefix.
    #[error("domain {domain:?} is invalid: use letters, digits, '_' and '-' only")]
    InvalidDomain {
        /// The rejected domain.
        domain: String,
    },
    /// The domain's management segment belongs to another user (or is not a plain file):
    /// using it would let that user break the domain.
    #[error(
        "domain {domain:?} belongs to another user: its management file {path} is owned by uid {owner_uid} (mode {mode:04o}); the processes of a domain must run as one user (run as uid {owner_uid} or use another --domain; a stray file is removed by its owner or root)"
    )]
    ForeignDomainFile {
        /// The domain.
        domain: String,
        /// The file.
        path: std::path::PathBuf,
        /// Its owner.
        owner_uid: u32,
        /// Its permission bits.
        mode: u32,
    },
    /// The domain's management segment could not be made owner-only.
    #[error("domain {domain:?}: cannot make {path} owner-only: {source}")]
    DomainPermissions {
        /// The domain.
        domain: String,
        /// The file.
        path: std::path::PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// An iceoryx2 node could not be created.
    #[error("cannot create the iceoryx2 node in domain {domain:?}: {details}")]
    Node {
        /// The domain.
        domain: String,
        /// iceoryx2's error.
        details: String,
    },
    /// A service name was rejected.
    #[error("service name {service:?} is invalid: {details}")]
    ServiceName {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// A service does not exist yet (no daemon serves the stream).
    #[error(
        "service {service:?} does not exist: is `scvd serve` running for this stream and domain?"
    )]
    NotServed {
        /// The service name.
        service: String,
    },
    /// A service could not be created or opened.
    #[error("cannot open service {service:?}: {details}")]
    Service {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// A port (publisher, subscriber, notifier, listener) could not be created.
    #[error("cannot create a {port} on {service:?}: {details}")]
    Port {
        /// The port kind.
        port: &'static str,
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// Loaning a sample failed.
    #[error("cannot loan a sample of {elements} elements on {service:?}: {details}")]
    Loan {
        /// The service name.
        service: String,
        /// Elements asked for.
        elements: usize,
        /// iceoryx2's error.
        details: String,
    },
    /// Sending a sample failed.
    #[error("cannot send on {service:?}: {details}")]
    Send {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// Receiving a sample failed.
    #[error("cannot receive on {service:?}: {details}")]
    Receive {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// Notifying or waiting on an event failed.
    #[error("event on {service:?} failed: {details}")]
    Event {
        /// The service name.
        service: String,
        /// iceoryx2's error.
        details: String,
    },
    /// A frame's geometry does not fit the protocol.
    #[error(
        "frame {width}x{height} with stride {row_stride_bytes} bytes cannot hold {format} pixels"
    )]
    BadFrameSpec {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Stride.
        row_stride_bytes: u32,
        /// Format name.
        format: &'static str,
    },
}

/// The iceoryx2 configuration of a domain: a fixed prefix (`<domain>_`) so
/// that unrelated users, tests and versions never meet, and no dependence on
/// a stray `config/iceoryx2.toml` in the working directory.
pub fn domain_config(domain: &str) -> Result<Config, IpcError> {
    let valid = !domain.is_empty()
        && domain.len() <= 40
        && domain
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-');
    if !valid {
        return Err(IpcError::InvalidDomain {
            domain: domain.to_owned(),
        });
    }
    let mut config = Config::default();
    config.global.prefix =
        FileName::new(format!("{domain}_").as_bytes()).map_err(|_| IpcError::InvalidDomain {
            domain: domain.to_owned(),
        })?;
    Ok(config)
}

/// A service file still being written after this long was abandoned by its creator (creating
/// one takes milliseconds): [`create_node`] removes such files of the domain
/// ([`crate::domain::remove_abandoned_service_configs`]).
pub const ABANDONED_CREATION_AGE: Duration = Duration::from_secs(1);

/// Creates a node in `domain`, after removing the service files a process killed in the middle
/// of creating them left. iceoryx2's signal handling is disabled: the caller decides what
/// SIGINT/SIGTERM do.
pub fn create_node<S: Service>(domain: &str, node_name: &str) -> Result<Node<S>, IpcError> {
    let config = domain_config(domain)?;
    let name = NodeName::new(node_name).map_err(|e| IpcError::Node {
        domain: domain.to_owned(),
        details: format!("node name {node_name:?}: {e:?}"),
    })?;
    crate::domain::secure(domain)?;
    // A process killed while it created a service left files every opener would wait on
    // (iceoryx2 waits for a half-written dynamic configuration without a deadline).
    crate::domain::remove_abandoned_service_configs(domain, ABANDONED_CREATION_AGE);
    let node = NodeBuilder::new()
        .name(&name)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| IpcError::Node {
            domain: domain.to_owned(),
            details: match crate::domain::diagnose(domain) {
                Some(cause) => format!("{cause} (iceoryx2: {e:?})"),
                None => format!("{e:?}"),
            },
        })?;
    // iceoryx2 creates the management file world-writable: make it owner-only at once.
    crate::domain::secure(domain)?;
    Ok(node)
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| IpcError::ServiceName {
        service: name.to_owned(),
        details: format!("{e:?}"),
    })
}

/// Quality of service of a stream's services, chosen by the daemon. The
/// shared-memory footprint follows from it ([`StreamQos::footprint_bytes`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamQos {
    /// Frames a camera may queue for the daemon (subscriber buffer). The
    /// daemon drains the queue continuously and answers every frame it
    /// replaces with `dropped`, so 2 is enough. Frames overwritten in the
    /// queue before the daemon takes them (it could not run) are named by
    /// the next answer's `taken_sequence_delta`.
    pub frame_queue: usize,
    /// Cameras (publishers) per stream.
    pub max_cameras: usize,
    /// Disparity subscribers per stream.
    pub max_subscribers: usize,
    /// Answers a watcher may queue on `answers` before the oldest is overwritten.
    pub answer_queue: usize,
}

impl Default for StreamQos {
    fn default() -> Self {
        Self {
            frame_queue: 2,
            max_cameras: 2,
            max_subscribers: 4,
            answer_queue: 64,
        }
    }
}

/// Frames the daemon holds at once: one being computed, one waiting.
pub const FRAME_BORROWS: usize = 2;
/// Disparity samples a subscriber may hold at once.
pub const DISPARITY_BORROWS: usize = 1;
/// Frames daemons subscribe with (one daemon per stream).
const FRAME_SUBSCRIBERS: usize = 1;
/// Disparity / answers / status publishers (one daemon, plus one left by a
/// killed daemon until its node is cleaned up).
const DAEMON_PUBLISHERS: usize = 2;
/// Subscribers of `answers` and `status` (watchers, `scv status`).
const WATCHERS: usize = 8;
/// Nodes per service.
const MAX_NODES: usize = 32;

impl StreamQos {
    /// Samples each camera's frames segment holds (iceoryx2 preallocates
    /// subscribers x (queue + borrows) + history + loans).
    pub fn frame_samples_per_camera(&self) -> usize {
        FRAME_SUBSCRIBERS * (self.frame_queue + FRAME_BORROWS) + 1
    }

    /// Samples the daemon's disparity segment holds.
    pub fn disparity_samples(&self) -> usize {
        self.max_subscribers * (1 + DISPARITY_BORROWS) + 1
    }

    /// Shared memory of one stream for `width x height` frames of `format`
    /// with `cameras` live cameras, in bytes (payloads only; headers and
    /// management add a few KiB).
    pub fn footprint_bytes(
        &self,
        width: u32,
        height: u32,
        format: PixelFormat,
        cameras: usize,
    ) -> u64 {
        let pixels = u64::from(width) * u64::from(height);
        let pair = 2 * pixels * format.bytes_per_pixel() as u64;
        let disparity = 4 * pixels;
        cameras as u64 * self.frame_samples_per_camera() as u64 * pair
            + self.disparity_samples() as u64 * disparity
    }
}

/// How a port opens a service: the daemon creates it with its QoS, clients
/// open what the daemon created.
#[derive(Debug, Clone, Copy)]
pub enum Open<'a> {
    /// Create the service if missing (or open it with these QoS requirements).
    CreateWith(&'a StreamQos),
    /// Open an existing service; fail with [`IpcError::NotServed`] if missing.
    Existing,
}

/// Opens (clients) or creates (daemon) a publish-subscribe service; a macro
/// because iceoryx2 implements `open`/`create` separately for sized and
/// slice payloads.
macro_rules! open_pubsub {
    ($node:expr, $name:expr, $mode:expr, $payload:ty, $header:ty, |$b:ident| $qos:expr) => {{
        let name: String = $name;
        let service = service_name(&name)?;
        let $b = $node
            .service_builder(&service)
            .publish_subscribe::<$payload>()
            .user_header::<$header>();
        match $mode {
            Open::CreateWith(_) => $qos.open_or_create().map_err(|e| IpcError::Service {
                service: name.clone(),
                details: format!("{e:?}"),
            }),
            Open::Existing => $b.open().map_err(|e| match e {
                iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError::DoesNotExist => {
                    IpcError::NotServed { service: name.clone() }
                }
                other => IpcError::Service {
                    service: name.clone(),
                    details: format!("{other:?}"),
                },
            }),
        }
    }};
}

fn open_event<S: Service>(
    node: &Node<S>,
    name: &str,
    mode: Open<'_>,
    max_notifiers: usize,
    max_listeners: usize,
) -> Result<EventService<S>, IpcError> {
    let service = service_name(name)?;
    let builder = node.service_builder(&service).event();
    match mode {
        Open::CreateWith(_) => builder
            .max_notifiers(max_notifiers)
            .max_listeners(max_listeners)
            .max_nodes(MAX_NODES)
            .event_id_max_value(EVENT_ID_MAX)
            .open_or_create()
            .map_err(|e| IpcError::Service {
                service: name.to_owned(),
                details: format!("{e:?}"),
            }),
        Open::Existing => builder.open().map_err(|e| match e {
            iceoryx2::service::builder::event::EventOpenError::DoesNotExist => {
                IpcError::NotServed {
                    service: name.to_owned(),
                }
            }
            other => IpcError::Service {
                service: name.to_owned(),
                details: format!("{other:?}"),
            },
        }),
    }
}

/// `scv/<stream>/frames` (publish-subscribe `[u8]` + [`FrameHeader`]).
///
/// Frame and disparity payloads keep their element's own alignment (1 for `u8`, 4 for `f32`):
/// iceoryx2 0.10 pads every element of a slice to the payload alignment, so asking for 64 would
/// make each segment 64 (or 16) times the size of its pixels. A client must not ask for more
/// than the element's own alignment, or the open fails with `IncompatibleTypes`.
pub fn frames_service<S: Service>(
    node: &Node<S>,
    stream: &StreamName,
    mode: Open<'_>,
) -> Result<PubSubService<S, [u8], FrameHeader>, IpcError> {
    let q = match mode {
        Open::CreateWith(q) => *q,
        Open::Existing => StreamQos::default(),
    };
    open_pubsub!(
        node,
        stream.frames_service(),
        mode,
        [u8],
        FrameHeader,
        |b| {
            b.max_publishers(q.max_cameras)
                .max_subscribers(FRAME_SUBSCRIBERS)
                .max_nodes(MAX_NODES)
                .subscriber_max_buffer_size(q.frame_queue)
                .subscriber_max_borrowed_samples(FRAME_BORROWS)
                .history_size(0)
                .enable_safe_overflow(true)
        }
    )
}

/// `scv/<stream>/frames` (event: cameras wake the daemon).
pub fn frames_event<S: Service>(
    node: &Node<S>,
    stream: &StreamName,
    mode: Open<'_>,
) -> Result<EventService<S>, IpcError> {
    let cameras = match mode {
        Open::CreateWith(q) => q.max_cameras,
        Open::Existing => 0,
    };
    // The daemon holds one extra notifier to wake its own receiver at shutdown.
    open_event(node, &stream.frames_service(), mode, cameras + 2, 2)
}

/// `scv/<stream>/disparity` (publish-subscribe `[f32]` + [`DisparityHeader`]).
pub fn disparity_service<S: Service>(
    node: &Node<S>,
    stream: &StreamName,
    mode: Open<'_>,
) -> Result<PubSubService<S, [f32], DisparityHeader>, IpcError> {
    let q = match mode {
        Open::CreateWith(q) => *q,
        Open::Existing => StreamQos::default(),
    };
    open_pubsub!(
        node,
        stream.disparity_service(),
        mode,
        [f32],
        DisparityHeader,
        |b| {
            b.max_publishers(DAEMON_PUBLISHERS)
                .max_subscribers(q.max_subscribers)
                .max_nodes(MAX_NODES)
                .subscriber_max_buffer_size(1)
                .subscriber_max_borrowed_samples(DISPARITY_BORROWS)
                .history_size(0)
                .enable_safe_overflow(true)
        }
    )
}

/// `scv/<stream>/<output>` (publish-subscribe `[T]` with a [`DisparityHeader`]): one of a
/// calibrated stream's image outputs, with the disparity service's QoS. `T` is the output's
/// element: `f32` for depth and points, `u16` for depth_mm, `u8` for rectified_left.
pub fn output_service<S: Service, T: ZeroCopySend + std::fmt::Debug + 'static>(
    node: &Node<S>,
    stream: &StreamName,
    output: ImageOutput,
    mode: Open<'_>,
) -> Result<PubSubService<S, [T], DisparityHeader>, IpcError> {
    let q = match mode {
        Open::CreateWith(q) => *q,
        Open::Existing => StreamQos::default(),
    };
    open_pubsub!(
        node,
        stream.output_service(output),
        mode,
        [T],
        DisparityHeader,
        |b| {
            b.max_publishers(DAEMON_PUBLISHERS)
                .max_subscribers(q.max_subscribers)
                .max_nodes(MAX_NODES)
                .subscriber_max_buffer_size(1)
                .subscriber_max_borrowed_samples(DISPARITY_BORROWS)
                .history_size(0)
                .enable_safe_overflow(true)
        }
    )
}

/// `scv/<stream>/disparity` (event: the daemon wakes subscribers after each answer).
pub fn disparity_event<S: Service>(
    node: &Node<S>,
    stream: &StreamName,
    mode: Open<'_>,
) -> Result<EventService<S>, IpcError> {
    let listeners = match mode {
        Open::CreateWith(q) => q.max_subscribers + WATCHERS,
        Open::Existing => 0,
    };
    open_event(
        node,
        &stream.disparity_service(),
        mode,
        DAEMON_PUBLISHERS,
        listeners,
    )
}

/// `scv/<stream>/answers` (publish-subscribe [`DisparityHeader`]: one per frame taken).
pub fn answers_service<S: Service>(
    node: &Node<S>,
    stream: &StreamName,
    mode: Open<'_>,
) -> Result<PubSubService<S, DisparityHeader, ()>, IpcError> {
    let q = match mode {
        Open::CreateWith(q) => *q,
        Open::Existing => StreamQos::default(),
    };
    open_pubsub!(
        node,
        stream.answers_service(),
        mode,
        DisparityHeader,
        (),
        |b| {
            b.max_publishers(DAEMON_PUBLISHERS)
                .max_subscribers(WATCHERS)
                .max_nodes(MAX_NODES)
                .subscriber_max_buffer_size(q.answer_queue)
                .subscriber_max_borrowed_samples(2)
                .history_size(0)
                .enable_safe_overflow(true)
        }
    )
}

/// `scv/<stream>/status` (publish-subscribe [`StreamStatus`], history 1).
pub fn status_service<S: Service>(
    node: &Node<S>,
    stream: &StreamName,
    mode: Open<'_>,
) -> Result<PubSubService<S, StreamStatus, ()>, IpcError> {
    open_pubsub!(node, stream.status_service(), mode, StreamStatus, (), |b| {
        b.max_publishers(DAEMON_PUBLISHERS)
            .max_subscribers(WATCHERS)
            .max_nodes(MAX_NODES)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            .history_size(1)
            .enable_safe_overflow(true)
    })
}

/// Calls `open` until it stops failing with [`IpcError::NotServed`] or
/// `timeout` passes (`None`: try once).
pub fn wait_until_served<T>(
    timeout: Option<Duration>,
    mut open: impl FnMut() -> Result<T, IpcError>,
) -> Result<T, IpcError> {
    let start = Instant::now();
    loop {
        match open() {
            Err(IpcError::NotServed { service })
                if timeout.is_some_and(|t| start.elapsed() < t) =>
            {
                let _ = service;
                std::thread::sleep(OPEN_RETRY_PERIOD);
            }
            other => return other,
        }
    }
}

/// The size and format of the frames a camera sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSpec {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixel format of both images.
    pub pixel_format: PixelFormat,
    /// Bytes per row (`width * bytes_per_pixel` for packed rows).
    pub row_stride_bytes: u32,
}

impl FrameSpec {
    /// Packed rows (`row_stride_bytes = width * bytes_per_pixel`).
    pub fn packed(width: u32, height: u32, pixel_format: PixelFormat) -> Self {
        let row_stride_bytes = width.saturating_mul(pixel_format.bytes_per_pixel() as u32);
        Self {
            width,
            height,
            pixel_format,
            row_stride_bytes,
        }
    }

    /// Bytes of one image.
    pub fn image_bytes(&self) -> usize {
        self.height as usize * self.row_stride_bytes as usize
    }

    /// Bytes of the payload (both images).
    pub fn pair_bytes(&self) -> usize {
        2 * self.image_bytes()
    }
}

/// A camera: publishes stereo pairs on a stream and wakes the daemon.
///
/// Answers come on a [`StreamSubscriber`] opened `with_answers`. A camera
/// that accounts for every frame keeps the [`Sent`] of each frame until
/// one of two things happens: the answer it [`Sent::is_answered_by`]
/// arrives, or an answer to a later frame of its own lists it in
/// [`Sent::overwritten_sequences`] (overwritten in the frames queue, never
/// taken, no answer of its own).
///
/// ```no_run
/// use iceoryx2::prelude::ipc;
/// use scv_client::ipc::{Camera, FrameSpec, create_node};
/// use scv_client::protocol::{PixelFormat, StreamName};
/// let node = create_node::<ipc::Service>("scv", "my-camera")?;
/// let stream = StreamName::new("cam0")?;
/// let spec = FrameSpec::packed(640, 480, PixelFormat::Rgb8);
/// let mut camera = Camera::connect(&node, &stream, spec.pair_bytes(), None)?;
/// let mut frame = camera.loan(&spec)?;
/// let (left, right) = frame.images_mut();
/// left.fill(128); // the driver writes pixels here, straight into shared memory
/// right.fill(128);
/// let sent = camera.send(frame, scv_client::clock::monotonic_nanos())?;
/// # let _ = sent; Ok::<_, Box<dyn std::error::Error>>(())
/// ```
///
/// A sent frame lives in this camera's shared memory until the daemon takes it: dropping the
/// camera before the daemon has connected to it (right after its first `send`) loses the
/// frame. Wait for its answer ([`StreamSubscriber`] with answers, [`Sent::is_answered_by`])
/// before dropping a camera whose last frames matter (docs/protocol.md, "Cameras that exit").
pub struct Camera<S: Service> {
    stream: StreamName,
    service_name: String,
    publisher: Publisher<S, [u8], FrameHeader>,
    notifier: Notifier<S>,
    next_sequence: u64,
    /// When dead nodes of the frames service were last looked for.
    last_dead_node_check: Instant,
    _frames: PubSubService<S, [u8], FrameHeader>,
    _event: EventService<S>,
}

/// How often [`Camera::send`] looks for dead nodes on the frames service: the port a killed
/// daemon left is removed within this time, so `send` reports 0 receivers for it.
pub const DEAD_NODE_CHECK_PERIOD: Duration = Duration::from_millis(50);

impl<S: Service> Debug for Camera<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Camera")
            .field("stream", &self.stream)
            .field("next_sequence", &self.next_sequence)
            .finish_non_exhaustive()
    }
}

/// What [`Camera::send`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sent {
    /// The frame's sequence number.
    pub sequence: u64,
    /// Subscribers (daemons) the sample reached; 0 while no daemon runs, and at the latest
    /// [`DEAD_NODE_CHECK_PERIOD`] after a daemon was killed.
    pub receivers: usize,
    /// When it was sent (`CLOCK_MONOTONIC` ns).
    pub send_time_nanos: u64,
}

impl Sent {
    /// Whether `answer` answers this frame: same sequence and the same send
    /// time echoed in `frame_send_time_nanos`. The answers service carries
    /// the answers of every camera of the stream; this tells a camera's own
    /// apart (two cameras would have to send the same sequence in the same
    /// nanosecond to be confused).
    pub fn is_answered_by(&self, answer: &DisparityHeader) -> bool {
        answer.sequence == self.sequence && answer.frame_send_time_nanos == self.send_time_nanos
    }

    /// The sequences of this camera's frames that `answer` reports as
    /// overwritten in the frames queue (never taken by the daemon, so never
    /// answered): [`DisparityHeader::overwritten_sequences`] when `answer`
    /// answers this frame ([`Sent::is_answered_by`]), else an empty range
    /// (another camera's gap says nothing about this camera's frames).
    /// Frames of this camera in the range that it did send each account for
    /// one overwritten frame; sequences it skipped are not frames.
    pub fn overwritten_sequences(&self, answer: &DisparityHeader) -> std::ops::Range<u64> {
        if self.is_answered_by(answer) {
            answer.overwritten_sequences()
        } else {
            self.sequence..self.sequence
        }
    }
}

/// A loaned frame: pixels are written straight into shared memory.
pub struct Frame<S: Service> {
    sample: SampleMut<S, [u8], FrameHeader>,
}

impl<S: Service> Debug for Frame<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Frame")
            .field("header", self.sample.user_header())
            .finish_non_exhaustive()
    }
}

impl<S: Service> Frame<S> {
    /// The header (filled by [`Camera::loan`]; free to edit for raw frames).
    pub fn header(&self) -> &FrameHeader {
        self.sample.user_header()
    }

    /// The header, mutable.
    pub fn header_mut(&mut self) -> &mut FrameHeader {
        self.sample.user_header_mut()
    }

    /// The whole payload (left image, then right image).
    pub fn payload_mut(&mut self) -> &mut [u8] {
        self.sample.payload_mut()
    }

    /// The whole payload, read-only.
    pub fn payload(&self) -> &[u8] {
        self.sample.payload()
    }

    /// The left and right images (split at `right_offset_bytes`).
    pub fn images_mut(&mut self) -> (&mut [u8], &mut [u8]) {
        let split = usize::try_from(self.sample.user_header().right_offset_bytes)
            .unwrap_or(usize::MAX)
            .min(self.sample.payload().len());
        self.sample.payload_mut().split_at_mut(split)
    }
}

impl<S: Service> Camera<S> {
    /// Opens the stream's frames services (created by the daemon) and
    /// creates a publisher for pairs of up to `initial_pair_bytes` bytes
    /// (larger frames grow the segment). `wait_for_daemon`: keep retrying
    /// that long while the stream is not served.
    pub fn connect(
        node: &Node<S>,
        stream: &StreamName,
        initial_pair_bytes: usize,
        wait_for_daemon: Option<Duration>,
    ) -> Result<Self, IpcError> {
        let frames = wait_until_served(wait_for_daemon, || {
            frames_service(node, stream, Open::Existing)
        })?;
        let event = wait_until_served(wait_for_daemon, || {
            frames_event(node, stream, Open::Existing)
        })?;
        let service_name = stream.frames_service();
        let publisher = frames
            .publisher_builder()
            .initial_max_slice_len(initial_pair_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| IpcError::Port {
                port: "publisher",
                service: service_name.clone(),
                details: format!("{e:?}"),
            })?;
        let notifier = event
            .notifier_builder()
            .default_event_id(EventId::new(EVENT_FRAME_READY))
            .create()
            .map_err(|e| IpcError::Port {
                port: "notifier",
                service: service_name.clone(),
                details: format!("{e:?}"),
            })?;
        Ok(Self {
            stream: stream.clone(),
            service_name,
            publisher,
            notifier,
            next_sequence: 0,
            last_dead_node_check: Instant::now(),
            _frames: frames,
            _event: event,
        })
    }

    /// The stream.
    pub fn stream(&self) -> &StreamName {
        &self.stream
    }

    /// Waits until at least one daemon subscribes to the stream's frames, or
    /// `timeout` passes; returns whether one did. The daemon creates a stream's
    /// services before it subscribes, so a camera that sends right after
    /// connecting calls this first to avoid sending to nobody.
    pub fn wait_for_daemon(&self, timeout: Duration) -> bool {
        use iceoryx2::service::port_factory::PortFactory as _;
        let start = Instant::now();
        loop {
            if self._frames.dynamic_config().number_of_subscribers() > 0 {
                return true;
            }
            if start.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(OPEN_RETRY_PERIOD);
        }
    }

    /// Sequence number the next [`Camera::loan`] assigns.
    pub fn next_sequence(&self) -> u64 {
        self.next_sequence
    }

    /// Sets the sequence number of the next frame.
    pub fn set_next_sequence(&mut self, sequence: u64) {
        self.next_sequence = sequence;
    }

    /// Loans a frame of `spec`, header filled in (sequence = the next one).
    pub fn loan(&mut self, spec: &FrameSpec) -> Result<Frame<S>, IpcError> {
        if spec.width == 0
            || spec.height == 0
            || (spec.row_stride_bytes as usize)
                < spec.width as usize * spec.pixel_format.bytes_per_pixel()
        {
            return Err(IpcError::BadFrameSpec {
                width: spec.width,
                height: spec.height,
                row_stride_bytes: spec.row_stride_bytes,
                format: spec.pixel_format.name(),
            });
        }
        let mut frame = self.loan_raw(spec.pair_bytes())?;
        let stream = self.stream.to_field();
        let header = frame.header_mut();
        header.pixel_format = spec.pixel_format.to_wire();
        header.width = spec.width;
        header.height = spec.height;
        header.row_stride_bytes = spec.row_stride_bytes;
        header.right_offset_bytes = spec.image_bytes() as u64;
        header.stream = stream;
        Ok(frame)
    }

    /// Loans `payload_bytes` bytes with a default header (version set,
    /// everything else zero except the sequence): for callers that fill the
    /// header themselves.
    pub fn loan_raw(&mut self, payload_bytes: usize) -> Result<Frame<S>, IpcError> {
        let sample = self
            .publisher
            .loan_slice_uninit(payload_bytes)
            .map_err(|e| IpcError::Loan {
                service: self.service_name.clone(),
                elements: payload_bytes,
                details: format!("{e:?}"),
            })?;
        let mut sample = bytes_sample(sample);
        let header = sample.user_header_mut();
        *header = FrameHeader {
            protocol_version: PROTOCOL_VERSION,
            sequence: self.next_sequence,
            ..FrameHeader::default()
        };
        Ok(Frame { sample })
    }

    /// Stamps the capture and send times, sends the frame and wakes the daemon.
    pub fn send(&mut self, mut frame: Frame<S>, capture_time_nanos: u64) -> Result<Sent, IpcError> {
        let send_time_nanos = monotonic_nanos();
        let header = frame.header_mut();
        header.capture_time_nanos = capture_time_nanos;
        header.send_time_nanos = send_time_nanos;
        let sequence = header.sequence;
        if self.last_dead_node_check.elapsed() >= DEAD_NODE_CHECK_PERIOD {
            // A SIGKILLed daemon's subscriber port stays until someone removes it; until then
            // `send` would count it as a receiver of frames nobody will answer.
            use iceoryx2::service::port_factory::PortFactory as _;
            self._frames.try_cleanup_dead_nodes();
            self.last_dead_node_check = Instant::now();
        }
        let receivers = frame.sample.send().map_err(|e| IpcError::Send {
            service: self.service_name.clone(),
            details: format!("{e:?}"),
        })?;
        self.notifier.notify().map_err(|e| IpcError::Event {
            service: self.service_name.clone(),
            details: format!("{e:?}"),
        })?;
        self.next_sequence = sequence.wrapping_add(1);
        Ok(Sent {
            sequence,
            receivers,
            send_time_nanos,
        })
    }
}

/// A subscriber of a stream's output: disparity samples (newest wins) and,
/// optionally, every answer header (`answers`).
pub struct StreamSubscriber<S: Service> {
    stream: StreamName,
    disparity: Subscriber<S, [f32], DisparityHeader>,
    answers: Option<Subscriber<S, DisparityHeader, ()>>,
    listener: Listener<S>,
    /// Arrival prediction and spin policy of [`StreamSubscriber::wait_spinning`].
    waiter: Cell<Waiter>,
    _disparity_service: PubSubService<S, [f32], DisparityHeader>,
    _answers_service: Option<PubSubService<S, DisparityHeader, ()>>,
    _event: EventService<S>,
}

impl<S: Service> Debug for StreamSubscriber<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamSubscriber")
            .field("stream", &self.stream)
            .field("answers", &self.answers.is_some())
            .finish_non_exhaustive()
    }
}

/// A received disparity map, read in place from shared memory.
pub type DisparitySample<S> = Sample<S, [f32], DisparityHeader>;

impl<S: Service> StreamSubscriber<S> {
    /// Opens the stream's output services. `with_answers`: also receive every
    /// answer header (ok, error, dropped). `wait_for_daemon`: keep retrying
    /// that long while the stream is not served.
    pub fn connect(
        node: &Node<S>,
        stream: &StreamName,
        with_answers: bool,
        wait_for_daemon: Option<Duration>,
    ) -> Result<Self, IpcError> {
        let disparity_service = wait_until_served(wait_for_daemon, || {
            disparity_service(node, stream, Open::Existing)
        })?;
        let event = wait_until_served(wait_for_daemon, || {
            disparity_event(node, stream, Open::Existing)
        })?;
        let answers_service = if with_answers {
            Some(wait_until_served(wait_for_daemon, || {
                answers_service(node, stream, Open::Existing)
            })?)
        } else {
            None
        };
        let port_error = |port: &'static str, service: String| {
            move |e: &dyn Debug| IpcError::Port {
                port,
                service,
                details: format!("{e:?}"),
            }
        };
        let disparity = disparity_service
            .subscriber_builder()
            .create()
            .map_err(|e| port_error("subscriber", stream.disparity_service())(&e))?;
        let answers = match &answers_service {
            Some(service) => Some(
                service
                    .subscriber_builder()
                    .create()
                    .map_err(|e| port_error("subscriber", stream.answers_service())(&e))?,
            ),
            None => None,
        };
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| port_error("listener", stream.disparity_service())(&e))?;
        Ok(Self {
            stream: stream.clone(),
            disparity,
            answers,
            listener,
            waiter: Cell::new(Waiter::new(SpinPolicy::OFF)),
            _disparity_service: disparity_service,
            _answers_service: answers_service,
            _event: event,
        })
    }

    /// The stream.
    pub fn stream(&self) -> &StreamName {
        &self.stream
    }

    /// Sleeps until the daemon publishes an answer or `timeout` passes;
    /// returns whether it was woken.
    pub fn wait(&self, timeout: Duration) -> Result<bool, IpcError> {
        let mut woken = false;
        self.listener
            .timed_wait(|_| woken = true, timeout)
            .map_err(|e| IpcError::Event {
                service: self.stream.disparity_service(),
                details: format!("{e:?}"),
            })?;
        Ok(woken)
    }

    /// The newest disparity sample, if one arrived.
    pub fn receive_disparity(&self) -> Result<Option<DisparitySample<S>>, IpcError> {
        let sample = self.disparity.receive().map_err(|e| IpcError::Receive {
            service: self.stream.disparity_service(),
            details: format!("{e:?}"),
        })?;
        if let Some(sample) = &sample {
            let now = monotonic_nanos();
            let published = sample.user_header().publish_time_nanos;
            let mut waiter = self.waiter.get();
            waiter.observe(if published > 0 && published <= now {
                published
            } else {
                now
            });
            self.waiter.set(waiter);
        }
        Ok(sample)
    }

    /// Lets [`StreamSubscriber::wait_spinning`] spin up to `policy` around
    /// each predicted publication of a steady stream.
    pub fn set_spin_policy(&mut self, policy: SpinPolicy) {
        let mut waiter = self.waiter.get();
        waiter.set_policy(policy);
        self.waiter.set(waiter);
    }

    /// Counters of the spinning of [`StreamSubscriber::wait_spinning`].
    pub fn spin_stats(&self) -> SpinStats {
        self.waiter.get().stats()
    }

    /// The next answer header, if one arrived (requires `with_answers`).
    pub fn receive_answer(&self) -> Result<Option<DisparityHeader>, IpcError> {
        let Some(answers) = &self.answers else {
            return Ok(None);
        };
        let sample = answers.receive().map_err(|e| IpcError::Receive {
            service: self.stream.answers_service(),
            details: format!("{e:?}"),
        })?;
        Ok(sample.map(|s| *s.payload()))
    }
}

impl<S: Service> StreamSubscriber<S>
where
    Listener<S>: FileDescriptorBased,
{
    /// Like [`StreamSubscriber::wait`], but with the spin policy set by
    /// [`StreamSubscriber::set_spin_policy`]: sleeps on the event until
    /// shortly before the next predicted publication, then spins for a
    /// bounded time on the disparity (and answers) queue ([`crate::wait`]).
    /// With [`SpinPolicy::OFF`] it is a plain sleep on the event.
    pub fn wait_spinning(&self, timeout: Duration) -> Result<bool, IpcError> {
        let mut waiter = self.waiter.get();
        let wake = waiter.wait(
            port_fd(&self.listener),
            timeout,
            true,
            || {
                self.disparity.has_samples().unwrap_or(false)
                    || self
                        .answers
                        .as_ref()
                        .is_some_and(|a| a.has_samples().unwrap_or(false))
            },
            || {
                self.listener.try_wait(|_| {}).ok();
            },
        );
        self.waiter.set(waiter);
        let event_error = |details: String| IpcError::Event {
            service: self.stream.disparity_service(),
            details,
        };
        match wake.map_err(|e| event_error(e.to_string()))? {
            Wake::Event => {
                // Consume the notifications, else the next wait sees them again.
                self.listener
                    .try_wait(|_| {})
                    .map_err(|e| event_error(format!("{e:?}")))?;
                Ok(true)
            }
            Wake::Spun => Ok(true),
            Wake::Timeout => Ok(false),
        }
    }
}

/// Streams with a `status` service in `domain`, sorted by name.
pub fn list_streams<S: Service>(domain: &str) -> Result<Vec<StreamName>, IpcError> {
    let config = domain_config(domain)?;
    let mut streams = Vec::new();
    S::list(&config, |details| {
        if let Some(stream) =
            crate::protocol::stream_of_service(details.static_details.name().as_str(), "status")
        {
            streams.push(stream);
        }
        CallbackProgression::Continue
    })
    .map_err(|e| IpcError::Service {
        service: "scv/*/status".to_owned(),
        details: format!("{e:?}"),
    })?;
    streams.sort_by(|a, b| a.as_str().cmp(b.as_str()));
    streams.dedup();
    Ok(streams)
}

/// Reads the newest status of `stream`, waiting up to `timeout` for one.
pub fn read_status<S: Service>(
    node: &Node<S>,
    stream: &StreamName,
    timeout: Duration,
) -> Result<Option<StreamStatus>, IpcError> {
    let service = status_service(node, stream, Open::Existing)?;
    let subscriber = service
        .subscriber_builder()
        .history_request(1)
        .create()
        .map_err(|e| IpcError::Port {
            port: "subscriber",
            service: stream.status_service(),
            details: format!("{e:?}"),
        })?;
    let start = Instant::now();
    loop {
        let mut newest = None;
        while let Some(sample) = subscriber.receive().map_err(|e| IpcError::Receive {
            service: stream.status_service(),
            details: format!("{e:?}"),
        })? {
            newest = Some(*sample.payload());
        }
        if newest.is_some() || start.elapsed() >= timeout {
            return Ok(newest);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Loans a disparity sample of `pixels` values from the daemon's disparity
/// publisher; the engine writes the final upsampling straight into it.
pub fn loan_disparity<S: Service>(
    publisher: &Publisher<S, [f32], DisparityHeader>,
    stream: &StreamName,
    pixels: usize,
) -> Result<SampleMut<S, [f32], DisparityHeader>, IpcError> {
    let sample = publisher
        .loan_slice_uninit(pixels)
        .map_err(|e| IpcError::Loan {
            service: stream.disparity_service(),
            elements: pixels,
            details: format!("{e:?}"),
        })?;
    Ok(crate::shm::f32_sample(sample))
}

/// Loans a sample of `elements` values of one of a calibrated stream's image outputs.
pub fn loan_output<S: Service, T: crate::shm::Plain>(
    publisher: &Publisher<S, [T], DisparityHeader>,
    stream: &StreamName,
    output: ImageOutput,
    elements: usize,
) -> Result<SampleMut<S, [T], DisparityHeader>, IpcError> {
    let sample = publisher
        .loan_slice_uninit(elements)
        .map_err(|e| IpcError::Loan {
            service: stream.output_service(output),
            elements,
            details: format!("{e:?}"),
        })?;
    Ok(crate::shm::plain_sample(sample))
}

/// `$SCV_DOMAIN`, else [`DEFAULT_DOMAIN`]: the default of every `--domain` flag.
pub fn default_domain() -> String {
    std::env::var("SCV_DOMAIN")
        .ok()
        .filter(|d| !d.is_empty())
        .unwrap_or_else(|| DEFAULT_DOMAIN.to_owned())
}
