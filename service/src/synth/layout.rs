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

use image::{ImageBuffer, Luma, Rgb};
use serde::{Deserialize, Serialize};

use super::scene::{Material, Scene, Shape};
use super::{Frame, SynthError};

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

/// Round for readable, stable JSON.
fn r(x: f32) -> f64 {
    // `+ 0.0` turns -0.0 into 0.0.
    (f64::from(x) * 1e6).round() / 1e6 + 0.0
}

fn v3(v: glam::Vec3) -> [f64; 3] {
    [r(v.x), r(v.y), r(v.z)]
}

#[derive(Serialize)]
struct ObjectMeta {
    shape: Shape,
    material: Material,
    /// Centre of the bounding box, world metres.
    centre_m: [f64; 3],
    /// Full extents in the object's frame (x, y footprint, z height).
    size_m: [f64; 3],
    yaw_deg: f64,
    colour: [f64; 3],
    #[serde(skip_serializing_if = "Option::is_none")]
    ior: Option<f64>,
}

#[derive(Serialize)]
struct CameraMeta {
    position_m: [f64; 3],
    look_at_m: [f64; 3],
    distance_m: f64,
    yaw_deg: f64,
    pitch_deg: f64,
    /// Columns x (right), y (down), z (forward) of the camera-to-world rotation, as rows.
    rotation_camera_to_world: [[f64; 3]; 3],
}

#[derive(Serialize)]
struct LightMeta {
    position_m: [f64; 3],
    colour: [f64; 3],
}

#[derive(Serialize)]
struct FrameMeta {
    index: usize,
    objects: Vec<ObjectMeta>,
    camera: CameraMeta,
    lights: Vec<LightMeta>,
    wall_distance_m: f64,
    table_texture: &'static str,
    wall_texture: &'static str,
}

/// `NNNNNN_meta.json` of a frame.
pub fn frame_meta(index: usize, scene: &Scene) -> serde_json::Value {
    let c = &scene.camera;
    let meta = FrameMeta {
        index,
        objects: scene
            .objects
            .iter()
            .map(|o| ObjectMeta {
                shape: o.shape,
                material: o.material,
                centre_m: v3(o.centre()),
                size_m: v3(o.size),
                yaw_deg: r(o.yaw.to_degrees()),
                colour: v3(o.colour),
                ior: (o.material == Material::Transparent).then(|| r(o.ior)),
            })
            .collect(),
        camera: CameraMeta {
            position_m: v3(c.position),
            look_at_m: v3(c.look_at),
            distance_m: r(c.distance),
            yaw_deg: r(c.yaw.to_degrees()),
            pitch_deg: r(c.pitch.to_degrees()),
            rotation_camera_to_world: [
                [r(c.right.x), r(c.down.x), r(c.forward.x)],
                [r(c.right.y), r(c.down.y), r(c.forward.y)],
                [r(c.right.z), r(c.down.z), r(c.forward.z)],
            ],
        },
        lights: scene
            .lights
            .iter()
            .map(|l| LightMeta {
                position_m: v3(l.position),
                colour: v3(l.colour),
            })
            .collect(),
        wall_distance_m: r(scene.wall_distance),
        table_texture: scene.table.name(),
        wall_texture: scene.wall.name(),
    };
    serde_json::to_value(meta).unwrap_or(serde_json::Value::Null)
}

fn write_err(path: &Path, e: impl ToString) -> SynthError {
    SynthError::Write {
        path: path.to_path_buf(),
        reason: e.to_string(),
    }
}

fn save_u8(path: &Path, w: usize, h: usize, data: Vec<u8>) -> Result<(), SynthError> {
    let img: ImageBuffer<Luma<u8>, _> = ImageBuffer::from_raw(w as u32, h as u32, data)
        .ok_or_else(|| write_err(path, "buffer size does not match the image size"))?;
    img.save(path).map_err(|e| write_err(path, e))
}

fn save_u16(path: &Path, w: usize, h: usize, data: Vec<u16>) -> Result<(), SynthError> {
    let img: ImageBuffer<Luma<u16>, _> = ImageBuffer::from_raw(w as u32, h as u32, data)
        .ok_or_else(|| write_err(path, "buffer size does not match the image size"))?;
    img.save(path).map_err(|e| write_err(path, e))
}

pub fn write_json(path: &Path, value: &impl Serialize) -> Result<(), SynthError> {
    let mut text = serde_json::to_string_pretty(value).map_err(|e| write_err(path, e))?;
    text.push('\n');
    std::fs::write(path, text).map_err(|e| write_err(path, e))
}

/// Writes the six files of one frame.
pub fn write_frame(dir: &Path, frame: &Frame) -> Result<(), SynthError> {
    let (w, h, i) = (frame.width, frame.height, frame.index);
    let path = frame_path(dir, i, RGB);
    let rgb: ImageBuffer<Rgb<u8>, _> = ImageBuffer::from_raw(w as u32, h as u32, frame.rgb.clone())
        .ok_or_else(|| write_err(&path, "buffer size does not match the image size"))?;
    rgb.save(&path).map_err(|e| write_err(&path, e))?;
    let units = |d: &[f32]| d.iter().map(|&z| depth_units(z)).collect::<Vec<u16>>();
    save_u16(&frame_path(dir, i, DEPTH_RAW), w, h, units(&frame.raw_m))?;
    save_u16(&frame_path(dir, i, DEPTH_GT), w, h, units(&frame.gt_m))?;
    save_u8(&frame_path(dir, i, CLASS), w, h, frame.class.clone())?;
    let mask = frame
        .class
        .iter()
        .map(|&c| if c == 2 || c == 3 { 255 } else { 0 })
        .collect();
    save_u8(&frame_path(dir, i, MASK), w, h, mask)?;
    write_json(&frame_path(dir, i, META), &frame.meta)
}
