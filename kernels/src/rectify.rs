//! Stereo rectification: the undistort-and-rectify map of one camera and the fixed-point
//! bilinear remap that applies it to 8-bit images.
//!
//! The map follows OpenCV's `initUndistortRectifyMap` (and `cv::fisheye::initUndistortRectifyMap`
//! for the equidistant model) to the bit where the arithmetic allows: for each pixel `(u, v)` of
//! the rectified image, `(x, y, w) = (P·R)⁻¹ (u, v, 1)`, the normalised point `(x/w, y/w)` is
//! distorted by the camera's model and projected with its camera matrix; the result is the
//! source position, kept as f32 like OpenCV's `CV_32FC1` maps.
//!
//! [`RemapPlan`] turns a map into the fixed-point form OpenCV's `remap` (INTER_LINEAR, a constant
//! zero border) interpolates with: the source position rounded to 1/32 pixel, four weights that
//! sum to 2^15, `out = (Σ wᵢ·tapᵢ + 2^14) >> 15`, taps outside the source image reading 0. A plan
//! is made for one pixel layout and row stride; remapping a frame is then one pass over the plan,
//! row by row, on the caller's threads, with the ISA's kernel.

use crate::{ImageRef, Isa, PixelFormat};

/// Fractional bits of a remap position (OpenCV's `INTER_BITS`).
pub const REMAP_FRACTION_BITS: u32 = 5;
/// Bits of the remap weights (OpenCV's `INTER_REMAP_COEF_BITS`): they sum to `1 << 15`.
pub const REMAP_WEIGHT_BITS: u32 = 15;
/// The largest side, in pixels, of a source or rectified image.
pub const MAX_RECTIFY_SIDE_PX: usize = 16_384;

/// Why a rectification map or plan could not be made, or a remap run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RectifyError {
    #[error("the {what} image is {width}x{height}; each side must be 2 to {max} pixels")]
    Size {
        what: &'static str,
        width: usize,
        height: usize,
        max: usize,
    },
    #[error("the {what} is not finite or is singular: {detail}")]
    Matrix { what: &'static str, detail: String },
    #[error(
        "the camera matrix has focal lengths fx = {fx}, fy = {fy}; both must be finite and positive"
    )]
    Focal { fx: f64, fy: f64 },
    #[error("distortion coefficient {index} is {value}, which is not finite")]
    Distortion { index: usize, value: f64 },
    #[error(
        "the frame is {found_width}x{found_height} {found_format:?} with a row stride of \
         {found_stride} bytes, but the remap plan was made for {width}x{height} {format:?} with \
         a row stride of {stride} bytes"
    )]
    FrameMismatch {
        found_width: usize,
        found_height: usize,
        found_format: PixelFormat,
        found_stride: usize,
        width: usize,
        height: usize,
        format: PixelFormat,
        stride: usize,
    },
    #[error(
        "the output holds {found} bytes, but rows {rows:?} of the rectified image need {expected}"
    )]
    Output {
        rows: std::ops::Range<usize>,
        expected: usize,
        found: usize,
    },
}

/// A lens model: how a normalised point `(x, y)` (on the plane z = 1) moves on the sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    /// A pinhole without distortion.
    None,
    /// OpenCV's radial-tangential model `(k1, k2, p1, p2, k3, k4, k5, k6)`: ROS's `plumb_bob`
    /// (five coefficients, the rest 0) and `rational_polynomial` (eight).
    RadialTangential([f64; 8]),
    /// The equidistant fisheye model `(k1, k2, k3, k4)` of `cv::fisheye` (ROS's `equidistant`).
    Equidistant([f64; 4]),
}

impl Distortion {
    fn coefficients(&self) -> &[f64] {
        match self {
            Self::None => &[],
            Self::RadialTangential(k) => k,
            Self::Equidistant(k) => k,
        }
    }

