//! Attention: multi-head (self, text cross, and DidSee's cross-task joint self-attention), the
//! transformer block and the spatial transformer of the UNet, and the VAE's attention block.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::bf16_layers::{linear, linear_no_bias, Linear};

use crate::blocks::conv1x1;
use crate::error::Result;
use crate::flash_attention::flash_attention;
use crate::layers::{
    geglu, group_norm, layer_norm, softmax_scaled_last_dim, with_values, GroupNorm, LayerNorm,
};

/// Bytes of attention scores one chunk of queries may hold (f32, every sample and head).
pub const SCORE_CHUNK_BYTES: usize = 64 << 20;

/// softmax(q k^T * scale) v for q [B, H, N, D], k and v [Bk, H, M, D], where Bk divides B
/// and query sample s attends to key sample s % Bk (cross-task attention: both task halves
/// of the batch read the same joint keys). The queries go `rows` at a time so that the
/// [N x M] scores never exist whole: memory grows linearly with the tokens, not
/// quadratically. Each query row's softmax is over all keys, so the result is the one of a
/// single piece.
pub fn attend(q: &Tensor, k: &Tensor, v: &Tensor, scale: f64, rows: usize) -> Result<Tensor> {
    let (b, h, n, d) = q.dims4()?;
    let (bk, m) = (k.dim(0)?, k.dim(2)?);
    if bk == 0 || b % bk != 0 {
        return Err(crate::ModelError::Invalid(format!(
            "attention of {b} query samples over {bk} key samples: the keys' count must divide the queries'"
        )));
    }
    let untracked = !(q.track_op() || k.track_op() || v.track_op());
    let cpu_f32 = [q, k, v]
        .iter()
        .all(|t| matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32);
    if untracked && cpu_f32 && n > 0 && m > 0 && d > 0 {
        let out = with_values(q, |q| {
            with_values(k, |k| {
                with_values(v, |v| {
                    flash_attention(q, k, v, (b * h, bk * h), (n, m, d), scale as f32)
                })
            })
        })???;
        return Ok(Tensor::from_vec(out, (b, h, n, d), q.device())?);
    }
    let repeat = |t: &Tensor| -> Result<Tensor> {
        Ok(if bk == b {
            t.clone()
        } else {
            Tensor::cat(&vec![t; b / bk], 0)?
        })
    };
    attend_in_query_chunks(q, &repeat(k)?, &repeat(v)?, scale, rows)
}

/// The differentiable route of [`attend`]: candle's matmul and softmax, `rows` queries at a
/// time.
fn attend_in_query_chunks(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    rows: usize,
) -> Result<Tensor> {
    let n = q.dim(2)?;
    let kt = k.t()?;
    if rows >= n {
        let probs = softmax_scaled_last_dim(&q.matmul(&kt)?, scale)?;
        return Ok(probs.matmul(v)?);
    }
    let rows = rows.max(1);
    let mut parts = Vec::with_capacity(n.div_ceil(rows));
    for start in (0..n).step_by(rows) {
        let qs = q.narrow(2, start, rows.min(n - start))?.contiguous()?;
        let probs = softmax_scaled_last_dim(&qs.matmul(&kt)?, scale)?;
        parts.push(probs.matmul(v)?);
    }
    Ok(Tensor::cat(&parts, 2)?)
}

/// Query rows per chunk so that `samples_heads` x rows x `keys` f32 scores fit in
/// `SCORE_CHUNK_BYTES` (at least one row).
pub fn query_rows_per_chunk(samples_heads: usize, keys: usize) -> usize {
    (SCORE_CHUNK_BYTES / (4 * samples_heads * keys).max(1)).max(1)
}

/// Where a self-attention layer takes its keys and values from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SelfAttentionMode {
    /// Each sample attends to its own tokens (stock SD2).
    PerSample,
    /// The batch is [depth half; semantic half]; sample i of each half attends to the tokens of
    /// both samples i (GeoWizard-style cross-task attention, no extra weights).
    CrossTask,
}

/// diffusers `Attention` with `to_q/to_k/to_v/to_out.0`.
#[derive(Debug, Clone)]
pub struct Attention {
    to_q: Linear,
    to_k: Linear,
    to_v: Linear,
    to_out: Linear,
    heads: usize,
    scale: f64,
}

