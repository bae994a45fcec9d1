//! What a stream publishes besides disparity: the confidence (every stream), and for a
//! calibrated stream the rectification of raw frames, depth, depth in millimetres, the point
//! cloud and the rectified left image, each on its own service and computed only while that
//! service has a subscriber (docs/protocol.md).
//!
//! A [`CalibratedOutputs`] belongs to one stream's worker. It keeps the rectification plans of
//! the last two frame layouts it met (a camera may change size or switch between raw and
//! rectified frames) and the buffers of the rectified pair, so a frame allocates nothing once
//! its layout has been seen.

use std::sync::Arc;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubService;
use rayon::prelude::*;
use scv_client::ipc::{self, IpcError, Open, StreamQos};
use scv_client::protocol::{
    DisparityHeader, FLAG_RAW, FrameError, FrameGeometry, FrameHeader, ImageOutput, StreamName,
};
use scv_kernels::reproject::Reprojection;
use scv_kernels::{Engine, ImageRef, PixelFormat};

use crate::calibration::{CalibrationError, Rig, StereoCalibration};
use crate::rectify::Rectifier;
use crate::service::Ipc;

/// Rows per band when depth and points are split over the engine's pool.
const BAND_ROWS: usize = 32;

/// Frame layouts whose rectification plans are kept.
const KEPT_LAYOUTS: usize = 2;

/// A stream's calibration, checked, with its reprojection.
#[derive(Debug, Clone)]
pub struct StreamCalibration {
    pub calibration: StereoCalibration,
    pub rig: Rig,
    pub reprojection: Reprojection,
}

impl StreamCalibration {
    pub fn new(calibration: StereoCalibration) -> Result<Self, CalibrationError> {
        let reprojection = calibration.reprojection()?;
        Ok(Self {
            rig: calibration.rig(),
            reprojection,
            calibration,
        })
    }

    /// The frame-level checks of a calibrated (or not) stream: a raw frame needs a
    /// calibration, and a calibration that names an image size takes only frames of it.
    pub fn check_frame(
        calibration: Option<&Self>,
        stream: &StreamName,
        header: &FrameHeader,
    ) -> Result<(), FrameError> {
        match calibration {
            None if header.flags & FLAG_RAW != 0 => Err(FrameError::RawWithoutCalibration {
                stream: stream.to_string(),
            }),
            None => Ok(()),
            Some(c) => match c.calibration.image_size {
                Some((w, h)) if (w, h) != (header.width as usize, header.height as usize) => {
                    Err(FrameError::CalibrationSize {
                        stream: stream.to_string(),
                        calibration: c.calibration.path.display().to_string(),
                        width: header.width,
                        height: header.height,
                        calibrated_width: w as u32,
                        calibrated_height: h as u32,
                    })
                }
                _ => Ok(()),
            },
        }
    }
}

/// Why a calibrated output could not be made (the frame's disparity is still published).
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("cannot rectify the frame: {0}")]
    Rectify(String),
    #[error("cannot compute {output}: {reason}")]
    Compute {
        output: &'static str,
        reason: String,
    },
    #[error(transparent)]
    Ipc(#[from] IpcError),
}

/// One output's service and publisher. The publisher, and with it the shared memory its
/// samples live in, is made when the service first has a subscriber (sized for that frame), so
/// an output nobody reads costs no memory either.
struct Port<T: scv_client::shm::Plain> {
    output: ImageOutput,
    service: PubSubService<Ipc, [T], DisparityHeader>,
    publisher: std::cell::OnceCell<Publisher<Ipc, [T], DisparityHeader>>,
}

impl<T: scv_client::shm::Plain> Port<T> {
    fn create(
        node: &Node<Ipc>,
        stream: &StreamName,
        output: ImageOutput,
        qos: &StreamQos,
    ) -> Result<Self, IpcError> {
        let service = ipc::output_service::<Ipc, T>(node, stream, output, Open::CreateWith(qos))?;
        Ok(Self {
            output,
            service,
            publisher: std::cell::OnceCell::new(),
        })
    }

