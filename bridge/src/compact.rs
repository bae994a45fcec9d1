//! The plain Zenoh encoding of a map (`scv/<stream>/disparity`, `scv/<stream>/depth_mm`) for
//! links that are not a memory bus: a 64-byte little-endian header, then the map as 16-bit
//! fixed point (disparity × `counts_per_px`, at most 256 counts a pixel) or as `f32`.
//! docs/ros2.md, "Plain Zenoh keys", is the normative text.

use thiserror::Error;

/// The first four bytes of every message.
pub const MAGIC: [u8; 4] = *b"SCVZ";
/// The encoding's version.
pub const VERSION: u16 = 1;
/// Bytes before the map.
pub const HEADER_BYTES: usize = 64;
/// Largest counts per pixel of the 16-bit disparity.
pub const MAX_COUNTS_PER_PX: f32 = 256.0;

/// How the map's values are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// `u16`: value = round(map × counts_per_px), saturating at 65535.
    U16 = 1,
    /// `f32` as computed.
    F32 = 2,
}

impl Encoding {
    fn from_wire(v: u16) -> Option<Self> {
        match v {
            1 => Some(Self::U16),
            2 => Some(Self::F32),
            _ => None,
        }
    }

    /// Bytes per value.
    pub fn bytes(self) -> usize {
        match self {
            Self::U16 => 2,
            Self::F32 => 4,
        }
    }
}

/// What the header says about the map.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MapInfo {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// The frame's sequence number.
    pub sequence: u64,
    /// The frame's capture time on the system clock (nanoseconds since the Unix epoch).
    pub stamp_nanos: i64,
    /// Counts per unit of the 16-bit values (pixels of disparity, or 1 per millimetre).
    pub counts_per_unit: f32,
    /// Focal length of the rectified left camera, pixels; 0 without a calibration.
    pub fx_px: f32,
    /// Baseline in the calibration's unit; 0 without a calibration.
    pub baseline: f32,
    /// Principal point x of the rectified left camera.
    pub cx_px: f32,
    /// Principal point x of the rectified right camera.
    pub right_cx_px: f32,
    /// Smallest disparity searched, pixels.
    pub min_disparity_px: f32,
    /// Largest disparity searched, pixels.
    pub max_disparity_px: f32,
}

/// The counts per pixel of a 16-bit disparity reaching `max_disparity_px`: the largest power of
/// two up to 256 that keeps it below 65536.
pub fn disparity_counts_per_px(max_disparity_px: f32) -> f32 {
    let mut c = MAX_COUNTS_PER_PX;
    while c > 1.0 && max_disparity_px * c > 65535.0 {
        c /= 2.0;
    }
    c
}

fn header(out: &mut Vec<u8>, info: &MapInfo, encoding: Encoding) {
    out.clear();
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(encoding as u16).to_le_bytes());
    out.extend_from_slice(&info.width.to_le_bytes());
    out.extend_from_slice(&info.height.to_le_bytes());
    out.extend_from_slice(&info.sequence.to_le_bytes());
    out.extend_from_slice(&info.stamp_nanos.to_le_bytes());
    for v in [
        info.counts_per_unit,
        info.fx_px,
        info.baseline,
        info.cx_px,
        info.right_cx_px,
        info.min_disparity_px,
        info.max_disparity_px,
    ] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.resize(HEADER_BYTES, 0);
}

/// Writes `map` (`width * height` values) into `out` in `encoding`.
pub fn encode_f32_map(out: &mut Vec<u8>, info: &MapInfo, map: &[f32], encoding: Encoding) {
    header(out, info, encoding);
    match encoding {
        Encoding::U16 => {
            let c = info.counts_per_unit;
            out.resize(HEADER_BYTES + map.len() * 2, 0);
            for (dst, &d) in out[HEADER_BYTES..].chunks_exact_mut(2).zip(map) {
                // NaN and negatives become 0; `as` saturates above 65535.
                let v = (d * c).round().max(0.0) as u16;
                dst.copy_from_slice(&v.to_le_bytes());
            }
        }
        Encoding::F32 => crate::cdr::extend_f32_le(out, map),
    }
}

/// Writes a map already in 16-bit fixed point (depth in millimetres: 1 count a unit).
pub fn encode_u16_map(out: &mut Vec<u8>, info: &MapInfo, map: &[u16]) {
    header(out, info, Encoding::U16);
    out.resize(HEADER_BYTES + map.len() * 2, 0);
    for (dst, v) in out[HEADER_BYTES..].chunks_exact_mut(2).zip(map) {
        dst.copy_from_slice(&v.to_le_bytes());
    }
}

