//! Stream names, the services they name, the image outputs, and the NUL-padded text fields
//! of the headers.

use super::*;

/// Reads a NUL-padded UTF-8 field (lossy).
pub fn read_padded(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// Writes `text` NUL padded into `N` bytes, truncated at a character boundary.
pub fn write_padded<const N: usize>(text: &str) -> [u8; N] {
    let mut out = [0u8; N];
    let mut end = text.len().min(N);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&text.as_bytes()[..end]);
    out
}

/// Stream names are 1 to 31 bytes of `A-Z a-z 0-9 _ - .`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct StreamName(String);

/// A stream name that breaks the naming rule.
#[derive(Debug, Clone, thiserror::Error)]
#[error(
    "stream name {name:?} is invalid: use 1 to {max} characters from A-Z a-z 0-9 _ - .",
    max = STREAM_NAME_CAPACITY - 1
)]
pub struct InvalidStreamName {
    /// The rejected name.
    pub name: String,
}

impl StreamName {
    /// Validates a stream name.
    pub fn new(name: &str) -> Result<Self, InvalidStreamName> {
        let valid = !name.is_empty()
            && name.len() < STREAM_NAME_CAPACITY
            && name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'));
        if valid {
            Ok(Self(name.to_owned()))
        } else {
            Err(InvalidStreamName {
                name: name.to_owned(),
            })
        }
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        &self.0
    }

    /// The name as a NUL-padded header field.
    pub fn to_field(&self) -> [u8; STREAM_NAME_CAPACITY] {
        write_padded(&self.0)
    }

    /// `scv/<stream>/frames`: publish-subscribe (camera -> daemon) and event.
    pub fn frames_service(&self) -> String {
        format!("scv/{}/frames", self.0)
    }

    /// `scv/<stream>/disparity`: publish-subscribe (daemon -> subscribers) and event.
    pub fn disparity_service(&self) -> String {
        format!("scv/{}/disparity", self.0)
    }

    /// `scv/<stream>/answers`: publish-subscribe, one header per frame taken.
    pub fn answers_service(&self) -> String {
        format!("scv/{}/answers", self.0)
    }

    /// `scv/<stream>/status`: publish-subscribe, [`StreamStatus`] about once a second.
    pub fn status_service(&self) -> String {
        format!("scv/{}/status", self.0)
    }

    /// `scv/<stream>/<output>`: the service of one of a calibrated stream's image outputs.
    pub fn output_service(&self, output: ImageOutput) -> String {
        format!("scv/{}/{}", self.0, output.name())
    }
}

/// The image outputs a calibrated stream publishes besides disparity, each on its own service
/// (`scv/<stream>/<name>`) and computed only while it has a subscriber.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ImageOutput {
    /// `[f32]`, `width * height`: depth in the calibration's unit, NaN where invalid.
    Depth,
    /// `[u16]`, `width * height`: depth in millimetres, 0 where invalid.
    DepthMm,
    /// `[f32]`, `4 * width * height`: x, y, z (NaN where invalid) and the colour packed
    /// `0x00RRGGBB` in an f32's bits.
    Points,
    /// `[u8]`, `height * width * bytes_per_pixel`: the rectified left image in the frame's
    /// pixel format.
    RectifiedLeft,
    /// `[f32]`, `width * height`: the network's confidence in each pixel's disparity, 0..=1.
    Confidence,
}

impl ImageOutput {
    /// Every output, in the order of their [`DisparityHeader::outputs`] bits.
    pub const ALL: [Self; 5] = [
        Self::Depth,
        Self::DepthMm,
        Self::Points,
        Self::RectifiedLeft,
        Self::Confidence,
    ];

    /// The last part of the service name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Depth => "depth",
            Self::DepthMm => "depth_mm",
            Self::Points => "points",
            Self::RectifiedLeft => "rectified_left",
            Self::Confidence => "confidence",
        }
    }

    /// The [`DisparityHeader::outputs`] bit of this output.
    pub fn bit(self) -> u32 {
        match self {
            Self::Depth => OUTPUT_DEPTH,
            Self::DepthMm => OUTPUT_DEPTH_MM,
            Self::Points => OUTPUT_POINTS,
            Self::RectifiedLeft => OUTPUT_RECTIFIED_LEFT,
            Self::Confidence => OUTPUT_CONFIDENCE,
        }
    }
}

impl std::str::FromStr for ImageOutput {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|o| o.name() == s)
            .ok_or_else(|| {
                format!(
                    "{s:?} is not an output: depth, depth_mm, points, rectified_left or confidence"
                )
            })
    }
}

impl std::fmt::Display for StreamName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::str::FromStr for StreamName {
    type Err = InvalidStreamName;

    fn from_str(value: &str) -> Result<Self, Self::Err> {
        Self::new(value)
    }
}

/// Extracts the stream from a service name `scv/<stream>/<kind>`.
pub fn stream_of_service(service_name: &str, kind: &str) -> Option<StreamName> {
    let rest = service_name.strip_prefix("scv/")?;
    let stream = rest.strip_suffix(kind)?.strip_suffix('/')?;
    StreamName::new(stream).ok()
}
