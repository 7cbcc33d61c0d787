//! Convolutional building blocks shared by the UNet and the VAE.

use candle_core::{DType, Device, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};

use crate::bf16_layers::{linear, Linear};

use crate::kernels;
use crate::layers::{conv2d, group_norm, with_values, Conv2d, GroupNorm};

use crate::error::Result;

fn conv3x3(
    vb: VarBuilder,
    cin: usize,
    cout: usize,
    stride: usize,
    padding: usize,
) -> Result<Conv2d> {
    let cfg = Conv2dConfig {
        padding,
        stride,
        ..Default::default()
    };
    conv2d(cin, cout, 3, cfg, vb)
}

pub fn conv1x1(vb: VarBuilder, cin: usize, cout: usize) -> Result<Conv2d> {
    conv2d(cin, cout, 1, Default::default(), vb)
}

pub fn conv3(vb: VarBuilder, cin: usize, cout: usize) -> Result<Conv2d> {
    conv3x3(vb, cin, cout, 1, 1)
}

/// diffusers `ResnetBlock2D` ("default" time-embedding norm, output scale 1).
#[derive(Debug, Clone)]
pub struct ResnetBlock2D {
    norm1: GroupNorm,
    conv1: Conv2d,
    time_emb_proj: Option<Linear>,
    norm2: GroupNorm,
    conv2: Conv2d,
    conv_shortcut: Option<Conv2d>,
}

impl ResnetBlock2D {
    pub fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        temb_dim: Option<usize>,
        groups: usize,
        eps: f64,
    ) -> Result<Self> {
        Ok(Self {
            norm1: group_norm(groups, cin, eps, vb.pp("norm1"))?,
            conv1: conv3(vb.pp("conv1"), cin, cout)?,
            time_emb_proj: match temb_dim {
                Some(d) => Some(linear(d, cout, vb.pp("time_emb_proj"))?),
                None => None,
            },
            norm2: group_norm(groups, cout, eps, vb.pp("norm2"))?,
            conv2: conv3(vb.pp("conv2"), cout, cout)?,
            conv_shortcut: if cin != cout {
                Some(conv1x1(vb.pp("conv_shortcut"), cin, cout)?)
            } else {
                None
            },
        })
    }

    pub fn forward(&self, x: &Tensor, temb: Option<&Tensor>) -> Result<Tensor> {
        let mut h = self.conv1.forward(&self.norm1.forward_silu(x)?)?;
        if let (Some(proj), Some(t)) = (&self.time_emb_proj, temb) {
            let t = proj.forward(&t.silu()?)?.unsqueeze(2)?.unsqueeze(3)?;
            h = h.broadcast_add(&t)?;
        }
        let h = self.conv2.forward(&self.norm2.forward_silu(&h)?)?;
        let skip = match &self.conv_shortcut {
            Some(c) => c.forward(x)?,
            None => x.clone(),
        };
        Ok((skip + h)?)
    }
}

/// Strided 3x3 convolution halving the resolution. The VAE pads right/bottom by one and uses
/// no conv padding (diffusers `Downsample2D(padding=0)`); the UNet uses padding 1.
#[derive(Debug, Clone)]
pub struct Downsample2D {
    conv: Conv2d,
    asymmetric_pad: bool,
}

impl Downsample2D {
    pub fn new(vb: VarBuilder, channels: usize, asymmetric_pad: bool) -> Result<Self> {
        let padding = if asymmetric_pad { 0 } else { 1 };
        Ok(Self {
            conv: conv3x3(vb.pp("conv"), channels, channels, 2, padding)?,
            asymmetric_pad,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = if self.asymmetric_pad {
            x.pad_with_zeros(2, 0, 1)?.pad_with_zeros(3, 0, 1)?
        } else {
            x.clone()
        };
        self.conv.forward(&x)
    }
}

/// Nearest-neighbour upsampling (x2, or to the skip connection's size when the input was odd)
/// followed by a 3x3 convolution.
#[derive(Debug, Clone)]
pub struct Upsample2D {
    conv: Conv2d,
}

impl Upsample2D {
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        Ok(Self {
            conv: conv3(vb.pp("conv"), channels, channels)?,
        })
    }

    pub fn forward(&self, x: &Tensor, size: Option<(usize, usize)>) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let (th, tw) = size.unwrap_or((2 * h, 2 * w));
        let cpu_f32 = matches!(x.device(), Device::Cpu) && x.dtype() == DType::F32;
        let up = if cpu_f32 && !x.track_op() && (th, tw) == (2 * h, 2 * w) {
            let planes = with_values(x, |x| kernels::upsample_nearest_2x(x, b * c, h, w))?;
            Tensor::from_vec(planes, (b, c, th, tw), x.device())?
        } else {
            x.upsample_nearest2d(th, tw)?
        };
        self.conv.forward(&up)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::values;

    /// The doubling kernel gives candle's nearest upsampling exactly.
    #[test]
    fn nearest_doubling_equals_candles() {
        let dev = Device::Cpu;
        for (b, c, h, w) in [(2, 3, 5, 7), (1, 1, 1, 1), (1, 2, 4, 16)] {
            let x = Tensor::randn(0f32, 1., (b, c, h, w), &dev).unwrap();
            let ours = kernels::upsample_nearest_2x(&values(&x).unwrap(), b * c, h, w);
            let want = x.upsample_nearest2d(2 * h, 2 * w).unwrap();
            assert_eq!(ours, values(&want).unwrap(), "{b}x{c}x{h}x{w}");
        }
    }
}
