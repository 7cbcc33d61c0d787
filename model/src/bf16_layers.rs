//! The bf16 route of the layers that own a matrix product, taken in a bf16 pass
//! ([`crate::precision`]): convolutions that would run im2col + gemm or a 1x1 gemm, and
//! linear layers. Their weights are rounded and packed once, on first use, and kept next to
//! the f32 ones (half their size again).

use std::sync::OnceLock;

use candle_core::{Module, Tensor};
use candle_nn::VarBuilder;

use crate::bf16::{self, Bf16Panels, Bf16Rows, Product};
use crate::error::Result;
use crate::kernels::{self, ConvShape};
use crate::layers::{values, with_values};
use crate::precision::{self, Precision};

/// im2col values per band of output rows: 4 MB of f32 (and 2 MB once packed), so that a
/// band is packed while its columns are still in the cache.
const BAND_VALUES: usize = 1 << 20;

/// A convolution in bf16: `weight` is `[Cout, Cin * k * k]` packed; 1x1 kernels at stride
/// 1 without padding multiply the input planes themselves, others im2col in bands of rows.
pub(crate) fn conv2d(
    x: &Tensor,
    weight: &Bf16Rows,
    bias: Option<&[f32]>,
    s: ConvShape,
) -> Result<Tensor> {
    let (ho, wo) = s.out_size();
    let plane = ho * wo;
    let taps = s.cin * s.kernel * s.kernel;
    let mut out = vec![0f32; s.batch * s.cout * plane];
    if s.kernel == 1 && s.stride == 1 && s.padding == 0 {
        with_values(x, |x| -> Result<()> {
            let samples = x.chunks_exact(s.cin * plane);
            for (xs, dst) in samples.zip(out.chunks_exact_mut(s.cout * plane)) {
                let b = Bf16Panels::from_rows(xs, s.cin, plane);
                bf16::matmul(weight, &b, product(dst, plane, bias))?;
            }
            Ok(())
        })??;
    } else {
        let xp = with_values(x, |x| kernels::padded_planes(x, s))?;
        let band_rows = (BAND_VALUES / (taps * wo).max(1)).clamp(1, ho.max(1));
        for sample in 0..s.batch {
            for oy in (0..ho).step_by(band_rows) {
                let rows = oy..(oy + band_rows).min(ho);
                let b = im2col_panels(&xp, s, sample, rows.clone());
                let first = sample * s.cout * plane + rows.start * wo;
                bf16::matmul(weight, &b, product(&mut out[first..], plane, bias))?;
            }
        }
    }
    Ok(Tensor::from_vec(
        out,
        (s.batch, s.cout, ho, wo),
        x.device(),
    )?)
}

/// The im2col columns of output rows `rows` of sample `sample` (`[Cin * k * k, rows.len() *
/// Wo]`, as [`kernels::im2col_band`] builds them) packed straight from the padded planes
/// `xp` of [`kernels::padded_planes`]: the f32 columns, 9x the input, are never written.
fn im2col_panels(
    xp: &[f32],
    s: ConvShape,
    sample: usize,
    rows: std::ops::Range<usize>,
) -> Bf16Panels {
    let (_, wo) = s.out_size();
    let (k, st) = (s.kernel, s.stride);
    let (hp, wp) = (s.height + 2 * s.padding, s.width + 2 * s.padding);
    let planes = &xp[sample * s.cin * hp * wp..(sample + 1) * s.cin * hp * wp];
    let tap_start: Vec<usize> = (0..s.cin * k * k)
        .map(|t| {
            let (ci, ky, kx) = (t / (k * k), (t / k) % k, t % k);
            ci * hp * wp + ky * wp + kx
        })
        .collect();
    let pixel_start: Vec<usize> = rows
        .flat_map(|oy| (0..wo).map(move |ox| oy * st * wp + ox * st))
        .collect();
    Bf16Panels::gathered(planes, &tap_start, &pixel_start)
}

fn product<'a>(out: &'a mut [f32], row_stride: usize, row_bias: Option<&'a [f32]>) -> Product<'a> {
    Product {
        out,
        row_stride,
        row_bias,
        col_bias: None,
    }
}

/// A linear layer, `x W^T + b` over the last dimension, in bf16 in a bf16 pass on CPU f32
/// tensors that record no gradient, and as candle's `Linear` otherwise.
#[derive(Debug, Clone)]
pub struct Linear {
    inner: candle_nn::Linear,
    /// `W^T` packed, built on the first bf16 call.
    packed: OnceLock<Bf16Panels>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            inner: candle_nn::Linear::new(weight, bias),
            packed: OnceLock::new(),
        }
    }

    pub fn weight(&self) -> &Tensor {
        self.inner.weight()
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let w = self.inner.weight();
        let bf16_pass = precision::current() == Precision::Bf16
            && x.device().is_cpu()
            && x.dtype() == candle_core::DType::F32
            && w.dtype() == candle_core::DType::F32
            && !x.track_op()
            && !w.track_op();
        if !bf16_pass {
            return Ok(self.inner.forward(x)?);
        }
        let (out_dim, k) = w.dims2()?;
        let packed = match self.packed.get() {
            Some(p) => p,
            None => {
                let built = Bf16Panels::from_columns(&values(w)?, out_dim, k);
                self.packed.get_or_init(|| built)
            }
        };
        let rows = x.elem_count() / k.max(1);
        let a = with_values(x, |x| Bf16Rows::new(x, rows, k))?;
        let bias = self.inner.bias().map(values).transpose()?;
        let mut out = vec![0f32; rows * out_dim];
        bf16::matmul(
            &a,
            packed,
            Product {
                out: &mut out,
                row_stride: out_dim,
                row_bias: None,
                col_bias: bias.as_deref(),
            },
        )?;
        let mut dims = x.dims().to_vec();
        if let Some(last) = dims.last_mut() {
            *last = out_dim;
        }
        Ok(Tensor::from_vec(out, dims, x.device())?)
    }
}

