//! The depth-completion metrics TransCG and SwinDRNet agree on, computed per image over a mask
//! and then averaged over images, plus IoU / pixel accuracy for class maps.

use didsee_proto::DepthRange;
use serde::Serialize;

/// The delta thresholds, in the order of [`DepthMetrics::delta_pct`].
pub const DELTAS: [f64; 3] = [1.05, 1.10, 1.25];

/// One image's (or the mean over images') metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DepthMetrics {
    pub rmse_m: f64,
    /// Mean of |p - g| / g (unitless).
    pub rel: f64,
    pub mae_m: f64,
    /// Percent of pixels with max(p/g, g/p) strictly below 1.05, 1.10, 1.25.
    pub delta_pct: [f64; 3],
}

impl DepthMetrics {
    /// What TransCG records for an image whose mask is empty: no error, every pixel "right".
    pub const PERFECT: Self = Self {
        rmse_m: 0.0,
        rel: 0.0,
        mae_m: 0.0,
        delta_pct: [100.0; 3],
    };
}

/// Metrics of `pred_m` against `gt_m` over the pixels where `mask` is set; `None` for an empty
/// mask. `mask` must only select pixels with valid (finite, positive) GT.
///
/// A missing prediction (NaN, as in the raw depth's holes) counts as 0 m, the value a sensor
/// reports there: full error, and outside every delta threshold. Skipping it instead would
/// reward a method for leaving the hard pixels empty.
pub fn image_metrics(pred_m: &[f32], gt_m: &[f32], mask: &[bool]) -> Option<DepthMetrics> {
    let mut n = 0u64;
    let (mut se, mut rel, mut ae) = (0.0f64, 0.0f64, 0.0f64);
    let mut hits = [0u64; 3];
    for ((&p, &g), &m) in pred_m.iter().zip(gt_m).zip(mask) {
        if !m {
            continue;
        }
        let g = f64::from(g);
        let p = if p.is_finite() {
            f64::from(p).max(0.0)
        } else {
            0.0
        };
        let err = (p - g).abs();
        n += 1;
        se += err * err;
        ae += err;
        rel += err / g;
        // p = 0 gives g / p = inf: never a hit.
        let ratio = if p > 0.0 {
            (p / g).max(g / p)
        } else {
            f64::INFINITY
        };
        for (h, t) in hits.iter_mut().zip(DELTAS) {
            *h += u64::from(ratio < t);
        }
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    Some(DepthMetrics {
        rmse_m: (se / nf).sqrt(),
        rel: rel / nf,
        mae_m: ae / nf,
        delta_pct: hits.map(|h| 100.0 * h as f64 / nf),
    })
}

/// Which pixels count: all with valid GT (inside the GT range, when one is set), and those of
/// them inside the object mask.
pub fn masks(
    gt_m: &[f32],
    object_mask: &[bool],
    gt_range: Option<DepthRange>,
) -> (Vec<bool>, Vec<bool>) {
    let all: Vec<bool> = gt_m
        .iter()
        .map(|&g| g.is_finite() && g > 0.0 && gt_range.is_none_or(|r| r.contains(g)))
        .collect();
    let object = all.iter().zip(object_mask).map(|(&a, &o)| a && o).collect();
    (all, object)
}

/// Width of the band along the image's edges that [`border_masks`] sets apart, pixels.
pub const BORDER_BAND_PX: usize = 8;

/// `all` split into the pixels within `band` pixels of the image's edges and the rest: a
/// model whose convolutions see the frame's edge as a cliff errs in the band.
pub fn border_masks(
    all: &[bool],
    width: usize,
    height: usize,
    band: usize,
) -> (Vec<bool>, Vec<bool>) {
    let near_edge = |i: usize| {
        let (x, y) = (i % width, i / width);
        x < band || y < band || x + band >= width || y + band >= height
    };
    let border = all
        .iter()
        .enumerate()
        .map(|(i, &a)| a && near_edge(i))
        .collect();
    let interior = all
        .iter()
        .enumerate()
        .map(|(i, &a)| a && !near_edge(i))
        .collect();
    (border, interior)
}

/// What an image with an empty mask contributes to the mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EmptyMask {
    /// Left out of the mean and counted (the honest default).
    Skip,
    /// Counted as [`DepthMetrics::PERFECT`], as TransCG's evaluation does.
    Perfect,
}

