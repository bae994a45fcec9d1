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

/// Fixed-point precision of the bilinear weights (OpenCV's `INTER_RESIZE_COEF_BITS`).
pub(crate) const RESIZE_WEIGHT_BITS: u32 = 11;
const RESIZE_ONE: u32 = 1 << RESIZE_WEIGHT_BITS;

/// Bilinear sampling of one axis resized from `src_len` to `dst_len` pixels on OpenCV's
/// `INTER_LINEAR` grid: output pixel `X` samples the input at `(X + 1/2) * src_len / dst_len
/// - 1/2`, clamped to `[0, src_len - 1]`, between pixels `lo[X]` and `hi[X]` with weight
/// `frac[X] / 2048` on `hi` (the fraction rounded half up to 11 bits). Exact integer arithmetic:
/// `training/scv/model.py` (`resize_u8`) builds the same tables.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub(crate) struct BilinearAxis {
    lo: Vec<u32>,
    hi: Vec<u32>,
    frac: Vec<u32>,
    src_len: usize,
}

impl BilinearAxis {
    /// Rebuilds the tables for `src_len -> dst_len` (both non-zero); a no-op when unchanged.
    pub(crate) fn prepare(&mut self, src_len: usize, dst_len: usize) {
        if self.src_len == src_len && self.lo.len() == dst_len {
            return;
        }
        self.src_len = src_len;
        self.lo.clear();
        self.hi.clear();
        self.frac.clear();
        let (n, m) = (src_len as u64, dst_len as u64);
        for x in 0..m {
            // Sample position times 2m: (2x + 1) n - m.
            let num = (2 * x + 1) * n;
            let (lo, frac) = if num <= m {
                (0, 0)
            } else {
                let num = num - m;
                let lo = num / (2 * m);
                let rem = num % (2 * m);
                (lo, (rem * u64::from(RESIZE_ONE) + m) / (2 * m))
            };
            let (lo, hi, frac) = if lo + 1 >= n {
                (n - 1, n - 1, 0)
            } else if frac == u64::from(RESIZE_ONE) {
                (lo + 1, (lo + 2).min(n - 1), 0)
            } else {
                (lo, lo + 1, frac)
            };
            self.lo.push(lo as u32);
            self.hi.push(hi as u32);
            self.frac.push(frac as u32);
        }
    }
}

/// The horizontal pass of the bilinear resize: source rows `rows` of `src`, each resampled to
/// `xs`'s length (`BilinearAxis::prepare` for `src`'s width) as 11-bit weighted sums
/// (`weights * values`, `xs.len() * bytes_per_pixel` values per row), into `dst`, which holds
/// exactly those rows.
pub(crate) fn resize_horizontal_rows(
    src: ImageRef<'_>,
    xs: &BilinearAxis,
    rows: std::ops::Range<usize>,
    dst: &mut [u32],
) {
    match src.format.bytes_per_pixel() {
        1 => resize_horizontal_bpp::<1>(src, xs, rows, dst),
        _ => resize_horizontal_bpp::<3>(src, xs, rows, dst),
    }
}

fn resize_horizontal_bpp<const BPP: usize>(
    src: ImageRef<'_>,
    xs: &BilinearAxis,
    rows: std::ops::Range<usize>,
    dst: &mut [u32],
) {
    let w = src.width;
    let row_len = xs.lo.len() * BPP;
    if row_len == 0 {
        return;
    }
    for (out_row, y) in dst.chunks_exact_mut(row_len).zip(rows) {
        let start = y * src.row_stride_bytes;
        let Some(line) = src.bytes.get(start..start + w * BPP) else {
            return;
        };
        let cols = xs.lo.iter().zip(&xs.hi).zip(&xs.frac);
        for (out_px, ((&x0, &x1), &fx)) in out_row.chunks_exact_mut(BPP).zip(cols) {
            let (a, b) = (x0 as usize * BPP, x1 as usize * BPP);
            // The tables hold indices below `w` (`BilinearAxis::prepare`); a table for another
            // width stops the row instead of panicking.
            let (Some(pa), Some(pb)) = (line.get(a..a + BPP), line.get(b..b + BPP)) else {
                return;
            };
            let (wx0, wx1) = (RESIZE_ONE - fx, fx);
            for c in 0..BPP {
                out_px[c] = wx0 * u32::from(pa[c]) + wx1 * u32::from(pb[c]);
            }
        }
    }
}

