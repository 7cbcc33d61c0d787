//! Sensor-trusting fusion: the sensor's depth wherever it is valid on a surface it measures
//! well, the network's depth only where the sensor has no depth or the class map says the
//! surface is transparent or specular and the sensor reads deeper than the network there:
//! such surfaces make an active sensor read too deep (through the glass to what lies behind,
//! or along a mirror's reflected path), not too near.
//!
//! Alignment: each connected region of inserted pixels gets one offset, the median of
//! `sensor - network` over the kept sensor pixels within `ring_px` of the region. It shifts the
//! pixels of the region the class map trusts (the sensor's holes on surfaces it measures),
//! over the whole region or fading out over `fade_px` pixels into it. A hole on a surface is
//! most likely that surface going on, so its depth should meet the sensor's at the seam. A
//! transparent or specular object is a surface of its own, in front of what surrounds it: the
//! sensor's depth around it says nothing about the object's, and shifting the object towards
//! the background behind it made its depth worse.

use std::collections::VecDeque;

/// Where a pixel's depth came from (the values of the response's source map).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum DepthSource {
    /// The sensor's own depth, unchanged.
    Sensor = 0,
    /// The network's depth (in the sensor's holes, shifted to meet the sensor around them).
    Model = 1,
    /// A classical hole fill from the neighbouring sensor depth.
    Fill = 2,
}

/// Class ids of the protocol's class map (docs/protocol.md).
pub const CLASS_TRANSPARENT: u8 = 2;
pub const CLASS_SPECULAR: u8 = 3;

/// The fusion rule's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionSettings {
    /// How far around an inserted region (pixels, Chebyshev distance) the kept sensor pixels
    /// that fit its offset lie.
    pub ring_px: usize,
    /// Over how many pixels into a region its offset fades out (0, the default: the whole
    /// region is shifted). Only the pixels of the region the class map trusts (the sensor's
    /// holes) are shifted; transparent and specular ones keep the network's depth.
    pub fade_px: usize,
    /// Regions whose ring has fewer kept pixels than this are inserted without an offset.
    pub min_ring_pixels: usize,
    /// How much closer (distance in the decoded class image, whose palette colours span
    /// [-1, 1] per channel: black to green is 2) a pixel's colour must be to a transparent
    /// or specular colour than to a background or diffuse one before the sensor's depth
    /// there is replaced. 0 (the default) follows the class map; more keeps the sensor where
    /// the class map is unsure (the grey levels of the embedded model's palette lie 1.15
    /// apart); less replaces it where the class map is unsure. The see-through test
    /// ([`Self::see_through_m`]) still guards every measured pixel.
    pub class_margin: f32,
    /// On a transparent or specular pixel where the sensor has depth z, the network's aligned
    /// depth is taken only where it is nearer than the sensor's by more than this many metres
    /// times (z / 1 m)^2, the way a depth camera's noise grows; elsewhere the sensor's
    /// reading stays. `None`: the class map alone decides.
    pub see_through_m: Option<f32>,
    /// The transparent and specular area of the class map is shrunk by this many pixels
    /// before use (default 0): the decoded class map is blurred across an object's outline,
    /// where the sensor usually reads the surface right, but the see-through test already
    /// keeps those readings, and shrinking cost more object pixels than it kept right.
    pub erode_px: usize,
    /// Bring the network's depth to the sensor's scale by the median of sensor minus network
    /// over the measured pixels the class map trusts (at least `min_ring_pixels` of them)
    /// before the see-through test compares the two, and before each region's ring offset
    /// is fitted (a hole whose ring is too small keeps this one). The network's depth carries
    /// a bias per frame: on a real frame of a bookshelf at 2 m it was nearer than the sensor
    /// by more than the test's margin, so surfaces the class map took for glass lost the
    /// sensor's right depth. Transparent and specular pixels that take the network's depth
    /// take it unshifted: on objects the bias is not the frame's (docs/measurements.md).
    pub frame_offset: bool,
}

impl Default for FusionSettings {
    fn default() -> Self {
        Self {
            ring_px: 4,
            fade_px: 0,
            min_ring_pixels: 8,
            class_margin: 0.0,
            see_through_m: Some(0.02),
            erode_px: 0,
            frame_offset: true,
        }
    }
}

