//! DREDS (synthetic) and STD (real): one folder of `NNNN_*` files per scene, EXR depth in
//! metres, an instance mask and a `meta.txt` whose material column gives the object mask and
//! the material class map.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use didsee_proto::{DepthRange, DepthRangePreset};

use super::dataset::{bad_split, Dataset, OpenOptions};
use super::sample::{valid_or_nan, Intrinsics, Sample};
use crate::io::read as io;
use crate::LabError;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    Dreds,
    Std,
}

impl Variant {
    fn title(self) -> &'static str {
        match self {
            Variant::Dreds => "DREDS",
            Variant::Std => "STD",
        }
    }
    /// Input depth suffix, then GT suffixes in order of preference.
    fn files(self) -> (&'static str, &'static [&'static str]) {
        match self {
            Variant::Dreds => ("_simDepthImage.exr", &["_depth_120.exr", "_depth_0.exr"]),
            Variant::Std => ("_depth_415.exr", &["_gt_depth.exr"]),
        }
    }
    fn layout(self) -> String {
        let (raw, gt) = self.files();
        format!(
            "<root>[/<split>]/<scene>/NNNN_color.png with NNNN{raw}, NNNN{} (float32 metres), \
             NNNN_mask.exr or NNNN_mask.png, NNNN_meta.txt",
            gt.join(" or NNNN")
        )
    }
}

/// The simulator's intrinsics (SwinDRNet's defaults), for 640x360 frames.
const FOCAL_PX: f32 = 446.31;
const DEFAULT_WIDTH: usize = 640;
/// `meta.txt` material ids (0/1 diffuse).
const MATERIAL_TRANSPARENT: i64 = 2;
const MATERIAL_SPECULAR: i64 = 3;
/// Mask value of pixels that belong to no instance.
const MASK_NONE: u32 = 255;

#[derive(Debug)]
pub struct Dreds {
    variant: Variant,
    split: String,
    root: PathBuf,
    /// Frame path prefixes, e.g. `<root>/test/00012/0003`.
    frames: Vec<PathBuf>,
}

fn collect_frames(dir: &Path, out: &mut Vec<PathBuf>) -> Result<(), LabError> {
    let entries = std::fs::read_dir(dir).map_err(|source| LabError::Read {
        path: dir.to_path_buf(),
        source,
    })?;
    for e in entries.flatten() {
        let path = e.path();
        if path.is_dir() {
            collect_frames(&path, out)?;
        } else if let Some(stem) = e
            .file_name()
            .to_str()
            .and_then(|n| n.strip_suffix("_color.png"))
        {
            out.push(dir.join(stem));
        }
    }
    Ok(())
}

impl Dreds {
    pub fn open(root: &Path, variant: Variant, opts: &OpenOptions) -> Result<Self, LabError> {
        let (dir, split) = match &opts.split {
            None => (root.to_path_buf(), "whole root".to_string()),
            Some(s) => {
                let dir = root.join(s);
                if !dir.is_dir() {
                    let mut subs: Vec<String> = std::fs::read_dir(root)
                        .into_iter()
                        .flatten()
                        .flatten()
                        .filter(|e| e.path().is_dir())
                        .filter_map(|e| e.file_name().to_str().map(str::to_string))
                        .collect();
                    subs.sort();
                    return Err(bad_split(
                        variant.title(),
                        s,
                        &format!("sub-folders of the root: {}", subs.join(", ")),
                    ));
                }
                (dir, s.clone())
            }
        };
        let mut frames = Vec::new();
        collect_frames(&dir, &mut frames)?;
        if frames.is_empty() {
            return Err(LabError::Layout {
                root: dir,
                dataset: variant.title(),
                expected: variant.layout(),
            });
        }
        frames.sort();
        Ok(Self {
            variant,
            split,
            root: root.to_path_buf(),
            frames,
        })
    }
}

fn with_suffix(prefix: &Path, suffix: &str) -> PathBuf {
    let mut p = prefix.as_os_str().to_owned();
    p.push(suffix);
    PathBuf::from(p)
}

/// Instance id -> material, from `meta.txt`: `index label folder name scale material quat(4)
/// translation(3)` per line (SwinDRNet's reader).
fn read_materials(path: &Path) -> Result<HashMap<u32, i64>, LabError> {
    let text = io::text(path, "instance meta.txt")?;
    let mut out = HashMap::new();
    for (n, line) in text.lines().enumerate() {
        let f: Vec<&str> = line.split_whitespace().collect();
        if f.is_empty() {
            continue;
        }
        let parsed = (f.len() >= 6)
            .then(|| Some((f[0].parse::<u32>().ok()?, f[5].parse::<i64>().ok()?)))
            .flatten();
        let Some((id, material)) = parsed else {
            return Err(LabError::malformed(
                path,
                format!(
                    "line {}: expected 'index label folder name scale material ...' with integer \
                     index and material, got '{line}'",
                    n + 1
                ),
            ));
        };
        out.insert(id, material);
    }
    Ok(out)
}