    fn publisher(
        &self,
        stream: &StreamName,
        elements: usize,
    ) -> Result<&Publisher<Ipc, [T], DisparityHeader>, IpcError> {
        if let Some(p) = self.publisher.get() {
            return Ok(p);
        }
        let publisher = self
            .service
            .publisher_builder()
            .initial_max_slice_len(elements.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| IpcError::Port {
                port: "publisher",
                service: stream.output_service(self.output),
                details: format!("{e:?}"),
            })?;
        Ok(self.publisher.get_or_init(|| publisher))
    }

    fn wanted(&self) -> bool {
        self.service.dynamic_config().number_of_subscribers() > 0
    }

    /// Loans `elements` values, lets `fill` write them, and sends the sample with `header`.
    fn publish(
        &self,
        stream: &StreamName,
        elements: usize,
        header: &DisparityHeader,
        fill: impl FnOnce(&mut [T]) -> Result<(), String>,
    ) -> Result<(), OutputError> {
        let publisher = self.publisher(stream, elements)?;
        let mut sample = ipc::loan_output(publisher, stream, self.output, elements)?;
        fill(sample.payload_mut()).map_err(|reason| OutputError::Compute {
            output: self.output.name(),
            reason,
        })?;
        *sample.user_header_mut() = *header;
        sample.send().map_err(|e| {
            OutputError::Ipc(IpcError::Port {
                port: "publisher",
                service: stream.output_service(self.output),
                details: format!("{e:?}"),
            })
        })?;
        Ok(())
    }
}

/// A stream's confidence service and the buffers of its last frame.
pub struct ConfidenceOutput {
    stream: StreamName,
    port: Port<f32>,
    /// The confidence of the last frame [`ConfidenceOutput::compute`] rated.
    values: Vec<f32>,
    /// That frame's disparity with the pixels under the threshold set to NaN.
    masked: Vec<f32>,
}

impl ConfidenceOutput {
    /// Creates the confidence service of `stream`.
    pub fn create(
        node: &Node<Ipc>,
        stream: &StreamName,
        qos: &StreamQos,
    ) -> Result<Self, IpcError> {
        Ok(Self {
            stream: stream.clone(),
            port: Port::create(node, stream, ImageOutput::Confidence, qos)?,
            values: Vec::new(),
            masked: Vec::new(),
        })
    }

    /// Whether the service has a subscriber now.
    pub fn wanted(&self) -> bool {
        self.port.wanted()
    }

    /// Rates `disparity`, the engine's answer to the frame it just ran (`width x height`).
    pub fn compute(
        &mut self,
        engine: &mut Engine,
        disparity: &[f32],
        width: usize,
        height: usize,
    ) -> Result<(), OutputError> {
        self.values.resize(disparity.len(), 0.0);
        if self.values.capacity() > 8 * self.values.len() + 1024 {
            self.values.shrink_to_fit(); // after a much larger frame
        }
        engine
            .confidence(disparity, width, height, &mut self.values)
            .map_err(|e| OutputError::Compute {
                output: ImageOutput::Confidence.name(),
                reason: e.to_string(),
            })
    }

    /// `disparity` (the frame [`Self::compute`] rated) with NaN where the confidence is below
    /// `min_confidence`: what depth and points are computed from under a threshold.
    pub fn masked(&mut self, disparity: &[f32], min_confidence: f32) -> &[f32] {
        self.masked.clear();
        self.masked.extend(
            disparity
                .iter()
                .zip(&self.values)
                .map(|(&d, &c)| if c >= min_confidence { d } else { f32::NAN }),
        );
        if self.masked.capacity() > 8 * self.masked.len() + 1024 {
            self.masked.shrink_to_fit();
        }
        &self.masked
    }

    /// Publishes the values of [`Self::compute`] with `header`.
    pub fn publish(&self, header: &DisparityHeader) -> Result<(), OutputError> {
        let values = &self.values;
        self.port
            .publish(&self.stream, values.len(), header, |out| {
                out.copy_from_slice(values);
                Ok(())
            })
    }
}

/// The key of a rectification plan: the raw frame's layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Layout {
    width: usize,
    height: usize,
    format: PixelFormat,
    row_stride_bytes: usize,
}