impl Attention {
    pub fn new(
        vb: VarBuilder,
        query_dim: usize,
        context_dim: usize,
        heads: usize,
        head_dim: usize,
        qkv_bias: bool,
    ) -> Result<Self> {
        let inner = heads * head_dim;
        let proj = |name: &str, din: usize| -> Result<Linear> {
            Ok(if qkv_bias {
                linear(din, inner, vb.pp(name))?
            } else {
                linear_no_bias(din, inner, vb.pp(name))?
            })
        };
        Ok(Self {
            to_q: proj("to_q", query_dim)?,
            to_k: proj("to_k", context_dim)?,
            to_v: proj("to_v", context_dim)?,
            to_out: linear(inner, query_dim, vb.pp("to_out.0"))?,
            heads,
            scale: 1.0 / (head_dim as f64).sqrt(),
        })
    }

    /// [B, N, H*D] -> [B, H, N, D]
    fn split_heads(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        Ok(x.reshape((b, n, self.heads, c / self.heads))?
            .transpose(1, 2)?
            .contiguous()?)
    }

    /// `x`: [B, N, C]; `context`: text tokens for cross-attention, `None` for self-attention.
    pub fn forward(
        &self,
        x: &Tensor,
        context: Option<&Tensor>,
        mode: SelfAttentionMode,
    ) -> Result<Tensor> {
        let q = self.split_heads(&self.to_q.forward(x)?)?;
        let (k, v) = match (context, mode) {
            (Some(c), _) => (self.to_k.forward(c)?, self.to_v.forward(c)?),
            (None, SelfAttentionMode::PerSample) => (self.to_k.forward(x)?, self.to_v.forward(x)?),
            (None, SelfAttentionMode::CrossTask) => {
                let b = x.dim(0)?;
                if b % 2 != 0 {
                    return Err(crate::ModelError::Invalid(format!(
                        "cross-task attention needs a batch of [depth; semantic] pairs, got {b} samples"
                    )));
                }
                let half = b / 2;
                let joint = Tensor::cat(&[x.narrow(0, 0, half)?, x.narrow(0, half, half)?], 1)?;
                // One set for both halves: [`attend`] pairs query sample s with key sample
                // s % half.
                (self.to_k.forward(&joint)?, self.to_v.forward(&joint)?)
            }
        };
        let (k, v) = (self.split_heads(&k)?, self.split_heads(&v)?);
        let (b, h, _, _) = q.dims4()?;
        let rows = query_rows_per_chunk(b * h, k.dim(2)?);
        let out = attend(&q, &k, &v, self.scale, rows)?; // [B, H, N, D]
        let (b, h, n, d) = out.dims4()?;
        let out = out.transpose(1, 2)?.reshape((b, n, h * d))?;
        self.to_out.forward(&out)
    }
}

/// GEGLU feed-forward with exact (erf) GELU, as diffusers computes it.
#[derive(Debug, Clone)]
pub struct FeedForward {
    proj: Linear,
    out: Linear,
}