/// A message that is not this encoding.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum CompactError {
    /// Shorter than the header or without the magic.
    #[error("the message ({len} bytes) does not start with the 64-byte SCVZ header")]
    NotCompact {
        /// Its length.
        len: usize,
    },
    /// Another version or encoding.
    #[error(
        "the message is SCVZ version {version}, encoding {encoding}: this reader knows version 1, encodings 1 (u16) and 2 (f32)"
    )]
    Unsupported {
        /// Its version.
        version: u16,
        /// Its encoding.
        encoding: u16,
    },
    /// The map's size disagrees with the header.
    #[error(
        "the {width}x{height} map needs {needed} bytes after the header, the message has {len}"
    )]
    Size {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
        /// Bytes the header implies.
        needed: u64,
        /// Bytes present.
        len: usize,
    },
}

/// Reads a message back: its header and the map as `f32` (16-bit values divided by the
/// counts).
pub fn decode(message: &[u8]) -> Result<(MapInfo, Vec<f32>), CompactError> {
    if message.len() < HEADER_BYTES || message[..4] != MAGIC {
        return Err(CompactError::NotCompact { len: message.len() });
    }
    let u16_at = |o: usize| u16::from_le_bytes([message[o], message[o + 1]]);
    let u32_at =
        |o: usize| u32::from_le_bytes([message[o], message[o + 1], message[o + 2], message[o + 3]]);
    let f32_at = |o: usize| f32::from_bits(u32_at(o));
    let u64_at = |o: usize| u32_at(o) as u64 | (u32_at(o + 4) as u64) << 32;
    let (version, encoding) = (u16_at(4), u16_at(6));
    let enc = match (version, Encoding::from_wire(encoding)) {
        (VERSION, Some(e)) => e,
        _ => return Err(CompactError::Unsupported { version, encoding }),
    };
    let info = MapInfo {
        width: u32_at(8),
        height: u32_at(12),
        sequence: u64_at(16),
        stamp_nanos: u64_at(24) as i64,
        counts_per_unit: f32_at(32),
        fx_px: f32_at(36),
        baseline: f32_at(40),
        cx_px: f32_at(44),
        right_cx_px: f32_at(48),
        min_disparity_px: f32_at(52),
        max_disparity_px: f32_at(56),
    };
    let body = &message[HEADER_BYTES..];
    let needed = info.width as u64 * info.height as u64 * enc.bytes() as u64;
    if needed != body.len() as u64 {
        return Err(CompactError::Size {
            width: info.width,
            height: info.height,
            needed,
            len: body.len(),
        });
    }
    let map = match enc {
        Encoding::U16 => {
            let c = if info.counts_per_unit > 0.0 {
                info.counts_per_unit
            } else {
                1.0
            };
            body.chunks_exact(2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]) as f32 / c)
                .collect()
        }
        Encoding::F32 => body
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
    };
    Ok((info, map))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_per_px_keep_the_largest_disparity_representable() {
        assert_eq!(disparity_counts_per_px(192.0), 256.0);
        assert_eq!(disparity_counts_per_px(255.9), 256.0);
        assert_eq!(disparity_counts_per_px(300.0), 128.0);
        assert_eq!(disparity_counts_per_px(1e9), 1.0);
    }

    #[test]
    fn a_map_round_trips_within_half_a_count() {
        let info = MapInfo {
            width: 3,
            height: 2,
            sequence: 9,
            stamp_nanos: 1_700_000_000_000_000_000,
            counts_per_unit: 256.0,
            fx_px: 700.0,
            max_disparity_px: 192.0,
            ..MapInfo::default()
        };
        let map = [0.0, 1.0 / 3.0, 17.25, 191.99, f32::NAN, -2.0];
        let mut out = Vec::new();
        encode_f32_map(&mut out, &info, &map, Encoding::U16);
        assert_eq!(out.len(), HEADER_BYTES + 12);
        let (back_info, back) = decode(&out).unwrap();
        assert_eq!(back_info, info);
        for (a, b) in map.iter().zip(&back) {
            let a = if a.is_finite() { a.max(0.0) } else { 0.0 };
            assert!((a - b).abs() <= 0.5 / 256.0, "{a} {b}");
        }
        encode_f32_map(&mut out, &info, &map, Encoding::F32);
        let (_, back) = decode(&out).unwrap();
        assert_eq!(back[2], 17.25);
        // A truncated or foreign message is refused, naming why.
        assert!(matches!(
            decode(&out[..out.len() - 1]),
            Err(CompactError::Size { .. })
        ));
        assert!(matches!(
            decode(&out[..10]),
            Err(CompactError::NotCompact { len: 10 })
        ));
        let mut other = out.clone();
        other[4] = 9;
        assert!(matches!(
            decode(&other),
            Err(CompactError::Unsupported { version: 9, .. })
        ));
    }
}
