//! The inward direction: a ROS 2 stereo pair (`sensor_msgs/Image` left and right, rectified,
//! matched by stamp within a tolerance, and their `sensor_msgs/CameraInfo`) taken from Zenoh in
//! rmw_zenoh_cpp's format and sent to the daemon as frames, so that `scvd` takes the place of
//! stereo_image_proc's disparity node. What comes back carries the input's exact stamp and
//! frame_id, and `f` and `T` from the camera infos when the daemon has no calibration.
//!
//! Anything that is not a usable image is refused with a log line and counted, never sent:
//! a message that is not CDR, an encoding other than rgb8, bgr8 and mono8, a size that does not
//! match its data, a malformed rmw_zenoh attachment, a left and right of different sizes.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc as iox;
use scv_client::clock::monotonic_nanos;
use scv_client::ipc::{self, Camera, FrameSpec};
use scv_client::protocol::{PixelFormat, StreamName};
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

use crate::error::BridgeError;
use crate::msgs::{self, Time};
use crate::rmw::{self, Attachment, Endpoint, EndpointKind, NodeName, Qos, system_nanos};

/// The ROS 2 topics a fed stream comes from.
#[derive(Debug, Clone)]
pub struct FeedOptions {
    /// The daemon's iceoryx2 domain.
    pub scv_domain: String,
    /// The daemon's stream the pairs are sent on.
    pub stream: StreamName,
    /// The node that subscribes (its tokens make the subscriptions visible to ROS 2).
    pub node: NodeName,
    /// `sensor_msgs/Image`, rectified left.
    pub left_topic: String,
    /// `sensor_msgs/Image`, rectified right.
    pub right_topic: String,
    /// `sensor_msgs/CameraInfo` of the left camera; None: not subscribed.
    pub left_info_topic: Option<String>,
    /// `sensor_msgs/CameraInfo` of the right camera; None: not subscribed.
    pub right_info_topic: Option<String>,
    /// Largest difference of the left and right stamps of a pair, nanoseconds.
    pub stamp_tolerance_nanos: i64,
    /// QoS announced for the subscriptions.
    pub qos: Qos,
}

/// Counters of a fed stream.
#[derive(Debug, Default)]
pub struct FeedCounters {
    /// Left images received.
    pub left_received: AtomicU64,
    /// Right images received.
    pub right_received: AtomicU64,
    /// Pairs sent to the daemon.
    pub pairs_sent: AtomicU64,
    /// Messages that were not a readable sensor_msgs/Image or CameraInfo.
    pub malformed: AtomicU64,
    /// Images of an encoding other than rgb8, bgr8, mono8.
    pub bad_encoding: AtomicU64,
    /// Messages with an attachment that is not rmw_zenoh's.
    pub bad_attachment: AtomicU64,
    /// Pairs whose left and right differ in size, encoding or step.
    pub mismatched: AtomicU64,
    /// Images dropped without a partner within the tolerance.
    pub unpaired: AtomicU64,
    /// Pairs that could not be sent (no daemon, a full queue).
    pub send_failed: AtomicU64,
    /// Messages dropped because the feed thread was behind.
    pub overrun: AtomicU64,
}

impl FeedCounters {
    /// One line for the logs.
    pub fn render(&self) -> String {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        format!(
            "left {} right {} pairs sent {} refused: malformed {} bad encoding {} bad attachment {} mismatched {} unpaired {} send failed {} overrun {}",
            g(&self.left_received),
            g(&self.right_received),
            g(&self.pairs_sent),
            g(&self.malformed),
            g(&self.bad_encoding),
            g(&self.bad_attachment),
            g(&self.mismatched),
            g(&self.unpaired),
            g(&self.send_failed),
            g(&self.overrun),
        )
    }
}

/// How many sent frames' stamps are remembered for their answers.
const STAMPS_KEPT: usize = 64;

/// What the publishing side of a fed stream takes from the inputs: the exact stamp and
/// frame_id of each frame sent (by its capture time), and the camera infos.
#[derive(Debug, Default)]
pub struct FeedState {
    stamps: Mutex<VecDeque<(u64, Time, String)>>,
    left_info: Mutex<Option<msgs::CameraInfo>>,
    right_info: Mutex<Option<msgs::CameraInfo>>,
    /// Counters.
    pub counters: FeedCounters,
}

impl FeedState {
    fn remember(&self, capture_time_nanos: u64, stamp: Time, frame_id: &str) {
        if let Ok(mut s) = self.stamps.lock() {
            if s.len() == STAMPS_KEPT
                && let Some((_, _, mut old)) = s.pop_front()
            {
                // Reuse the string's buffer: no allocation per frame once warm.
                old.clear();
                old.push_str(frame_id);
                s.push_back((capture_time_nanos, stamp, old));
                return;
            }
            s.push_back((capture_time_nanos, stamp, frame_id.to_string()));
        }
    }