/// Whether a class id is a surface the sensor measures badly.
pub fn is_untrusted_class(class: u8) -> bool {
    matches!(class, CLASS_TRANSPARENT | CLASS_SPECULAR)
}

/// Per pixel of a decoded class image (`[3, H*W]`, [-1, 1]), whether it shows a transparent
/// or specular surface by at least `margin` (see [`FusionSettings::class_margin`]).
/// `palette[k]` is the colour of class id `k`.
pub fn untrusted_surfaces(semantic_chw: &[f32], palette: &[[u8; 3]], margin: f32) -> Vec<bool> {
    let pixels = semantic_chw.len() / 3;
    let colours: Vec<(bool, [f32; 3])> = palette
        .iter()
        .enumerate()
        .map(|(k, c)| {
            let untrusted = u8::try_from(k).is_ok_and(is_untrusted_class);
            (untrusted, c.map(|v| f32::from(v) / 255.0 * 2.0 - 1.0))
        })
        .collect();
    (0..pixels)
        .map(|i| {
            let px = [0, 1, 2].map(|j| semantic_chw[j * pixels + i]);
            let (mut to_untrusted, mut to_trusted) = (f32::INFINITY, f32::INFINITY);
            for (untrusted, c) in &colours {
                let d = (0..3).map(|j| (px[j] - c[j]).powi(2)).sum::<f32>().sqrt();
                let best = if *untrusted {
                    &mut to_untrusted
                } else {
                    &mut to_trusted
                };
                *best = best.min(d);
            }
            to_untrusted + margin < to_trusted
        })
        .collect()
}

