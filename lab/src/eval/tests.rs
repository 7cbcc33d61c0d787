//! Readers on the fixtures in their exact on-disk layouts, layout and file errors, and the
//! evaluation loop end to end.

use std::path::Path;

use super::metrics::EmptyMask;
use super::predict::{in_process, Predictor};
use super::report;
use super::run::{evaluate, Protocol, RunOptions};
use crate::data::fixture::{self, OBJECT_DEPTH_M};
use crate::data::{open, Dataset, OpenOptions, Sample, DATASETS};
use crate::LabError;
use didsee_backends::BackendOutput;
use didsee_proto::DepthRange;

fn opts(split: Option<&str>) -> OpenOptions {
    OpenOptions {
        split: split.map(str::to_string),
        camera: None,
    }
}

fn err_text(r: Result<Box<dyn Dataset>, LabError>) -> String {
    match r {
        Ok(_) => panic!("expected an error"),
        Err(e) => e.to_string(),
    }
}

/// Pixel (x, y) of a fixture frame.
fn at(v: &[f32], x: usize, y: usize) -> f32 {
    v[y * fixture::WIDTH + x]
}

#[test]
fn transcg_reads_both_cameras_masks_and_scaled_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    fixture::transcg(dir.path()).unwrap();
    let ds = open("transcg", dir.path(), &opts(None)).unwrap();
    assert_eq!(ds.len(), 3);
    let s = ds.load(0).unwrap();
    assert_eq!(s.id, "scene1/0/d435");
    assert_eq!((s.width, s.height), (64, 48));
    // Disc at (24, 20) r 9: left half a hole, right half sees the table; GT is the object.
    assert!(at(&s.raw_depth_m, 20, 20).is_nan());
    assert!((at(&s.gt_depth_m, 20, 20) - OBJECT_DEPTH_M).abs() < 1e-6);
    assert!(s.object_mask[20 * 64 + 20] && !s.object_mask[0]);
    // Table at row 0: 1.2 m + 2 mm, stored in mm.
    assert!((at(&s.raw_depth_m, 0, 0) - 1.202).abs() < 1e-6);
    assert_eq!(s.class_map.as_ref().unwrap()[20 * 64 + 20], 2);
    // 1280x720 calibration scaled to 64x48.
    assert!((s.intrinsics.fx - 927.17 * 0.05).abs() < 1e-3);
    assert!((s.intrinsics.cy - 349.62 * 48.0 / 720.0).abs() < 1e-3);
    // D435 view 1 shows no object: its mask is empty.
    assert!(ds.load(1).unwrap().object_mask.iter().all(|&m| !m));
    // L515: 1 unit = 0.25 mm.
    let l = ds.load(2).unwrap();
    assert_eq!(l.id, "scene1/0/l515");
    assert!((at(&l.gt_depth_m, 16, 24) - OBJECT_DEPTH_M).abs() < 1e-6);
    assert!((l.intrinsics.fx - 902.403 * 0.05).abs() < 1e-3);

    assert_eq!(
        open("transcg", dir.path(), &opts(Some("train")))
            .unwrap()
            .len(),
        1
    );
    let d435 = OpenOptions {
        split: None,
        camera: Some("d435".into()),
    };
    assert_eq!(open("transcg", dir.path(), &d435).unwrap().len(), 2);
    let e = err_text(open("transcg", dir.path(), &opts(Some("val"))));
    assert!(e.contains("train, test"), "{e}");
}

#[test]
fn transcg_missing_and_malformed_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    fixture::transcg(dir.path()).unwrap();
    let ds = open("transcg", dir.path(), &opts(None)).unwrap();
    let gt = dir.path().join("scene1/0/depth1-gt.png");
    std::fs::remove_file(&gt).unwrap();
    let e = ds.load(0).unwrap_err().to_string();
    assert!(e.contains("depth1-gt.png") && e.contains("missing"), "{e}");
    // An 8-bit image where 16-bit depth belongs.
    std::fs::copy(dir.path().join("scene1/0/depth1-gt-mask.png"), &gt).unwrap();
    let e = ds.load(0).unwrap_err().to_string();
    assert!(e.contains("depth1-gt.png") && e.contains("16-bit"), "{e}");
    std::fs::write(dir.path().join("scene1/metadata.json"), "{not json").unwrap();
    let e = err_text(open("transcg", dir.path(), &opts(None)));
    assert!(
        e.contains("scene1/metadata.json") && e.contains("JSON"),
        "{e}"
    );
}

