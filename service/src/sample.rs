//! A built-in RGB-D frame for the demo: a textured table seen from above at an angle, a matte
//! box, and a "glass" cylinder where the sensor returns what an active-stereo camera would
//! (holes, and the table's depth seen through it), so the completion has something to do.

/// One synthetic frame with its ground truth.
pub struct SampleFrame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<u8>,
    /// Raw sensor depth, u16 millimetres, 0 = missing.
    pub raw_depth_mm: Vec<u16>,
    pub gt_depth_m: Vec<f32>,
    /// fx, fy, cx, cy.
    pub intrinsics: [f32; 4],
}

pub fn tabletop(width: u32, height: u32) -> SampleFrame {
    let (w, h) = (width as usize, height as usize);
    let fx = 0.9 * w as f32;
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let mut rgb = vec![0u8; w * h * 3];
    let mut raw = vec![0u16; w * h];
    let mut gt = vec![0f32; w * h];
    // Table plane: depth grows towards the top of the image (camera tilted down).
    let table = |v: f32| 0.75 + 0.35 * (1.0 - v / h as f32);
    let (bx0, bx1, by0, by1) = (w / 8, w * 3 / 8, h / 2, h * 3 / 4);
    let (gcx, gcy, gr) = (w as f32 * 0.68, h as f32 * 0.55, h as f32 * 0.16);
    let mut rng = 0x2545_f491_4f6c_dd1du64;
    let mut noise = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 40) as f32 / (1u64 << 24) as f32 - 0.5
    };
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let t = table(y as f32);
            let checker = ((x / 16 + y / 16) % 2) as u8;
            let mut c = [150 + 30 * checker, 110 + 20 * checker, 70];
            let mut d = t;
            let mut sensor = Some(t);
            let in_box = (bx0..bx1).contains(&x) && (by0..by1).contains(&y);
            let (dx, dy) = (x as f32 - gcx, (y as f32 - gcy) * 0.8);
            let in_glass = dx * dx + dy * dy < gr * gr;
            if in_box {
                d = t - 0.08;
                c = [60, 90, 200];
                sensor = Some(d);
            } else if in_glass {
                d = t - 0.1 - 0.03 * (1.0 - (dx * dx + dy * dy) / (gr * gr));
                // Glass: background tinted and brightened, a highlight stripe.
                c = [
                    (c[0] as f32 * 0.6 + 80.0) as u8,
                    (c[1] as f32 * 0.7 + 90.0) as u8,
                    (c[2] as f32 * 0.8 + 110.0) as u8,
                ];
                if dx.abs() < gr * 0.12 {
                    c = [245, 245, 250];
                }
                // Active stereo on glass: mostly holes, otherwise the table behind it.
                sensor = if (x / 6 + y / 5) % 3 == 0 {
                    Some(t)
                } else {
                    None
                };
            }
            gt[i] = d;
            rgb[3 * i..3 * i + 3].copy_from_slice(&c);
            raw[i] = match sensor {
                Some(s) => {
                    let noisy = s * (1.0 + 0.004 * noise() * s);
                    (noisy * 1000.0).round() as u16
                }
                None => 0,
            };
        }
    }
    SampleFrame {
        width,
        height,
        rgb,
        raw_depth_mm: raw,
        gt_depth_m: gt,
        intrinsics: [fx, fx, cx, cy],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sample_has_holes_on_the_glass_and_depth_elsewhere() {
        let s = tabletop(160, 120);
        let holes = s.raw_depth_mm.iter().filter(|&&d| d == 0).count();
        assert!(holes > 200 && holes < 160 * 120 / 4, "{holes}");
        assert!(s.gt_depth_m.iter().all(|d| (0.5..1.2).contains(d)));
    }
}
