//! The outward direction: each stream's newest maps, read in place from the daemon's shared
//! memory like any subscriber, put on Zenoh as ROS 2 topics (rmw_zenoh_cpp's format) and as
//! plain compact keys. One named thread per stream; a slow or absent network drops messages
//! (congestion control `Drop`), it never blocks the thread, and the daemon never waits for a
//! subscriber.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc as iox;
use scv_client::clock::monotonic_nanos;
use scv_client::ipc::{self, StreamSubscriber};
use scv_client::protocol::{AnswerStatus, DisparityHeader, StreamName};
use zenoh::Wait;
use zenoh::bytes::ZBytes;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Publisher;
use zenoh::qos::CongestionControl;

use crate::cdr::CdrWriter;
use crate::compact::{self, Encoding, MapInfo};
use crate::error::{BridgeError, zerr};
use crate::feed::FeedState;
use crate::msgs::{self, DisparityInfo, Roi, Time, TypeDef};
use crate::rmw::{self, Attachment, Endpoint, EndpointKind, NodeName, Qos, system_nanos};

mod outputs;

use outputs::{Answer, CalibratedOutputs};

/// The ROS 2 topics of a stream, as templates where `{stream}` is the stream's name; relative
/// names resolve against the node's namespace.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TopicTemplates {
    /// `stereo_msgs/DisparityImage`.
    pub disparity: String,
    /// `sensor_msgs/Image`, 32FC1 depth (calibrated streams).
    pub depth: String,
    /// `sensor_msgs/PointCloud2` (calibrated streams).
    pub points: String,
    /// `sensor_msgs/CameraInfo` of the rectified left camera (calibrated streams).
    pub camera_info: String,
    /// `sensor_msgs/Image`, the rectified left image (calibrated streams).
    pub left_image: String,
}

impl Default for TopicTemplates {
    fn default() -> Self {
        Self {
            disparity: "{stream}/disparity".into(),
            depth: "{stream}/depth/image_rect".into(),
            points: "{stream}/points2".into(),
            camera_info: "{stream}/left/camera_info".into(),
            left_image: "{stream}/left/image_rect_color".into(),
        }
    }
}

/// What the publishing side does.
#[derive(Debug, Clone)]
pub struct PublishOptions {
    /// The daemon's iceoryx2 domain.
    pub scv_domain: String,
    /// Streams to carry; empty: every stream the daemon serves, looked for again every second.
    pub streams: Vec<StreamName>,
    /// The ROS 2 node the topics belong to.
    pub node: NodeName,
    /// Topic names.
    pub topics: TopicTemplates,
    /// `header.frame_id`, `{stream}` replaced.
    pub frame_id: String,
    /// QoS announced for every publisher.
    pub qos: Qos,
    /// Publish ROS 2 topics.
    pub ros: bool,
    /// Publish plain keys under this prefix (`<prefix>/<stream>/disparity`); None: none.
    pub plain_prefix: Option<String>,
    /// The plain disparity's encoding.
    pub plain_encoding: Encoding,
    /// The encoding of 3-byte rectified left images (`rgb8` or `bgr8`: the camera's order,
    /// which the answers do not carry); 1-byte images are `mono8`.
    pub color_encoding: &'static str,
    /// Streams fed from ROS 2 topics by this process ([`crate::feed`]): their answers carry
    /// the inputs' stamps and frame ids.
    pub feeds: Vec<(StreamName, Arc<FeedState>)>,
}

/// Counters of one stream, shared with whoever reports them.
#[derive(Debug, Default)]
pub struct StreamCounters {
    /// Answers read from the daemon.
    pub answers_read: AtomicU64,
    /// Messages put on Zenoh (every topic and key).
    pub messages_put: AtomicU64,
    /// Puts Zenoh refused.
    pub put_errors: AtomicU64,
    /// Nanoseconds spent encoding and putting.
    pub busy_nanos: AtomicU64,
}

/// Buffers that come back when Zenoh is done with them, so that steady publishing does not
/// allocate: a message's bytes are a [`bytes::Bytes`] whose owner returns its `Vec` here.
#[derive(Debug)]
struct BufferPool {
    home: SyncSender<Vec<u8>>,
    free: Receiver<Vec<u8>>,
}

#[derive(Debug)]
struct PooledBuffer {
    buf: Vec<u8>,
    home: SyncSender<Vec<u8>>,
}

