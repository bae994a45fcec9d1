//! Resampling between the input images and the network's grid at an input scale above 1.

use rayon::prelude::*;

use super::bands::band_rows;
use super::scratch::shrink_if_oversized;
use crate::{ImageError, ImageRef};

/// Sampling tables between the input and the network's grid for one frame size.
#[derive(Debug, Default)]
struct ResizeTables {
    up_x: crate::image::BilinearAxis,
    up_y: crate::image::BilinearAxis,
    down_x: crate::image::AreaAxis,
    down_y: crate::image::AreaAxis,
}

/// The buffers and tables of an input scale above 1: the resized pair, the network's output at
/// that size, and the horizontal pass of the resize. Allocated on the first frame of a size,
/// then reused.
#[derive(Debug, Default)]
pub(super) struct Resampler {
    left: Vec<u8>,
    right: Vec<u8>,
    /// The network's disparity on its grid, in pixels of that grid.
    grid_disparity: Vec<f32>,
    /// The horizontal pass of the resize, one image at a time.
    rows: Vec<u32>,
    tables: ResizeTables,
    /// Size of the network's grid in pixels, `(width, height)`.
    grid_px: (usize, usize),
    /// Size of the input images in pixels, `(width, height)`.
    input_px: (usize, usize),
}

/// The resized pair and the buffer the network writes its disparity into, borrowed from a
/// [`Resampler`].
pub(super) struct ResizedPair<'a> {
    pub(super) left: ImageRef<'a>,
    pub(super) right: ImageRef<'a>,
    /// `grid width x grid height` disparities.
    pub(super) disparity: &'a mut [f32],
}

impl Resampler {
    /// Resizes `left` and `right` to `grid_width_px x grid_height_px` (bilinear, see
    /// `image::resize_horizontal_rows`) on `pool`, in bands for `threads` threads; prepares the
    /// tables [`Self::downsample`] reads.
    pub(super) fn upsample(
        &mut self,
        pool: &rayon::ThreadPool,
        threads: usize,
        left: ImageRef<'_>,
        right: ImageRef<'_>,
        (grid_width_px, grid_height_px): (usize, usize),
    ) -> Result<ResizedPair<'_>, ImageError> {
        let (width, height) = (left.width(), left.height());
        let (up_w, up_h) = (grid_width_px, grid_height_px);
        self.grid_px = (up_w, up_h);
        self.input_px = (width, height);
        let l_stride = up_w * left.format().bytes_per_pixel();
        let r_stride = up_w * right.format().bytes_per_pixel();
        let tables = &mut self.tables;
        tables.up_x.prepare(width, up_w);
        tables.up_y.prepare(height, up_h);
        tables.down_x.prepare(up_w, width);
        tables.down_y.prepare(up_h, height);
        self.left.resize(l_stride * up_h, 0);
        self.right.resize(r_stride * up_h, 0);
        self.grid_disparity.resize(up_w * up_h, 0.0);
        self.rows.resize(l_stride.max(r_stride) * height, 0);
        shrink_if_oversized(&mut self.left);
        shrink_if_oversized(&mut self.right);
        shrink_if_oversized(&mut self.grid_disparity);
        shrink_if_oversized(&mut self.rows);
        let (src_band, band) = (band_rows(height, threads), band_rows(up_h, threads));
        let (tables, up_rows) = (&self.tables, &mut self.rows);
        pool.install(|| {
            for (img, dst, row_len) in [
                (left, &mut self.left, l_stride),
                (right, &mut self.right, r_stride),
            ] {
                // Horizontal pass over the source rows, then vertical over the output rows.
                let horizontal = &mut up_rows[..row_len * height];
                horizontal
                    .par_chunks_mut(src_band * row_len)
                    .enumerate()
                    .for_each(|(i, chunk)| {
                        let y0 = i * src_band;
                        let rows = y0..y0 + chunk.len() / row_len;
                        crate::image::resize_horizontal_rows(img, &tables.up_x, rows, chunk);
                    });
                let horizontal = &*horizontal;
                dst.par_chunks_mut(band * row_len)
                    .enumerate()
                    .for_each(|(i, chunk)| {
                        let y0 = i * band;
                        let rows = y0..y0 + chunk.len() / row_len;
                        crate::image::resize_vertical_rows(
                            horizontal,
                            row_len,
                            &tables.up_y,
                            rows,
                            chunk,
                        );
                    });
            }
        });
        Ok(ResizedPair {
            left: ImageRef::new(&self.left, up_w, up_h, l_stride, left.format())?,
            right: ImageRef::new(&self.right, up_w, up_h, r_stride, right.format())?,
            disparity: &mut self.grid_disparity,
        })
    }

    /// Averages the disparity the network wrote into the last [`Self::upsample`]'s pair back
    /// over each input pixel's footprint, in input pixels, into `out` (`width x height` of that
    /// call's input).
    pub(super) fn downsample(&self, pool: &rayon::ThreadPool, threads: usize, out: &mut [f32]) {
        let (up_w, _) = self.grid_px;
        let (width, height) = self.input_px;
        let rows = band_rows(height, threads);
        let (src, tables) = (&self.grid_disparity, &self.tables);
        pool.install(|| {
            out.par_chunks_mut(rows * width)
                .enumerate()
                .for_each(|(i, chunk)| {
                    let y0 = i * rows;
                    crate::image::area_downsample_disparity_rows(
                        src,
                        up_w,
                        &tables.down_x,
                        &tables.down_y,
                        y0..y0 + chunk.len() / width,
                        chunk,
                    );
                });
        });
    }

    /// Bytes the buffers hold.
    pub(super) fn capacity_bytes(&self) -> usize {
        self.left.capacity()
            + self.right.capacity()
            + self.grid_disparity.capacity() * size_of::<f32>()
            + self.rows.capacity() * size_of::<u32>()
    }
}
