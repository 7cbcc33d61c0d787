//! The UNet trainer: the paper's recipe on a dataset with class maps (t = T-1, one step,
//! x0 = -v, frozen VAE decoder, L1 depth + 0.1 x L1 semantic, AdamW), or the ablation's
//! baseline objective (standard diffusion training, [`Objective::Diffusion`]).

use std::path::{Path, PathBuf};

use candle_core::Device;
use didsee_model::folder::ModelSource;
use didsee_model::pipeline::LoadOptions;
use didsee_model::train::named_vars;
use didsee_model::train::optim::AdamW;
pub use didsee_model::train::unet::LossSpace;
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
    /// What the UNet learns: the paper's single step, or the ablation's diffusion baseline.
    pub objective: Objective,
    /// Where the single-step losses are measured (the paper: pixel).
    pub loss_space: LossSpace,
    /// Without the semantic enhancer (no task switcher, no cross-task attention).
    pub depth_only: bool,
    /// The zero-terminal-SNR rescale on or off; `None`: the start folder's.
    pub zero_snr: Option<bool>,
}

/// The training objective (`didsee train --objective`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Objective {
    /// The paper's: t = T-1 for every sample, one step, x0 = -v, L1 in pixel space.
    #[default]
    SingleStep,
    /// Standard diffusion training (the ablation's baseline): a timestep drawn uniformly from
    /// the schedule, v-prediction, MSE in latent space; inference then takes `--steps N`.
    Diffusion,
}

impl Objective {
    pub const ALLOWED: &'static str = "single-step, diffusion";

    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "single-step" => Some(Self::SingleStep),
            "diffusion" => Some(Self::Diffusion),
            _ => None,
        }
    }
}

/// Rewrites the configs of the model folder `dir` so that it loads as it was trained:
/// without the semantic enhancer, with the schedule chosen, and for the diffusion objective
/// with inference starting from noise (what training noised the target towards), as
/// diffusers reads them too.
pub fn write_overrides(
    dir: &Path,
    objective: Objective,
    depth_only: bool,
    zero_snr: Option<bool>,
) -> Result<(), LabError> {
    let edit = |file: &str, f: &dyn Fn(&mut serde_json::Map<String, serde_json::Value>)| {
        let path = dir.join(file);
        let text = std::fs::read_to_string(&path).at(&path)?;
        let mut v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| LabError::malformed(&path, e.to_string()))?;
        let Some(map) = v.as_object_mut() else {
            return Err(LabError::malformed(&path, "not a JSON object"));
        };
        f(map);
        let text = serde_json::to_string_pretty(&v).map_err(|e| LabError::write(&path, e))?;
        std::fs::write(&path, text + "\n").at(&path)
    };
    if depth_only {
        edit("unet/config.json", &|m| {
            m.insert("class_embed_type".into(), serde_json::Value::Null);
            m.insert(
                "projection_class_embeddings_input_dim".into(),
                serde_json::Value::Null,
            );
        })?;
        edit("didsee.json", &|m| {
            m.insert("task_switcher".into(), false.into());
            m.insert("cross_task_attention".into(), false.into());
        })?;
    }
    if objective == Objective::Diffusion {
        edit("didsee.json", &|m| {
            m.insert("target_input".into(), "noise".into());
        })?;
    }
    if let Some(z) = zero_snr {
        edit("scheduler/scheduler_config.json", &|m| {
            m.insert("rescale_betas_zero_snr".into(), z.into());
        })?;
    }
    Ok(())
}

struct UNetTask {
    trainer: UNetTrainer,
    objective: Objective,
    depth_only: bool,
    zero_snr: Option<bool>,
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
        let l = match self.objective {
            Objective::SingleStep => self.trainer.losses(&batch)?,
            Objective::Diffusion => {
                let n = batch.rgb.dim(0)?;
                let t_max = self.trainer.model.schedule.num_train_timesteps() as u32;
                // Uniform over the schedule's timesteps 0..T (`int` includes its upper bound).
                let timesteps: Vec<usize> =
                    (0..n).map(|_| rng.int(0, t_max - 1) as usize).collect();
                let device = self.device.clone();
                let mut noise = |dims: &[usize]| -> didsee_model::Result<candle_core::Tensor> {
                    let len: usize = dims.iter().product();
                    let v: Vec<f32> = (0..len).map(|_| rng.gauss()).collect();
                    Ok(candle_core::Tensor::from_vec(v, dims, &device)?)
                };
                self.trainer
                    .diffusion_losses(&batch, &timesteps, &mut noise)?
            }
        };
        if self.trainer.loss_space == LossSpace::Latent {
            let (depth, semantic) = (f64::from(l.depth), f64::from(l.semantic));
            return Ok(MicroBatch {
                grads: l.total.backward()?,
                losses: vec![
                    ("loss", depth + self.semantic_weight * semantic),
                    ("latent_depth_l1", depth),
                    ("latent_semantic_l1", semantic),
                ],
            });
        }
        if self.objective == Objective::Diffusion {
            let v = f64::from(l.depth);
            return Ok(MicroBatch {
                grads: l.total.backward()?,
                losses: vec![("loss", v), ("v_mse", v)],
            });
        }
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
        if self.objective == Objective::Diffusion {
            return format!("v MSE {:.4}", get("v_mse"));
        }
        if self.trainer.loss_space == LossSpace::Latent {
            return format!(
                "loss {:.4} (latent depth {:.4}, semantic {:.4})",
                get("loss"),
                get("latent_depth_l1"),
                get("latent_semantic_l1")
            );
        }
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
        write_overrides(dir, self.objective, self.depth_only, self.zero_snr)?;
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
    let options = LoadOptions {
        depth_only: unet.depth_only,
        zero_snr: unet.zero_snr,
        ..Default::default()
    };
    let mut trainer = UNetTrainer::load_with(ModelSource::Dir(&source_dir), &device, &options)?;
    if unet.objective == Objective::Diffusion && trainer.model.tasks() != 1 {
        return Err(LabError::Options(
            "--objective diffusion trains the depth task only: add --no-semantic".into(),
        ));
    }
    trainer.semantic_weight = unet.semantic_weight;
    trainer.object_rmse_weight = unet.object_rmse_weight;
    trainer.loss_space = unet.loss_space;
    if unet.loss_space == LossSpace::Latent
        && (unet.objective != Objective::SingleStep || unet.object_rmse_weight > 0.0)
    {
        return Err(LabError::Options(
            "--loss-space latent: the single-step objective only, without --object-rmse-weight"
                .into(),
        ));
    }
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
    data.depth_input = trainer.model.config.depth_input;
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
        objective: unet.objective,
        depth_only: unet.depth_only,
        zero_snr: unet.zero_snr,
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
    // Again here: a run resumed at its last step (nothing left to train) still gets them.
    write_overrides(&model, unet.objective, unet.depth_only, unet.zero_snr)?;
    println!(
        "trained {} steps in {:.0} s; model: {} (serve it with `didsee serve --backend didsee --model {}`)",
        state.step,
        state.elapsed_s,
        model.display(),
        model.display()
    );
    Ok(model)
}
