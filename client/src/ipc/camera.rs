//! The camera side of a stream: loan a frame in shared memory, fill it, send it with a
//! wake-up, and learn whether a daemon received it.

use super::*;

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
