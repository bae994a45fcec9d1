//! Disparity to depth and to 3D points with a stereo rig's reprojection matrix `Q`
//! (OpenCV's `stereoRectify` / `reprojectImageTo3D` convention): the homogeneous point of
//! pixel `(x, y)` with disparity `d` is `(X, Y, Z, W) = Q · (x, y, d, 1)`, and the point is
//! `(X/W, Y/W, Z/W)` in the left rectified camera's frame, in the unit of the baseline.
//!
//! A pixel is valid when its disparity is finite and `W > 0` (the point lies in front of the
//! rig); invalid pixels give NaN in f32 outputs and 0 in u16 ones (ROS's conventions for
//! 32FC1 and 16UC1 depth). The loops are compiled per ISA like [`crate::maps`].

use crate::simd::{Simd, dispatch};
use crate::{Isa, PixelFormat};

/// Why a reprojection could not be made or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReprojectError {
    #[error("the reprojection matrix entry Q[{row}][{col}] is {value}, which is not finite")]
    NotFinite { row: usize, col: usize, value: f64 },
    #[error(
        "the focal length is {focal_px} px and the baseline {baseline} m; both must be finite and positive"
    )]
    Rig { focal_px: f64, baseline: f64 },
    #[error("the disparity holds {values} values, which is not whole rows of width {width}")]
    Width { width: usize, values: usize },
    #[error("the {what} output holds {found} values, but {expected} are needed")]
    Output {
        what: &'static str,
        expected: usize,
        found: usize,
    },
}

/// A rig's reprojection matrix `Q` (4x4, row-major), with the per-ISA loops that apply it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reprojection {
    q: [[f64; 4]; 4],
    isa: Isa,
}

/// One reprojection over whole rows, as the per-ISA entry points ([`reproject_job_entry`])
/// receive it.
enum ReprojectJob<'a> {
    DepthF32 {
        q: &'a [[f32; 4]; 4],
        disparity: &'a [f32],
        width: usize,
        first_row: usize,
        out: &'a mut [f32],
    },
    DepthU16 {
        q: &'a [[f32; 4]; 4],
        disparity: &'a [f32],
        width: usize,
        first_row: usize,
        steps_per_unit: f32,
        out: &'a mut [u16],
    },
    Points {
        q: &'a [[f32; 4]; 4],
        disparity: &'a [f32],
        width: usize,
        first_row: usize,
        out: &'a mut [f32],
    },
    PointsRgb {
        q: &'a [[f32; 4]; 4],
        disparity: &'a [f32],
        width: usize,
        first_row: usize,
        image: &'a [u8],
        format: PixelFormat,
        out: &'a mut [f32],
    },
}

impl Reprojection {
    /// The matrix `q`, run with the best tier this CPU has.
    pub fn from_q(q: [[f64; 4]; 4]) -> Result<Self, ReprojectError> {
        for (row, r) in q.iter().enumerate() {
            for (col, &value) in r.iter().enumerate() {
                if !value.is_finite() {
                    return Err(ReprojectError::NotFinite { row, col, value });
                }
            }
        }
        Ok(Self {
            q,
            isa: Isa::best(),
        })
    }

    /// The `Q` of a rectified rig whose left camera has focal length `focal_px` and principal
    /// point `(cx_px, cy_px)`, whose right camera's principal point is `right_cx_px` on the same
    /// rows, and whose baseline is `baseline` (the right camera lies `baseline` along +x, in
    /// metres or any unit): `stereoRectify`'s Q, so `Z = focal·baseline / (d − (cx − cx_right))`.
    pub fn from_rig(
        focal_px: f64,
        cx_px: f64,
        cy_px: f64,
        right_cx_px: f64,
        baseline: f64,
    ) -> Result<Self, ReprojectError> {
        let ok = |v: f64| v.is_finite() && v > 0.0;
        if !ok(focal_px) || !ok(baseline) {
            return Err(ReprojectError::Rig { focal_px, baseline });
        }
        // Tx of stereoRectify is the right camera's x offset in the rectified frame: −baseline.
        let tx = -baseline;
        Self::from_q([
            [1.0, 0.0, 0.0, -cx_px],
            [0.0, 1.0, 0.0, -cy_px],
            [0.0, 0.0, 0.0, focal_px],
            [0.0, 0.0, -1.0 / tx, (cx_px - right_cx_px) / tx],
        ])
    }

    /// The same matrix run with `isa` (the portable loops where the CPU lacks it).
    pub fn with_isa(self, isa: Isa) -> Self {
        Self {
            isa: if isa.is_available() { isa } else { Isa::Scalar },
            ..self
        }
    }

