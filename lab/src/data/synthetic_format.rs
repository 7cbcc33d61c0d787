//! The on-disk layout `didsee synth` writes and `didsee eval --dataset synthetic` reads
//! (also in docs/synthetic.md):
//!
//! ```text
//! DIR/dataset.json          {"format": "didsee-synthetic", "version": 1, "seed": S, "count": N,
//!                            "width": W, "height": H,
//!                            "intrinsics": {"fx": .., "fy": .., "cx": .., "cy": ..},
//!                            "depth_range_m": [0.3, 1.5], "depth_scale_m": 0.0001,
//!                            "classes": ["background", "diffuse", "transparent", "specular"],
//!                            "generator": "didsee <version>"}
//! DIR/NNNNNN_rgb.png        8-bit RGB
//! DIR/NNNNNN_depth_raw.png  16-bit; value * depth_scale_m = metres, 0 = no depth (the simulated
//!                           active-stereo sensor)
//! DIR/NNNNNN_depth_gt.png   16-bit, same scale, 0 = invalid (true first-surface depth, objects
//!                           included)
//! DIR/NNNNNN_class.png      8-bit class id: 0 background (table and wall), 1 diffuse object,
//!                           2 transparent, 3 specular
//! DIR/NNNNNN_mask.png       8-bit, 255 = transparent or specular object, 0 = not
//! DIR/NNNNNN_meta.json      {"index": i, "objects": [{"shape", "material", "centre_m",
//!                            "size_m", "yaw_deg", "colour"}], "camera": {pose}, "lights": [..],
//!                            "wall_distance_m", "table_texture", "wall_texture"}
//! ```
//!
//! NNNNNN is the zero-padded 6-digit frame index, 0..N. Depth units are 0.1 mm, so u16 covers
//! 6.5 m. Intrinsics are those of every frame (pinhole, pixels, principal point at the image
//! centre: `cx = W/2 - 0.5`). World frame of meta.json: metres, z up, the table is z = 0;
//! camera axes x right, y down, z forward. `dataset.json` is written last: a folder without it
//! is an unfinished generation.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::io::write;
use crate::LabError;

pub const DATASET_JSON: &str = "dataset.json";
pub const FORMAT: &str = "didsee-synthetic";
pub const VERSION: u32 = 1;
/// Metres per unit of the 16-bit depth PNGs.
pub const DEPTH_SCALE_M: f64 = 0.0001;

pub const RGB: &str = "rgb.png";
pub const DEPTH_RAW: &str = "depth_raw.png";
pub const DEPTH_GT: &str = "depth_gt.png";
pub const CLASS: &str = "class.png";
pub const MASK: &str = "mask.png";
pub const META: &str = "meta.json";

/// `DIR/NNNNNN_<suffix>`.
pub fn frame_path(dir: &Path, index: usize, suffix: &str) -> PathBuf {
    dir.join(format!("{index:06}_{suffix}"))
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct IntrinsicsJson {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetInfo {
    pub format: String,
    pub version: u32,
    pub seed: u64,
    pub count: usize,
    pub width: usize,
    pub height: usize,
    pub intrinsics: IntrinsicsJson,
    pub depth_range_m: [f64; 2],
    pub depth_scale_m: f64,
    pub classes: Vec<String>,
    pub generator: String,
}

/// Metres to depth-PNG units: 0 for no depth or beyond the u16 range.
pub fn depth_units(d_m: f32) -> u16 {
    if !(d_m.is_finite() && d_m > 0.0) {
        return 0;
    }
    let v = (f64::from(d_m) / DEPTH_SCALE_M).round();
    if v > f64::from(u16::MAX) {
        0
    } else {
        (v as u16).max(1)
    }
}

/// One frame of the synthetic layout, row-major `width * height`.
#[derive(Debug, Clone)]
pub struct Frame {
    pub index: usize,
    pub width: usize,
    pub height: usize,
    /// 8-bit RGB.
    pub rgb: Vec<u8>,
    /// Simulated sensor depth, metres, NaN = no depth.
    pub raw_m: Vec<f32>,
    /// True first-surface depth, metres, NaN = nothing hit.
    pub gt_m: Vec<f32>,
    /// Class ids into [`CLASS_NAMES`](super::sample::CLASS_NAMES).
    pub class: Vec<u8>,
    /// What `NNNNNN_meta.json` holds.
    pub meta: serde_json::Value,
}

/// Writes the six files of one frame.
pub fn write_frame(dir: &Path, frame: &Frame) -> Result<(), LabError> {
    let (w, h, i) = (frame.width, frame.height, frame.index);
    write::rgb8(&frame_path(dir, i, RGB), w, h, frame.rgb.clone())?;
    let units = |d: &[f32]| d.iter().map(|&z| depth_units(z)).collect::<Vec<u16>>();
    write::gray16(&frame_path(dir, i, DEPTH_RAW), w, h, units(&frame.raw_m))?;
    write::gray16(&frame_path(dir, i, DEPTH_GT), w, h, units(&frame.gt_m))?;
    write::gray8(&frame_path(dir, i, CLASS), w, h, frame.class.clone())?;
    let mask = frame
        .class
        .iter()
        .map(|&c| if c == 2 || c == 3 { 255 } else { 0 })
        .collect();
    write::gray8(&frame_path(dir, i, MASK), w, h, mask)?;
    write::json(&frame_path(dir, i, META), &frame.meta)
}
