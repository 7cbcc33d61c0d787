//! `didsee train`: the paper's recipe on a dataset with class maps (t = T-1, one step,
//! x0 = -v, frozen VAE decoder, L1 depth + 0.1 x L1 semantic, AdamW).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Device;
use clap::Args;
use didsee_model::folder::ModelSource;
use didsee_model::train::optim::{AdamW, AdamWConfig};
use didsee_model::train::unet::UNetTrainer;
use didsee_model::train::{accumulate, named_vars};
use didsee_proto::DepthRange;
use didsee_service::eval::{self, OpenOptions};
use didsee_service::train::{check_crop, TrainingSet};
use serde_json::json;

use super::run::{
    copy_model_folder, latest, progress, resume_point, save_checkpoint, step_rng, TrainLog,
    TrainerState,
};
use super::{non_negative_weight, parse_crop, positive_weight, probability, Common};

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
    /// AdamW learning rate (the paper: 5e-5).
    #[arg(long, default_value_t = 5e-5)]
    lr: f64,
    #[command(flatten)]
    common: Common,
}

impl TrainArgs {
    pub(super) fn common(&self) -> &Common {
        &self.common
    }
}

pub fn run(a: TrainArgs) -> Result<()> {
    let c = &a.common;
    let crop = parse_crop(&c.crop)?;
    std::fs::create_dir_all(&c.out).with_context(|| format!("--out {}", c.out.display()))?;
    let (source_dir, mut state) = match resume_point(&c.out, c.resume)? {
        Some(found) => found,
        None => (
            a.init.clone(),
            TrainerState {
                step: 0,
                seed: c.seed,
                elapsed_s: 0.0,
            },
        ),
    };
    let device = Device::Cpu;
    let mut trainer = UNetTrainer::load(ModelSource::Dir(&source_dir), &device)
        .with_context(|| format!("loading {}", source_dir.display()))?;
    trainer.semantic_weight = a.semantic_weight;
    trainer.object_rmse_weight = a.object_rmse_weight;
    let [lo, hi] = trainer.model.config.default_range_m;
    let range = DepthRange {
        min_m: lo,
        max_m: hi,
    };
    let dataset = eval::open(&c.dataset, &c.data, &OpenOptions::default())?;
    let pb = progress(0, 0, "loading", "frames");
    let mut data = TrainingSet::load(
        dataset.as_ref(),
        range,
        &trainer.model.config.palette,
        c.limit,
        &pb,
    )?;
    data.object_weight = a.object_weight;
    data.object_crops = a.object_crops;
    pb.finish_and_clear();
    check_crop(crop, (data.width, data.height)).map_err(anyhow::Error::msg)?;
    let vars = named_vars(&trainer.varmap)?;
    let config = AdamWConfig {
        lr: a.lr,
        weight_decay: c.weight_decay,
        ..Default::default()
    };
    let mut opt = AdamW::new(vars.clone(), config)?;
    if state.step > 0 {
        opt.load(&source_dir.join("optimizer.safetensors"), state.step)?;
    }
    println!(
        "training the UNet of {} ({} trainable tensors) on {} frames of {}, {}x{} crops, batch {} x {}, {} steps{}",
        source_dir.display(),
        vars.len(),
        data.len(),
        c.data.display(),
        crop.0,
        crop.1,
        c.batch,
        c.accumulate,
        c.steps,
        if state.step > 0 { format!(", resuming at step {}", state.step) } else { String::new() }
    );
    let mut log = TrainLog::open(&c.out)?;
    let pb = progress(c.steps, state.step, "train", "steps");
    let metres_per_unit = f64::from(hi - lo) / 2.0;
    // Where the checkpoint's untrained parts (VAE, scheduler, configs) are copied from: the
    // start folder, then each checkpoint written, since pruning may delete the checkpoint a
    // resumed run started from.
    let mut parts_dir = source_dir.clone();
    while state.step < c.steps {
        let t = Instant::now();
        let mut rng = step_rng(state.seed, state.step);
        let mut grads = None;
        let (mut depth, mut semantic, mut object_rmse) = (0f64, 0f64, 0f64);
        for _ in 0..c.accumulate {
            let batch = data.batch(&mut rng, c.batch, crop, &device)?;
            let l = trainer.losses(&batch)?;
            accumulate(
                &mut grads,
                l.total.backward()?,
                &vars,
                1.0 / c.accumulate as f64,
            )?;
            depth += f64::from(l.depth) / c.accumulate as f64;
            semantic += f64::from(l.semantic) / c.accumulate as f64;
            object_rmse += f64::from(l.object_rmse) / c.accumulate as f64;
        }
        if let Some(g) = &grads {
            opt.update(g)?;
        }
        state.step += 1;
        let secs = t.elapsed().as_secs_f64();
        state.elapsed_s += secs;
        let loss = depth + a.semantic_weight * semantic + a.object_rmse_weight * object_rmse;
        log.write(&json!({
            "step": state.step, "loss": loss, "depth_l1": depth,
            "depth_l1_m": depth * metres_per_unit, "semantic_l1": semantic,
            "object_rmse_m": object_rmse * metres_per_unit,
            "lr": a.lr, "step_s": secs, "elapsed_s": state.elapsed_s,
        }))?;
        pb.set_position(state.step);
        pb.set_message(format!(
            "loss {loss:.4} (depth {:.1} mm, semantic {semantic:.3})",
            depth * metres_per_unit * 1e3
        ));
        if state.step % c.checkpoint_every == 0 || state.step == c.steps {
            let unet = &trainer;
            let optimiser = &opt;
            let from = &parts_dir;
            let written = save_checkpoint(&c.out, &state, c.keep_checkpoints, |dir| {
                copy_model_folder(
                    from,
                    dir,
                    &["unet", "trainer_state.json", "optimizer.safetensors"],
                )?;
                std::fs::create_dir_all(dir.join("unet"))?;
                std::fs::copy(from.join("unet/config.json"), dir.join("unet/config.json"))?;
                unet.save_unet(&dir.join("unet/diffusion_pytorch_model.safetensors"))?;
                optimiser.save(&dir.join("optimizer.safetensors"))?;
                Ok(())
            })?;
            parts_dir = written;
        }
    }
    pb.finish();
    let (last, _) = latest(&c.out)?.context("no checkpoint was written")?;
    let model = c.out.join("model");
    if model.exists() {
        std::fs::remove_dir_all(&model)?;
    }
    copy_model_folder(
        &last,
        &model,
        &["trainer_state.json", "optimizer.safetensors"],
    )?;
    println!(
        "trained {} steps in {:.0} s; model: {} (serve it with `didsee serve --backend didsee --model {}`)",
        state.step,
        state.elapsed_s,
        model.display(),
        model.display()
    );
    Ok(())
}
