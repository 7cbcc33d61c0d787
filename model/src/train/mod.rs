//! Training: the paper's single-step recipe for the UNet ([`unet`]), the small autoencoder
//! the embedded model needs because SD2's cannot be downloaded here ([`vae`]), and an AdamW
//! whose state is saved with each checkpoint ([`optim`]).
//!
//! This module works on tensors only: reading datasets, augmenting, logging and checkpoint
//! folders belong to the caller.

pub mod optim;
pub mod unet;
pub mod vae;

use candle_core::{Tensor, Var};
use candle_nn::VarMap;

use crate::error::{ModelError, Result};

/// Mean of `|a - b|` weighted per pixel by `mask` [B, 1, H, W] (broadcast over channels): with
/// a 0/1 mask, the mean over the pixels where it is 1. Zero (with a gradient of zero) when the
/// mask is empty.
pub fn masked_l1(a: &Tensor, b: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let channels = a.dim(1)? as f64;
    let diff = (a - b)?.abs()?.broadcast_mul(mask)?;
    let count = mask.sum_all()?.to_scalar::<f32>()? as f64 * channels;
    Ok((diff.sum_all()? / count.max(1.0))?)
}

/// The named trainable variables of a VarMap, sorted by name (a stable order for the
/// optimiser state and for tests).
pub fn named_vars(varmap: &VarMap) -> Result<Vec<(String, Var)>> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| ModelError::Invalid("weight map lock poisoned".into()))?;
    let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(v)
}

/// Adds `b` into `a` (gradient accumulation over micro-batches), scaled by `scale`.
pub fn accumulate(
    into: &mut Option<candle_core::backprop::GradStore>,
    grads: candle_core::backprop::GradStore,
    vars: &[(String, Var)],
    scale: f64,
) -> Result<()> {
    match into {
        None => {
            let mut g = grads;
            for (_, v) in vars {
                if let Some(t) = g.remove(v.as_tensor()) {
                    g.insert(v.as_tensor(), (t * scale)?);
                }
            }
            *into = Some(g);
        }
        Some(acc) => {
            for (_, v) in vars {
                if let Some(t) = grads.get(v.as_tensor()) {
                    let sum = match acc.get(v.as_tensor()) {
                        Some(prev) => (prev + (t * scale)?)?,
                        None => (t * scale)?,
                    };
                    acc.insert(v.as_tensor(), sum);
                }
            }
        }
    }
    Ok(())
}