/// The rectified pair of the frame in hand and what the answer header says about it.
pub struct Prepared {
    /// The frame was raw and `left` / `right` of [`CalibratedOutputs`] hold its rectification.
    pub rectified: bool,
    /// The valid window: x, y, width, height.
    pub valid_window: (u32, u32, u32, u32),
}

/// The four output services of a calibrated stream.
pub struct OutputPorts {
    stream: StreamName,
    reprojection: Reprojection,
    depth: Port<f32>,
    depth_mm: Port<u16>,
    points: Port<f32>,
    rectified_left: Port<u8>,
}

/// A calibrated stream's outputs (see the module documentation).
pub struct CalibratedOutputs {
    calibration: Arc<StreamCalibration>,
    pub ports: OutputPorts,
    plans: Vec<(Layout, Rectifier)>,
    /// The rectified left and right images of a raw frame, tightly packed (the left also holds
    /// a packed copy of a rectified frame's left image whose rows are padded).
    pub left: Vec<u8>,
    pub right: Vec<u8>,
}

/// The left image of the frame in hand, tightly packed: the rectified one of a raw frame (in
/// `buffer`, from [`CalibratedOutputs::prepare`]), a rectified frame's own bytes where its rows
/// are packed, else a copy in `buffer`.
pub fn packed_left<'a>(
    buffer: &'a mut Vec<u8>,
    prepared: &Prepared,
    left: &ImageRef<'a>,
) -> &'a [u8] {
    if prepared.rectified {
        return buffer;
    }
    let row_bytes = left.width() * left.format().bytes_per_pixel();
    if left.row_stride_bytes() == row_bytes {
        return &left.bytes()[..row_bytes * left.height()];
    }
    buffer.clear();
    for row in left
        .bytes()
        .chunks(left.row_stride_bytes())
        .take(left.height())
    {
        buffer.extend_from_slice(&row[..row_bytes]);
    }
    buffer
}

/// The kernels' pixel format of a frame's wire pixel format (`scv_client` and `scv_kernels`
/// are independent crates: the daemon, above both, is where one becomes the other).
pub fn kernel_format(format: scv_client::protocol::PixelFormat) -> PixelFormat {
    match format {
        scv_client::protocol::PixelFormat::Rgb8 => PixelFormat::Rgb8,
        scv_client::protocol::PixelFormat::Bgr8 => PixelFormat::Bgr8,
        scv_client::protocol::PixelFormat::Gray8 => PixelFormat::Gray8,
    }
}

impl CalibratedOutputs {
    /// Creates the four output services of `stream`.
    pub fn create(
        node: &Node<Ipc>,
        stream: &StreamName,
        calibration: Arc<StreamCalibration>,
        qos: &StreamQos,
    ) -> Result<Self, IpcError> {
        Ok(Self {
            ports: OutputPorts {
                stream: stream.clone(),
                reprojection: calibration.reprojection,
                depth: Port::create(node, stream, ImageOutput::Depth, qos)?,
                depth_mm: Port::create(node, stream, ImageOutput::DepthMm, qos)?,
                points: Port::create(node, stream, ImageOutput::Points, qos)?,
                rectified_left: Port::create(node, stream, ImageOutput::RectifiedLeft, qos)?,
            },
            calibration,
            plans: Vec::new(),
            left: Vec::new(),
            right: Vec::new(),
        })
    }

    /// Fills the calibration fields of an answer header.
    pub fn describe(&self, header: &mut DisparityHeader) {
        let rig = &self.calibration.rig;
        header.fx_px = rig.fx_px as f32;
        header.fy_px = rig.fy_px as f32;
        header.cx_px = rig.cx_px as f32;
        header.cy_px = rig.cy_px as f32;
        header.right_cx_px = rig.right_cx_px as f32;
        header.baseline = rig.baseline_m as f32;
    }

