//! The layout `didsee synth` writes (docs/synthetic.md, [`crate::synth::layout`]): one folder
//! per generated set, `dataset.json` with the intrinsics, depth range and depth scale, and six
//! `NNNNNN_*` files per frame. Training code opens it with [`open_synthetic`].

use std::path::{Path, PathBuf};

use didsee_proto::DepthRange;

use super::dataset::{Dataset, OpenOptions};
use super::sample::{Intrinsics, Sample, CLASS_NAMES};
use super::synthetic_format::{self as layout, DatasetInfo};
use crate::io::read as io;
use crate::LabError;

/// What a root must hold, for the layout error.
fn expected_layout() -> String {
    format!(
        "<root>/{} (format \"{}\", version {}) and per frame NNNNNN_{}, NNNNNN_{}, NNNNNN_{}, \
         NNNNNN_{}, NNNNNN_{} (written by `didsee synth`, docs/synthetic.md)",
        layout::DATASET_JSON,
        layout::FORMAT,
        layout::VERSION,
        layout::RGB,
        layout::DEPTH_RAW,
        layout::DEPTH_GT,
        layout::CLASS,
        layout::MASK
    )
}

/// A generated set: one folder.
#[derive(Debug)]
pub struct Synthetic {
    root: PathBuf,
    info: DatasetInfo,
    range: DepthRange,
    intrinsics: Intrinsics,
}

/// Opens a folder written by `didsee synth` (for training code: `len()` and `load(i)` come
/// from [`Dataset`]).
pub fn open_synthetic(root: &Path) -> Result<Synthetic, LabError> {
    Synthetic::open(root, &OpenOptions::default())
}

impl Synthetic {
    pub fn open(root: &Path, opts: &OpenOptions) -> Result<Self, LabError> {
        if let Some(split) = &opts.split {
            return Err(LabError::Options(format!(
                "--split {split}: the synthetic layout has no splits (each generated folder is \
                 one set); point --root at the folder instead"
            )));
        }
        if !root.is_dir() {
            return Err(LabError::Missing {
                path: root.to_path_buf(),
                what: "synthetic dataset root folder".into(),
            });
        }
        let json_path = root.join(layout::DATASET_JSON);
        if !json_path.is_file() {
            return Err(LabError::Layout {
                root: root.to_path_buf(),
                dataset: "synthetic",
                expected: expected_layout(),
            });
        }
        let value = io::json(&json_path)?;
        let bad = |reason: String| LabError::malformed(&json_path, reason);
        if value.get("format").and_then(|f| f.as_str()) != Some(layout::FORMAT) {
            return Err(bad(format!(
                "field \"format\": expected \"{}\", got {}",
                layout::FORMAT,
                value
                    .get("format")
                    .map_or("nothing".into(), |f| f.to_string())
            )));
        }
        let info: DatasetInfo = serde_json::from_value(value)
            .map_err(|e| bad(format!("not a didsee-synthetic dataset.json: {e}")))?;
        if info.version != layout::VERSION {
            return Err(bad(format!(
                "field \"version\": {} (this reader reads version {})",
                info.version,
                layout::VERSION
            )));
        }
        if !(info.depth_scale_m.is_finite() && info.depth_scale_m > 0.0) {
            return Err(bad(format!(
                "field \"depth_scale_m\": {} must be a positive number of metres",
                info.depth_scale_m
            )));
        }
        if info.width == 0 || info.height == 0 {
            return Err(bad(format!(
                "fields \"width\", \"height\": {}x{} is not an image size",
                info.width, info.height
            )));
        }
        let [lo, hi] = info.depth_range_m;
        let range = DepthRange::new(lo as f32, hi as f32)
            .map_err(|e| bad(format!("field \"depth_range_m\": {e}")))?;
        let k = info.intrinsics;
        let intrinsics = Intrinsics {
            fx: k.fx as f32,
            fy: k.fy as f32,
            cx: k.cx as f32,
            cy: k.cy as f32,
        };
        if !(intrinsics.fx > 0.0 && intrinsics.fy > 0.0 && intrinsics.cx.is_finite()) {
            return Err(bad(format!(
                "field \"intrinsics\": fx {} fy {} must be positive",
                k.fx, k.fy
            )));
        }
        // Every listed frame must be there, so a partial copy fails before any work.
        for i in 0..info.count {
            let rgb = layout::frame_path(root, i, layout::RGB);
            if !rgb.is_file() {
                return Err(LabError::Missing {
                    path: rgb,
                    what: format!(
                        "colour image of frame {i} ({} lists {} frames)",
                        layout::DATASET_JSON,
                        info.count
                    ),
                });
            }
        }
        Ok(Self {
            root: root.to_path_buf(),
            info,
            range,
            intrinsics,
        })
    }