    fn check(&self) -> Result<(), RectifyError> {
        match self
            .coefficients()
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            Some((index, &value)) => Err(RectifyError::Distortion { index, value }),
            None => Ok(()),
        }
    }

    /// The distorted normalised position of the normalised point `(x, y)`.
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        match *self {
            Self::None => (x, y),
            Self::RadialTangential([k1, k2, p1, p2, k3, k4, k5, k6]) => {
                let (x2, y2) = (x * x, y * y);
                let r2 = x2 + y2;
                let xy2 = 2.0 * x * y;
                let kr = (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
                    / (1.0 + ((k6 * r2 + k5) * r2 + k4) * r2);
                (
                    x * kr + p1 * xy2 + p2 * (r2 + 2.0 * x2),
                    y * kr + p1 * (r2 + 2.0 * y2) + p2 * xy2,
                )
            }
            Self::Equidistant([k1, k2, k3, k4]) => {
                let r = (x * x + y * y).sqrt();
                let theta = r.atan();
                let t2 = theta * theta;
                let t4 = t2 * t2;
                let t6 = t4 * t2;
                let t8 = t4 * t4;
                let theta_d = theta * (1.0 + k1 * t2 + k2 * t4 + k3 * t6 + k4 * t8);
                let scale = if r == 0.0 { 1.0 } else { theta_d / r };
                (x * scale, y * scale)
            }
        }
    }
}

/// One camera's intrinsics: focal lengths and principal point in pixels, and its lens model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraModel {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub distortion: Distortion,
}

impl CameraModel {
    fn check(&self) -> Result<(), RectifyError> {
        let focal_ok = |f: f64| f.is_finite() && f > 0.0;
        if !focal_ok(self.fx_px) || !focal_ok(self.fy_px) {
            return Err(RectifyError::Focal {
                fx: self.fx_px,
                fy: self.fy_px,
            });
        }
        if !self.cx_px.is_finite() || !self.cy_px.is_finite() {
            return Err(RectifyError::Matrix {
                what: "camera matrix",
                detail: format!("principal point ({}, {})", self.cx_px, self.cy_px),
            });
        }
        self.distortion.check()
    }
}

/// A 3x3 matrix, row-major.
pub type Mat3 = [[f64; 3]; 3];

fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut c = [[0.0; 3]; 3];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// The inverse of `m`, or `None` if it is singular or not finite.
pub fn invert3(m: &Mat3) -> Option<Mat3> {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    let scale = m.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
    if !det.is_finite() || scale == 0.0 || det.abs() <= 1e-12 * scale * scale * scale {
        return None;
    }
    let d = 1.0 / det;
    Some([
        [
            (m[1][1] * m[2][2] - m[1][2] * m[2][1]) * d,
            (m[0][2] * m[2][1] - m[0][1] * m[2][2]) * d,
            (m[0][1] * m[1][2] - m[0][2] * m[1][1]) * d,
        ],
        [
            (m[1][2] * m[2][0] - m[1][0] * m[2][2]) * d,
            (m[0][0] * m[2][2] - m[0][2] * m[2][0]) * d,
            (m[0][2] * m[1][0] - m[0][0] * m[1][2]) * d,
        ],
        [
            (m[1][0] * m[2][1] - m[1][1] * m[2][0]) * d,
            (m[0][1] * m[2][0] - m[0][0] * m[2][1]) * d,
            (m[0][0] * m[1][1] - m[0][1] * m[1][0]) * d,
        ],
    ])
}

fn check_size(what: &'static str, width: usize, height: usize) -> Result<(), RectifyError> {
    let ok = |s: usize| (2..=MAX_RECTIFY_SIDE_PX).contains(&s);
    if ok(width) && ok(height) {
        Ok(())
    } else {
        Err(RectifyError::Size {
            what,
            width,
            height,
            max: MAX_RECTIFY_SIDE_PX,
        })
    }
}

