//! The class refiner's trainer: the frozen model of `init` runs once over every training
//! frame, as the daemon runs it (auto range, nearest-depth fill, validity), and the refiner
//! learns the ground-truth class map from what it produced (weighted cross-entropy on random
//! crops). Train it on frames the UNet never saw: on its own training frames the network's
//! semantic image is better than it will be on new ones, and the refiner would learn to trust
//! it too much.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use didsee_backends::model::{auto_range, measured_pixels, model_input_depth};
use didsee_model::class_refiner::{
    weighted_cross_entropy, ClassRefiner, ClassRefinerConfig, INPUT_CHANNELS,
};
use didsee_model::folder::ModelSource;
use didsee_model::train::named_vars;
use didsee_model::train::optim::AdamW;
use didsee_model::{DidSee, FrameInput, LoadOptions};
use didsee_proto::DepthRange;

use super::data::training_classes;
use super::run::{
    copy_model_folder, latest, progress, resume_point, train_loop, MicroBatch, TrainTask,
    TrainerState,
};
use super::LoopConfig;
use crate::data::OpenOptions;
use crate::error::PathContext;
use crate::synth::rng::Rng;
use crate::LabError;

/// The refiner trainer's own settings (`didsee train-refiner --help` documents each).
#[derive(Debug, Clone)]
pub struct RefinerConfig {
    /// The model folder whose outputs the refiner reads; its own files go into every
    /// checkpoint unchanged.
    pub init: PathBuf,
    pub hidden_channels: usize,
    pub layers: usize,
    pub coarse_layers: usize,
    pub coarse_factor: usize,
    /// Cross-entropy weight of each class, in palette order.
    pub class_weights: Vec<f32>,
}

/// One training frame: the refiner's input and the true classes.
struct Frame {
    /// `[INPUT_CHANNELS, H, W]`.
    features: Vec<f32>,
    class: Vec<u8>,
}

struct RefinerTask {
    refiner: ClassRefiner,
    varmap: VarMap,
    frames: Vec<Frame>,
    width: usize,
    height: usize,
    batch: usize,
    crop: (usize, usize),
    class_weights: Vec<f32>,
    init: PathBuf,
    device: Device,
}

impl RefinerTask {
    /// `n` random crops (flipped left-right with probability 1/2): features
    /// `[n, INPUT_CHANNELS, h, w]` and classes `[n, h, w]`.
    fn draw(&self, rng: &mut Rng) -> candle_core::Result<(Tensor, Tensor)> {
        let (cw, ch) = self.crop;
        let (n, px, frame_px) = (self.batch, cw * ch, self.width * self.height);
        let mut x = vec![0f32; n * INPUT_CHANNELS * px];
        let mut y = vec![0u32; n * px];
        for b in 0..n {
            let f = &self.frames[rng.int(0, self.frames.len() as u32 - 1) as usize];
            let x0 = rng.int(0, (self.width - cw) as u32) as usize;
            let y0 = rng.int(0, (self.height - ch) as u32) as usize;
            let flip = rng.chance(0.5);
            for row in 0..ch {
                for col in 0..cw {
                    let sx = if flip { x0 + cw - 1 - col } else { x0 + col };
                    let src = (y0 + row) * self.width + sx;
                    let dst = row * cw + col;
                    y[b * px + dst] = u32::from(f.class[src]);
                    for c in 0..INPUT_CHANNELS {
                        x[(b * INPUT_CHANNELS + c) * px + dst] = f.features[c * frame_px + src];
                    }
                }
            }
        }
        Ok((
            Tensor::from_vec(x, (n, INPUT_CHANNELS, ch, cw), &self.device)?,
            Tensor::from_vec(y, (n, ch, cw), &self.device)?,
        ))
    }
}

impl TrainTask for RefinerTask {
    fn micro_batch(&mut self, rng: &mut Rng) -> Result<MicroBatch, LabError> {
        let (x, classes) = self.draw(rng)?;
        let logits = self.refiner.forward(&x)?;
        let loss = weighted_cross_entropy(&logits, &classes, &self.class_weights)?;
        let hits = logits
            .argmax(1)?
            .eq(&classes)?
            .to_dtype(DType::F32)?
            .mean_all()?
            .to_scalar::<f32>()?;
        Ok(MicroBatch {
            losses: vec![
                ("cross_entropy", f64::from(loss.to_scalar::<f32>()?)),
                ("pixel_accuracy", f64::from(hits)),
            ],
            grads: loss.backward()?,
        })
    }

