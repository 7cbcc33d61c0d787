//! ClearPose: `set{k}/scene{j}/{frame:06d}-color.png` with raw and true depth in millimetres.
//!
//! Intrinsics: the per-frame values live in `metadata.mat`, MATLAB structs that no small,
//! well-kept Rust crate reads (the maintained MAT readers handle numeric arrays only). The
//! reader uses ClearPose's documented typical intrinsics instead and the report says so. No
//! depth metric depends on intrinsics; only point clouds would.

use std::path::{Path, PathBuf};

use didsee_proto::{DepthRange, DepthRangePreset};

use super::dataset::{bad_split, Dataset, OpenOptions};
use super::sample::{valid_or_nan, Intrinsics, Sample};
use crate::io::read as io;
use crate::LabError;

const LAYOUT: &str = "<root>/set{k}/scene{j}/{frame:06d}-color.png with -depth.png, \
    -depth_true.png (uint16 mm) and -label.png";

/// ClearPose's typical intrinsics, for its 640x480 frames.
pub const DEFAULT_INTRINSICS: Intrinsics = Intrinsics {
    fx: 601.3,
    fy: 601.3,
    cx: 334.7,
    cy: 248.0,
};
const DEFAULT_SIZE: (usize, usize) = (640, 480);

/// (set, scenes; empty = every scene of the set).
type SceneList = &'static [(u32, &'static [u32])];

/// The paper's splits (ClearPose README).
const SPLITS: [(&str, SceneList); 7] = [
    (
        "train",
        &[
            (1, &[1, 2, 3, 4]),
            (4, &[1, 2, 3, 4, 5]),
            (5, &[1, 2, 3, 4, 5]),
            (6, &[1, 2, 3, 4, 5]),
            (7, &[1, 2, 3, 4, 5]),
        ],
    ),
    ("heavy_occlusion", &[(2, &[]), (3, &[])]),
    (
        "new_background",
        &[(1, &[5]), (4, &[6]), (5, &[6]), (6, &[6]), (7, &[6])],
    ),
    ("opaque_distractor", &[(8, &[1, 2, 3])]),
    ("translucent_cover", &[(8, &[4]), (9, &[7, 8])]),
    ("non_planar", &[(8, &[5]), (9, &[11, 12])]),
    ("filled_liquid", &[(8, &[6]), (9, &[9, 10])]),
];
const SPLIT_NAMES: &str = "test (the six test splits), heavy_occlusion, new_background, \
    opaque_distractor, translucent_cover, non_planar, filled_liquid, train, all";

#[derive(Debug)]
pub struct ClearPose {
    split: String,
    /// Frame path prefixes, e.g. `<root>/set8/scene1/000012`.
    frames: Vec<PathBuf>,
    missing_scenes: usize,
}

fn numbered_dirs(dir: &Path, prefix: &str) -> Vec<u32> {
    let mut out: Vec<u32> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .filter_map(|e| e.file_name().to_str()?.strip_prefix(prefix)?.parse().ok())
        .collect();
    out.sort_unstable();
    out
}