/// The source position of every pixel of a rectified image (OpenCV's pair of `CV_32FC1` maps).
#[derive(Debug, Clone, PartialEq)]
pub struct RectifyMap {
    source_width: usize,
    source_height: usize,
    width: usize,
    height: usize,
    /// Source x of each rectified pixel, row by row, pixels.
    map_x: Vec<f32>,
    /// Source y of each rectified pixel, pixels.
    map_y: Vec<f32>,
}

impl RectifyMap {
    /// The map of a camera `camera` whose images are `source_width x source_height`, rotated by
    /// `rectification` (R1 or R2 of `stereoRectify`) and projected by `projection` (the left
    /// 3x3 of P1 or P2) into a `width x height` rectified image.
    pub fn new(
        camera: &CameraModel,
        rectification: &Mat3,
        projection: &Mat3,
        (source_width, source_height): (usize, usize),
        (width, height): (usize, usize),
    ) -> Result<Self, RectifyError> {
        check_size("source", source_width, source_height)?;
        check_size("rectified", width, height)?;
        camera.check()?;
        let pr = mat_mul(projection, rectification);
        let ir = invert3(&pr).ok_or_else(|| RectifyError::Matrix {
            what: "product of the projection and rectification matrices",
            detail: format!("{pr:?}"),
        })?;
        let mut map_x = vec![0f32; width * height];
        let mut map_y = vec![0f32; width * height];
        let CameraModel {
            fx_px: fx,
            fy_px: fy,
            cx_px: cx,
            cy_px: cy,
            distortion,
        } = *camera;
        for v in 0..height {
            let vf = v as f64;
            let mut px = vf * ir[0][1] + ir[0][2];
            let mut py = vf * ir[1][1] + ir[1][2];
            let mut pw = vf * ir[2][1] + ir[2][2];
            let row = v * width..(v + 1) * width;
            for (mx, my) in map_x[row.clone()].iter_mut().zip(&mut map_y[row]) {
                let (x, y) = match distortion {
                    // cv::fisheye divides by w; the radial-tangential path multiplies by 1/w.
                    Distortion::Equidistant(_) => (px / pw, py / pw),
                    _ => {
                        let w = 1.0 / pw;
                        (px * w, py * w)
                    }
                };
                let (xd, yd) = distortion.apply(x, y);
                *mx = (fx * xd + cx) as f32;
                *my = (fy * yd + cy) as f32;
                px += ir[0][0];
                py += ir[1][0];
                pw += ir[2][0];
            }
        }
        Ok(Self {
            source_width,
            source_height,
            width,
            height,
            map_x,
            map_y,
        })
    }

    /// A map from its two arrays (OpenCV's `map1`, `map2` as `CV_32FC1`), `width x height`
    /// values each, into a `source_width x source_height` image.
    pub fn from_maps(
        (source_width, source_height): (usize, usize),
        (width, height): (usize, usize),
        map_x: Vec<f32>,
        map_y: Vec<f32>,
    ) -> Result<Self, RectifyError> {
        check_size("source", source_width, source_height)?;
        check_size("rectified", width, height)?;
        for found in [map_x.len(), map_y.len()] {
            if found != width * height {
                return Err(RectifyError::Output {
                    rows: 0..height,
                    expected: width * height,
                    found,
                });
            }
        }
        Ok(Self {
            source_width,
            source_height,
            width,
            height,
            map_x,
            map_y,
        })
    }

    /// `(width, height)` of the rectified image.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// `(width, height)` of the source image.
    pub fn source_size(&self) -> (usize, usize) {
        (self.source_width, self.source_height)
    }

    /// Source x of each rectified pixel, row by row.
    pub fn map_x(&self) -> &[f32] {
        &self.map_x
    }

    /// Source y of each rectified pixel, row by row.
    pub fn map_y(&self) -> &[f32] {
        &self.map_y
    }

