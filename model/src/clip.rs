//! The CLIP text encoder, only to compute the empty-prompt embedding once at conversion time.
//!
//! Our own small module rather than candle-transformers' `ClipTextTransformer`, whose config
//! cannot be built from a checkpoint's `config.json` (private fields, presets only) and whose
//! SD2 preset uses tanh-approximated GELU where the checkpoint (and diffusers) use exact GELU.

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{embedding, layer_norm, linear, Embedding, LayerNorm, Linear, VarBuilder};
use serde::Deserialize;

use crate::error::{unsupported, Result};

fn default_eps() -> f64 {
    1e-5
}

/// `text_encoder/config.json` (transformers `CLIPTextConfig`).
#[derive(Debug, Clone, Deserialize)]
pub struct ClipTextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub max_position_embeddings: usize,
    pub hidden_act: String,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
}

#[derive(Debug, Clone, Copy)]
enum Act {
    Gelu,
    QuickGelu,
}

struct Layer {
    ln1: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    ln2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

pub struct ClipTextEncoder {
    token: Embedding,
    position: Embedding,
    layers: Vec<Layer>,
    final_ln: LayerNorm,
    heads: usize,
    act: Act,
    pub config: ClipTextConfig,
}

impl ClipTextEncoder {
    /// `vb` at the text model (`text_model.` in transformers 4 checkpoints such as SD2's, the
    /// root in transformers 5).
    pub fn new(vb: VarBuilder, config: ClipTextConfig) -> Result<Self> {
        let act = match config.hidden_act.as_str() {
            "gelu" => Act::Gelu,
            "quick_gelu" => Act::QuickGelu,
            other => {
                return Err(unsupported(
                    "text_encoder/config.json",
                    "hidden_act",
                    other,
                    "gelu, quick_gelu",
                ))
            }
        };
        if config.num_attention_heads == 0
            || !config
                .hidden_size
                .is_multiple_of(config.num_attention_heads)
        {
            return Err(unsupported(
                "text_encoder/config.json",
                "num_attention_heads",
                config.num_attention_heads,
                "a divisor of hidden_size",
            ));
        }
        let (d, eps) = (config.hidden_size, config.layer_norm_eps);
        let layers = (0..config.num_hidden_layers)
            .map(|i| {
                let l = vb.pp(format!("encoder.layers.{i}"));
                Ok(Layer {
                    ln1: layer_norm(d, eps, l.pp("layer_norm1"))?,
                    q: linear(d, d, l.pp("self_attn.q_proj"))?,
                    k: linear(d, d, l.pp("self_attn.k_proj"))?,
                    v: linear(d, d, l.pp("self_attn.v_proj"))?,
                    out: linear(d, d, l.pp("self_attn.out_proj"))?,
                    ln2: layer_norm(d, eps, l.pp("layer_norm2"))?,
                    fc1: linear(d, config.intermediate_size, l.pp("mlp.fc1"))?,
                    fc2: linear(config.intermediate_size, d, l.pp("mlp.fc2"))?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            token: embedding(config.vocab_size, d, vb.pp("embeddings.token_embedding"))?,
            position: embedding(
                config.max_position_embeddings,
                d,
                vb.pp("embeddings.position_embedding"),
            )?,
            layers,
            final_ln: layer_norm(d, eps, vb.pp("final_layer_norm"))?,
            heads: config.num_attention_heads,
            act,
            config,
        })
    }

    /// Last hidden state (after the final layer norm) of `ids` [1, T], causal attention.
    pub fn forward(&self, ids: &[u32], device: &Device) -> Result<Tensor> {
        let t = ids.len();
        let ids = Tensor::new(ids, device)?.unsqueeze(0)?;
        let pos = Tensor::arange(0u32, t as u32, device)?.unsqueeze(0)?;
        let mut x = (self.token.forward(&ids)? + self.position.forward(&pos)?)?;
        let mask: Vec<f32> = (0..t)
            .flat_map(|i| (0..t).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 }))
            .collect();
        let mask = Tensor::from_vec(mask, (t, t), device)?;
        let d = self.config.hidden_size;
        let hd = d / self.heads;
        for l in &self.layers {
            let h = l.ln1.forward(&x)?;
            let split = |y: Tensor| -> Result<Tensor> {
                Ok(y.reshape((1, t, self.heads, hd))?
                    .transpose(1, 2)?
                    .contiguous()?)
            };
            let q = split((l.q.forward(&h)? * (1.0 / (hd as f64).sqrt()))?)?;
            let k = split(l.k.forward(&h)?)?;
            let v = split(l.v.forward(&h)?)?;
            let scores = q.matmul(&k.t()?)?.broadcast_add(&mask)?;
            let a = candle_nn::ops::softmax(&scores, D::Minus1)?.matmul(&v)?;
            let a = a.transpose(1, 2)?.reshape((1, t, d))?;
            x = (x + l.out.forward(&a)?)?;
            let h = l.fc1.forward(&l.ln2.forward(&x)?)?;
            let h = match self.act {
                Act::Gelu => h.gelu_erf()?,
                Act::QuickGelu => (&h * candle_nn::ops::sigmoid(&(&h * 1.702)?)?)?,
            };
            x = (x + l.fc2.forward(&h)?)?;
        }
        Ok(self.final_ln.forward(&x)?.to_dtype(DType::F32)?)
    }
}
