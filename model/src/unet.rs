//! The SD2 UNet (diffusers `UNet2DConditionModel`) with DidSee's additions: a 12-channel
//! input, the task switcher added to the time embedding, and cross-task self-attention.

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use crate::layers::{group_norm, Conv2d, GroupNorm};

use crate::attention::{SelfAttentionMode, Transformer2D};
use crate::blocks::{conv3, Downsample2D, ResnetBlock2D, Upsample2D};
use crate::config::UNetConfig;
use crate::embeddings::{TimestepEmbedding, Timesteps};
use crate::error::{ModelError, Result};

struct DownBlock {
    resnets: Vec<ResnetBlock2D>,
    attentions: Vec<Transformer2D>,
    downsampler: Option<Downsample2D>,
}

struct UpBlock {
    resnets: Vec<ResnetBlock2D>,
    attentions: Vec<Transformer2D>,
    upsampler: Option<Upsample2D>,
}

struct MidBlock {
    resnet_in: ResnetBlock2D,
    attention: Transformer2D,
    resnet_out: ResnetBlock2D,
}

pub struct UNet {
    pub config: UNetConfig,
    time_proj: Timesteps,
    time_embedding: TimestepEmbedding,
    class_embedding: Option<TimestepEmbedding>,
    conv_in: Conv2d,
    down: Vec<DownBlock>,
    /// None where the config says `mid_block_type: null`.
    mid: Option<MidBlock>,
    up: Vec<UpBlock>,
    conv_norm_out: GroupNorm,
    conv_out: Conv2d,
    self_attention: SelfAttentionMode,
    /// Checked before every resnet block: a raised flag ends `forward` early.
    pub interrupt: crate::Interrupt,
}

impl UNet {
    /// Builds the UNet from its config; `self_attention` selects stock or cross-task attn1.
    pub fn new(
        vb: VarBuilder,
        config: UNetConfig,
        self_attention: SelfAttentionMode,
    ) -> Result<Self> {
        config.check()?;
        let c = &config;
        let ch = &c.block_out_channels;
        let heads = c.heads();
        let temb = ch[0] * 4;
        let groups = c.norm_num_groups;
        let eps = c.norm_eps;
        let transformer = |vb: VarBuilder, channels: usize, heads: usize| {
            Transformer2D::new(
                vb,
                channels,
                heads,
                c.cross_attention_dim,
                groups,
                c.use_linear_projection,
            )
        };
        let class_embedding = match c.class_embed_type.as_deref() {
            Some(_) => {
                let dim = c.projection_class_embeddings_input_dim.unwrap_or(4);
                Some(TimestepEmbedding::new(vb.pp("class_embedding"), dim, temb)?)
            }
            None => None,
        };
        let mut down = Vec::new();
        let mut cin = ch[0];
        for (i, kind) in c.down_block_types.iter().enumerate() {
            let cout = ch[i];
            let vb_b = vb.pp(format!("down_blocks.{i}"));
            let mut resnets = Vec::new();
            let mut attentions = Vec::new();
            for j in 0..c.layers_per_block {
                let rin = if j == 0 { cin } else { cout };
                resnets.push(ResnetBlock2D::new(
                    vb_b.pp(format!("resnets.{j}")),
                    rin,
                    cout,
                    Some(temb),
                    groups,
                    eps,
                )?);
                if kind == "CrossAttnDownBlock2D" {
                    attentions.push(transformer(
                        vb_b.pp(format!("attentions.{j}")),
                        cout,
                        heads[i],
                    )?);
                }
            }
            let is_final = i + 1 == ch.len();
            let downsampler = if is_final {
                None
            } else {
                Some(Downsample2D::new(vb_b.pp("downsamplers.0"), cout, false)?)
            };
            down.push(DownBlock {
                resnets,
                attentions,
                downsampler,
            });
            cin = cout;
        }
        let last = *ch
            .last()
            .ok_or_else(|| ModelError::Invalid("empty block_out_channels".into()))?;
        let vb_m = vb.pp("mid_block");
        let mid = if matches!(c.mid_block_type, Some(None)) {
            None
        } else {
            Some(MidBlock {
                resnet_in: ResnetBlock2D::new(
                    vb_m.pp("resnets.0"),
                    last,
                    last,
                    Some(temb),
                    groups,
                    eps,
                )?,
                attention: transformer(vb_m.pp("attentions.0"), last, *heads.last().unwrap_or(&1))?,
                resnet_out: ResnetBlock2D::new(
                    vb_m.pp("resnets.1"),
                    last,
                    last,
                    Some(temb),
                    groups,
                    eps,
                )?,
            })
        };
        let rev: Vec<usize> = ch.iter().rev().copied().collect();
        let rev_heads: Vec<usize> = heads.iter().rev().copied().collect();
        let mut up = Vec::new();
        let mut prev_out = rev[0];
        for (i, kind) in c.up_block_types.iter().enumerate() {
            let cout = rev[i];
            let cin = rev[(i + 1).min(rev.len() - 1)];
            let vb_b = vb.pp(format!("up_blocks.{i}"));
            let mut resnets = Vec::new();
            let mut attentions = Vec::new();
            for j in 0..=c.layers_per_block {
                let skip = if j == c.layers_per_block { cin } else { cout };
                let rin = if j == 0 { prev_out } else { cout };
                resnets.push(ResnetBlock2D::new(
                    vb_b.pp(format!("resnets.{j}")),
                    rin + skip,
                    cout,
                    Some(temb),
                    groups,
                    eps,
                )?);
                if kind == "CrossAttnUpBlock2D" {
                    attentions.push(transformer(
                        vb_b.pp(format!("attentions.{j}")),
                        cout,
                        rev_heads[i],
                    )?);
                }
            }
            let is_final = i + 1 == rev.len();
            let upsampler = if is_final {
                None
            } else {
                Some(Upsample2D::new(vb_b.pp("upsamplers.0"), cout)?)
            };
            up.push(UpBlock {
                resnets,
                attentions,
                upsampler,
            });
            prev_out = cout;
        }
        Ok(Self {
            time_proj: Timesteps::new(ch[0], c.flip_sin_to_cos, c.freq_shift),
            time_embedding: TimestepEmbedding::new(vb.pp("time_embedding"), ch[0], temb)?,
            class_embedding,
            conv_in: conv3(vb.pp("conv_in"), c.in_channels, ch[0])?,
            down,
            mid,
            up,
            conv_norm_out: group_norm(groups, ch[0], eps, vb.pp("conv_norm_out"))?,
            conv_out: conv3(vb.pp("conv_out"), ch[0], c.out_channels)?,
            self_attention,
            interrupt: crate::Interrupt::new(),
            config,
        })
    }