    fn message(&self, l: &[(&'static str, f64)]) -> String {
        let get = |k| l.iter().find(|(n, _)| *n == k).map_or(0.0, |(_, v)| *v);
        format!(
            "CE {:.4} accuracy {:.3}",
            get("cross_entropy"),
            get("pixel_accuracy")
        )
    }

    fn save_checkpoint(&mut self, dir: &Path, optimiser: &AdamW) -> Result<(), LabError> {
        copy_model_folder(
            &self.init,
            dir,
            &[
                "class_refiner",
                "trainer_state.json",
                "optimizer.safetensors",
            ],
        )?;
        let sub = dir.join("class_refiner");
        std::fs::create_dir_all(&sub).at(&sub)?;
        let config = sub.join("config.json");
        let json = serde_json::to_string_pretty(&self.refiner.config)
            .map_err(|e| LabError::write(&config, e))?;
        std::fs::write(&config, json).at(&config)?;
        self.varmap
            .save(sub.join("diffusion_pytorch_model.safetensors"))?;
        optimiser.save(&dir.join("optimizer.safetensors"))?;
        Ok(())
    }
}

/// Runs the frozen model over up to `limit` frames of the dataset: the refiner's input and
/// the true classes of each.
fn model_frames(model: &DidSee, cfg: &LoopConfig) -> Result<(Vec<Frame>, usize, usize), LabError> {
    let dataset = crate::data::open(&cfg.dataset, &cfg.data, &OpenOptions::default())?;
    let n = cfg.limit.map_or(dataset.len(), |l| l.min(dataset.len()));
    if n == 0 {
        return Err(LabError::Options(
            "the training dataset has no frames".into(),
        ));
    }
    let [lo, hi] = model.config.default_range_m;
    let trained = DepthRange {
        min_m: lo,
        max_m: hi,
    };
    let pb = progress(n as u64, 0, "running the model", "frames");
    let mut frames = Vec::with_capacity(n);
    let mut size = None;
    for i in 0..n {
        let s = dataset.load(i)?;
        let class = training_classes(&s, &mut size, model.config.palette.len())?;
        if i == 0 {
            // Before the model has run over every frame.
            check_refiner_crop(cfg.crop, (s.width, s.height))?;
        }
        // As the daemon prepares a request without an explicit range.
        let range = auto_range(&s.raw_depth_m, trained);
        let depth_m = model_input_depth(&s.raw_depth_m, s.width, s.height, range);
        let measured = measured_pixels(&s.raw_depth_m, range);
        let input = FrameInput {
            width: s.width,
            height: s.height,
            rgb: &s.rgb,
            depth_m: &depth_m,
            measured: Some(&measured),
            range_m: [range.min_m, range.max_m],
        };
        let features = model
            .class_features(&[input])?
            .flatten_all()?
            .to_vec1::<f32>()?;
        frames.push(Frame { features, class });
        pb.inc(1);
    }
    pb.finish_and_clear();
    let (width, height) = size.unwrap_or_default();
    Ok((frames, width, height))
}

/// A crop the refiner can train on: positive and inside the frames (no multiple needed: the
/// coarse branch pads).
fn check_refiner_crop(crop: (usize, usize), frame: (usize, usize)) -> Result<(), LabError> {
    if crop.0 == 0 || crop.1 == 0 || crop.0 > frame.0 || crop.1 > frame.1 {
        return Err(LabError::Options(format!(
            "--crop {}x{}: must be positive and fit the {}x{} frames",
            crop.0, crop.1, frame.0, frame.1
        )));
    }
    Ok(())
}

/// Trains a class refiner for the model of `rc.init` (or resumes `cfg.out`), then writes
/// `cfg.out/model`: that model folder with the refiner in `class_refiner/`.
pub fn train_refiner(cfg: &LoopConfig, rc: &RefinerConfig) -> Result<PathBuf, LabError> {
    cfg.check()?;
    let device = Device::Cpu;
    let model = DidSee::load(&rc.init, &device, &LoadOptions::default())?;
    let num_classes = model.config.palette.len();
    if rc.class_weights.len() != num_classes {
        return Err(LabError::Options(format!(
            "--class-weights: {} values, but the model's palette has {num_classes} classes (one weight each)",
            rc.class_weights.len()
        )));
    }
    let resumed = resume_point(&cfg.out, cfg.resume)?;
    let config = match &resumed {
        Some((dir, _)) => ModelSource::Dir(dir).json("class_refiner/config.json")?,
        None => ClassRefinerConfig {
            hidden_channels: rc.hidden_channels,
            layers: rc.layers,
            num_classes,
            coarse_layers: rc.coarse_layers,
            coarse_factor: rc.coarse_factor,
            class_bias: Vec::new(),
            mirror_average: false,
        },
    };
    let varmap = VarMap::new();
    let refiner = ClassRefiner::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
        config,
    )?;
    let mut state = TrainerState {
        step: 0,
        seed: cfg.seed,
        elapsed_s: 0.0,
    };
    if let Some((dir, s)) = &resumed {
        let weights = dir.join("class_refiner/diffusion_pytorch_model.safetensors");
        let mut varmap = varmap.clone();
        varmap.load(&weights)?;
        state = s.clone();
    }
    let (frames, width, height) = model_frames(&model, cfg)?;
    drop(model);
    let vars = named_vars(&varmap)?;
    let mut opt = cfg.optimiser(&vars)?;
    if let Some((dir, _)) = &resumed {
        opt.load(&dir.join("optimizer.safetensors"), state.step)?;
    }
    println!(
        "training a class refiner ({} layers of {} channels, {} coarse at 1/{}) for {} on {} frames, {}x{} crops, batch {}, {} steps",
        refiner.config.layers,
        refiner.config.hidden_channels,
        refiner.config.coarse_layers,
        refiner.config.coarse_factor,
        rc.init.display(),
        frames.len(),
        cfg.crop.0,
        cfg.crop.1,
        cfg.batch,
        cfg.steps
    );
    let mut task = RefinerTask {
        refiner,
        varmap,
        frames,
        width,
        height,
        batch: cfg.batch,
        crop: cfg.crop,
        class_weights: rc.class_weights.clone(),
        init: rc.init.clone(),
        device,
    };
    train_loop(cfg, &mut task, &mut opt, &mut state, &vars, "train-refiner")?;
    let (last, _) = latest(&cfg.out)?.ok_or_else(|| {
        LabError::Options(format!("{}: no checkpoint was written", cfg.out.display()))
    })?;
    let out = cfg.out.join("model");
    if out.exists() {
        std::fs::remove_dir_all(&out).at(&out)?;
    }
    copy_model_folder(
        &last,
        &out,
        &["trainer_state.json", "optimizer.safetensors"],
    )?;
    println!(
        "trained {} steps in {:.0} s; model with its class refiner: {}",
        state.step,
        state.elapsed_s,
        out.display()
    );
    Ok(out)
}