    /// The bounding box `(x0, y0, x1, y1)` (exclusive ends) of the rectified pixels whose
    /// source position lies inside the source image, or `None` if none does.
    pub fn valid_window(&self) -> Option<(usize, usize, usize, usize)> {
        let (sw, sh) = (self.source_width as f32, self.source_height as f32);
        let mut window: Option<(usize, usize, usize, usize)> = None;
        for (i, (&x, &y)) in self.map_x.iter().zip(&self.map_y).enumerate() {
            if x >= 0.0 && y >= 0.0 && x <= sw - 1.0 && y <= sh - 1.0 {
                let (u, v) = (i % self.width, i / self.width);
                window = Some(match window {
                    None => (u, v, u + 1, v + 1),
                    Some((x0, y0, x1, y1)) => (x0.min(u), y0.min(v), x1.max(u + 1), y1.max(v + 1)),
                });
            }
        }
        window
    }
}

/// How finely a [`RemapPlan`] resolves the map's source positions. The remap kernel is the
/// same for both; only the per-pixel weights differ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum RemapPrecision {
    /// Positions rounded to 1/1024 pixel and the four bilinear weights rounded to 2^-15 of
    /// their exact values (summing to 2^15): within 1 grey level of a floating-point bilinear
    /// remap, such as OpenCV's `remap` of float maps where it runs Intel IPP.
    #[default]
    Fine,
    /// OpenCV's own fixed point: positions rounded to 1/32 pixel and its `BilinearTab_i`
    /// weights: bit-exact with `cv::remap` of `CV_16SC2` maps (`convertMaps`), the maps ROS's
    /// `image_geometry` rectifies with. Off by up to about 4 grey levels from a float bilinear
    /// remap at the sharpest edges.
    OpenCvFixedPoint,
}

impl RemapPrecision {
    /// Fraction bits of a source position.
    pub fn fraction_bits(self) -> u32 {
        match self {
            Self::Fine => FINE_FRACTION_BITS,
            Self::OpenCvFixedPoint => REMAP_FRACTION_BITS,
        }
    }
}

/// Fraction bits of a source position in [`RemapPrecision::Fine`].
pub const FINE_FRACTION_BITS: u32 = 10;

/// A [`RectifyMap`] in fixed point for one source layout: pixel format and row stride.
#[derive(Debug, Clone)]
pub struct RemapPlan {
    precision: RemapPrecision,
    source_width: usize,
    source_height: usize,
    width: usize,
    height: usize,
    format: PixelFormat,
    row_stride_bytes: usize,
    /// Per rectified pixel, the byte offset of the top-left tap of a 2x2 block of source
    /// pixels that lies inside the source image.
    offsets: Vec<u32>,
    /// Per rectified pixel, the weights of the block's top-left and top-right taps,
    /// `w_tl | w_tr << 16` (each 0..2^15); taps outside the source image weigh 0.
    top_weights: Vec<u32>,
    /// The weights of the bottom-left and bottom-right taps, `w_bl | w_br << 16`.
    bottom_weights: Vec<u32>,
}

/// The four weights of a tap at fraction `(fx, fy)` in `1 / 2^bits` pixel (top-left,
/// top-right, bottom-left, bottom-right), summing to 2^15. With 5 bits they are OpenCV's
/// `BilinearTab_i` (exact products); with more, each exact product rounded to 2^-15 and the
/// rounding's remainder given to the largest.
pub(crate) fn bilinear_weights(fx: i32, fy: i32, bits: u32) -> [i32; 4] {
    let n = 1i64 << bits;
    let (fx, fy) = (i64::from(fx), i64::from(fy));
    let products = [(n - fx) * (n - fy), fx * (n - fy), (n - fx) * fy, fx * fy];
    let shift = 2 * bits as i64 - i64::from(REMAP_WEIGHT_BITS);
    let mut w = products.map(|p| {
        if shift <= 0 {
            (p << -shift) as i32
        } else {
            ((p + (1 << (shift - 1))) >> shift) as i32
        }
    });
    let sum: i32 = w.iter().sum();
    if let Some(k) = (0..4).max_by_key(|&k| w[k]) {
        w[k] += (1 << REMAP_WEIGHT_BITS) - sum;
    }
    w
}