    /// Rectifies a raw frame into [`Self::left`] and [`Self::right`] on the engine's pool (the
    /// maps of a layout not met before are built first); a rectified frame is left as it is.
    pub fn prepare(
        &mut self,
        engine: &Engine,
        header: &FrameHeader,
        geometry: &FrameGeometry,
        left: &ImageRef<'_>,
        right: &ImageRef<'_>,
    ) -> Result<Prepared, OutputError> {
        let (width, height) = (geometry.width as usize, geometry.height as usize);
        if header.flags & FLAG_RAW == 0 {
            return Ok(Prepared {
                rectified: false,
                valid_window: (0, 0, width as u32, height as u32),
            });
        }
        let layout = Layout {
            width,
            height,
            format: kernel_format(geometry.pixel_format),
            row_stride_bytes: geometry.row_stride_bytes as usize,
        };
        let index = match self.plans.iter().position(|(l, _)| *l == layout) {
            Some(i) => i,
            None => {
                let calibration = &self.calibration.calibration;
                let rectifier = Rectifier::new(
                    calibration,
                    width,
                    height,
                    layout.format,
                    layout.row_stride_bytes,
                    engine.isa(),
                )
                .map_err(|e| OutputError::Rectify(format!("{e:#}")))?;
                if self.plans.len() >= KEPT_LAYOUTS {
                    self.plans.remove(0);
                }
                self.plans.push((layout, rectifier));
                self.plans.len() - 1
            }
        };
        let bytes = width * height * layout.format.bytes_per_pixel();
        self.left.resize(bytes, 0);
        self.right.resize(bytes, 0);
        let rectifier = &self.plans[index].1;
        let window = rectifier.valid_window();
        let (lo, ro) = (&mut self.left, &mut self.right);
        engine
            .install(|| rectifier.run(left, right, lo, ro))
            .map_err(|e| OutputError::Rectify(format!("{e:#}")))?;
        Ok(Prepared {
            rectified: true,
            valid_window: window,
        })
    }
}

impl OutputPorts {
    /// The outputs that have a subscriber now, as [`DisparityHeader::outputs`] bits.
    pub fn wanted(&self) -> u32 {
        [
            (self.depth.wanted(), ImageOutput::Depth),
            (self.depth_mm.wanted(), ImageOutput::DepthMm),
            (self.points.wanted(), ImageOutput::Points),
            (self.rectified_left.wanted(), ImageOutput::RectifiedLeft),
        ]
        .into_iter()
        .filter(|(w, _)| *w)
        .fold(0, |bits, (_, o)| bits | o.bit())
    }

