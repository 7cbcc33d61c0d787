//! `didsee train-vae`: the small AutoencoderKL on a dataset's RGB, depth and palette images
//! (reconstruction L1 + a small KL term), ending with the latent scaling factor measured on
//! the data (as SD's 0.18215 was).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use clap::Args;
use didsee_model::folder::ModelSource;
use didsee_model::train::optim::{AdamW, AdamWConfig};
use didsee_model::train::vae::VaeTrainer;
use didsee_model::train::{accumulate, named_vars};
use didsee_service::eval::{self, OpenOptions};
use didsee_service::train::{check_crop, TrainingSet};
use serde_json::json;

use super::run::{progress, resume_point, save_checkpoint, step_rng, TrainLog, TrainerState};
use super::{parse_crop, parse_range, positive_weight, probability, Common};

#[derive(Args, Debug)]
pub struct TrainVaeArgs {
    /// VAE config.json to train (default: the embedded model's small config, or --init's).
    /// Ignored with --resume: a run keeps its config.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Start from the `vae/` weights of this model folder instead of fresh ones. With
    /// --config, that config decides which of them are used (e.g. one with
    /// `"mid_block_add_attention": false` drops the mid-block attention). Ignored with --resume.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Depth range the depth images are normalised with, MIN,MAX metres.
    #[arg(long, default_value = "0.3,1.5")]
    range: String,
    /// Weight of the KL term.
    #[arg(long, default_value_t = 1e-6)]
    kl_weight: f64,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Reconstruction weight of the images the decoder produces at inference (ground-truth
    /// depth, palette) against those that are only ever encoded (RGB, input depth), which
    /// weigh 1.
    #[arg(long, default_value_t = 1.0, value_parser = positive_weight)]
    output_weight: f32,
    /// Reconstruction weight of the transparent and specular pixels of the RGB images
    /// against the rest (1: every pixel alike). Such objects are faint in RGB, and a latent
    /// that drops them leaves the UNet nothing to find them with.
    #[arg(long, default_value_t = 1.0, value_parser = positive_weight)]
    rgb_object_weight: f32,
    /// Probability that a crop is placed to hold a transparent or specular pixel (0: uniform).
    #[arg(long, default_value_t = 0.0, value_parser = probability)]
    object_crops: f32,
    #[command(flatten)]
    common: Common,
}

impl TrainVaeArgs {
    pub(super) fn common(&self) -> &Common {
        &self.common
    }
}

pub fn run(a: TrainVaeArgs) -> Result<()> {
    let c = &a.common;
    let crop = parse_crop(&c.crop)?;
    let range = parse_range(&a.range)?;
    std::fs::create_dir_all(&c.out).with_context(|| format!("--out {}", c.out.display()))?;
    let device = Device::Cpu;
    let (mut trainer, mut state, resumed_from) = match resume_point(&c.out, c.resume)? {
        Some((dir, state)) => (
            VaeTrainer::load(ModelSource::Dir(&dir), &device)?,
            state,
            Some(dir),
        ),
        None => {
            let config = match &a.config {
                Some(p) => Some(didsee_model::folder::read_json(p)?),
                None => None,
            };
            let trainer = match (&a.init, config) {
                (Some(dir), config) => VaeTrainer::load_as(ModelSource::Dir(dir), config, &device)
                    .with_context(|| format!("--init {}", dir.display()))?,
                (None, Some(config)) => VaeTrainer::new(config, &device)?,
                (None, None) => VaeTrainer::new(didsee_model::small::vae_config()?, &device)?,
            };
            (
                trainer,
                TrainerState {
                    step: 0,
                    seed: c.seed,
                    elapsed_s: 0.0,
                },
                None,
            )
        }
    };
    trainer.kl_weight = a.kl_weight;
    let factor = trainer.vae.config.downsampling_factor();
    let dataset = eval::open(&c.dataset, &c.data, &OpenOptions::default())?;
    let pb = progress(0, 0, "loading", "frames");
    let palette = didsee_model::small::PALETTE;
    let mut data = TrainingSet::load(dataset.as_ref(), range, &palette, c.limit, &pb)?;
    data.object_crops = a.object_crops;
    pb.finish_and_clear();
    check_crop(crop, (data.width, data.height)).map_err(anyhow::Error::msg)?;
    let vars = named_vars(&trainer.varmap)?;
    let mut opt = AdamW::new(
        vars.clone(),
        AdamWConfig {
            lr: a.lr,
            weight_decay: c.weight_decay,
            ..Default::default()
        },
    )?;
    if let Some(dir) = &resumed_from {
        opt.load(&dir.join("optimizer.safetensors"), state.step)?;
    }
    println!(
        "training a VAE ({} tensors, x{factor} downsampling) on {} frames, {}x{} crops, batch {} x 4 images, {} steps",
        vars.len(),
        data.len(),
        crop.0,
        crop.1,
        c.batch,
        c.steps
    );
    // vae_images stacks [rgb; gt depth; input depth; palette], `batch` images each.
    let image_weights = Tensor::from_vec(
        [1.0, a.output_weight, 1.0, a.output_weight]
            .iter()
            .flat_map(|&w| std::iter::repeat_n(w, c.batch))
            .collect::<Vec<f32>>(),
        (4 * c.batch, 1, 1, 1),
        &device,
    )?;
    // Per-pixel weights: the image's weight, times rgb_object_weight on the RGB images'
    // transparent and specular pixels.
    let pixel_weights = |non_lambertian: &Tensor| -> Result<Tensor> {
        let rgb = ((non_lambertian * f64::from(a.rgb_object_weight - 1.0))? + 1.0)?;
        let rest = Tensor::ones_like(non_lambertian)?.repeat((3, 1, 1, 1))?;
        Ok(Tensor::cat(&[&rgb, &rest], 0)?.broadcast_mul(&image_weights)?)
    };
    let mut log = TrainLog::open(&c.out)?;
    let pb = progress(c.steps, state.step, "train-vae", "steps");
    let lat = trainer.vae.config.latent_channels;
    let latent_shape = |n: usize| (4 * n, lat, crop.1 / factor, crop.0 / factor);
    while state.step < c.steps {
        let t = Instant::now();
        let mut rng = step_rng(state.seed, state.step);
        let mut grads = None;
        let (mut rec, mut kl) = (0f64, 0f64);
        for _ in 0..c.accumulate {
            let (images, non_lambertian) = data.vae_images(&mut rng, c.batch, crop, &device)?;
            let noise = Tensor::randn(0f32, 1f32, latent_shape(c.batch), &device)?;
            let weights = pixel_weights(&non_lambertian)?;
            let l = trainer.pixel_weighted_losses(&images, &noise, &weights)?;
            accumulate(
                &mut grads,
                l.total.backward()?,
                &vars,
                1.0 / c.accumulate as f64,
            )?;
            rec += f64::from(l.reconstruction) / c.accumulate as f64;
            kl += f64::from(l.kl) / c.accumulate as f64;
        }
        if let Some(g) = &grads {
            opt.update(g)?;
        }
        state.step += 1;
        let secs = t.elapsed().as_secs_f64();
        state.elapsed_s += secs;
        log.write(&json!({
            "step": state.step, "reconstruction_l1": rec, "kl": kl, "lr": a.lr,
            "step_s": secs, "elapsed_s": state.elapsed_s,
        }))?;
        pb.set_position(state.step);
        pb.set_message(format!("L1 {rec:.4} KL {kl:.1}"));
        if state.step % c.checkpoint_every == 0 || state.step == c.steps {
            let (vae, optimiser) = (&trainer, &opt);
            save_checkpoint(&c.out, &state, c.keep_checkpoints, |dir| {
                vae.save(dir)?;
                optimiser.save(&dir.join("optimizer.safetensors"))?;
                Ok(())
            })?;
        }
    }
    pb.finish();
    // The UNet wants unit-variance latents: measure the posterior means' spread on the data.
    let mut rng = step_rng(state.seed ^ 1, 0);
    // The scale is measured on uniform crops: inference encodes whole frames.
    data.object_crops = 0.0;
    let (images, _) = data.vae_images(&mut rng, 8, crop, &device)?;
    let mean = trainer.vae.encode_mean(&images)?.detach();
    let std = mean
        .broadcast_sub(&mean.mean_all()?)?
        .sqr()?
        .mean_all()?
        .sqrt()?
        .to_scalar::<f32>()?;
    trainer.vae.config.scaling_factor = 1.0 / f64::from(std.max(1e-3));
    let model = c.out.join("model");
    if model.exists() {
        std::fs::remove_dir_all(&model)?;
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
    Ok(())
}