    /// The generator's `dataset.json`.
    pub fn info(&self) -> &DatasetInfo {
        &self.info
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Frame `index`'s `NNNNNN_meta.json` (objects, camera pose, lights).
    pub fn meta(&self, index: usize) -> Result<serde_json::Value, LabError> {
        io::json(&layout::frame_path(&self.root, index, layout::META))
    }

    fn depth(&self, index: usize, suffix: &str) -> Result<Vec<f32>, LabError> {
        let path = layout::frame_path(&self.root, index, suffix);
        let (w, h, d) = io::depth_u16(&path)?;
        io::same_size(&path, "depth", (w, h), (self.info.width, self.info.height))?;
        let scale = self.info.depth_scale_m;
        Ok(d.into_iter()
            .map(|v| {
                if v == 0 {
                    f32::NAN
                } else {
                    (f64::from(v) * scale) as f32
                }
            })
            .collect())
    }

    fn labels(&self, index: usize, suffix: &str) -> Result<(PathBuf, Vec<u16>), LabError> {
        let path = layout::frame_path(&self.root, index, suffix);
        let (w, h, l) = io::labels(&path)?;
        io::same_size(
            &path,
            "label image",
            (w, h),
            (self.info.width, self.info.height),
        )?;
        Ok((path, l))
    }
}

impl Dataset for Synthetic {
    fn name(&self) -> &'static str {
        "synthetic"
    }
    fn split(&self) -> String {
        self.root.file_name().map_or_else(
            || self.root.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        )
    }
    fn range(&self) -> DepthRange {
        self.range
    }
    fn has_class_map(&self) -> bool {
        true
    }
    fn notes(&self) -> Vec<String> {
        vec![format!(
            "synthetic: {} frames from {}, seed {} (didsee synth)",
            self.info.count, self.info.generator, self.info.seed
        )]
    }
    fn len(&self) -> usize {
        self.info.count
    }
    fn load(&self, index: usize) -> Result<Sample, LabError> {
        if index >= self.info.count {
            return Err(LabError::Options(format!(
                "synthetic: no sample {index} ({} frames)",
                self.info.count
            )));
        }
        let size = (self.info.width, self.info.height);
        let rgb_path = layout::frame_path(&self.root, index, layout::RGB);
        let (w, h, rgb) = io::rgb8(&rgb_path)?;
        if (w, h) != size {
            return Err(LabError::malformed(
                &rgb_path,
                format!(
                    "image is {w}x{h} but {} says {}x{}",
                    layout::DATASET_JSON,
                    size.0,
                    size.1
                ),
            ));
        }
        let raw_depth_m = self.depth(index, layout::DEPTH_RAW)?;
        let gt_depth_m = self.depth(index, layout::DEPTH_GT)?;
        let (class_path, classes) = self.labels(index, layout::CLASS)?;
        if let Some(p) = classes
            .iter()
            .position(|&c| c as usize >= CLASS_NAMES.len())
        {
            return Err(LabError::malformed(
                &class_path,
                format!(
                    "class id {} at pixel ({}, {}): expected 0..{} ({})",
                    classes[p],
                    p % w,
                    p / w,
                    CLASS_NAMES.len() - 1,
                    CLASS_NAMES.join(", ")
                ),
            ));
        }
        let (_, mask) = self.labels(index, layout::MASK)?;
        Ok(Sample {
            id: format!("{index:06}"),
            width: w,
            height: h,
            rgb,
            raw_depth_m,
            gt_depth_m,
            object_mask: mask.iter().map(|&m| m != 0).collect(),
            class_map: Some(classes.into_iter().map(|c| c as u8).collect()),
            intrinsics: self.intrinsics,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::open;
    use crate::synth::{generate, render_frame, SynthConfig};

    const CFG: SynthConfig = SynthConfig {
        seed: 11,
        count: 3,
        width: 64,
        height: 48,
    };

    fn written() -> tempfile::TempDir {
        let dir = tempfile::tempdir().unwrap();
        generate(&CFG, dir.path(), 2, &|_| ()).unwrap();
        dir
    }

    fn err(r: Result<Box<dyn Dataset>, LabError>) -> String {
        match r {
            Ok(_) => panic!("expected an error"),
            Err(e) => e.to_string(),
        }
    }

    #[test]
    fn synthetic_reader_round_trips_metres_classes_and_intrinsics() {
        let dir = written();
        let ds = open("synthetic", dir.path(), &OpenOptions::default()).unwrap();
        assert_eq!((ds.name(), ds.len()), ("synthetic", 3));
        assert!(ds.has_class_map());
        assert_eq!(ds.range(), DepthRange::new(0.3, 1.5).unwrap());
        let name = dir
            .path()
            .file_name()
            .unwrap()
            .to_string_lossy()
            .into_owned();
        assert_eq!(ds.split(), name);
        for i in 0..3 {
            let s = ds.load(i).unwrap();
            let f = render_frame(&CFG, i);
            assert_eq!(s.id, format!("{i:06}"));
            assert_eq!((s.width, s.height), (64, 48));
            assert_eq!(s.rgb, f.rgb);
            assert_eq!(
                s.intrinsics,
                Intrinsics {
                    fx: 60.0,
                    fy: 60.0,
                    cx: 31.5,
                    cy: 23.5
                }
            );
            for (got, want) in [(&s.raw_depth_m, &f.raw_m), (&s.gt_depth_m, &f.gt_m)] {
                for (g, w) in got.iter().zip(want.iter()) {
                    // 0.1 mm units: at most half a unit off; no depth stays no depth.
                    assert_eq!(g.is_nan(), w.is_nan());
                    if !w.is_nan() {
                        assert!((g - w).abs() <= 0.5e-4 + 1e-6, "{g} vs {w}");
                    }
                }
            }
            let classes = s.class_map.as_ref().unwrap();
            assert_eq!(classes, &f.class);
            for (m, c) in s.object_mask.iter().zip(classes) {
                assert_eq!(*m, *c == 2 || *c == 3);
            }
        }
        let typed = open_synthetic(dir.path()).unwrap();
        assert_eq!(typed.info().seed, 11);
        assert_eq!(typed.meta(2).unwrap(), render_frame(&CFG, 2).meta);
        assert_eq!(typed.len(), 3);
        assert!(typed.load(3).is_err());
    }

    #[test]
    fn synthetic_reader_names_the_layout_and_bad_files() {
        let dir = written();
        let e = err(open(
            "synthetic",
            dir.path(),
            &OpenOptions {
                split: Some("test".into()),
                camera: None,
            },
        ));
        assert!(e.contains("--split test") && e.contains("no splits"), "{e}");

        let empty = tempfile::tempdir().unwrap();
        let e = err(open("synthetic", empty.path(), &OpenOptions::default()));
        assert!(
            e.contains("not a synthetic root")
                && e.contains("dataset.json")
                && e.contains("_depth_raw.png"),
            "{e}"
        );

        let ds = open_synthetic(dir.path()).unwrap();
        let gt = dir.path().join("000001_depth_gt.png");
        std::fs::remove_file(&gt).unwrap();
        let e = ds.load(1).unwrap_err().to_string();
        assert!(
            e.contains("000001_depth_gt.png") && e.contains("missing"),
            "{e}"
        );
        // 8-bit where 16-bit depth belongs.
        std::fs::copy(dir.path().join("000001_class.png"), &gt).unwrap();
        let e = ds.load(1).unwrap_err().to_string();
        assert!(
            e.contains("000001_depth_gt.png") && e.contains("16-bit"),
            "{e}"
        );

        std::fs::remove_file(dir.path().join("000002_rgb.png")).unwrap();
        let e = open_synthetic(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("000002_rgb.png") && e.contains("lists 3 frames"),
            "{e}"
        );

        let json = dir.path().join("dataset.json");
        let text = std::fs::read_to_string(&json).unwrap();
        std::fs::write(&json, text.replace("\"version\": 1", "\"version\": 2")).unwrap();
        let e = open_synthetic(dir.path()).unwrap_err().to_string();
        assert!(e.contains("dataset.json") && e.contains("version"), "{e}");
        std::fs::write(&json, text.replace("didsee-synthetic", "dreds")).unwrap();
        let e = open_synthetic(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("dataset.json") && e.contains("\"format\""),
            "{e}"
        );
        std::fs::write(&json, "{\"format\": \"didsee-synthetic\"}").unwrap();
        let e = open_synthetic(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("dataset.json") && e.contains("missing field"),
            "{e}"
        );
        std::fs::write(&json, "{nope").unwrap();
        let e = open_synthetic(dir.path()).unwrap_err().to_string();
        assert!(e.contains("dataset.json") && e.contains("JSON"), "{e}");
    }
}
