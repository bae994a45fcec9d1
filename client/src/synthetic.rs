//! A deterministic synthetic stereo camera: textured fronto-parallel planes
//! at different depths, moving over time, with exact ground-truth disparity.
//!
//! The left pixel `(x, y)` sees the front-most plane whose rectangle (in
//! left-image coordinates) contains it; that plane's disparity `d` is the
//! ground truth, and the right image shows the same texture point at
//! `(x - d, y)`. Textures are continuous functions of plane coordinates, so
//! fractional disparities are rendered exactly too. The same
//! `(width, height, frame index)` always gives the same bytes.

use crate::protocol::PixelFormat;

/// One textured rectangle at constant disparity.
#[derive(Debug, Clone, Copy)]
struct Plane {
    /// Disparity in pixels (larger is nearer).
    disparity_px: f32,
    /// Rectangle in left-image pixels at time 0: x0, y0, width, height.
    rect: [f32; 4],
    /// Horizontal and vertical motion amplitude in pixels.
    amplitude_px: [f32; 2],
    /// Motion period in frames.
    period_frames: f32,
    /// Texture seed.
    seed: u32,
}

/// The scene: a background plane and two moving planes in front of it.
#[derive(Debug, Clone)]
pub struct SyntheticScene {
    width: u32,
    height: u32,
    /// Front to back (descending disparity); the last one is the background.
    planes: Vec<Plane>,
}

/// Rectangle of a plane at a frame, left-image pixels: x0, y0, x1, y1.
fn rect_at(plane: &Plane, frame: u64) -> [f32; 4] {
    let phase = (frame as f32 / plane.period_frames) * std::f32::consts::TAU;
    let dx = plane.amplitude_px[0] * phase.sin();
    let dy = plane.amplitude_px[1] * (phase * 0.5).sin();
    let [x0, y0, w, h] = plane.rect;
    [x0 + dx, y0 + dy, x0 + dx + w, y0 + dy + h]
}

fn hash(ix: i32, iy: i32, seed: u32) -> f32 {
    let mut h = (ix as u32).wrapping_mul(0x8da6_b343)
        ^ (iy as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h & 0xffff) as f32 / 65535.0
}

/// Smooth value noise in [0, 1] at plane coordinates `(u, v)`, cell size `cell`.
fn value_noise(u: f32, v: f32, cell: f32, seed: u32) -> f32 {
    let (fu, fv) = (u / cell, v / cell);
    let (iu, iv) = (fu.floor(), fv.floor());
    let (tu, tv) = (fu - iu, fv - iv);
    let (su, sv) = (tu * tu * (3.0 - 2.0 * tu), tv * tv * (3.0 - 2.0 * tv));
    let (iu, iv) = (iu as i32, iv as i32);
    let a = hash(iu, iv, seed);
    let b = hash(iu + 1, iv, seed);
    let c = hash(iu, iv + 1, seed);
    let d = hash(iu + 1, iv + 1, seed);
    let top = a + (b - a) * su;
    let bottom = c + (d - c) * su;
    top + (bottom - top) * sv
}

fn texture(u: f32, v: f32, seed: u32) -> f32 {
    let coarse = value_noise(u, v, 24.0, seed);
    let mid = value_noise(u, v, 7.0, seed ^ 0x9e37);
    let fine = value_noise(u, v, 2.5, seed ^ 0x7f4a);
    (0.45 * coarse + 0.35 * mid + 0.2 * fine).clamp(0.0, 1.0)
}

impl SyntheticScene {
    /// A scene for `width x height` images; disparities scale with the width
    /// (background about 1/80 of the width, nearest plane about 1/14).
    pub fn new(width: u32, height: u32) -> Self {
        let (w, h) = (width as f32, height as f32);
        let planes = vec![
            Plane {
                disparity_px: (w / 14.0).round(),
                rect: [0.18 * w, 0.30 * h, 0.28 * w, 0.40 * h],
                amplitude_px: [0.10 * w, 0.05 * h],
                period_frames: 90.0,
                seed: 11,
            },
            Plane {
                disparity_px: (w / 30.0).round() + 0.5,
                rect: [0.55 * w, 0.15 * h, 0.30 * w, 0.55 * h],
                amplitude_px: [0.06 * w, 0.08 * h],
                period_frames: 150.0,
                seed: 23,
            },
            Plane {
                disparity_px: (w / 80.0).round().max(1.0),
                rect: [-4.0 * w, -4.0 * h, 9.0 * w, 9.0 * h],
                amplitude_px: [0.0, 0.0],
                period_frames: 1.0,
                seed: 5,
            },
        ];
        Self {
            width,
            height,
            planes,
        }
    }

    /// Image width.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Image height.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The largest disparity in the scene, pixels.
    pub fn max_disparity_px(&self) -> f32 {
        self.planes
            .iter()
            .map(|p| p.disparity_px)
            .fold(0.0, f32::max)
    }