/// Mean of per-image metrics, with the count of images and of those skipped for an empty mask.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct MeanMetrics {
    #[serde(skip)]
    sum: [f64; 6],
    pub images: usize,
    pub skipped_empty: usize,
    /// Images whose empty mask was counted as perfect ([`EmptyMask::Perfect`]).
    pub counted_empty: usize,
}

impl MeanMetrics {
    pub fn add(&mut self, m: Option<DepthMetrics>, policy: EmptyMask) {
        let m = match (m, policy) {
            (Some(m), _) => m,
            (None, EmptyMask::Skip) => {
                self.skipped_empty += 1;
                return;
            }
            (None, EmptyMask::Perfect) => {
                self.counted_empty += 1;
                DepthMetrics::PERFECT
            }
        };
        let v = [
            m.rmse_m,
            m.rel,
            m.mae_m,
            m.delta_pct[0],
            m.delta_pct[1],
            m.delta_pct[2],
        ];
        for (s, x) in self.sum.iter_mut().zip(v) {
            *s += x;
        }
        self.images += 1;
    }

    /// The mean over the images counted, `None` when none was.
    pub fn mean(&self) -> Option<DepthMetrics> {
        if self.images == 0 {
            return None;
        }
        let n = self.images as f64;
        let s = self.sum.map(|x| x / n);
        Some(DepthMetrics {
            rmse_m: s[0],
            rel: s[1],
            mae_m: s[2],
            delta_pct: [s[3], s[4], s[5]],
        })
    }
}

/// Confusion counts of predicted against true classes, summed over every pixel of every image
/// (IoU over the dataset, the usual segmentation convention, not a mean of per-image IoUs).
#[derive(Debug, Clone, Serialize)]
pub struct ClassMetrics {
    pub num_classes: usize,
    /// `counts[truth * num_classes + predicted]`.
    pub counts: Vec<u64>,
    /// Pixels whose predicted or true class was >= `num_classes`.
    pub out_of_range: u64,
}

impl ClassMetrics {
    pub fn new(num_classes: usize) -> Self {
        Self {
            num_classes,
            counts: vec![0; num_classes * num_classes],
            out_of_range: 0,
        }
    }

    pub fn add(&mut self, predicted: &[u8], truth: &[u8]) {
        let n = self.num_classes;
        for (&p, &t) in predicted.iter().zip(truth) {
            let (p, t) = (usize::from(p), usize::from(t));
            if p < n && t < n {
                self.counts[t * n + p] += 1;
            } else {
                self.out_of_range += 1;
            }
        }
    }

    /// IoU per class, `None` for a class neither predicted nor present.
    pub fn iou(&self) -> Vec<Option<f64>> {
        let n = self.num_classes;
        (0..n)
            .map(|c| {
                let tp = self.counts[c * n + c];
                let truth: u64 = (0..n).map(|p| self.counts[c * n + p]).sum();
                let predicted: u64 = (0..n).map(|t| self.counts[t * n + c]).sum();
                let union = truth + predicted - tp;
                (union > 0).then(|| tp as f64 / union as f64)
            })
            .collect()
    }

    /// Percent of pixels classified correctly.
    pub fn pixel_accuracy_pct(&self) -> Option<f64> {
        let total: u64 = self.counts.iter().sum();
        let n = self.num_classes;
        let right: u64 = (0..n).map(|c| self.counts[c * n + c]).sum();
        (total > 0).then(|| 100.0 * right as f64 / total as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-9, "{a} != {b}");
    }

