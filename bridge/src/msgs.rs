//! The ROS 2 messages the bridge speaks: their definitions (as ROS 2 Jazzy ships them), their
//! RIHS01 type hashes (REP 2011) computed from those definitions, and their CDR encoders and
//! the decoders of what it receives.

use std::fmt::Write as _;

use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::cdr::{CdrError, CdrReader, CdrWriter};

/// `type_description_interfaces/msg/FieldType` ids used below.
mod field_type {
    pub const NESTED_TYPE: u8 = 1;
    pub const UINT8: u8 = 3;
    pub const INT32: u8 = 6;
    pub const UINT32: u8 = 7;
    pub const FLOAT: u8 = 10;
    pub const DOUBLE: u8 = 11;
    pub const BOOLEAN: u8 = 15;
    pub const STRING: u8 = 17;
    /// Added to an element id for a fixed-size array.
    pub const ARRAY: u8 = 48;
    /// Added to an element id for an unbounded sequence.
    pub const UNBOUNDED_SEQUENCE: u8 = 144;
}

/// One field of a message definition, as the type description hashes it.
#[derive(Debug, Clone, Copy)]
pub struct FieldDef {
    /// The field's name.
    pub name: &'static str,
    /// `FieldType.type_id`.
    pub type_id: u8,
    /// Array size for fixed arrays, 0 otherwise.
    pub capacity: u64,
    /// The nested type (`pkg/msg/Name`), empty for primitives.
    pub nested_type_name: &'static str,
}

const fn prim(name: &'static str, type_id: u8) -> FieldDef {
    FieldDef {
        name,
        type_id,
        capacity: 0,
        nested_type_name: "",
    }
}

const fn nested(name: &'static str, type_name: &'static str) -> FieldDef {
    FieldDef {
        name,
        type_id: field_type::NESTED_TYPE,
        capacity: 0,
        nested_type_name: type_name,
    }
}

const fn array(name: &'static str, type_id: u8, capacity: u64) -> FieldDef {
    FieldDef {
        name,
        type_id: type_id + field_type::ARRAY,
        capacity,
        nested_type_name: "",
    }
}

const fn sequence(name: &'static str, type_id: u8) -> FieldDef {
    FieldDef {
        name,
        type_id: type_id + field_type::UNBOUNDED_SEQUENCE,
        capacity: 0,
        nested_type_name: "",
    }
}

const fn nested_sequence(name: &'static str, type_name: &'static str) -> FieldDef {
    FieldDef {
        name,
        type_id: field_type::NESTED_TYPE + field_type::UNBOUNDED_SEQUENCE,
        capacity: 0,
        nested_type_name: type_name,
    }
}

/// A message definition: its full name and fields (constants are not part of the hash).
#[derive(Debug)]
pub struct TypeDef {
    /// `pkg/msg/Name`.
    pub name: &'static str,
    /// The fields in declaration order.
    pub fields: &'static [FieldDef],
}

use field_type::*;