/// Fuses `sensor_m` (NaN = no depth) with `model_m` into `out_m`, and writes the source of
/// every pixel into `source`. `untrusted` (same size: the surfaces the sensor measures badly)
/// may be empty: then only the sensor's holes take the network's depth. Returns the number
/// of pixels taken from the network.
pub fn fuse(
    sensor_m: &[f32],
    model_m: &[f32],
    untrusted: &[bool],
    width: usize,
    settings: &FusionSettings,
    out_m: &mut Vec<f32>,
    source: &mut Vec<u8>,
) -> usize {
    let n = sensor_m.len();
    let height = n.checked_div(width).unwrap_or(0);
    let untrusted: Vec<bool> = if settings.erode_px > 0 && untrusted.len() == n {
        let depth = depth_into_regions(untrusted, width, height, settings.erode_px);
        depth
            .iter()
            .map(|&d| d > settings.erode_px as u32)
            .collect()
    } else {
        untrusted.to_vec()
    };
    let inserted: Vec<bool> = (0..n)
        .map(|i| !sensor_m[i].is_finite() || untrusted.get(i).copied().unwrap_or(false))
        .collect();
    let frame_offset = if settings.frame_offset {
        let residuals: Vec<f32> = (0..n)
            .filter(|&i| !inserted[i] && model_m[i].is_finite())
            .map(|i| sensor_m[i] - model_m[i])
            .collect();
        median(residuals, settings.min_ring_pixels)
    } else {
        0.0
    };
    let model = |i: usize| model_m[i] + frame_offset;

    // Label the connected regions of inserted pixels (4-neighbourhood).
    const NONE: u32 = u32::MAX;
    let mut region = vec![NONE; n];
    let mut regions = 0u32;
    let mut queue = VecDeque::new();
    for start in 0..n {
        if !inserted[start] || region[start] != NONE {
            continue;
        }
        region[start] = regions;
        queue.push_back(start);
        while let Some(i) = queue.pop_front() {
            let (x, y) = (i % width, i / width);
            let mut visit = |j: usize| {
                if inserted[j] && region[j] == NONE {
                    region[j] = regions;
                    queue.push_back(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < width {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - width);
            }
            if y + 1 < height {
                visit(i + width);
            }
        }
        regions += 1;
    }

    // Give each kept pixel within `ring_px` of a region the nearest region's label, by a
    // breadth-first sweep from all regions at once (8-neighbourhood = Chebyshev distance).
    let mut ring = vec![NONE; n];
    let mut dist = vec![u32::MAX; n];
    let mut queue: VecDeque<usize> = (0..n).filter(|&i| inserted[i]).collect();
    for &i in &queue {
        dist[i] = 0;
    }
    while let Some(i) = queue.pop_front() {
        let d = dist[i];
        if d as usize >= settings.ring_px {
            continue;
        }
        let label = if inserted[i] { region[i] } else { ring[i] };
        let (x, y) = ((i % width) as isize, (i / width) as isize);
        for (dx, dy) in [
            (-1, -1),
            (0, -1),
            (1, -1),
            (-1, 0),
            (1, 0),
            (-1, 1),
            (0, 1),
            (1, 1),
        ] {
            let (nx, ny) = (x + dx, y + dy);
            if nx < 0 || ny < 0 || nx >= width as isize || ny >= height as isize {
                continue;
            }
            let j = ny as usize * width + nx as usize;
            if !inserted[j] && dist[j] == u32::MAX {
                dist[j] = d + 1;
                ring[j] = label;
                queue.push_back(j);
            }
        }
    }
    let mut residuals: Vec<Vec<f32>> = vec![Vec::new(); regions as usize];
    for i in 0..n {
        if ring[i] != NONE && model_m[i].is_finite() {
            residuals[ring[i] as usize].push(sensor_m[i] - model(i));
        }
    }
    let offsets: Vec<f32> = residuals
        .into_iter()
        .map(|r| median(r, settings.min_ring_pixels))
        .collect();

    let depth_in = if settings.fade_px > 0 {
        depth_into_regions(&inserted, width, height, settings.fade_px)
    } else {
        Vec::new()
    };
    let fade = |i: usize| match depth_in.get(i) {
        // 1 at the seam, falling to 0 at fade_px + 1 pixels in.
        Some(&d) => (1.0 - (d.saturating_sub(1)) as f32 / settings.fade_px as f32).max(0.0),
        None => 1.0,
    };

    out_m.clear();
    source.clear();
    let mut taken = 0;
    for i in 0..n {
        let glass = untrusted.get(i).copied().unwrap_or(false);
        // The network's depth on the sensor's scale: what the see-through test compares.
        let aligned = if glass {
            model(i)
        } else {
            let offset = offsets.get(region[i] as usize).copied().unwrap_or(0.0);
            model(i) + if offset != 0.0 { offset * fade(i) } else { 0.0 }
        };
        let sensor_behind = |margin: f32| sensor_m[i] - aligned > margin * sensor_m[i].powi(2);
        let replace = inserted[i]
            && (!sensor_m[i].is_finite() || settings.see_through_m.is_none_or(sensor_behind));
        if replace {
            taken += 1;
            out_m.push(if glass { model_m[i] } else { aligned });
            source.push(DepthSource::Model as u8);
        } else {
            out_m.push(sensor_m[i]);
            source.push(DepthSource::Sensor as u8);
        }
    }
    taken
}

/// The median of `values`, or 0 when there are fewer than `min_count` (at least one).
fn median(mut values: Vec<f32>, min_count: usize) -> f32 {
    if values.len() < min_count.max(1) {
        return 0.0;
    }
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f32::total_cmp).1
}

/// For each inserted pixel, its Chebyshev distance to the nearest kept pixel (1 next to the
/// seam), up to `limit + 1`; `u32::MAX` deeper (or when nothing is kept). 0 for kept pixels.
fn depth_into_regions(inserted: &[bool], width: usize, height: usize, limit: usize) -> Vec<u32> {
    let n = inserted.len();
    let mut dist = vec![u32::MAX; n];
    let mut queue: VecDeque<usize> = (0..n).filter(|&i| !inserted[i]).collect();
    for &i in &queue {
        dist[i] = 0;
    }
    while let Some(i) = queue.pop_front() {
        let d = dist[i];
        if d as usize > limit {
            continue;
        }
        let (x, y) = ((i % width) as isize, (i / width) as isize);
        for dy in -1..=1 {
            for dx in -1..=1 {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= width as isize || ny >= height as isize {
                    continue;
                }
                let j = ny as usize * width + nx as usize;
                if dist[j] == u32::MAX {
                    dist[j] = d + 1;
                    queue.push_back(j);
                }
            }
        }
    }
    dist
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn valid_lambertian_pixels_keep_the_sensor_depth_exactly() {
        let nan = f32::NAN;
        let sensor = [1.0, 1.1, nan, 1.3, 1.4, 1.5];
        let model = [0.5; 6];
        let classes: Vec<bool> = [0, 1, 0, 2, 0, 3].map(is_untrusted_class).to_vec();
        let (mut out, mut src) = (Vec::new(), Vec::new());
        // Single class pixels: not shrunk away.
        let settings = FusionSettings {
            erode_px: 0,
            ..FusionSettings::default()
        };
        let taken = fuse(&sensor, &model, &classes, 3, &settings, &mut out, &mut src);
        assert_eq!(taken, 3);
        assert_eq!((out[0], out[1], out[4]), (1.0, 1.1, 1.4));
        assert_eq!(src, vec![0, 0, 1, 1, 0, 1]);
    }

    #[test]
    fn an_inserted_region_is_shifted_to_meet_the_sensor_around_it() {
        // 9x9 plane at 2.0 m with a 3x3 hole; the network says 1.5 m everywhere (wrong scale).
        let w = 9;
        let mut sensor = vec![2.0f32; w * w];
        for y in 3..6 {
            for x in 3..6 {
                sensor[y * w + x] = f32::NAN;
            }
        }
        let model = vec![1.5f32; w * w];
        let (mut out, mut src) = (Vec::new(), Vec::new());
        let whole_region = FusionSettings {
            fade_px: 0,
            ..FusionSettings::default()
        };
        fuse(&sensor, &model, &[], w, &whole_region, &mut out, &mut src);
        assert!(out.iter().all(|&d| (d - 2.0).abs() < 1e-6), "{out:?}");
        assert_eq!(src.iter().filter(|&&s| s == 1).count(), 9);
    }

    #[test]
    fn the_offset_is_whole_at_the_seam_and_fades_into_the_region() {
        // A row at 2 m with a 5-pixel hole; the network says 1.5 m (offset 0.5).
        let nan = f32::NAN;
        let sensor = [2.0, 2.0, nan, nan, nan, nan, nan, 2.0, 2.0];
        let settings = FusionSettings {
            ring_px: 2,
            min_ring_pixels: 2,
            fade_px: 2,
            // The frame's offset would already bring the network to 2 m everywhere.
            frame_offset: false,
            ..FusionSettings::default()
        };
        let (mut out, mut src) = (Vec::new(), Vec::new());
        fuse(&sensor, &[1.5; 9], &[], 9, &settings, &mut out, &mut src);
        assert_eq!(out, [2.0, 2.0, 2.0, 1.75, 1.5, 1.75, 2.0, 2.0, 2.0]);
    }

    #[test]
    fn each_region_gets_its_own_offset_and_a_lone_region_none() {
        // Two holes on a 1 x 12 row: left surface at 1 m, right at 3 m; network off by -0.5.
        let nan = f32::NAN;
        let sensor = [1.0, 1.0, nan, 1.0, 1.0, 1.0, 3.0, 3.0, 3.0, nan, 3.0, 3.0];
        let model: Vec<f32> = sensor
            .iter()
            .map(|d| if d.is_nan() { 0.0 } else { d - 0.5 })
            .collect();
        let settings = FusionSettings {
            ring_px: 2,
            min_ring_pixels: 2,
            ..FusionSettings::default()
        };
        let (mut out, mut src) = (Vec::new(), Vec::new());
        fuse(&sensor, &model, &[], 12, &settings, &mut out, &mut src);
        assert_eq!(out[2], 0.5);
        assert_eq!(out[9], 0.5);
        // No sensor pixel at all: the network's depth as it is.
        fuse(&[nan; 4], &[0.7; 4], &[], 2, &settings, &mut out, &mut src);
        assert_eq!(out, vec![0.7; 4]);
    }

    #[test]
    fn a_glass_object_keeps_its_depth_while_a_hole_meets_the_sensor() {
        // One row: a table at 1 m with a hole at pixels 2-3 and a glass object at 8-10 that
        // the sensor reads through. The network has the table right except next to the two
        // regions, where its depth is blurred 10 cm nearer, and the glass at 0.6 m.
        let nan = f32::NAN;
        let mut sensor = [1.0f32; 14];
        sensor[2] = nan;
        sensor[3] = nan;
        let mut model = [1.0f32; 14];
        for i in [1, 4, 7, 11] {
            model[i] = 0.9;
        }
        model[2..4].fill(0.8);
        model[8..11].fill(0.6);
        let glass: Vec<bool> = (0..14).map(|i| (8..11).contains(&i)).collect();
        let settings = FusionSettings {
            ring_px: 1,
            min_ring_pixels: 2,
            ..FusionSettings::default()
        };
        let (mut out, mut src) = (Vec::new(), Vec::new());
        fuse(&sensor, &model, &glass, 14, &settings, &mut out, &mut src);
        // The hole is lifted by its ring's 0.1 m to meet the table; the glass is not moved
        // towards the table behind it.
        assert!(
            (out[2] - 0.9).abs() < 1e-6 && (out[3] - 0.9).abs() < 1e-6,
            "{out:?}"
        );
        assert_eq!(&out[8..11], &[0.6; 3]);
        assert_eq!(src, [0, 0, 1, 1, 0, 0, 0, 0, 1, 1, 1, 0, 0, 0]);
    }

    #[test]
    fn a_sensor_reading_nearer_than_the_network_stays_on_glass() {
        // A row on a transparent object: the sensor reads the table behind it (1.2 m) at
        // pixels 1 and 2, and the object itself (1.0 m) at pixel 3; the network says 1.0 m.
        let sensor = [1.0, 1.2, 1.2, 1.0, 1.0];
        let model = [1.0; 5];
        let glass = [false, true, true, true, false];
        let (mut out, mut src) = (Vec::new(), Vec::new());
        let settings = FusionSettings {
            min_ring_pixels: 1,
            erode_px: 0,
            ..FusionSettings::default()
        };
        assert_eq!(
            fuse(&sensor, &model, &glass, 5, &settings, &mut out, &mut src),
            2
        );
        assert_eq!(out, [1.0, 1.0, 1.0, 1.0, 1.0]);
        assert_eq!(src, [0, 1, 1, 0, 0]);
        // A network nearer by no more than the margin leaves the sensor's depth (no offset:
        // too few ring pixels).
        let near = [1.0, 1.195, 1.198, 1.0, 1.0];
        let settings = FusionSettings {
            see_through_m: Some(0.01),
            min_ring_pixels: 100,
            erode_px: 0,
            ..FusionSettings::default()
        };
        fuse(&near, &[1.19; 5], &glass, 5, &settings, &mut out, &mut src);
        assert_eq!(src, [0, 0, 0, 0, 0]);
        // The margin grows with the square of the depth: 5 cm in front of a reading at 1 m
        // (pixels 1 and 3) is replaced, in front of one at 2 m (margin 8 cm) it is not.
        let scaled = FusionSettings {
            see_through_m: Some(0.02),
            ..settings
        };
        let far = [1.0, 1.0, 2.0, 1.0, 1.0];
        fuse(
            &far,
            &[0.95, 0.95, 1.95, 0.95, 0.95],
            &glass,
            5,
            &scaled,
            &mut out,
            &mut src,
        );
        assert_eq!(src, [0, 1, 0, 1, 0]);
        // Off: the class map alone decides.
        let settings = FusionSettings {
            see_through_m: None,
            ..settings
        };
        fuse(&sensor, &model, &glass, 5, &settings, &mut out, &mut src);
        assert_eq!(src, [0, 1, 1, 1, 0]);
    }

    #[test]
    fn the_see_through_test_compares_the_sensor_with_the_network_on_its_scale() {
        // One row: a table at 1 m that the sensor reads right, with two glass objects on it.
        // At pixels 4-6 the sensor reads the table through the glass (true depth 0.6 m); at
        // 12-14 it reads the glass surface itself (0.6 m). The network has every depth 10 cm
        // too near.
        let mut sensor = [1.0f32; 18];
        sensor[12..15].fill(0.6);
        let mut model = [0.9f32; 18];
        model[4..7].fill(0.5);
        model[12..15].fill(0.5);
        let glass: Vec<bool> = (0..18)
            .map(|i| (4..7).contains(&i) || (12..15).contains(&i))
            .collect();
        let (mut out, mut src) = (Vec::new(), Vec::new());
        let settings = FusionSettings {
            ring_px: 1,
            ..FusionSettings::default()
        };
        fuse(&sensor, &model, &glass, 18, &settings, &mut out, &mut src);
        // Against the network lifted by the frame's 0.1 m, the glass the sensor read right
        // keeps the sensor's depth; the see-through glass takes the network's own depth.
        assert_eq!(&out[12..15], &[0.6; 3]);
        assert_eq!(&out[4..7], &[0.5; 3]);
        assert_eq!(src.iter().filter(|&&s| s == 1).count(), 3);
        // Without it, the sensor's right reading of the second object is replaced too.
        let settings = FusionSettings {
            frame_offset: false,
            ..settings
        };
        fuse(&sensor, &model, &glass, 18, &settings, &mut out, &mut src);
        assert_eq!(&out[12..15], &[0.5; 3]);
        // Fewer measured pixels the class map trusts than `min_ring_pixels`: no frame offset.
        let settings = FusionSettings {
            frame_offset: true,
            min_ring_pixels: 13,
            ..settings
        };
        fuse(&sensor, &model, &glass, 18, &settings, &mut out, &mut src);
        assert_eq!(&out[12..15], &[0.5; 3]);
    }

    #[test]
    fn the_class_map_is_shrunk_before_use() {
        // An 11x11 table at 1 m read right by the sensor, a 7x7 "glass" patch in the class
        // map, the network 0.5 m nearer everywhere: shrunk by 2 px, only the inner 3x3 of
        // the patch takes the network's depth.
        let w = 11;
        let sensor = vec![1.0f32; w * w];
        let glass: Vec<bool> = (0..w * w)
            .map(|i| (2..9).contains(&(i % w)) && (2..9).contains(&(i / w)))
            .collect();
        let settings = FusionSettings {
            erode_px: 2,
            min_ring_pixels: usize::MAX,
            ..FusionSettings::default()
        };
        let (mut out, mut src) = (Vec::new(), Vec::new());
        let taken = fuse(
            &sensor,
            &[0.5; 121],
            &glass,
            w,
            &settings,
            &mut out,
            &mut src,
        );
        assert_eq!(taken, 9);
        for (i, &s) in src.iter().enumerate() {
            let inner = (4..7).contains(&(i % w)) && (4..7).contains(&(i / w));
            assert_eq!(s, u8::from(inner), "pixel {i}");
        }
    }

    #[test]
    fn the_class_margin_decides_how_sure_the_class_image_must_be() {
        let palette = [[0, 0, 0], [255, 0, 255], [0, 255, 0], [255, 255, 0]];
        // Channel planes of three pixels in [-1, 1]: pure green; a dark green a little nearer
        // black than green; black.
        let (r, g, b) = ([-1.0, -1.0, -1.0], [1.0, -0.2, -1.0], [-1.0, -1.0, -1.0]);
        let chw: Vec<f32> = [r, g, b].concat();
        // Distances of pixel 1 (-1, -0.2, -1): 0.8 to black, 1.2 to green.
        assert_eq!(
            untrusted_surfaces(&chw, &palette, 0.0),
            [true, false, false]
        );
        assert_eq!(
            untrusted_surfaces(&chw, &palette, -0.5),
            [true, true, false]
        );
        // Pure green is 2 from black: a margin of 2 or more never replaces the sensor.
        assert_eq!(
            untrusted_surfaces(&chw, &palette, 2.0),
            [false, false, false]
        );
        assert_eq!(
            untrusted_surfaces(&chw, &palette, 1.9),
            [true, false, false]
        );
    }
}
