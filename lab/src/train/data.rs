//! Training frames in memory and the random crops and flips drawn from them.
//!
//! Every frame is prepared once, the way the daemon prepares a request: raw depth outside the
//! model's range is missing, holes get the nearest valid depth
//! ([`didsee_backends::model::model_input_depth`]), and depth is normalised into [-1, 1] by the
//! model's range. Batches are drawn from a seeded generator, so a run (and its resume) sees
//! the same crops.

use candle_core::{Device, Tensor};
use didsee_model::train::unet::DepthBatch;
use didsee_proto::DepthRange;
use indicatif::ProgressBar;

use crate::data::{Dataset, Sample};
use crate::synth::rng::Rng;
use crate::LabError;
use didsee_backends::model::{measured_pixels, model_input_depth};
use didsee_model::config::DepthInput;

/// One prepared frame (all maps `width * height`, row-major).
struct Frame {
    rgb: Vec<u8>,
    /// Hole-filled sensor depth, normalised to [-1, 1].
    depth_in: Vec<f32>,
    /// Whether the sensor measured each pixel (the fill left it as it was).
    measured: Vec<bool>,
    /// Ground truth normalised to [-1, 1]; NaN where invalid or outside the range.
    depth_gt: Vec<f32>,
    class: Vec<u8>,
    /// Indices of the non-Lambertian (transparent, specular: class id >= 2) pixels.
    non_lambertian: Vec<u32>,
}

/// The first class id that is non-Lambertian (transparent, then specular) in the palettes
/// this project trains with: background 0, diffuse 1.
const FIRST_NON_LAMBERTIAN_CLASS: u8 = 2;

pub struct TrainingSet {
    frames: Vec<Frame>,
    pub width: usize,
    pub height: usize,
    palette: Vec<[f32; 3]>,
    /// Loss weight of object pixels (class id >= 1) relative to background, in both the depth
    /// and the semantic term. The paper weighs every pixel alike (1.0); objects are a few
    /// percent of a tabletop frame, and with equal weights a small model learns the table and
    /// paints every object as background.
    pub object_weight: f32,
    /// The semantic term's own weight of object pixels, when it differs from
    /// `object_weight`: the class map has a few percent of object pixels per class, and a
    /// weight that balances the depth term still lets it settle on background everywhere.
    pub semantic_object_weight: Option<f32>,
    /// Probability that a crop is placed so it holds a transparent or specular pixel (drawn
    /// uniformly from the frame's; frames without any fall back to a uniform crop). 0 is the
    /// paper's uniform random crop; with small crops most would otherwise hold no such object.
    pub object_crops: f32,
    /// What the third channel of the sensor-depth image holds (the model's `depth_input`).
    pub depth_input: DepthInput,
}

/// A crop size for the UNet: multiples of 64 px (candle's nearest-upsampling backward needs
/// whole factors all the way down) that fit the frames.
pub fn check_crop(crop: (usize, usize), frame: (usize, usize)) -> Result<(), String> {
    let (cw, ch) = crop;
    if cw == 0 || ch == 0 || cw % 64 != 0 || ch % 64 != 0 {
        return Err(format!(
            "--crop {cw}x{ch}: width and height must be positive multiples of 64"
        ));
    }
    if cw > frame.0 || ch > frame.1 {
        return Err(format!(
            "--crop {cw}x{ch}: larger than the {}x{} frames",
            frame.0, frame.1
        ));
    }
    Ok(())
}

/// The class map of a training frame, checked: it has one, its ids fit the palette's
/// `classes`, and the frame has the size of the first (`size`, which the first sets).
pub(super) fn training_classes(
    s: &Sample,
    size: &mut Option<(usize, usize)>,
    classes: usize,
) -> Result<Vec<u8>, LabError> {
    match *size {
        None => *size = Some((s.width, s.height)),
        Some((w, h)) if (s.width, s.height) != (w, h) => {
            return Err(LabError::Options(format!(
                "frame {}: {}x{}, but the first frame is {w}x{h}; training needs one size",
                s.id, s.width, s.height
            )));
        }
        Some(_) => {}
    }
    let class = s
        .class_map
        .clone()
        .ok_or_else(|| LabError::Options(format!("frame {}: no class map to learn from", s.id)))?;
    if let Some(&bad) = class.iter().find(|&&c| usize::from(c) >= classes) {
        return Err(LabError::Options(format!(
            "frame {}: class id {bad}, but the model's palette has {classes} colours",
            s.id
        )));
    }
    Ok(class)
}

