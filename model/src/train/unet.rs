//! The paper's recipe for the UNet: t = T-1 for every sample, one step, x0 = -v (zero
//! terminal SNR), decoded through the frozen VAE, L1 on valid ground-truth depth plus a
//! weighted L1 on the semantic palette image. Only the UNet's weights are `Var`s.
//!
//! [`UNetTrainer::diffusion_losses`] is the ablation's baseline instead: standard
//! multi-step diffusion training (a random timestep, v-prediction, MSE in latent space).
//!
//! [`LossSpace::Latent`] measures the single-step losses against the frozen encoder's latents
//! of the ground truth instead of decoding: no decoder in the graph, so a step costs a
//! fraction of the paper's, for a first stage that teaches the class map with many steps.
//!
//! One optional term goes beyond the paper: the per-image RMSE of depth on transparent and
//! specular pixels ([`UNetTrainer::object_rmse_weight`], 0 by default). L1 pulls a prediction
//! to the median of what the model cannot tell apart (on a transparent object: the object or
//! the table behind it), which the RMSE the evaluation reports punishes.

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;

use crate::error::{ModelError, Result};
use crate::folder::ModelSource;
use crate::pipeline::{DidSee, LoadOptions};
use crate::train::{masked_l1, masked_rmse_per_image};

/// One training batch of `n` crops, all `[n, C, H, W]` with H, W multiples of 64.
#[derive(Debug, Clone)]
pub struct DepthBatch {
    /// RGB in [-1, 1], 3 channels.
    pub rgb: Tensor,
    /// The hole-filled sensor depth, normalised into [-1, 1] by the model's range, 3 channels.
    pub depth_in: Tensor,
    /// Ground-truth depth, normalised the same way, 1 channel.
    pub depth_gt: Tensor,
    /// Per-pixel loss weight, 0 where the ground truth is invalid (1 elsewhere in the paper's
    /// recipe); 1 channel.
    pub depth_valid: Tensor,
    /// Class map as palette colours in [-1, 1], 3 channels.
    pub semantic_gt: Tensor,
    /// Per-pixel loss weight of the semantic term (1 in the paper's recipe); 1 channel.
    pub semantic_valid: Tensor,
    /// 1 on transparent and specular pixels with valid ground truth, else 0; 1 channel.
    pub object_mask: Tensor,
}

/// Where the single-step losses are measured (`didsee train --loss-space`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LossSpace {
    /// The paper's: x0 decoded through the frozen VAE, L1 on the pixels.
    #[default]
    Pixel,
    /// L1 between x0 and the encoder's latents of the ground-truth depth and palette image,
    /// each latent cell weighted by the mean of its pixels' loss weights. The decoder's
    /// floor is not part of what is learnt, and the object RMSE term is not available.
    Latent,
}

impl LossSpace {
    pub const ALLOWED: &'static str = "pixel, latent";

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "pixel" => Some(Self::Pixel),
            "latent" => Some(Self::Latent),
            _ => None,
        }
    }
}

/// Losses of one batch: `total` carries the graph, the parts are for the log.
pub struct StepLosses {
    pub total: Tensor,
    pub depth: f32,
    pub semantic: f32,
    /// The per-image object RMSE in normalised depth units (in the total only with a weight).
    pub object_rmse: f32,
}

pub struct UNetTrainer {
    /// The model whose UNet weights are the Vars of `varmap`.
    pub model: DidSee,
    pub varmap: VarMap,
    /// Weight of the semantic L1 term (the paper: 0.1).
    pub semantic_weight: f64,
    /// Weight of the per-image object RMSE term (the paper: 0, no such term).
    pub object_rmse_weight: f64,
    /// Pixel space (the paper) or latent space.
    pub loss_space: LossSpace,
}

impl UNetTrainer {
    pub fn load(src: ModelSource<'_>, device: &Device) -> Result<Self> {
        Self::load_with(src, device, &LoadOptions::default())
    }

    /// With the ablation's overrides: the schedule (`zero_snr`) and `depth_only`.
    pub fn load_with(src: ModelSource<'_>, device: &Device, options: &LoadOptions) -> Result<Self> {
        let varmap = VarMap::new();
        let model = DidSee::load_from(src, device, options, Some(&varmap))?;
        Ok(Self {
            model,
            varmap,
            semantic_weight: 0.1,
            object_rmse_weight: 0.0,
            loss_space: LossSpace::Pixel,
        })
    }

