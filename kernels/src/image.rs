//! Borrowed 8-bit input images with a row stride (as they arrive in shared memory).

use crate::ImageError;

/// Pixel layout of an 8-bit input image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelFormat {
    /// Three bytes per pixel, red first.
    Rgb8,
    /// Three bytes per pixel, blue first.
    Bgr8,
    /// One byte per pixel; becomes three equal channels.
    Gray8,
}

impl PixelFormat {
    /// Bytes per pixel.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Rgb8 | Self::Bgr8 => 3,
            Self::Gray8 => 1,
        }
    }
}

/// A borrowed image: `height` rows of `width` pixels, row `y` starting at byte
/// `y * row_stride_bytes`. The engine reads it in place (no conversion copy).
#[derive(Debug, Clone, Copy)]
pub struct ImageRef<'a> {
    bytes: &'a [u8],
    width: usize,
    height: usize,
    row_stride_bytes: usize,
    format: PixelFormat,
}

impl<'a> ImageRef<'a> {
    /// Describes an image in `bytes`; checks sizes and that the buffer is long enough.
    pub fn new(
        bytes: &'a [u8],
        width: usize,
        height: usize,
        row_stride_bytes: usize,
        format: PixelFormat,
    ) -> Result<Self, ImageError> {
        if width == 0 || height == 0 {
            return Err(ImageError::Empty { width, height });
        }
        let row_bytes = width
            .checked_mul(format.bytes_per_pixel())
            .ok_or(ImageError::Empty { width, height })?;
        if row_stride_bytes < row_bytes {
            return Err(ImageError::Stride {
                row_stride_bytes,
                width,
                row_bytes,
            });
        }
        let expected = (height - 1)
            .checked_mul(row_stride_bytes)
            .and_then(|n| n.checked_add(row_bytes))
            .unwrap_or(usize::MAX);
        if bytes.len() < expected {
            return Err(ImageError::TooShort {
                expected,
                found: bytes.len(),
                width,
                height,
                row_stride_bytes,
            });
        }
        Ok(Self {
            bytes,
            width,
            height,
            row_stride_bytes,
            format,
        })
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Pixel format.
    pub fn format(&self) -> PixelFormat {
        self.format
    }

    /// Row stride in bytes.
    pub fn row_stride_bytes(&self) -> usize {
        self.row_stride_bytes
    }

    /// The underlying bytes.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// The RGB values (0..=255) of pixel `(x, y)` with the coordinates clamped into the image
    /// (replicate padding).
    #[inline]
    pub fn rgb_clamped(&self, x: usize, y: usize) -> [u8; 3] {
        let x = x.min(self.width - 1);
        let y = y.min(self.height - 1);
        let bpp = self.format.bytes_per_pixel();
        let i = y * self.row_stride_bytes + x * bpp;
        let px = self.bytes.get(i..i + bpp).unwrap_or(&[0, 0, 0]);
        match self.format {
            PixelFormat::Rgb8 => [px[0], px[1], px[2]],
            PixelFormat::Bgr8 => [px[2], px[1], px[0]],
            PixelFormat::Gray8 => [px[0]; 3],
        }
    }

    /// Writes row `y` (clamped into the image) through `lut` as RGB triples:
    /// `dst[3 * x + c]` for every `x < dst.len() / 3`, columns past the width
    /// repeating the last pixel (the replicate padding of [`Self::rgb_clamped`]).
    pub fn map_row_rgb_clamped(&self, y: usize, lut: &[f32; 256], dst: &mut [f32]) {
        let y = y.min(self.height - 1);
        let bpp = self.format.bytes_per_pixel();
        let start = y * self.row_stride_bytes;
        // `new` checked that every row is inside `bytes`.
        let row = self
            .bytes
            .get(start..start + self.width * bpp)
            .unwrap_or(&[]);
        let pixels = (dst.len() / 3).min(row.len() / bpp);
        let (head, tail) = dst.split_at_mut(3 * pixels);
        match self.format {
            PixelFormat::Rgb8 => {
                for (d, px) in head.chunks_exact_mut(3).zip(row.chunks_exact(3)) {
                    d[0] = lut[usize::from(px[0])];
                    d[1] = lut[usize::from(px[1])];
                    d[2] = lut[usize::from(px[2])];
                }
            }
            PixelFormat::Bgr8 => {
                for (d, px) in head.chunks_exact_mut(3).zip(row.chunks_exact(3)) {
                    d[0] = lut[usize::from(px[2])];
                    d[1] = lut[usize::from(px[1])];
                    d[2] = lut[usize::from(px[0])];
                }
            }
            PixelFormat::Gray8 => {
                for (d, &v) in head.chunks_exact_mut(3).zip(row) {
                    d.fill(lut[usize::from(v)]);
                }
            }
        }
        let last: [f32; 3] = match head.get(head.len().saturating_sub(3)..) {
            Some(&[r, g, b]) => [r, g, b],
            _ => [0.0; 3],
        };
        for d in tail.chunks_exact_mut(3) {
            d.copy_from_slice(&last);
        }
    }
}

/// Row stride of [`upsample2x_into`]'s output for an image of `width` pixels.
pub(crate) fn upsampled_stride(width: usize, format: PixelFormat) -> usize {
    2 * width * format.bytes_per_pixel()
}

/// Writes rows `rows` of `src` upsampled 2x in both directions (same pixel format, row stride
/// [`upsampled_stride`]) into `dst`, which holds exactly those output rows.
///
/// Output pixel `(X, Y)` samples the input at `(X / 2 - 1/4, Y / 2 - 1/4)` bilinearly with
/// replicate padding (OpenCV's `INTER_LINEAR` grid), in exact integer arithmetic: the nearest
/// input pixel weighs `9/16`, its horizontal and vertical neighbours towards the sample
/// `3/16` each, the diagonal one `1/16`, rounded half up. `training/scv/model.py`
/// (`upsample2x_u8`) computes the same bytes.
pub(crate) fn upsample2x_rows(src: ImageRef<'_>, rows: std::ops::Range<usize>, dst: &mut [u8]) {
    let (w, h) = (src.width, src.height);
    let bpp = src.format.bytes_per_pixel();
    let stride = upsampled_stride(w, src.format);
    let row = |y: usize| -> &[u8] {
        let start = y * src.row_stride_bytes;
        src.bytes.get(start..start + w * bpp).unwrap_or(&[])
    };
    for (out_row, yo) in dst.chunks_exact_mut(stride).zip(rows) {
        let y0 = (yo / 2).min(h - 1);
        let yn = if yo % 2 == 0 {
            y0.saturating_sub(1)
        } else {
            (y0 + 1).min(h - 1)
        };
        let (near, far) = (row(y0), row(yn));
        if near.len() < w * bpp || far.len() < w * bpp {
            return;
        }
        for x0 in 0..w {
            let left = x0.saturating_sub(1);
            let right = (x0 + 1).min(w - 1);
            for c in 0..bpp {
                // Vertical blends (x16 / 4 = weights 3 and 1), then horizontal ones.
                let v = |x: usize| 3 * u32::from(near[x * bpp + c]) + u32::from(far[x * bpp + c]);
                let (centre, l, r) = (v(x0), v(left), v(right));
                out_row[(2 * x0) * bpp + c] = ((3 * centre + l + 8) >> 4) as u8;
                out_row[(2 * x0 + 1) * bpp + c] = ((3 * centre + r + 8) >> 4) as u8;
            }
        }
    }
}

/// Averages each 2x2 block of `src` (`2 * width` wide, row-major) into `dst` (`width` wide) and
/// halves it: a disparity in upsampled pixels becomes one in input pixels.
pub(crate) fn downsample2x_disparity_rows(src: &[f32], width: usize, dst: &mut [f32]) {
    for (y, out_row) in dst.chunks_exact_mut(width).enumerate() {
        let top = &src[2 * y * 2 * width..(2 * y + 1) * 2 * width];
        let bottom = &src[(2 * y + 1) * 2 * width..(2 * y + 2) * 2 * width];
        for (x, o) in out_row.iter_mut().enumerate() {
            *o = (top[2 * x] + top[2 * x + 1] + bottom[2 * x] + bottom[2 * x + 1]) * 0.125;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The 2x upsampling against its definition (`reference::upsample2x`), every format, strided
    /// input, one-pixel and thin images.
    #[test]
    fn upsampling_matches_bilinear_samples_on_the_opencv_grid() {
        for format in [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Gray8] {
            for (width, height) in [(1usize, 1usize), (5, 3), (2, 7)] {
                let stride = width * format.bytes_per_pixel() + 2;
                let bytes: Vec<u8> = (0..stride * height).map(|i| (i * 97 % 256) as u8).collect();
                let img = ImageRef::new(&bytes, width, height, stride, format).unwrap();
                let mut out = vec![0u8; upsampled_stride(width, format) * 2 * height];
                upsample2x_rows(img, 0..2 * height, &mut out);
                assert_eq!(
                    out,
                    crate::reference::upsample2x(&img),
                    "{format:?} {width}x{height}"
                );
            }
        }
    }

    #[test]
    fn downsampling_averages_blocks_and_halves() {
        let src: Vec<f32> = (0..4 * 6).map(|i| i as f32 * 0.37).collect(); // 6 wide, 4 high
        let mut dst = vec![0f32; 3 * 2];
        downsample2x_disparity_rows(&src, 3, &mut dst);
        assert_eq!(dst, crate::reference::downsample2x_disparity(&src, 3));
        assert_eq!(dst[4], (src[14] + src[15] + src[20] + src[21]) / 8.0);
    }

    #[test]
    fn mapped_rows_equal_the_clamped_pixels_in_every_format() {
        let mut lut = [0f32; 256];
        for (v, l) in lut.iter_mut().enumerate() {
            *l = v as f32 * 0.5 - 3.0;
        }
        let (width, height, padded) = (5usize, 3usize, 8usize);
        for format in [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Gray8] {
            let stride = width * format.bytes_per_pixel() + 3;
            let bytes: Vec<u8> = (0..stride * height).map(|i| (i * 37 % 251) as u8).collect();
            let img = ImageRef::new(&bytes, width, height, stride, format).unwrap();
            for y in 0..height + 2 {
                let mut row = vec![f32::NAN; 3 * padded];
                img.map_row_rgb_clamped(y, &lut, &mut row);
                for x in 0..padded {
                    let px = img.rgb_clamped(x, y);
                    for c in 0..3 {
                        assert_eq!(
                            row[3 * x + c],
                            lut[usize::from(px[c])],
                            "{format:?} ({x}, {y}) {c}"
                        );
                    }
                }
            }
        }
    }
}
