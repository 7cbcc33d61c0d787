//! One evaluation frame, as every reader yields it, and the nearest-neighbour resize of the
//! TransCG protocol.

pub use didsee_proto::Intrinsics;

/// Class ids of the wire protocol's class map (docs/protocol.md), which a backend's class map
/// uses: DREDS / STD `meta.txt` materials give all four; TransCG's mask gives transparent vs
/// background only (its opaque objects count as background there).
pub const CLASS_NAMES: [&str; 4] = ["background", "diffuse", "transparent", "specular"];

/// One frame: everything row-major, `width * height` pixels (RGB three bytes each).
#[derive(Debug, Clone)]
pub struct Sample {
    /// Stable id within the dataset, e.g. `scene3/12/d435` (used in per_image.csv).
    pub id: String,
    pub width: usize,
    pub height: usize,
    /// 8-bit RGB.
    pub rgb: Vec<u8>,
    /// The sensor's depth in metres, NaN where it gave none.
    pub raw_depth_m: Vec<f32>,
    /// Ground-truth depth in metres, NaN where invalid.
    pub gt_depth_m: Vec<f32>,
    /// The dataset's non-Lambertian (transparent / specular) object region.
    pub object_mask: Vec<bool>,
    /// Per-pixel class id into [`CLASS_NAMES`], where the dataset has one.
    pub class_map: Option<Vec<u8>>,
    pub intrinsics: Intrinsics,
}

impl Sample {
    /// Nearest-neighbour resize of every map (OpenCV's `INTER_NEAREST` source pixel,
    /// `floor(dst * src / dst_size)`, so the TransCG numbers reproduce), intrinsics scaled.
    pub fn resized(&self, width: usize, height: usize) -> Sample {
        if (width, height) == (self.width, self.height) {
            return self.clone();
        }
        let src_index: Vec<usize> = (0..height)
            .flat_map(|y| {
                let sy = (y * self.height / height).min(self.height - 1);
                (0..width)
                    .map(move |x| sy * self.width + (x * self.width / width).min(self.width - 1))
            })
            .collect();
        let pick = |v: &[f32]| src_index.iter().map(|&i| v[i]).collect::<Vec<f32>>();
        Sample {
            id: self.id.clone(),
            width,
            height,
            rgb: src_index
                .iter()
                .flat_map(|&i| [self.rgb[3 * i], self.rgb[3 * i + 1], self.rgb[3 * i + 2]])
                .collect(),
            raw_depth_m: pick(&self.raw_depth_m),
            gt_depth_m: pick(&self.gt_depth_m),
            object_mask: src_index.iter().map(|&i| self.object_mask[i]).collect(),
            class_map: self
                .class_map
                .as_ref()
                .map(|c| src_index.iter().map(|&i| c[i]).collect()),
            intrinsics: self
                .intrinsics
                .scaled((self.width, self.height), (width, height)),
        }
    }
}

/// Depth in metres from a file's value: NaN unless finite and positive (covers 0 = no depth in
/// u16 PNGs and the simulator's -0.001 in EXR).
pub fn valid_or_nan(d_m: f32) -> f32 {
    if d_m.is_finite() && d_m > 0.0 {
        d_m
    } else {
        f32::NAN
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_resize_picks_opencv_source_pixels_and_scales_intrinsics() {
        // 4x2 -> 2x1: source columns 0 and 2 of row 0.
        let s = Sample {
            id: "a".into(),
            width: 4,
            height: 2,
            rgb: (0..24).collect(),
            raw_depth_m: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0],
            gt_depth_m: vec![1.0; 8],
            object_mask: vec![true, false, false, true, true, true, true, true],
            class_map: Some(vec![0, 1, 2, 0, 0, 0, 0, 0]),
            intrinsics: Intrinsics {
                fx: 100.0,
                fy: 50.0,
                cx: 2.0,
                cy: 1.0,
            },
        };
        let r = s.resized(2, 1);
        assert_eq!(r.raw_depth_m, vec![1.0, 3.0]);
        assert_eq!(r.rgb, vec![0, 1, 2, 6, 7, 8]);
        assert_eq!(r.object_mask, vec![true, false]);
        assert_eq!(r.class_map, Some(vec![0, 2]));
        assert_eq!(
            r.intrinsics,
            Intrinsics {
                fx: 50.0,
                fy: 25.0,
                cx: 1.0,
                cy: 0.5
            }
        );
    }
}
