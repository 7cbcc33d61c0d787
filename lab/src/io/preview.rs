//! Colourised previews of depth, for people: the turbo colour map.

/// Turbo colour map (polynomial fit), `x` in [0, 1].
pub fn turbo(x: f32) -> [u8; 3] {
    let x = x.clamp(0.0, 1.0);
    let poly = |c: [f32; 6]| {
        let v = c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))));
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    [
        poly([
            0.135_721_38,
            4.615_392_6,
            -42.660_324,
            132.131_08,
            -152.942_4,
            59.286_38,
        ]),
        poly([
            0.091_402_61,
            2.194_188_4,
            4.842_966_6,
            -14.185_033,
            4.277_298_6,
            2.829_566,
        ]),
        poly([
            0.106_673_3,
            12.641_946,
            -60.582_05,
            110.362_77,
            -89.903_11,
            27.348_25,
        ]),
    ]
}

/// Colourised depth: near = blue, far = red over [min_m, max_m]; no depth = black.
pub fn depth_color_image(depth_m: &[f32], min_m: f32, max_m: f32) -> Vec<u8> {
    let span = (max_m - min_m).max(1e-6);
    let mut out = Vec::with_capacity(depth_m.len() * 3);
    for &d in depth_m {
        if d.is_finite() && d > 0.0 {
            out.extend_from_slice(&turbo((d - min_m) / span));
        } else {
            out.extend_from_slice(&[0, 0, 0]);
        }
    }
    out
}

/// The range of finite positive values (for colourising), or `None` if there are none.
pub fn finite_range(depth_m: &[f32]) -> Option<(f32, f32)> {
    depth_m
        .iter()
        .filter(|d| d.is_finite() && **d > 0.0)
        .fold(None, |acc, &d| match acc {
            None => Some((d, d)),
            Some((lo, hi)) => Some((lo.min(d), hi.max(d))),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turbo_goes_from_dark_blue_to_dark_red() {
        let lo = turbo(0.1);
        let hi = turbo(0.9);
        assert!(lo[2] > lo[0]);
        assert!(hi[0] > hi[2]);
    }
}
