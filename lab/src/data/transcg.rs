//! TransCG (the DFNet release): scene lists in `metadata.json`, two cameras per view.

use std::path::{Path, PathBuf};

use didsee_proto::{DepthRange, DepthRangePreset};
use serde_json::Value;

use super::dataset::{bad_split, Dataset, OpenOptions};
use super::sample::{valid_or_nan, Intrinsics, Sample};
use crate::io::read as io;
use crate::LabError;

const LAYOUT: &str = "<root>/metadata.json (train/test scene ids), \
    camera_intrinsics/{1-camIntrinsics-D435,2-camIntrinsics-L515}.npy, scene{N}/metadata.json, \
    scene{N}/{view}/rgb{c}.png, depth{c}.png, depth{c}-gt.png, depth{c}-gt-mask.png (c = 1 D435, 2 L515)";

/// The resolution the intrinsics files are calibrated for.
const CALIBRATED_SIZE: (usize, usize) = (1280, 720);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Camera {
    D435 = 1,
    L515 = 2,
}

impl Camera {
    fn metres_per_unit(self) -> f32 {
        match self {
            Camera::D435 => 0.001,
            Camera::L515 => 0.00025,
        }
    }
    fn name(self) -> &'static str {
        match self {
            Camera::D435 => "d435",
            Camera::L515 => "l515",
        }
    }
}

#[derive(Debug)]
pub struct TransCg {
    root: PathBuf,
    split: String,
    cameras: &'static str,
    intrinsics: [Option<Intrinsics>; 2],
    entries: Vec<(u64, u64, Camera)>,
}

fn u64_list(v: &Value, field: &str, path: &Path) -> Result<Vec<u64>, LabError> {
    v.get(field)
        .and_then(Value::as_array)
        .and_then(|a| a.iter().map(Value::as_u64).collect::<Option<Vec<u64>>>())
        .ok_or_else(|| {
            LabError::malformed(path, format!("field '{field}' must be a list of integers"))
        })
}

fn read_intrinsics(path: &Path) -> Result<Intrinsics, LabError> {
    let (shape, k) = io::npy_f64(path)?;
    if shape != [3, 3] {
        return Err(LabError::malformed(
            path,
            format!("expected a 3x3 camera matrix, got shape {shape:?}"),
        ));
    }
    let k = Intrinsics {
        fx: k[0] as f32,
        fy: k[4] as f32,
        cx: k[2] as f32,
        cy: k[5] as f32,
    };
    if [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite()) && k.fx > 0.0 && k.fy > 0.0 {
        Ok(k)
    } else {
        Err(LabError::malformed(
            path,
            format!("implausible camera matrix {k:?}"),
        ))
    }
}

impl TransCg {
    pub fn open(root: &Path, opts: &OpenOptions) -> Result<Self, LabError> {
        let meta_path = root.join("metadata.json");
        if !meta_path.is_file() {
            return Err(LabError::Layout {
                root: root.to_path_buf(),
                dataset: "TransCG",
                expected: LAYOUT.into(),
            });
        }
        let split = opts.split.clone().unwrap_or_else(|| "test".into());
        if split != "train" && split != "test" {
            return Err(bad_split("TransCG", &split, "train, test"));
        }
        let (cameras, list): (&'static str, &[Camera]) = match opts.camera.as_deref() {
            None | Some("both") => ("both", &[Camera::D435, Camera::L515]),
            Some("d435") => ("d435", &[Camera::D435]),
            Some("l515") => ("l515", &[Camera::L515]),
            Some(other) => {
                return Err(LabError::Options(format!(
                    "--camera {other}: expected d435, l515 or both"
                )))
            }
        };
        let scenes = u64_list(&io::json(&meta_path)?, &split, &meta_path)?;
        let mut intrinsics = [None, None];
        for &cam in list {
            let file = match cam {
                Camera::D435 => "1-camIntrinsics-D435.npy",
                Camera::L515 => "2-camIntrinsics-L515.npy",
            };
            intrinsics[cam as usize - 1] =
                Some(read_intrinsics(&root.join("camera_intrinsics").join(file))?);
        }
        let mut entries = Vec::new();
        for scene in scenes {
            let path = root.join(format!("scene{scene}")).join("metadata.json");
            let meta = io::json(&path)?;
            for &cam in list {
                let field = match cam {
                    Camera::D435 => "D435_valid_perspective_list",
                    Camera::L515 => "L515_valid_perspective_list",
                };
                for view in u64_list(&meta, field, &path)? {
                    entries.push((scene, view, cam));
                }
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            split,
            cameras,
            intrinsics,
            entries,
        })
    }
}

impl Dataset for TransCg {
    fn name(&self) -> &'static str {
        "transcg"
    }
    fn split(&self) -> String {
        format!("{} (cameras: {})", self.split, self.cameras)
    }
    fn range(&self) -> DepthRange {
        DepthRangePreset::TransCg.range().unwrap_or(DepthRange {
            min_m: 0.3,
            max_m: 1.5,
        })
    }
    fn protocol_size(&self) -> Option<(usize, usize)> {
        Some((320, 240))
    }
    fn has_class_map(&self) -> bool {
        true
    }
    fn len(&self) -> usize {
        self.entries.len()
    }
    fn load(&self, index: usize) -> Result<Sample, LabError> {
        let Some(&(scene, view, cam)) = self.entries.get(index) else {
            return Err(LabError::Options(format!("TransCG: no sample {index}")));
        };
        let dir = self
            .root
            .join(format!("scene{scene}"))
            .join(view.to_string());
        let c = cam as usize;
        let rgb_path = dir.join(format!("rgb{c}.png"));
        let (w, h, rgb) = io::rgb8(&rgb_path)?;
        let depth = |name: String| -> Result<Vec<f32>, LabError> {
            let path = dir.join(name);
            let (dw, dh, units) = io::depth_u16(&path)?;
            io::same_size(&path, "depth", (dw, dh), (w, h))?;
            let s = cam.metres_per_unit();
            Ok(units
                .iter()
                .map(|&u| valid_or_nan(f32::from(u) * s))
                .collect())
        };
        let raw_depth_m = depth(format!("depth{c}.png"))?;
        let gt_depth_m = depth(format!("depth{c}-gt.png"))?;
        let mask_path = dir.join(format!("depth{c}-gt-mask.png"));
        let (mw, mh, mask) = io::labels(&mask_path)?;
        io::same_size(&mask_path, "mask", (mw, mh), (w, h))?;
        // The release writes 0/1; anything non-zero is the transparent region.
        let object_mask: Vec<bool> = mask.iter().map(|&m| m != 0).collect();
        let class_map = Some(object_mask.iter().map(|&o| if o { 2 } else { 0 }).collect());
        let k = self.intrinsics[c - 1].ok_or_else(|| {
            LabError::Options(format!("TransCG: camera {} was not opened", cam.name()))
        })?;
        Ok(Sample {
            id: format!("scene{scene}/{view}/{}", cam.name()),
            width: w,
            height: h,
            rgb,
            raw_depth_m,
            gt_depth_m,
            object_mask,
            class_map,
            intrinsics: k.scaled(CALIBRATED_SIZE, (w, h)),
        })
    }
}
