//! `didsee init-from-sd2`: turns a stock SD2 folder into a DidSee-shaped one.
//!
//! - conv_in grows from 4 to 12 input channels: the weight repeated 3 times and divided by 3
//!   (Marigold's rule, so the first forward pass sees the SD2 response), bias kept;
//! - a new class embedding (the task switcher) with PyTorch's default Linear initialisation;
//! - the scheduler switched to zero terminal SNR, trailing spacing, v-prediction;
//! - the empty-prompt embedding computed once with the SD2 text encoder, so the runtime needs
//!   neither tokenizer nor text encoder.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde_json::Value;

use crate::clip::{ClipTextConfig, ClipTextEncoder};
use crate::config::SchedulerConfig;
use crate::embeddings::TaskSwitcher;
use crate::error::{ModelError, Result};
use crate::folder::{read_json, read_tensors, EMBEDDING_TENSOR};

/// Which empty-prompt convention to store (they give different model outputs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PromptTokens {
    /// `[BOS, EOS]` (Marigold, Lotus).
    Two,
    /// `[BOS, EOS]` padded to the text encoder's context length with the pad id (E2E-FT).
    Full,
}

/// Token ids of the SD2 (OpenCLIP) tokenizer.
#[derive(Debug, Clone, Copy)]
pub struct TokenIds {
    pub bos: u32,
    pub eos: u32,
    pub pad: u32,
}

impl Default for TokenIds {
    fn default() -> Self {
        Self {
            bos: 49406,
            eos: 49407,
            pad: 0,
        }
    }
}

#[derive(Debug, Clone)]
pub struct ConversionReport {
    pub conv_in: (Vec<usize>, Vec<usize>),
    pub embedding_shape: Vec<usize>,
}

fn io(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| io(path, e))?;
    std::fs::write(path, text).map_err(|e| io(path, e))
}

fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to).map_err(|e| io(to, e))?;
    for entry in std::fs::read_dir(from).map_err(|e| io(from, e))? {
        let entry = entry.map_err(|e| io(from, e))?;
        if entry.path().is_file() {
            std::fs::copy(entry.path(), to.join(entry.file_name()))
                .map_err(|e| io(&entry.path(), e))?;
        }
    }
    Ok(())
}

/// Uniform values from a seeded xorshift (candle's CPU generator cannot be seeded).
struct SeededUniform(u64);

impl SeededUniform {
    fn tensor(&mut self, bound: f32, shape: &[usize], device: &Device) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| {
                self.0 ^= self.0 << 13;
                self.0 ^= self.0 >> 7;
                self.0 ^= self.0 << 17;
                let u = (self.0 >> 40) as f32 / (1u64 << 24) as f32;
                (2.0 * u - 1.0) * bound
            })
            .collect();
        Ok(Tensor::from_vec(v, shape, device)?)
    }

    /// PyTorch's `nn.Linear` default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for weight and bias.
    fn linear(&mut self, out: usize, fan_in: usize, device: &Device) -> Result<(Tensor, Tensor)> {
        let b = 1.0 / (fan_in as f32).sqrt();
        Ok((
            self.tensor(b, &[out, fan_in], device)?,
            self.tensor(b, &[out], device)?,
        ))
    }
}

