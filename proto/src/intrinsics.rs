//! Pinhole intrinsics and the back-projection the response's point cloud follows.

use serde::{Deserialize, Serialize};

/// Pinhole intrinsics in pixels, for the image they come with. Pixel (u, v) is column u, row v,
/// with integer coordinates at pixel centres (the GraspNet / Open3D convention).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

impl Intrinsics {
    /// Point in metres, x right, y down, z forward (optical frame, REP 103 `_optical`).
    #[inline]
    pub fn back_project(&self, u: f32, v: f32, z_m: f32) -> [f32; 3] {
        [
            (u - self.cx) * z_m / self.fx,
            (v - self.cy) * z_m / self.fy,
            z_m,
        ]
    }

    /// Organised cloud: `out[3 * i..3 * i + 3]` is pixel i's point, NaN where depth is NaN.
    pub fn organised_cloud(&self, depth_m: &[f32], width: usize, out: &mut [f32]) {
        for (i, (&z, p)) in depth_m.iter().zip(out.chunks_exact_mut(3)).enumerate() {
            let q = if z.is_finite() {
                self.back_project((i % width) as f32, (i / width) as f32, z)
            } else {
                [f32::NAN; 3]
            };
            p.copy_from_slice(&q);
        }
    }

    /// The same camera for an image resized from `from` to `to` (width, height) pixels.
    /// Focal lengths and principal point scale with each axis, as TransCG and DREDS do it.
    pub fn scaled(self, from: (usize, usize), to: (usize, usize)) -> Self {
        if from == to || from.0 == 0 || from.1 == 0 {
            return self;
        }
        let sx = to.0 as f32 / from.0 as f32;
        let sy = to.1 as f32 / from.1 as f32;
        Self {
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn back_projects_like_graspnet() {
        let k = Intrinsics {
            fx: 500.0,
            fy: 400.0,
            cx: 2.0,
            cy: 1.0,
        };
        let p = k.back_project(7.0, 5.0, 2.0);
        assert_eq!(p, [5.0 * 2.0 / 500.0, 4.0 * 2.0 / 400.0, 2.0]);
        let mut out = vec![0.0; 12];
        k.organised_cloud(&[1.0, f32::NAN, 1.0, 1.0], 2, &mut out);
        assert_eq!(&out[0..3], &[-2.0 / 500.0, -1.0 / 400.0, 1.0]);
        assert!(out[3].is_nan() && out[5].is_nan());
        assert_eq!(out[11], 1.0);
    }
}