/// `builtin_interfaces/msg/Time`.
pub const TIME: TypeDef = TypeDef {
    name: "builtin_interfaces/msg/Time",
    fields: &[prim("sec", INT32), prim("nanosec", UINT32)],
};
/// `std_msgs/msg/Header`.
pub const HEADER: TypeDef = TypeDef {
    name: "std_msgs/msg/Header",
    fields: &[
        nested("stamp", "builtin_interfaces/msg/Time"),
        prim("frame_id", STRING),
    ],
};
/// `std_msgs/msg/String` (the hash's known test vector).
pub const STRING_MSG: TypeDef = TypeDef {
    name: "std_msgs/msg/String",
    fields: &[prim("data", STRING)],
};
/// `sensor_msgs/msg/RegionOfInterest`.
pub const REGION_OF_INTEREST: TypeDef = TypeDef {
    name: "sensor_msgs/msg/RegionOfInterest",
    fields: &[
        prim("x_offset", UINT32),
        prim("y_offset", UINT32),
        prim("height", UINT32),
        prim("width", UINT32),
        prim("do_rectify", BOOLEAN),
    ],
};
/// `sensor_msgs/msg/Image`.
pub const IMAGE: TypeDef = TypeDef {
    name: "sensor_msgs/msg/Image",
    fields: &[
        nested("header", "std_msgs/msg/Header"),
        prim("height", UINT32),
        prim("width", UINT32),
        prim("encoding", STRING),
        prim("is_bigendian", UINT8),
        prim("step", UINT32),
        sequence("data", UINT8),
    ],
};
/// `sensor_msgs/msg/CameraInfo`.
pub const CAMERA_INFO: TypeDef = TypeDef {
    name: "sensor_msgs/msg/CameraInfo",
    fields: &[
        nested("header", "std_msgs/msg/Header"),
        prim("height", UINT32),
        prim("width", UINT32),
        prim("distortion_model", STRING),
        sequence("d", DOUBLE),
        array("k", DOUBLE, 9),
        array("r", DOUBLE, 9),
        array("p", DOUBLE, 12),
        prim("binning_x", UINT32),
        prim("binning_y", UINT32),
        nested("roi", "sensor_msgs/msg/RegionOfInterest"),
    ],
};
/// `sensor_msgs/msg/PointField`.
pub const POINT_FIELD: TypeDef = TypeDef {
    name: "sensor_msgs/msg/PointField",
    fields: &[
        prim("name", STRING),
        prim("offset", UINT32),
        prim("datatype", UINT8),
        prim("count", UINT32),
    ],
};
/// `sensor_msgs/msg/PointCloud2`.
pub const POINT_CLOUD2: TypeDef = TypeDef {
    name: "sensor_msgs/msg/PointCloud2",
    fields: &[
        nested("header", "std_msgs/msg/Header"),
        prim("height", UINT32),
        prim("width", UINT32),
        nested_sequence("fields", "sensor_msgs/msg/PointField"),
        prim("is_bigendian", BOOLEAN),
        prim("point_step", UINT32),
        prim("row_step", UINT32),
        sequence("data", UINT8),
        prim("is_dense", BOOLEAN),
    ],
};
/// `stereo_msgs/msg/DisparityImage`.
pub const DISPARITY_IMAGE: TypeDef = TypeDef {
    name: "stereo_msgs/msg/DisparityImage",
    fields: &[
        nested("header", "std_msgs/msg/Header"),
        nested("image", "sensor_msgs/msg/Image"),
        prim("f", FLOAT),
        prim("t", FLOAT),
        nested("valid_window", "sensor_msgs/msg/RegionOfInterest"),
        prim("min_disparity", FLOAT),
        prim("max_disparity", FLOAT),
        prim("delta_d", FLOAT),
    ],
};

/// Every definition the bridge knows, for resolving nested types.
pub const ALL: [&TypeDef; 9] = [
    &TIME,
    &HEADER,
    &STRING_MSG,
    &REGION_OF_INTEREST,
    &IMAGE,
    &CAMERA_INFO,
    &POINT_FIELD,
    &POINT_CLOUD2,
    &DISPARITY_IMAGE,
];

/// A definition that names a type the bridge does not know.
#[derive(Debug, Error)]
#[error("message type {0:?} is not one the bridge defines")]
pub struct UnknownType(pub String);

fn lookup(name: &str) -> Result<&'static TypeDef, UnknownType> {
    ALL.iter()
        .copied()
        .find(|t| t.name == name)
        .ok_or_else(|| UnknownType(name.to_string()))
}

fn push_individual(out: &mut String, t: &TypeDef) {
    let _ = write!(out, "{{\"type_name\": \"{}\", \"fields\": [", t.name);
    for (i, f) in t.fields.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        let _ = write!(
            out,
            "{{\"name\": \"{}\", \"type\": {{\"type_id\": {}, \"capacity\": {}, \"string_capacity\": 0, \"nested_type_name\": \"{}\"}}}}",
            f.name, f.type_id, f.capacity, f.nested_type_name
        );
    }
    out.push_str("]}");
}

