//! Classical depth completion: keep the sensor's valid depth, fill the missing pixels.
//!
//! This is the `fill` backend and also the depth preprocessing of the DidSee model (the paper
//! fills holes before normalising). Missing = NaN in the metres buffer.

use didsee_proto::{DepthRange, DepthView};

/// How missing pixels get a value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FillMethod {
    /// Depth of the nearest valid pixel (Euclidean, 8SSEDT propagation): what TransCG does.
    Nearest,
    /// Nearest valid pixel along each of 8 directions, averaged with weights that fall with
    /// colour difference (so a hole takes depth from the surface that looks like it) and with
    /// distance. Depth edges that coincide with colour edges stay sharp.
    ColorGuided {
        /// Colour distance (0..255 units, L2 over the channels) at which a candidate's weight
        /// drops to exp(-1/2).
        sigma: f32,
    },
}

impl FillMethod {
    pub const DEFAULT_GUIDED: Self = Self::ColorGuided { sigma: 12.0 };
}

const NONE: u32 = u32::MAX;

/// Converts the raw depth to metres (NaN = missing: 0, negative, NaN, inf), treating values
/// outside `range` as missing (a sensor that reports 6 m over a tabletop is wrong there, not
/// far away).
pub fn depth_to_metres(depth: &DepthView<'_>, range: Option<DepthRange>, out: &mut Vec<f32>) {
    // One tight loop per encoding (no per-pixel match) so the compiler vectorises it: this
    // runs on every request, over data that has just crossed cores.
    let (lo, hi) = range.map_or((f32::MIN_POSITIVE, f32::MAX), |r| {
        (r.min_m.max(f32::MIN_POSITIVE), r.max_m)
    });
    let keep = |d: f32| if d >= lo && d <= hi { d } else { f32::NAN };
    out.clear();
    match depth {
        DepthView::U16 {
            units,
            scale_m_per_unit,
        } => out.extend(units.iter().map(|&u| keep(u as f32 * scale_m_per_unit))),
        // NaN and +-inf fail the comparisons and become NaN.
        DepthView::F32Metres(m) => out.extend(m.iter().map(|&d| keep(d))),
    }
}

/// Fills the NaN pixels of `depth_m` (row-major `width` x `height`) in place; `color` is
/// `width * height * 3` interleaved bytes (channel order does not matter). Returns how many
/// pixels were filled. An image with no valid pixel stays all NaN.
pub fn fill_missing_depth(
    depth_m: &mut [f32],
    color: &[u8],
    width: usize,
    height: usize,
    method: FillMethod,
) -> usize {
    assert_eq!(depth_m.len(), width * height, "depth buffer size");
    assert_eq!(color.len(), width * height * 3, "colour buffer size");
    let missing = depth_m.iter().filter(|d| d.is_nan()).count();
    if missing == 0 || missing == depth_m.len() {
        return 0;
    }
    match method {
        FillMethod::Nearest => fill_nearest(depth_m, width, height),
        FillMethod::ColorGuided { sigma } => fill_guided(depth_m, color, width, height, sigma),
    }
    missing
}

/// Fills every NaN pixel with its nearest valid pixel's depth (TransCG's preprocessing);
/// returns how many were filled. An image with no valid pixel stays all NaN.
pub fn fill_nearest_depth(depth_m: &mut [f32], width: usize, height: usize) -> usize {
    assert_eq!(depth_m.len(), width * height, "depth buffer size");
    let missing = depth_m.iter().filter(|d| d.is_nan()).count();
    if missing == 0 || missing == depth_m.len() {
        return 0;
    }
    fill_nearest(depth_m, width, height);
    missing
}

