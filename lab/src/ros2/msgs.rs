//! The ROS 2 messages a bag carries, as their `.msg` files define them, and their CDR form.
//!
//! Field order and types follow `sensor_msgs` / `std_msgs` / `builtin_interfaces` exactly: CDR
//! is not self-describing, so the struct layout *is* the wire format. A serialised message is
//! the 4-byte encapsulation header (`00 01 00 00`: plain CDR, little endian) and the fields,
//! each aligned to its own size from the end of that header.

use std::borrow::Cow;

use byteorder::{BigEndian, LittleEndian};
use serde::{Deserialize, Serialize};

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn as_nanos(self) -> i64 {
        i64::from(self.sec) * 1_000_000_000 + i64::from(self.nanosec)
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `sensor_msgs/msg/Image`; `data` borrows from the message it was read from.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    /// Bytes per row (rows may be padded).
    pub step: u32,
    #[serde(borrow, with = "serde_bytes")]
    pub data: Cow<'a, [u8]>,
}

/// `sensor_msgs/msg/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/msg/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    /// Row-major 3x3 intrinsic matrix [fx 0 cx; 0 fy cy; 0 0 1] of the raw image.
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

/// `sensor_msgs/msg/PointField`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    /// [`PointField::FLOAT32`], ...
    pub datatype: u8,
    pub count: u32,
}

impl PointField {
    pub const FLOAT32: u8 = 7;
}

/// `sensor_msgs/msg/PointCloud2`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PointCloud2<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(borrow, with = "serde_bytes")]
    pub data: Cow<'a, [u8]>,
    pub is_dense: bool,
}

/// Why a message could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CdrError {
    #[error("shorter than the 4-byte CDR encapsulation header")]
    NoHeader,
    #[error(
        "encapsulation {0:#06x} is not plain CDR (allowed: 0x0000 big endian, 0x0001 little \
         endian; XCDR2 recordings are not supported)"
    )]
    Representation(u16),
    #[error("{0}")]
    Fields(String),
}

const CDR_BE: u16 = 0x0000;
const CDR_LE: u16 = 0x0001;

/// Reads a CDR-serialised message (either byte order).
pub fn decode<'a, T: Deserialize<'a>>(bytes: &'a [u8]) -> Result<T, CdrError> {
    let [a, b, _, _, ..] = bytes else {
        return Err(CdrError::NoHeader);
    };
    let body = &bytes[4..];
    let fields = |e: cdr_encoding::Error| CdrError::Fields(e.to_string());
    match u16::from_be_bytes([*a, *b]) {
        CDR_LE => cdr_encoding::from_bytes::<T, LittleEndian>(body).map_err(fields),
        CDR_BE => cdr_encoding::from_bytes::<T, BigEndian>(body).map_err(fields),
        other => Err(CdrError::Representation(other)),
    }
    .map(|(t, _)| t)
}

/// Serialises `msg` as ROS 2 writes it: plain CDR, little endian.
pub fn encode<T: Serialize>(msg: &T, size_hint: usize) -> Result<Vec<u8>, CdrError> {
    let mut out = Vec::with_capacity(size_hint + 64);
    out.extend_from_slice(&[0x00, 0x01, 0x00, 0x00]);
    cdr_encoding::to_writer::<T, LittleEndian, _>(&mut out, msg)
        .map_err(|e| CdrError::Fields(e.to_string()))?;
    Ok(out)
}

/// Encodes `msg`, whose last byte-sequence field is empty and followed by `after` bytes of
/// fields, with `len` bytes written by `fill` in that field: large images and clouds are
/// written once, in place, instead of built and then copied.
pub fn encode_with_bytes<T: Serialize>(
    msg: &T,
    after: usize,
    len: usize,
    fill: impl FnOnce(&mut [u8]),
) -> Result<Vec<u8>, CdrError> {
    let mut bytes = encode(msg, len)?;
    let at = bytes
        .len()
        .checked_sub(after + 4)
        .filter(|&at| bytes[at..at + 4] == [0; 4])
        .ok_or_else(|| CdrError::Fields("the byte sequence to fill is not empty".into()))?;
    let len32 = u32::try_from(len)
        .map_err(|_| CdrError::Fields(format!("{len} bytes do not fit a CDR sequence")))?;
    let tail = bytes.split_off(at + 4);
    bytes[at..at + 4].copy_from_slice(&len32.to_le_bytes());
    let start = bytes.len();
    bytes.resize(start + len, 0);
    fill(&mut bytes[start..]);
    bytes.extend_from_slice(&tail);
    Ok(bytes)
}

/// Schema names as MCAP's `ros2msg` encoding names them.
pub const IMAGE: &str = "sensor_msgs/msg/Image";
pub const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
pub const POINT_CLOUD2: &str = "sensor_msgs/msg/PointCloud2";

const SEPARATOR: &str =
    "================================================================================\n";

const HEADER_MSG: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";
const TIME_MSG: &str = "int32 sec\nuint32 nanosec\n";

