//! The small DidSee the project trains itself (the embedded default model): the same
//! architecture as SD2-DidSee (12-channel UNet with task switcher and cross-task attention,
//! AutoencoderKL, zero-SNR v-prediction), at a size a 2-core CPU serves at 320x240.
//!
//! The sizes come from the latency budget at 320x240 on 2 cores (`didsee bench model`;
//! docs/measurements.md): attention runs at 1/16 and 1/32 of the image only (at 1/8, with
//! 1280 tokens and 2560 cross-task keys, it cost more than the rest of the UNet together), and
//! the VAE's full-resolution level has 4 channels (wider, it dominated a request).

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde_json::json;

use crate::attention::SelfAttentionMode;
use crate::config::{DidSeeConfig, SchedulerConfig, UNetConfig, VaeConfig};
use crate::error::{ModelError, Result};
use crate::folder::{ModelSource, EMBEDDING_TENSOR};
use crate::unet::UNet;

pub const UNET_CONFIG: &str = r#"{
  "in_channels": 12, "out_channels": 4,
  "block_out_channels": [32, 64, 64],
  "down_block_types": ["DownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D"],
  "up_block_types": ["CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "UpBlock2D"],
  "layers_per_block": 1, "attention_head_dim": [2, 4, 4], "cross_attention_dim": 32,
  "norm_num_groups": 8, "use_linear_projection": true, "flip_sin_to_cos": true, "freq_shift": 0,
  "class_embed_type": "projection", "projection_class_embeddings_input_dim": 4
}"#;

pub const VAE_CONFIG: &str = r#"{
  "in_channels": 3, "out_channels": 3, "latent_channels": 4, "layers_per_block": 1,
  "block_out_channels": [4, 8, 16, 32], "norm_num_groups": 4,
  "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D"],
  "up_block_types": ["UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D", "UpDecoderBlock2D"]
}"#;

/// DidSee's scheduler (identical to the SD2-size one).
pub const SCHEDULER_CONFIG: &str = crate::sd2::SCHEDULER_CONFIG;

/// Class colours of the small model: four evenly spaced grey levels (background black,
/// diffuse, transparent, specular white). Its autoencoder has 4 channels at full resolution
/// and carries brightness far better than hue: the embedded VAE's round trip of class maps
/// painted in primaries (magenta, green, yellow) keeps almost nothing of the small object
/// regions, in grey levels it keeps most (docs/measurements.md).
pub const PALETTE: [[u8; 3]; 4] = [[0, 0, 0], [85, 85, 85], [170, 170, 170], [255, 255, 255]];

fn parse<T: serde::de::DeserializeOwned>(s: &str) -> Result<T> {
    serde_json::from_str(s).map_err(|e| ModelError::Invalid(format!("built-in small config: {e}")))
}

pub fn vae_config() -> Result<VaeConfig> {
    parse(VAE_CONFIG)
}

pub fn unet_config() -> Result<UNetConfig> {
    parse(UNET_CONFIG)
}

fn unet_config_levels(text: &str) -> Result<usize> {
    let c: UNetConfig = parse(text)?;
    Ok(c.block_out_channels.len().max(1))
}