fn fill_nearest(depth_m: &mut [f32], w: usize, h: usize) {
    let mut site: Vec<u32> = depth_m
        .iter()
        .enumerate()
        .map(|(i, d)| if d.is_nan() { NONE } else { i as u32 })
        .collect();
    let dist2 = |site: u32, x: usize, y: usize| -> u64 {
        let (sx, sy) = ((site as usize % w) as i64, (site as usize / w) as i64);
        let (dx, dy) = (sx - x as i64, sy - y as i64);
        (dx * dx + dy * dy) as u64
    };
    let relax = |site: &mut [u32], x: usize, y: usize, nx: isize, ny: isize| {
        if nx < 0 || ny < 0 || nx as usize >= w || ny as usize >= h {
            return;
        }
        let cand = site[ny as usize * w + nx as usize];
        if cand == NONE {
            return;
        }
        let i = y * w + x;
        if site[i] == NONE || dist2(cand, x, y) < dist2(site[i], x, y) {
            site[i] = cand;
        }
    };
    for y in 0..h {
        for x in 0..w {
            let (xi, yi) = (x as isize, y as isize);
            for (dx, dy) in [(-1, 0), (-1, -1), (0, -1), (1, -1)] {
                relax(&mut site, x, y, xi + dx, yi + dy);
            }
        }
        for x in (0..w).rev() {
            relax(&mut site, x, y, x as isize + 1, y as isize);
        }
    }
    for y in (0..h).rev() {
        for x in (0..w).rev() {
            let (xi, yi) = (x as isize, y as isize);
            for (dx, dy) in [(1, 0), (1, 1), (0, 1), (-1, 1)] {
                relax(&mut site, x, y, xi + dx, yi + dy);
            }
        }
        for x in 0..w {
            relax(&mut site, x, y, x as isize - 1, y as isize);
        }
    }
    for i in 0..depth_m.len() {
        if depth_m[i].is_nan() && site[i] != NONE {
            depth_m[i] = depth_m[site[i] as usize];
        }
    }
}