impl AsRef<[u8]> for PooledBuffer {
    fn as_ref(&self) -> &[u8] {
        &self.buf
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        // A full pool drops the buffer.
        let _ = self.home.try_send(std::mem::take(&mut self.buf));
    }
}

impl BufferPool {
    fn new(capacity: usize) -> Self {
        let (home, free) = sync_channel(capacity);
        Self { home, free }
    }

    fn get(&self) -> Vec<u8> {
        self.free.try_recv().unwrap_or_default()
    }

    fn bytes(&self, buf: Vec<u8>) -> ZBytes {
        ZBytes::from(bytes::Bytes::from_owner(PooledBuffer {
            buf,
            home: self.home.clone(),
        }))
    }
}

/// The session-wide state every stream thread shares.
struct Shared {
    session: zenoh::Session,
    zid: String,
    options: PublishOptions,
    next_entity_id: AtomicU64,
    stop: Arc<AtomicBool>,
}

/// One Zenoh publisher and, for ROS topics, its liveliness token and attachment state.
struct Output {
    publisher: Publisher<'static>,
    _token: Option<LivelinessToken>,
    gid: [u8; rmw::GID_BYTES],
    sequence_number: i64,
    ros: bool,
}

impl Output {
    fn ros(shared: &Shared, topic: &str, type_def: &'static TypeDef) -> Result<Self, BridgeError> {
        let o = &shared.options;
        let hash = msgs::type_hash(type_def).map_err(|e| BridgeError::Zenoh {
            what: format!("hash {}", type_def.name),
            details: e.to_string(),
        })?;
        let key = rmw::topic_key(o.node.domain_id, topic, type_def, &hash);
        let entity_id = shared.next_entity_id.fetch_add(1, Ordering::Relaxed);
        let token_key = rmw::endpoint_token(
            &o.node,
            &Endpoint {
                zid: &shared.zid,
                node_id: 0,
                entity_id,
                kind: EndpointKind::Publisher,
                topic,
                type_def,
                type_hash: &hash,
                qos: o.qos,
            },
        );
        let publisher = shared
            .session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(zerr(format!("declare a publisher on {key}")))?;
        let token = shared
            .session
            .liveliness()
            .declare_token(token_key.clone())
            .wait()
            .map_err(zerr(format!("declare the liveliness token {token_key}")))?;
        Ok(Self {
            publisher,
            _token: Some(token),
            gid: rmw::gid(&shared.zid, entity_id),
            sequence_number: 0,
            ros: true,
        })
    }

    fn plain(shared: &Shared, key: String) -> Result<Self, BridgeError> {
        let publisher = shared
            .session
            .declare_publisher(key.clone())
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(zerr(format!("declare a publisher on {key}")))?;
        Ok(Self {
            publisher,
            _token: None,
            gid: [0; rmw::GID_BYTES],
            sequence_number: 0,
            ros: false,
        })
    }

    /// Whether a subscriber anywhere matches (Zenoh's routing knows).
    fn matched(&self) -> bool {
        self.publisher
            .matching_status()
            .wait()
            .map(|s| s.matching())
            .unwrap_or(true)
    }

    fn put(&mut self, payload: ZBytes, counters: &StreamCounters) {
        let mut put = self.publisher.put(payload);
        if self.ros {
            self.sequence_number += 1;
            let attachment = Attachment {
                sequence_number: self.sequence_number,
                source_timestamp: system_nanos(),
                source_gid: self.gid,
            };
            put = put.attachment(attachment.to_bytes());
        }
        match put.wait() {
            Ok(()) => counters.messages_put.fetch_add(1, Ordering::Relaxed),
            Err(_) => counters.put_errors.fetch_add(1, Ordering::Relaxed),
        };
    }
}

/// The system-clock time of a protocol (`CLOCK_MONOTONIC`) time of this host.
fn stamp_of(monotonic: u64) -> i64 {
    system_nanos() - (monotonic_nanos() as i64 - monotonic as i64)
}

/// The stamp of an output sample: the answer's when it is the same frame, else its own capture
/// time on the system clock.
fn stamp_same_or(capture: u64, answer_capture: u64, answer_stamp: Time) -> Time {
    if capture == answer_capture {
        answer_stamp
    } else {
        Time::from_nanos(stamp_of(capture))
    }
}