    pub fn losses(&self, batch: &DepthBatch) -> Result<StepLosses> {
        if self.loss_space == LossSpace::Latent {
            return self.latent_losses(batch);
        }
        let n = batch.rgb.dim(0)?;
        // The VAE encoder is frozen and its inputs are data: no graph to record.
        // Crops are padded as inference pads frames, so a context border is trained with.
        let (images, placement) = self
            .model
            .pad_frames(&Tensor::cat(&[&batch.rgb, &batch.depth_in], 0)?)?;
        let latents = self.model.encode(&images)?.detach();
        let (z_rgb, z_depth) = (latents.narrow(0, 0, n)?, latents.narrow(0, n, n)?);
        let x0 = self.model.denoise(&z_rgb, &z_depth)?;
        let decoded = placement.crop(&self.model.decode(&x0)?)?;
        let depth_pred = decoded.narrow(0, 0, n)?.mean_keepdim(1)?;
        let mut total = masked_l1(&depth_pred, &batch.depth_gt, &batch.depth_valid)?;
        let depth = total.to_scalar::<f32>()?;
        // Computed for the log at any weight: the training's view of the metric.
        let term = masked_rmse_per_image(&depth_pred, &batch.depth_gt, &batch.object_mask)?;
        let object_rmse = term.to_scalar::<f32>()?;
        if self.object_rmse_weight > 0.0 {
            total = (total + (term * self.object_rmse_weight)?)?;
        }
        let mut semantic = 0.0;
        if self.model.tasks() >= 2 {
            let term = masked_l1(
                &decoded.narrow(0, n, n)?,
                &batch.semantic_gt,
                &batch.semantic_valid,
            )?;
            (total, semantic) = self.with_semantic(total, term)?;
        }
        Ok(StepLosses {
            total,
            depth,
            semantic,
            object_rmse,
        })
    }

    /// `total` plus the weighted semantic term, and the term's value for the log.
    fn with_semantic(&self, total: Tensor, term: Tensor) -> Result<(Tensor, f32)> {
        let value = term.to_scalar::<f32>()?;
        Ok(((total + (term * self.semantic_weight)?)?, value))
    }

    /// [`LossSpace::Latent`]: `depth` and `semantic` are latent L1s, `object_rmse` is 0.
    fn latent_losses(&self, batch: &DepthBatch) -> Result<StepLosses> {
        let n = batch.rgb.dim(0)?;
        // The latent needs some depth where the ground truth is invalid; its weight there is 0.
        let valid = batch.depth_valid.gt(0.0)?.to_dtype(DType::F32)?;
        let filled = batch.depth_in.narrow(1, 0, 1)?;
        let gt = ((&batch.depth_gt * &valid)? + (filled * (1.0 - &valid)?)?)?;
        let images = Tensor::cat(
            &[
                &batch.rgb,
                &batch.depth_in,
                &gt.repeat((1, 3, 1, 1))?,
                &batch.semantic_gt,
            ],
            0,
        )?;
        let (images, _) = self.model.pad_frames(&images)?;
        let latents = self.model.encode(&images)?.detach();
        let part = |i: usize| latents.narrow(0, i * n, n);
        let x0 = self.model.denoise(&part(0)?, &part(1)?)?;
        // Each latent cell stands for a factor x factor block of the padded frame.
        let factor = self.model.vae.config.downsampling_factor();
        let (weights, _) = self.model.pad_frames(&Tensor::cat(
            &[&batch.depth_valid, &batch.semantic_valid],
            0,
        )?)?;
        let weights = weights.avg_pool2d(factor)?;
        let total = masked_l1(&x0.narrow(0, 0, n)?, &part(2)?, &weights.narrow(0, 0, n)?)?;
        let depth = total.to_scalar::<f32>()?;
        let mut total = total;
        let mut semantic = 0.0;
        if self.model.tasks() >= 2 {
            let term = masked_l1(&x0.narrow(0, n, n)?, &part(3)?, &weights.narrow(0, n, n)?)?;
            (total, semantic) = self.with_semantic(total, term)?;
        }
        Ok(StepLosses {
            total,
            depth,
            semantic,
            object_rmse: 0.0,
        })
    }