    /// The stamp and frame_id of the frame sent with this capture time.
    pub fn input_of(&self, capture_time_nanos: u64, frame_id: &mut String) -> Option<Time> {
        let s = self.stamps.lock().ok()?;
        let (_, stamp, id) = s.iter().rev().find(|(c, _, _)| *c == capture_time_nanos)?;
        frame_id.clear();
        frame_id.push_str(id);
        Some(*stamp)
    }

    /// The latest left camera info.
    pub fn left_info(&self) -> Option<msgs::CameraInfo> {
        self.left_info.lock().ok()?.clone()
    }

    /// `f` (pixels) and `T` (the calibration's unit) of the pair: from the right camera's
    /// projection `P = [f 0 cx -f*T; ...]`.
    pub fn focal_and_baseline(&self) -> Option<(f32, f32)> {
        let r = self.right_info.lock().ok()?;
        let p = r.as_ref()?.p;
        (p[0] > 0.0).then(|| (p[0] as f32, (-p[3] / p[0]) as f32))
    }
}

enum Side {
    Left,
    Right,
    LeftInfo,
    RightInfo,
}

/// The subscriptions of a fed stream (dropping it undeclares them).
pub struct Feed {
    _subscribers: Vec<Subscriber<()>>,
    _tokens: Vec<LivelinessToken>,
    thread: Option<std::thread::JoinHandle<()>>,
    /// Shared with the stream's publisher.
    pub state: Arc<FeedState>,
}

