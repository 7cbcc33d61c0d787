//! The UNet trainer: the paper's recipe on a dataset with class maps (t = T-1, one step,
//! x0 = -v, frozen VAE decoder, L1 depth + 0.1 x L1 semantic, AdamW).

use std::path::{Path, PathBuf};

use candle_core::Device;
use didsee_model::folder::ModelSource;
use didsee_model::train::named_vars;
use didsee_model::train::optim::AdamW;
use didsee_model::train::unet::UNetTrainer;
use didsee_proto::DepthRange;

use super::run::{
    copy_model_folder, latest, progress, resume_point, train_loop, MicroBatch, TrainTask,
    TrainerState,
};
use super::{check_crop, LoopConfig, TrainingSet};
use crate::data::OpenOptions;
use crate::error::PathContext;
use crate::synth::rng::Rng;
use crate::LabError;

/// The UNet trainer's own settings (`didsee train --help` documents each).
#[derive(Debug, Clone)]
pub struct UNetConfig {
    /// The model folder training starts from; ignored when resuming.
    pub init: PathBuf,
    /// Weight of the semantic L1 term (the paper: 0.1).
    pub semantic_weight: f64,
    /// Loss weight of object pixels against background (the paper: 1).
    pub object_weight: f32,
    /// The semantic term's weight of object pixels, when not `object_weight`.
    pub semantic_object_weight: Option<f32>,
    /// Weight of the per-image object RMSE term (the paper: 0).
    pub object_rmse_weight: f64,
    /// Probability that a crop is placed on a transparent or specular pixel (the paper: 0).
    pub object_crops: f32,
}

struct UNetTask {
    trainer: UNetTrainer,
    data: TrainingSet,
    cfg: LoopConfig,
    semantic_weight: f64,
    object_rmse_weight: f64,
    metres_per_unit: f64,
    device: Device,
    /// Where a checkpoint's untrained parts (VAE, scheduler, configs) are copied from: the
    /// start folder, then each checkpoint written, since pruning may delete the checkpoint a
    /// resumed run started from.
    parts_dir: PathBuf,
}

impl TrainTask for UNetTask {
    fn micro_batch(&mut self, rng: &mut Rng) -> Result<MicroBatch, LabError> {
        let batch = self
            .data
            .batch(rng, self.cfg.batch, self.cfg.crop, &self.device)?;
        let l = self.trainer.losses(&batch)?;
        let (depth, semantic, object_rmse) = (
            f64::from(l.depth),
            f64::from(l.semantic),
            f64::from(l.object_rmse),
        );
        Ok(MicroBatch {
            grads: l.total.backward()?,
            losses: vec![
                (
                    "loss",
                    depth + self.semantic_weight * semantic + self.object_rmse_weight * object_rmse,
                ),
                ("depth_l1", depth),
                ("depth_l1_m", depth * self.metres_per_unit),
                ("semantic_l1", semantic),
                ("object_rmse_m", object_rmse * self.metres_per_unit),
            ],
        })
    }

    fn message(&self, l: &[(&'static str, f64)]) -> String {
        let get = |k| l.iter().find(|(n, _)| *n == k).map_or(0.0, |(_, v)| *v);
        format!(
            "loss {:.4} (depth {:.1} mm, semantic {:.3})",
            get("loss"),
            get("depth_l1_m") * 1e3,
            get("semantic_l1")
        )
    }

    fn save_checkpoint(&mut self, dir: &Path, optimiser: &AdamW) -> Result<(), LabError> {
        let from = &self.parts_dir;
        copy_model_folder(
            from,
            dir,
            &["unet", "trainer_state.json", "optimizer.safetensors"],
        )?;
        let unet = dir.join("unet");
        std::fs::create_dir_all(&unet).at(&unet)?;
        let config = from.join("unet/config.json");
        std::fs::copy(&config, unet.join("config.json")).at(&config)?;
        self.trainer
            .save_unet(&unet.join("diffusion_pytorch_model.safetensors"))?;
        optimiser.save(&dir.join("optimizer.safetensors"))?;
        Ok(())
    }

    fn checkpoint_written(&mut self, dir: &Path) {
        self.parts_dir = dir.to_path_buf();
    }
}

/// Trains the UNet of `unet.init` (or resumes `cfg.out`), then writes `cfg.out/model`.
pub fn train_unet(cfg: &LoopConfig, unet: &UNetConfig) -> Result<PathBuf, LabError> {
    cfg.check()?;
    let (source_dir, mut state) = match resume_point(&cfg.out, cfg.resume)? {
        Some(found) => found,
        None => (
            unet.init.clone(),
            TrainerState {
                step: 0,
                seed: cfg.seed,
                elapsed_s: 0.0,
            },
        ),
    };
    let device = Device::Cpu;
    let mut trainer = UNetTrainer::load(ModelSource::Dir(&source_dir), &device)?;
    trainer.semantic_weight = unet.semantic_weight;
    trainer.object_rmse_weight = unet.object_rmse_weight;
    let [lo, hi] = trainer.model.config.default_range_m;
    let range = DepthRange {
        min_m: lo,
        max_m: hi,
    };
    let dataset = crate::data::open(&cfg.dataset, &cfg.data, &OpenOptions::default())?;
    let pb = progress(0, 0, "loading", "frames");
    let mut data = TrainingSet::load(
        dataset.as_ref(),
        range,
        &trainer.model.config.palette,
        cfg.limit,
        &pb,
    )?;
    data.object_weight = unet.object_weight;
    data.semantic_object_weight = unet.semantic_object_weight;
    data.object_crops = unet.object_crops;
    pb.finish_and_clear();
    check_crop(cfg.crop, (data.width, data.height)).map_err(LabError::Options)?;
    let vars = named_vars(&trainer.varmap)?;
    let mut opt = cfg.optimiser(&vars)?;
    if state.step > 0 {
        opt.load(&source_dir.join("optimizer.safetensors"), state.step)?;
    }
    println!(
        "training the UNet of {} ({} trainable tensors) on {} frames of {}, {}x{} crops, batch {} x {}, {} steps{}",
        source_dir.display(),
        vars.len(),
        data.len(),
        cfg.data.display(),
        cfg.crop.0,
        cfg.crop.1,
        cfg.batch,
        cfg.accumulate,
        cfg.steps,
        if state.step > 0 { format!(", resuming at step {}", state.step) } else { String::new() }
    );
    let mut task = UNetTask {
        trainer,
        data,
        cfg: cfg.clone(),
        semantic_weight: unet.semantic_weight,
        object_rmse_weight: unet.object_rmse_weight,
        metres_per_unit: f64::from(hi - lo) / 2.0,
        device,
        parts_dir: source_dir,
    };
    train_loop(cfg, &mut task, &mut opt, &mut state, &vars, "train")?;
    let (last, _) = latest(&cfg.out)?.ok_or_else(|| {
        LabError::Options(format!("{}: no checkpoint was written", cfg.out.display()))
    })?;
    let model = cfg.out.join("model");
    if model.exists() {
        std::fs::remove_dir_all(&model).at(&model)?;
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
    Ok(model)
}
