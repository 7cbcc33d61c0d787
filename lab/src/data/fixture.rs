//! Tiny datasets in each reader's exact on-disk layout, written from a synthetic tabletop:
//! a tilted table plane with disc-shaped objects the sensor misses (holes) or sees through
//! (the table's depth where the object is). Used by the tests and to try `didsee eval`.

use std::path::Path;

use crate::io::write;
use crate::LabError;

pub const WIDTH: usize = 64;
pub const HEIGHT: usize = 48;
/// Depth of every object's front surface.
pub const OBJECT_DEPTH_M: f32 = 0.6;

/// A disc object: centre and radius in pixels, instance id.
#[derive(Debug, Clone, Copy)]
pub struct Disc {
    pub cx: f32,
    pub cy: f32,
    pub r: f32,
    pub id: u8,
}

/// One synthetic frame, row-major `WIDTH x HEIGHT`.
pub struct Frame {
    pub rgb: Vec<u8>,
    pub gt_m: Vec<f32>,
    /// NaN = hole.
    pub raw_m: Vec<f32>,
    /// 0 = no object.
    pub ids: Vec<u8>,
}

fn table_m(y: usize) -> f32 {
    // Tilted table: nearer at the bottom of the image.
    1.2 - 0.4 * y as f32 / HEIGHT as f32
}

/// The tabletop with `discs`. The sensor gives no depth on the left half of each disc and the
/// table behind it on the right half (seeing through glass); the table is measured 2 mm off.
pub fn frame(discs: &[Disc]) -> Frame {
    let n = WIDTH * HEIGHT;
    let mut f = Frame {
        rgb: Vec::with_capacity(3 * n),
        gt_m: Vec::with_capacity(n),
        raw_m: Vec::with_capacity(n),
        ids: Vec::with_capacity(n),
    };
    for y in 0..HEIGHT {
        for x in 0..WIDTH {
            let hit = discs.iter().find(|d| {
                let (dx, dy) = (x as f32 - d.cx, y as f32 - d.cy);
                dx * dx + dy * dy <= d.r * d.r
            });
            let table = table_m(y);
            match hit {
                Some(d) => {
                    f.rgb
                        .extend_from_slice(&[200, 220, 240u8.saturating_sub(d.id * 20)]);
                    f.gt_m.push(OBJECT_DEPTH_M);
                    f.raw_m
                        .push(if (x as f32) < d.cx { f32::NAN } else { table });
                    f.ids.push(d.id);
                }
                None => {
                    f.rgb
                        .extend_from_slice(&[120, (60 + y) as u8, (40 + x) as u8]);
                    f.gt_m.push(table);
                    f.raw_m.push(table + 0.002);
                    f.ids.push(0);
                }
            }
        }
    }
    f
}

fn mkdir(dir: &Path) -> Result<(), LabError> {
    std::fs::create_dir_all(dir).map_err(|e| LabError::write(dir, e))
}

fn save_rgb(path: &Path, rgb: &[u8]) -> Result<(), LabError> {
    write::rgb8(path, WIDTH, HEIGHT, rgb.to_vec())
}

/// 16-bit PNG of `depth_m / metres_per_unit`, 0 where NaN.
fn save_u16(path: &Path, depth_m: &[f32], metres_per_unit: f32) -> Result<(), LabError> {
    let units = depth_m
        .iter()
        .map(|&d| {
            if d.is_finite() {
                (d / metres_per_unit).round() as u16
            } else {
                0
            }
        })
        .collect();
    write::gray16(path, WIDTH, HEIGHT, units)
}

fn save_u8(path: &Path, v: &[u8]) -> Result<(), LabError> {
    write::gray8(path, WIDTH, HEIGHT, v.to_vec())
}

/// Three identical float channels, as the DREDS renderer writes depth (and id / 255 masks).
fn save_exr(path: &Path, v: &[f32]) -> Result<(), LabError> {
    write::exr_gray(path, WIDTH, HEIGHT, v)
}

fn save_json(path: &Path, v: &serde_json::Value) -> Result<(), LabError> {
    write::json(path, v)
}

