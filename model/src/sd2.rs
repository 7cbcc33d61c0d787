//! The SD2 architecture in DidSee shape (12 input channels, task switcher), for benchmarks and
//! smoke tests with random weights: nothing needs downloading to measure the real cost.

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::attention::SelfAttentionMode;
use crate::config::{DidSeeConfig, SchedulerConfig, UNetConfig, VaeConfig};
use crate::error::Result;
use crate::pipeline::DidSee;
use crate::schedule::NoiseSchedule;
use crate::unet::UNet;
use crate::vae::Vae;

/// stabilityai/stable-diffusion-2 `unet/config.json` with DidSee's three changes.
pub const UNET_CONFIG: &str = r#"{
  "in_channels": 12, "out_channels": 4,
  "block_out_channels": [320, 640, 1280, 1280],
  "down_block_types": ["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
  "up_block_types": ["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
  "layers_per_block": 2, "attention_head_dim": [5, 10, 20, 20], "cross_attention_dim": 1024,
  "norm_num_groups": 32, "use_linear_projection": true, "flip_sin_to_cos": true, "freq_shift": 0,
  "class_embed_type": "projection", "projection_class_embeddings_input_dim": 4
}"#;

/// stabilityai/stable-diffusion-2 `vae/config.json`.
pub const VAE_CONFIG: &str = r#"{
  "in_channels": 3, "out_channels": 3, "latent_channels": 4, "layers_per_block": 2,
  "block_out_channels": [128, 256, 512, 512], "norm_num_groups": 32,
  "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D"],
  "up_block_types": ["UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D"]
}"#;

/// DidSee's scheduler: zero terminal SNR, trailing, v-prediction.
/// Every key is spelled out: an absent one means diffusers' default (`clip_sample: true`
/// would clamp the latents).
pub const SCHEDULER_CONFIG: &str = r#"{
  "_class_name": "DDIMScheduler",
  "num_train_timesteps": 1000, "beta_schedule": "scaled_linear", "beta_start": 0.00085,
  "beta_end": 0.012, "trained_betas": null, "prediction_type": "v_prediction",
  "rescale_betas_zero_snr": true, "timestep_spacing": "trailing", "steps_offset": 1,
  "set_alpha_to_one": false, "clip_sample": false, "clip_sample_range": 1.0,
  "thresholding": false, "dynamic_thresholding_ratio": 0.995, "sample_max_value": 1.0
}"#;

fn parse<T: serde::de::DeserializeOwned>(s: &str) -> Result<T> {
    serde_json::from_str(s)
        .map_err(|e| crate::ModelError::Invalid(format!("built-in SD2 config: {e}")))
}

/// A model with these configs and random weights (candle's default initialisers).
pub fn random(
    unet_config: UNetConfig,
    vae_config: VaeConfig,
    scheduler: SchedulerConfig,
    device: &Device,
) -> Result<DidSee> {
    // The VarMap creates the weights as `Var`s; a model built on Vars records the autograd graph
    // of every forward pass and so keeps every activation alive (tens of GB for SD2 at
    // 320x240). Build once to initialise, then again on plain, detached tensors, as a model
    // loaded from files is.
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
    UNet::new(
        vb.pp("unet"),
        unet_config.clone(),
        SelfAttentionMode::CrossTask,
    )?;
    Vae::new(vb.pp("vae"), vae_config.clone())?;
    let tensors: std::collections::HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .map_err(|_| crate::ModelError::Invalid("weight map lock poisoned".into()))?
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    drop(varmap);
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    let cross_dim = unet_config.cross_attention_dim;
    let unet = UNet::new(vb.pp("unet"), unet_config, SelfAttentionMode::CrossTask)?;
    let vae = Vae::new(vb.pp("vae"), vae_config)?;
    let embedding = (Tensor::randn(0f32, 1f32, (1, 2, cross_dim), device)? * 0.5)?;
    DidSee::from_parts(
        unet,
        vae,
        NoiseSchedule::from_config(&scheduler)?,
        DidSeeConfig::default(),
        embedding,
        1,
    )
}

/// The full SD2-size DidSee with random weights.
pub fn random_sd2(device: &Device) -> Result<DidSee> {
    random(
        parse(UNET_CONFIG)?,
        parse(VAE_CONFIG)?,
        parse(SCHEDULER_CONFIG)?,
        device,
    )
}
