//! Training commands: `didsee train` (the UNet, the paper's recipe), `didsee train-vae` (the
//! small autoencoder), `didsee train-refiner`, `didsee average-checkpoints` and `didsee
//! init-small` (the embedded model's starting folder). The
//! loops are the lab's ([`didsee_lab::train`]); this file parses their arguments.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use didsee_lab::train::average::average_checkpoints;
use didsee_lab::train::refiner::{train_refiner as train_refiner_loop, RefinerConfig};
use didsee_lab::train::unet::{train_unet, LossSpace, Objective, UNetConfig};
use didsee_lab::train::vae::{train_vae as train_vae_loop, VaeConfig};
use didsee_lab::train::LoopConfig;

/// Options both training commands take.
#[derive(Args, Debug)]
pub struct Common {
    /// Dataset root (the `didsee synth` layout by default; any --dataset with class maps).
    #[arg(long)]
    pub data: PathBuf,
    /// Dataset layout of --data (see `didsee eval --help`).
    #[arg(long, default_value = "synthetic")]
    dataset: String,
    /// Output folder: checkpoints, latest.json, train_log.jsonl and the final model/.
    #[arg(long)]
    out: PathBuf,
    /// Optimiser steps in total (a resumed run continues up to this count).
    #[arg(long, default_value_t = 2000)]
    steps: u64,
    /// Crops per micro-batch.
    #[arg(long, default_value_t = 4)]
    batch: usize,
    /// Micro-batches whose gradients are averaged into one optimiser step.
    #[arg(long, default_value_t = 1)]
    accumulate: usize,
    /// Random crop WIDTHxHEIGHT in pixels, multiples of 64.
    #[arg(long, default_value = "128x128")]
    crop: String,
    #[arg(long, default_value_t = 1e-2)]
    weight_decay: f64,
    /// Steps between checkpoints (the last step always writes one).
    #[arg(long, default_value_t = 100)]
    checkpoint_every: u64,
    /// Checkpoints kept in --out; older ones are deleted as new ones are written. Keep them
    /// all to choose one on a validation set afterwards (`models/retrain.sh` does).
    #[arg(long, default_value_t = 2)]
    keep_checkpoints: usize,
    /// Seed of the crop, flip and frame choices.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Use only the first N frames of --data.
    #[arg(long)]
    limit: Option<usize>,
    /// Continue the run in --out from its latest checkpoint (weights, optimiser state, step).
    #[arg(long)]
    resume: bool,
}

impl Common {
    fn loop_config(&self, lr: f64) -> Result<LoopConfig> {
        Ok(LoopConfig {
            data: self.data.clone(),
            dataset: self.dataset.clone(),
            out: self.out.clone(),
            steps: self.steps,
            batch: self.batch,
            accumulate: self.accumulate,
            crop: parse_crop(&self.crop)?,
            lr,
            weight_decay: self.weight_decay,
            checkpoint_every: self.checkpoint_every,
            keep_checkpoints: self.keep_checkpoints,
            seed: self.seed,
            limit: self.limit,
            resume: self.resume,
        })
    }
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The model folder training starts from (diffusers layout; `didsee init-small` or
    /// `didsee init-from-sd2` writes one). Ignored with --resume.
    #[arg(long)]
    init: PathBuf,
    /// Weight of the semantic L1 term (the paper: 0.1).
    #[arg(long, default_value_t = 0.1)]
    semantic_weight: f64,
    /// Loss weight of object pixels (class id >= 1) against background, in both terms (the
    /// paper: 1). The logged losses are the weighted means.
    #[arg(long, default_value_t = 1.0, value_parser = positive_weight)]
    object_weight: f32,
    /// Loss weight of object pixels in the semantic term alone (default: --object-weight).
    /// Each object class is a few percent of a frame; a class map trained with the depth
    /// term's weight can settle on background everywhere.
    #[arg(long, value_parser = positive_weight)]
    semantic_object_weight: Option<f32>,
    /// Weight of a per-image RMSE of depth on transparent and specular pixels, added to the
    /// loss (the paper: 0, no such term). It is the object RMSE `didsee eval` reports, in
    /// normalised depth units; L1 alone settles on the median where the model cannot tell an
    /// object from the table behind it.
    #[arg(long, default_value_t = 0.0, value_parser = non_negative_weight)]
    object_rmse_weight: f64,
    /// Probability that a crop is placed to hold a transparent or specular pixel (the
    /// paper: 0, uniform crops). Useful with crops much smaller than the frame.
    #[arg(long, default_value_t = 0.0, value_parser = probability)]
    object_crops: f32,
    /// single-step (the paper's: t = T-1, x0 = -v, L1 in pixel space) or diffusion (the
    /// ablation's baseline: a random timestep of the schedule, v-prediction, MSE in latent
    /// space; serve or evaluate it with --steps N). diffusion needs --no-semantic.
    #[arg(long, default_value = "single-step", value_parser = ["single-step", "diffusion"])]
    objective: String,
    /// Where the single-step losses are measured: pixel (the paper's: decoded through the
    /// frozen VAE) or latent (against the encoder's latents of the ground truth: no decoder
    /// in the graph, several times faster per step; --object-rmse-weight needs pixel).
    #[arg(long, default_value = "pixel", value_parser = ["pixel", "latent"])]
    loss_space: String,
    /// Train without the semantic enhancer: no task switcher (the start folder's class
    /// embedding is left out), no cross-task attention, the depth task only. The
    /// checkpoints' configs say so.
    #[arg(long)]
    no_semantic: bool,
    /// Noise schedule to train with: original or zero-snr (default: the start folder's).
    /// The checkpoints' scheduler config says which.
    #[arg(long, value_parser = ["original", "zero-snr"])]
    schedule: Option<String>,
    /// AdamW learning rate (the paper: 5e-5).
    #[arg(long, default_value_t = 5e-5)]
    lr: f64,
    #[command(flatten)]
    common: Common,
}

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
    /// Reconstruction weight of the object pixels (class id >= 1) of the palette images
    /// against their background (1: every pixel alike). Objects are a few percent of a
    /// frame; without it the decoder learns to paint class maps black (background).
    #[arg(long, default_value_t = 1.0, value_parser = positive_weight)]
    palette_object_weight: f32,
    /// Probability that a crop is placed to hold a transparent or specular pixel (0: uniform).
    #[arg(long, default_value_t = 0.0, value_parser = probability)]
    object_crops: f32,
    #[command(flatten)]
    common: Common,
}