    /// The baseline objective of the ablation (standard diffusion training, Marigold-style):
    /// the ground-truth depth latent noised to `timesteps[i]` with `noise` (the latents'
    /// shape, asked of `noise_for`), the rgb and sensor-depth latents as conditions, and the
    /// mean squared error of the predicted v in latent space. Depth task only: a model with
    /// the semantic enhancer is refused (load it with `depth_only`).
    pub fn diffusion_losses(
        &self,
        batch: &DepthBatch,
        timesteps: &[usize],
        noise_for: &mut dyn FnMut(&[usize]) -> Result<Tensor>,
    ) -> Result<StepLosses> {
        let n = batch.rgb.dim(0)?;
        if self.model.tasks() != 1 {
            return Err(ModelError::Invalid(
                "--objective diffusion trains the depth task only: add --no-semantic".into(),
            ));
        }
        if timesteps.len() != n {
            return Err(ModelError::Invalid(format!(
                "{} timesteps for a batch of {n}",
                timesteps.len()
            )));
        }
        let max_t = self.model.schedule.num_train_timesteps();
        if let Some(&t) = timesteps.iter().find(|&&t| t >= max_t) {
            return Err(ModelError::Invalid(format!(
                "timestep {t} is not in 0..{max_t}"
            )));
        }
        // Where the ground truth is invalid, the target is the hole-filled sensor depth (the
        // latent needs some value there; the depth L1 of the other objective ignores it).
        let valid = batch.depth_valid.gt(0.0)?.to_dtype(DType::F32)?;
        let filled = batch.depth_in.narrow(1, 0, 1)?;
        let target = ((&batch.depth_gt * &valid)? + (filled * (1.0 - &valid)?)?)?;
        let images = Tensor::cat(
            &[&batch.rgb, &batch.depth_in, &target.repeat((1, 3, 1, 1))?],
            0,
        )?;
        let (images, _) = self.model.pad_frames(&images)?;
        let latents = self.model.encode(&images)?.detach();
        let (z_rgb, z_depth, z_gt) = (
            latents.narrow(0, 0, n)?,
            latents.narrow(0, n, n)?,
            latents.narrow(0, 2 * n, n)?,
        );
        let eps = noise_for(z_gt.dims())?;
        let coef: Vec<(f32, f32)> = timesteps
            .iter()
            .map(|&t| {
                let (a, b) = self.model.schedule.coefficients(t);
                (a as f32, b as f32)
            })
            .collect();
        let dev = z_gt.device();
        let a = Tensor::from_vec(coef.iter().map(|c| c.0).collect(), (n, 1, 1, 1), dev)?;
        let b = Tensor::from_vec(coef.iter().map(|c| c.1).collect(), (n, 1, 1, 1), dev)?;
        let z_t = (z_gt.broadcast_mul(&a)? + eps.broadcast_mul(&b)?)?;
        let v_target = (eps.broadcast_mul(&a)? - z_gt.broadcast_mul(&b)?)?;
        let input = Tensor::cat(&[&z_rgb, &z_depth, &z_t], 1)?;
        let tt = Tensor::from_vec(timesteps.iter().map(|&t| t as f32).collect(), n, dev)?;
        let v = self
            .model
            .unet
            .forward(&input, &tt, None, &self.model.context(n)?)?;
        let total = (v - v_target)?.sqr()?.mean_all()?;
        Ok(StepLosses {
            depth: total.to_scalar::<f32>()?,
            total,
            semantic: 0.0,
            object_rmse: 0.0,
        })
    }

    /// The UNet weights under diffusers' names, loadable as `unet/diffusion_pytorch_model.safetensors`.
    pub fn save_unet(&self, path: &Path) -> Result<()> {
        self.varmap.save(path)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::named_vars;
    use crate::train::optim::{AdamW, AdamWConfig};

    fn tiny() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/tiny-didsee")
    }

    fn batch(dev: &Device) -> DepthBatch {
        let (n, h, w) = (2, 16, 16);
        let ramp: Vec<f32> = (0..n * h * w)
            .map(|i| ((i % w) as f32 / w as f32) * 1.6 - 0.8)
            .collect();
        let gt = Tensor::from_vec(ramp, (n, 1, h, w), dev).unwrap();
        let rgb = Tensor::randn(0f32, 0.5, (n, 3, h, w), dev).unwrap();
        let mut valid = vec![1f32; n * h * w];
        valid[..w].iter_mut().for_each(|v| *v = 0.0);
        let sem = Tensor::randn(0f32, 0.5, (n, 3, h, w), dev)
            .unwrap()
            .clamp(-1f32, 1f32)
            .unwrap();
        DepthBatch {
            rgb,
            depth_in: (gt.repeat((1, 3, 1, 1)).unwrap() * 0.5).unwrap(),
            depth_gt: gt,
            depth_valid: Tensor::from_vec(valid, (n, 1, h, w), dev).unwrap(),
            semantic_gt: sem,
            semantic_valid: Tensor::ones((n, 1, h, w), DType::F32, dev).unwrap(),
            // An "object" in the first image's right half only: the second has none.
            object_mask: Tensor::from_vec(
                (0..n * h * w)
                    .map(|i| f32::from(i < h * w && i % w >= w / 2))
                    .collect(),
                (n, 1, h, w),
                dev,
            )
            .unwrap(),
        }
    }

