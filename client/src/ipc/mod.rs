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

mod camera;
pub(crate) mod error;
mod subscriber;

pub use camera::{Camera, DEAD_NODE_CHECK_PERIOD, Frame, FrameSpec, Sent};
pub use error::IpcError;
pub use subscriber::{DisparitySample, StreamSubscriber};

/// Domain used when none is given (`--domain`, `$SCV_DOMAIN`).
pub const DEFAULT_DOMAIN: &str = "scv";

/// How long a client sleeps between attempts to open a stream's services.
const OPEN_RETRY_PERIOD: Duration = Duration::from_millis(20);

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