#[test]
fn wrong_layouts_say_what_was_expected() {
    let dir = tempfile::tempdir().unwrap();
    fixture::clearpose(dir.path()).unwrap();
    let e = err_text(open("transcg", dir.path(), &opts(None)));
    assert!(
        e.contains("not a TransCG root") && e.contains("metadata.json"),
        "{e}"
    );
    let e = err_text(open("dreds", dir.path(), &opts(None)));
    assert!(
        e.contains("not a DREDS root") && e.contains("_simDepthImage.exr"),
        "{e}"
    );
    let empty = tempfile::tempdir().unwrap();
    let e = err_text(open("clearpose", empty.path(), &opts(None)));
    assert!(
        e.contains("not a ClearPose root") && e.contains("set{k}/scene{j}"),
        "{e}"
    );
    let e = err_text(open("std", empty.path(), &opts(None)));
    assert!(e.contains("_depth_415.exr"), "{e}");
    let e = err_text(open("nope", dir.path(), &opts(None)));
    assert!(e.contains(DATASETS), "{e}");
    let e = err_text(open("synthetic", dir.path(), &opts(None)));
    assert!(
        e.contains("not a synthetic root") && e.contains("dataset.json"),
        "{e}"
    );
    let e = err_text(open("transcg", &dir.path().join("absent"), &opts(None)));
    assert!(e.contains("absent") && e.contains("missing"), "{e}");
}

#[test]
fn clearpose_splits_millimetres_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    fixture::clearpose(dir.path()).unwrap();
    let test = open("clearpose", dir.path(), &opts(None)).unwrap();
    assert_eq!(
        test.len(),
        2,
        "set8/scene1 is in the opaque-distractor test split"
    );
    assert!(test.notes().iter().any(|n| n.contains("metadata.mat")));
    let s = test.load(0).unwrap();
    assert_eq!(s.id, "set8/scene1/000000");
    assert!((at(&s.gt_depth_m, 16, 24) - OBJECT_DEPTH_M).abs() < 1e-6);
    assert!(at(&s.raw_depth_m, 10, 24).is_nan());
    assert!(s.object_mask[24 * 64 + 16] && s.object_mask[20 * 64 + 44]);
    assert!(s.class_map.is_none());
    assert!((s.intrinsics.fx - 60.13).abs() < 1e-3);
    for (split, n) in [("train", 1), ("all", 3), ("opaque_distractor", 2)] {
        assert_eq!(
            open("clearpose", dir.path(), &opts(Some(split)))
                .unwrap()
                .len(),
            n
        );
    }
    let e = err_text(open(
        "clearpose",
        dir.path(),
        &opts(Some("heavy_occlusion")),
    ));
    assert!(e.contains("no frame of split 'heavy_occlusion'"), "{e}");
    let e = err_text(open("clearpose", dir.path(), &opts(Some("bogus"))));
    assert!(e.contains("filled_liquid"), "{e}");
}

#[test]
fn dreds_exr_depth_masks_and_materials() {
    let dir = tempfile::tempdir().unwrap();
    fixture::dreds(dir.path()).unwrap();
    let ds = open("dreds", dir.path(), &opts(Some("test"))).unwrap();
    assert_eq!(ds.len(), 2);
    let exr_mask = ds.load(0).unwrap();
    let png_mask = ds.load(1).unwrap();
    assert_eq!(exr_mask.id, "test/00000/0000");
    assert_eq!(exr_mask.class_map, png_mask.class_map);
    let classes = exr_mask.class_map.as_ref().unwrap();
    // Instance 1 is transparent (class 2), instance 2 specular (class 3), no instance = background.
    assert_eq!(classes[24 * 64 + 16], 2);
    assert_eq!(classes[20 * 64 + 44], 3);
    assert_eq!(classes[0], 0);
    assert!(exr_mask.object_mask[24 * 64 + 16]);
    // The simulator's -0.001 is missing depth.
    assert!(at(&exr_mask.raw_depth_m, 10, 24).is_nan());
    assert!((at(&exr_mask.gt_depth_m, 16, 24) - OBJECT_DEPTH_M).abs() < 1e-6);
    assert!((exr_mask.intrinsics.fx - 44.631).abs() < 1e-3);
    assert!((exr_mask.intrinsics.cx - 31.5).abs() < 1e-6);
    let e = err_text(open("dreds", dir.path(), &opts(Some("val"))));
    assert!(e.contains("test"), "lists the sub-folders: {e}");

    let meta = dir.path().join("test/00000/0000_meta.txt");
    std::fs::write(&meta, "1 3 folder name 1.0 glass\n").unwrap();
    let e = ds.load(0).unwrap_err().to_string();
    assert!(e.contains("0000_meta.txt") && e.contains("line 1"), "{e}");
}

#[test]
fn std_reads_its_file_names() {
    let dir = tempfile::tempdir().unwrap();
    fixture::std_dataset(dir.path()).unwrap();
    let ds = open("std", dir.path(), &opts(None)).unwrap();
    assert_eq!(ds.len(), 1);
    assert_eq!(ds.range(), DepthRange::new(0.2, 2.0).unwrap());
    let s = ds.load(0).unwrap();
    assert!(
        at(&s.raw_depth_m, 10, 24).is_nan(),
        "0 in the EXR is missing"
    );
    assert_eq!(s.class_map.as_ref().unwrap()[20 * 64 + 44], 3);
}

fn run_opts(out: &Path, empty_mask: EmptyMask) -> RunOptions {
    RunOptions {
        protocol: Protocol {
            resize: None,
            gt_range: DepthRange::new(0.3, 1.5).ok(),
            empty_mask,
        },
        limit: None,
        visuals: 1,
        out_dir: out.to_path_buf(),
    }
}