#[derive(Args, Debug)]
pub struct TrainRefinerArgs {
    /// The model folder whose outputs the refiner learns to read (kept frozen; its files are
    /// copied into every checkpoint). Give it again with --resume.
    #[arg(long)]
    init: PathBuf,
    /// Width of the refiner's hidden convolutions. Ignored with --resume.
    #[arg(long, default_value_t = 16)]
    hidden_channels: usize,
    /// Number of its 3x3 convolutions. Ignored with --resume.
    #[arg(long, default_value_t = 4)]
    layers: usize,
    /// 3x3 convolutions of its coarse branch (at 1/--coarse-factor of the frame, joined
    /// before the second layer; 0: none). Ignored with --resume.
    #[arg(long, default_value_t = 0)]
    coarse_layers: usize,
    /// Average-pooling factor of the coarse branch. Ignored with --resume.
    #[arg(long, default_value_t = 4)]
    coarse_factor: usize,
    /// Cross-entropy weight of each class in palette order, comma-separated (the embedded
    /// palette: background, diffuse, transparent, specular).
    #[arg(long, default_value = "1,2,2,2")]
    class_weights: String,
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    #[command(flatten)]
    common: Common,
}

pub(crate) fn parse_crop(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("--crop {s}: expected WIDTHxHEIGHT, e.g. 128x128"))?;
    let w = w
        .trim()
        .parse()
        .with_context(|| format!("--crop {s}: width is not a number"))?;
    let h = h
        .trim()
        .parse()
        .with_context(|| format!("--crop {s}: height is not a number"))?;
    Ok((w, h))
}

/// A loss weight on the command line: finite and greater than 0.
pub(crate) fn positive_weight(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(w) if w.is_finite() && w > 0.0 => Ok(w),
        _ => Err(format!("{s:?}: must be a finite number greater than 0")),
    }
}

/// A loss weight that may switch its term off: finite and at least 0.
pub(crate) fn non_negative_weight(s: &str) -> std::result::Result<f64, String> {
    match s.parse::<f64>() {
        Ok(w) if w.is_finite() && w >= 0.0 => Ok(w),
        _ => Err(format!("{s:?}: must be a finite number, 0 or more")),
    }
}

/// A probability in [0, 1].
pub(crate) fn probability(s: &str) -> std::result::Result<f32, String> {
    match s.parse::<f32>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("{s:?}: must be a probability from 0 to 1")),
    }
}

/// `MIN,MAX` metres with 0 <= MIN < MAX.
pub(crate) fn parse_range(s: &str) -> Result<didsee_proto::DepthRange> {
    let v: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--range {s}: expected MIN,MAX in metres"))?;
    match v[..] {
        [lo, hi] if lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi => {
            Ok(didsee_proto::DepthRange {
                min_m: lo,
                max_m: hi,
            })
        }
        _ => bail!("--range {s}: expected MIN,MAX metres with 0 <= MIN < MAX"),
    }
}