impl ClearPose {
    pub fn open(root: &Path, opts: &OpenOptions) -> Result<Self, LabError> {
        let sets = numbered_dirs(root, "set");
        if sets.is_empty() {
            return Err(LabError::Layout {
                root: root.to_path_buf(),
                dataset: "ClearPose",
                expected: LAYOUT.into(),
            });
        }
        let split = opts.split.clone().unwrap_or_else(|| "test".into());
        let wanted: Vec<(u32, Vec<u32>)> = match split.as_str() {
            "all" => sets.iter().map(|&s| (s, Vec::new())).collect(),
            "test" => SPLITS[1..]
                .iter()
                .flat_map(|(_, l)| l.iter().map(|(s, sc)| (*s, sc.to_vec())))
                .collect(),
            name => SPLITS
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, l)| l.iter().map(|(s, sc)| (*s, sc.to_vec())).collect())
                .ok_or_else(|| bad_split("ClearPose", name, SPLIT_NAMES))?,
        };
        let mut frames = Vec::new();
        let mut missing_scenes = 0;
        for (set, scenes) in wanted {
            let set_dir = root.join(format!("set{set}"));
            let scenes = if scenes.is_empty() {
                numbered_dirs(&set_dir, "scene")
            } else {
                scenes
            };
            for scene in scenes {
                let dir = set_dir.join(format!("scene{scene}"));
                if !dir.is_dir() {
                    // Partial downloads are common (the full set is large): evaluate what is
                    // there and say in the report how much was not.
                    missing_scenes += 1;
                    continue;
                }
                let mut names: Vec<String> = std::fs::read_dir(&dir)
                    .map_err(|source| LabError::Read {
                        path: dir.clone(),
                        source,
                    })?
                    .flatten()
                    .filter_map(|e| {
                        e.file_name()
                            .to_str()?
                            .strip_suffix("-color.png")
                            .map(str::to_string)
                    })
                    .collect();
                names.sort();
                frames.extend(names.into_iter().map(|n| dir.join(n)));
            }
        }
        if frames.is_empty() {
            return Err(LabError::Layout {
                root: root.to_path_buf(),
                dataset: "ClearPose",
                expected: format!("{LAYOUT}; no frame of split '{split}' was found"),
            });
        }
        Ok(Self {
            split,
            frames,
            missing_scenes,
        })
    }
}

impl Dataset for ClearPose {
    fn name(&self) -> &'static str {
        "clearpose"
    }
    fn split(&self) -> String {
        self.split.clone()
    }
    fn range(&self) -> DepthRange {
        DepthRangePreset::ClearPose.range().unwrap_or(DepthRange {
            min_m: 0.3,
            max_m: 1.5,
        })
    }
    fn has_class_map(&self) -> bool {
        false
    }
    fn notes(&self) -> Vec<String> {
        let mut n = vec![format!(
            "intrinsics: metadata.mat is not read (MATLAB structs); ClearPose's typical \
             fx = fy = {}, cx {}, cy {} at 640x480 are used (depth metrics do not depend on them)",
            DEFAULT_INTRINSICS.fx, DEFAULT_INTRINSICS.cx, DEFAULT_INTRINSICS.cy
        ),
        "object mask: every labelled instance (label.png != 0), which in the opaque-distractor \
         split includes the opaque objects"
            .to_string()];
        if self.missing_scenes > 0 {
            n.push(format!(
                "{} scene folder(s) of this split are not under the root and were not evaluated",
                self.missing_scenes
            ));
        }
        n
    }
    fn len(&self) -> usize {
        self.frames.len()
    }
    fn load(&self, index: usize) -> Result<Sample, LabError> {
        let Some(prefix) = self.frames.get(index) else {
            return Err(LabError::Options(format!("ClearPose: no sample {index}")));
        };
        let file = |suffix: &str| {
            let mut p = prefix.clone().into_os_string();
            p.push(suffix);
            PathBuf::from(p)
        };
        let (w, h, rgb) = io::rgb8(&file("-color.png"))?;
        let depth_mm = |suffix: &str| -> Result<Vec<f32>, LabError> {
            let path = file(suffix);
            let (dw, dh, mm) = io::depth_u16(&path)?;
            io::same_size(&path, "depth", (dw, dh), (w, h))?;
            Ok(mm
                .iter()
                .map(|&u| valid_or_nan(f32::from(u) * 0.001))
                .collect())
        };
        let raw_depth_m = depth_mm("-depth.png")?;
        let gt_depth_m = depth_mm("-depth_true.png")?;
        let label_path = file("-label.png");
        let (lw, lh, labels) = io::labels(&label_path)?;
        io::same_size(&label_path, "label", (lw, lh), (w, h))?;
        // id: set/scene/frame, relative to the root.
        let id = prefix
            .iter()
            .rev()
            .take(3)
            .collect::<Vec<_>>()
            .into_iter()
            .rev()
            .map(|c| c.to_string_lossy())
            .collect::<Vec<_>>()
            .join("/");
        Ok(Sample {
            id,
            width: w,
            height: h,
            rgb,
            raw_depth_m,
            gt_depth_m,
            object_mask: labels.iter().map(|&l| l != 0).collect(),
            class_map: None,
            intrinsics: DEFAULT_INTRINSICS.scaled(DEFAULT_SIZE, (w, h)),
        })
    }
}