/// The type description REP 2011 hashes: the type and every type it refers to (transitively,
/// sorted by name), as `json.dumps(..., separators=(", ", ": "))` writes it, default values left out.
pub fn hashable_description(t: &TypeDef) -> Result<String, UnknownType> {
    let mut referenced: Vec<&'static TypeDef> = Vec::new();
    let mut todo: Vec<&str> = t
        .fields
        .iter()
        .map(|f| f.nested_type_name)
        .filter(|n| !n.is_empty())
        .collect();
    while let Some(name) = todo.pop() {
        if referenced.iter().any(|r| r.name == name) {
            continue;
        }
        let def = lookup(name)?;
        referenced.push(def);
        todo.extend(
            def.fields
                .iter()
                .map(|f| f.nested_type_name)
                .filter(|n| !n.is_empty()),
        );
    }
    referenced.sort_by_key(|r| r.name);
    let mut out = String::from("{\"type_description\": ");
    push_individual(&mut out, t);
    out.push_str(", \"referenced_type_descriptions\": [");
    for (i, r) in referenced.iter().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        push_individual(&mut out, r);
    }
    out.push_str("]}");
    Ok(out)
}

/// The RIHS01 type hash (`RIHS01_` and 64 hex digits) of a definition.
pub fn type_hash(t: &TypeDef) -> Result<String, UnknownType> {
    let digest = Sha256::digest(hashable_description(t)?.as_bytes());
    let mut s = String::with_capacity(7 + 64);
    s.push_str("RIHS01_");
    for b in digest {
        let _ = write!(s, "{b:02x}");
    }
    Ok(s)
}

