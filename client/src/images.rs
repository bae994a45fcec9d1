//! Loading stereo pairs from image files (PNG, JPEG) for `scv send` and
//! `scv stream`.

use std::path::{Path, PathBuf};

use crate::protocol::PixelFormat;

/// Image loading failures.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// The file could not be decoded.
    #[error("cannot read image {path}: {source}")]
    Decode {
        /// The file.
        path: String,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// Left and right differ in size.
    #[error(
        "left image is {left_width}x{left_height} but right image is {right_width}x{right_height} ({left} / {right})"
    )]
    SizeMismatch {
        /// Left file.
        left: String,
        /// Right file.
        right: String,
        /// Left width.
        left_width: u32,
        /// Left height.
        left_height: u32,
        /// Right width.
        right_width: u32,
        /// Right height.
        right_height: u32,
    },
    /// A directory could not be listed or holds no pairs.
    #[error("cannot use {path} as a directory of pairs: {reason}")]
    Directory {
        /// The directory.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

/// A decoded stereo pair, packed rows.
#[derive(Debug, Clone)]
pub struct ImagePair {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixel format of both buffers (RGB8 or GRAY8, as decoded).
    pub pixel_format: PixelFormat,
    /// Left pixels.
    pub left: Vec<u8>,
    /// Right pixels.
    pub right: Vec<u8>,
    /// Ground-truth disparity next to the pair, if any (`disp.pfm`).
    pub ground_truth: Option<Vec<f32>>,
}

fn load(path: &Path) -> Result<image::DynamicImage, ImageError> {
    image::open(path).map_err(|source| ImageError::Decode {
        path: path.display().to_string(),
        source,
    })
}

/// Loads `left` and `right` as RGB8 (or GRAY8 when both are grey).
pub fn load_pair(left: &Path, right: &Path) -> Result<ImagePair, ImageError> {
    let (l, r) = (load(left)?, load(right)?);
    if (l.width(), l.height()) != (r.width(), r.height()) {
        return Err(ImageError::SizeMismatch {
            left: left.display().to_string(),
            right: right.display().to_string(),
            left_width: l.width(),
            left_height: l.height(),
            right_width: r.width(),
            right_height: r.height(),
        });
    }
    let grey =
        matches!(l.color(), image::ColorType::L8) && matches!(r.color(), image::ColorType::L8);
    let (pixel_format, left_bytes, right_bytes) = if grey {
        (
            PixelFormat::Gray8,
            l.to_luma8().into_raw(),
            r.to_luma8().into_raw(),
        )
    } else {
        (
            PixelFormat::Rgb8,
            l.to_rgb8().into_raw(),
            r.to_rgb8().into_raw(),
        )
    };
    Ok(ImagePair {
        width: l.width(),
        height: l.height(),
        pixel_format,
        left: left_bytes,
        right: right_bytes,
        ground_truth: None,
    })
}

/// The pairs of a directory, in name order: either subdirectories each
/// holding `left.png` and `right.png` (and optionally `disp.pfm`), or files
/// named `*_left.png` / `*_right.png` (or `*_L` / `*_R`) side by side.
pub fn list_pairs(dir: &Path) -> Result<Vec<(PathBuf, PathBuf, Option<PathBuf>)>, ImageError> {
    let directory = |reason: String| ImageError::Directory {
        path: dir.display().to_string(),
        reason,
    };
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| directory(e.to_string()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    let mut pairs = Vec::new();
    for entry in &entries {
        if entry.is_dir() {
            let (l, r) = (entry.join("left.png"), entry.join("right.png"));
            if l.exists() && r.exists() {
                let gt = entry.join("disp.pfm");
                pairs.push((l, r, gt.exists().then_some(gt)));
            }
            continue;
        }
        let name = entry.file_name().and_then(|n| n.to_str()).unwrap_or("");
        for (left_tag, right_tag) in [("_left.", "_right."), ("_L.", "_R.")] {
            if let Some(pos) = name.find(left_tag) {
                let right_name = format!(
                    "{}{}{}",
                    &name[..pos],
                    right_tag,
                    &name[pos + left_tag.len()..]
                );
                let right = entry.with_file_name(right_name);
                if right.exists() {
                    let gt = entry.with_file_name(format!("{}_disp.pfm", &name[..pos]));
                    pairs.push((entry.clone(), right, gt.exists().then_some(gt)));
                }
            }
        }
    }
    if pairs.is_empty() {
        return Err(directory(
            "no pairs found (expected <pair>/left.png + right.png, or <name>_left.png + <name>_right.png)".to_owned(),
        ));
    }
    Ok(pairs)
}
