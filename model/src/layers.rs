//! The layers whose fastest candle path either records no gradient or is slow on CPU, each
//! choosing its implementation per call.
//!
//! - Inference (no tensor in the op tracks a gradient, f32 on CPU): the direct kernels of
//!   [`crate::kernels`] for convolutions and GroupNorm, candle's fused LayerNorm and
//!   `softmax_last_dim`.
//! - Training (the input or the weights are `Var`s or depend on them): differentiable
//!   formulations. candle's fused LayerNorm and `softmax_last_dim` record NO backward, so a
//!   model using them trains silently wrong (`../shared/notes/candle.md`).

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Conv2dConfig, VarBuilder};

use crate::error::Result;
use crate::kernels::{self, ConvShape};

/// True when `t` is an f32 CPU tensor outside any autograd graph: the direct kernels apply.
fn inference_cpu(ts: &[&Tensor]) -> bool {
    ts.iter()
        .all(|t| matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32 && !t.track_op())
}

/// A contiguous f32 copy of a CPU tensor's values (cheap next to the kernels that read it).
fn values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

/// 2-D convolution with a square kernel (`weight` [Cout, Cin, k, k]).
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    config: Conv2dConfig,
}

impl Conv2d {
    pub fn new(weight: Tensor, bias: Option<Tensor>, config: Conv2dConfig) -> Self {
        Self {
            weight,
            bias,
            config,
        }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (cout, cin, kh, kw) = self.weight.dims4()?;
        let (b, xc, h, w) = x.dims4()?;
        let c = &self.config;
        // Measured on 2 cores: the direct kernel wins on long rows with few input channels
        // (full-resolution VAE layers, 2-3x); gemm wins on short rows or wide channels.
        let direct = kh == kw
            && xc == cin
            && w >= 96
            && cin * kh * kw <= 16 * 9
            && c.groups == 1
            && c.dilation == 1
            && h + 2 * c.padding >= kh
            && w + 2 * c.padding >= kw
            && inference_cpu(&[x, &self.weight]);
        if !direct {
            let y = x.conv2d(&self.weight, c.padding, c.stride, c.dilation, c.groups)?;
            return Ok(match &self.bias {
                Some(bias) => y.broadcast_add(&bias.reshape((1, cout, 1, 1))?)?,
                None => y,
            });
        }
        let shape = ConvShape {
            batch: b,
            cin,
            cout,
            height: h,
            width: w,
            kernel: kh,
            stride: c.stride,
            padding: c.padding,
        };
        let bias = self.bias.as_ref().map(values).transpose()?;
        let out = kernels::conv2d(&values(x)?, &values(&self.weight)?, bias.as_deref(), shape);
        let (ho, wo) = shape.out_size();
        Ok(Tensor::from_vec(out, (b, cout, ho, wo), x.device())?)
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        Conv2d::forward(self, x).map_err(|e| candle_core::Error::Msg(e.to_string()))
    }
}

/// A convolution read from `vb` (`weight`, `bias`), as `candle_nn::conv2d` names them.
pub fn conv2d(
    cin: usize,
    cout: usize,
    kernel: usize,
    config: Conv2dConfig,
    vb: VarBuilder,
) -> Result<Conv2d> {
    let init = candle_nn::init::DEFAULT_KAIMING_NORMAL;
    let weight = vb.get_with_hints((cout, cin, kernel, kernel), "weight", init)?;
    let bound = 1.0 / ((cin * kernel * kernel) as f64).sqrt();
    let bias = vb.get_with_hints(
        cout,
        "bias",
        candle_nn::Init::Uniform {
            lo: -bound,
            up: bound,
        },
    )?;
    Ok(Conv2d::new(weight, Some(bias), config))
}

/// GroupNorm (`weight`, `bias` per channel), with an optional fused SiLU.
#[derive(Debug, Clone)]
pub struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
}

impl GroupNorm {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, false)
    }

    /// `silu(group_norm(x))`, the pre-activation of every resnet and output block.
    pub fn forward_silu(&self, x: &Tensor) -> Result<Tensor> {
        self.apply(x, true)
    }

    fn apply(&self, x: &Tensor, silu: bool) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        if dims.len() < 3 || dims[1] % self.groups != 0 {
            return Err(crate::ModelError::Invalid(format!(
                "group norm over {dims:?}: channels must be a multiple of {}",
                self.groups
            )));
        }
        let (b, c) = (dims[0], dims[1]);
        if !inference_cpu(&[x, &self.weight, &self.bias]) {
            let y = candle_nn::GroupNorm::new(
                self.weight.clone(),
                self.bias.clone(),
                c,
                self.groups,
                self.eps,
            )?
            .forward(x)?;
            return Ok(if silu { y.silu()? } else { y });
        }
        let spatial = dims[2..].iter().product();
        let out = kernels::group_norm(
            &values(x)?,
            b,
            c,
            spatial,
            self.groups,
            self.eps,
            &values(&self.weight)?,
            &values(&self.bias)?,
            silu,
        );
        Ok(Tensor::from_vec(out, dims, x.device())?)
    }
}