/// The state of one stream's thread.
struct StreamBridge {
    shared: Arc<Shared>,
    stream: StreamName,
    /// The configured frame_id of this stream.
    frame_id_default: String,
    /// The frame_id of the answer being published (the input's for a fed stream).
    frame_id: String,
    /// The ROS inputs of a fed stream: exact stamps, frame ids, camera infos.
    feed: Option<Arc<FeedState>>,
    disparity: Option<Output>,
    disparity_plain: Option<Output>,
    calibrated: Option<CalibratedOutputs>,
    pool: BufferPool,
    counters: Arc<StreamCounters>,
}

fn template(t: &str, stream: &StreamName) -> String {
    t.replace("{stream}", stream.as_str())
}

impl StreamBridge {
    fn new(
        shared: Arc<Shared>,
        stream: StreamName,
        counters: Arc<StreamCounters>,
    ) -> Result<Self, BridgeError> {
        let o = &shared.options;
        let disparity = if o.ros {
            let topic = o
                .node
                .resolve_topic(&template(&o.topics.disparity, &stream))?;
            Some(Output::ros(&shared, &topic, &msgs::DISPARITY_IMAGE)?)
        } else {
            None
        };
        let disparity_plain = match &o.plain_prefix {
            Some(p) => Some(Output::plain(&shared, format!("{p}/{stream}/disparity"))?),
            None => None,
        };
        let frame_id = template(&o.frame_id, &stream);
        let feed = o
            .feeds
            .iter()
            .find(|(s, _)| *s == stream)
            .map(|(_, f)| f.clone());
        Ok(Self {
            stream,
            frame_id_default: frame_id.clone(),
            frame_id,
            feed,
            disparity,
            disparity_plain,
            calibrated: None,
            pool: BufferPool::new(8),
            counters,
            shared,
        })
    }

    fn declare_calibrated(&mut self) -> Result<(), BridgeError> {
        let shared = self.shared.clone();
        let o = &shared.options;
        let (depth, points, camera_info, left_image) = if o.ros {
            let t = |tpl: &str| o.node.resolve_topic(&template(tpl, &self.stream));
            (
                Output::ros(&shared, &t(&o.topics.depth)?, &msgs::IMAGE)?,
                Output::ros(&shared, &t(&o.topics.points)?, &msgs::POINT_CLOUD2)?,
                Output::ros(&shared, &t(&o.topics.camera_info)?, &msgs::CAMERA_INFO)?,
                Output::ros(&shared, &t(&o.topics.left_image)?, &msgs::IMAGE)?,
            )
        } else {
            // Without ROS topics only the plain depth is carried; these never match.
            let never = |name: &str| {
                Output::plain(&shared, format!("@scv_zenoh_unused/{}/{name}", self.stream))
            };
            (
                never("depth")?,
                never("points")?,
                never("camera_info")?,
                never("left")?,
            )
        };
        let depth_mm_plain = match &o.plain_prefix {
            Some(p) => Some(Output::plain(
                &shared,
                format!("{p}/{}/depth_mm", self.stream),
            )?),
            None => None,
        };
        self.calibrated = Some(CalibratedOutputs::new(
            depth,
            points,
            camera_info,
            left_image,
            depth_mm_plain,
        ));
        Ok(())
    }

    /// The stamp of an answer (the input's exact stamp for a fed stream, else its capture time
    /// on the system clock); sets `self.frame_id` to the input's or the configured one.
    fn stamp_for(&mut self, capture_time_nanos: u64) -> Time {
        if let Some(feed) = &self.feed
            && let Some(stamp) = feed.input_of(capture_time_nanos, &mut self.frame_id)
        {
            return stamp;
        }
        self.frame_id.clear();
        self.frame_id.push_str(&self.frame_id_default);
        Time::from_nanos(stamp_of(capture_time_nanos))
    }

