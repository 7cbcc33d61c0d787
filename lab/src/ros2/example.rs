//! A small ROS 2 recording of synthetic tabletop frames, laid out as a RealSense driver
//! records it: colour, depth aligned to colour (16UC1 millimetres) and both CameraInfos, at
//! 30 Hz with depth stamped 1 ms after colour. For trying `didsee bag` without a camera,
//! and for its tests.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use mcap::records::MessageHeader;
use mcap::WriteOptions;

use super::msgs::{self, CameraInfo, Header, Image, RegionOfInterest, Time};
use crate::error::PathContext;
use crate::synth::{render_frame, SynthConfig};
use crate::LabError;

pub const COLOUR_TOPIC: &str = "/camera/color/image_raw";
pub const DEPTH_TOPIC: &str = "/camera/aligned_depth_to_color/image_raw";
pub const DEPTH_INFO_TOPIC: &str = "/camera/aligned_depth_to_color/camera_info";
pub const COLOUR_INFO_TOPIC: &str = "/camera/color/camera_info";
/// The first frame's colour stamp.
pub const FIRST_STAMP: Time = Time {
    sec: 1_700_000_000,
    nanosec: 0,
};
/// Frame period, nanoseconds (30 Hz).
pub const PERIOD_NS: u64 = 33_333_333;

fn stamp(ns_after_first: u64) -> Time {
    let t = FIRST_STAMP.as_nanos() as u64 + ns_after_first;
    Time {
        sec: (t / 1_000_000_000) as i32,
        nanosec: (t % 1_000_000_000) as u32,
    }
}

/// Writes `count` frames of `width` x `height` (synthetic seed `seed`) to `path`.
pub fn write(
    path: &Path,
    count: usize,
    width: u32,
    height: u32,
    seed: u64,
) -> Result<(), LabError> {
    let cfg = SynthConfig {
        seed,
        count,
        width: width as usize,
        height: height as usize,
    };
    cfg.validate()?;
    let k = cfg.intrinsics();
    let file = File::create(path).at(path)?;
    let fail = |e: mcap::McapError| LabError::write(path, e);
    let mut w = WriteOptions::new()
        .profile("ros2")
        .create(BufWriter::new(file))
        .map_err(fail)?;
    let none = BTreeMap::new();
    let image = w
        .add_schema(msgs::IMAGE, "ros2msg", msgs::image_schema().as_bytes())
        .map_err(fail)?;
    let info_schema = w
        .add_schema(msgs::CAMERA_INFO, "ros2msg", CAMERA_INFO_SCHEMA.as_bytes())
        .map_err(fail)?;
    let colour_ch = w
        .add_channel(image, COLOUR_TOPIC, "cdr", &none)
        .map_err(fail)?;
    let depth_ch = w
        .add_channel(image, DEPTH_TOPIC, "cdr", &none)
        .map_err(fail)?;
    let depth_info_ch = w
        .add_channel(info_schema, DEPTH_INFO_TOPIC, "cdr", &none)
        .map_err(fail)?;
    let colour_info_ch = w
        .add_channel(info_schema, COLOUR_INFO_TOPIC, "cdr", &none)
        .map_err(fail)?;
    let frame_id = "camera_color_optical_frame".to_string();
    let mut sequence = 0u32;
    for i in 0..count {
        let f = render_frame(&cfg, i);
        let t_colour = i as u64 * PERIOD_NS;
        let t_depth = t_colour + 1_000_000;
        let header = |t| Header {
            stamp: stamp(t),
            frame_id: frame_id.clone(),
        };
        let info = CameraInfo {
            header: header(t_depth),
            height,
            width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [
                f64::from(k.fx),
                0.0,
                f64::from(k.cx),
                0.0,
                f64::from(k.fy),
                f64::from(k.cy),
                0.0,
                0.0,
                1.0,
            ],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                f64::from(k.fx),
                0.0,
                f64::from(k.cx),
                0.0,
                0.0,
                f64::from(k.fy),
                f64::from(k.cy),
                0.0,
                0.0,
                0.0,
                1.0,
                0.0,
            ],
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
        let colour = Image {
            header: header(t_colour),
            height,
            width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: width * 3,
            data: f.rgb.into(),
        };
        let mm: Vec<u8> = f
            .raw_m
            .iter()
            .flat_map(|&z| {
                let u = if z.is_finite() && z > 0.0 {
                    (z * 1000.0).round().clamp(1.0, 65535.0) as u16
                } else {
                    0
                };
                u.to_le_bytes()
            })
            .collect();
        let depth = Image {
            header: header(t_depth),
            height,
            width,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: width * 2,
            data: mm.into(),
        };
        let mut put = |channel_id, t: u64, data: Vec<u8>| {
            sequence += 1;
            // Logged 2 ms after the stamp, as a recorder receives it.
            let log_time = stamp(t + 2_000_000).as_nanos() as u64;
            let h = MessageHeader {
                channel_id,
                sequence,
                log_time,
                publish_time: log_time,
            };
            w.write_to_known_channel(&h, &data).map_err(fail)
        };
        let enc = |e: msgs::CdrError| LabError::write(path, e);
        let info_bytes = msgs::encode(&info, 0).map_err(enc)?;
        put(colour_info_ch, t_colour, info_bytes.clone())?;
        let colour_bytes = msgs::encode(&colour, colour.data.len()).map_err(enc)?;
        put(colour_ch, t_colour, colour_bytes)?;
        put(depth_info_ch, t_depth, info_bytes)?;
        let depth_bytes = msgs::encode(&depth, depth.data.len()).map_err(enc)?;
        put(depth_ch, t_depth, depth_bytes)?;
    }
    w.finish().map_err(fail)?;
    Ok(())
}

/// `sensor_msgs/msg/CameraInfo` as rosbag2 stores it (only readers that parse schemas use it).
const CAMERA_INFO_SCHEMA: &str = "std_msgs/Header header\nuint32 height\nuint32 width\n\
string distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\n\
uint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n\
================================================================================\n\
MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n\
================================================================================\n\
MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n\
================================================================================\n\
MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n\
uint32 width\nbool do_rectify\n";
