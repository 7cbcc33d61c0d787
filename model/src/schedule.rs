//! The noise schedule: scaled-linear betas, optional zero-terminal-SNR rescale (Lin et al.),
//! timestep selection, v-prediction relations and the DDIM step.
//!
//! Everything is float64: the reference alpha_bar tables are float64 and the rescale subtracts
//! nearly equal numbers at the end of the schedule.

use crate::config::SchedulerConfig;
use crate::error::{ModelError, Result};

/// How inference timesteps are picked (diffusers `timestep_spacing`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Spacing {
    Trailing,
    Leading,
    Linspace,
}

impl Spacing {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "trailing" => Ok(Self::Trailing),
            "leading" => Ok(Self::Leading),
            "linspace" => Ok(Self::Linspace),
            other => Err(ModelError::Invalid(format!(
                "timestep_spacing: '{other}' is not one of trailing, leading, linspace"
            ))),
        }
    }
}

/// alpha_bar per training timestep, and how to walk it.
#[derive(Debug, Clone)]
pub struct NoiseSchedule {
    pub alphas_cumprod: Vec<f64>,
    pub spacing: Spacing,
    pub steps_offset: usize,
    /// alpha_bar "before" the first step in DDIM (1 when `set_alpha_to_one`).
    pub final_alpha_cumprod: f64,
}

/// A schedule whose last alpha_bar is exactly 0 (`rescale_betas_zero_snr`).
pub type ZeroSnrSchedule = NoiseSchedule;

impl NoiseSchedule {
    pub fn from_config(c: &SchedulerConfig) -> Result<Self> {
        c.check()?;
        let n = c.num_train_timesteps;
        let mut betas: Vec<f64> = match c.beta_schedule.as_str() {
            "scaled_linear" => {
                let (a, b) = (c.beta_start.sqrt(), c.beta_end.sqrt());
                (0..n)
                    .map(|i| {
                        let x = a + (b - a) * i as f64 / (n - 1) as f64;
                        x * x
                    })
                    .collect()
            }
            _ => (0..n)
                .map(|i| c.beta_start + (c.beta_end - c.beta_start) * i as f64 / (n - 1) as f64)
                .collect(),
        };
        if c.rescale_betas_zero_snr {
            betas = rescale_zero_terminal_snr(&betas);
        }
        let mut alphas_cumprod = Vec::with_capacity(n);
        let mut acc = 1.0;
        for b in &betas {
            acc *= 1.0 - b;
            alphas_cumprod.push(acc);
        }
        Ok(Self {
            final_alpha_cumprod: if c.set_alpha_to_one {
                1.0
            } else {
                alphas_cumprod[0]
            },
            alphas_cumprod,
            spacing: Spacing::parse(&c.timestep_spacing)?,
            steps_offset: c.steps_offset,
        })
    }

    pub fn num_train_timesteps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// The timesteps of an `n`-step inference, first (noisiest) first.
    pub fn timesteps(&self, n: usize) -> Result<Vec<usize>> {
        let t = self.num_train_timesteps();
        if n == 0 || n > t {
            return Err(ModelError::Invalid(format!("steps: {n} is not in 1..={t}")));
        }
        Ok(match self.spacing {
            Spacing::Trailing => {
                let step = t as f64 / n as f64;
                (0..n)
                    .map(|i| ((t as f64 - i as f64 * step).round() as usize).saturating_sub(1))
                    .collect()
            }
            Spacing::Leading => {
                let ratio = t / n;
                (0..n)
                    .rev()
                    .map(|i| i * ratio + self.steps_offset)
                    .collect()
            }
            Spacing::Linspace => {
                if n == 1 {
                    vec![0]
                } else {
                    (0..n)
                        .rev()
                        .map(|i| (i as f64 * (t - 1) as f64 / (n - 1) as f64).round() as usize)
                        .collect()
                }
            }
        })
    }

    /// (sqrt(alpha_bar), sqrt(1 - alpha_bar)) at `t`.
    pub fn coefficients(&self, t: usize) -> (f64, f64) {
        let ab = self.alphas_cumprod[t.min(self.alphas_cumprod.len() - 1)];
        (ab.sqrt(), (1.0 - ab).sqrt())
    }

