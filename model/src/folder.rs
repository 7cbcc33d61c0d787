//! A model folder in diffusers layout, plus this project's two files:
//!
//! ```text
//! DIR/unet/config.json, DIR/unet/diffusion_pytorch_model.safetensors
//! DIR/vae/config.json,  DIR/vae/diffusion_pytorch_model.safetensors
//! DIR/scheduler/scheduler_config.json
//! DIR/didsee.json                          (optional; DidSeeConfig, defaults if absent)
//! DIR/empty_prompt_embedding.safetensors   (tensor `empty_prompt_embedding`, [1, T, cross_dim])
//! ```

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::de::DeserializeOwned;

use crate::error::{ModelError, Result};

pub const EMBEDDING_TENSOR: &str = "empty_prompt_embedding";

pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| ModelError::File {
        path: path.to_path_buf(),
        message: format!("cannot read: {e}"),
    })?;
    serde_json::from_str(&text).map_err(|e| ModelError::File {
        path: path.to_path_buf(),
        message: format!("not a valid config: {e}"),
    })
}

/// All tensors of one safetensors file, as f32 on `device`.
pub fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let tensors = candle_core::safetensors::load(path, device).map_err(|e| ModelError::File {
        path: path.to_path_buf(),
        message: format!("cannot load safetensors: {e}"),
    })?;
    tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
        .collect()
}

/// A VarBuilder over one component's weights that refuses names it does not hold (candle's
/// error then names the missing tensor) and shapes that differ (named likewise).
pub fn weights(
    dir: &Path,
    component: &str,
    device: &Device,
) -> Result<(VarBuilder<'static>, usize)> {
    let path = weights_path(dir, component)?;
    let tensors = read_tensors(&path, device)?;
    let n = tensors.len();
    Ok((VarBuilder::from_tensors(tensors, DType::F32, device), n))
}

fn weights_path(dir: &Path, component: &str) -> Result<PathBuf> {
    for name in ["diffusion_pytorch_model.safetensors", "model.safetensors"] {
        let p = dir.join(component).join(name);
        if p.exists() {
            return Ok(p);
        }
    }
    Err(ModelError::File {
        path: dir
            .join(component)
            .join("diffusion_pytorch_model.safetensors"),
        message: "missing (a diffusers-layout model folder has it)".into(),
    })
}

/// Loads `[1, T, D]` from `path`, tensor `empty_prompt_embedding`, checking `D`.
pub fn read_embedding(path: &Path, cross_dim: usize, device: &Device) -> Result<Tensor> {
    let mut t = read_tensors(path, device)?;
    let e = t.remove(EMBEDDING_TENSOR).ok_or_else(|| ModelError::File {
        path: path.to_path_buf(),
        message: format!("has no tensor `{EMBEDDING_TENSOR}`"),
    })?;
    match e.dims() {
        [1, _, d] if *d == cross_dim => Ok(e),
        dims => Err(ModelError::File {
            path: path.to_path_buf(),
            message: format!(
                "`{EMBEDDING_TENSOR}` has shape {dims:?}, expected [1, T, {cross_dim}]"
            ),
        }),
    }
}