    #[test]
    fn hand_computed_image_metrics() {
        // gt 1.0, 2.0, 0.5, 1.0 (last one masked out), pred 1.04, 2.4, NaN (missing -> 0 m).
        let gt = [1.0, 2.0, 0.5, 1.0];
        let pred = [1.04, 2.4, f32::NAN, 9.0];
        let mask = [true, true, true, false];
        let m = image_metrics(&pred, &gt, &mask).unwrap();
        // errors 0.04, 0.4, 0.5 (f32 inputs: compare with f32-rounded values).
        let e = [(1.04f32 as f64 - 1.0), (2.4f32 as f64 - 2.0), 0.5];
        close(
            m.rmse_m,
            ((e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) / 3.0).sqrt(),
        );
        close(m.mae_m, (e[0] + e[1] + e[2]) / 3.0);
        close(m.rel, (e[0] / 1.0 + e[1] / 2.0 + e[2] / 0.5) / 3.0);
        // ratios 1.04 (< 1.05), 1.2 (< 1.25 only), inf.
        close(m.delta_pct[0], 100.0 / 3.0);
        close(m.delta_pct[1], 100.0 / 3.0);
        close(m.delta_pct[2], 200.0 / 3.0);
        // By hand: sqrt((0.0016 + 0.16 + 0.25) / 3), (0.04 + 0.2 + 1.0) / 3, 0.94 / 3.
        assert!((m.rmse_m - 0.370405).abs() < 1e-5);
        assert!((m.rel - 0.413333).abs() < 1e-5);
        assert!((m.mae_m - 0.313333).abs() < 1e-5);
    }

    #[test]
    fn delta_is_strict() {
        // 1.25 exactly is not < 1.25 (0.8 and 1.0 are exact enough in f64 from these f32s).
        let m = image_metrics(&[1.25], &[1.0], &[true]).unwrap();
        assert_eq!(m.delta_pct, [0.0, 0.0, 0.0]);
        let m = image_metrics(&[0.5], &[0.625], &[true]).unwrap();
        assert_eq!(m.delta_pct[2], 0.0, "g/p = 1.25 exactly");
    }

    #[test]
    fn empty_mask_is_skipped_or_perfect() {
        assert_eq!(image_metrics(&[1.0], &[1.0], &[false]), None);
        let good = image_metrics(&[1.1], &[1.0], &[true]);
        let mut skip = MeanMetrics::default();
        skip.add(good, EmptyMask::Skip);
        skip.add(None, EmptyMask::Skip);
        assert_eq!((skip.images, skip.skipped_empty), (1, 1));
        close(skip.mean().unwrap().mae_m, 1.1f32 as f64 - 1.0);
        let mut perfect = MeanMetrics::default();
        perfect.add(good, EmptyMask::Perfect);
        perfect.add(None, EmptyMask::Perfect);
        assert_eq!((perfect.images, perfect.counted_empty), (2, 1));
        let m = perfect.mean().unwrap();
        close(m.mae_m, (1.1f32 as f64 - 1.0) / 2.0);
        // 1.1 is not < 1.05, not < 1.10 (f32 1.1 is just above), < 1.25; empty image 100 each.
        close(m.delta_pct[0], 50.0);
        close(m.delta_pct[2], 100.0);
        assert_eq!(MeanMetrics::default().mean(), None);
    }

    #[test]
    fn masks_apply_validity_range_and_object() {
        let gt = [f32::NAN, 0.2, 1.0, 2.0, 0.9];
        let obj = [true, true, true, true, false];
        let r = DepthRange::new(0.3, 1.5).unwrap();
        let (all, object) = masks(&gt, &obj, Some(r));
        assert_eq!(all, vec![false, false, true, false, true]);
        assert_eq!(object, vec![false, false, true, false, false]);
        let (all, _) = masks(&gt, &obj, None);
        assert_eq!(all, vec![false, true, true, true, true]);
    }

    #[test]
    fn iou_and_pixel_accuracy() {
        let mut c = ClassMetrics::new(3);
        // truth 0 0 1 1 2, predicted 0 1 1 1 9 (9 out of range).
        c.add(&[0, 1, 1, 1, 9], &[0, 0, 1, 1, 2]);
        let iou = c.iou();
        close(iou[0].unwrap(), 1.0 / 2.0); // tp 1, truth 2, predicted 1
        close(iou[1].unwrap(), 2.0 / 3.0); // tp 2, truth 2, predicted 3
        assert_eq!(iou[2], None);
        assert_eq!(c.out_of_range, 1);
        close(c.pixel_accuracy_pct().unwrap(), 75.0);
    }
}
