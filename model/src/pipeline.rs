//! The DidSee inference pipeline: normalise, encode, one batched UNet call for both tasks
//! (single step at t = T-1 by default, x0 = -v under zero terminal SNR), decode.

use std::path::Path;
use std::time::{Duration, Instant};

use candle_core::{DType, Device, Tensor};

use crate::precision::Precision;
use candle_nn::{VarBuilder, VarMap};

use crate::attention::SelfAttentionMode;
use crate::class_refiner::{ClassRefiner, ClassRefinerConfig};
use crate::config::{
    DepthInput, DidSeeConfig, SchedulerConfig, TargetInput, UNetConfig, VaeConfig,
};
use crate::embeddings::TaskSwitcher;
use crate::error::{ModelError, Result};
use crate::folder::ModelSource;
use crate::schedule::NoiseSchedule;
use crate::unet::UNet;
use crate::vae::Vae;

/// One frame for the model. Depth must be hole-free (fill first: the paper's preprocessing).
#[derive(Debug, Clone, Copy)]
pub struct FrameInput<'a> {
    pub width: usize,
    pub height: usize,
    /// H*W*3, RGB order.
    pub rgb: &'a [u8],
    /// H*W metres, every value finite (values outside the range are clipped).
    pub depth_m: &'a [f32],
    /// H*W: whether the sensor measured each pixel's depth (`false`: the fill made it up).
    /// Read by models whose `depth_input` is `validity_channel`; `None` means every pixel
    /// was measured.
    pub measured: Option<&'a [bool]>,
    /// [min, max] metres the depth is normalised into.
    pub range_m: [f32; 2],
}

#[derive(Debug, Clone, Default)]
pub struct FrameOutput {
    pub depth_m: Vec<f32>,
    /// Class index per pixel, when asked for: the class refiner's where the folder has one,
    /// else the nearest palette colour.
    pub class_map: Option<Vec<u8>>,
    /// The decoded semantic image, [3, H, W] in [-1, 1], when asked for.
    pub semantic_rgb: Option<Vec<f32>>,
}

/// Where the frame lies inside the padded images of [`DidSee::pad_frames`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    pub top: usize,
    pub left: usize,
    pub height: usize,
    pub width: usize,
}

impl Placement {
    /// The frame's pixels of padded images `[B, C, H', W']`.
    pub fn crop(&self, padded: &Tensor) -> Result<Tensor> {
        Ok(padded
            .narrow(2, self.top, self.height)?
            .narrow(3, self.left, self.width)?)
    }
}

/// Time per stage of one `predict` call.
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimes {
    pub preprocess: Duration,
    pub encode: Duration,
    pub unet: Duration,
    pub decode: Duration,
    /// The class refiner (zero without one, or without the class map).
    pub classes: Duration,
}

/// Overrides for the ablation: step count and schedule.
#[derive(Debug, Clone, Default)]
pub struct LoadOptions {
    /// Inference steps (default 1).
    pub steps: Option<usize>,
    /// Force the zero-terminal-SNR rescale on or off (default: the scheduler config's value).
    pub zero_snr: Option<bool>,
    /// Without the semantic enhancer: no task switcher (a checkpoint's class embedding is
    /// left out) and per-sample self-attention, the depth task only (the ablation's rows
    /// before "+ semantic enhancer").
    pub depth_only: bool,
}

pub struct DidSee {
    pub unet: UNet,
    pub vae: Vae,
    pub schedule: NoiseSchedule,
    pub config: DidSeeConfig,
    /// Reads the class map off the decoded semantic image and the frame
    /// (`class_refiner/`; see [`crate::class_refiner`]). `None`: the nearest palette colour.
    pub class_refiner: Option<ClassRefiner>,
    embedding: Tensor,
    /// The VAE's weights as loaded (shared with its layers), for checks that they stay frozen.
    vae_weights: std::collections::HashMap<String, Tensor>,
    steps: usize,
    device: Device,
    /// The precision of the matrix products ([`crate::precision`]); f32 unless set.
    precision: Precision,
}

impl DidSee {
    /// Loads a model folder (see [`crate::folder`]).
    pub fn load(dir: &Path, device: &Device, options: &LoadOptions) -> Result<Self> {
        Self::load_from(ModelSource::Dir(dir), device, options, None)
    }