    /// The matrix.
    pub fn q(&self) -> [[f64; 4]; 4] {
        self.q
    }

    fn q32(&self) -> [[f32; 4]; 4] {
        self.q.map(|r| r.map(|v| v as f32))
    }

    fn rows(width: usize, values: usize) -> Result<usize, ReprojectError> {
        if width == 0 || !values.is_multiple_of(width) {
            return Err(ReprojectError::Width { width, values });
        }
        Ok(values / width)
    }

    fn check_out(what: &'static str, expected: usize, found: usize) -> Result<(), ReprojectError> {
        if expected == found {
            Ok(())
        } else {
            Err(ReprojectError::Output {
                what,
                expected,
                found,
            })
        }
    }

    /// Depth `Z/W` of each pixel of the rows of `disparity` (`width` wide) that start at row
    /// `first_row` of the image; NaN where invalid.
    pub fn depth(
        &self,
        disparity: &[f32],
        width: usize,
        first_row: usize,
        out: &mut [f32],
    ) -> Result<(), ReprojectError> {
        Self::rows(width, disparity.len())?;
        Self::check_out("depth", disparity.len(), out.len())?;
        let q = self.q32();
        reproject_job_entry(self.isa)(&mut ReprojectJob::DepthF32 {
            q: &q,
            disparity,
            width,
            first_row,
            out,
        });
        Ok(())
    }

    /// Depth as `round(Z/W · steps_per_unit)` (millimetres from metres with 1000), 0 where
    /// invalid or where the value does not fit 1..=65535.
    pub fn depth_u16(
        &self,
        disparity: &[f32],
        width: usize,
        first_row: usize,
        steps_per_unit: f32,
        out: &mut [u16],
    ) -> Result<(), ReprojectError> {
        Self::rows(width, disparity.len())?;
        Self::check_out("u16 depth", disparity.len(), out.len())?;
        let q = self.q32();
        reproject_job_entry(self.isa)(&mut ReprojectJob::DepthU16 {
            q: &q,
            disparity,
            width,
            first_row,
            steps_per_unit,
            out,
        });
        Ok(())
    }

    /// The organised point cloud: `(X/W, Y/W, Z/W)` of each pixel, interleaved (3 values per
    /// pixel), NaN in all three where invalid.
    pub fn points(
        &self,
        disparity: &[f32],
        width: usize,
        first_row: usize,
        out: &mut [f32],
    ) -> Result<(), ReprojectError> {
        Self::rows(width, disparity.len())?;
        Self::check_out("point cloud", disparity.len() * 3, out.len())?;
        let q = self.q32();
        reproject_job_entry(self.isa)(&mut ReprojectJob::Points {
            q: &q,
            disparity,
            width,
            first_row,
            out,
        });
        Ok(())
    }
}

impl Reprojection {
    /// The organised point cloud with colours, 4 values per pixel: `X/W, Y/W, Z/W` (NaN in all
    /// three where invalid) and the pixel's colour of `image` (the left rectified image of the
    /// same rows, tightly packed in `format`) packed `0x00RRGGBB` into the f32's bits: ROS's
    /// PointCloud2 `x y z rgb` layout with a point step of 16 bytes (PCL's `PointXYZRGB`).
    pub fn points_rgb(
        &self,
        disparity: &[f32],
        width: usize,
        first_row: usize,
        image: &[u8],
        format: PixelFormat,
        out: &mut [f32],
    ) -> Result<(), ReprojectError> {
        Self::rows(width, disparity.len())?;
        Self::check_out("point cloud", disparity.len() * 4, out.len())?;
        Self::check_out(
            "colour image",
            disparity.len() * format.bytes_per_pixel(),
            image.len(),
        )?;
        let q = self.q32();
        reproject_job_entry(self.isa)(&mut ReprojectJob::PointsRgb {
            q: &q,
            disparity,
            width,
            first_row,
            image,
            format,
            out,
        });
        Ok(())
    }
}

/// The colour of pixel `i` of a tightly packed `format` image, as ROS packs it: `0x00RRGGBB`
/// reinterpreted as an f32.
#[inline(always)]
fn packed_rgb(image: &[u8], format: PixelFormat, i: usize) -> f32 {
    let (r, g, b) = match format {
        PixelFormat::Rgb8 => (image[3 * i], image[3 * i + 1], image[3 * i + 2]),
        PixelFormat::Bgr8 => (image[3 * i + 2], image[3 * i + 1], image[3 * i]),
        PixelFormat::Gray8 => (image[i], image[i], image[i]),
    };
    f32::from_bits(u32::from(r) << 16 | u32::from(g) << 8 | u32::from(b))
}