    /// Renders frame `frame` into `left` and `right` (rows of
    /// `row_stride_bytes`; bytes past each row's pixels are left alone).
    ///
    /// # Panics
    /// If a buffer is shorter than `height` rows or the stride is shorter
    /// than a row of `format` pixels.
    pub fn render(
        &self,
        frame: u64,
        format: PixelFormat,
        row_stride_bytes: usize,
        left: &mut [u8],
        right: &mut [u8],
    ) {
        let bpp = format.bytes_per_pixel();
        let row_bytes = self.width as usize * bpp;
        assert!(row_stride_bytes >= row_bytes, "stride shorter than a row");
        let needed = (self.height as usize).saturating_sub(1) * row_stride_bytes + row_bytes;
        assert!(
            left.len() >= needed && right.len() >= needed,
            "image buffers too short"
        );
        let rects: Vec<[f32; 4]> = self.planes.iter().map(|p| rect_at(p, frame)).collect();
        for y in 0..self.height as usize {
            let yf = y as f32 + 0.5;
            let left_row = &mut left[y * row_stride_bytes..y * row_stride_bytes + row_bytes];
            self.render_row(&rects, yf, 0.0, format, left_row);
            let right_row = &mut right[y * row_stride_bytes..y * row_stride_bytes + row_bytes];
            self.render_row(&rects, yf, 1.0, format, right_row);
        }
    }

    /// `view`: 0 for the left image, 1 for the right (shifted by disparity).
    fn render_row(
        &self,
        rects: &[[f32; 4]],
        yf: f32,
        view: f32,
        format: PixelFormat,
        row: &mut [u8],
    ) {
        let bpp = format.bytes_per_pixel();
        for (x, pixel) in row.chunks_exact_mut(bpp).enumerate() {
            let xf = x as f32 + 0.5;
            let mut value = [0.0f32; 3];
            for (plane, rect) in self.planes.iter().zip(rects) {
                let x_left = xf + view * plane.disparity_px;
                if x_left >= rect[0] && x_left < rect[2] && yf >= rect[1] && yf < rect[3] {
                    let (u, v) = (x_left - rect[0], yf - rect[1]);
                    let base = texture(u, v, plane.seed);
                    value = [
                        base,
                        0.8 * base + 0.2 * texture(u, v, plane.seed ^ 0x51),
                        0.7 * base + 0.3 * texture(u, v, plane.seed ^ 0xa3),
                    ];
                    break;
                }
            }
            let rgb = value.map(|c| (c * 255.0).round().clamp(0.0, 255.0) as u8);
            match format {
                PixelFormat::Rgb8 => pixel.copy_from_slice(&rgb),
                PixelFormat::Bgr8 => pixel.copy_from_slice(&[rgb[2], rgb[1], rgb[0]]),
                PixelFormat::Gray8 => {
                    let luma = 0.299 * f32::from(rgb[0])
                        + 0.587 * f32::from(rgb[1])
                        + 0.114 * f32::from(rgb[2]);
                    pixel[0] = luma.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }

    /// Writes the exact left-image disparity of frame `frame`
    /// (`width * height`, row-major).
    ///
    /// # Panics
    /// If `out` is shorter than `width * height`.
    pub fn ground_truth(&self, frame: u64, out: &mut [f32]) {
        let (w, h) = (self.width as usize, self.height as usize);
        assert!(out.len() >= w * h, "ground-truth buffer too short");
        let rects: Vec<[f32; 4]> = self.planes.iter().map(|p| rect_at(p, frame)).collect();
        for y in 0..h {
            let yf = y as f32 + 0.5;
            for x in 0..w {
                let xf = x as f32 + 0.5;
                out[y * w + x] = self
                    .planes
                    .iter()
                    .zip(&rects)
                    .find(|(_, r)| xf >= r[0] && xf < r[2] && yf >= r[1] && yf < r[3])
                    .map_or(0.0, |(p, _)| p.disparity_px);
            }
        }
    }
}

/// End-point error: mean |estimate - truth| over pixels with truth > 0
/// whose match `x - d` lies inside the image. `None` when no pixel counts.
pub fn end_point_error(estimate: &[f32], truth: &[f32], width: usize) -> Option<f64> {
    if width == 0 {
        return None;
    }
    let mut sum = 0.0f64;
    let mut count = 0usize;
    for (i, (&e, &t)) in estimate.iter().zip(truth).enumerate() {
        let x = (i % width) as f32;
        if t > 0.0 && x - t >= 0.0 && e.is_finite() {
            sum += f64::from((e - t).abs());
            count += 1;
        }
    }
    (count > 0).then(|| sum / count as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn right_image_is_the_left_shifted_by_the_ground_truth() {
        let scene = SyntheticScene::new(160, 96);
        let (w, h) = (160usize, 96usize);
        let mut left = vec![0u8; w * h];
        let mut right = vec![0u8; w * h];
        scene.render(7, PixelFormat::Gray8, w, &mut left, &mut right);
        let mut gt = vec![0f32; w * h];
        scene.ground_truth(7, &mut gt);
        let mut matched = 0;
        let mut checked = 0;
        for y in 0..h {
            for x in 0..w {
                let d = gt[y * w + x];
                // Integer disparities map pixel centres onto pixel centres.
                if d.fract() == 0.0 && x as f32 >= d {
                    let xr = x - d as usize;
                    checked += 1;
                    matched += usize::from(left[y * w + x] == right[y * w + xr]);
                }
            }
        }
        assert!(checked > w * h / 2);
        assert!(matched as f64 > 0.9 * checked as f64, "{matched}/{checked}");
    }

    #[test]
    fn is_deterministic_and_moves() {
        let scene = SyntheticScene::new(64, 48);
        let render = |frame| {
            let mut l = vec![0u8; 64 * 48 * 3];
            let mut r = vec![0u8; 64 * 48 * 3];
            scene.render(frame, PixelFormat::Rgb8, 64 * 3, &mut l, &mut r);
            (l, r)
        };
        assert_eq!(render(3), render(3));
        assert_ne!(render(3).0, render(20).0);
        let truth = vec![2.0f32; 8];
        assert_eq!(end_point_error(&[3.0; 8], &truth, 4), Some(1.0));
    }
}