impl FeedForward {
    pub fn new(vb: VarBuilder, dim: usize) -> Result<Self> {
        let inner = dim * 4;
        Ok(Self {
            proj: linear(dim, inner * 2, vb.pp("net.0.proj"))?,
            out: linear(inner, dim, vb.pp("net.2"))?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.out.forward(&geglu(&self.proj.forward(x)?)?)
    }
}

/// diffusers `BasicTransformerBlock`: self-attention, text cross-attention, GEGLU.
#[derive(Debug, Clone)]
pub struct BasicTransformerBlock {
    norm1: LayerNorm,
    attn1: Attention,
    norm2: LayerNorm,
    attn2: Attention,
    norm3: LayerNorm,
    ff: FeedForward,
}

impl BasicTransformerBlock {
    pub fn new(
        vb: VarBuilder,
        dim: usize,
        heads: usize,
        head_dim: usize,
        context_dim: usize,
    ) -> Result<Self> {
        Ok(Self {
            norm1: layer_norm(dim, 1e-5, vb.pp("norm1"))?,
            attn1: Attention::new(vb.pp("attn1"), dim, dim, heads, head_dim, false)?,
            norm2: layer_norm(dim, 1e-5, vb.pp("norm2"))?,
            attn2: Attention::new(vb.pp("attn2"), dim, context_dim, heads, head_dim, false)?,
            norm3: layer_norm(dim, 1e-5, vb.pp("norm3"))?,
            ff: FeedForward::new(vb.pp("ff"), dim)?,
        })
    }

    pub fn forward(&self, x: &Tensor, context: &Tensor, mode: SelfAttentionMode) -> Result<Tensor> {
        let x = (self.attn1.forward(&self.norm1.forward(x)?, None, mode)? + x)?;
        let x = (self
            .attn2
            .forward(&self.norm2.forward(&x)?, Some(context), mode)?
            + x)?;
        Ok((self.ff.forward(&self.norm3.forward(&x)?)? + x)?)
    }
}

enum Projection {
    Linear(Linear),
    Conv(crate::layers::Conv2d),
}

/// diffusers `Transformer2DModel` (one transformer block, as in SD2).
pub struct Transformer2D {
    norm: GroupNorm,
    proj_in: Projection,
    block: BasicTransformerBlock,
    proj_out: Projection,
}

impl Transformer2D {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        vb: VarBuilder,
        channels: usize,
        heads: usize,
        context_dim: usize,
        groups: usize,
        use_linear_projection: bool,
    ) -> Result<Self> {
        let head_dim = channels / heads;
        let proj = |name: &str| -> Result<Projection> {
            Ok(if use_linear_projection {
                Projection::Linear(linear(channels, channels, vb.pp(name))?)
            } else {
                Projection::Conv(conv1x1(vb.pp(name), channels, channels)?)
            })
        };
        Ok(Self {
            norm: group_norm(groups, channels, 1e-6, vb.pp("norm"))?,
            proj_in: proj("proj_in")?,
            block: BasicTransformerBlock::new(
                vb.pp("transformer_blocks.0"),
                channels,
                heads,
                head_dim,
                context_dim,
            )?,
            proj_out: proj("proj_out")?,
        })
    }

    pub fn forward(&self, x: &Tensor, context: &Tensor, mode: SelfAttentionMode) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let residual = x;
        let mut t = self.norm.forward(x)?;
        if let Projection::Conv(p) = &self.proj_in {
            t = p.forward(&t)?;
        }
        let mut t = t.permute((0, 2, 3, 1))?.reshape((b, h * w, c))?;
        if let Projection::Linear(p) = &self.proj_in {
            t = p.forward(&t)?;
        }
        let mut t = self.block.forward(&t, context, mode)?;
        if let Projection::Linear(p) = &self.proj_out {
            t = p.forward(&t)?;
        }
        let mut t = t
            .reshape((b, h, w, c))?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        if let Projection::Conv(p) = &self.proj_out {
            t = p.forward(&t)?;
        }
        Ok((t + residual)?)
    }
}

/// The VAE mid block's single-head spatial self-attention with a residual connection.
#[derive(Debug, Clone)]
pub struct SpatialSelfAttention {
    group_norm: GroupNorm,
    attn: Attention,
}

