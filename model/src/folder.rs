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

/// Where a model's files come from: a folder on disk, or files compiled into the binary
/// (the embedded default model). Paths inside are the diffusers-layout relative paths.
#[derive(Debug, Clone, Copy)]
pub enum ModelSource<'a> {
    Dir(&'a Path),
    Embedded(&'a [(&'static str, &'static [u8])]),
}

impl ModelSource<'_> {
    /// The name a file is reported under in errors.
    pub fn label(&self, rel: &str) -> PathBuf {
        match self {
            ModelSource::Dir(d) => d.join(rel),
            ModelSource::Embedded(_) => PathBuf::from(format!("<embedded model>/{rel}")),
        }
    }

    pub fn exists(&self, rel: &str) -> bool {
        match self {
            ModelSource::Dir(d) => d.join(rel).exists(),
            ModelSource::Embedded(files) => files.iter().any(|(n, _)| *n == rel),
        }
    }

    pub fn read(&self, rel: &str) -> Result<std::borrow::Cow<'static, [u8]>> {
        match self {
            ModelSource::Dir(d) => std::fs::read(d.join(rel))
                .map(std::borrow::Cow::Owned)
                .map_err(|e| ModelError::File {
                    path: d.join(rel),
                    message: format!("cannot read: {e}"),
                }),
            ModelSource::Embedded(files) => files
                .iter()
                .find(|(n, _)| *n == rel)
                .map(|(_, b)| std::borrow::Cow::Borrowed(*b))
                .ok_or_else(|| ModelError::File {
                    path: self.label(rel),
                    message: "missing".into(),
                }),
        }
    }

    pub fn json<T: DeserializeOwned>(&self, rel: &str) -> Result<T> {
        let bytes = self.read(rel)?;
        serde_json::from_slice(&bytes).map_err(|e| ModelError::File {
            path: self.label(rel),
            message: format!("not a valid config: {e}"),
        })
    }

    /// All tensors of one safetensors file, as f32 on `device`.
    pub fn tensors(&self, rel: &str, device: &Device) -> Result<HashMap<String, Tensor>> {
        if let ModelSource::Dir(d) = self {
            return read_tensors(&d.join(rel), device);
        }
        let bytes = self.read(rel)?;
        let tensors = candle_core::safetensors::load_buffer(&bytes, device).map_err(|e| {
            ModelError::File {
                path: self.label(rel),
                message: format!("cannot load safetensors: {e}"),
            }
        })?;
        tensors
            .into_iter()
            .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
            .collect()
    }

    /// One component's weights file (`unet`, `vae`): diffusers' or transformers' name.
    pub fn weights_file(&self, component: &str) -> Result<String> {
        for name in ["diffusion_pytorch_model.safetensors", "model.safetensors"] {
            let rel = format!("{component}/{name}");
            if self.exists(&rel) {
                return Ok(rel);
            }
        }
        Err(ModelError::File {
            path: self.label(&format!("{component}/diffusion_pytorch_model.safetensors")),
            message: "missing (a diffusers-layout model folder has it)".into(),
        })
    }

    /// Loads `[1, T, D]` from `rel`, tensor `empty_prompt_embedding`, checking `D`.
    pub fn embedding(&self, rel: &str, cross_dim: usize, device: &Device) -> Result<Tensor> {
        let mut t = self.tensors(rel, device)?;
        check_embedding(t.remove(EMBEDDING_TENSOR), &self.label(rel), cross_dim)
    }
}

/// A VarBuilder over one component's weights that refuses names it does not hold (candle's
/// error then names the missing tensor) and shapes that differ (named likewise).
pub fn weights(
    dir: &Path,
    component: &str,
    device: &Device,
) -> Result<(VarBuilder<'static>, usize)> {
    let src = ModelSource::Dir(dir);
    let tensors = src.tensors(&src.weights_file(component)?, device)?;
    let n = tensors.len();
    Ok((VarBuilder::from_tensors(tensors, DType::F32, device), n))
}

/// Loads `[1, T, D]` from `path`, tensor `empty_prompt_embedding`, checking `D`.
pub fn read_embedding(path: &Path, cross_dim: usize, device: &Device) -> Result<Tensor> {
    let mut t = read_tensors(path, device)?;
    check_embedding(t.remove(EMBEDDING_TENSOR), path, cross_dim)
}

fn check_embedding(e: Option<Tensor>, path: &Path, cross_dim: usize) -> Result<Tensor> {
    let e = e.ok_or_else(|| ModelError::File {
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
