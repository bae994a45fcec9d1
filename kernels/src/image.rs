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
}
