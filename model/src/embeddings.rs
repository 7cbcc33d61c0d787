//! Timestep and task embeddings.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{linear, Linear, VarBuilder};

use crate::error::Result;

/// Sinusoidal timestep features (diffusers `Timesteps`): `freq_i = exp(-ln(1e4) i / (half -
/// shift))`, output `[cos | sin]` when `flip_sin_to_cos`. Computed in f32 like diffusers.
#[derive(Debug, Clone)]
pub struct Timesteps {
    channels: usize,
    flip_sin_to_cos: bool,
    freq_shift: f64,
}

impl Timesteps {
    pub fn new(channels: usize, flip_sin_to_cos: bool, freq_shift: f64) -> Self {
        Self {
            channels,
            flip_sin_to_cos,
            freq_shift,
        }
    }

    /// `timesteps`: [B] f32, one per sample. Returns [B, channels].
    pub fn forward(&self, timesteps: &Tensor) -> Result<Tensor> {
        let half = self.channels / 2;
        let denom = (half as f64 - self.freq_shift) as f32;
        let ln = (10000f64).ln() as f32;
        let freqs: Vec<f32> = (0..half).map(|i| (-ln * i as f32 / denom).exp()).collect();
        let freqs = Tensor::from_vec(freqs, (1, half), timesteps.device())?;
        let args = timesteps
            .to_dtype(DType::F32)?
            .unsqueeze(1)?
            .broadcast_mul(&freqs)?;
        let (sin, cos) = (args.sin()?, args.cos()?);
        let emb = if self.flip_sin_to_cos {
            Tensor::cat(&[cos, sin], D::Minus1)?
        } else {
            Tensor::cat(&[sin, cos], D::Minus1)?
        };
        Ok(emb)
    }
}

/// Two linear layers with SiLU between (diffusers `TimestepEmbedding`), used for the time
/// embedding and for the task switcher's class embedding.
#[derive(Debug, Clone)]
pub struct TimestepEmbedding {
    linear_1: Linear,
    linear_2: Linear,
}

impl TimestepEmbedding {
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize) -> Result<Self> {
        Ok(Self {
            linear_1: linear(in_dim, out_dim, vb.pp("linear_1"))?,
            linear_2: linear(out_dim, out_dim, vb.pp("linear_2"))?,
        })
    }
}

impl Module for TimestepEmbedding {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.linear_2.forward(&self.linear_1.forward(x)?.silu()?)
    }
}

/// Which task a batch half computes (Lotus-style task switcher).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Task {
    Depth,
    Semantic,
}

/// The switcher's one-hot task vector `s`, encoded as `[sin(s0), sin(s1), cos(s0), cos(s1)]`.
#[derive(Debug, Clone, Copy)]
pub struct TaskSwitcher;

impl TaskSwitcher {
    pub const DIM: usize = 4;

    pub fn encode(task: Task) -> [f32; 4] {
        let s: [f32; 2] = match task {
            Task::Depth => [1.0, 0.0],
            Task::Semantic => [0.0, 1.0],
        };
        [s[0].sin(), s[1].sin(), s[0].cos(), s[1].cos()]
    }

    /// Class labels for a batch of `n` depth samples followed by `n` semantic samples.
    pub fn batch_labels(n: usize, device: &Device) -> Result<Tensor> {
        let mut v = Vec::with_capacity(2 * n * 4);
        for task in [Task::Depth, Task::Semantic] {
            for _ in 0..n {
                v.extend_from_slice(&Self::encode(task));
            }
        }
        Ok(Tensor::from_vec(v, (2 * n, 4), device)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn task_switcher_matches_model_md() {
        let d = TaskSwitcher::encode(Task::Depth);
        let s = TaskSwitcher::encode(Task::Semantic);
        let want_d = [0.841_470_96, 0.0, 0.540_302_3, 1.0];
        let want_s = [0.0, 0.841_470_96, 1.0, 0.540_302_3];
        for i in 0..4 {
            assert!((d[i] - want_d[i]).abs() < 1e-7);
            assert!((s[i] - want_s[i]).abs() < 1e-7);
        }
    }

    #[test]
    fn timestep_features_at_999_match_model_md() {
        let t = Tensor::new(&[999f32], &Device::Cpu).unwrap();
        let e = Timesteps::new(320, true, 0.0).forward(&t).unwrap();
        let v: Vec<f32> = e.flatten_all().unwrap().to_vec1().unwrap();
        let cos = [0.999_649_9, 0.802_677_5, -0.278_120_76, 0.176_802_81];
        for (i, c) in cos.iter().enumerate() {
            assert!((v[i] - c).abs() < 2e-4, "cos[{i}] = {}", v[i]);
        }
        assert!((v[160] + 0.026_460_75).abs() < 2e-4, "{}", v[160]);
        assert!((v[161] - 0.596_413_25).abs() < 2e-4, "{}", v[161]);
    }
}