/// The fixed-point source position of a map entry with `bits` fraction bits: OpenCV's
/// `saturate_cast<int>(v · 2^bits)` (rounding half to even), split into the integer pixel
/// (saturated to i16) and the fraction.
pub(crate) fn fixed_position(v: f32, bits: u32) -> (i32, i32) {
    let scaled = (f64::from(v) * f64::from(1u32 << bits)).round_ties_even();
    let fixed = if scaled.is_nan() {
        0
    } else {
        scaled.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
    };
    let whole = (fixed >> bits).clamp(i16::MIN as i32, i16::MAX as i32);
    (whole, fixed & ((1 << bits) - 1))
}

impl RemapPlan {
    /// The plan of `map` for source frames of `format` whose rows start `row_stride_bytes`
    /// apart, in [`RemapPrecision::Fine`].
    pub fn new(
        map: &RectifyMap,
        format: PixelFormat,
        row_stride_bytes: usize,
    ) -> Result<Self, RectifyError> {
        Self::with_precision(map, format, row_stride_bytes, RemapPrecision::Fine)
    }

    /// The plan of `map` in `precision`.
    pub fn with_precision(
        map: &RectifyMap,
        format: PixelFormat,
        row_stride_bytes: usize,
        precision: RemapPrecision,
    ) -> Result<Self, RectifyError> {
        let mut plan = Self {
            precision,
            source_width: map.source_width,
            source_height: map.source_height,
            width: map.width,
            height: map.height,
            format,
            row_stride_bytes,
            offsets: Vec::new(),
            top_weights: Vec::new(),
            bottom_weights: Vec::new(),
        };
        plan.rebuild(map, format, row_stride_bytes)?;
        Ok(plan)
    }

    /// Remakes the plan for another source layout, reusing its memory.
    pub fn rebuild(
        &mut self,
        map: &RectifyMap,
        format: PixelFormat,
        row_stride_bytes: usize,
    ) -> Result<(), RectifyError> {
        let bpp = format.bytes_per_pixel();
        let row_bytes = map.source_width * bpp;
        let image_bytes = (map.source_height - 1)
            .checked_mul(row_stride_bytes)
            .and_then(|b| b.checked_add(row_bytes))
            .filter(|&b| row_stride_bytes >= row_bytes && b <= i32::MAX as usize);
        if image_bytes.is_none() {
            return Err(RectifyError::FrameMismatch {
                found_width: map.source_width,
                found_height: map.source_height,
                found_format: format,
                found_stride: row_stride_bytes,
                width: map.source_width,
                height: map.source_height,
                format,
                stride: row_bytes,
            });
        }
        let (sw, sh) = (map.source_width as i32, map.source_height as i32);
        self.source_width = map.source_width;
        self.source_height = map.source_height;
        self.width = map.width;
        self.height = map.height;
        self.format = format;
        self.row_stride_bytes = row_stride_bytes;
        for v in [
            &mut self.offsets,
            &mut self.top_weights,
            &mut self.bottom_weights,
        ] {
            v.clear();
            v.reserve(map.map_x.len());
        }
        let bits = self.precision.fraction_bits();
        for (&mx, &my) in map.map_x.iter().zip(&map.map_y) {
            let (sx, fx) = fixed_position(mx, bits);
            let (sy, fy) = fixed_position(my, bits);
            let weights = bilinear_weights(fx, fy, bits);
            // The block: the 2x2 of source pixels nearest (sx, sy) that lies inside the image.
            let (bx, by) = (sx.clamp(0, sw - 2), sy.clamp(0, sh - 2));
            let mut block = [0i32; 4];
            for (k, &w) in weights.iter().enumerate() {
                let (tx, ty) = (sx + (k as i32 & 1), sy + (k as i32 >> 1));
                if w != 0 && (0..sw).contains(&tx) && (0..sh).contains(&ty) {
                    block[((ty - by) * 2 + (tx - bx)) as usize] = w;
                }
            }
            // A whole weight (2^15) does not fit an i16: 2^15 − 1 on its tap and 1 on another
            // gives the same 8-bit result ((32767·a + b + 2^14) >> 15 = a for |a − b| < 2^14).
            if let Some(k) = block.iter().position(|&w| w == 1 << REMAP_WEIGHT_BITS) {
                block[k] -= 1;
                block[(k + 1) % 4] += 1;
            }
            let offset = by as usize * row_stride_bytes + bx as usize * bpp;
            let pair = |a: i32, b: i32| (a as u32 & 0xffff) | ((b as u32) << 16);
            self.offsets.push(offset as u32);
            self.top_weights.push(pair(block[0], block[1]));
            self.bottom_weights.push(pair(block[2], block[3]));
        }
        Ok(())
    }

