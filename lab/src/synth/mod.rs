//! `didsee synth`: a deterministic synthetic RGB-D generator in the spirit of DREDS. Tabletop
//! scenes (a textured table and wall, 1 to 6 boxes, cylinders, spheres and cones, each diffuse,
//! transparent or specular) are ray cast by hand; a simulated active-stereo sensor gives the
//! raw depth (noise growing as z^2, quantisation, holes at depth edges and dropouts, the
//! background's depth through glass, holes and wrong depth on metal).
//!
//! - [`scene`]: the random scene of a frame; [`raytrace`]: intersections and shading;
//! - [`sensor`]: the raw-depth model; [`layout`]: the files, as `didsee eval` reads them;
//! - [`rng`]: the per-frame random stream (frame `i` depends only on the seed and `i`, so
//!   frames are generated in parallel and any one regenerates alone: same seed, count and
//!   size give byte-identical files).

pub mod demo;
pub mod meta;
pub mod raytrace;
pub mod rng;
pub mod scene;
pub mod sensor;

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use crate::data::synthetic_format::{self as layout, DatasetInfo, Frame, IntrinsicsJson};
use crate::data::{Intrinsics, CLASS_NAMES};
use crate::LabError;

use rng::Rng;
use scene::Scene;

/// The dataset's depth range, metres: GT lies inside (the scene is built so).
pub const DEPTH_RANGE_M: [f32; 2] = [0.3, 1.5];
pub const MAX_SIDE: usize = 4096;
/// Frame names have six digits.
pub const MAX_COUNT: usize = 1_000_000;

/// What to generate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SynthConfig {
    pub seed: u64,
    pub count: usize,
    pub width: usize,
    pub height: usize,
}

impl SynthConfig {
    /// Checks the arguments; errors name the command-line flag and the allowed values.
    pub fn validate(&self) -> Result<(), LabError> {
        if !(1..=MAX_COUNT).contains(&self.count) {
            return Err(LabError::Argument {
                flag: "--count",
                value: self.count.to_string(),
                allowed: format!("must be 1..={MAX_COUNT} frames"),
            });
        }
        for (flag, v) in [("--width", self.width), ("--height", self.height)] {
            if !(8..=MAX_SIDE).contains(&v) || v % 8 != 0 {
                return Err(LabError::Argument {
                    flag,
                    value: v.to_string(),
                    allowed: format!("must be a multiple of 8 in 8..={MAX_SIDE} pixels"),
                });
            }
        }
        Ok(())
    }

    /// The camera of every frame: fx = fy = 0.9375 W (300 px at 320 wide, a RealSense-like
    /// field of view), principal point at the image centre.
    pub fn intrinsics(&self) -> Intrinsics {
        let f = self.width as f32 * 0.9375;
        Intrinsics {
            fx: f,
            fy: f,
            cx: self.width as f32 * 0.5 - 0.5,
            cy: self.height as f32 * 0.5 - 0.5,
        }
    }

    /// `dataset.json` for this configuration.
    pub fn info(&self) -> DatasetInfo {
        let k = self.intrinsics();
        DatasetInfo {
            format: layout::FORMAT.into(),
            version: layout::VERSION,
            seed: self.seed,
            count: self.count,
            width: self.width,
            height: self.height,
            intrinsics: IntrinsicsJson {
                fx: k.fx.into(),
                fy: k.fy.into(),
                cx: k.cx.into(),
                cy: k.cy.into(),
            },
            depth_range_m: DEPTH_RANGE_M.map(f64::from),
            depth_scale_m: layout::DEPTH_SCALE_M,
            classes: CLASS_NAMES.iter().map(|s| s.to_string()).collect(),
            generator: format!("didsee {}", env!("CARGO_PKG_VERSION")),
        }
    }
}

fn srgb(c: f32) -> u8 {
    (c.clamp(0.0, 1.0).powf(1.0 / 2.2) * 255.0).round() as u8
}

/// Frame `index` of the dataset with `cfg`'s seed and size (the count does not matter).
pub fn render_frame(cfg: &SynthConfig, index: usize) -> Frame {
    let mut rng = Rng::for_frame(cfg.seed, index as u64);
    let scene = Scene::random(&mut rng, cfg.width, cfg.height, cfg.intrinsics());
    let r = scene.render();
    let raw_m = sensor::simulate(&scene, &r.sensor_m, &mut rng);
    Frame {
        index,
        width: cfg.width,
        height: cfg.height,
        rgb: r
            .colour
            .iter()
            .flat_map(|c| [srgb(c.x), srgb(c.y), srgb(c.z)])
            .collect(),
        raw_m,
        gt_m: r.gt_m,
        class: r.class,
        meta: meta::frame_meta(index, &scene),
    }
}

/// Generates the dataset into `out` with `workers` threads (at least 1); `progress` gets the
/// number of frames written so far. An existing `dataset.json` is removed first and the new one
/// written last, so an interrupted run leaves no folder that looks complete.
pub fn generate(
    cfg: &SynthConfig,
    out: &Path,
    workers: usize,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<DatasetInfo, LabError> {
    cfg.validate()?;
    if workers == 0 {
        return Err(LabError::Argument {
            flag: "--jobs",
            value: "0".into(),
            allowed: "must be at least 1 worker thread".into(),
        });
    }
    std::fs::create_dir_all(out).map_err(|e| LabError::Write {
        path: out.to_path_buf(),
        reason: format!("cannot create the output folder: {e}"),
    })?;
    // An earlier run's dataset.json must not vouch for a mix of its frames and these.
    let json = out.join(layout::DATASET_JSON);
    if json.is_file() {
        std::fs::remove_file(&json).map_err(|e| LabError::Write {
            path: json.clone(),
            reason: format!("cannot remove the earlier run's file: {e}"),
        })?;
    }
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let first_error: Mutex<Option<(usize, LabError)>> = Mutex::new(None);
    std::thread::scope(|s| {
        for _ in 0..workers.min(cfg.count) {
            s.spawn(|| loop {
                if failed.load(Ordering::Relaxed) {
                    return;
                }
                let i = next.fetch_add(1, Ordering::Relaxed);
                if i >= cfg.count {
                    return;
                }
                let frame = render_frame(cfg, i);
                if let Err(e) = layout::write_frame(out, &frame) {
                    failed.store(true, Ordering::Relaxed);
                    if let Ok(mut slot) = first_error.lock() {
                        // Report the lowest failing frame, whichever thread got there first.
                        if slot.as_ref().is_none_or(|(j, _)| i < *j) {
                            *slot = Some((i, e));
                        }
                    }
                    return;
                }
                progress(done.fetch_add(1, Ordering::Relaxed) + 1);
            });
        }
    });
    let error = first_error.into_inner().unwrap_or_else(|p| p.into_inner());
    if let Some((_, e)) = error {
        return Err(e);
    }
    let info = cfg.info();
    crate::io::write::json(&out.join(layout::DATASET_JSON), &info)?;
    Ok(info)
}

#[cfg(test)]
mod tests;