pub fn group_norm(groups: usize, channels: usize, eps: f64, vb: VarBuilder) -> Result<GroupNorm> {
    Ok(GroupNorm {
        weight: vb.get_with_hints(channels, "weight", candle_nn::Init::Const(1.0))?,
        bias: vb.get_with_hints(channels, "bias", candle_nn::Init::Const(0.0))?,
        groups,
        eps,
    })
}

/// LayerNorm over the last dimension, with weight and bias.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.is_contiguous() && !(x.track_op() || self.weight.track_op() || self.bias.track_op()) {
            return Ok(candle_nn::ops::layer_norm(
                x,
                &self.weight,
                &self.bias,
                self.eps as f32,
            )?);
        }
        let mean = x.mean_keepdim(D::Minus1)?;
        let centred = x.broadcast_sub(&mean)?;
        let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
        let normed = centred.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        Ok(normed
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)?)
    }
}

pub fn layer_norm(dim: usize, eps: f64, vb: VarBuilder) -> Result<LayerNorm> {
    Ok(LayerNorm {
        weight: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?,
        bias: vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?,
        eps,
    })
}

/// Softmax over the last dimension: fused when no gradient is recorded.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    Ok(if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)?
    } else {
        candle_nn::ops::softmax_last_dim(x)?
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap()
    }

    #[test]
    fn direct_convolution_matches_candle_for_every_stride_padding_and_kernel() {
        let dev = Device::Cpu;
        for (k, stride, padding, h, w) in [
            (3, 1, 1, 9, 113),
            (3, 2, 0, 10, 120),
            (3, 2, 1, 9, 97),
            (1, 1, 0, 5, 100),
            (3, 1, 1, 1, 1),
        ] {
            let x = Tensor::randn(0f32, 1., (2, 5, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (4, 5, k, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1., 4, &dev).unwrap();
            let cfg = Conv2dConfig {
                padding,
                stride,
                ..Default::default()
            };
            let ours = Conv2d::new(wt.clone(), Some(b.clone()), cfg)
                .forward(&x)
                .unwrap();
            let want = x
                .conv2d(&wt, padding, stride, 1, 1)
                .unwrap()
                .broadcast_add(&b.reshape((1, 4, 1, 1)).unwrap())
                .unwrap();
            assert_eq!(ours.dims(), want.dims(), "k{k} s{stride} p{padding}");
            let e = max_abs(&ours, &want);
            assert!(e < 1e-4, "k{k} s{stride} p{padding}: {e}");
        }
    }

    #[test]
    fn fused_group_norm_matches_candle_with_and_without_silu() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (2, 8, 6, 5), &dev)
            .unwrap()
            .affine(3.0, 1.5)
            .unwrap();
        let w = Tensor::randn(0f32, 1., 8, &dev).unwrap();
        let b = Tensor::randn(0f32, 1., 8, &dev).unwrap();
        let ours = GroupNorm {
            weight: w.clone(),
            bias: b.clone(),
            groups: 4,
            eps: 1e-6,
        };
        let want = candle_nn::GroupNorm::new(w, b, 8, 4, 1e-6)
            .unwrap()
            .forward(&x)
            .unwrap();
        assert!(max_abs(&ours.forward(&x).unwrap(), &want) < 1e-5);
        let want_silu = want.silu().unwrap();
        assert!(max_abs(&ours.forward_silu(&x).unwrap(), &want_silu) < 1e-5);
    }

    /// The training path must give every weight a gradient, and the same values as inference.
    #[test]
    fn training_path_is_differentiable_and_agrees_with_inference() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let same = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let conv = conv2d(4, 8, 3, same, vb.pp("conv")).unwrap();
        let gn = group_norm(4, 8, 1e-6, vb.pp("gn")).unwrap();
        let ln = layer_norm(6, 1e-5, vb.pp("ln")).unwrap();
        let x = Tensor::randn(0f32, 1., (2, 4, 6, 6), &dev).unwrap();
        let y = gn.forward_silu(&conv.forward(&x).unwrap()).unwrap();
        let y = ln.forward(&y.reshape((2, 8 * 6, 6)).unwrap()).unwrap();
        let y = softmax_last_dim(&y).unwrap();
        let loss = (y * Tensor::randn(0f32, 1., (2, 48, 6), &dev).unwrap())
            .unwrap()
            .sum_all()
            .unwrap();
        let grads = loss.backward().unwrap();
        for (name, var) in varmap.data().lock().unwrap().iter() {
            let g = grads.get(var.as_tensor());
            let g = g.unwrap_or_else(|| panic!("{name}: no gradient"));
            let n: f32 = g.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
            assert!(n > 0.0, "{name}: zero gradient");
        }
        // Same weights as plain tensors take the inference kernels; the values agree.
        let detached = |t: &Tensor| t.detach();
        let conv_i = Conv2d::new(
            detached(&conv.weight),
            conv.bias.as_ref().map(detached),
            conv.config,
        );
        let gn_i = GroupNorm {
            weight: detached(&gn.weight),
            bias: detached(&gn.bias),
            ..gn.clone()
        };
        let a = gn.forward_silu(&conv.forward(&x).unwrap()).unwrap();
        let b = gn_i.forward_silu(&conv_i.forward(&x).unwrap()).unwrap();
        assert!(max_abs(&a, &b) < 1e-5);
    }
}