/// The `ros2msg` schema text of `sensor_msgs/msg/Image`: the message, then each type it
/// uses, as rosbag2 writes it.
pub fn image_schema() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 \
         is_bigendian\nuint32 step\nuint8[] data\n{SEPARATOR}MSG: std_msgs/Header\n\
         {HEADER_MSG}{SEPARATOR}MSG: builtin_interfaces/Time\n{TIME_MSG}"
    )
}

/// The `ros2msg` schema text of `sensor_msgs/msg/PointCloud2`.
pub fn point_cloud2_schema() -> String {
    format!(
        "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool \
         is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n\
         {SEPARATOR}MSG: std_msgs/Header\n{HEADER_MSG}{SEPARATOR}MSG: builtin_interfaces/Time\n\
         {TIME_MSG}{SEPARATOR}MSG: sensor_msgs/PointField\nuint8 INT8    = 1\nuint8 UINT8   = 2\n\
         uint8 INT16   = 3\nuint8 UINT16  = 4\nuint8 INT32   = 5\nuint8 UINT32  = 6\n\
         uint8 FLOAT32 = 7\nuint8 FLOAT64 = 8\nstring name\nuint32 offset\nuint8  datatype\n\
         uint32 count\n"
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header() -> Header {
        Header {
            stamp: Time {
                sec: 12,
                nanosec: 345,
            },
            frame_id: "camera_color_optical_frame".into(),
        }
    }

    #[test]
    fn an_image_has_the_bytes_ros_2_writes() {
        let img = Image {
            header: Header {
                stamp: Time { sec: 1, nanosec: 2 },
                frame_id: "f".into(),
            },
            height: 1,
            width: 2,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: 2,
            data: Cow::Borrowed(&[7, 9]),
        };
        let bytes = encode(&img, 0).unwrap();
        #[rustfmt::skip]
        let want: &[u8] = &[
            0, 1, 0, 0, // encapsulation: CDR little endian
            1, 0, 0, 0, 2, 0, 0, 0, // stamp
            2, 0, 0, 0, b'f', 0, 0, 0, // frame_id "f\0", padded to 4
            1, 0, 0, 0, 2, 0, 0, 0, // height, width
            6, 0, 0, 0, b'm', b'o', b'n', b'o', b'8', 0, // encoding
            0, // is_bigendian
            0, // padding to 4
            2, 0, 0, 0, // step
            2, 0, 0, 0, 7, 9, // data
        ];
        assert_eq!(bytes, want);
        let back: Image = decode(&bytes).unwrap();
        assert_eq!(back.header, img.header);
        assert_eq!(&*back.data, &[7, 9]);
        assert!(matches!(back.data, Cow::Borrowed(_)), "data is not copied");
    }

    #[test]
    fn camera_info_aligns_doubles_to_eight() {
        let info = CameraInfo {
            header: header(),
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d: vec![0.1, 0.0, 0.0, 0.0, 0.0],
            k: [600.0, 0.0, 320.0, 0.0, 601.0, 240.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [0.0; 12],
            binning_x: 0,
            binning_y: 0,
            roi: RegionOfInterest {
                x_offset: 0,
                y_offset: 0,
                height: 0,
                width: 0,
                do_rectify: false,
            },
        };
        let bytes = encode(&info, 0).unwrap();
        let back: CameraInfo = decode(&bytes).unwrap();
        assert_eq!(back, info);
        // Payload offsets: frame_id ends at 39, height at 40, distortion_model's length at 48
        // and "plumb_bob\0" at 52..62, d's length at 64, its first double at 72 (not 68).
        let first_double = 4 + 72;
        assert_eq!(
            &bytes[first_double..first_double + 8],
            &0.1f64.to_le_bytes()
        );
    }

    #[test]
    fn big_endian_messages_are_read() {
        let mut bytes = vec![0, 0, 0, 0];
        bytes.extend_from_slice(&7i32.to_be_bytes());
        bytes.extend_from_slice(&8u32.to_be_bytes());
        assert_eq!(decode::<Time>(&bytes), Ok(Time { sec: 7, nanosec: 8 }));
    }

    #[test]
    fn bad_messages_say_why() {
        assert_eq!(decode::<Time>(&[0, 1]), Err(CdrError::NoHeader));
        let e = decode::<Time>(&[0, 7, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8]).unwrap_err();
        assert!(e.to_string().contains("0x0007"), "{e}");
        let e = decode::<Image>(&encode(&header(), 0).unwrap()).unwrap_err();
        assert!(matches!(e, CdrError::Fields(_)), "{e}");
        // A sequence claiming 4 GiB in a short message is refused, not allocated.
        let empty = Image {
            header: header(),
            height: 0,
            width: 0,
            encoding: "mono8".into(),
            is_bigendian: 0,
            step: 0,
            data: Cow::Borrowed(&[]),
        };
        let mut huge = encode(&empty, 0).unwrap();
        let n = huge.len();
        huge[n - 4..].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode::<Image>(&huge).is_err());
    }
}
