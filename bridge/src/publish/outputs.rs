//! The outputs of a calibrated stream (depth, points, the rectified left image, the plain
//! depth_mm key and the rectified camera's info), each relayed from its own iceoryx2 service to
//! its own Zenoh publisher. An output's service is subscribed only while a remote subscriber
//! matches its publisher, so the daemon computes it only then (docs/calibration.md).

use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::ZeroCopySend;
use iceoryx2::prelude::ipc as iox;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use scv_client::ipc::{self, Open};
use scv_client::protocol::{DisparityHeader, ImageOutput, StreamName};

use super::{BufferPool, Output, StreamCounters, stamp_same_or};
use crate::cdr::CdrWriter;
use crate::compact::{self, MapInfo};
use crate::msgs::{self, CameraInfo, Roi, Time};

/// What every output of one answer is published with.
pub(super) struct Answer<'a> {
    pub stream: &'a StreamName,
    /// The disparity answer's header.
    pub header: &'a DisparityHeader,
    /// Its stamp (the input's exact stamp for a fed stream).
    pub stamp: Time,
    pub frame_id: &'a str,
    /// The plain keys' header fields of the answer.
    pub map_info: &'a MapInfo,
}

impl Answer<'_> {
    /// The stamp of an output sample: the answer's when it is of the same frame.
    fn stamp_of(&self, sample: &DisparityHeader) -> Time {
        stamp_same_or(
            sample.capture_time_nanos,
            self.header.capture_time_nanos,
            self.stamp,
        )
    }
}

/// An iceoryx2 subscriber of one image output.
struct OutputSubscriber<T: std::fmt::Debug + ZeroCopySend + 'static> {
    subscriber: Subscriber<iox::Service, [T], DisparityHeader>,
    _service: PortFactory<iox::Service, [T], DisparityHeader>,
}

impl<T: std::fmt::Debug + ZeroCopySend + 'static> OutputSubscriber<T> {
    fn open(
        node: &iceoryx2::node::Node<iox::Service>,
        stream: &StreamName,
        output: ImageOutput,
    ) -> Result<Self, ipc::IpcError> {
        let service = ipc::output_service::<iox::Service, T>(node, stream, output, Open::Existing)?;
        let subscriber =
            service
                .subscriber_builder()
                .create()
                .map_err(|e| ipc::IpcError::Port {
                    port: "subscriber",
                    service: stream.output_service(output),
                    details: format!("{e:?}"),
                })?;
        Ok(Self {
            subscriber,
            _service: service,
        })
    }

    /// The newest sample received, the older ones released.
    fn newest(&self) -> Option<Sample<iox::Service, [T], DisparityHeader>> {
        let mut last = None;
        while let Ok(Some(s)) = self.subscriber.receive() {
            last = Some(s);
        }
        last
    }
}

/// One daemon output relayed to one Zenoh publisher.
struct Relay<T: std::fmt::Debug + ZeroCopySend + 'static> {
    output: Output,
    kind: ImageOutput,
    /// Open while `output` matches a remote subscriber.
    subscriber: Option<OutputSubscriber<T>>,
}

impl<T: std::fmt::Debug + ZeroCopySend + 'static> Relay<T> {
    fn new(output: Output, kind: ImageOutput) -> Self {
        Self {
            output,
            kind,
            subscriber: None,
        }
    }

    /// While a remote subscriber matches: opens the output's service (once), and puts what
    /// `encode` makes of its newest sample (header, values, an empty pooled buffer); `encode`
    /// returns `None` for a sample too short for its header's size, which is skipped. While
    /// none matches: closes the service, so the daemon stops computing the output.
    fn relay(
        &mut self,
        node: &iceoryx2::node::Node<iox::Service>,
        stream: &StreamName,
        pool: &BufferPool,
        counters: &StreamCounters,
        encode: impl FnOnce(&DisparityHeader, &[T], Vec<u8>) -> Option<Vec<u8>>,
    ) {
        if !self.output.matched() {
            self.subscriber = None;
            return;
        }
        if self.subscriber.is_none() {
            self.subscriber = OutputSubscriber::open(node, stream, self.kind).ok();
        }
        if let Some(sample) = self.subscriber.as_ref().and_then(OutputSubscriber::newest)
            && let Some(buffer) = encode(sample.user_header(), sample.payload(), pool.get())
        {
            self.output.put(pool.bytes(buffer), counters);
        }
    }
}

/// The first `count` values of `values`, or `None` when it holds fewer (or `count` is 0).
fn leading<T>(values: &[T], count: usize) -> Option<&[T]> {
    values.get(..count).filter(|v| !v.is_empty())
}

/// The publishers of a calibrated stream, declared on its first calibrated answer.
pub(super) struct CalibratedOutputs {
    depth: Relay<f32>,
    points: Relay<f32>,
    left_image: Relay<u8>,
    depth_mm_plain: Option<Relay<u16>>,
    camera_info: Output,
}

