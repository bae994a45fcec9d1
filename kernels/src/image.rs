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

#[cfg(test)]
mod tests {
    use super::*;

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
