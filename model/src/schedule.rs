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
    /// `clip_sample`: the predicted x0 is clamped to [-r, r] at every step.
    pub clip_x0: Option<f64>,
}

/// A schedule whose last alpha_bar is exactly 0 (`rescale_betas_zero_snr`).
pub type ZeroSnrSchedule = NoiseSchedule;

impl NoiseSchedule {
    pub fn from_config(c: &SchedulerConfig) -> Result<Self> {
        c.check()?;
        let n = c.num_train_timesteps;
        let mut betas: Vec<f64> = match (&c.trained_betas, c.beta_schedule.as_str()) {
            (Some(b), _) => b.clone(),
            (None, "scaled_linear") => {
                let (a, b) = (c.beta_start.sqrt(), c.beta_end.sqrt());
                (0..n)
                    .map(|i| {
                        let x = a + (b - a) * i as f64 / (n - 1) as f64;
                        x * x
                    })
                    .collect()
            }
            (None, _) => (0..n)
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
            clip_x0: c.clip_sample.then_some(c.clip_sample_range),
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

    /// SD2's scheduler (the test vectors of model.md) with `rescale` and `spacing`.
    fn config(rescale: bool, spacing: &str) -> SchedulerConfig {
        serde_json::from_value(serde_json::json!({
            "beta_schedule": "scaled_linear",
            "beta_start": 0.00085,
            "beta_end": 0.012,
            "prediction_type": "v_prediction",
            "clip_sample": false,
            "set_alpha_to_one": false,
            "steps_offset": 1,
            "rescale_betas_zero_snr": rescale,
            "timestep_spacing": spacing,
        }))
        .unwrap()
    }

    #[test]
    fn absent_keys_mean_what_they_mean_to_diffusers_ddim() {
        // DDIMScheduler's defaults (diffusers 0.43): linear betas 1e-4..0.02, epsilon,
        // leading spacing, steps_offset 0, set_alpha_to_one and clip_sample true.
        let c: SchedulerConfig =
            serde_json::from_value(serde_json::json!({"prediction_type": "v_prediction"})).unwrap();
        assert_eq!(
            (c.beta_schedule.as_str(), c.beta_start, c.beta_end),
            ("linear", 0.0001, 0.02)
        );
        assert_eq!(
            (c.timestep_spacing.as_str(), c.steps_offset),
            ("leading", 0)
        );
        assert!(c.set_alpha_to_one && c.clip_sample && !c.thresholding);
        let s = NoiseSchedule::from_config(&c).unwrap();
        assert_eq!(s.clip_x0, Some(1.0));
        assert_eq!(s.final_alpha_cumprod, 1.0);
        assert_eq!(s.timesteps(2).unwrap(), vec![500, 0]);
        let e: SchedulerConfig = serde_json::from_value(serde_json::json!({})).unwrap();
        let e = NoiseSchedule::from_config(&e).unwrap_err().to_string();
        assert!(
            e.contains("prediction_type") && e.contains("epsilon"),
            "{e}"
        );
    }

    #[test]
    fn settings_that_change_the_result_are_applied_or_refused_by_name() {
        let with = |k: &str, v: serde_json::Value| {
            let mut j = serde_json::to_value(config(false, "trailing")).unwrap();
            j[k] = v;
            let c: SchedulerConfig = serde_json::from_value(j).unwrap();
            NoiseSchedule::from_config(&c)
        };
        let e = with("thresholding", true.into()).unwrap_err().to_string();
        assert!(e.contains("thresholding"), "{e}");
        let e = with("trained_betas", serde_json::json!([0.1, 0.2])).unwrap_err();
        assert!(e.to_string().contains("trained_betas"), "{e}");
        let betas: Vec<f64> = (0..1000).map(|i| 0.0001 + i as f64 * 1e-5).collect();
        let t = with("trained_betas", serde_json::json!(betas)).unwrap();
        let expect: f64 = betas[..10].iter().map(|b| 1.0 - b).product();
        assert!((t.alphas_cumprod[9] - expect).abs() < 1e-12);
        let r = with("clip_sample", true.into()).unwrap();
        assert_eq!(r.clip_x0, Some(1.0));
        let mut j = serde_json::to_value(config(true, "trailing")).unwrap();
        j["clip_sample"] = true.into();
        j["clip_sample_range"] = 2.5.into();
        let c: SchedulerConfig = serde_json::from_value(j).unwrap();
        assert_eq!(NoiseSchedule::from_config(&c).unwrap().clip_x0, Some(2.5));
    }

    #[test]
    fn completed_json_spells_out_every_key_and_keeps_the_given_ones() {
        let given = serde_json::json!({"prediction_type": "v_prediction", "skip_prk_steps": true});
        let full = SchedulerConfig::completed_json(&given).unwrap();
        for key in [
            "_class_name",
            "clip_sample",
            "clip_sample_range",
            "set_alpha_to_one",
            "steps_offset",
            "thresholding",
            "sample_max_value",
            "dynamic_thresholding_ratio",
            "trained_betas",
            "timestep_spacing",
            "rescale_betas_zero_snr",
        ] {
            assert!(full.get(key).is_some(), "{key} missing in {full}");
        }
        assert_eq!(full["clip_sample"], true);
        assert_eq!(full["skip_prk_steps"], true);
        assert_eq!(full["prediction_type"], "v_prediction");
    }

    #[test]
    fn the_project_s_scheduler_folders_are_complete() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        for f in [
            "models/embedded/scheduler/scheduler_config.json",
            "tests/fixtures/tiny-didsee/scheduler/scheduler_config.json",
        ] {
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(root.join(f)).unwrap()).unwrap();
            let full = SchedulerConfig::completed_json(&v).unwrap();
            for (k, _) in full.as_object().unwrap() {
                assert!(v.get(k).is_some(), "{f}: {k} is absent");
            }
        }
        let sd2: serde_json::Value = serde_json::from_str(crate::sd2::SCHEDULER_CONFIG).unwrap();
        let full = SchedulerConfig::completed_json(&sd2).unwrap();
        for (k, _) in full.as_object().unwrap() {
            assert!(sd2.get(k).is_some(), "sd2::SCHEDULER_CONFIG: {k} is absent");
        }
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