    /// Computes and publishes the outputs of `wanted` for a frame whose disparity is
    /// `disparity` and whose left (rectified) image is `left`, tightly packed in `format`
    /// ([`packed_left`]; unused, and may be empty, unless points or the rectified left
    /// image are wanted). Returns the bits of the outputs published; an output that fails is
    /// reported to `on_error` and the others are still published.
    #[expect(
        clippy::too_many_arguments,
        reason = "one frame's parts, each used once"
    )]
    pub fn publish(
        &self,
        engine: &Engine,
        wanted: u32,
        header: &DisparityHeader,
        disparity: &[f32],
        left: &[u8],
        format: PixelFormat,
        mut on_error: impl FnMut(&OutputError),
    ) -> u32 {
        let width = header.width as usize;
        let pixels = disparity.len();
        let reprojection = self.reprojection.with_isa(engine.isa());
        let stream = &self.stream;
        let mut published = 0;
        let mut note = |bit: u32, result: Result<(), OutputError>| match result {
            Ok(()) => published |= bit,
            Err(e) => on_error(&e),
        };
        if wanted & ImageOutput::Depth.bit() != 0 {
            let result = self.depth.publish(stream, pixels, header, |out| {
                engine.install(|| {
                    out.par_chunks_mut(width * BAND_ROWS)
                        .zip(disparity.par_chunks(width * BAND_ROWS))
                        .enumerate()
                        .try_for_each(|(band, (o, d))| {
                            reprojection.depth(d, width, band * BAND_ROWS, o)
                        })
                        .map_err(|e| e.to_string())
                })
            });
            note(ImageOutput::Depth.bit(), result);
        }
        if wanted & ImageOutput::DepthMm.bit() != 0 {
            let result = self.depth_mm.publish(stream, pixels, header, |out| {
                engine.install(|| {
                    out.par_chunks_mut(width * BAND_ROWS)
                        .zip(disparity.par_chunks(width * BAND_ROWS))
                        .enumerate()
                        .try_for_each(|(band, (o, d))| {
                            reprojection.depth_u16(d, width, band * BAND_ROWS, 1000.0, o)
                        })
                        .map_err(|e| e.to_string())
                })
            });
            note(ImageOutput::DepthMm.bit(), result);
        }
        let row_bytes = width * format.bytes_per_pixel();
        if wanted & ImageOutput::Points.bit() != 0 {
            let result = self.points.publish(stream, 4 * pixels, header, |out| {
                engine.install(|| {
                    out.par_chunks_mut(4 * width * BAND_ROWS)
                        .zip(disparity.par_chunks(width * BAND_ROWS))
                        .zip(left.par_chunks(row_bytes * BAND_ROWS))
                        .enumerate()
                        .try_for_each(|(band, ((o, d), colours))| {
                            reprojection.points_rgb(d, width, band * BAND_ROWS, colours, format, o)
                        })
                        .map_err(|e| e.to_string())
                })
            });
            note(ImageOutput::Points.bit(), result);
        }
        if wanted & ImageOutput::RectifiedLeft.bit() != 0 {
            let result = self
                .rectified_left
                .publish(stream, left.len(), header, |out| {
                    out.copy_from_slice(left);
                    Ok(())
                });
            note(ImageOutput::RectifiedLeft.bit(), result);
        }
        published
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calibration::CameraCalibration;
    use scv_kernels::rectify::{CameraModel, Distortion};

    fn calibration(image_size: Option<(usize, usize)>) -> StreamCalibration {
        let camera = CameraModel {
            fx_px: 500.0,
            fy_px: 500.0,
            cx_px: 320.0,
            cy_px: 240.0,
            distortion: Distortion::None,
        };
        let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let projection = |tx: f64| {
            [
                [500.0, 0.0, 320.0, tx],
                [0.0, 500.0, 240.0, 0.0],
                [0.0, 0.0, 1.0, 0.0],
            ]
        };
        StreamCalibration::new(StereoCalibration {
            path: "rig.yml".into(),
            image_size,
            left: CameraCalibration {
                camera,
                rectification: identity,
                projection: projection(0.0),
            },
            right: CameraCalibration {
                camera,
                rectification: identity,
                projection: projection(-50.0),
            },
        })
        .expect("a valid rig")
    }

    #[test]
    fn raw_frames_need_a_calibration_and_a_calibration_its_size() {
        let stream = StreamName::new("rig").expect("name");
        let frame = |flags: u32, width: u32, height: u32| FrameHeader {
            flags,
            width,
            height,
            ..FrameHeader::default()
        };
        let sized = calibration(Some((640, 480)));
        let any = calibration(None);
        assert!(
            StreamCalibration::check_frame(Some(&sized), &stream, &frame(FLAG_RAW, 640, 480))
                .is_ok()
        );
        assert!(StreamCalibration::check_frame(Some(&sized), &stream, &frame(0, 640, 480)).is_ok());
        assert!(
            StreamCalibration::check_frame(Some(&any), &stream, &frame(FLAG_RAW, 320, 200)).is_ok()
        );
        assert!(StreamCalibration::check_frame(None, &stream, &frame(0, 320, 200)).is_ok());
        for header in [frame(FLAG_RAW, 320, 240), frame(0, 320, 240)] {
            let e = StreamCalibration::check_frame(Some(&sized), &stream, &header)
                .expect_err("wrong size");
            assert_eq!(e.code(), 13);
            assert!(
                e.to_string().contains("is for 640x480 images")
                    && e.to_string().contains("rig.yml"),
                "{e}"
            );
        }
        let e = StreamCalibration::check_frame(None, &stream, &frame(FLAG_RAW, 320, 240))
            .expect_err("raw");
        assert_eq!(e.code(), 12);
        assert!(e.to_string().contains("--calibration rig=FILE"), "{e}");
        assert_eq!(sized.rig.baseline_m, 0.1);
    }
}