impl CalibratedOutputs {
    pub(super) fn new(
        depth: Output,
        points: Output,
        camera_info: Output,
        left_image: Output,
        depth_mm_plain: Option<Output>,
    ) -> Self {
        Self {
            depth: Relay::new(depth, ImageOutput::Depth),
            points: Relay::new(points, ImageOutput::Points),
            left_image: Relay::new(left_image, ImageOutput::RectifiedLeft),
            depth_mm_plain: depth_mm_plain.map(|o| Relay::new(o, ImageOutput::DepthMm)),
            camera_info,
        }
    }

    /// Closes every output's service subscriber (they belong to the node they were opened
    /// with); the next matched answer opens them again.
    pub(super) fn close_subscribers(&mut self) {
        self.depth.subscriber = None;
        self.points.subscriber = None;
        self.left_image.subscriber = None;
        if let Some(depth_mm) = self.depth_mm_plain.as_mut() {
            depth_mm.subscriber = None;
        }
    }

    /// Publishes the outputs of `answer` that a remote subscriber wants: the camera info from
    /// the answer's header, the others from their newest samples; the rectified left image as
    /// `color_encoding` when it has 3 bytes a pixel, else as mono8.
    pub(super) fn publish(
        &mut self,
        node: &iceoryx2::node::Node<iox::Service>,
        answer: &Answer<'_>,
        pool: &BufferPool,
        counters: &StreamCounters,
        color_encoding: &str,
    ) {
        let frame_id = answer.frame_id;
        if self.camera_info.matched() {
            let mut wr = CdrWriter::with_buffer(pool.get());
            msgs::write_camera_info(
                &mut wr,
                answer.stamp,
                frame_id,
                &rectified_camera_info(answer.header),
            );
            self.camera_info.put(pool.bytes(wr.take()), counters);
        }
        let stream = answer.stream;
        self.depth
            .relay(node, stream, pool, counters, |sh, values, buf| {
                let depth = leading(values, sh.width as usize * sh.height as usize)?;
                let mut wr = CdrWriter::with_buffer(buf);
                let stamp = answer.stamp_of(sh);
                msgs::write_image_f32(&mut wr, stamp, frame_id, sh.width, sh.height, depth);
                Some(wr.take())
            });
        self.points
            .relay(node, stream, pool, counters, |sh, values, buf| {
                let points = leading(values, 4 * sh.width as usize * sh.height as usize)?;
                let mut wr = CdrWriter::with_buffer(buf);
                let stamp = answer.stamp_of(sh);
                msgs::write_point_cloud_xyzrgb(
                    &mut wr, stamp, frame_id, sh.width, sh.height, points,
                );
                Some(wr.take())
            });
        self.left_image
            .relay(node, stream, pool, counters, |sh, bytes, buf| {
                let pixels = sh.width as usize * sh.height as usize;
                // The sample holds the image in the frame's format: 1 or 3 bytes a pixel.
                let (encoding, bytes_per_pixel) = if bytes.len() >= 3 * pixels {
                    (color_encoding, 3)
                } else {
                    ("mono8", 1)
                };
                let image = leading(bytes, bytes_per_pixel * pixels)?;
                let mut wr = CdrWriter::with_buffer(buf);
                let step = sh.width * bytes_per_pixel as u32;
                let stamp = answer.stamp_of(sh);
                msgs::write_image_u8(
                    &mut wr, stamp, frame_id, sh.width, sh.height, encoding, step, image,
                );
                Some(wr.take())
            });
        if let Some(depth_mm) = self.depth_mm_plain.as_mut() {
            depth_mm.relay(node, stream, pool, counters, |sh, values, mut buf| {
                let depth = leading(values, sh.width as usize * sh.height as usize)?;
                let info = MapInfo {
                    width: sh.width,
                    height: sh.height,
                    sequence: sh.sequence,
                    stamp_nanos: answer.stamp_of(sh).nanos(),
                    counts_per_unit: 1.0,
                    ..*answer.map_info
                };
                compact::encode_u16_map(&mut buf, &info, depth);
                Some(buf)
            });
        }
    }
}

/// The rectified left camera of an answer as a `sensor_msgs/CameraInfo`: no distortion, an
/// identity rectification, and K and P from the header's fx, fy, cx, cy.
fn rectified_camera_info(h: &DisparityHeader) -> CameraInfo {
    let (fx, fy, cx, cy) = (
        f64::from(h.fx_px),
        f64::from(h.fy_px),
        f64::from(h.cx_px),
        f64::from(h.cy_px),
    );
    CameraInfo {
        height: h.height,
        width: h.width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        binning_x: 0,
        binning_y: 0,
        roi: Roi::default(),
    }
}