    /// Publishes what one answer carries.
    fn publish(
        &mut self,
        node: &iceoryx2::node::Node<iox::Service>,
        h: &DisparityHeader,
        disparity: &[f32],
    ) -> Result<(), BridgeError> {
        let started = Instant::now();
        let stamp = self.stamp_for(h.capture_time_nanos);
        let stamp_nanos = stamp.nanos();
        let (w, ht) = (h.width, h.height);
        let pixels = w as usize * ht as usize;
        if disparity.len() < pixels {
            return Ok(());
        }
        let disparity = &disparity[..pixels];
        let valid_window = Roi {
            x_offset: h.valid_x,
            y_offset: h.valid_y,
            height: h.valid_height,
            width: h.valid_width,
            do_rectify: false,
        };
        // A fed stream the daemon has no calibration for: f and T of its camera infos.
        let (f, t) = match (h.fx_px > 0.0, &self.feed) {
            (false, Some(feed)) => feed.focal_and_baseline().unwrap_or((0.0, 0.0)),
            _ => (h.fx_px, h.baseline),
        };
        if self.disparity.as_ref().is_some_and(Output::matched) {
            let info = DisparityInfo {
                f,
                t,
                valid_window,
                min_disparity: h.min_disparity_px,
                max_disparity: h.max_disparity_px,
                delta_d: h.delta_disparity_px,
            };
            let mut wr = CdrWriter::with_buffer(self.pool.get());
            msgs::write_disparity_image(&mut wr, stamp, &self.frame_id, w, ht, disparity, &info);
            let payload = self.pool.bytes(wr.take());
            if let Some(out) = self.disparity.as_mut() {
                out.put(payload, &self.counters);
            }
        }
        let map_info = MapInfo {
            width: w,
            height: ht,
            sequence: h.sequence,
            stamp_nanos,
            counts_per_unit: compact::disparity_counts_per_px(h.max_disparity_px),
            fx_px: f,
            baseline: t,
            cx_px: h.cx_px,
            right_cx_px: h.right_cx_px,
            min_disparity_px: h.min_disparity_px,
            max_disparity_px: h.max_disparity_px,
        };
        if self.disparity_plain.as_ref().is_some_and(Output::matched) {
            let mut buf = self.pool.get();
            compact::encode_f32_map(
                &mut buf,
                &map_info,
                disparity,
                self.shared.options.plain_encoding,
            );
            let payload = self.pool.bytes(buf);
            if let Some(out) = self.disparity_plain.as_mut() {
                out.put(payload, &self.counters);
            }
        }
        if h.fx_px > 0.0 {
            if self.calibrated.is_none() {
                self.declare_calibrated()?;
            }
            if let Some(c) = self.calibrated.as_mut() {
                c.publish(
                    node,
                    &Answer {
                        stream: &self.stream,
                        header: h,
                        stamp,
                        frame_id: &self.frame_id,
                        map_info: &map_info,
                    },
                    &self.pool,
                    &self.counters,
                    self.shared.options.color_encoding,
                );
            }
        }
        self.counters
            .busy_nanos
            .fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
        Ok(())
    }
}

/// Runs one stream until `stop`: connects to the daemon (waiting for it), then publishes every
/// answer it reads; reconnects when the daemon goes away and comes back.
fn run_stream(shared: Arc<Shared>, stream: StreamName, counters: Arc<StreamCounters>) {
    let domain = shared.options.scv_domain.clone();
    let mut bridge = match StreamBridge::new(shared.clone(), stream.clone(), counters.clone()) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("scv-zenoh: stream {stream}: {e}");
            return;
        }
    };
    let mut announced_wait = false;
    while !shared.stop.load(Ordering::Relaxed) {
        let node = match ipc::create_node::<iox::Service>(&domain, &format!("scv-zenoh-{stream}")) {
            Ok(n) => n,
            Err(e) => {
                eprintln!("scv-zenoh: stream {stream}: {e}");
                std::thread::sleep(Duration::from_secs(1));
                continue;
            }
        };
        let subscriber =
            match StreamSubscriber::connect(&node, &stream, false, Some(Duration::from_secs(1))) {
                Ok(s) => s,
                Err(_) => {
                    if !announced_wait {
                        eprintln!("scv-zenoh: stream {stream}: waiting for scvd to serve it");
                        announced_wait = true;
                    }
                    continue;
                }
            };
        announced_wait = false;
        let mut last_answer = Instant::now();
        let mut receiving = false;
        while !shared.stop.load(Ordering::Relaxed) {
            if let Err(e) = subscriber.wait(Duration::from_millis(200)) {
                eprintln!("scv-zenoh: stream {stream}: {e}");
                break;
            }
            let mut sample = None;
            loop {
                match subscriber.receive_disparity() {
                    Ok(Some(s)) => sample = Some(s),
                    Ok(None) => break,
                    Err(e) => {
                        eprintln!("scv-zenoh: stream {stream}: {e}");
                        break;
                    }
                }
            }
            let Some(sample) = sample else {
                // A stream the daemon no longer serves: drop the ports and connect anew, which
                // waits for a daemon that comes back.
                if last_answer.elapsed() > Duration::from_secs(2)
                    && !ipc::list_streams::<iox::Service>(&domain)
                        .map(|l| l.contains(&stream))
                        .unwrap_or(false)
                {
                    eprintln!("scv-zenoh: stream {stream}: scvd stopped serving it");
                    break;
                }
                if receiving && last_answer.elapsed() > Duration::from_secs(2) {
                    eprintln!("scv-zenoh: stream {stream}: no answer for 2 s");
                    receiving = false;
                }
                continue;
            };
            last_answer = Instant::now();
            if !receiving {
                eprintln!("scv-zenoh: stream {stream}: receiving scvd's answers");
                receiving = true;
            }
            counters.answers_read.fetch_add(1, Ordering::Relaxed);
            let h = *sample.user_header();
            if h.status != AnswerStatus::Ok as u32 {
                continue;
            }
            if let Err(e) = bridge.publish(&node, &h, sample.payload()) {
                eprintln!("scv-zenoh: stream {stream}: {e}");
            }
        }
        // Output subscribers belong to this node: drop them with it.
        if let Some(c) = bridge.calibrated.as_mut() {
            c.close_subscribers();
        }
    }
}