/// The DDS-mangled type name rmw_zenoh_cpp puts in key expressions:
/// `sensor_msgs/msg/Image` -> `sensor_msgs::msg::dds_::Image_`.
pub fn dds_type_name(t: &TypeDef) -> String {
    let mut parts = t.name.rsplitn(2, '/');
    let base = parts.next().unwrap_or(t.name);
    let package = parts.next().unwrap_or("").replace('/', "::");
    format!("{package}::dds_::{base}_")
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds within the second.
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds since the epoch of the clock (saturating at the i32 seconds' range).
    pub fn from_nanos(nanos: i64) -> Self {
        let sec = nanos.div_euclid(1_000_000_000);
        let nanosec = nanos.rem_euclid(1_000_000_000) as u32;
        Self {
            sec: sec.clamp(i32::MIN as i64, i32::MAX as i64) as i32,
            nanosec,
        }
    }

    /// Nanoseconds since the clock's epoch.
    pub fn nanos(&self) -> i64 {
        self.sec as i64 * 1_000_000_000 + self.nanosec as i64
    }
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Roi {
    /// Left column.
    pub x_offset: u32,
    /// Top row.
    pub y_offset: u32,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Whether the region is to be rectified.
    pub do_rectify: bool,
}

fn write_header(w: &mut CdrWriter, stamp: Time, frame_id: &str) {
    w.i32(stamp.sec);
    w.u32(stamp.nanosec);
    w.string(frame_id);
}

fn write_roi(w: &mut CdrWriter, roi: &Roi) {
    w.u32(roi.x_offset);
    w.u32(roi.y_offset);
    w.u32(roi.height);
    w.u32(roi.width);
    w.bool(roi.do_rectify);
}

/// The body of a `sensor_msgs/Image` of one `f32` channel (`32FC1`, little-endian).
fn write_image_f32_body(
    w: &mut CdrWriter,
    stamp: Time,
    frame_id: &str,
    width: u32,
    height: u32,
    data: &[f32],
) {
    write_header(w, stamp, frame_id);
    w.u32(height);
    w.u32(width);
    w.string("32FC1");
    w.u8(0);
    w.u32(width * 4);
    w.f32_bytes_sequence(data);
}

/// A `sensor_msgs/Image`, `32FC1` (disparity, depth): `data` holds `width * height` values.
pub fn write_image_f32(
    w: &mut CdrWriter,
    stamp: Time,
    frame_id: &str,
    width: u32,
    height: u32,
    data: &[f32],
) {
    w.begin();
    write_image_f32_body(w, stamp, frame_id, width, height, data);
}

/// A `sensor_msgs/Image` of 8-bit channels (`mono8`, `rgb8`, `bgr8`), rows packed.
#[allow(clippy::too_many_arguments)]
pub fn write_image_u8(
    w: &mut CdrWriter,
    stamp: Time,
    frame_id: &str,
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    data: &[u8],
) {
    w.begin();
    write_header(w, stamp, frame_id);
    w.u32(height);
    w.u32(width);
    w.string(encoding);
    w.u8(0);
    w.u32(step);
    w.u8_sequence(data);
}

/// The scalars of a `stereo_msgs/DisparityImage` besides its image.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct DisparityInfo {
    /// Focal length of the rectified left camera, pixels.
    pub f: f32,
    /// Baseline (the calibration's unit: metres for ROS calibrations).
    pub t: f32,
    /// Where the disparity is valid.
    pub valid_window: Roi,
    /// Smallest disparity searched, pixels.
    pub min_disparity: f32,
    /// Largest disparity searched, pixels.
    pub max_disparity: f32,
    /// Smallest disparity step.
    pub delta_d: f32,
}

/// A `stereo_msgs/DisparityImage` around a `32FC1` image of `width * height` disparities.
pub fn write_disparity_image(
    w: &mut CdrWriter,
    stamp: Time,
    frame_id: &str,
    width: u32,
    height: u32,
    data: &[f32],
    info: &DisparityInfo,
) {
    w.begin();
    write_header(w, stamp, frame_id);
    write_image_f32_body(w, stamp, frame_id, width, height, data);
    w.f32(info.f);
    w.f32(info.t);
    write_roi(w, &info.valid_window);
    w.f32(info.min_disparity);
    w.f32(info.max_disparity);
    w.f32(info.delta_d);
}

/// The fields of a `sensor_msgs/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CameraInfo {
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `plumb_bob`, `rational_polynomial`, ...
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Intrinsics, row-major 3x3.
    pub k: [f64; 9],
    /// Rectification rotation, row-major 3x3.
    pub r: [f64; 9],
    /// Projection, row-major 3x4.
    pub p: [f64; 12],
    /// Horizontal binning.
    pub binning_x: u32,
    /// Vertical binning.
    pub binning_y: u32,
    /// Region of interest.
    pub roi: Roi,
}

/// A `sensor_msgs/CameraInfo`.
pub fn write_camera_info(w: &mut CdrWriter, stamp: Time, frame_id: &str, info: &CameraInfo) {
    w.begin();
    write_header(w, stamp, frame_id);
    w.u32(info.height);
    w.u32(info.width);
    w.string(&info.distortion_model);
    w.f64_sequence(&info.d);
    w.f64_array(&info.k);
    w.f64_array(&info.r);
    w.f64_array(&info.p);
    w.u32(info.binning_x);
    w.u32(info.binning_y);
    write_roi(w, &info.roi);
}

/// `sensor_msgs/PointField.FLOAT32`.
pub const POINT_FIELD_FLOAT32: u8 = 7;

/// A `sensor_msgs/PointCloud2` of organised `x y z rgb` float32 points (PCL's `PointXYZRGB`
/// layout, 16 bytes a point, NaN where invalid): `points` holds `4 * width * height` values.
pub fn write_point_cloud_xyzrgb(
    w: &mut CdrWriter,
    stamp: Time,
    frame_id: &str,
    width: u32,
    height: u32,
    points: &[f32],
) {
    w.begin();
    write_header(w, stamp, frame_id);
    w.u32(height);
    w.u32(width);
    w.sequence_len(4);
    for (i, name) in ["x", "y", "z", "rgb"].into_iter().enumerate() {
        w.string(name);
        w.u32(4 * i as u32);
        w.u8(POINT_FIELD_FLOAT32);
        w.u32(1);
    }
    w.bool(false);
    w.u32(16);
    w.u32(16 * width);
    w.f32_bytes_sequence(points);
    w.bool(false);
}