impl SpatialSelfAttention {
    pub fn new(vb: VarBuilder, channels: usize, groups: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            group_norm: group_norm(groups, channels, eps, vb.pp("group_norm"))?,
            attn: Attention::new(vb, channels, channels, 1, channels, true)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let t = self
            .group_norm
            .forward(x)?
            .reshape((b, c, h * w))?
            .transpose(1, 2)?
            .contiguous()?;
        let t = self.attn.forward(&t, None, SelfAttentionMode::PerSample)?;
        let t = t.transpose(1, 2)?.reshape((b, c, h, w))?;
        Ok((t + x)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).unwrap().abs().unwrap().flatten_all().unwrap();
        d.max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn attention_in_query_chunks_and_in_key_blocks_equal_one_piece() {
        let dev = candle_core::Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (2, 3, 37, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (2, 3, 300, 8), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (2, 3, 300, 8), &dev).unwrap();
        let whole = attend_in_query_chunks(&q, &k, &v, 0.35, 37).unwrap();
        for rows in [1, 5, 36] {
            let chunked = attend_in_query_chunks(&q, &k, &v, 0.35, rows).unwrap();
            let e = max_abs_diff(&chunked, &whole);
            assert!(e < 1e-6, "rows {rows}: {e}");
        }
        // Untracked CPU tensors take the key-block kernel.
        let flash = attend(&q, &k, &v, 0.35, 1).unwrap();
        let e = max_abs_diff(&flash, &whole);
        assert!(e < 1e-6, "flash attention: {e}");
        // 64 MiB of scores: 6 sample-heads x 10 000 keys leave 279 query rows per chunk.
        assert_eq!(query_rows_per_chunk(6, 10_000), 279);
    }

    /// Four query samples over two key samples (a cross-task batch): both routes read key
    /// sample s % 2, as attention over the keys repeated would.
    #[test]
    fn query_samples_share_key_samples() {
        let dev = candle_core::Device::Cpu;
        let q = Tensor::randn(0f32, 1.0, (4, 2, 21, 8), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (2, 2, 50, 8), &dev).unwrap();
        let v = Tensor::randn(0f32, 1.0, (2, 2, 50, 8), &dev).unwrap();
        let repeat = |t: &Tensor| Tensor::cat(&[t, t], 0).unwrap();
        let want = attend_in_query_chunks(&q, &repeat(&k), &repeat(&v), 0.35, 21).unwrap();
        let flash = attend(&q, &k, &v, 0.35, 21).unwrap();
        assert!(max_abs_diff(&flash, &want) < 1e-6);
        // A recorded gradient takes candle's route.
        let tracked = candle_core::Var::from_tensor(&k).unwrap();
        let chunks = attend(&q, tracked.as_tensor(), &v, 0.35, 5).unwrap();
        assert!(max_abs_diff(&chunks, &want) < 1e-6);
        let three = Tensor::randn(0f32, 1.0, (3, 2, 50, 8), &dev).unwrap();
        assert!(attend(&q, &three, &three, 0.35, 21).is_err());
    }
    use candle_core::{DType, Device};
    use std::collections::HashMap;

    /// A hand-computed toy: identity projections, 1 head, C = 2, N = 2, batch [depth; semantic].
    #[test]
    fn cross_task_attention_matches_the_toy_numbers() {
        let dev = Device::Cpu;
        let eye = Tensor::eye(2, DType::F32, &dev).unwrap();
        let mut w = HashMap::new();
        for n in ["to_q", "to_k", "to_v", "to_out.0"] {
            w.insert(format!("{n}.weight"), eye.clone());
        }
        w.insert(
            "to_out.0.bias".into(),
            Tensor::zeros(2, DType::F32, &dev).unwrap(),
        );
        let vb = VarBuilder::from_tensors(w, DType::F32, &dev);
        let attn = Attention::new(vb, 2, 2, 1, 2, false).unwrap();
        let x = Tensor::new(&[[[1f32, 0.], [0., 1.]], [[0.5, 0.5], [1., -1.]]], &dev).unwrap();
        let joint: Vec<Vec<Vec<f32>>> = attn
            .forward(&x, None, SelfAttentionMode::CrossTask)
            .unwrap()
            .to_vec3()
            .unwrap();
        let want = [
            [[0.73581, -0.04877], [0.44590, 0.45439]],
            [[0.59483, 0.21550], [0.86992, -0.40870]],
        ];
        let plain: Vec<Vec<Vec<f32>>> = attn
            .forward(&x, None, SelfAttentionMode::PerSample)
            .unwrap()
            .to_vec3()
            .unwrap();
        let want_plain = [
            [[0.66976, 0.33024], [0.33024, 0.66976]],
            [[0.70626, -0.11878], [0.90221, -0.70664]],
        ];
        for b in 0..2 {
            for n in 0..2 {
                for c in 0..2 {
                    assert!((joint[b][n][c] - want[b][n][c]).abs() < 1e-4, "{joint:?}");
                    assert!(
                        (plain[b][n][c] - want_plain[b][n][c]).abs() < 1e-4,
                        "{plain:?}"
                    );
                }
            }
        }
    }
}