/// A running bridge: its session, node token and stream threads.
pub struct Bridge {
    shared: Arc<Shared>,
    _node_token: Option<LivelinessToken>,
    threads: Vec<(StreamName, std::thread::JoinHandle<()>, Arc<StreamCounters>)>,
}

impl Bridge {
    /// Declares the node and starts a thread for each stream given (or each stream served now;
    /// [`Bridge::follow_new_streams`] adds later ones).
    pub fn start(
        session: zenoh::Session,
        options: PublishOptions,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, BridgeError> {
        let zid = session.zid().to_string();
        let node_token = if options.ros {
            let key = rmw::node_token(&options.node, &zid, 0);
            Some(
                session
                    .liveliness()
                    .declare_token(key.clone())
                    .wait()
                    .map_err(zerr(format!("declare the liveliness token {key}")))?,
            )
        } else {
            None
        };
        let shared = Arc::new(Shared {
            session,
            zid,
            options,
            next_entity_id: AtomicU64::new(1),
            stop,
        });
        let mut bridge = Self {
            shared,
            _node_token: node_token,
            threads: Vec::new(),
        };
        let streams = bridge.shared.options.streams.clone();
        for s in streams {
            bridge.add_stream(s)?;
        }
        Ok(bridge)
    }

    fn add_stream(&mut self, stream: StreamName) -> Result<(), BridgeError> {
        if self.threads.iter().any(|(s, _, _)| *s == stream) {
            return Ok(());
        }
        let counters = Arc::new(StreamCounters::default());
        let shared = self.shared.clone();
        let (s, c) = (stream.clone(), counters.clone());
        let handle = std::thread::Builder::new()
            .name(format!("zenoh-{stream}"))
            .spawn(move || run_stream(shared, s, c))
            .map_err(|e| BridgeError::Zenoh {
                what: format!("start the thread of stream {stream}"),
                details: e.to_string(),
            })?;
        self.threads.push((stream, handle, counters));
        Ok(())
    }

    /// With no streams named, starts threads for streams the daemon serves now that have none.
    pub fn follow_new_streams(&mut self) -> Result<(), BridgeError> {
        if !self.shared.options.streams.is_empty() {
            return Ok(());
        }
        let domain = self.shared.options.scv_domain.clone();
        if let Ok(list) = ipc::list_streams::<iox::Service>(&domain) {
            for s in list {
                self.add_stream(s)?;
            }
        }
        Ok(())
    }

    /// Each stream and its counters.
    pub fn counters(&self) -> Vec<(StreamName, Arc<StreamCounters>)> {
        self.threads
            .iter()
            .map(|(s, _, c)| (s.clone(), c.clone()))
            .collect()
    }

    /// Waits for the stream threads after `stop` was set.
    pub fn join(self) {
        for (_, h, _) in self.threads {
            let _ = h.join();
        }
    }
}