fn normalise(d: f32, range: DepthRange) -> f32 {
    2.0 * (d.clamp(range.min_m, range.max_m) - range.min_m) / (range.max_m - range.min_m) - 1.0
}

impl TrainingSet {
    /// Reads up to `limit` frames of `data` (all when `None`); every frame must have a class
    /// map and one size.
    pub fn load(
        data: &dyn Dataset,
        range: DepthRange,
        palette: &[[u8; 3]],
        limit: Option<usize>,
        progress: &ProgressBar,
    ) -> Result<Self, LabError> {
        let n = limit.map_or(data.len(), |l| l.min(data.len()));
        if n == 0 {
            return Err(LabError::Options(
                "the training dataset has no frames".into(),
            ));
        }
        progress.set_length(n as u64);
        let mut frames = Vec::with_capacity(n);
        let mut size = None;
        for i in 0..n {
            let s = data.load(i)?;
            let class = training_classes(&s, &mut size, palette.len())?;
            let raw: Vec<f32> = s
                .raw_depth_m
                .iter()
                .map(|&d| {
                    if d >= range.min_m && d <= range.max_m {
                        d
                    } else {
                        f32::NAN
                    }
                })
                .collect();
            let filled = model_input_depth(&raw, s.width, s.height, range);
            let non_lambertian = class
                .iter()
                .enumerate()
                .filter(|(_, &c)| c >= FIRST_NON_LAMBERTIAN_CLASS)
                .map(|(i, _)| i as u32)
                .collect();
            frames.push(Frame {
                non_lambertian,
                rgb: s.rgb,
                depth_in: filled.iter().map(|&d| normalise(d, range)).collect(),
                measured: measured_pixels(&raw, range),
                depth_gt: s
                    .gt_depth_m
                    .iter()
                    .map(|&d| {
                        if d >= range.min_m && d <= range.max_m {
                            normalise(d, range)
                        } else {
                            f32::NAN
                        }
                    })
                    .collect(),
                class,
            });
            progress.inc(1);
        }
        let (width, height) = size.unwrap_or_default();
        Ok(Self {
            frames,
            width,
            height,
            palette: palette
                .iter()
                .map(|c| c.map(|v| v as f32 / 255.0 * 2.0 - 1.0))
                .collect(),
            object_weight: 1.0,
            semantic_object_weight: None,
            object_crops: 0.0,
            depth_input: DepthInput::Replicated,
        })
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// `n` random crops of size `crop` (w, h), each flipped left-right with probability 1/2.
    pub fn batch(
        &self,
        rng: &mut Rng,
        n: usize,
        crop: (usize, usize),
        device: &Device,
    ) -> candle_core::Result<DepthBatch> {
        Ok(self.draw(rng, n, crop, device)?.0)
    }

    /// [`Self::batch`], and which pixels of the crops are non-Lambertian, `[n, 1, h, w]` (1 or 0).
    fn draw(
        &self,
        rng: &mut Rng,
        n: usize,
        crop: (usize, usize),
        device: &Device,
    ) -> candle_core::Result<(DepthBatch, Tensor)> {
        let (cw, ch) = crop;
        let px = cw * ch;
        let mut rgb = vec![0f32; n * 3 * px];
        let mut depth_in = vec![0f32; n * 3 * px];
        let mut depth_gt = vec![0f32; n * px];
        let mut valid = vec![0f32; n * px];
        let mut sem = vec![0f32; n * 3 * px];
        let mut sem_weight = vec![1f32; n * px];
        let mut non_lambertian = vec![0f32; n * px];
        let mut object_mask = vec![0f32; n * px];
        for b in 0..n {
            let f = &self.frames[rng.int(0, self.frames.len() as u32 - 1) as usize];
            let (x0, y0) = self.crop_origin(rng, f, crop);
            let flip = rng.chance(0.5);
            for y in 0..ch {
                for x in 0..cw {
                    let sx = if flip { x0 + cw - 1 - x } else { x0 + x };
                    let src = (y0 + y) * self.width + sx;
                    let dst = y * cw + x;
                    let class = f.class[src];
                    let colour = self.palette[class as usize];
                    let weight = if class >= 1 { self.object_weight } else { 1.0 };
                    sem_weight[b * px + dst] = match self.semantic_object_weight {
                        Some(w) if class >= 1 => w,
                        _ => weight,
                    };
                    if class >= FIRST_NON_LAMBERTIAN_CLASS {
                        non_lambertian[b * px + dst] = 1.0;
                    }
                    let d = f.depth_in[src];
                    let depth_channels = [d, d, self.depth_input.third_channel(f.measured[src], d)];
                    for c in 0..3 {
                        rgb[(b * 3 + c) * px + dst] = f.rgb[3 * src + c] as f32 / 255.0 * 2.0 - 1.0;
                        depth_in[(b * 3 + c) * px + dst] = depth_channels[c];
                        sem[(b * 3 + c) * px + dst] = colour[c];
                    }
                    let g = f.depth_gt[src];
                    if g.is_finite() {
                        depth_gt[b * px + dst] = g;
                        valid[b * px + dst] = weight;
                        object_mask[b * px + dst] = non_lambertian[b * px + dst];
                    }
                }
            }
        }
        let batch = DepthBatch {
            rgb: Tensor::from_vec(rgb, (n, 3, ch, cw), device)?,
            depth_in: Tensor::from_vec(depth_in, (n, 3, ch, cw), device)?,
            depth_gt: Tensor::from_vec(depth_gt, (n, 1, ch, cw), device)?,
            depth_valid: Tensor::from_vec(valid, (n, 1, ch, cw), device)?,
            semantic_gt: Tensor::from_vec(sem, (n, 3, ch, cw), device)?,
            semantic_valid: Tensor::from_vec(sem_weight, (n, 1, ch, cw), device)?,
            object_mask: Tensor::from_vec(object_mask, (n, 1, ch, cw), device)?,
        };
        let mask = Tensor::from_vec(non_lambertian, (n, 1, ch, cw), device)?;
        Ok((batch, mask))
    }

    /// The top-left corner of a `crop` inside the frame: uniform, or with probability
    /// `object_crops` uniform among the corners whose crop holds one random non-Lambertian
    /// pixel of `f`.
    fn crop_origin(&self, rng: &mut Rng, f: &Frame, (cw, ch): (usize, usize)) -> (usize, usize) {
        let (free_x, free_y) = (self.width - cw, self.height - ch);
        if self.object_crops > 0.0 && !f.non_lambertian.is_empty() && rng.chance(self.object_crops)
        {
            let i = rng.int(0, f.non_lambertian.len() as u32 - 1) as usize;
            let p = f.non_lambertian[i] as usize;
            let (px, py) = (p % self.width, p / self.width);
            // Corners x0 with x0 <= px < x0 + cw that keep the crop inside the frame.
            let span = |pos: usize, size: usize, free: usize| {
                let lo = (pos + 1).saturating_sub(size);
                let hi = pos.min(free);
                (lo, hi)
            };
            let ((xl, xh), (yl, yh)) = (span(px, cw, free_x), span(py, ch, free_y));
            return (
                rng.int(xl as u32, xh as u32) as usize,
                rng.int(yl as u32, yh as u32) as usize,
            );
        }
        (
            rng.int(0, free_x as u32) as usize,
            rng.int(0, free_y as u32) as usize,
        )
    }

    /// The autoencoder's diet: for `n` crops, their RGB, ground-truth depth (holes taken from
    /// the filled input), filled input depth and palette image, `[4n, 3, h, w]`, and which
    /// pixels of each crop are transparent or specular, `[n, 1, h, w]` (1 or 0).
    pub fn vae_images(
        &self,
        rng: &mut Rng,
        n: usize,
        crop: (usize, usize),
        device: &Device,
    ) -> candle_core::Result<(Tensor, Tensor)> {
        let (b, non_lambertian) = self.draw(rng, n, crop, device)?;
        // depth_valid is a loss weight; the autoencoder only needs where the GT exists.
        let valid = b.depth_valid.gt(0f64)?.to_dtype(candle_core::DType::F32)?;
        let holes = (1.0 - &valid)?;
        let gt = ((&b.depth_gt * &valid)? + (b.depth_in.narrow(1, 0, 1)? * holes)?)?
            .repeat((1, 3, 1, 1))?;
        Ok((
            Tensor::cat(&[&b.rgb, &gt, &b.depth_in, &b.semantic_gt], 0)?,
            non_lambertian,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::{generate, SynthConfig};

    fn tiny_set() -> (tempfile::TempDir, TrainingSet) {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SynthConfig {
            seed: 3,
            count: 2,
            width: 128,
            height: 64,
        };
        generate(&cfg, dir.path(), 1, &|_| ()).unwrap();
        let data = crate::data::open("synthetic", dir.path(), &Default::default()).unwrap();
        let range = DepthRange {
            min_m: 0.3,
            max_m: 1.5,
        };
        let palette = [[0, 0, 0], [255, 0, 255], [0, 255, 0], [255, 255, 0]];
        let set = TrainingSet::load(data.as_ref(), range, &palette, None, &ProgressBar::hidden());
        (dir, set.unwrap())
    }

    fn values(t: &Tensor) -> Vec<f32> {
        t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
    }

    #[test]
    fn object_weight_scales_object_pixels_only() {
        let (_dir, mut set) = tiny_set();
        let draw = |set: &TrainingSet| {
            let mut rng = Rng::new(7);
            set.batch(&mut rng, 2, (64, 64), &Device::Cpu).unwrap()
        };
        let plain = draw(&set);
        set.object_weight = 5.0;
        let weighted = draw(&set);
        let (pv, wv) = (values(&plain.depth_valid), values(&weighted.depth_valid));
        let (ps, ws) = (
            values(&plain.semantic_valid),
            values(&weighted.semantic_valid),
        );
        // The same crops: the palette image tells which pixels are objects (non-black).
        let sem = values(&plain.semantic_gt);
        let px = pv.len() / 2;
        let mut objects = 0;
        for i in 0..pv.len() {
            let (b, p) = (i / px, i % px);
            let object = (0..3).any(|c| sem[(b * 3 + c) * px + p] > -1.0);
            assert!(pv[i] == 0.0 || pv[i] == 1.0, "the paper's weights are 0/1");
            assert_eq!(ps[i], 1.0);
            let expect = if object { 5.0 } else { 1.0 };
            assert_eq!(ws[i], expect, "semantic weight at {i}");
            assert_eq!(wv[i], pv[i] * expect, "depth weight at {i}");
            objects += usize::from(object && pv[i] > 0.0);
        }
        assert!(
            objects > 0,
            "the crops hold object pixels with ground truth"
        );
        // The semantic term's own object weight leaves the depth term's weights alone.
        set.semantic_object_weight = Some(20.0);
        let own = draw(&set);
        assert_eq!(values(&own.depth_valid), wv);
        let expect: Vec<f32> = ws
            .iter()
            .map(|&w| if w > 1.0 { 20.0 } else { 1.0 })
            .collect();
        assert_eq!(values(&own.semantic_valid), expect);
        set.semantic_object_weight = None;
        // The autoencoder's images do not depend on the loss weights.
        let vae = |set: &TrainingSet| {
            let (images, non_lambertian) = set
                .vae_images(&mut Rng::new(7), 2, (64, 64), &Device::Cpu)
                .unwrap();
            (values(&images), values(&non_lambertian))
        };
        let heavy = vae(&set);
        set.object_weight = 1.0;
        assert_eq!(heavy, vae(&set));
        // The mask marks the transparent and specular pixels of the same crops.
        let want: Vec<f32> = (0..pv.len())
            .map(|i| {
                let (b, p) = (i / px, i % px);
                f32::from(u8::from(sem[(b * 3 + 1) * px + p] > 0.0))
            })
            .collect();
        assert_eq!(heavy.1, want);
        assert!(want.iter().any(|&m| m > 0.0));
        // The object RMSE term's mask: those pixels, where the ground truth is valid.
        let object_mask = values(&plain.object_mask);
        for i in 0..pv.len() {
            let expect = if pv[i] > 0.0 { want[i] } else { 0.0 };
            assert_eq!(object_mask[i], expect, "object mask at {i}");
        }
        assert!(object_mask.iter().any(|&m| m > 0.0));
    }

    #[test]
    fn the_validity_channel_marks_the_filled_holes_of_the_same_crops() {
        let (_dir, mut set) = tiny_set();
        let draw = |set: &TrainingSet| {
            let b = set
                .batch(&mut Rng::new(5), 2, (64, 64), &Device::Cpu)
                .unwrap();
            values(&b.depth_in)
        };
        let replicated = draw(&set);
        set.depth_input = DepthInput::ValidityChannel;
        let marked = draw(&set);
        let px = 64 * 64;
        let (mut holes, mut measured) = (0, 0);
        for b in 0..2 {
            let channel = |v: &[f32], c: usize| v[(b * 3 + c) * px..(b * 3 + c + 1) * px].to_vec();
            assert_eq!(channel(&marked, 0), channel(&replicated, 0));
            assert_eq!(channel(&marked, 1), channel(&replicated, 0));
            assert_eq!(channel(&replicated, 2), channel(&replicated, 0));
            for v in channel(&marked, 2) {
                assert!(v == 1.0 || v == -1.0, "validity {v}");
                holes += usize::from(v < 0.0);
                measured += usize::from(v > 0.0);
            }
        }
        assert!(
            holes > 0 && measured > 0,
            "{holes} holes, {measured} measured"
        );
    }

    /// Transparent and specular pixels (palette green, yellow) in each crop of a batch.
    fn non_lambertian_per_crop(set: &TrainingSet, seed: u64) -> Vec<usize> {
        let mut rng = Rng::new(seed);
        let b = set.batch(&mut rng, 16, (64, 64), &Device::Cpu).unwrap();
        let sem = values(&b.semantic_gt);
        let px = 64 * 64;
        (0..16)
            .map(|i| {
                (0..px)
                    // Green channel on: transparent (0,255,0) or specular (255,255,0).
                    .filter(|&p| sem[(i * 3 + 1) * px + p] > 0.0)
                    .count()
            })
            .collect()
    }

    /// Every corner drawn for a frame with one non-Lambertian pixel keeps the crop inside
    /// the frame and that pixel inside the crop, and the draws reach both ends of the range.
    #[test]
    fn object_crop_corners_hold_the_pixel_and_stay_inside() {
        let (_dir, mut set) = tiny_set();
        set.object_crops = 1.0;
        let (w, h) = (set.width, set.height);
        let crop = (64, 32);
        for (px, py) in [(0, 0), (w - 1, 0), (w - 1, h - 1), (70, 20), (10, h - 1)] {
            let frame = Frame {
                rgb: Vec::new(),
                depth_in: Vec::new(),
                measured: Vec::new(),
                depth_gt: Vec::new(),
                class: Vec::new(),
                non_lambertian: vec![(py * w + px) as u32],
            };
            let (mut xs, mut ys) = (Vec::new(), Vec::new());
            let mut rng = Rng::new(px as u64 * 1000 + py as u64);
            for _ in 0..400 {
                let (x0, y0) = set.crop_origin(&mut rng, &frame, crop);
                assert!(
                    x0 + crop.0 <= w && y0 + crop.1 <= h,
                    "({x0}, {y0}) leaves the frame"
                );
                assert!((x0..x0 + crop.0).contains(&px), "x0 {x0} misses x {px}");
                assert!((y0..y0 + crop.1).contains(&py), "y0 {y0} misses y {py}");
                xs.push(x0);
                ys.push(y0);
            }
            let ends = |v: &[usize], pos: usize, size: usize, free: usize| {
                let (lo, hi) = ((pos + 1).saturating_sub(size), pos.min(free));
                v.contains(&lo) && v.contains(&hi)
            };
            assert!(ends(&xs, px, crop.0, w - crop.0), "x span ends at {px}");
            assert!(ends(&ys, py, crop.1, h - crop.1), "y span ends at {py}");
        }
    }

    #[test]
    fn object_crops_always_hold_a_non_lambertian_pixel() {
        let (_dir, mut set) = tiny_set();
        assert!(
            set.frames.iter().all(|f| !f.non_lambertian.is_empty()),
            "the tiny set has transparent or specular objects in every frame"
        );
        set.object_crops = 1.0;
        for seed in 0..4 {
            let counts = non_lambertian_per_crop(&set, seed);
            assert!(counts.iter().all(|&c| c > 0), "seed {seed}: {counts:?}");
        }
        // Uniform crops of the same frames miss them at times: the option is what places them.
        set.object_crops = 0.0;
        let misses: usize = (0..4)
            .map(|seed| {
                non_lambertian_per_crop(&set, seed)
                    .iter()
                    .filter(|&&c| c == 0)
                    .count()
            })
            .sum();
        assert!(
            misses > 0,
            "uniform 64x64 crops of 128x64 frames all held an object"
        );
    }
}