/// A received `sensor_msgs/Image`, borrowed from the message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageMsg<'a> {
    /// `header.stamp`.
    pub stamp: Time,
    /// `header.frame_id`.
    pub frame_id: &'a str,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// `rgb8`, `mono8`, ...
    pub encoding: &'a str,
    /// Whether multi-byte channels are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// The pixels.
    pub data: &'a [u8],
}

/// What was wrong with a received image message.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum ImageMsgError {
    /// Not readable as CDR.
    #[error("the sensor_msgs/Image message is not readable: {0}")]
    Cdr(#[from] CdrError),
    /// Rows and step do not match the data.
    #[error(
        "the {width}x{height} sensor_msgs/Image has step {step} and {len} data bytes: it needs step >= width x {bytes_per_pixel} and height x step bytes"
    )]
    Geometry {
        /// Columns.
        width: u32,
        /// Rows.
        height: u32,
        /// Bytes per row.
        step: u32,
        /// Bytes of data.
        len: usize,
        /// Bytes per pixel of its encoding.
        bytes_per_pixel: u32,
    },
}

/// Reads a `sensor_msgs/Image` (any encoding; the caller checks the one it needs).
pub fn read_image(message: &[u8]) -> Result<ImageMsg<'_>, CdrError> {
    let mut r = CdrReader::new(message)?;
    let sec = r.i32("header.stamp.sec")?;
    let nanosec = r.u32("header.stamp.nanosec")?;
    let frame_id = r.string("header.frame_id")?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let encoding = r.string("encoding")?;
    let is_bigendian = r.u8("is_bigendian")?;
    let step = r.u32("step")?;
    let data = r.u8_sequence("data")?;
    Ok(ImageMsg {
        stamp: Time { sec, nanosec },
        frame_id,
        height,
        width,
        encoding,
        is_bigendian,
        step,
        data,
    })
}

/// Reads a `sensor_msgs/CameraInfo`.
pub fn read_camera_info(message: &[u8]) -> Result<CameraInfo, CdrError> {
    let mut r = CdrReader::new(message)?;
    let _sec = r.i32("header.stamp.sec")?;
    let _nanosec = r.u32("header.stamp.nanosec")?;
    let _frame_id = r.string("header.frame_id")?;
    let height = r.u32("height")?;
    let width = r.u32("width")?;
    let distortion_model = r.string("distortion_model")?.to_string();
    let d = r.f64_sequence("d")?;
    let k = r.f64_array::<9>("k")?;
    let rr = r.f64_array::<9>("r")?;
    let p = r.f64_array::<12>("p")?;
    let binning_x = r.u32("binning_x")?;
    let binning_y = r.u32("binning_y")?;
    let roi = Roi {
        x_offset: r.u32("roi.x_offset")?,
        y_offset: r.u32("roi.y_offset")?,
        height: r.u32("roi.height")?,
        width: r.u32("roi.width")?,
        do_rectify: r.u8("roi.do_rectify")? != 0,
    };
    Ok(CameraInfo {
        height,
        width,
        distortion_model,
        d,
        k,
        r: rr,
        p,
        binning_x,
        binning_y,
        roi,
    })
}