/// The vertical pass of the bilinear resize: output rows `rows` (`ys` from
/// `BilinearAxis::prepare` for the source height) blended from the horizontal pass `horizontal`
/// (`row_len` values per source row) and rounded half up to bytes, into `dst` (`row_len` bytes
/// per row, exactly those rows). Together with [`resize_horizontal_rows`]: OpenCV's
/// `INTER_LINEAR` grid in exact integer arithmetic; `training/scv/model.py` (`resize_u8`)
/// computes the same bytes.
pub(crate) fn resize_vertical_rows(
    horizontal: &[u32],
    row_len: usize,
    ys: &BilinearAxis,
    rows: std::ops::Range<usize>,
    dst: &mut [u8],
) {
    const HALF: u32 = 1 << (2 * RESIZE_WEIGHT_BITS - 1);
    if row_len == 0 {
        return;
    }
    for (out_row, yo) in dst.chunks_exact_mut(row_len).zip(rows) {
        let (Some(&y0), Some(&y1), Some(&fy)) = (ys.lo.get(yo), ys.hi.get(yo), ys.frac.get(yo))
        else {
            return;
        };
        let line = |y: u32| horizontal.get(y as usize * row_len..(y as usize + 1) * row_len);
        let (Some(top), Some(bottom)) = (line(y0), line(y1)) else {
            return;
        };
        let (wy0, wy1) = (RESIZE_ONE - fy, fy);
        for ((o, &t), &u) in out_row.iter_mut().zip(top).zip(bottom) {
            // At most 2^22 * 255 < 2^32.
            *o = ((wy0 * t + wy1 * u + HALF) >> (2 * RESIZE_WEIGHT_BITS)) as u8;
        }
    }
}

/// Area weights of one axis reduced from `src_len` to `dst_len <= src_len` pixels: output pixel
/// `x` covers `[x, x + 1) * src_len / dst_len` of the source axis and is the mean of the source
/// pixels over that interval, each weighted by its overlap (`count[x]` taps from `start[x]`).
#[derive(Debug, Default, Clone, PartialEq)]
pub(crate) struct AreaAxis {
    start: Vec<u32>,
    count: Vec<u32>,
    weights: Vec<f32>,
    taps: usize,
    src_len: usize,
}

impl AreaAxis {
    /// Rebuilds the tables for `src_len -> dst_len` (`0 < dst_len <= src_len`); a no-op when
    /// unchanged.
    pub(crate) fn prepare(&mut self, src_len: usize, dst_len: usize) {
        if self.src_len == src_len && self.start.len() == dst_len {
            return;
        }
        self.src_len = src_len;
        self.start.clear();
        self.count.clear();
        self.weights.clear();
        // In units of 1/dst_len source pixels, output x covers [x n, (x + 1) n) and source j
        // covers [j m, (j + 1) m).
        let (n, m) = (src_len as u64, dst_len as u64);
        self.taps = (n.div_ceil(m) + 1) as usize;
        for x in 0..m {
            let (a, b) = (x * n, (x + 1) * n);
            let (j0, j1) = (a / m, b.div_ceil(m).min(n));
            self.start.push(j0 as u32);
            self.count.push((j1 - j0) as u32);
            for k in 0..self.taps as u64 {
                let j = j0 + k;
                let overlap = if j < j1 {
                    (b.min((j + 1) * m)).saturating_sub(a.max(j * m))
                } else {
                    0
                };
                self.weights.push((overlap as f64 / n as f64) as f32);
            }
        }
    }
}

