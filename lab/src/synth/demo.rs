//! The built-in RGB-D frame of the demo: frame 0 of the synthetic generator's seed 2 (a seed
//! the embedded model never trained on: it trained on seed 1), a tabletop with diffuse,
//! transparent and specular objects whose simulated sensor depth has the holes and see-through
//! values of an active-stereo camera.

use crate::synth::{render_frame, SynthConfig};

/// The seed of the demo frame (and of the held-out evaluation set in `models/README.md`).
pub const DEMO_SEED: u64 = 2;

/// One synthetic frame with its ground truth.
pub struct SampleFrame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    /// Raw sensor depth, u16 millimetres, 0 = missing.
    pub raw_depth_mm: Vec<u16>,
    pub gt_depth_m: Vec<f32>,
    /// Transparent or specular object pixels.
    pub object_mask: Vec<bool>,
    /// fx, fy, cx, cy.
    pub intrinsics: [f32; 4],
}

pub fn tabletop(width: u32, height: u32) -> SampleFrame {
    let cfg = SynthConfig {
        seed: DEMO_SEED,
        count: 1,
        width: width as usize,
        height: height as usize,
    };
    let f = render_frame(&cfg, 0);
    let k = cfg.intrinsics();
    SampleFrame {
        width,
        height,
        raw_depth_mm: f
            .raw_m
            .iter()
            .map(|&d| {
                if d.is_finite() && d > 0.0 {
                    (d * 1000.0).round().clamp(1.0, 65535.0) as u16
                } else {
                    0
                }
            })
            .collect(),
        gt_depth_m: f.gt_m,
        object_mask: f.class.iter().map(|&c| c == 2 || c == 3).collect(),
        rgb: f.rgb,
        intrinsics: [k.fx, k.fy, k.cx, k.cy],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_frame_has_see_through_objects_and_sensor_holes() {
        let s = tabletop(320, 240);
        let n = (s.width * s.height) as usize;
        assert_eq!(
            (s.rgb.len(), s.raw_depth_mm.len(), s.gt_depth_m.len()),
            (3 * n, n, n)
        );
        let objects = s.object_mask.iter().filter(|&&m| m).count();
        assert!(objects > 100, "{objects} object pixels");
        let holes = s.raw_depth_mm.iter().filter(|&&d| d == 0).count();
        assert!(holes > 0);
    }
}