    /// Loads a model from a folder or from embedded files. With `trainable_unet`, the UNet's
    /// weights become `Var`s of that map (for training) instead of plain tensors.
    pub fn load_from(
        src: ModelSource<'_>,
        device: &Device,
        options: &LoadOptions,
        trainable_unet: Option<&VarMap>,
    ) -> Result<Self> {
        let mut unet_config: UNetConfig = src.json("unet/config.json")?;
        let vae_config: VaeConfig = src.json("vae/config.json")?;
        let mut sched_config: SchedulerConfig = src.json("scheduler/scheduler_config.json")?;
        let sched_keys: serde_json::Value = src.json("scheduler/scheduler_config.json")?;
        if sched_keys.get("clip_sample").is_none() {
            // diffusers' default, and so ours; DidSee checkpoints say false.
            tracing::warn!(
                file = %src.label("scheduler/scheduler_config.json").display(),
                "no clip_sample: x0 is clamped to [-1, 1] as diffusers does; add \"clip_sample\": false for a DidSee checkpoint"
            );
        }
        if let Some(z) = options.zero_snr {
            sched_config.rescale_betas_zero_snr = z;
        }
        let didsee_path = src.label("didsee.json");
        let mut config: DidSeeConfig = if src.exists("didsee.json") {
            src.json("didsee.json")?
        } else {
            DidSeeConfig::default()
        };
        if options.depth_only {
            unet_config.class_embed_type = None;
            unet_config.projection_class_embeddings_input_dim = None;
            config.task_switcher = false;
            config.cross_task_attention = false;
        }
        if config.palette.is_empty() || config.palette.len() > 256 {
            return Err(ModelError::File {
                path: didsee_path,
                message: format!("palette: {} colours, allowed 1..=256", config.palette.len()),
            });
        }
        if let Some(m) = config.pad_multiple_px {
            let factor = vae_config.downsampling_factor();
            if m == 0 || !m.is_multiple_of(factor) {
                return Err(ModelError::File {
                    path: didsee_path,
                    message: format!(
                        "pad_multiple_px: {m}, allowed a positive multiple of the VAE's downsampling factor {factor}"
                    ),
                });
            }
        }
        if let Some(c) = config.context_pad_px {
            let factor = vae_config.downsampling_factor();
            if !c.is_multiple_of(factor) {
                return Err(ModelError::File {
                    path: didsee_path,
                    message: format!(
                        "context_pad_px: {c}, allowed a multiple of the VAE's downsampling factor {factor} (0 for none)"
                    ),
                });
            }
        }
        let mode = if config.cross_task_attention {
            SelfAttentionMode::CrossTask
        } else {
            SelfAttentionMode::PerSample
        };
        let unet_file = src.weights_file("unet")?;
        let mut unet_tensors = src.tensors(&unet_file, device)?;
        if options.depth_only {
            unet_tensors.retain(|name, _| !name.starts_with("class_embedding."));
        }
        let unet = match trainable_unet {
            None => UNet::new(
                VarBuilder::from_tensors(unet_tensors, DType::F32, device),
                unet_config,
                mode,
            )?,
            Some(varmap) => {
                let unet = UNet::new(
                    VarBuilder::from_varmap(varmap, DType::F32, device),
                    unet_config,
                    mode,
                )?;
                set_vars(varmap, &unet_tensors, &src.label(&unet_file))?;
                unet
            }
        };
        if config.task_switcher != unet.has_task_switcher() {
            return Err(ModelError::Invalid(format!(
                "{}: task_switcher is {} but unet/config.json {} a class embedding",
                didsee_path.display(),
                config.task_switcher,
                if unet.has_task_switcher() {
                    "has"
                } else {
                    "has no"
                }
            )));
        }
        let vae_tensors = src.tensors(&src.weights_file("vae")?, device)?;
        let vae = Vae::new(
            VarBuilder::from_tensors(vae_tensors.clone(), DType::F32, device),
            vae_config,
        )?;
        if unet.config.in_channels != 3 * vae.config.latent_channels {
            return Err(ModelError::Invalid(format!(
                "unet/config.json: in_channels {} but a DidSee UNet takes rgb, depth and target latents: 3 x {} (run `didsee init-from-sd2` on a stock SD2 folder)",
                unet.config.in_channels, vae.config.latent_channels
            )));
        }
        let embedding = src.embedding(
            &config.empty_prompt_embedding,
            unet.config.cross_attention_dim,
            device,
        )?;
        let schedule = NoiseSchedule::from_config(&sched_config)?;
        let mut model = Self::from_parts(
            unet,
            vae,
            schedule,
            config,
            embedding,
            options.steps.unwrap_or(1),
        )?;
        model.vae_weights = vae_tensors;
        model.class_refiner = load_class_refiner(&src, &model.config, device)?;
        Ok(model)
    }