    /// Previous timestep of a DDIM step (diffusers: t - T / n for every spacing), with the
    /// alpha_bar to use there.
    pub fn previous(&self, t: usize, n: usize) -> (Option<usize>, f64) {
        let step = self.num_train_timesteps() / n;
        match t.checked_sub(step) {
            Some(p) => (Some(p), self.alphas_cumprod[p]),
            None => (None, self.final_alpha_cumprod),
        }
    }
}

/// Lin et al. 2024, algorithm 1: shift and scale sqrt(alpha_bar) so the last is 0 and the first
/// unchanged, then re-derive betas (the last becomes 1).
pub fn rescale_zero_terminal_snr(betas: &[f64]) -> Vec<f64> {
    let mut acc = 1.0;
    let mut s: Vec<f64> = betas
        .iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc.sqrt()
        })
        .collect();
    let (first, last) = (s[0], s[s.len() - 1]);
    for v in &mut s {
        *v = (*v - last) * first / (first - last);
    }
    let ab: Vec<f64> = s.iter().map(|v| v * v).collect();
    let mut out = Vec::with_capacity(ab.len());
    out.push(1.0 - ab[0]);
    for i in 1..ab.len() {
        out.push(1.0 - ab[i] / ab[i - 1]);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(rescale: bool, spacing: &str) -> SchedulerConfig {
        serde_json::from_value(serde_json::json!({
            "rescale_betas_zero_snr": rescale,
            "timestep_spacing": spacing,
        }))
        .unwrap()
    }

    #[test]
    fn alpha_bar_tables_match_model_md() {
        let orig = NoiseSchedule::from_config(&config(false, "trailing")).unwrap();
        let zsnr = NoiseSchedule::from_config(&config(true, "trailing")).unwrap();
        let rows: [(usize, f64, f64); 6] = [
            (0, 0.99915000, 0.99915000),
            (1, 0.99829603, 0.99823345),
            (499, 0.27766965, 0.24235917),
            (500, 0.27633268, 0.24101878),
            (998, 4.7166989e-3, 1.9678881e-7),
            (999, 4.6600985e-3, 0.0),
        ];
        for (t, o, r) in rows {
            assert!(
                (orig.alphas_cumprod[t] - o).abs() < 1e-7 * o.max(1e-3),
                "orig {t}"
            );
            assert!(
                (zsnr.alphas_cumprod[t] - r).abs() < 1e-7 * r.max(1e-3),
                "zsnr {t}: {}",
                zsnr.alphas_cumprod[t]
            );
        }
        assert_eq!(zsnr.alphas_cumprod[999], 0.0);
        let (s, n) = orig.coefficients(999);
        assert!((s - 0.068264914).abs() < 1e-8 && (n - 0.99766723).abs() < 1e-8);
        let sum = |v: &[f64]| v.iter().sum::<f64>();
        assert!((sum(&orig.alphas_cumprod) - 373.37663).abs() < 1e-4);
        assert!((sum(&zsnr.alphas_cumprod) - 352.17934).abs() < 1e-4);
    }

    #[test]
    fn timestep_lists_match_model_md() {
        let tr = NoiseSchedule::from_config(&config(true, "trailing")).unwrap();
        assert_eq!(tr.timesteps(1).unwrap(), vec![999]);
        assert_eq!(tr.timesteps(2).unwrap(), vec![999, 499]);
        assert_eq!(tr.timesteps(4).unwrap(), vec![999, 749, 499, 249]);
        let le = NoiseSchedule::from_config(&config(false, "leading")).unwrap();
        assert_eq!(le.timesteps(1).unwrap(), vec![1]);
        assert_eq!(le.timesteps(2).unwrap(), vec![501, 1]);
        assert_eq!(le.timesteps(5).unwrap(), vec![801, 601, 401, 201, 1]);
        let li = NoiseSchedule::from_config(&config(false, "linspace")).unwrap();
        assert_eq!(li.timesteps(1).unwrap(), vec![0]);
        assert!(tr.timesteps(0).is_err());
    }
}
