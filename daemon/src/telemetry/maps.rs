//! The maps the logger derives from a frame's disparity (its u16 quantisation, the error map
//! against ground truth, depth in millimetres and the point cloud), the pinhole of the depth
//! image, the confidence of the answer, tensors of the internals and the JPEG of an input.

use rerun::datatypes::{TensorBuffer, TensorData};
use scv_kernels::jpeg::JpegEncoder;
use scv_kernels::maps::MapKernels;
use scv_kernels::{ImageRef, PixelFormat};

use super::priority::{PAUSE_EVERY_VALUES, pause};
use super::record::Calibration;

/// Why an input image could not be JPEG-encoded.
#[derive(Debug, thiserror::Error)]
pub(super) enum JpegError {
    #[error(transparent)]
    Image(#[from] scv_kernels::ImageError),
    #[error(transparent)]
    Encode(#[from] scv_kernels::jpeg::JpegError),
}

/// Disparity is quantised to u16 with this many steps per pixel (KITTI's convention).
pub(super) const DISPARITY_STEPS_PER_PX: f32 = 256.0;
/// Depth is quantised to u16 millimetres.
///
/// Depth ranges (`with_depth_range`) are in these stored units, not in pixels or metres.
pub(super) const DEPTH_STEPS_PER_METER: f32 = 1000.0;
/// The error map is quantised to u8 with this many steps per pixel: 1/16 px
/// up to 15.94 px (larger errors saturate there, beyond the colour range).
pub(super) const ERROR_STEPS_PER_PX: f32 = 16.0;
/// An error above this many pixels counts as "bad" in the `bad2_percent` series.
pub(super) const BAD_THRESHOLD_PX: f32 = 2.0;
/// Every n-th pixel (in x and y) becomes a point of the colour point cloud.
pub(super) const POINT_STRIDE: usize = 4;

pub(super) fn dim_u32(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

pub(super) fn dim_u64(n: usize) -> u64 {
    u64::try_from(n).unwrap_or(u64::MAX)
}

/// An f16 tensor of f32 values.
///
/// The internals are logged as f16 (3 significant digits; quarter-resolution
/// disparities to 1/32 px below 64 px): half the bytes for Rerun to encode
/// and LZ4-compress, which on these incompressible floats was most of an
/// internals frame's cost. The confidence map is computed from the f32 costs.
pub(super) fn tensor(dims: [usize; 3], values: &[f32], names: [&str; 3]) -> TensorData {
    TensorData::new(
        dims.map(dim_u64).to_vec(),
        TensorBuffer::F16(to_f16(values).into()),
    )
    .with_dim_names(names)
}

/// f32 -> f16, with F16C when the CPU has it (`half` detects it at run time).
pub(super) fn to_f16(values: &[f32]) -> Vec<half::f16> {
    use half::slice::HalfFloatSliceExt as _;
    let mut out = vec![half::f16::ZERO; values.len()];
    out.as_mut_slice().convert_from_f32_slice(values);
    out
}

/// The depth image a frame's maps include: every `stride`-th pixel, `focal_baseline` (focal
/// length in pixels times baseline in metres) over the disparity.
#[derive(Clone, Copy)]
pub(super) struct DepthRequest {
    pub stride: usize,
    pub focal_baseline: f32,
    /// `cx − right_cx` of the rectified rig: depth is `focal_baseline / (d − offset)`.
    pub disparity_offset_px: f32,
}

/// An error map in 1/16 px and `(mean error, fraction above 2 px)` over its valid pixels
/// ([`error_map`]).
#[cfg(test)]
pub(super) type ErrorMap = (Vec<u8>, Option<(f64, f64)>);

/// The maps of one frame's disparity, each when asked for (else empty or `None`): its
/// quantisation to u16 in 1/256 px (`MapKernels::quantize_u16`: non-finite and negative values
/// become 0, large ones saturate), the error map and its statistics against a ground truth,
/// and a depth image.
#[cfg(test)]
pub(super) struct FrameMaps {
    pub disparity: Vec<u16>,
    pub error: Option<ErrorMap>,
    pub depth: Option<Vec<u16>>,
}

/// [`FrameMaps`] of a `width`-wide disparity map (the quantised disparity if `quantize`, the
/// error map against `truth`, the depth of `depth`), through [`frame_maps_into`].
#[cfg(test)]
pub(super) fn frame_maps(
    maps: &MapKernels,
    disparity: &[f32],
    width: usize,
    quantize: bool,
    truth: Option<&[f32]>,
    depth: Option<DepthRequest>,
) -> FrameMaps {
    let width = width.max(1);
    let height = disparity.len() / width;
    let n = height * width;
    let truth = truth.filter(|gt| gt.len() >= n);
    let depth_len = depth.map_or(0, |d| depth_len(width, height, d.stride));
    let mut quantized = if quantize { vec![0u16; n] } else { Vec::new() };
    let mut error = truth.map(|_| vec![0u8; n]);
    let mut depth_mm = depth.map(|_| vec![0u16; depth_len]);
    let rows = MapRows {
        quantized: quantize.then_some(quantized.as_mut_slice()),
        error: error.as_deref_mut(),
        depth: depth_mm.as_deref_mut(),
    };
    let stats = frame_maps_into(maps, disparity, width, truth, depth, rows);
    FrameMaps {
        disparity: quantized,
        error: error.map(|e| (e, stats)),
        depth: depth_mm,
    }
}

/// Values of the depth image of a `width x height` disparity map at `stride`.
pub(super) fn depth_len(width: usize, height: usize, stride: usize) -> usize {
    let stride = stride.max(1);
    width.div_ceil(stride) * height.div_ceil(stride)
}

/// Where [`frame_maps_into`] writes each map it is asked for: the quantised disparity and
/// the error map with one value per disparity value, the depth image with
/// [`depth_len`] values. A map of another length is left as it is.
pub(super) struct MapRows<'a> {
    pub quantized: Option<&'a mut [u16]>,
    pub error: Option<&'a mut [u8]>,
    pub depth: Option<&'a mut [u16]>,
}

/// Writes the maps of a `width`-wide disparity map into `rows` (the error map against
/// `truth`, the depth image of `depth`) in one pass of pieces of rows (a multiple of the depth
/// stride), each read from memory once for all the maps while it is in cache, with a
/// [`pause`] after each piece: the same values as the whole-map kernels. Returns the error
/// map's statistics when it was written.
pub(super) fn frame_maps_into(
    maps: &MapKernels,
    disparity: &[f32],
    width: usize,
    truth: Option<&[f32]>,
    depth: Option<DepthRequest>,
    rows: MapRows<'_>,
) -> Option<(f64, f64)> {
    let width = width.max(1);
    let height = disparity.len() / width;
    let disparity = &disparity[..height * width];
    let n = disparity.len();
    let truth = truth.filter(|gt| gt.len() >= n);
    let stride = depth.map_or(1, |d| d.stride.max(1));
    let depth_width = width.div_ceil(stride);
    let mut quantized = rows.quantized.filter(|q| q.len() == n);
    let mut error = rows.error.filter(|e| e.len() == n && truth.is_some());
    let mut depth_mm = rows
        .depth
        .filter(|d| depth.is_some() && d.len() == depth_len(width, height, stride));
    let wrote_error = error.is_some();
    let mut sums = scv_kernels::maps::ErrorSums::default();
    let rows_per_piece = (PAUSE_EVERY_VALUES / width / stride).max(1) * stride;
    let piece = rows_per_piece * width;
    for (index, rows) in disparity.chunks(piece).enumerate() {
        let start = index * piece;
        let range = start..start + rows.len();
        // Equal lengths (and whole rows for depth): all the kernels check.
        if let Some(quantized) = quantized.as_deref_mut() {
            maps.quantize_u16(rows, DISPARITY_STEPS_PER_PX, &mut quantized[range.clone()])
                .ok();
        }
        if let (Some(error), Some(gt)) = (error.as_deref_mut(), truth)
            && let Ok(part) = maps.error_u8(
                rows,
                &gt[range.clone()],
                ERROR_STEPS_PER_PX,
                BAD_THRESHOLD_PX,
                &mut error[range],
            )
        {
            sums += part;
        }
        if let (Some(out), Some(request)) = (depth_mm.as_deref_mut(), depth) {
            let out_start = index * (rows_per_piece / stride) * depth_width;
            let out_rows = rows.len() / width;
            let out_len = out_rows.div_ceil(stride) * depth_width;
            maps.depth_u16(
                rows,
                width,
                stride,
                request.focal_baseline,
                request.disparity_offset_px,
                DEPTH_STEPS_PER_METER,
                &mut out[out_start..out_start + out_len],
            )
            .ok();
        }
        pause();
    }
    wrote_error.then(|| sums.mean_and_bad_fraction()).flatten()
}

/// An image buffer for Rerun made from `values` without a copy (their bytes are the host's,
/// little-endian on every target the daemon builds for).
pub(super) fn blob<T: rerun::external::arrow::datatypes::ArrowNativeType>(
    values: Vec<T>,
) -> rerun::datatypes::Blob {
    rerun::external::arrow::buffer::Buffer::from_vec(values).into()
}

/// Depth in millimetres of every `stride`-th pixel in x and y of a `width`-wide disparity map,
/// `focal_baseline / (d − disparity_offset_px)` (`MapKernels::depth_u16`; 0 is unknown),
/// through [`frame_maps_into`].
pub(super) fn depth_image(
    maps: &MapKernels,
    disparity: &[f32],
    width: usize,
    stride: usize,
    focal_baseline: f32,
    disparity_offset_px: f32,
) -> Vec<u16> {
    if width == 0 {
        return Vec::new();
    }
    let request = DepthRequest {
        stride,
        focal_baseline,
        disparity_offset_px,
    };
    let mut depth = vec![0u16; depth_len(width, disparity.len() / width, stride)];
    let rows = MapRows {
        quantized: None,
        error: None,
        depth: Some(&mut depth),
    };
    frame_maps_into(maps, disparity, width, None, Some(request), rows);
    depth
}

/// The camera of the depth image: the full-resolution pinhole scaled to the
/// image that keeps every `stride`-th pixel (pixel `i` of it is pixel
/// `stride·i` of the full image, so rays through pixel centres agree).
#[expect(clippy::cast_precision_loss, reason = "image sizes are small")]
pub(super) fn depth_pinhole(
    calibration: &Calibration,
    stride: usize,
    depth_width: usize,
    depth_height: usize,
) -> rerun::Pinhole {
    let s = stride.max(1) as f32;
    let f = calibration.focal_length_px / s;
    // Full-resolution centre of pixel stride·i is stride·i + 0.5; here it is i + 0.5.
    let offset = 0.5 - 0.5 / s;
    let [cx, cy] = calibration.principal_point_px;
    rerun::Pinhole::from_focal_length_and_resolution(
        [f, f],
        [depth_width as f32, depth_height as f32],
    )
    .with_principal_point([cx / s + offset, cy / s + offset])
    .with_image_plane_distance(1.0)
}

/// `|d − gt|` in 1/16 px as u8 (saturating at 255 = 15.94 px), where the ground truth
/// is valid (finite, ≥ 0; otherwise 0), and `(mean error, fraction above
/// 2 px)` over the valid pixels (`MapKernels::error_u8`), over the values both maps have,
/// through [`frame_maps_into`].
#[cfg(test)]
pub(super) fn error_map(maps: &MapKernels, disparity: &[f32], gt: &[f32]) -> ErrorMap {
    let n = disparity.len().min(gt.len());
    // Width 1: the rules are per pixel, and rows of one value are cut into the usual pieces.
    frame_maps(maps, &disparity[..n], 1, false, Some(&gt[..n]), None)
        .error
        .unwrap_or_default()
}

/// The answer's confidence on the quarter grid (`scv_kernels::confidence`): per pixel, the
/// softmax mass of the K kept candidates (`costs`, `disparities`: `[K, pixels]`) within the
/// confidence radius of `answer` (`[pixels]`, quarter pixels: the last iteration's disparity).
/// Pixels without a candidate or an answer get 0.
pub(super) fn answer_confidence(
    k: usize,
    pixels: usize,
    costs: &[f32],
    disparities: &[f32],
    answer: &[f32],
) -> Vec<f32> {
    let mut cost = vec![0.0; k];
    let mut disparity = vec![0.0; k];
    (0..pixels)
        .map(|p| {
            for i in 0..k {
                let (Some(&c), Some(&d)) =
                    (costs.get(i * pixels + p), disparities.get(i * pixels + p))
                else {
                    return 0.0;
                };
                cost[i] = c;
                disparity[i] = d;
            }
            let d = answer.get(p).copied().unwrap_or(f32::NAN);
            scv_kernels::confidence::quarter_pixel_confidence(&cost, &disparity, d)
        })
        .collect()
}

/// The pixels of a depth image that keeps every `POINT_STRIDE`-th pixel of a `width`-wide
/// frame ([`depth_image`], millimetres, 0 unknown), back-projected into the left camera (RDF,
/// metres) and coloured from the left image.
pub(super) fn point_cloud(
    depth_mm: &[u16],
    width: usize,
    calibration: &Calibration,
    pixels: &[u8],
    format: PixelFormat,
) -> (Vec<[f32; 3]>, Vec<rerun::Color>) {
    let f = calibration.focal_length_px;
    let [cx, cy] = calibration.principal_point_px;
    let channels = format.bytes_per_pixel();
    let kept_width = width.div_ceil(POINT_STRIDE).max(1);
    let mut positions = Vec::new();
    let mut colors = Vec::new();
    for (k, &mm) in depth_mm.iter().enumerate() {
        if mm == 0 {
            continue;
        }
        let (x, y) = (k % kept_width * POINT_STRIDE, k / kept_width * POINT_STRIDE);
        let i = y * width + x;
        let z = f32::from(mm) / DEPTH_STEPS_PER_METER;
        #[expect(clippy::cast_precision_loss, reason = "image coordinates are small")]
        let (u, v) = (x as f32, y as f32);
        positions.push([(u - cx) * z / f, (v - cy) * z / f, z]);
        let px = pixels.get(i * channels..(i + 1) * channels).unwrap_or(&[]);
        colors.push(match (format, px) {
            (PixelFormat::Rgb8, &[r, g, b]) => rerun::Color::from_rgb(r, g, b),
            (PixelFormat::Bgr8, &[b, g, r]) => rerun::Color::from_rgb(r, g, b),
            (PixelFormat::Gray8, &[l]) => rerun::Color::from_rgb(l, l, l),
            _ => rerun::Color::from_rgb(128, 128, 128),
        });
    }
    (positions, colors)
}

/// JPEG bytes of a packed 8-bit image (`scv_kernels::jpeg`): grey as one channel, colour as
/// YCbCr 4:2:0 (the usual camera and video subsampling).
pub(super) fn encode_jpeg(
    encoder: &mut JpegEncoder,
    data: &[u8],
    width: usize,
    height: usize,
    format: PixelFormat,
    out: &mut Vec<u8>,
) -> Result<(), JpegError> {
    let row_bytes = width.saturating_mul(format.bytes_per_pixel());
    let image = ImageRef::new(data, width, height, row_bytes, format)?;
    encoder.encode_pausing(image, out, pause)?;
    Ok(())
}
