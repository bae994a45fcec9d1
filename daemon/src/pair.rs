//! Stereo pairs from image files (PNG, JPEG; RGB or grey) for `scvd infer` and `scvd rectify`,
//! decoded within limits checked against the file's declared size before any pixel is
//! allocated.

use std::path::Path;

use anyhow::{Context as _, ensure};

/// An 8-bit RGB image read from a file.
pub struct Loaded {
    pub rgb: Vec<u8>,
    pub width: usize,
    pub height: usize,
}

/// Largest image side `scvd infer` decodes, in pixels.
pub const MAX_IMAGE_SIDE_PX: u32 = 8192;
/// Most memory the decoder of one input image may allocate.
pub const MAX_IMAGE_DECODE_BYTES: u64 = 512 << 20;

/// The left and right images of a pair, which must have one size.
pub fn load_pair(left_path: &Path, right_path: &Path) -> anyhow::Result<(Loaded, Loaded)> {
    let left = load_image(left_path, "left")?;
    let right = load_image(right_path, "right")?;
    ensure!(
        left.width == right.width && left.height == right.height,
        "the left image {} is {}x{} but the right image {} is {}x{}; a pair has one size",
        left_path.display(),
        left.width,
        left.height,
        right_path.display(),
        right.width,
        right.height
    );
    Ok((left, right))
}

pub(crate) fn load_image(path: &Path, side: &str) -> anyhow::Result<Loaded> {
    let mut reader = image::ImageReader::open(path)
        .with_context(|| format!("cannot open the {side} image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read the {side} image {}", path.display()))?;
    // Refused from the declared size, before anything is allocated for the pixels: a small
    // file may declare a huge image (a decompression bomb).
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE_PX);
    limits.max_image_height = Some(MAX_IMAGE_SIDE_PX);
    limits.max_alloc = Some(MAX_IMAGE_DECODE_BYTES);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| match e {
        image::ImageError::Limits(_) => anyhow::anyhow!(
            "the {side} image {} is too large to decode: at most {MAX_IMAGE_SIDE_PX} px a side \
             and {} MiB of pixels ({e})",
            path.display(),
            MAX_IMAGE_DECODE_BYTES >> 20
        ),
        other => anyhow::Error::new(other)
            .context(format!("cannot decode the {side} image {}", path.display())),
    })?;
    let rgb = img.to_rgb8();
    let (width, height) = (rgb.width() as usize, rgb.height() as usize);
    ensure!(
        width > 0 && height > 0,
        "the {side} image {} is empty",
        path.display()
    );
    Ok(Loaded {
        rgb: rgb.into_raw(),
        width,
        height,
    })
}
