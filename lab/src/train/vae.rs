//! The small AutoencoderKL trainer: a dataset's RGB, depth and palette images
//! (reconstruction L1 + a small KL term), ending with the latent scaling factor measured on
//! the data (as SD's 0.18215 was).

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use didsee_model::folder::ModelSource;
use didsee_model::train::named_vars;
use didsee_model::train::optim::AdamW;
use didsee_model::train::vae::VaeTrainer;
use didsee_proto::DepthRange;

use super::run::{
    progress, resume_point, step_rng, train_loop, MicroBatch, TrainTask, TrainerState,
};
use super::{check_crop, LoopConfig, TrainingSet};
use crate::data::OpenOptions;
use crate::error::PathContext;
use crate::synth::rng::Rng;
use crate::LabError;

/// The VAE trainer's own settings (`didsee train-vae --help` documents each).
#[derive(Debug, Clone)]
pub struct VaeConfig {
    /// VAE config.json to train (default: the small config, or `init`'s); ignored on resume.
    pub config: Option<PathBuf>,
    /// Start from the `vae/` weights of this model folder; ignored on resume.
    pub init: Option<PathBuf>,
    /// Depth range the depth images are normalised with.
    pub range: DepthRange,
    pub kl_weight: f64,
    /// Reconstruction weight of the images the decoder produces at inference.
    pub output_weight: f32,
    /// Reconstruction weight of the RGB images' transparent and specular pixels.
    pub rgb_object_weight: f32,
    /// Reconstruction weight of the palette images' object pixels (class id >= 1).
    pub palette_object_weight: f32,
    /// Probability that a crop is placed on a transparent or specular pixel.
    pub object_crops: f32,
}

struct VaeTask {
    trainer: VaeTrainer,
    data: TrainingSet,
    batch: usize,
    crop: (usize, usize),
    /// One weight per image of [rgb; gt depth; input depth; palette], `batch` images each.
    image_weights: Tensor,
    rgb_object_weight: f32,
    palette_object_weight: f32,
    device: Device,
}

impl VaeTask {
    /// Per-pixel weights: the image's weight, times rgb_object_weight on the RGB images'
    /// transparent and specular pixels and palette_object_weight on the palette images'
    /// object pixels. Objects are a few percent of a frame: unweighted, a decoder that
    /// paints every palette image black loses almost nothing, and the class map it decodes
    /// is background everywhere.
    fn pixel_weights(&self, images: &Tensor, non_lambertian: &Tensor) -> Result<Tensor, LabError> {
        let n = self.batch;
        let rgb = ((non_lambertian * f64::from(self.rgb_object_weight - 1.0))? + 1.0)?;
        let depths = Tensor::ones_like(non_lambertian)?.repeat((2, 1, 1, 1))?;
        // Palette black (-1 in every channel) is background; any lit channel is an object.
        let objects = images
            .narrow(0, 3 * n, n)?
            .max_keepdim(1)?
            .gt(-0.9f64)?
            .to_dtype(candle_core::DType::F32)?;
        let palette = ((objects * f64::from(self.palette_object_weight - 1.0))? + 1.0)?;
        Ok(Tensor::cat(&[&rgb, &depths, &palette], 0)?.broadcast_mul(&self.image_weights)?)
    }
}

impl TrainTask for VaeTask {
    fn micro_batch(&mut self, rng: &mut Rng) -> Result<MicroBatch, LabError> {
        let (images, non_lambertian) =
            self.data
                .vae_images(rng, self.batch, self.crop, &self.device)?;
        let factor = self.trainer.vae.config.downsampling_factor();
        let lat = self.trainer.vae.config.latent_channels;
        let shape = (
            4 * self.batch,
            lat,
            self.crop.1 / factor,
            self.crop.0 / factor,
        );
        let noise = Tensor::randn(0f32, 1f32, shape, &self.device)?;
        let weights = self.pixel_weights(&images, &non_lambertian)?;
        let l = self
            .trainer
            .pixel_weighted_losses(&images, &noise, &weights)?;
        Ok(MicroBatch {
            grads: l.total.backward()?,
            losses: vec![
                ("reconstruction_l1", f64::from(l.reconstruction)),
                ("kl", f64::from(l.kl)),
            ],
        })
    }