    /// `(width, height)` of the rectified image.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// The source layout the plan is for: `(format, row stride in bytes)`.
    pub fn layout(&self) -> (PixelFormat, usize) {
        (self.format, self.row_stride_bytes)
    }

    /// Whether frames like `src` can be remapped with this plan.
    pub fn fits(&self, src: &ImageRef<'_>) -> bool {
        src.width() == self.source_width
            && src.height() == self.source_height
            && src.format() == self.format
            && src.row_stride_bytes() == self.row_stride_bytes
    }

    /// Rows `rows` of the rectified image of `src`, tightly packed (width · bytes per pixel
    /// per row, the source's pixel format) into `out`, with `isa`'s kernel (the portable one
    /// where the CPU lacks it).
    pub fn remap_rows(
        &self,
        isa: Isa,
        src: &ImageRef<'_>,
        rows: std::ops::Range<usize>,
        out: &mut [u8],
    ) -> Result<(), RectifyError> {
        if !self.fits(src) {
            return Err(RectifyError::FrameMismatch {
                found_width: src.width(),
                found_height: src.height(),
                found_format: src.format(),
                found_stride: src.row_stride_bytes(),
                width: self.source_width,
                height: self.source_height,
                format: self.format,
                stride: self.row_stride_bytes,
            });
        }
        let bpp = self.format.bytes_per_pixel();
        let expected = rows.len() * self.width * bpp;
        if rows.end > self.height || rows.start > rows.end || out.len() != expected {
            return Err(RectifyError::Output {
                rows,
                expected,
                found: out.len(),
            });
        }
        let taps = rows.start * self.width..rows.end * self.width;
        crate::remap::remap_entry(isa)(
            &crate::remap::RemapJob {
                src: src.bytes(),
                row_stride_bytes: self.row_stride_bytes,
                channels: bpp,
                offsets: &self.offsets[taps.clone()],
                top_weights: &self.top_weights[taps.clone()],
                bottom_weights: &self.bottom_weights[taps],
            },
            out,
        );
        Ok(())
    }

    /// The whole rectified image of `src` into `out` (width · height · bytes per pixel),
    /// split into bands of rows over the current rayon pool.
    pub fn remap(&self, isa: Isa, src: &ImageRef<'_>, out: &mut [u8]) -> Result<(), RectifyError> {
        use rayon::prelude::*;
        let row_bytes = self.width * self.format.bytes_per_pixel();
        if out.len() != row_bytes * self.height {
            return Err(RectifyError::Output {
                rows: 0..self.height,
                expected: row_bytes * self.height,
                found: out.len(),
            });
        }
        let band_rows = 16;
        out.par_chunks_mut(row_bytes * band_rows)
            .enumerate()
            .try_for_each(|(band, chunk)| {
                let start = band * band_rows;
                let end = (start + band_rows).min(self.height);
                self.remap_rows(isa, src, start..end, chunk)
            })
    }
}