#[test]
fn evaluate_counts_empty_masks_and_fill_beats_raw() {
    let data = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    fixture::transcg(data.path()).unwrap();
    let ds = open("transcg", data.path(), &opts(None)).unwrap();
    let mut methods = vec![in_process("fill", None, None, None, None, Default::default()).unwrap()];
    let mut calls = 0;
    let r = evaluate(
        ds.as_ref(),
        &mut methods,
        &run_opts(out.path(), EmptyMask::Skip),
        &mut |_, _| calls += 1,
    )
    .unwrap();
    assert_eq!(calls, 3);
    assert_eq!(r.methods.len(), 2);
    let (raw, fill) = (&r.methods[0], &r.methods[1]);
    assert_eq!((raw.object.images, raw.object.skipped_empty), (2, 1));
    assert_eq!(raw.all.images, 3);
    let (raw_obj, fill_obj) = (raw.object.mean().unwrap(), fill.object.mean().unwrap());
    assert!(
        fill_obj.mae_m < raw_obj.mae_m,
        "{fill_obj:?} vs {raw_obj:?}"
    );
    // Off the objects the raw depth is 2 mm off everywhere.
    assert_eq!(r.rows.len(), 3 * 2 * 2);
    assert_eq!(r.visuals.len(), 1);
    assert!(out.path().join(&r.visuals[0]).is_file());
    report::write_all(&r, out.path()).unwrap();
    let md = std::fs::read_to_string(out.path().join("report.md")).unwrap();
    assert!(
        md.contains("| raw input depth |") && md.contains("| fill |"),
        "{md}"
    );
    assert!(md.contains("## Image borders"), "{md}");
    assert_eq!(
        fill.border.images + fill.interior.images,
        2 * fill.all.images
    );
    let csv = std::fs::read_to_string(out.path().join("per_image.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 12);
    // The empty-mask image has empty metric fields.
    assert!(
        csv.contains("1,scene1/1/d435,raw input depth,object,0,,,,,,,"),
        "{csv}"
    );

    let r = evaluate(
        ds.as_ref(),
        &mut methods,
        &run_opts(out.path(), EmptyMask::Perfect),
        &mut |_, _| (),
    )
    .unwrap();
    assert_eq!(
        (
            r.methods[0].object.images,
            r.methods[0].object.counted_empty
        ),
        (3, 1)
    );
}

/// Returns the GT depth and the true class map: a perfect method.
struct Oracle;

impl Predictor for Oracle {
    fn name(&self) -> &str {
        "oracle"
    }
    fn predict(
        &mut self,
        sample: &Sample,
        _input: &[f32],
        _range: DepthRange,
        want_classes: bool,
        out: &mut BackendOutput,
    ) -> Result<(), LabError> {
        out.clear();
        out.depth_m.extend_from_slice(&sample.gt_depth_m);
        if want_classes {
            out.class_map = sample.class_map.clone().unwrap_or_default();
        }
        Ok(())
    }
}

#[test]
fn a_perfect_method_scores_perfectly_with_class_maps() {
    let data = tempfile::tempdir().unwrap();
    let out = tempfile::tempdir().unwrap();
    fixture::dreds(data.path()).unwrap();
    let ds = open("dreds", data.path(), &opts(None)).unwrap();
    let mut methods: Vec<Box<dyn Predictor>> = vec![Box::new(Oracle)];
    let mut o = run_opts(out.path(), EmptyMask::Skip);
    o.protocol.gt_range = Some(ds.range());
    o.protocol.resize = Some((32, 24));
    let r = evaluate(ds.as_ref(), &mut methods, &o, &mut |_, _| ()).unwrap();
    let m = r.methods[1].all.mean().unwrap();
    assert_eq!((m.rmse_m, m.delta_pct), (0.0, [100.0; 3]));
    let c = r.methods[1].classes.as_ref().unwrap();
    assert_eq!(c.pixel_accuracy_pct(), Some(100.0));
    // The fixture's DREDS scene has no diffuse instance: its IoU is undefined, not 0 or 1.
    assert_eq!(c.iou(), vec![Some(1.0), None, Some(1.0), Some(1.0)]);
    report::write_all(&r, out.path()).unwrap();
    let md = std::fs::read_to_string(out.path().join("report.md")).unwrap();
    assert!(
        md.contains("IoU transparent") && md.contains("| oracle | 100.00 |"),
        "{md}"
    );
}

#[test]
fn border_masks_split_the_valid_pixels_at_the_band() {
    use super::metrics::border_masks;
    let (w, h) = (20, 12);
    let mut all = vec![true; w * h];
    all[0] = false; // a corner without GT is in neither
    all[6 * w + 10] = false; // nor is an interior one
    let (border, interior) = border_masks(&all, w, h, 4);
    let count = |m: &[bool]| m.iter().filter(|&&b| b).count();
    assert_eq!(count(&interior), (w - 8) * (h - 8) - 1);
    assert_eq!(count(&border), w * h - (w - 8) * (h - 8) - 1);
    assert!(border[3 * w + 10] && !border[4 * w + 10] && interior[4 * w + 4]);
    assert!(border[5 * w + 16] && !interior[5 * w + 16]);
}
