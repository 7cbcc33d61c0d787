//! The raw depth of an active-stereo camera (RealSense D400-like), from the ideal sensor depth
//! the renderer gives (see-through depth on glass, reflected path or holes on metal):
//!
//! - occlusion holes: background pixels the second imager cannot see past a nearer edge (a
//!   band left of the edge, as wide as the disparity jump), and ragged holes along every depth
//!   discontinuity;
//! - noise constant in disparity (so sigma_z grows as z^2: [`NOISE_K`] z^2 metres) with a
//!   spatially smooth part, then disparity quantisation to 1/32 pixel;
//! - a few random dropout blobs; depth outside the sensor's reach is no depth.

use super::rng::{hash01, value_noise, Rng};
use super::scene::Scene;

/// Stereo baseline, metres (a D435 has 50 mm).
pub const BASELINE_M: f32 = 0.05;
/// Depth noise: sigma_z = NOISE_K * z^2 (1.25 mm at 0.5 m, 5 mm at 1 m).
pub const NOISE_K: f32 = 0.005;
/// Disparity quantisation step, pixels.
const SUBPIXEL: f32 = 1.0 / 32.0;
/// Disparity jump (pixels) that makes a depth edge.
pub const EDGE_DISPARITY_PX: f32 = 0.35;
const MIN_RANGE_M: f32 = 0.15;
const MAX_RANGE_M: f32 = 6.0;

/// Focal length times baseline: disparity (pixels) = `fb / z`.
pub fn focal_baseline(scene: &Scene) -> f32 {
    scene.intrinsics.fx * BASELINE_M
}

/// Whether pixel `i` of a `w`-wide map has a 4-neighbour whose disparity differs by more than
/// [`EDGE_DISPARITY_PX`] (a neighbour without depth counts as no edge).
pub fn is_depth_edge(depth: &[f32], w: usize, i: usize, fb: f32) -> bool {
    let z = depth[i];
    if !z.is_finite() {
        return false;
    }
    let (x, y, h) = (i % w, i / w, depth.len() / w);
    let mut neighbours = [None; 4];
    if x > 0 {
        neighbours[0] = Some(i - 1);
    }
    if x + 1 < w {
        neighbours[1] = Some(i + 1);
    }
    if y > 0 {
        neighbours[2] = Some(i - w);
    }
    if y + 1 < h {
        neighbours[3] = Some(i + w);
    }
    neighbours.into_iter().flatten().any(|j| {
        let zj = depth[j];
        zj.is_finite() && (fb / z - fb / zj).abs() > EDGE_DISPARITY_PX
    })
}

/// The raw depth map in metres, NaN = no depth.
pub fn simulate(scene: &Scene, ideal: &[f32], rng: &mut Rng) -> Vec<f32> {
    let (w, h) = (scene.width, scene.height);
    let fb = focal_baseline(scene);
    let salt = scene.salt ^ 0x5E45_0000;
    let disp: Vec<f32> = ideal
        .iter()
        .map(|&z| {
            if z.is_finite() && z > 0.0 {
                fb / z
            } else {
                f32::NAN
            }
        })
        .collect();
    let mut raw = vec![f32::NAN; w * h];
    let max_shift = 32.min(w);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let d = disp[i];
            if !d.is_finite() {
                continue;
            }
            // Occluded in the second (right) imager: a nearer pixel `s` to the right shifts
            // over this one there (the band left of every foreground edge, as on a D400).
            let occluded = (1..max_shift.min(w - x)).any(|s| {
                let ds = disp[i + s];
                ds.is_finite() && ds - d > s as f32
            });
            if occluded {
                continue;
            }
            // Ragged holes along depth edges (1-2 pixels).
            if is_depth_edge(ideal, w, i, fb) && hash01(x as i32, y as i32, salt) < 0.85 {
                continue;
            }
            let near_edge = [
                (x.wrapping_sub(1), y),
                (x + 1, y),
                (x, y.wrapping_sub(1)),
                (x, y + 1),
            ]
            .iter()
            .any(|&(nx, ny)| nx < w && ny < h && is_depth_edge(ideal, w, ny * w + nx, fb));
            if near_edge && hash01(x as i32, y as i32, salt ^ 1) < 0.35 {
                continue;
            }
            // Noise constant in disparity: sigma_d = NOISE_K * fb gives sigma_z = NOISE_K z^2.
            let sigma_d = NOISE_K * fb;
            let smooth = (value_noise(x as f32 / 6.0, y as f32 / 6.0, salt ^ 2) - 0.5) * 2.4;
            let noisy = d + sigma_d * (0.6 * smooth + 0.8 * rng.gauss());
            let q = (noisy / SUBPIXEL).round() * SUBPIXEL;
            if q <= 0.0 {
                continue;
            }
            let z = fb / q;
            if (MIN_RANGE_M..=MAX_RANGE_M).contains(&z) {
                raw[i] = z;
            }
        }
    }
    // Dropout blobs (IR-absorbing spots, saturation): ellipses with noisy boundaries.
    let scale = w as f32 / 320.0;
    for _ in 0..rng.int(0, 3) {
        let (cx, cy) = (rng.range(0.0, w as f32), rng.range(0.0, h as f32));
        let (rx, ry) = (rng.range(3.0, 12.0) * scale, rng.range(3.0, 12.0) * scale);
        let blob_salt = rng.next_u64();
        let (x0, x1) = (
            (cx - rx * 1.5).max(0.0) as usize,
            ((cx + rx * 1.5) as usize).min(w),
        );
        let (y0, y1) = (
            (cy - ry * 1.5).max(0.0) as usize,
            ((cy + ry * 1.5) as usize).min(h),
        );
        for y in y0..y1 {
            for x in x0..x1 {
                let (dx, dy) = ((x as f32 - cx) / rx, (y as f32 - cy) / ry);
                let wobble = 0.7 + 0.6 * value_noise(x as f32 / 3.0, y as f32 / 3.0, blob_salt);
                if dx * dx + dy * dy < wobble {
                    raw[y * w + x] = f32::NAN;
                }
            }
        }
    }
    raw
}