    fn message(&self, l: &[(&'static str, f64)]) -> String {
        let get = |k| l.iter().find(|(n, _)| *n == k).map_or(0.0, |(_, v)| *v);
        format!("L1 {:.4} KL {:.1}", get("reconstruction_l1"), get("kl"))
    }

    fn save_checkpoint(&mut self, dir: &Path, optimiser: &AdamW) -> Result<(), LabError> {
        self.trainer.save(dir)?;
        optimiser.save(&dir.join("optimizer.safetensors"))?;
        Ok(())
    }
}

/// Trains the autoencoder (or resumes `cfg.out`), measures its latent scaling factor, and
/// writes `cfg.out/model`.
pub fn train_vae(cfg: &LoopConfig, vae: &VaeConfig) -> Result<PathBuf, LabError> {
    cfg.check()?;
    let device = Device::Cpu;
    let (mut trainer, mut state, resumed_from) = match resume_point(&cfg.out, cfg.resume)? {
        Some((dir, state)) => (
            VaeTrainer::load(ModelSource::Dir(&dir), &device)?,
            state,
            Some(dir),
        ),
        None => {
            let config = match &vae.config {
                Some(p) => Some(didsee_model::folder::read_json(p)?),
                None => None,
            };
            let trainer = match (&vae.init, config) {
                (Some(dir), config) => VaeTrainer::load_as(ModelSource::Dir(dir), config, &device)?,
                (None, Some(config)) => VaeTrainer::new(config, &device)?,
                (None, None) => VaeTrainer::new(didsee_model::small::vae_config()?, &device)?,
            };
            (
                trainer,
                TrainerState {
                    step: 0,
                    seed: cfg.seed,
                    elapsed_s: 0.0,
                },
                None,
            )
        }
    };
    trainer.kl_weight = vae.kl_weight;
    let factor = trainer.vae.config.downsampling_factor();
    let dataset = crate::data::open(&cfg.dataset, &cfg.data, &OpenOptions::default())?;
    let pb = progress(0, 0, "loading", "frames");
    let palette = didsee_model::small::PALETTE;
    let mut data = TrainingSet::load(dataset.as_ref(), vae.range, &palette, cfg.limit, &pb)?;
    data.object_crops = vae.object_crops;
    pb.finish_and_clear();
    check_crop(cfg.crop, (data.width, data.height)).map_err(LabError::Options)?;
    let vars = named_vars(&trainer.varmap)?;
    let mut opt = cfg.optimiser(&vars)?;
    if let Some(dir) = &resumed_from {
        opt.load(&dir.join("optimizer.safetensors"), state.step)?;
    }
    println!(
        "training a VAE ({} tensors, x{factor} downsampling) on {} frames, {}x{} crops, batch {} x 4 images, {} steps",
        vars.len(),
        data.len(),
        cfg.crop.0,
        cfg.crop.1,
        cfg.batch,
        cfg.steps
    );
    let image_weights = Tensor::from_vec(
        [1.0, vae.output_weight, 1.0, vae.output_weight]
            .iter()
            .flat_map(|&w| std::iter::repeat_n(w, cfg.batch))
            .collect::<Vec<f32>>(),
        (4 * cfg.batch, 1, 1, 1),
        &device,
    )?;
    let mut task = VaeTask {
        trainer,
        data,
        batch: cfg.batch,
        crop: cfg.crop,
        image_weights,
        rgb_object_weight: vae.rgb_object_weight,
        palette_object_weight: vae.palette_object_weight,
        device: device.clone(),
    };
    train_loop(cfg, &mut task, &mut opt, &mut state, &vars, "train-vae")?;
    let VaeTask {
        mut trainer,
        mut data,
        ..
    } = task;
    // The UNet wants unit-variance latents: measure the posterior means' spread on the data.
    let mut rng = step_rng(state.seed ^ 1, 0);
    // The scale is measured on uniform crops: inference encodes whole frames.
    data.object_crops = 0.0;
    let (images, _) = data.vae_images(&mut rng, 8, cfg.crop, &device)?;
    let mean = trainer.vae.encode_mean(&images)?.detach();
    let std = mean
        .broadcast_sub(&mean.mean_all()?)?
        .sqr()?
        .mean_all()?
        .sqrt()?
        .to_scalar::<f32>()?;
    trainer.vae.config.scaling_factor = 1.0 / f64::from(std.max(1e-3));
    let model = cfg.out.join("model");
    if model.exists() {
        std::fs::remove_dir_all(&model).at(&model)?;
    }
    trainer.save(&model)?;
    println!(
        "trained {} steps in {:.0} s; latent std {std:.3} -> scaling_factor {:.4}; VAE: {} (next: didsee init-small --vae {} --out DIR)",
        state.step,
        state.elapsed_s,
        trainer.vae.config.scaling_factor,
        model.display(),
        model.display()
    );
    Ok(model)
}