/// Reduces a disparity map on the network's (upsampled) grid, `src_width` wide and row-major,
/// to output rows `rows` (each `xs.start.len()` wide) in `dst` by area averaging, and converts it
/// to input pixels (times `dst_width / src_width`).
pub(crate) fn area_downsample_disparity_rows(
    src: &[f32],
    src_width: usize,
    xs: &AreaAxis,
    ys: &AreaAxis,
    rows: std::ops::Range<usize>,
    dst: &mut [f32],
) {
    let width = xs.start.len();
    if width == 0 {
        return;
    }
    let to_input_px = width as f32 / src_width as f32;
    for (out_row, y) in dst.chunks_exact_mut(width).zip(rows) {
        let (Some(&y0), Some(&ny)) = (ys.start.get(y), ys.count.get(y)) else {
            return;
        };
        let wy = &ys.weights[y * ys.taps..y * ys.taps + ny as usize];
        for (x, o) in out_row.iter_mut().enumerate() {
            let (x0, nx) = (xs.start[x] as usize, xs.count[x] as usize);
            let wx = &xs.weights[x * xs.taps..x * xs.taps + nx];
            let mut acc = 0f32;
            for (k, &wyk) in wy.iter().enumerate() {
                let start = (y0 as usize + k) * src_width + x0;
                let Some(line) = src.get(start..start + nx) else {
                    return;
                };
                let s: f32 = line.iter().zip(wx).map(|(v, w)| v * w).sum();
                acc += wyk * s;
            }
            *o = acc * to_input_px;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Resizes `img` with the engine's tables and passes, in two bands of rows each.
    fn resize(img: ImageRef<'_>, w: usize, h: usize) -> Vec<u8> {
        let (mut xs, mut ys) = (BilinearAxis::default(), BilinearAxis::default());
        xs.prepare(img.width, w);
        ys.prepare(img.height, h);
        let row_len = w * img.format.bytes_per_pixel();
        let mut horizontal = vec![0u32; row_len * img.height];
        let split = img.height / 2;
        let (a, b) = horizontal.split_at_mut(split * row_len);
        resize_horizontal_rows(img, &xs, 0..split, a);
        resize_horizontal_rows(img, &xs, split..img.height, b);
        let mut out = vec![0u8; row_len * h];
        let (a, b) = out.split_at_mut(h / 2 * row_len);
        resize_vertical_rows(&horizontal, row_len, &ys, 0..h / 2, a);
        resize_vertical_rows(&horizontal, row_len, &ys, h / 2..h, b);
        out
    }

    /// The resize against its definition (`reference::resize_bilinear`) for every format, a
    /// strided input, one-pixel and thin images, and every input scale from 1 to 4.
    #[test]
    fn resizing_matches_bilinear_samples_on_the_opencv_grid() {
        for format in [PixelFormat::Rgb8, PixelFormat::Bgr8, PixelFormat::Gray8] {
            for (width, height) in [(1usize, 1usize), (5, 3), (2, 7), (37, 21)] {
                let stride = width * format.bytes_per_pixel() + 2;
                let bytes: Vec<u8> = (0..stride * height).map(|i| (i * 97 % 256) as u8).collect();
                let img = ImageRef::new(&bytes, width, height, stride, format).unwrap();
                for quarters in 4..=16 {
                    let scale = crate::InputScale::from_quarters(quarters).unwrap();
                    let (w, h) = (scale.scaled_len(width), scale.scaled_len(height));
                    assert_eq!(
                        resize(img, w, h),
                        crate::reference::resize_bilinear(&img, w, h),
                        "{format:?} {width}x{height} -> {w}x{h}"
                    );
                }
            }
        }
    }

    /// At 2x the weights are exactly 9/16, 3/16, 3/16, 1/16 (what `training/scv/model.py`
    /// documents), and at 1x the image is copied.
    #[test]
    fn resizing_2x_weighs_9_3_3_1_and_1x_copies() {
        let (w, h) = (6usize, 4usize);
        let bytes: Vec<u8> = (0..w * h).map(|i| (i * 53 % 256) as u8).collect();
        let img = ImageRef::new(&bytes, w, h, w, PixelFormat::Gray8).unwrap();
        assert_eq!(resize(img, w, h), bytes);
        let out = resize(img, 2 * w, 2 * h);
        let p = |x: usize, y: usize| u32::from(bytes[y * w + x]);
        // Output (5, 3) samples the input at (2.25, 1.25): nearest (2, 1).
        let expected = (9 * p(2, 1) + 3 * p(3, 1) + 3 * p(2, 2) + p(3, 2) + 8) >> 4;
        assert_eq!(u32::from(out[3 * 2 * w + 5]), expected);
    }

    /// Area averaging against its definition for every input scale; at 2x it is the mean of
    /// each 2x2 block, halved.
    #[test]
    fn area_downsampling_averages_footprints_in_input_pixels() {
        let (width, height) = (7usize, 5usize);
        for quarters in 4..=16 {
            let scale = crate::InputScale::from_quarters(quarters).unwrap();
            let (sw, sh) = (scale.scaled_len(width), scale.scaled_len(height));
            let src: Vec<f32> = (0..sw * sh).map(|i| (i * 37 % 101) as f32 * 0.37).collect();
            let (mut xs, mut ys) = (AreaAxis::default(), AreaAxis::default());
            xs.prepare(sw, width);
            ys.prepare(sh, height);
            let mut dst = vec![f32::NAN; width * height];
            area_downsample_disparity_rows(&src, sw, &xs, &ys, 0..height, &mut dst);
            let want = crate::reference::area_downsample_disparity(&src, (sw, sh), (width, height));
            for (i, (a, b)) in dst.iter().zip(&want).enumerate() {
                assert!(
                    (a - b).abs() <= 1e-4 * b.abs().max(1.0),
                    "x{scale} at {i}: {a} vs {b}"
                );
            }
            if quarters == 8 {
                let at = |x: usize, y: usize| src[y * sw + x];
                let block = (at(4, 2) + at(5, 2) + at(4, 3) + at(5, 3)) / 8.0;
                assert!((dst[width + 2] - block).abs() < 1e-5);
            }
        }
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