/// `(X, Y, Z, W)` of pixel `(x, y)` with disparity `d`.
#[inline(always)]
fn homogeneous(q: &[[f32; 4]; 4], x: f32, y: f32, d: f32) -> [f32; 4] {
    q.map(|r| r[0] * x + r[1] * y + r[2] * d + r[3])
}

#[inline(always)]
fn rows_of(
    disparity: &[f32],
    width: usize,
    first_row: usize,
) -> impl Iterator<Item = (f32, &[f32])> {
    disparity
        .chunks_exact(width)
        .enumerate()
        .map(move |(r, row)| ((first_row + r) as f32, row))
}

/// The loops of one job, compiled for the tier of `_tier` (which selects the compilation
/// only).
#[inline(always)]
fn run_job<S: Simd>(_tier: S, job: &mut ReprojectJob<'_>) {
    match job {
        ReprojectJob::DepthF32 {
            q,
            disparity,
            width,
            first_row,
            out,
        } => {
            for ((y, row), o) in
                rows_of(disparity, *width, *first_row).zip(out.chunks_exact_mut(*width))
            {
                for (x, (&d, o)) in row.iter().zip(o).enumerate() {
                    let [_, _, z, w] = homogeneous(q, x as f32, y, d);
                    *o = if w > 0.0 && d.is_finite() {
                        z / w
                    } else {
                        f32::NAN
                    };
                }
            }
        }
        ReprojectJob::DepthU16 {
            q,
            disparity,
            width,
            first_row,
            steps_per_unit,
            out,
        } => {
            // In blocks: depth in f32 first (the loop of DepthF32), then the conversion, which
            // the compiler vectorises on its own but not fused with the division.
            const BLOCK: usize = 64;
            let mut depth = [0f32; BLOCK];
            for ((y, row), o) in
                rows_of(disparity, *width, *first_row).zip(out.chunks_exact_mut(*width))
            {
                for (b, (d_block, o_block)) in
                    row.chunks(BLOCK).zip(o.chunks_mut(BLOCK)).enumerate()
                {
                    let x0 = b * BLOCK;
                    for (i, (&d, z_out)) in d_block.iter().zip(depth.iter_mut()).enumerate() {
                        let [_, _, z, w] = homogeneous(q, (x0 + i) as f32, y, d);
                        *z_out = if w > 0.0 && d.is_finite() {
                            z / w
                        } else {
                            f32::NAN
                        };
                    }
                    for (&z, o) in depth.iter().zip(o_block.iter_mut()) {
                        // round() for the positive values kept (floor(v + 0.5)); NaN and values
                        // outside 1..=65535 give 0.
                        let steps = z * *steps_per_unit + 0.5;
                        *o = if (1.0..65536.0).contains(&steps) {
                            steps as u16
                        } else {
                            0
                        };
                    }
                }
            }
        }
        ReprojectJob::Points {
            q,
            disparity,
            width,
            first_row,
            out,
        } => {
            for ((y, row), o) in
                rows_of(disparity, *width, *first_row).zip(out.chunks_exact_mut(*width * 3))
            {
                for (x, (&d, o)) in row.iter().zip(o.chunks_exact_mut(3)).enumerate() {
                    let [px, py, pz, w] = homogeneous(q, x as f32, y, d);
                    let valid = w > 0.0 && d.is_finite();
                    let inv = if valid { 1.0 / w } else { f32::NAN };
                    o[0] = px * inv;
                    o[1] = py * inv;
                    o[2] = pz * inv;
                }
            }
        }
        ReprojectJob::PointsRgb {
            q,
            disparity,
            width,
            first_row,
            image,
            format,
            out,
        } => {
            for (r, ((y, row), o)) in rows_of(disparity, *width, *first_row)
                .zip(out.chunks_exact_mut(*width * 4))
                .enumerate()
            {
                for (x, (&d, o)) in row.iter().zip(o.chunks_exact_mut(4)).enumerate() {
                    let [px, py, pz, w] = homogeneous(q, x as f32, y, d);
                    let valid = w > 0.0 && d.is_finite();
                    let inv = if valid { 1.0 / w } else { f32::NAN };
                    o[0] = px * inv;
                    o[1] = py * inv;
                    o[2] = pz * inv;
                    o[3] = packed_rgb(image, *format, r * *width + x);
                }
            }
        }
    }
}

dispatch!(
    /// The reprojection entry point of `isa`.
    fn reproject_job_entry(job: &mut ReprojectJob<'_>) = run_job
);