    /// The empty-prompt embedding for a batch of `n`: the cross-attention context.
    pub fn context(&self, n: usize) -> Result<Tensor> {
        Ok(self.embedding.repeat((n, 1, 1))?)
    }

    /// Assembles a model from loaded parts (random-weight benchmarks, training).
    pub fn from_parts(
        unet: UNet,
        vae: Vae,
        schedule: NoiseSchedule,
        config: DidSeeConfig,
        embedding: Tensor,
        steps: usize,
    ) -> Result<Self> {
        schedule.timesteps(steps)?;
        let device = embedding.device().clone();
        Ok(Self {
            unet,
            vae,
            schedule,
            config,
            class_refiner: None,
            embedding,
            vae_weights: Default::default(),
            steps,
            device,
            precision: Precision::F32,
        })
    }

    /// The weights training must not change: `vae.*` as loaded, and `empty_prompt_embedding`.
    pub fn frozen_tensors(&self) -> std::collections::HashMap<String, Tensor> {
        let mut t: std::collections::HashMap<String, Tensor> = self
            .vae_weights
            .iter()
            .map(|(k, v)| (format!("vae.{k}"), v.clone()))
            .collect();
        t.insert(
            crate::folder::EMBEDDING_TENSOR.into(),
            self.embedding.clone(),
        );
        t
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Runs the matrix products of every prediction in `precision`. bf16 needs a CPU with
    /// AVX512-BF16 and the CPU device; the error says why it cannot be had.
    pub fn set_precision(&mut self, precision: Precision) -> Result<()> {
        if precision == Precision::Bf16 {
            if !self.device.is_cpu() {
                return Err(ModelError::Invalid(
                    "bf16 runs on the CPU only (this model is on a GPU); allowed there: f32".into(),
                ));
            }
            if !crate::bf16::native_bf16() {
                return Err(crate::bf16::Bf16Error::NoNativeBf16.into());
            }
        }
        self.precision = precision;
        Ok(())
    }

    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// Makes `interrupt` stop a running [`DidSee::predict`] (with [`ModelError::Interrupted`])
    /// between its stages, images and UNet blocks once another thread raises it.
    pub fn set_interrupt(&mut self, interrupt: crate::Interrupt) {
        self.vae.interrupt = interrupt.clone();
        self.unet.interrupt = interrupt;
    }

    /// Inputs are padded to multiples of this many pixels (and cropped back).
    pub fn size_multiple(&self) -> usize {
        let factor = self.vae.config.downsampling_factor();
        match self.config.pad_multiple_px {
            Some(m) if m > 0 && m.is_multiple_of(factor) => m,
            _ => factor,
        }
    }

    /// Images `[B, C, H, W]` padded (edge pixels replicated) into what the model sees: the
    /// context border of `didsee.json` on every side, then up to the size multiple.
    pub fn pad_frames(&self, images: &Tensor) -> Result<(Tensor, Placement)> {
        let (_, _, h, w) = images.dims4()?;
        let c = self.config.context_pad_px.unwrap_or(0);
        let m = self.size_multiple();
        let (ph, pw) = ((h + 2 * c).div_ceil(m) * m, (w + 2 * c).div_ceil(m) * m);
        let padded = images
            .pad_with_same(2, c, ph - h - c)?
            .pad_with_same(3, c, pw - w - c)?;
        Ok((
            padded,
            Placement {
                top: c,
                left: c,
                height: h,
                width: w,
            },
        ))
    }

    /// Completes a batch of frames of one size in one UNet call.
    pub fn predict(
        &self,
        frames: &[FrameInput<'_>],
        want_semantic: bool,
    ) -> Result<(Vec<FrameOutput>, StageTimes)> {
        let mut times = StageTimes::default();
        let Some(first) = frames.first() else {
            return Ok((Vec::new(), times));
        };
        let (w, h) = (first.width, first.height);
        let n = frames.len();
        let run = self.run(frames, want_semantic, &mut times)?;
        let t3 = Instant::now();
        let depth_n = run
            .decoded
            .narrow(0, 0, n)?
            .mean(1)?
            .clamp(-1f32, 1f32)?
            .flatten_from(1)?
            .to_vec2::<f32>()?;
        let (semantic, classes) = if run.decoded.dim(0)? > n {
            let semantic = run.decoded.narrow(0, n, n)?;
            let t4 = Instant::now();
            let classes = match &self.class_refiner {
                Some(refiner) => Some(refiner.class_map(&run.class_features()?)?),
                None => None,
            };
            times.classes = t4.elapsed();
            // Clamped as diffusers clamps a decoded image before reading it.
            let semantic = semantic
                .clamp(-1f32, 1f32)?
                .flatten_from(1)?
                .to_vec2::<f32>()?;
            (Some(semantic), classes)
        } else {
            (None, None)
        };
        let mut out = Vec::with_capacity(n);
        for (i, f) in frames.iter().enumerate() {
            let [lo, hi] = f.range_m;
            let depth_m = depth_n[i]
                .iter()
                .map(|&v| (v + 1.0) * 0.5 * (hi - lo) + lo)
                .collect();
            let (class_map, semantic_rgb) = match &semantic {
                Some(s) => {
                    let map = match &classes {
                        Some(c) => c[i].clone(),
                        None => self.nearest_palette(&s[i], w * h),
                    };
                    (Some(map), Some(s[i].clone()))
                }
                None => (None, None),
            };
            out.push(FrameOutput {
                depth_m,
                class_map,
                semantic_rgb,
            });
        }
        times.decode += t3.elapsed().saturating_sub(times.classes);
        Ok((out, times))
    }

    /// The class refiner's input for a batch of frames, `[n, INPUT_CHANNELS, H, W]` (what
    /// training the refiner learns from); needs the task switcher.
    pub fn class_features(&self, frames: &[FrameInput<'_>]) -> Result<Tensor> {
        if self.tasks() != 2 {
            return Err(ModelError::Invalid(
                "a class map needs the task switcher (this model has none)".into(),
            ));
        }
        let mut times = StageTimes::default();
        self.run(frames, true, &mut times)?.class_features()
    }

    /// Preprocess, encode, denoise and decode: the frames' own pixels of the model's input
    /// images and of its decoded outputs.
    fn run(
        &self,
        frames: &[FrameInput<'_>],
        want_semantic: bool,
        times: &mut StageTimes,
    ) -> Result<Run> {
        crate::precision::scoped(self.precision, || {
            self.run_in_precision(frames, want_semantic, times)
        })
    }

    fn run_in_precision(
        &self,
        frames: &[FrameInput<'_>],
        want_semantic: bool,
        times: &mut StageTimes,
    ) -> Result<Run> {
        let first = frames
            .first()
            .ok_or_else(|| ModelError::Invalid("an empty batch".into()))?;
        let (w, h) = (first.width, first.height);
        let n = frames.len();
        let t0 = Instant::now();
        let mut rgb = Vec::with_capacity(n * 3 * w * h);
        let mut depth = Vec::with_capacity(n * 3 * w * h);
        for f in frames {
            check_frame(f, w, h)?;
            for c in 0..3 {
                rgb.extend((0..w * h).map(|i| f.rgb[3 * i + c] as f32 / 255.0 * 2.0 - 1.0));
            }
            extend_depth_image(&mut depth, f, self.config.depth_input);
        }
        let images = Tensor::cat(
            &[
                Tensor::from_vec(rgb, (n, 3, h, w), &self.device)?,
                Tensor::from_vec(depth, (n, 3, h, w), &self.device)?,
            ],
            0,
        )?;
        let (padded, placement) = self.pad_frames(&images)?;
        times.preprocess = t0.elapsed();

        let t1 = Instant::now();
        let latents = self.encode(&padded)?;
        let (z_rgb, z_depth) = (latents.narrow(0, 0, n)?, latents.narrow(0, n, n)?);
        times.encode = t1.elapsed();

        let t2 = Instant::now();
        let x0 = self.denoise(&z_rgb, &z_depth)?;
        times.unet = t2.elapsed();

        let t3 = Instant::now();
        let decode_n = if want_semantic && self.tasks() == 2 {
            2 * n
        } else {
            n
        };
        let decoded = self.decode(&x0.narrow(0, 0, decode_n)?)?;
        let decoded = placement.crop(&decoded)?.contiguous()?;
        times.decode = t3.elapsed();
        Ok(Run { images, decoded })
    }

    /// How many task halves one UNet batch holds (2 with the task switcher: depth, semantic).
    pub fn tasks(&self) -> usize {
        if self.unet.has_task_switcher() {
            2
        } else {
            1
        }
    }

    /// UNet-scaled latents of images [B, 3, H, W] in [-1, 1] (posterior mean x scaling).
    pub fn encode(&self, images: &Tensor) -> Result<Tensor> {
        // One image at a time through the VAE: its full-resolution activations are the largest
        // tensors of the pipeline, so the peak stays flat in the batch size; the UNet (small
        // latents, most of the per-call overhead) stays batched.
        Ok((per_image(images, |x| self.vae.encode_mean(x))? * self.vae.config.scaling_factor)?)
    }

    /// Images [B, 3, H, W] from UNet-scaled latents.
    pub fn decode(&self, latents: &Tensor) -> Result<Tensor> {
        let unscaled = (latents / self.vae.config.scaling_factor)?;
        per_image(&unscaled, |z| self.vae.decode(z))
    }

    /// The predicted clean latents x0 of both tasks, `[tasks * n, C, h, w]` (depth half first),
    /// from the scaled rgb and depth latents of `n` frames: the configured number of steps,
    /// one by default (t = T-1, where zero terminal SNR makes x0 = -v).
    pub fn denoise(&self, z_rgb: &Tensor, z_depth: &Tensor) -> Result<Tensor> {
        let n = z_rgb.dim(0)?;
        let tasks = self.tasks();
        let z_target = match self.config.target_input {
            TargetInput::Zeros => z_rgb.zeros_like()?,
            TargetInput::Noise => seeded_noise(z_rgb.dims(), &self.device)?,
        };
        let cond = Tensor::cat(&[&z_rgb, &z_depth], 1)?;
        let cond = Tensor::cat(&vec![&cond; tasks], 0)?;
        let labels = if tasks == 2 {
            Some(TaskSwitcher::batch_labels(n, &self.device)?)
        } else {
            None
        };
        let context = self.embedding.repeat((tasks * n, 1, 1))?;
        let mut z_t = Tensor::cat(&vec![&z_target; tasks], 0)?;
        let timesteps = self.schedule.timesteps(self.steps)?;
        let mut x0 = z_t.clone();
        for &t in &timesteps {
            let input = Tensor::cat(&[&cond, &z_t], 1)?;
            let tt = Tensor::full(t as f32, tasks * n, &self.device)?;
            let v = self.unet.forward(&input, &tt, labels.as_ref(), &context)?;
            let (a, b) = self.schedule.coefficients(t);
            // v-prediction: x0 = sqrt(ab) z_t - sqrt(1-ab) v (= -v at t = T-1 with zero SNR).
            x0 = ((&z_t * a)? - (&v * b)?)?;
            let eps = ((&v * a)? + (&z_t * b)?)?;
            // diffusers clips x0 after deriving eps from the unclipped one.
            if let Some(r) = self.schedule.clip_x0 {
                x0 = x0.clamp(-r, r)?;
            }
            let (_, ab_prev) = self.schedule.previous(t, self.steps);
            z_t = ((&x0 * ab_prev.sqrt())? + (eps * (1.0 - ab_prev).sqrt())?)?;
        }
        Ok(x0)
    }

    /// Class of each pixel of a decoded [3, H*W] image: the nearest palette colour.
    pub fn nearest_palette(&self, chw: &[f32], pixels: usize) -> Vec<u8> {
        let palette: Vec<[f32; 3]> = self
            .config
            .palette
            .iter()
            .map(|c| c.map(|v| v as f32 / 255.0 * 2.0 - 1.0))
            .collect();
        (0..pixels)
            .map(|i| {
                let px = [chw[i], chw[pixels + i], chw[2 * pixels + i]];
                let mut best = (0u8, f32::INFINITY);
                for (k, c) in palette.iter().enumerate() {
                    let d: f32 = (0..3).map(|j| (px[j] - c[j]).powi(2)).sum();
                    if d < best.1 {
                        best = (k as u8, d);
                    }
                }
                best.0
            })
            .collect()
    }
}

/// What [`DidSee::run`] produced for `n` frames.
struct Run {
    /// `[2n, 3, H, W]`: the RGB images, then the depth images, in [-1, 1].
    images: Tensor,
    /// `[n or 2n, 3, H, W]`: the decoded depth images, then (when asked for) the semantic ones.
    decoded: Tensor,
}

impl Run {
    fn class_features(&self) -> Result<Tensor> {
        let n = self.images.dim(0)? / 2;
        if self.decoded.dim(0)? != 2 * n {
            return Err(ModelError::Invalid(
                "class features need the decoded semantic images".into(),
            ));
        }
        ClassRefiner::features(
            &self.decoded.narrow(0, n, n)?,
            &self.decoded.narrow(0, 0, n)?,
            &self.images.narrow(0, 0, n)?,
            &self.images.narrow(0, n, n)?,
        )
    }
}

/// `class_refiner/` of a model folder, if it has one, checked against the palette.
fn load_class_refiner(
    src: &ModelSource<'_>,
    config: &DidSeeConfig,
    device: &Device,
) -> Result<Option<ClassRefiner>> {
    const CONFIG: &str = "class_refiner/config.json";
    if !src.exists(CONFIG) {
        return Ok(None);
    }
    let refiner_config: ClassRefinerConfig = src.json(CONFIG)?;
    if refiner_config.num_classes != config.palette.len() {
        return Err(ModelError::File {
            path: src.label(CONFIG),
            message: format!(
                "num_classes: {}, but didsee.json's palette has {} colours (they must match)",
                refiner_config.num_classes,
                config.palette.len()
            ),
        });
    }
    let file = src.weights_file("class_refiner")?;
    let tensors = src.tensors(&file, device)?;
    let varmap = VarMap::new();
    let refiner = ClassRefiner::new(
        VarBuilder::from_varmap(&varmap, DType::F32, device),
        refiner_config,
    )
    .map_err(|e| ModelError::File {
        path: src.label(CONFIG),
        message: e.to_string(),
    })?;
    // The Vars only check the file's names and shapes (set_vars refuses extras too);
    // inference reads plain tensors, so the convolutions take the inference kernels.
    set_vars(&varmap, &tensors, &src.label(&file))?;
    Ok(Some(ClassRefiner::new(
        VarBuilder::from_tensors(tensors, DType::F32, device),
        refiner.config,
    )?))
}

/// Copies loaded weights into the Vars a VarMap-built module created, refusing any name the
/// file lacks or holds in another shape, or holds that the module does not use.
fn set_vars(
    varmap: &VarMap,
    tensors: &std::collections::HashMap<String, Tensor>,
    file: &Path,
) -> Result<()> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::Invalid("weight map lock poisoned".into()))?;
    for (name, var) in data.iter() {
        let t = tensors.get(name).ok_or_else(|| ModelError::File {
            path: file.to_path_buf(),
            message: format!("missing tensor `{name}`"),
        })?;
        if t.dims() != var.dims() {
            return Err(ModelError::File {
                path: file.to_path_buf(),
                message: format!(
                    "`{name}` has shape {:?}, expected {:?}",
                    t.dims(),
                    var.dims()
                ),
            });
        }
        var.set(t)?;
    }
    if let Some(extra) = tensors.keys().find(|k| !data.contains_key(*k)) {
        return Err(ModelError::File {
            path: file.to_path_buf(),
            message: format!("tensor `{extra}` is not part of this architecture"),
        });
    }
    Ok(())
}

/// Applies `f` to each sample of the batch separately and stacks the results.
fn per_image(batch: &Tensor, f: impl Fn(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    let parts = (0..batch.dim(0)?)
        .map(|i| f(&batch.narrow(0, i, 1)?))
        .collect::<Result<Vec<_>>>()?;
    Ok(Tensor::cat(&parts, 0)?)
}

/// Appends the three channels of the image the VAE encodes for `f`'s depth: the depth
/// normalised by the frame's range into [-1, 1], laid out as `layout` says.
fn extend_depth_image(out: &mut Vec<f32>, f: &FrameInput<'_>, layout: DepthInput) {
    let [lo, hi] = f.range_m;
    let norm: Vec<f32> = f
        .depth_m
        .iter()
        .map(|&d| 2.0 * (d.clamp(lo, hi) - lo) / (hi - lo) - 1.0)
        .collect();
    out.extend_from_slice(&norm);
    out.extend_from_slice(&norm);
    let measured = |i: usize| f.measured.is_none_or(|m| m[i]);
    out.extend(
        norm.iter()
            .enumerate()
            .map(|(i, &d)| layout.third_channel(measured(i), d)),
    );
}

fn check_frame(f: &FrameInput<'_>, w: usize, h: usize) -> Result<()> {
    if (f.width, f.height) != (w, h) {
        return Err(ModelError::Invalid(format!(
            "a batch must have one size: {}x{} after {w}x{h}",
            f.width, f.height
        )));
    }
    if f.rgb.len() != w * h * 3 || f.depth_m.len() != w * h {
        return Err(ModelError::Invalid(format!(
            "frame buffers: rgb {} and depth {} values for {w}x{h}",
            f.rgb.len(),
            f.depth_m.len()
        )));
    }
    let [lo, hi] = f.range_m;
    if !(lo.is_finite() && hi.is_finite() && lo < hi) {
        return Err(ModelError::Invalid(format!(
            "range_m: [{lo}, {hi}] must be finite with min < max"
        )));
    }
    if let Some(m) = f.measured {
        if m.len() != w * h {
            return Err(ModelError::Invalid(format!(
                "measured: {} values for {w}x{h}",
                m.len()
            )));
        }
    }
    let missing = f.depth_m.iter().filter(|d| !d.is_finite()).count();
    if missing > 0 {
        return Err(ModelError::Invalid(format!(
            "depth_m: {missing} pixels are missing; fill holes before the model (as its training did)"
        )));
    }
    Ok(())
}

/// Deterministic N(0, 1) noise (for models trained with noise as the target input).
fn seeded_noise(dims: &[usize], device: &Device) -> Result<Tensor> {
    let n: usize = dims.iter().product();
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut uniform = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let v: Vec<f32> = (0..n)
        .map(|_| {
            let (u1, u2) = (uniform(), uniform());
            ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
        })
        .collect();
    Ok(Tensor::from_vec(v, dims, device)?.to_dtype(DType::F32)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame<'a>(depth_m: &'a [f32], measured: Option<&'a [bool]>) -> FrameInput<'a> {
        FrameInput {
            width: depth_m.len(),
            height: 1,
            rgb: &[],
            depth_m,
            measured,
            range_m: [0.5, 1.5],
        }
    }

    #[test]
    fn the_validity_channel_marks_the_pixels_the_fill_made_up() {
        let depth = [0.5, 1.0, 1.5, 2.0];
        let measured = [true, false, true, false];
        let mut image = Vec::new();
        extend_depth_image(
            &mut image,
            &frame(&depth, Some(&measured)),
            DepthInput::ValidityChannel,
        );
        let norm = [-1.0, 0.0, 1.0, 1.0];
        assert_eq!(image[..4], norm);
        assert_eq!(image[4..8], norm);
        assert_eq!(image[8..], [1.0, -1.0, 1.0, -1.0]);

        // No mask: every pixel counts as measured.
        image.clear();
        extend_depth_image(
            &mut image,
            &frame(&depth, None),
            DepthInput::ValidityChannel,
        );
        assert_eq!(image[8..], [1.0; 4]);
    }

    #[test]
    fn replicated_depth_ignores_the_mask() {
        let depth = [0.5, 1.0];
        let mut image = Vec::new();
        extend_depth_image(
            &mut image,
            &frame(&depth, Some(&[false, false])),
            DepthInput::Replicated,
        );
        assert_eq!(image, [-1.0, 0.0, -1.0, 0.0, -1.0, 0.0]);
    }

    #[test]
    fn didsee_json_names_the_depth_input() {
        let c: DidSeeConfig =
            serde_json::from_str(r#"{"depth_input": "validity_channel"}"#).expect("valid config");
        assert_eq!(c.depth_input, DepthInput::ValidityChannel);
        let c: DidSeeConfig = serde_json::from_str("{}").expect("valid config");
        assert_eq!(c.depth_input, DepthInput::Replicated);
        let e = serde_json::from_str::<DidSeeConfig>(r#"{"depth_input": "mask"}"#)
            .expect_err("unknown layout");
        assert!(e.to_string().contains("validity_channel"), "{e}");
    }
}