#[derive(Args, Debug)]
pub struct InitSmallArgs {
    /// A folder holding the trained autoencoder in `vae/` (train-vae's OUT/model).
    #[arg(long)]
    vae: PathBuf,
    /// Output model folder.
    #[arg(long)]
    out: PathBuf,
    /// UNet config.json (default: the embedded model's small config).
    #[arg(long)]
    unet_config: Option<PathBuf>,
    /// Depth range the model works in, MIN,MAX metres (stored in didsee.json).
    #[arg(long, default_value = "0.3,1.5")]
    range: String,
    /// Seed of the stored constant text embedding.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn train(a: TrainArgs) -> Result<()> {
    let cfg = a.common.loop_config(a.lr)?;
    let unet = UNetConfig {
        init: a.init,
        semantic_weight: a.semantic_weight,
        object_weight: a.object_weight,
        semantic_object_weight: a.semantic_object_weight,
        object_rmse_weight: a.object_rmse_weight,
        object_crops: a.object_crops,
        objective: Objective::parse(&a.objective).ok_or_else(|| {
            anyhow::anyhow!(
                "--objective {}: allowed {}",
                a.objective,
                Objective::ALLOWED
            )
        })?,
        loss_space: LossSpace::parse(&a.loss_space).ok_or_else(|| {
            anyhow::anyhow!(
                "--loss-space {}: allowed {}",
                a.loss_space,
                LossSpace::ALLOWED
            )
        })?,
        depth_only: a.no_semantic,
        zero_snr: a.schedule.as_deref().map(|s| s == "zero-snr"),
    };
    train_unet(&cfg, &unet)?;
    Ok(())
}

pub fn train_vae(a: TrainVaeArgs) -> Result<()> {
    let cfg = a.common.loop_config(a.lr)?;
    let vae = VaeConfig {
        config: a.config,
        init: a.init,
        range: parse_range(&a.range)?,
        kl_weight: a.kl_weight,
        output_weight: a.output_weight,
        rgb_object_weight: a.rgb_object_weight,
        palette_object_weight: a.palette_object_weight,
        object_crops: a.object_crops,
    };
    train_vae_loop(&cfg, &vae)?;
    Ok(())
}

pub fn train_refiner(a: TrainRefinerArgs) -> Result<()> {
    let cfg = a.common.loop_config(a.lr)?;
    let class_weights = a
        .class_weights
        .split(',')
        .map(|w| positive_weight(w.trim()))
        .collect::<std::result::Result<Vec<f32>, String>>()
        .map_err(|e| anyhow::anyhow!("--class-weights {}: {e}", a.class_weights))?;
    let rc = RefinerConfig {
        init: a.init,
        hidden_channels: a.hidden_channels,
        layers: a.layers,
        coarse_layers: a.coarse_layers,
        coarse_factor: a.coarse_factor,
        class_weights,
    };
    train_refiner_loop(&cfg, &rc)?;
    Ok(())
}

#[derive(Args, Debug)]
pub struct AverageCheckpointsArgs {
    /// Checkpoint folders of one run (at least two), oldest first: configs come from the last.
    #[arg(required = true, num_args = 2..)]
    checkpoints: Vec<PathBuf>,
    /// The model folder to write (replaced if it exists).
    #[arg(long)]
    out: PathBuf,
}

pub fn average(a: AverageCheckpointsArgs) -> Result<()> {
    let n = average_checkpoints(&a.checkpoints, &a.out)?;
    println!(
        "{}: {n} tensors averaged over {} checkpoints",
        a.out.display(),
        a.checkpoints.len()
    );
    Ok(())
}

pub fn init_small(a: InitSmallArgs) -> Result<()> {
    let range = parse_range(&a.range)?;
    let unet = match &a.unet_config {
        Some(p) => Some(
            std::fs::read_to_string(p).with_context(|| format!("--unet-config {}", p.display()))?,
        ),
        None => None,
    };
    didsee_model::small::init_folder(
        &a.vae,
        unet.as_deref(),
        &a.out,
        [range.min_m, range.max_m],
        a.seed,
    )?;
    println!(
        "wrote {} (small DidSee: random UNet, VAE from {}); train it with `didsee train --init {} ...`",
        a.out.display(),
        a.vae.display(),
        a.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loss_weights_on_the_command_line_are_checked() {
        assert_eq!(non_negative_weight("0"), Ok(0.0));
        assert_eq!(non_negative_weight("1.5"), Ok(1.5));
        for bad in ["-1", "nan", "inf", "-0.5", "one"] {
            let err = non_negative_weight(bad).unwrap_err();
            assert!(err.contains("0 or more") && err.contains(bad), "{err}");
        }
        assert_eq!(positive_weight("4"), Ok(4.0));
        for bad in ["0", "-1", "nan"] {
            assert!(positive_weight(bad).is_err(), "{bad}");
        }
    }
}
