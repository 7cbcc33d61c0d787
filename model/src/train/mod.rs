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

/// Mean over the images of a batch of the per-image RMSE of `a - b` over the pixels where
/// `mask` [B, 1, H, W] is 1: the object RMSE that `didsee eval` reports, as a loss. Images
/// with an empty mask are left out of the mean (zero, with a zero gradient, when all are).
pub fn masked_rmse_per_image(a: &Tensor, b: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let sq = (a - b)?.sqr()?.broadcast_mul(mask)?;
    let pixels = mask.sum((1, 2, 3))?;
    let mse = (sq.sum((1, 2, 3))? / pixels.clamp(1f32, f32::MAX)?)?;
    // The epsilon keeps sqrt's gradient finite at a zero error; it is multiplied away for
    // images without mask pixels.
    let rmse = (mse + 1e-8)?.sqrt()?;
    let has_pixels = pixels.gt(0f64)?.to_dtype(a.dtype())?;
    let images = has_pixels.sum_all()?.to_scalar::<f32>()? as f64;
    Ok(((rmse * has_pixels)?.sum_all()? / images.max(1.0))?)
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn masked_rmse_is_the_mean_of_per_image_rmses_over_images_with_mask_pixels() {
        let dev = Device::Cpu;
        // Three 1x1x2x2 images. Errors: image 0 [3, 4, 9, 9] with mask [1, 1, 0, 0] -> RMSE
        // sqrt((9 + 16) / 2); image 1 [1, 1, 1, 1], mask all -> 1; image 2 has an empty mask
        // and must not count.
        let a = Tensor::new(&[3f32, 4., 9., 9., 1., 1., 1., 1., 5., 5., 5., 5.], &dev)
            .unwrap()
            .reshape((3, 1, 2, 2))
            .unwrap();
        let b = a.zeros_like().unwrap();
        let mask = Tensor::new(&[1f32, 1., 0., 0., 1., 1., 1., 1., 0., 0., 0., 0.], &dev)
            .unwrap()
            .reshape((3, 1, 2, 2))
            .unwrap();
        let got: f32 = masked_rmse_per_image(&a, &b, &mask)
            .unwrap()
            .to_scalar()
            .unwrap();
        let want = ((12.5f32).sqrt() + 1.0) / 2.0;
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");

        let none = mask.zeros_like().unwrap();
        let got: f32 = masked_rmse_per_image(&a, &b, &none)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert_eq!(got, 0.0);
    }

    #[test]
    fn masked_rmse_gradient_is_finite_at_zero_error() {
        let dev = Device::Cpu;
        let v = Var::new(&[[[[0.5f32, 0.5]]]], &dev).unwrap();
        let target = Tensor::new(&[[[[0.5f32, 0.5]]]], &dev).unwrap();
        let mask = Tensor::new(&[[[[1f32, 1.]]]], &dev).unwrap();
        let loss = masked_rmse_per_image(v.as_tensor(), &target, &mask).unwrap();
        let g = loss.backward().unwrap();
        let g: Vec<f32> = g
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(g.iter().all(|x| x.is_finite()), "{g:?}");
    }
}