    #[test]
    fn every_trainable_parameter_gets_a_nonzero_gradient() {
        let dev = Device::Cpu;
        let dir = tiny();
        let mut t = UNetTrainer::load(ModelSource::Dir(&dir), &dev).unwrap();
        t.object_rmse_weight = 0.5;
        let vars = named_vars(&t.varmap).unwrap();
        assert!(vars.len() > 50, "{} vars", vars.len());
        let grads = t.losses(&batch(&dev)).unwrap().total.backward().unwrap();
        let mut bad = Vec::new();
        for (name, v) in &vars {
            match grads.get(v.as_tensor()) {
                None => bad.push(format!("{name}: none")),
                Some(g) => {
                    let s: f32 = g.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
                    if s == 0.0 || !s.is_finite() {
                        bad.push(format!("{name}: {s}"));
                    }
                }
            }
        }
        assert!(
            bad.is_empty(),
            "{} of {} without gradient: {bad:?}",
            bad.len(),
            vars.len()
        );
    }

    #[test]
    fn object_rmse_term_adds_its_weighted_value_to_the_total() {
        let dev = Device::Cpu;
        let dir = tiny();
        let mut t = UNetTrainer::load(ModelSource::Dir(&dir), &dev).unwrap();
        let b = batch(&dev);
        let plain = t.losses(&b).unwrap();
        assert!(plain.object_rmse > 0.0);
        t.object_rmse_weight = 2.0;
        let with = t.losses(&b).unwrap();
        assert_eq!(
            (with.depth, with.semantic, with.object_rmse),
            (plain.depth, plain.semantic, plain.object_rmse)
        );
        let (p, w): (f32, f32) = (
            plain.total.to_scalar().unwrap(),
            with.total.to_scalar().unwrap(),
        );
        assert!(
            (w - p - 2.0 * with.object_rmse).abs() < 1e-5,
            "{p} + 2 x {} != {w}",
            with.object_rmse
        );
    }

    fn depth_only(dir: &Path) -> UNetTrainer {
        let options = LoadOptions {
            depth_only: true,
            ..Default::default()
        };
        UNetTrainer::load_with(ModelSource::Dir(dir), &Device::Cpu, &options).unwrap()
    }