pub fn init_from_sd2(
    sd2: &Path,
    out: &Path,
    tokens: PromptTokens,
    ids: TokenIds,
    seed: u64,
) -> Result<ConversionReport> {
    let device = Device::Cpu;
    let mut rng = SeededUniform(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
    let unet_cfg_path = sd2.join("unet/config.json");
    let mut unet_cfg: Value = read_json(&unet_cfg_path)?;
    let in_ch = unet_cfg["in_channels"].as_u64().unwrap_or(0) as usize;
    if in_ch != 4 {
        return Err(ModelError::File {
            path: unet_cfg_path,
            message: format!("in_channels is {in_ch}; a stock SD2 UNet has 4 (already converted?)"),
        });
    }
    if !unet_cfg["class_embed_type"].is_null() {
        return Err(ModelError::File {
            path: unet_cfg_path,
            message: "already has a class embedding".into(),
        });
    }
    let temb = unet_cfg["block_out_channels"][0].as_u64().unwrap_or(0) as usize * 4;
    unet_cfg["in_channels"] = 12.into();
    unet_cfg["class_embed_type"] = "projection".into();
    unet_cfg["projection_class_embeddings_input_dim"] = TaskSwitcher::DIM.into();

    let unet_weights_path = sd2.join("unet/diffusion_pytorch_model.safetensors");
    let mut w = read_tensors(&unet_weights_path, &device)?;
    let conv_in = w
        .remove("conv_in.weight")
        .ok_or_else(|| io(&unet_weights_path, "no tensor `conv_in.weight`"))?;
    let before = conv_in.dims().to_vec();
    let grown = (Tensor::cat(&[&conv_in, &conv_in, &conv_in], 1)? / 3.0)?;
    let after = grown.dims().to_vec();
    w.insert("conv_in.weight".into(), grown);
    let (w1, b1) = rng.linear(temb, TaskSwitcher::DIM, &device)?;
    let (w2, b2) = rng.linear(temb, temb, &device)?;
    w.insert("class_embedding.linear_1.weight".into(), w1);
    w.insert("class_embedding.linear_1.bias".into(), b1);
    w.insert("class_embedding.linear_2.weight".into(), w2);
    w.insert("class_embedding.linear_2.bias".into(), b2);

    // The text encoder runs once, here.
    let te_cfg: ClipTextConfig = read_json(&sd2.join("text_encoder/config.json"))?;
    let te_path = ["model.safetensors", "diffusion_pytorch_model.safetensors"]
        .iter()
        .map(|n| sd2.join("text_encoder").join(n))
        .find(|p| p.exists())
        .ok_or_else(|| io(&sd2.join("text_encoder/model.safetensors"), "missing"))?;
    let te_tensors = read_tensors(&te_path, &device)?;
    let prefixed = te_tensors.keys().any(|k| k.starts_with("text_model."));
    let context = te_cfg.max_position_embeddings;
    let vb = VarBuilder::from_tensors(te_tensors, DType::F32, &device);
    let vb = if prefixed { vb.pp("text_model") } else { vb };
    let encoder = ClipTextEncoder::new(vb, te_cfg)?;
    let mut token_ids = vec![ids.pad; context];
    token_ids[0] = ids.bos;
    token_ids[1] = ids.eos;
    let full = encoder.forward(&token_ids, &device)?;
    // Causal attention: the first two positions do not see the padding, so slicing the full
    // run is exactly the two-token run.
    let embedding = match tokens {
        PromptTokens::Full => full,
        PromptTokens::Two => full.narrow(1, 0, 2)?,
    };

    std::fs::create_dir_all(out.join("unet")).map_err(|e| io(out, e))?;
    write_json(&out.join("unet/config.json"), &unet_cfg)?;
    candle_core::safetensors::save(&w, out.join("unet/diffusion_pytorch_model.safetensors"))?;
    copy_dir(&sd2.join("vae"), &out.join("vae"))?;
    let mut sched: Value = read_json(&sd2.join("scheduler/scheduler_config.json"))?;
    sched["prediction_type"] = "v_prediction".into();
    sched["rescale_betas_zero_snr"] = true.into();
    sched["timestep_spacing"] = "trailing".into();
    // The pipeline steps with DDIM whatever scheduler the source folder names.
    sched["_class_name"] = "DDIMScheduler".into();
    let sched = SchedulerConfig::completed_json(&sched)?;
    std::fs::create_dir_all(out.join("scheduler")).map_err(|e| io(out, e))?;
    write_json(&out.join("scheduler/scheduler_config.json"), &sched)?;
    let embedding_shape = embedding.dims().to_vec();
    let mut e = HashMap::new();
    e.insert(EMBEDDING_TENSOR.to_string(), embedding);
    candle_core::safetensors::save(&e, out.join("empty_prompt_embedding.safetensors"))?;
    write_json(
        &out.join("didsee.json"),
        &serde_json::json!({
            "task_switcher": true,
            "cross_task_attention": true,
            "target_input": "zeros",
            "empty_prompt_embedding": "empty_prompt_embedding.safetensors",
            "empty_prompt_tokens": match tokens { PromptTokens::Two => 2, PromptTokens::Full => context },
            "default_range_m": [0.3, 1.5],
            "palette": [[0, 0, 0], [255, 0, 255], [0, 255, 0], [127, 255, 127]],
            "initialised_from": sd2.display().to_string(),
        }),
    )?;
    write_json(
        &out.join("model_index.json"),
        &serde_json::json!({"_class_name": "DidSeePipeline", "unet": ["diffusers", "UNet2DConditionModel"],
            "vae": ["diffusers", "AutoencoderKL"], "scheduler": ["diffusers", "DDIMScheduler"]}),
    )?;
    Ok(ConversionReport {
        conv_in: (before, after),
        embedding_shape,
    })
}