impl ImageMsg<'_> {
    /// Checks that `step` and the data hold `height` rows of `width * bytes_per_pixel` bytes.
    pub fn check_geometry(&self, bytes_per_pixel: u32) -> Result<(), ImageMsgError> {
        let row = self.width as u64 * bytes_per_pixel as u64;
        let needed = self.height as u64 * self.step as u64;
        if self.width == 0
            || self.height == 0
            || (self.step as u64) < row
            || (self.data.len() as u64) < needed
        {
            return Err(ImageMsgError::Geometry {
                width: self.width,
                height: self.height,
                step: self.step,
                len: self.data.len(),
                bytes_per_pixel,
            });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_hash_of_std_msgs_string_is_the_one_ros2_publishes() {
        // The value `ros2 topic info -v /chatter` prints for std_msgs/msg/String on Jazzy.
        assert_eq!(
            type_hash(&STRING_MSG).unwrap(),
            "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
        );
    }

    #[test]
    fn the_hashes_of_the_bridges_messages_are_rosbags_ones() {
        // `get_typestore(Stores.ROS2_JAZZY).hash_rihs01(name)` of rosbags 0.11.9, an independent
        // implementation of REP 2011 over the ROS 2 Jazzy definitions (tests/zenoh/ros2_check.py
        // checks the live tokens and keys against it too).
        for (t, want) in [
            (
                &DISPARITY_IMAGE,
                "RIHS01_1ec1ff6b5bace919e4544a37f2d96ead9f81783701b7b7a4d97a09325ecf2711",
            ),
            (
                &IMAGE,
                "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47",
            ),
            (
                &POINT_CLOUD2,
                "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5",
            ),
            (
                &CAMERA_INFO,
                "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275",
            ),
        ] {
            assert_eq!(type_hash(t).unwrap(), want, "{}", t.name);
        }
    }

    #[test]
    fn referenced_types_are_transitive_and_sorted() {
        let d = hashable_description(&DISPARITY_IMAGE).unwrap();
        let order: Vec<usize> = [
            "builtin_interfaces/msg/Time",
            "sensor_msgs/msg/Image",
            "sensor_msgs/msg/RegionOfInterest",
            "std_msgs/msg/Header",
        ]
        .iter()
        .map(|n| d.find(&format!("{{\"type_name\": \"{n}\"")).unwrap())
        .collect();
        assert!(order.windows(2).all(|w| w[0] < w[1]), "{d}");
    }

    #[test]
    fn dds_names_are_mangled_like_rmw_zenoh_cpp() {
        assert_eq!(dds_type_name(&IMAGE), "sensor_msgs::msg::dds_::Image_");
        assert_eq!(
            dds_type_name(&DISPARITY_IMAGE),
            "stereo_msgs::msg::dds_::DisparityImage_"
        );
    }

    #[test]
    fn a_camera_info_reads_back_as_written() {
        let info = CameraInfo {
            height: 240,
            width: 320,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1, 0.0, 0.0, 0.0, 0.0],
            k: [300.0, 0.0, 160.0, 0.0, 300.0, 120.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                300.0, 0.0, 160.0, -36.0, 0.0, 300.0, 120.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 1,
            binning_y: 2,
            roi: Roi {
                x_offset: 1,
                y_offset: 2,
                height: 3,
                width: 4,
                do_rectify: true,
            },
        };
        let mut w = CdrWriter::default();
        write_camera_info(&mut w, Time::default(), "cam", &info);
        assert_eq!(read_camera_info(w.bytes()).unwrap(), info);
        for len in 0..w.bytes().len() {
            assert!(read_camera_info(&w.bytes()[..len]).is_err(), "length {len}");
        }
    }

    #[test]
    fn an_image_reads_back_as_written() {
        let mut w = CdrWriter::default();
        let stamp = Time::from_nanos(1_700_000_000_123_456_789);
        write_image_u8(&mut w, stamp, "cam", 2, 1, "rgb8", 6, &[1, 2, 3, 4, 5, 6]);
        let m = read_image(w.bytes()).unwrap();
        assert_eq!(m.stamp, stamp);
        assert_eq!(stamp.nanos(), 1_700_000_000_123_456_789);
        assert_eq!(
            (m.frame_id, m.width, m.height, m.encoding, m.step),
            ("cam", 2, 1, "rgb8", 6)
        );
        assert_eq!(m.data, &[1, 2, 3, 4, 5, 6]);
        m.check_geometry(3).unwrap();
        assert!(m.check_geometry(4).is_err());
        // Every truncation of it is refused, never read past its end.
        for len in 0..w.bytes().len() {
            assert!(read_image(&w.bytes()[..len]).is_err(), "length {len}");
        }
    }
}