    pub fn has_task_switcher(&self) -> bool {
        self.class_embedding.is_some()
    }

    /// `sample` [B, in, h, w]; `timesteps` [B] (one per sample); `class_labels` [B, D] for the
    /// task switcher; `context` [B, T, cross_dim]. Returns [B, out, h, w].
    pub fn forward(
        &self,
        sample: &Tensor,
        timesteps: &Tensor,
        class_labels: Option<&Tensor>,
        context: &Tensor,
    ) -> Result<Tensor> {
        let mut emb = self
            .time_embedding
            .forward(&self.time_proj.forward(timesteps)?)?;
        match (&self.class_embedding, class_labels) {
            (Some(ce), Some(labels)) => emb = (emb + ce.forward(labels)?)?,
            (Some(_), None) => {
                return Err(ModelError::Invalid(
                    "this UNet has a task switcher (class embedding): class_labels are required"
                        .into(),
                ))
            }
            (None, _) => {}
        }
        let mode = self.self_attention;
        let mut x = self.conv_in.forward(sample)?;
        let mut skips = vec![x.clone()];
        for block in &self.down {
            for (j, resnet) in block.resnets.iter().enumerate() {
                self.interrupt.check()?;
                x = resnet.forward(&x, Some(&emb))?;
                if let Some(attn) = block.attentions.get(j) {
                    x = attn.forward(&x, context, mode)?;
                }
                skips.push(x.clone());
            }
            if let Some(ds) = &block.downsampler {
                x = ds.forward(&x)?;
                skips.push(x.clone());
            }
        }
        if let Some(mid) = &self.mid {
            self.interrupt.check()?;
            x = mid.resnet_in.forward(&x, Some(&emb))?;
            x = mid.attention.forward(&x, context, mode)?;
            x = mid.resnet_out.forward(&x, Some(&emb))?;
        }
        for block in &self.up {
            for (j, resnet) in block.resnets.iter().enumerate() {
                let skip = skips
                    .pop()
                    .ok_or_else(|| ModelError::Invalid("UNet skip connections ran out".into()))?;
                self.interrupt.check()?;
                x = resnet.forward(&Tensor::cat(&[&x, &skip], 1)?, Some(&emb))?;
                if let Some(attn) = block.attentions.get(j) {
                    x = attn.forward(&x, context, mode)?;
                }
            }
            if let Some(us) = &block.upsampler {
                // Upsample to the next skip's size: exact for latents that are not a multiple
                // of the total downsampling factor (diffusers' `upsample_size`).
                let size = match skips.last() {
                    Some(s) => {
                        let (_, _, h, w) = s.dims4()?;
                        Some((h, w))
                    }
                    None => None,
                };
                x = us.forward(&x, size)?;
            }
        }
        let x = self.conv_norm_out.forward_silu(&x)?;
        self.conv_out.forward(&x)
    }
}