fn fill_guided(depth_m: &mut [f32], color: &[u8], w: usize, h: usize, sigma: f32) {
    let n = w * h;
    let mut sum = vec![0f32; n];
    let mut weight = vec![0f32; n];
    let mut carry = vec![NONE; n];
    let inv_two_sigma2 = 1.0 / (2.0 * sigma * sigma);
    let valid = |i: usize| !depth_m[i].is_nan();
    for (dx, dy) in [
        (1isize, 0isize),
        (-1, 0),
        (0, 1),
        (0, -1),
        (1, 1),
        (-1, 1),
        (1, -1),
        (-1, -1),
    ] {
        // Visit (x - dx, y - dy) before (x, y) so `carry` propagates along the ray.
        let rows: Vec<usize> = if dy < 0 {
            (0..h).rev().collect()
        } else {
            (0..h).collect()
        };
        for &y in &rows {
            for k in 0..w {
                let x = if dx < 0 { w - 1 - k } else { k };
                let i = y * w + x;
                if valid(i) {
                    carry[i] = i as u32;
                    continue;
                }
                let (px, py) = (x as isize - dx, y as isize - dy);
                let src = if px < 0 || py < 0 || px as usize >= w || py as usize >= h {
                    NONE
                } else {
                    carry[py as usize * w + px as usize]
                };
                carry[i] = src;
                if src == NONE {
                    continue;
                }
                let s = src as usize;
                let steps = (s % w).abs_diff(x).max((s / w).abs_diff(y)) as f32;
                let c2: f32 = (0..3)
                    .map(|c| {
                        let d = color[i * 3 + c] as f32 - color[s * 3 + c] as f32;
                        d * d
                    })
                    .sum();
                // The floor keeps a candidate when every direction differs in colour.
                let wgt = ((-c2 * inv_two_sigma2).exp() + 1e-4) / steps;
                sum[i] += wgt * depth_m[s];
                weight[i] += wgt;
            }
        }
    }
    for i in 0..n {
        if depth_m[i].is_nan() && weight[i] > 0.0 {
            depth_m[i] = sum[i] / weight[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grey(w: usize, h: usize) -> Vec<u8> {
        vec![128; w * h * 3]
    }

    #[test]
    fn keeps_valid_pixels_and_fills_all_holes() {
        let (w, h) = (9, 7);
        let mut d: Vec<f32> = (0..w * h).map(|i| 1.0 + i as f32 * 0.01).collect();
        let orig = d.clone();
        for i in [0, 10, 11, 12, 30, 62] {
            d[i] = f32::NAN;
        }
        for method in [FillMethod::Nearest, FillMethod::DEFAULT_GUIDED] {
            let mut x = d.clone();
            assert_eq!(fill_missing_depth(&mut x, &grey(w, h), w, h, method), 6);
            assert!(x.iter().all(|v| v.is_finite()));
            for i in 0..w * h {
                if !d[i].is_nan() {
                    assert_eq!(x[i], orig[i]);
                }
            }
        }
    }

    #[test]
    fn nearest_takes_the_closest_valid_pixel() {
        // 1 x 7 row: valid at 0 (1 m) and 6 (2 m); pixel 2 is nearer to 0, pixel 5 to 6.
        let mut d = vec![1.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN, f32::NAN, 2.0];
        fill_missing_depth(&mut d, &grey(7, 1), 7, 1, FillMethod::Nearest);
        assert_eq!(d[1], 1.0);
        assert_eq!(d[2], 1.0);
        assert_eq!(d[4], 2.0);
        assert_eq!(d[5], 2.0);
        // 2D: a single valid pixel fills everything with its depth.
        let mut d = vec![f32::NAN; 25];
        d[12] = 0.7;
        fill_missing_depth(&mut d, &grey(5, 5), 5, 5, FillMethod::Nearest);
        assert!(d.iter().all(|&v| v == 0.7));
    }

    #[test]
    fn guided_fill_follows_colour_edges() {
        // Left half dark at 0.5 m, right half bright at 1.5 m; a hole straddles the edge.
        let (w, h) = (20, 10);
        let mut color = vec![0u8; w * h * 3];
        let mut d = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let i = y * w + x;
                let right = x >= 10;
                color[i * 3..i * 3 + 3].fill(if right { 220 } else { 30 });
                d[i] = if right { 1.5 } else { 0.5 };
            }
        }
        for y in 3..7 {
            for x in 6..14 {
                d[y * w + x] = f32::NAN;
            }
        }
        fill_missing_depth(&mut d, &color, w, h, FillMethod::DEFAULT_GUIDED);
        for y in 3..7 {
            for x in 6..14 {
                let want = if x >= 10 { 1.5 } else { 0.5 };
                assert!(
                    (d[y * w + x] - want).abs() < 0.01,
                    "({x},{y}) = {}",
                    d[y * w + x]
                );
            }
        }
    }

    #[test]
    fn empty_or_full_images_are_left_alone() {
        let mut d = vec![f32::NAN; 4];
        assert_eq!(
            fill_missing_depth(&mut d, &grey(2, 2), 2, 2, FillMethod::Nearest),
            0
        );
        assert!(d.iter().all(|v| v.is_nan()));
        let mut d = vec![1.0; 4];
        assert_eq!(
            fill_missing_depth(&mut d, &grey(2, 2), 2, 2, FillMethod::Nearest),
            0
        );
    }

    #[test]
    fn out_of_range_depth_counts_as_missing() {
        let units = [0u16, 500, 2000, 900];
        let view = DepthView::U16 {
            units: units[..].into(),
            scale_m_per_unit: 0.001,
        };
        let mut out = Vec::new();
        depth_to_metres(&view, DepthRange::new(0.3, 1.5).ok(), &mut out);
        assert!(out[0].is_nan() && out[2].is_nan());
        assert_eq!(out[1], 500.0 * 0.001f32);
        assert_eq!(out[3], 900.0 * 0.001f32);
        depth_to_metres(&view, None, &mut out);
        assert!(out[0].is_nan());
        assert_eq!(out[2], 2.0);
        let m = [0.0f32, -1.0, f32::NAN, f32::INFINITY, 0.25];
        let view = DepthView::F32Metres(m[..].into());
        depth_to_metres(&view, None, &mut out);
        assert!(out[..4].iter().all(|d| d.is_nan()));
        assert_eq!(out[4], 0.25);
    }
}