fn read_mask(prefix: &Path, size: (usize, usize)) -> Result<Vec<u32>, LabError> {
    let exr = with_suffix(prefix, "_mask.exr");
    let png = with_suffix(prefix, "_mask.png");
    if exr.is_file() {
        let (w, h, r) = io::exr_first_channel(&exr)?;
        io::same_size(&exr, "mask", (w, h), size)?;
        // The EXR stores id / 255 in R.
        Ok(r.iter()
            .map(|&v| (v * 255.0).round().clamp(0.0, 65535.0) as u32)
            .collect())
    } else if png.is_file() {
        let (w, h, l) = io::labels(&png)?;
        io::same_size(&png, "mask", (w, h), size)?;
        Ok(l.into_iter().map(u32::from).collect())
    } else {
        Err(LabError::Missing {
            path: exr,
            what: "instance mask (_mask.exr or _mask.png)".into(),
        })
    }
}

impl Dataset for Dreds {
    fn name(&self) -> &'static str {
        match self.variant {
            Variant::Dreds => "dreds",
            Variant::Std => "std",
        }
    }
    fn split(&self) -> String {
        self.split.clone()
    }
    fn range(&self) -> DepthRange {
        let preset = match self.variant {
            Variant::Dreds => DepthRangePreset::Dreds,
            Variant::Std => DepthRangePreset::Std,
        };
        preset.range().unwrap_or(DepthRange {
            min_m: 0.0,
            max_m: 3.5,
        })
    }
    fn has_class_map(&self) -> bool {
        true
    }
    fn notes(&self) -> Vec<String> {
        vec![format!(
            "intrinsics: the simulator's fx = fy = {FOCAL_PX} px at 640 px wide, principal \
             point at the centre (no per-frame calibration ships with {})",
            self.variant.title()
        )]
    }
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn load(&self, index: usize) -> Result<Sample, LabError> {
        let Some(prefix) = self.frames.get(index) else {
            return Err(LabError::Options(format!(
                "{}: no sample {index}",
                self.variant.title()
            )));
        };
        let (w, h, rgb) = io::rgb8(&with_suffix(prefix, "_color.png"))?;
        let exr_depth = |path: PathBuf| -> Result<Vec<f32>, LabError> {
            let (dw, dh, d) = io::exr_first_channel(&path)?;
            io::same_size(&path, "depth", (dw, dh), (w, h))?;
            Ok(d.into_iter().map(valid_or_nan).collect())
        };
        let (raw_suffix, gt_suffixes) = self.variant.files();
        let raw_depth_m = exr_depth(with_suffix(prefix, raw_suffix))?;
        let gt_path = gt_suffixes
            .iter()
            .map(|s| with_suffix(prefix, s))
            .find(|p| p.is_file())
            .unwrap_or_else(|| with_suffix(prefix, gt_suffixes[0]));
        let gt_depth_m = exr_depth(gt_path)?;
        let mask = read_mask(prefix, (w, h))?;
        let materials = read_materials(&with_suffix(prefix, "_meta.txt"))?;
        let class_map: Vec<u8> = mask
            .iter()
            .map(
                |id| match (*id != MASK_NONE).then(|| materials.get(id)).flatten() {
                    Some(&MATERIAL_TRANSPARENT) => 2,
                    Some(&MATERIAL_SPECULAR) => 3,
                    Some(_) => 1,
                    None => 0,
                },
            )
            .collect();
        let f = FOCAL_PX * w as f32 / DEFAULT_WIDTH as f32;
        let id = prefix
            .strip_prefix(&self.root)
            .unwrap_or(prefix)
            .to_string_lossy()
            .into_owned();
        Ok(Sample {
            id,
            width: w,
            height: h,
            rgb,
            raw_depth_m,
            gt_depth_m,
            object_mask: class_map.iter().map(|&c| c != 0).collect(),
            class_map: Some(class_map),
            intrinsics: Intrinsics {
                fx: f,
                fy: f,
                cx: w as f32 * 0.5 - 0.5,
                cy: h as f32 * 0.5 - 0.5,
            },
        })
    }
}