fn save_k(path: &Path, fx: f64, fy: f64, cx: f64, cy: f64) -> Result<(), LabError> {
    write::npy(path, &[3, 3], &[fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
}

const ONE_DISC: [Disc; 1] = [Disc {
    cx: 24.0,
    cy: 20.0,
    r: 9.0,
    id: 1,
}];
const TWO_DISCS: [Disc; 2] = [
    Disc {
        cx: 16.0,
        cy: 24.0,
        r: 8.0,
        id: 1,
    },
    Disc {
        cx: 44.0,
        cy: 20.0,
        r: 7.0,
        id: 2,
    },
];

/// TransCG: test scene 1 (D435 views 0 and 1, L515 view 0; D435 view 1 shows no object, so
/// its object mask is empty), train scene 2 (D435 view 0).
pub fn transcg(root: &Path) -> Result<(), LabError> {
    mkdir(&root.join("camera_intrinsics"))?;
    save_json(
        &root.join("metadata.json"),
        &serde_json::json!({"total_scenes": 2, "perspective_num": 2, "train": [2], "test": [1],
                            "train_samples": 1, "test_samples": 3}),
    )?;
    save_k(
        &root.join("camera_intrinsics/1-camIntrinsics-D435.npy"),
        927.17,
        927.37,
        651.32,
        349.62,
    )?;
    save_k(
        &root.join("camera_intrinsics/2-camIntrinsics-L515.npy"),
        902.403,
        902.803,
        650.961,
        365.441,
    )?;
    // (scene, split, [(view, camera, objects)])
    type Views<'a> = &'a [(u32, u32, &'a [Disc])];
    let scenes: [(u32, &str, Views); 2] = [
        (
            1,
            "test",
            &[(0, 1, &ONE_DISC), (1, 1, &[]), (0, 2, &TWO_DISCS)],
        ),
        (2, "train", &[(0, 1, &TWO_DISCS)]),
    ];
    for (scene, split, views) in scenes {
        let dir = root.join(format!("scene{scene}"));
        let list = |c: u32| {
            views
                .iter()
                .filter(|v| v.1 == c)
                .map(|v| v.0)
                .collect::<Vec<_>>()
        };
        mkdir(&dir)?;
        save_json(
            &dir.join("metadata.json"),
            &serde_json::json!({"D435_valid_perspective_list": list(1),
                                "L515_valid_perspective_list": list(2),
                                "type": "isolated", "split": split}),
        )?;
        for &(view, c, discs) in views {
            let v = dir.join(view.to_string());
            mkdir(&v)?;
            let f = frame(discs);
            let scale = if c == 1 { 0.001 } else { 0.00025 };
            save_rgb(&v.join(format!("rgb{c}.png")), &f.rgb)?;
            save_u16(&v.join(format!("depth{c}.png")), &f.raw_m, scale)?;
            save_u16(&v.join(format!("depth{c}-gt.png")), &f.gt_m, scale)?;
            let mask: Vec<u8> = f.ids.iter().map(|&i| u8::from(i != 0)).collect();
            save_u8(&v.join(format!("depth{c}-gt-mask.png")), &mask)?;
        }
    }
    Ok(())
}

/// ClearPose: set8/scene1 (opaque-distractor test split, two frames) and set1/scene1 (train).
pub fn clearpose(root: &Path) -> Result<(), LabError> {
    for (dir, frames) in [("set8/scene1", 2), ("set1/scene1", 1)] {
        let d = root.join(dir);
        mkdir(&d)?;
        for k in 0..frames {
            let f = frame(if k == 0 { &TWO_DISCS } else { &ONE_DISC });
            let p = |s: &str| d.join(format!("{k:06}-{s}.png"));
            save_rgb(&p("color"), &f.rgb)?;
            save_u16(&p("depth"), &f.raw_m, 0.001)?;
            save_u16(&p("depth_true"), &f.gt_m, 0.001)?;
            save_u8(&p("label"), &f.ids)?;
        }
    }
    Ok(())
}

/// `meta.txt` for TWO_DISCS: instance 1 transparent (material 2), instance 2 specular (3).
const META_TXT: &str = "1 3 bottle_f bottle_0 1.0 2 1 0 0 0 0.1 0.0 0.6\n\
                        2 5 mug_f mug_0 1.0 3 1 0 0 0 -0.1 0.0 0.6\n";

/// DREDS: `test/00000/` with frames 0000 (EXR mask) and 0001 (PNG mask); simulated invalid
/// depth is -0.001 as the simulator writes it.
pub fn dreds(root: &Path) -> Result<(), LabError> {
    let d = root.join("test/00000");
    mkdir(&d)?;
    for (k, png_mask) in [(0, false), (1, true)] {
        let f = frame(&TWO_DISCS);
        let p = |s: &str| d.join(format!("{k:04}_{s}"));
        save_rgb(&p("color.png"), &f.rgb)?;
        let raw: Vec<f32> = f
            .raw_m
            .iter()
            .map(|&v| if v.is_nan() { -0.001 } else { v })
            .collect();
        save_exr(&p("simDepthImage.exr"), &raw)?;
        save_exr(&p("depth_120.exr"), &f.gt_m)?;
        let ids: Vec<u8> = f
            .ids
            .iter()
            .map(|&i| if i == 0 { 255 } else { i })
            .collect();
        if png_mask {
            save_u8(&p("mask.png"), &ids)?;
        } else {
            let r: Vec<f32> = ids.iter().map(|&i| f32::from(i) / 255.0).collect();
            save_exr(&p("mask.exr"), &r)?;
        }
        std::fs::write(p("meta.txt"), META_TXT).map_err(|e| LabError::write(p("meta.txt"), e))?;
    }
    Ok(())
}

/// STD: `scene1/0000_*` with a PNG mask (holes are 0 in the EXR).
pub fn std_dataset(root: &Path) -> Result<(), LabError> {
    let d = root.join("scene1");
    mkdir(&d)?;
    let f = frame(&TWO_DISCS);
    let p = |s: &str| d.join(format!("0000_{s}"));
    save_rgb(&p("color.png"), &f.rgb)?;
    let raw: Vec<f32> = f
        .raw_m
        .iter()
        .map(|&v| if v.is_nan() { 0.0 } else { v })
        .collect();
    save_exr(&p("depth_415.exr"), &raw)?;
    save_exr(&p("gt_depth.exr"), &f.gt_m)?;
    let ids: Vec<u8> = f
        .ids
        .iter()
        .map(|&i| if i == 0 { 255 } else { i })
        .collect();
    save_u8(&p("mask.png"), &ids)?;
    std::fs::write(p("meta.txt"), META_TXT).map_err(|e| LabError::write(p("meta.txt"), e))
}
