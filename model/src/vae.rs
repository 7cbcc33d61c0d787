//! AutoencoderKL (diffusers layout): the encoder returns the posterior mean (no sampling),
//! the decoder maps latents back to images.

use candle_core::Tensor;
use candle_nn::VarBuilder;

use crate::attention::SpatialSelfAttention;
use crate::blocks::{conv1x1, conv3, Downsample2D, ResnetBlock2D, Upsample2D};
use crate::config::VaeConfig;
use crate::error::Result;
use crate::layers::{group_norm, Conv2d, GroupNorm};

const VAE_EPS: f64 = 1e-6;

struct VaeMid {
    resnet_in: ResnetBlock2D,
    /// `None` when the config sets `mid_block_add_attention: false`: no attention over the
    /// whole image then, whose token count differs between training crops and inference
    /// frames (GroupNorm's statistics still span the image).
    attention: Option<SpatialSelfAttention>,
    resnet_out: ResnetBlock2D,
}

impl VaeMid {
    fn new(vb: VarBuilder, c: usize, groups: usize, attention: bool) -> Result<Self> {
        Ok(Self {
            resnet_in: ResnetBlock2D::new(vb.pp("resnets.0"), c, c, None, groups, VAE_EPS)?,
            attention: if attention {
                Some(SpatialSelfAttention::new(
                    vb.pp("attentions.0"),
                    c,
                    groups,
                    VAE_EPS,
                )?)
            } else {
                None
            },
            resnet_out: ResnetBlock2D::new(vb.pp("resnets.1"), c, c, None, groups, VAE_EPS)?,
        })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = self.resnet_in.forward(x, None)?;
        let x = match &self.attention {
            Some(a) => a.forward(&x)?,
            None => x,
        };
        self.resnet_out.forward(&x, None)
    }
}

struct Encoder {
    conv_in: Conv2d,
    down: Vec<(Vec<ResnetBlock2D>, Option<Downsample2D>)>,
    mid: VaeMid,
    norm_out: GroupNorm,
    conv_out: Conv2d,
}

struct Decoder {
    conv_in: Conv2d,
    mid: VaeMid,
    up: Vec<(Vec<ResnetBlock2D>, Option<Upsample2D>)>,
    norm_out: GroupNorm,
    conv_out: Conv2d,
}

pub struct Vae {
    pub config: VaeConfig,
    encoder: Encoder,
    quant_conv: Conv2d,
    post_quant_conv: Conv2d,
    decoder: Decoder,
    /// Checked before every resnet block: full-resolution blocks of a large frame are the
    /// slowest steps of a prediction.
    pub interrupt: crate::Interrupt,
}

impl Vae {
    pub fn new(vb: VarBuilder, config: VaeConfig) -> Result<Self> {
        config.check()?;
        let ch = &config.block_out_channels;
        let g = config.norm_num_groups;
        let lat = config.latent_channels;
        let layers = config.layers_per_block;
        let mid_attention = config.mid_block_add_attention.unwrap_or(true);

        let ve = vb.pp("encoder");
        let mut down = Vec::new();
        let mut cin = ch[0];
        for (i, &cout) in ch.iter().enumerate() {
            let vb_b = ve.pp(format!("down_blocks.{i}"));
            let resnets = (0..layers)
                .map(|j| {
                    let rin = if j == 0 { cin } else { cout };
                    ResnetBlock2D::new(vb_b.pp(format!("resnets.{j}")), rin, cout, None, g, VAE_EPS)
                })
                .collect::<Result<Vec<_>>>()?;
            let ds = if i + 1 < ch.len() {
                Some(Downsample2D::new(vb_b.pp("downsamplers.0"), cout, true)?)
            } else {
                None
            };
            down.push((resnets, ds));
            cin = cout;
        }
        let last = ch[ch.len() - 1];
        let encoder = Encoder {
            conv_in: conv3(ve.pp("conv_in"), config.in_channels, ch[0])?,
            down,
            mid: VaeMid::new(ve.pp("mid_block"), last, g, mid_attention)?,
            norm_out: group_norm(g, last, VAE_EPS, ve.pp("conv_norm_out"))?,
            conv_out: conv3(ve.pp("conv_out"), last, 2 * lat)?,
        };

        let vd = vb.pp("decoder");
        let rev: Vec<usize> = ch.iter().rev().copied().collect();
        let mut up = Vec::new();
        let mut prev = rev[0];
        for (i, &cout) in rev.iter().enumerate() {
            let vb_b = vd.pp(format!("up_blocks.{i}"));
            let resnets = (0..=layers)
                .map(|j| {
                    let rin = if j == 0 { prev } else { cout };
                    ResnetBlock2D::new(vb_b.pp(format!("resnets.{j}")), rin, cout, None, g, VAE_EPS)
                })
                .collect::<Result<Vec<_>>>()?;
            let us = if i + 1 < rev.len() {
                Some(Upsample2D::new(vb_b.pp("upsamplers.0"), cout)?)
            } else {
                None
            };
            up.push((resnets, us));
            prev = cout;
        }
        let decoder = Decoder {
            conv_in: conv3(vd.pp("conv_in"), lat, last)?,
            mid: VaeMid::new(vd.pp("mid_block"), last, g, mid_attention)?,
            up,
            norm_out: group_norm(g, ch[0], VAE_EPS, vd.pp("conv_norm_out"))?,
            conv_out: conv3(vd.pp("conv_out"), ch[0], config.out_channels)?,
        };
        Ok(Self {
            quant_conv: conv1x1(vb.pp("quant_conv"), 2 * lat, 2 * lat)?,
            post_quant_conv: conv1x1(vb.pp("post_quant_conv"), lat, lat)?,
            encoder,
            decoder,
            interrupt: crate::Interrupt::new(),
            config,
        })
    }

    /// Posterior mean of `image` [B, 3, H, W] in [-1, 1] (H, W multiples of the downsampling
    /// factor), unscaled: multiply by `config.scaling_factor` for the UNet.
    pub fn encode_mean(&self, image: &Tensor) -> Result<Tensor> {
        Ok(self
            .encode_moments(image)?
            .narrow(1, 0, self.config.latent_channels)?)
    }

    /// The posterior's mean and log-variance, `[B, 2 * latent, h, w]` in that order (training
    /// samples from it and penalises its KL divergence).
    pub fn encode_moments(&self, image: &Tensor) -> Result<Tensor> {
        let e = &self.encoder;
        let mut x = e.conv_in.forward(image)?;
        for (resnets, ds) in &e.down {
            for r in resnets {
                self.interrupt.check()?;
                x = r.forward(&x, None)?;
            }
            if let Some(ds) = ds {
                x = ds.forward(&x)?;
            }
        }
        let x = e.mid.forward(&x)?;
        let x = e.conv_out.forward(&e.norm_out.forward_silu(&x)?)?;
        self.quant_conv.forward(&x)
    }

    /// Image [B, 3, H, W] from unscaled latents [B, latent, h, w].
    pub fn decode(&self, latent: &Tensor) -> Result<Tensor> {
        let d = &self.decoder;
        let x = self.post_quant_conv.forward(latent)?;
        let mut x = d.mid.forward(&d.conv_in.forward(&x)?)?;
        for (resnets, us) in &d.up {
            for r in resnets {
                self.interrupt.check()?;
                x = r.forward(&x, None)?;
            }
            if let Some(us) = us {
                x = us.forward(&x, None)?;
            }
        }
        d.conv_out.forward(&d.norm_out.forward_silu(&x)?)
    }
}
