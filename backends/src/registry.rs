//! Backends by the names `--backend` accepts.

use crate::backend::{Backend, BackendError};
use crate::classical::{FillBackend, NoopBackend};
use crate::fill::FillMethod;

/// The backends `--backend` accepts.
pub const BACKENDS: &str = "didsee (the embedded model, or --model DIR), fill, nearest, noop";

/// What `--backend` and its options name.
#[derive(Debug, Clone, Default)]
pub struct BackendSpec {
    pub name: String,
    /// Model folder for `didsee`.
    pub model: Option<std::path::PathBuf>,
    /// Inference steps for `didsee` (1 = the paper's single step).
    pub steps: Option<usize>,
    /// `original` or `zero-snr`; `None` = the checkpoint's scheduler config.
    pub schedule: Option<String>,
    /// `cpu` or `cuda`.
    pub device: Option<String>,
    /// `f32` or `bf16` (matrix products in bf16, on CPUs with AVX512-BF16); `None` = f32.
    pub dtype: Option<String>,
    /// How `didsee` fuses its depth with the sensor's.
    pub fusion: crate::fusion::FusionSettings,
}

/// Builds any backend, the model one included.
pub fn build(spec: &BackendSpec) -> Result<Box<dyn Backend>, BackendError> {
    if spec.name == "didsee" {
        return model_backend(spec);
    }
    if spec.model.is_some() {
        return Err(BackendError::Failed(format!(
            "--model: only the didsee backend loads a model, not '{}'",
            spec.name
        )));
    }
    by_name(&spec.name).ok_or_else(|| {
        BackendError::Failed(format!(
            "--backend {}: unknown; allowed: {BACKENDS}",
            spec.name
        ))
    })
}

pub fn by_name(name: &str) -> Option<Box<dyn Backend>> {
    match name {
        "fill" => Some(Box::new(FillBackend::default())),
        "nearest" => Some(Box::new(FillBackend {
            method: FillMethod::Nearest,
        })),
        "noop" => Some(Box::new(NoopBackend)),
        _ => None,
    }
}

#[cfg(feature = "model")]
fn model_backend(spec: &BackendSpec) -> Result<Box<dyn Backend>, BackendError> {
    Ok(Box::new(crate::model::ModelBackend::load(spec)?))
}

#[cfg(not(feature = "model"))]
fn model_backend(_spec: &BackendSpec) -> Result<Box<dyn Backend>, BackendError> {
    Err(BackendError::Failed(
        "--backend didsee: this binary was built without the `model` feature; allowed: fill, nearest, noop".into(),
    ))
}