impl Feed {
    /// Subscribes to the topics and starts the thread that pairs and sends the images.
    pub fn start(
        session: &zenoh::Session,
        options: FeedOptions,
        entity_ids: &AtomicU64,
        stop: Arc<std::sync::atomic::AtomicBool>,
    ) -> Result<Self, BridgeError> {
        let state = Arc::new(FeedState::default());
        let (tx, rx) = sync_channel::<(Side, Sample)>(8);
        let zid = session.zid().to_string();
        let mut subscribers = Vec::new();
        let mut tokens = Vec::new();
        let mut topics = vec![
            (options.left_topic.clone(), &msgs::IMAGE, 0u8),
            (options.right_topic.clone(), &msgs::IMAGE, 1),
        ];
        if let Some(t) = &options.left_info_topic {
            topics.push((t.clone(), &msgs::CAMERA_INFO, 2));
        }
        if let Some(t) = &options.right_info_topic {
            topics.push((t.clone(), &msgs::CAMERA_INFO, 3));
        }
        for (topic, type_def, side) in topics {
            let topic = options.node.resolve_topic(&topic)?;
            let hash = msgs::type_hash(type_def).map_err(|e| BridgeError::Zenoh {
                what: format!("hash {}", type_def.name),
                details: e.to_string(),
            })?;
            let key = rmw::topic_key_any_hash(options.node.domain_id, &topic, type_def);
            let tx: SyncSender<(Side, Sample)> = tx.clone();
            let st = state.clone();
            let subscriber = session
                .declare_subscriber(key.clone())
                .callback(move |sample| {
                    let s = match side {
                        0 => Side::Left,
                        1 => Side::Right,
                        2 => Side::LeftInfo,
                        _ => Side::RightInfo,
                    };
                    // Zenoh's thread never waits for ours: a full queue drops the message.
                    if let Err(TrySendError::Full(_)) = tx.try_send((s, sample)) {
                        st.counters.overrun.fetch_add(1, Ordering::Relaxed);
                    }
                })
                .wait()
                .map_err(|e| BridgeError::Zenoh {
                    what: format!("subscribe to {key}"),
                    details: e.to_string(),
                })?;
            subscribers.push(subscriber);
            let entity_id = entity_ids.fetch_add(1, Ordering::Relaxed);
            let token_key = rmw::endpoint_token(
                &options.node,
                &Endpoint {
                    zid: &zid,
                    node_id: 0,
                    entity_id,
                    kind: EndpointKind::Subscription,
                    topic: &topic,
                    type_def,
                    type_hash: &hash,
                    qos: options.qos,
                },
            );
            tokens.push(
                session
                    .liveliness()
                    .declare_token(token_key.clone())
                    .wait()
                    .map_err(|e| BridgeError::Zenoh {
                        what: format!("declare the liveliness token {token_key}"),
                        details: e.to_string(),
                    })?,
            );
        }
        drop(tx);
        let st = state.clone();
        let name = format!("feed-{}", options.stream);
        let thread = std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || Pairer::new(options, st).run(rx, &stop))
            .map_err(|e| BridgeError::Zenoh {
                what: format!("start thread {name}"),
                details: e.to_string(),
            })?;
        Ok(Self {
            _subscribers: subscribers,
            _tokens: tokens,
            thread: Some(thread),
            state,
        })
    }

    /// Waits for the thread after `stop` was set.
    pub fn join(mut self) {
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// A refusal worth a log line: the first of each kind, then every 100th.
fn log_refusal(count: u64, stream: &StreamName, what: &str) {
    if count == 1 || count.is_multiple_of(100) {
        eprintln!("scv-zenoh: feed {stream}: refused ({count} so far): {what}");
    }
}

/// A checked image waiting for its partner.
struct Pending {
    sample: Sample,
    stamp: Time,
    width: u32,
    height: u32,
    step: u32,
    format: PixelFormat,
}

struct Pairer {
    options: FeedOptions,
    state: Arc<FeedState>,
    left: VecDeque<Pending>,
    right: VecDeque<Pending>,
    node: Option<iceoryx2::node::Node<iox::Service>>,
    camera: Option<Camera<iox::Service>>,
    last_connect_try: Option<Instant>,
}

/// Images of one side waiting for the other.
const PENDING_KEPT: usize = 4;

fn pixel_format(encoding: &str) -> Option<PixelFormat> {
    match encoding {
        "rgb8" => Some(PixelFormat::Rgb8),
        "bgr8" => Some(PixelFormat::Bgr8),
        "mono8" | "8UC1" => Some(PixelFormat::Gray8),
        _ => None,
    }
}

impl Pairer {
    fn new(options: FeedOptions, state: Arc<FeedState>) -> Self {
        Self {
            options,
            state,
            left: VecDeque::with_capacity(PENDING_KEPT + 1),
            right: VecDeque::with_capacity(PENDING_KEPT + 1),
            node: None,
            camera: None,
            last_connect_try: None,
        }
    }

    fn run(mut self, rx: Receiver<(Side, Sample)>, stop: &std::sync::atomic::AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            match rx.recv_timeout(Duration::from_millis(200)) {
                Ok((side, sample)) => self.take(side, sample),
                Err(RecvTimeoutError::Timeout) => {}
                Err(RecvTimeoutError::Disconnected) => break,
            }
        }
    }

    fn refuse(&self, counter: &AtomicU64, what: &str) {
        let n = counter.fetch_add(1, Ordering::Relaxed) + 1;
        log_refusal(n, &self.options.stream, what);
    }

    fn take(&mut self, side: Side, sample: Sample) {
        let c = &self.state.counters;
        if let Some(att) = sample.attachment()
            && let Err(e) = Attachment::from_bytes(att)
        {
            self.refuse(
                &c.bad_attachment,
                &format!("{} on {}", e, sample.key_expr()),
            );
            return;
        }
        match side {
            Side::LeftInfo | Side::RightInfo => {
                let payload = sample.payload().to_bytes();
                match msgs::read_camera_info(&payload) {
                    Ok(info) => {
                        let slot = if matches!(side, Side::LeftInfo) {
                            &self.state.left_info
                        } else {
                            &self.state.right_info
                        };
                        if let Ok(mut s) = slot.lock() {
                            *s = Some(info);
                        }
                    }
                    Err(e) => self.refuse(&c.malformed, &format!("{e} on {}", sample.key_expr())),
                }
            }
            Side::Left | Side::Right => {
                let is_left = matches!(side, Side::Left);
                if is_left {
                    c.left_received.fetch_add(1, Ordering::Relaxed);
                } else {
                    c.right_received.fetch_add(1, Ordering::Relaxed);
                }
                let pending = {
                    let payload = sample.payload().to_bytes();
                    let img = match msgs::read_image(&payload) {
                        Ok(i) => i,
                        Err(e) => {
                            self.refuse(&c.malformed, &format!("{e} on {}", sample.key_expr()));
                            return;
                        }
                    };
                    let Some(format) = pixel_format(img.encoding) else {
                        self.refuse(
                            &c.bad_encoding,
                            &format!(
                                "encoding {:?} on {} (rgb8, bgr8 and mono8 are taken)",
                                img.encoding,
                                sample.key_expr()
                            ),
                        );
                        return;
                    };
                    if let Err(e) = img.check_geometry(format.bytes_per_pixel() as u32) {
                        self.refuse(&c.malformed, &format!("{e} on {}", sample.key_expr()));
                        return;
                    }
                    (img.stamp, img.width, img.height, img.step, format)
                };
                let (stamp, width, height, step, format) = pending;
                let queue = if is_left {
                    &mut self.left
                } else {
                    &mut self.right
                };
                queue.push_back(Pending {
                    sample,
                    stamp,
                    width,
                    height,
                    step,
                    format,
                });
                if queue.len() > PENDING_KEPT {
                    queue.pop_front();
                    c.unpaired.fetch_add(1, Ordering::Relaxed);
                }
                self.pair();
            }
        }
    }

    /// Sends the newest left/right pair within the tolerance; drops what is older.
    fn pair(&mut self) {
        let tol = self.options.stamp_tolerance_nanos;
        let mut found = None;
        'outer: for (i, l) in self.left.iter().enumerate().rev() {
            for (j, r) in self.right.iter().enumerate().rev() {
                if (l.stamp.nanos() - r.stamp.nanos()).abs() <= tol {
                    found = Some((i, j));
                    break 'outer;
                }
            }
        }
        let Some((i, j)) = found else {
            return;
        };
        let c = &self.state.counters;
        let older = i + j;
        c.unpaired.fetch_add(older as u64, Ordering::Relaxed);
        let l = self.left.drain(..=i).next_back();
        let r = self.right.drain(..=j).next_back();
        let (Some(l), Some(r)) = (l, r) else {
            return;
        };
        if (l.width, l.height, l.step, l.format) != (r.width, r.height, r.step, r.format) {
            self.refuse(
                &c.mismatched,
                &format!(
                    "left {}x{} step {} {} and right {}x{} step {} {} differ",
                    l.width,
                    l.height,
                    l.step,
                    l.format.name(),
                    r.width,
                    r.height,
                    r.step,
                    r.format.name()
                ),
            );
            return;
        }
        self.send(&l, &r);
    }

    fn connect(&mut self) -> bool {
        if self.camera.is_some() {
            return true;
        }
        if self
            .last_connect_try
            .is_some_and(|t| t.elapsed() < Duration::from_secs(1))
        {
            return false;
        }
        self.last_connect_try = Some(Instant::now());
        if self.node.is_none() {
            match ipc::create_node::<iox::Service>(
                &self.options.scv_domain,
                &format!("scv-zenoh-feed-{}", self.options.stream),
            ) {
                Ok(n) => self.node = Some(n),
                Err(e) => {
                    eprintln!("scv-zenoh: feed {}: {e}", self.options.stream);
                    return false;
                }
            }
        }
        let Some(node) = &self.node else {
            return false;
        };
        match Camera::connect(node, &self.options.stream, 1 << 20, None) {
            Ok(cam) => {
                eprintln!("scv-zenoh: feed {}: sending to scvd", self.options.stream);
                self.camera = Some(cam);
                true
            }
            Err(_) => false,
        }
    }

    fn send(&mut self, l: &Pending, r: &Pending) {
        let state = self.state.clone();
        let c = &state.counters;
        if !self.connect() {
            c.send_failed.fetch_add(1, Ordering::Relaxed);
            return;
        }
        let Some(camera) = self.camera.as_mut() else {
            return;
        };
        let spec = FrameSpec {
            width: l.width,
            height: l.height,
            pixel_format: l.format,
            row_stride_bytes: l.step,
        };
        let rows = spec.image_bytes();
        let mut frame = match camera.loan(&spec) {
            Ok(f) => f,
            Err(e) => {
                let n = c.send_failed.fetch_add(1, Ordering::Relaxed) + 1;
                log_refusal(n, &self.options.stream, &e.to_string());
                return;
            }
        };
        let lp = l.sample.payload().to_bytes();
        let rp = r.sample.payload().to_bytes();
        // Both were read when they arrived; the bytes have not changed since.
        let (Ok(li), Ok(ri)) = (msgs::read_image(&lp), msgs::read_image(&rp)) else {
            return;
        };
        {
            let (left, right) = frame.images_mut();
            left.copy_from_slice(&li.data[..rows]);
            right.copy_from_slice(&ri.data[..rows]);
        }
        // The left stamp on the protocol clock, so that the daemon's latency figures count from
        // the capture; a stamp that is not of the last minute (a replayed bag, simulated time)
        // counts from now. Either way the answer's capture time maps back to the exact stamp.
        let now = monotonic_nanos();
        let age = system_nanos() - l.stamp.nanos();
        let capture = if (0..60_000_000_000).contains(&age) && (age as u64) < now {
            now - age as u64
        } else {
            now
        };
        match camera.send(frame, capture) {
            Ok(_) => {
                state.remember(capture, l.stamp, li.frame_id);
                c.pairs_sent.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                let n = c.send_failed.fetch_add(1, Ordering::Relaxed) + 1;
                log_refusal(n, &self.options.stream, &e.to_string());
                // A daemon that went away: connect anew on the next pair.
                self.camera = None;
            }
        }
    }
}