/// candle_nn's `linear` (its weight and bias, with its initialisation when `vb` creates
/// them), as a [`Linear`].
pub fn linear(din: usize, dout: usize, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear::from(candle_nn::linear(din, dout, vb)?))
}

/// candle_nn's `linear_no_bias`, as a [`Linear`].
pub fn linear_no_bias(din: usize, dout: usize, vb: VarBuilder) -> Result<Linear> {
    Ok(Linear::from(candle_nn::linear_no_bias(din, dout, vb)?))
}

impl From<candle_nn::Linear> for Linear {
    fn from(inner: candle_nn::Linear) -> Self {
        Self {
            inner,
            packed: OnceLock::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The bf16 convolution (im2col packed in bands, and 1x1 on the planes) against the f32
    /// direct kernel: strides 1 and 2, padding 0 and 1, panels running across output rows,
    /// bands of one row, a batch of two.
    #[test]
    fn a_bf16_convolution_stays_within_bf16_rounding_of_the_f32_one() {
        if !bf16::native_bf16() {
            return;
        }
        let values = crate::test_util::pattern;
        for (cin, cout, h, w, kernel, stride, padding) in [
            (5, 14, 9, 37, 3, 1, 1),
            (7, 13, 10, 40, 3, 2, 1),
            (6, 9, 7, 33, 3, 2, 0),
            (40, 30, 3, 990, 3, 1, 1),
            (9, 17, 6, 21, 1, 1, 0),
        ] {
            let s = ConvShape {
                batch: 2,
                cin,
                cout,
                height: h,
                width: w,
                kernel,
                stride,
                padding,
            };
            let x = values(s.batch * cin * h * w, 1);
            let weight = values(cout * cin * kernel * kernel, 2);
            let bias = values(cout, 3);
            let want = kernels::conv2d(&x, &weight, Some(&bias), s);
            let packed = Bf16Rows::new(&weight, cout, cin * kernel * kernel);
            let xt = Tensor::from_vec(x, (2, cin, h, w), &Device::Cpu).unwrap();
            let got = conv2d(&xt, &packed, Some(&bias), s).unwrap();
            let got = got.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(got.len(), want.len());
            // Each product of two rounded values is off by at most 2^-8 of the exact one.
            let taps = (cin * kernel * kernel) as f32;
            let worst = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst > 0.0 && worst < taps / 128.0, "{s:?}: worst {worst}");
        }
    }

    /// The bf16 pass against the f32 one: within bf16's rounding of the operands (8
    /// significant bits), and the f32 result outside a bf16 pass and where a gradient is
    /// recorded. Without AVX512-BF16 the bf16 pass refuses.
    #[test]
    fn a_linear_layer_in_a_bf16_pass_stays_within_bf16_rounding() {
        let cpu = &Device::Cpu;
        let weight = Tensor::randn(0f32, 0.1, (45, 70), cpu).unwrap();
        let layer = Linear::new(weight, Some(Tensor::randn(0f32, 1.0, 45, cpu).unwrap()));
        let x = Tensor::randn(0f32, 1.0, (2, 9, 70), &Device::Cpu).unwrap();
        let want = layer.forward(&x).unwrap();
        // A gradient-recording input takes candle's f32 product, on any CPU.
        let var = candle_core::Var::from_tensor(&x).unwrap();
        let tracked = precision::scoped(Precision::Bf16, || layer.forward(var.as_tensor()));
        assert_eq!(crate::test_util::max_abs(&tracked.unwrap(), &want), 0.0);

        let got = precision::scoped(Precision::Bf16, || layer.forward(&x));
        if !bf16::native_bf16() {
            assert!(
                matches!(
                    got,
                    Err(crate::error::ModelError::Bf16(
                        bf16::Bf16Error::NoNativeBf16
                    ))
                ),
                "{got:?}"
            );
            return;
        }
        let got = got.unwrap();
        let worst = crate::test_util::max_abs(&got, &want);
        let scale = want.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
        let scale = scale.to_scalar::<f32>().unwrap();
        assert!(worst > 0.0, "the bf16 pass ran in f32");
        assert!(worst < 0.02 * scale, "worst {worst} of {scale}");
    }
}