fn io(path: &Path, e: impl std::fmt::Display) -> ModelError {
    ModelError::File {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(parent) = path.parent() {
        std::fs::create_dir_all(parent).map_err(|e| io(parent, e))?;
    }
    std::fs::write(path, bytes).map_err(|e| io(path, e))
}

fn pretty(v: &impl serde::Serialize) -> Result<Vec<u8>> {
    serde_json::to_vec_pretty(v).map_err(|e| ModelError::Invalid(format!("json: {e}")))
}

/// Writes a trainable starting point: the trained autoencoder from `vae` (a folder with
/// `vae/`), a freshly initialised small UNet, the zero-SNR scheduler, `didsee.json` with
/// `range_m`, and a fixed pseudo-random "empty prompt" embedding (no text encoder exists at
/// this size; the UNet learns against whatever constant it is given).
pub fn init_folder(
    vae: &Path,
    unet_json: Option<&str>,
    out: &Path,
    range_m: [f32; 2],
    seed: u64,
) -> Result<()> {
    let device = Device::Cpu;
    let src = ModelSource::Dir(vae);
    let vae_config: VaeConfig = src.json("vae/config.json")?;
    let vae_weights = src.read(&src.weights_file("vae")?)?;
    let unet_text = unet_json.unwrap_or(UNET_CONFIG);
    let unet_config: UNetConfig = parse(unet_text)?;
    if unet_config.in_channels != 3 * vae_config.latent_channels {
        return Err(ModelError::Invalid(format!(
            "{}: latent_channels {} does not fit the small UNet's in_channels {}",
            src.label("vae/config.json").display(),
            vae_config.latent_channels,
            unet_config.in_channels
        )));
    }
    let varmap = VarMap::new();
    let cross_dim = unet_config.cross_attention_dim;
    UNet::new(
        VarBuilder::from_varmap(&varmap, DType::F32, &device),
        unet_config,
        SelfAttentionMode::CrossTask,
    )?;
    write(&out.join("vae/config.json"), &pretty(&vae_config)?)?;
    write(
        &out.join("vae/diffusion_pytorch_model.safetensors"),
        &vae_weights,
    )?;
    let unet_value: serde_json::Value = parse(unet_text)?;
    write(&out.join("unet/config.json"), &pretty(&unet_value)?)?;
    varmap.save(out.join("unet/diffusion_pytorch_model.safetensors"))?;
    let sched = SchedulerConfig::completed_json(&parse::<serde_json::Value>(SCHEDULER_CONFIG)?)?;
    write(
        &out.join("scheduler/scheduler_config.json"),
        &pretty(&sched)?,
    )?;
    let unet_levels = unet_config_levels(unet_text)?;
    let config = DidSeeConfig {
        pad_multiple_px: Some(vae_config.downsampling_factor() << (unet_levels - 1)),
        context_pad_px: Some(2 * vae_config.downsampling_factor()),
        default_range_m: range_m,
        palette: PALETTE.to_vec(),
        empty_prompt_tokens: Some(2),
        initialised_from: Some("didsee init-small (random UNet, project-trained VAE)".into()),
        ..DidSeeConfig::default()
    };
    write(&out.join("didsee.json"), &pretty(&config)?)?;
    let mut state = seed ^ 0x9E37_79B9_7F4A_7C15;
    let values: Vec<f32> = (0..2 * cross_dim)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0
        })
        .collect();
    let embedding = Tensor::from_vec(values, (1, 2, cross_dim), &device)?;
    let path = out.join(&config.empty_prompt_embedding);
    candle_core::safetensors::save(
        &std::collections::HashMap::from([(EMBEDDING_TENSOR.to_string(), embedding)]),
        &path,
    )?;
    let index = json!({
        "_class_name": "DidSeePipeline",
        "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"],
        "scheduler": ["diffusers", "DDIMScheduler"]
    });
    write(&out.join("model_index.json"), &pretty(&index)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::{DidSee, FrameInput, LoadOptions};
    use crate::train::vae::VaeTrainer;

    #[test]
    fn a_fresh_small_folder_loads_and_completes_a_frame() {
        let dev = Device::Cpu;
        let tmp = tempfile::tempdir().unwrap();
        let vae_dir = tmp.path().join("vae-run");
        VaeTrainer::new(vae_config().unwrap(), &dev)
            .unwrap()
            .save(&vae_dir)
            .unwrap();
        let out = tmp.path().join("model");
        init_folder(&vae_dir, None, &out, [0.3, 1.5], 7).unwrap();
        let m = DidSee::load(&out, &dev, &LoadOptions::default()).unwrap();
        assert_eq!(m.config.palette.len(), 4);
        // x8 VAE, 3 UNet levels: latents padded to a multiple of 4 (no odd sizes inside).
        assert_eq!(m.size_multiple(), 32);
        let (w, h) = (64, 48);
        let rgb = vec![100u8; w * h * 3];
        let depth = vec![0.8f32; w * h];
        let f = frame(w, h, &rgb, &depth);
        let (out, _) = m.predict(&[f], true).unwrap();
        assert_eq!(out[0].depth_m.len(), w * h);
        assert!(out[0].depth_m.iter().all(|d| (0.3..=1.5).contains(d)));
        assert_eq!(out[0].class_map.as_ref().unwrap().len(), w * h);
    }

    /// A `w` x `h` frame in [0.3, 1.5] m, every pixel measured.
    fn frame<'a>(w: usize, h: usize, rgb: &'a [u8], depth_m: &'a [f32]) -> FrameInput<'a> {
        FrameInput {
            width: w,
            height: h,
            rgb,
            depth_m,
            measured: None,
            range_m: [0.3, 1.5],
        }
    }

    /// Writes a small model folder with random weights under `dir` and returns its path.
    fn small_folder(dir: &Path) -> std::path::PathBuf {
        let vae_dir = dir.join("vae-run");
        VaeTrainer::new(vae_config().unwrap(), &Device::Cpu)
            .unwrap()
            .save(&vae_dir)
            .unwrap();
        let out = dir.join("model");
        init_folder(&vae_dir, None, &out, [0.3, 1.5], 7).unwrap();
        out
    }

    /// Adds a random `class_refiner/` of `num_classes` to a model folder.
    fn add_refiner(folder: &Path, num_classes: usize) {
        use crate::class_refiner::{ClassRefiner, ClassRefinerConfig};
        let varmap = candle_nn::VarMap::new();
        let config = ClassRefinerConfig {
            hidden_channels: 4,
            layers: 2,
            num_classes,
            coarse_layers: 1,
            coarse_factor: 4,
            class_bias: Vec::new(),
            mirror_average: false,
        };
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, candle_core::DType::F32, &Device::Cpu);
        ClassRefiner::new(vb, config.clone()).unwrap();
        let sub = folder.join("class_refiner");
        std::fs::create_dir_all(&sub).unwrap();
        std::fs::write(sub.join("config.json"), pretty(&config).unwrap()).unwrap();
        varmap
            .save(sub.join("diffusion_pytorch_model.safetensors"))
            .unwrap();
    }

    #[test]
    fn a_class_refiner_in_the_folder_gives_the_class_map() {
        let tmp = tempfile::tempdir().unwrap();
        let folder = small_folder(tmp.path());
        add_refiner(&folder, 4);
        let m = DidSee::load(&folder, &Device::Cpu, &LoadOptions::default()).unwrap();
        let refiner = m.class_refiner.as_ref().expect("class_refiner/ is loaded");
        let (w, h) = (40, 24);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
        let depth: Vec<f32> = (0..w * h).map(|i| 0.4 + (i % 17) as f32 * 0.05).collect();
        let f = frame(w, h, &rgb, &depth);
        let (out, _) = m.predict(&[f], true).unwrap();
        let want = refiner.class_map(&m.class_features(&[f]).unwrap()).unwrap();
        let got = out[0].class_map.as_ref().unwrap();
        assert_eq!(got, &want[0]);
        // Not the palette readout: the refiner decides.
        let palette = m.nearest_palette(out[0].semantic_rgb.as_ref().unwrap(), w * h);
        assert_ne!(
            got, &palette,
            "a random refiner agreeing with the palette everywhere"
        );
    }

    #[test]
    fn a_class_refiner_must_have_one_class_per_palette_colour() {
        let tmp = tempfile::tempdir().unwrap();
        let folder = small_folder(tmp.path());
        add_refiner(&folder, 3);
        let e = DidSee::load(&folder, &Device::Cpu, &LoadOptions::default())
            .err()
            .expect("3 classes against a palette of 4")
            .to_string();
        assert!(
            e.contains("num_classes: 3") && e.contains("4 colours"),
            "{e}"
        );
    }
}