    /// The names of the variables whose gradient is missing, zero or not finite.
    fn without_gradient<'a>(
        vars: &'a [(String, candle_core::Var)],
        grads: &candle_core::backprop::GradStore,
    ) -> Vec<&'a String> {
        vars.iter()
            .filter(|(_, v)| {
                grads.get(v.as_tensor()).is_none_or(|g| {
                    let s: f32 = g.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
                    s == 0.0 || !s.is_finite()
                })
            })
            .map(|(n, _)| n)
            .collect()
    }

    /// Deterministic noise of any shape.
    fn noise(dims: &[usize]) -> Result<Tensor> {
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 7919) % 997) as f32 / 498.0 - 1.0)
            .collect();
        Ok(Tensor::from_vec(v, dims, &Device::Cpu)?)
    }

    #[test]
    fn depth_only_drops_the_task_switcher() {
        let t = depth_only(&tiny());
        assert_eq!(t.model.tasks(), 1);
        let names: Vec<String> = named_vars(&t.varmap)
            .unwrap()
            .into_iter()
            .map(|(n, _)| n)
            .collect();
        assert!(names.iter().all(|n| !n.starts_with("class_embedding")));
        let full = UNetTrainer::load(ModelSource::Dir(&tiny()), &Device::Cpu).unwrap();
        let e = full
            .diffusion_losses(&batch(&Device::Cpu), &[10, 900], &mut noise)
            .err()
            .unwrap();
        assert!(e.to_string().contains("--no-semantic"), "{e}");
    }

    #[test]
    fn the_diffusion_objective_reaches_every_parameter_and_overfits() {
        let dev = Device::Cpu;
        let t = depth_only(&tiny());
        let vars = named_vars(&t.varmap).unwrap();
        let b = batch(&dev);
        let steps = [37, 801];
        let first = t.diffusion_losses(&b, &steps, &mut noise).unwrap();
        let grads = first.total.backward().unwrap();
        let bad = without_gradient(&vars, &grads);
        assert!(
            bad.is_empty(),
            "{} of {} without gradient: {bad:?}",
            bad.len(),
            vars.len()
        );
        let cfg = AdamWConfig {
            lr: 2e-3,
            ..Default::default()
        };
        let mut opt = AdamW::new(vars, cfg).unwrap();
        opt.update(&grads).unwrap();
        let mut last = first.depth;
        for _ in 0..30 {
            let l = t.diffusion_losses(&b, &steps, &mut noise).unwrap();
            last = l.depth;
            opt.update(&l.total.backward().unwrap()).unwrap();
        }
        assert!(last < 0.5 * first.depth, "v MSE {} -> {last}", first.depth);
        let e = t
            .diffusion_losses(&b, &[1, 1000], &mut noise)
            .err()
            .unwrap();
        assert!(e.to_string().contains("1000"), "{e}");
    }

    #[test]
    fn latent_losses_reach_every_parameter_and_overfit() {
        let dev = Device::Cpu;
        let mut t = UNetTrainer::load(ModelSource::Dir(&tiny()), &dev).unwrap();
        t.loss_space = LossSpace::Latent;
        t.semantic_weight = 1.0;
        let vars = named_vars(&t.varmap).unwrap();
        let b = batch(&dev);
        let first = t.losses(&b).unwrap();
        assert_eq!(first.object_rmse, 0.0);
        let grads = first.total.backward().unwrap();
        let without = without_gradient(&vars, &grads);
        assert!(without.is_empty(), "without gradient: {without:?}");
        let cfg = AdamWConfig {
            lr: 2e-3,
            ..Default::default()
        };
        let mut opt = AdamW::new(vars, cfg).unwrap();
        opt.update(&grads).unwrap();
        let mut last = (first.depth, first.semantic);
        for _ in 0..30 {
            let l = t.losses(&b).unwrap();
            last = (l.depth, l.semantic);
            opt.update(&l.total.backward().unwrap()).unwrap();
        }
        assert!(
            last.0 < 0.5 * first.depth,
            "depth {} -> {}",
            first.depth,
            last.0
        );
        assert!(
            last.1 < 0.5 * first.semantic,
            "semantic {} -> {}",
            first.semantic,
            last.1
        );

        // A zero weight everywhere leaves nothing to learn from.
        let mut empty = b.clone();
        empty.semantic_valid = b.semantic_valid.zeros_like().unwrap();
        assert_eq!(t.losses(&empty).unwrap().semantic, 0.0);
    }

    #[test]
    fn overfitting_lowers_the_loss_and_leaves_frozen_weights_bit_identical() {
        let dev = Device::Cpu;
        let dir = tiny();
        let t = UNetTrainer::load(ModelSource::Dir(&dir), &dev).unwrap();
        let frozen_before = ModelSource::Dir(&dir)
            .tensors("vae/diffusion_pytorch_model.safetensors", &dev)
            .unwrap();
        let b = batch(&dev);
        let cfg = AdamWConfig {
            lr: 2e-3,
            ..Default::default()
        };
        let mut opt = AdamW::new(named_vars(&t.varmap).unwrap(), cfg).unwrap();
        let first = t.losses(&b).unwrap();
        let (d0, s0) = (first.depth, first.semantic);
        opt.update(&first.total.backward().unwrap()).unwrap();
        let mut last = (d0, s0);
        for _ in 0..30 {
            let l = t.losses(&b).unwrap();
            last = (l.depth, l.semantic);
            opt.update(&l.total.backward().unwrap()).unwrap();
        }
        assert!(last.0 < 0.5 * d0, "depth L1 {d0} -> {}", last.0);
        assert!(last.1 < s0, "semantic L1 {s0} -> {}", last.1);

        // The VAE the model holds still has the file's exact bits.
        let after = t.model.frozen_tensors();
        for (name, w) in &frozen_before {
            let a: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
            let b: Vec<f32> = after[&format!("vae.{name}")]
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert!(
                a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "{name} changed"
            );
        }
        assert_eq!(frozen_before.len() + 1, after.len());
    }
}
