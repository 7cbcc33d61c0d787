//! AdamW whose moments can be saved and restored, so `--resume` continues the same
//! optimisation instead of restarting Adam's bias correction (candle's `AdamW` keeps its state
//! private).

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};

use crate::error::{ModelError, Result};
use crate::folder::read_tensors;

#[derive(Debug, Clone, Copy)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    fn default() -> Self {
        Self {
            lr: 5e-5,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 1e-2,
        }
    }
}

struct Slot {
    name: String,
    var: Var,
    m: Var,
    v: Var,
}

pub struct AdamW {
    slots: Vec<Slot>,
    pub config: AdamWConfig,
    /// Updates taken so far (Adam's bias-correction step count).
    pub step: u64,
}

impl AdamW {
    /// One slot per named trainable variable, moments at zero.
    pub fn new(vars: Vec<(String, Var)>, config: AdamWConfig) -> Result<Self> {
        let slots = vars
            .into_iter()
            .map(|(name, var)| {
                let z = var.as_tensor().zeros_like()?;
                Ok(Slot {
                    name,
                    m: Var::from_tensor(&z)?,
                    v: Var::from_tensor(&z)?,
                    var,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            slots,
            config,
            step: 0,
        })
    }

    /// Applies one update from `grads` (summed over the accumulated micro-batches and divided
    /// by their count by the caller). Variables without a gradient are left alone.
    pub fn update(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let c = self.config;
        let t = self.step as i32;
        let bc1 = 1.0 - c.beta1.powi(t);
        let bc2 = 1.0 - c.beta2.powi(t);
        for s in &self.slots {
            let Some(g) = grads.get(s.var.as_tensor()) else {
                continue;
            };
            let m = ((s.m.as_tensor() * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            let v = ((s.v.as_tensor() * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let m_hat = (&m / bc1)?;
            let v_hat = (&v / bc2)?;
            let theta = (s.var.as_tensor() * (1.0 - c.lr * c.weight_decay))?;
            let step = ((m_hat * c.lr)? / (v_hat.sqrt()? + c.eps)?)?;
            s.var.set(&(theta - step)?)?;
            s.m.set(&m)?;
            s.v.set(&v)?;
        }
        Ok(())
    }

    /// Moments as `m.NAME` / `v.NAME` tensors.
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut t: HashMap<String, Tensor> = HashMap::new();
        for s in &self.slots {
            t.insert(format!("m.{}", s.name), s.m.as_tensor().clone());
            t.insert(format!("v.{}", s.name), s.v.as_tensor().clone());
        }
        candle_core::safetensors::save(&t, path)?;
        Ok(())
    }

    /// Restores moments saved by [`AdamW::save`]; every slot must be present with its shape.
    pub fn load(&mut self, path: &Path, step: u64) -> Result<()> {
        let device = match self.slots.first() {
            Some(s) => s.var.device().clone(),
            None => return Ok(()),
        };
        let t = read_tensors(path, &device)?;
        for s in &self.slots {
            for (prefix, var) in [("m", &s.m), ("v", &s.v)] {
                let key = format!("{prefix}.{}", s.name);
                let value = t.get(&key).ok_or_else(|| ModelError::File {
                    path: path.to_path_buf(),
                    message: format!("has no optimiser state `{key}`"),
                })?;
                if value.dims() != var.dims() {
                    return Err(ModelError::File {
                        path: path.to_path_buf(),
                        message: format!(
                            "`{key}` has shape {:?}, the model has {:?}",
                            value.dims(),
                            var.dims()
                        ),
                    });
                }
                var.set(value)?;
            }
        }
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn adamw_minimises_a_quadratic_and_its_state_round_trips() {
        let dev = Device::Cpu;
        let x = Var::new(&[3f32, -2.0], &dev).unwrap();
        let cfg = AdamWConfig {
            lr: 0.1,
            weight_decay: 0.0,
            ..Default::default()
        };
        let mut opt = AdamW::new(vec![("x".into(), x.clone())], cfg).unwrap();
        for _ in 0..200 {
            let loss = x.as_tensor().sqr().unwrap().sum_all().unwrap();
            opt.update(&loss.backward().unwrap()).unwrap();
        }
        let v: Vec<f32> = x.as_tensor().to_vec1().unwrap();
        assert!(v.iter().all(|a| a.abs() < 0.05), "{v:?}");

        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("opt.safetensors");
        opt.save(&p).unwrap();
        let y = Var::new(&[0f32, 0.0], &dev).unwrap();
        let mut restored = AdamW::new(vec![("x".into(), y)], cfg).unwrap();
        restored.load(&p, opt.step).unwrap();
        assert_eq!(restored.step, 200);
        let a: Vec<f32> = opt.slots[0].v.as_tensor().to_vec1().unwrap();
        let b: Vec<f32> = restored.slots[0].v.as_tensor().to_vec1().unwrap();
        assert_eq!(a, b);
        let missing = AdamW::new(vec![("other".into(), x)], cfg)
            .unwrap()
            .load(&p, 1)
            .unwrap_err();
        assert!(missing.to_string().contains("m.other"), "{missing}");
    }
}
