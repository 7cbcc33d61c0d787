//! The layers whose stock candle path either records no gradient or is slow on CPU, each
//! choosing its implementation per call.
//!
//! - Convolutions with few input channels and every GroupNorm (f32, CPU) run this project's
//!   direct kernels ([`crate::kernels`]) as candle custom ops with hand-written backward
//!   passes (tested against candle's own): candle's im2col convolution and its composed
//!   GroupNorm backward (strided reductions) were the slowest parts of both inference and
//!   training here. Other convolutions with k > 1 run, in inference, this project's im2col and
//!   one candle matmul per sample (wide 3x3 ones on a CPU without AVX-512: Winograd's F(2x2,
//!   3x3), [`crate::winograd`]), and 1x1 convolutions that matmul on the input itself; in
//!   training, candle's convolution.
//! - LayerNorm: candle's fused kernel, softmax (CPU f32): this project's
//!   ([`kernels::softmax_rows`]), when no tensor in the op tracks a gradient;
//!   differentiable formulations when one does, because the fused ones record NO backward and a
//!   model using them trains silently wrong (in a full SD2 UNet forward and backward, 160 of 686
//!   parameters got no gradient, without an error).

use candle_core::{DType, Device, Module, Tensor, D};
use candle_nn::{Conv2dConfig, VarBuilder};

use crate::error::Result;
use crate::kernels::{self, ConvShape};
use crate::precision::{self, Precision};
use crate::winograd;

/// A contiguous f32 copy of a CPU tensor's values (cheap next to the kernels that read it).
pub(crate) fn values(t: &Tensor) -> Result<Vec<f32>> {
    Ok(t.flatten_all()?.to_vec1::<f32>()?)
}

/// `f` of a tensor's values: read in place when the tensor is a contiguous CPU f32 one (the
/// usual case; a copy of each kernel's input was a tenth of a request's time in memmove),
/// from a [`values`] copy otherwise.
pub(crate) fn with_values<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    {
        let (storage, layout) = t.storage_and_layout();
        if let (candle_core::Storage::Cpu(cpu), Some((start, end))) =
            (&*storage, layout.contiguous_offsets())
        {
            if let Ok(data) = cpu.as_slice::<f32>() {
                return Ok(f(&data[start..end]));
            }
        }
    }
    Ok(f(&values(t)?))
}

/// SiLU: in inference on CPU f32 [`kernels::silu`] (vectorised, in parallel), candle's
/// differentiable op otherwise.
pub fn silu(x: &Tensor) -> Result<Tensor> {
    let cpu_f32 = matches!(x.device(), Device::Cpu) && x.dtype() == DType::F32;
    if !cpu_f32 || x.track_op() {
        return Ok(x.silu()?);
    }
    let y = with_values(x, kernels::silu)?;
    Ok(Tensor::from_vec(y, x.shape(), x.device())?)
}

/// 2-D convolution with a square kernel (`weight` [Cout, Cin, k, k]).
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    config: Conv2dConfig,
    /// `[Cout, Cin*k*k + 1]`, the weight with the bias as its last column, for the im2col
    /// gemm of small layers ([`FOLD_BIAS_MAX_WEIGHTS`]), built on first use. Only inference
    /// takes that path, where the weight is an untracked (immutable) tensor.
    im2col_weight: std::sync::OnceLock<Tensor>,
    /// The weight as `[Cout, Cin*k*k]` in bf16, for a bf16 pass ([`crate::bf16_layers`]).
    bf16_weight: std::sync::OnceLock<crate::bf16::Bf16Rows>,
}

impl Conv2d {
    pub fn new(weight: Tensor, bias: Option<Tensor>, config: Conv2dConfig) -> Self {
        Self {
            weight,
            bias,
            config,
            im2col_weight: std::sync::OnceLock::new(),
            bf16_weight: std::sync::OnceLock::new(),
        }
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (cout, cin, kh, kw) = self.weight.dims4()?;
        let (_, xc, h, w) = x.dims4()?;
        let c = &self.config;
        let cpu_f32 = [x, &self.weight]
            .iter()
            .all(|t| matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32);
        let training = x.track_op() || self.weight.track_op();
        // In inference the direct kernel wins on long rows with few input channels
        // (full-resolution VAE layers), with few output channels (a gemm of 4 rows is
        // mostly packing) and, where its wide AVX2 tile runs, on every layer whose rows
        // stay in the cache or are long (`kernels::has_wide_tile`); im2col + gemm
        // elsewhere. candle's convolution backward (conv_transpose + a vec_dot
        // convolution) is slower than the direct gradients at every size up to 32 input
        // channels (docs/measurements.md).
        let taps = cin * kh * kw;
        let wide = || {
            kernels::has_wide_tile(ConvShape {
                batch: 1,
                cin,
                cout,
                height: h,
                width: w,
                kernel: kh,
                stride: c.stride,
                padding: c.padding,
            })
        };
        // What every route of this project's own takes: a plain square convolution on CPU f32
        // whose padded input holds at least one kernel window.
        let plain = cpu_f32
            && kh == kw
            && xc == cin
            && c.groups == 1
            && c.dilation == 1
            && h + 2 * c.padding >= kh
            && w + 2 * c.padding >= kw;
        if plain
            && !training
            && precision::current() == Precision::F32
            && winograd_pays(self.shape_for(x)?)
        {
            return self.forward_winograd(x);
        }
        let direct = plain
            && if training {
                taps <= 32 * 9
            } else {
                (w >= 96 && taps <= 16 * 9) || (cout <= 8 && taps <= 32 * 9) || wide()
            };
        if direct {
            // The bias is part of the op: a broadcast add's backward is a strided reduction,
            // which cost more than the convolution's own gradients.
            let bias = match &self.bias {
                Some(b) => b.clone(),
                None => Tensor::zeros(cout, DType::F32, x.device())?,
            };
            return Ok(x.contiguous()?.apply_op3(
                &self.weight.contiguous()?,
                &bias,
                DirectConv {
                    kernel: kh,
                    stride: c.stride,
                    padding: c.padding,
                },
            )?);
        }
        let pointwise = kh == 1 && c.stride == 1 && c.padding == 0;
        if plain && !training && (kh > 1 || pointwise) && precision::current() == Precision::Bf16 {
            return self.forward_bf16(x);
        }
        if plain && !training && kh > 1 {
            return self.forward_im2col(x);
        }
        if plain && !training && pointwise {
            return self.forward_pointwise(x);
        }
        let y = x.conv2d(&self.weight, c.padding, c.stride, c.dilation, c.groups)?;
        Ok(match &self.bias {
            Some(bias) => y.broadcast_add(&bias.reshape((1, cout, 1, 1))?)?,
            None => y,
        })
    }
}

/// Values of the transformed input of one band of a Winograd convolution at most (16 MiB).
const WINOGRAD_BAND_VALUES: usize = 1 << 22;

/// Whether inference runs `s` in Winograd's F(2x2, 3x3) form: 3x3 layers of 128 to 512
/// channels each way and at least 256 tiles that would otherwise go to im2col + gemm, on a
/// CPU without AVX-512. On the AMD AVX2 VM of docs/measurements.md ("Winograd
/// convolutions") it ran SD2's autoencoder layers of 128 to 512 channels at 1/2 to 1/8
/// resolution 1.1-1.9x faster than im2col + gemm, and lost to gemm below about 100 tiles
/// (the weights' transform and packing then cost what the products save) and to the wide
/// AVX2 tile on the layers that take it. Wider layers were not measured with enough tiles
/// (the transformed weights of a 1280-channel one would take 105 MB per call), nor gemm's
/// AVX-512 kernels against it.
fn winograd_pays(s: ConvShape) -> bool {
    let (nty, ntx) = winograd::tiles(s.height, s.width);
    s.kernel == 3
        && s.stride == 1
        && s.padding == 1
        && (128..=512).contains(&s.cin)
        && (128..=512).contains(&s.cout)
        && nty * ntx >= 256
        && !kernels::has_wide_tile(s)
        && !kernels::has_avx512()
}

/// Weights of a convolution up to which inference folds the bias into the im2col gemm (a
/// column of the weight against a row of ones, which saves a broadcast add and its thread
/// barrier). The folded weight is a copy, kept for the next call: above this size (the
/// SD2-size UNet's and autoencoder's layers) that copy would double the weights' memory, and
/// the add costs little next to the gemm.
const FOLD_BIAS_MAX_WEIGHTS: usize = 1 << 16;

impl Conv2d {
    /// The geometry of this layer on input `x` (`[B, C, H, W]`).
    fn shape_for(&self, x: &Tensor) -> Result<ConvShape> {
        let (cout, cin, kernel, _) = self.weight.dims4()?;
        let (batch, _, height, width) = x.dims4()?;
        Ok(ConvShape {
            batch,
            cin,
            cout,
            height,
            width,
            kernel,
            stride: self.config.stride,
            padding: self.config.padding,
        })
    }

    /// Inference: [`kernels::im2col`] and one gemm per sample, the bias folded into it for
    /// small layers ([`FOLD_BIAS_MAX_WEIGHTS`]).
    fn forward_im2col(&self, x: &Tensor) -> Result<Tensor> {
        let shape = self.shape_for(x)?;
        let ConvShape {
            batch: b,
            cin,
            cout,
            kernel: k,
            ..
        } = shape;
        let (ho, wo) = shape.out_size();
        let taps = cin * k * k;
        if b * taps * ho * wo > IM2COL_BAND_VALUES {
            let band_rows = (IM2COL_BAND_VALUES / (taps * wo).max(1)).max(1);
            return self.forward_im2col_bands(x, shape, band_rows);
        }
        let folded_bias = self
            .bias
            .as_ref()
            .filter(|_| cout * taps <= FOLD_BIAS_MAX_WEIGHTS);
        let fold = folded_bias.is_some();
        let (weight, rows) = match (folded_bias, self.im2col_weight.get()) {
            (Some(_), Some(built)) => (built.clone(), taps + 1),
            (Some(bias), None) => {
                let weight = self.weight.reshape((cout, taps))?;
                let built = Tensor::cat(&[&weight, &bias.reshape((cout, 1))?], 1)?;
                (self.im2col_weight.get_or_init(|| built).clone(), taps + 1)
            }
            // A view of the weight itself, not a copy.
            (None, _) => (self.weight.reshape((cout, taps))?, taps),
        };
        let cols = Tensor::from_vec(
            with_values(x, |x| kernels::im2col(x, shape, fold))?,
            (b, rows, ho * wo),
            x.device(),
        )?;
        // A broadcast (stride-0) batch of the weight: one gemm per sample, each writing its
        // own [Cout, Ho*Wo] block, so the result is already [B, Cout, Ho, Wo].
        let y = weight
            .unsqueeze(0)?
            .broadcast_as((b, cout, rows))?
            .matmul(&cols)?;
        let y = match (&self.bias, fold) {
            (Some(bias), false) => y.broadcast_add(&bias.reshape((1, cout, 1))?)?,
            _ => y,
        };
        Ok(y.reshape((b, cout, ho, wo))?)
    }

    /// Inference of a 3x3 convolution at stride 1 in Winograd's F(2x2, 3x3) form
    /// ([`crate::winograd`]), in bands of tile rows whose transformed input stays within
    /// [`WINOGRAD_BAND_VALUES`].
    fn forward_winograd(&self, x: &Tensor) -> Result<Tensor> {
        let s = self.shape_for(x)?;
        let (nty, ntx) = winograd::tiles(s.height, s.width);
        let per_row = 16 * s.cin.max(s.cout) * ntx;
        let band_rows = (WINOGRAD_BAND_VALUES / per_row.max(1)).clamp(1, nty.max(1));
        self.forward_winograd_bands(x, s, band_rows)
    }

    /// [`Self::forward_winograd`] in bands of `band_rows` tile rows: per band, the
    /// transformed input, one batched gemm (16 products) against the transformed weights and
    /// the output transform into its place in the output. The weights are transformed per
    /// call: kept, they would add 16/9 of the weights' memory.
    fn forward_winograd_bands(&self, x: &Tensor, s: ConvShape, band_rows: usize) -> Result<Tensor> {
        let (h, w) = (s.height, s.width);
        let (nty, ntx) = winograd::tiles(h, w);
        let u = Tensor::from_vec(
            with_values(&self.weight, |g| {
                winograd::transform_weights(g, s.cout, s.cin)
            })?,
            (16, s.cout, s.cin),
            x.device(),
        )?;
        let bias = match &self.bias {
            Some(b) => values(b)?,
            None => vec![0.0; s.cout],
        };
        let (plane_in, plane_out) = (s.cin * h * w, s.cout * h * w);
        let mut out = vec![0f32; s.batch * plane_out];
        for sample in 0..s.batch {
            let (xp, hp, wp) = with_values(x, |x| {
                winograd::padded_input(&x[sample * plane_in..][..plane_in], s.cin, h, w)
            })?;
            let mut ty = 0;
            while ty < nty {
                let rows = ty..(ty + band_rows.max(1)).min(nty);
                let v = Tensor::from_vec(
                    winograd::transform_input(&xp, s.cin, (hp, wp), rows.clone(), ntx),
                    (16, s.cin, rows.len() * ntx),
                    x.device(),
                )?;
                with_values(&u.matmul(&v)?, |m| {
                    winograd::transform_output(
                        m,
                        s.cout,
                        rows.clone(),
                        ntx,
                        (h, w),
                        &bias,
                        &mut out[sample * plane_out..][..plane_out],
                    )
                })?;
                ty = rows.end;
            }
        }
        Ok(Tensor::from_vec(out, (s.batch, s.cout, h, w), x.device())?)
    }

    /// Inference in a bf16 pass of a layer that would otherwise run im2col + gemm or a 1x1
    /// gemm ([`crate::bf16_layers::conv2d`]).
    fn forward_bf16(&self, x: &Tensor) -> Result<Tensor> {
        let shape = self.shape_for(x)?;
        let (cout, cin, k) = (shape.cout, shape.cin, shape.kernel);
        let weight = match self.bf16_weight.get() {
            Some(w) => w,
            None => {
                let built = crate::bf16::Bf16Rows::new(&values(&self.weight)?, cout, cin * k * k);
                self.bf16_weight.get_or_init(|| built)
            }
        };
        let bias = self.bias.as_ref().map(values).transpose()?;
        crate::bf16_layers::conv2d(x, weight, bias.as_deref(), shape)
    }

    /// Inference of a 1x1 convolution: the input planes are already the gemm's columns, so
    /// one gemm per sample (candle's 1x1 convolution ran at a third of the gemm's speed here).
    fn forward_pointwise(&self, x: &Tensor) -> Result<Tensor> {
        let (cout, cin, _, _) = self.weight.dims4()?;
        let (b, _, h, w) = x.dims4()?;
        let y = self
            .weight
            .reshape((1, cout, cin))?
            .broadcast_as((b, cout, cin))?
            .matmul(&x.contiguous()?.reshape((b, cin, h * w))?)?;
        let y = match &self.bias {
            Some(bias) => y.broadcast_add(&bias.reshape((1, cout, 1))?)?,
            None => y,
        };
        Ok(y.reshape((b, cout, h, w))?)
    }

    /// Inference of a layer whose columns would pass [`IM2COL_BAND_VALUES`]: one gemm per
    /// band of `band_rows` output rows, each written into its place in the output with the
    /// bias added, so that neither the whole columns nor a second output copy exist.
    fn forward_im2col_bands(&self, x: &Tensor, s: ConvShape, band_rows: usize) -> Result<Tensor> {
        let (ho, wo) = s.out_size();
        let taps = s.cin * s.kernel * s.kernel;
        let weight = self.weight.reshape((s.cout, taps))?;
        let bias = match &self.bias {
            Some(b) => values(b)?,
            None => vec![0.0; s.cout],
        };
        let xp = with_values(x, |x| kernels::padded_planes(x, s))?;
        let plane = ho * wo;
        let mut out = vec![0f32; s.batch * s.cout * plane];
        for sample in 0..s.batch {
            let mut oy = 0;
            while oy < ho {
                let rows = oy..(oy + band_rows).min(ho);
                let n = rows.len() * wo;
                let cols = Tensor::from_vec(
                    kernels::im2col_band(&xp, s, sample, rows.clone()),
                    (taps, n),
                    x.device(),
                )?;
                let first = sample * s.cout * plane + rows.start * wo;
                with_values(&weight.matmul(&cols)?, |y| {
                    for ((dst, src), &b) in out[first..]
                        .chunks_mut(plane)
                        .zip(y.chunks_exact(n))
                        .zip(&bias)
                    {
                        for (d, &v) in dst[..n].iter_mut().zip(src) {
                            *d = v + b;
                        }
                    }
                })?;
                oy = rows.end;
            }
        }
        Ok(Tensor::from_vec(
            out,
            (s.batch, s.cout, ho, wo),
            x.device(),
        )?)
    }
}

/// Values of im2col columns above which a convolution runs in bands of output rows (16 MiB
/// of f32): the columns are `Cin * k * k` times the input, 1.4 GB for one 128-channel layer
/// at 640x480, and a band of this size still gives the gemm thousands of columns.
const IM2COL_BAND_VALUES: usize = 1 << 22;

/// The direct convolution as a candle op with its own backward ([`kernels`]).
struct DirectConv {
    kernel: usize,
    stride: usize,
    padding: usize,
}

impl DirectConv {
    fn shape(&self, x: &[usize], w: &[usize]) -> candle_core::Result<ConvShape> {
        match (x, w) {
            ([b, cin, h, wd], [cout, wcin, _, _]) if cin == wcin => Ok(ConvShape {
                batch: *b,
                cin: *cin,
                cout: *cout,
                height: *h,
                width: *wd,
                kernel: self.kernel,
                stride: self.stride,
                padding: self.padding,
            }),
            _ => candle_core::bail!("direct conv: input {x:?} does not fit weight {w:?}"),
        }
    }
}

fn contiguous_f32<'a>(
    s: &'a candle_core::CpuStorage,
    l: &candle_core::Layout,
) -> candle_core::Result<&'a [f32]> {
    let data = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("direct conv: non-contiguous input"),
    }
}

impl candle_core::CustomOp3 for DirectConv {
    fn name(&self) -> &'static str {
        "didsee-direct-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let shape = self.shape(l1.dims(), l2.dims())?;
        let out = kernels::conv2d(
            contiguous_f32(s1, l1)?,
            contiguous_f32(s2, l2)?,
            Some(contiguous_f32(s3, l3)?),
            shape,
        );
        let (ho, wo) = shape.out_size();
        Ok((
            candle_core::CpuStorage::F32(out),
            (shape.batch, shape.cout, ho, wo).into(),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _out: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let shape = self.shape(x.dims(), weight.dims())?;
        let err = |e: crate::ModelError| candle_core::Error::Msg(e.to_string());
        let gy = values(grad).map_err(err)?;
        // Only what the graph needs: a frozen layer's weights or a data input get nothing.
        let gx = if x.track_op() {
            let w = values(weight).map_err(err)?;
            let g = kernels::conv2d_grad_input(&gy, &w, shape);
            Some(Tensor::from_vec(g, x.dims(), x.device())?)
        } else {
            None
        };
        let gw = if weight.track_op() {
            let xv = values(x).map_err(err)?;
            let g = kernels::conv2d_grad_weight(&xv, &gy, shape);
            Some(Tensor::from_vec(g, weight.dims(), weight.device())?)
        } else {
            None
        };
        let gb = if bias.track_op() {
            let (ho, wo) = shape.out_size();
            let mut g = vec![0f32; shape.cout];
            for (i, plane) in gy.chunks_exact(ho * wo).enumerate() {
                g[i % shape.cout] += plane.iter().map(|&v| v as f64).sum::<f64>() as f32;
            }
            Some(Tensor::from_vec(g, bias.dims(), bias.device())?)
        } else {
            None
        };
        Ok((gx, gw, gb))
    }
}

/// A convolution read from `vb` (`weight`, `bias`), as `candle_nn::conv2d` names and
/// initialises them.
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
        if dims.len() < 3 || self.groups == 0 || !dims[1].is_multiple_of(self.groups) {
            return Err(crate::ModelError::Invalid(format!(
                "group norm over {dims:?}: channels must be a multiple of {}",
                self.groups
            )));
        }
        let cpu_f32 = [x, &self.weight, &self.bias]
            .iter()
            .all(|t| matches!(t.device(), Device::Cpu) && t.dtype() == DType::F32);
        if !cpu_f32 {
            let y = candle_nn::GroupNorm::new(
                self.weight.clone(),
                self.bias.clone(),
                dims[1],
                self.groups,
                self.eps,
            )?
            .forward(x)?;
            return Ok(if silu { y.silu()? } else { y });
        }
        // candle's composed GroupNorm is differentiable, but its backward sums over broadcast
        // dimensions with strided reductions, the slowest thing in a training step.
        Ok(x.contiguous()?.apply_op3(
            &self.weight,
            &self.bias,
            GroupNormOp {
                groups: self.groups,
                eps: self.eps,
                silu,
            },
        )?)
    }
}

/// GroupNorm (+ SiLU) as a candle op with its own backward ([`kernels`]).
struct GroupNormOp {
    groups: usize,
    eps: f64,
    silu: bool,
}

impl candle_core::CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "didsee-group-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &candle_core::CpuStorage,
        l1: &candle_core::Layout,
        s2: &candle_core::CpuStorage,
        l2: &candle_core::Layout,
        s3: &candle_core::CpuStorage,
        l3: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let dims = l1.dims();
        let (b, c) = (dims[0], dims[1]);
        let spatial = dims[2..].iter().product();
        let out = kernels::group_norm(
            contiguous_f32(s1, l1)?,
            b,
            c,
            spatial,
            self.groups,
            self.eps,
            contiguous_f32(s2, l2)?,
            contiguous_f32(s3, l3)?,
            self.silu,
        );
        Ok((candle_core::CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: &Tensor,
        _out: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let err = |e: crate::ModelError| candle_core::Error::Msg(e.to_string());
        let dims = x.dims();
        let (b, c) = (dims[0], dims[1]);
        let spatial = dims[2..].iter().product();
        let (gx, gw, gb) = kernels::group_norm_backward(
            &values(x).map_err(err)?,
            &values(grad).map_err(err)?,
            b,
            c,
            spatial,
            self.groups,
            self.eps,
            &values(weight).map_err(err)?,
            &values(bias).map_err(err)?,
            self.silu,
        );
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(gx, dims, dev)?),
            Some(Tensor::from_vec(gw, weight.dims(), dev)?),
            Some(Tensor::from_vec(gb, bias.dims(), dev)?),
        ))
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

/// diffusers' GEGLU on the last dimension (2n wide): `h[..., :n] * gelu_erf(h[..., n:])`.
/// Fused into one pass when no gradient is recorded: candle's version runs libm's erf per
/// element over a strided half, then multiplies in a second pass.
pub fn geglu(h: &Tensor) -> Result<Tensor> {
    let last = h.dim(D::Minus1)?;
    if last < 2 || last % 2 != 0 {
        return Err(crate::ModelError::Invalid(format!(
            "geglu over {:?}: the last dimension must be even and at least 2",
            h.dims()
        )));
    }
    let half = last / 2;
    let cpu_f32 = matches!(h.device(), Device::Cpu) && h.dtype() == DType::F32;
    if !cpu_f32 || h.track_op() {
        let (hidden, gate) = (
            h.narrow(D::Minus1, 0, half)?,
            h.narrow(D::Minus1, half, half)?,
        );
        return Ok((hidden * gate.gelu_erf()?)?);
    }
    let mut dims = h.dims().to_vec();
    if let Some(last) = dims.last_mut() {
        *last = half;
    }
    let out = with_values(h, |h| kernels::geglu(h, half))?;
    Ok(Tensor::from_vec(out, dims, h.device())?)
}

/// Softmax over the last dimension: fused when no gradient is recorded.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    softmax_scaled_last_dim(x, 1.0)
}

/// Softmax of `scale * x` over the last dimension (attention scores and their scale): one
/// fused CPU pass ([`kernels::softmax_rows`]) when no gradient is recorded, candle's
/// differentiable ops otherwise.
pub fn softmax_scaled_last_dim(x: &Tensor, scale: f64) -> Result<Tensor> {
    let scaled = || -> Result<Tensor> {
        Ok(if scale == 1.0 {
            x.clone()
        } else {
            (x * scale)?
        })
    };
    if x.track_op() {
        return Ok(candle_nn::ops::softmax(&scaled()?, D::Minus1)?);
    }
    let cpu_f32 = matches!(x.device(), Device::Cpu) && x.dtype() == DType::F32;
    let row = x.dims().last().copied().unwrap_or(0);
    if !cpu_f32 || row == 0 {
        return Ok(candle_nn::ops::softmax_last_dim(&scaled()?)?);
    }
    let out = with_values(x, |x| kernels::softmax_rows(x, row, scale as f32))?;
    Ok(Tensor::from_vec(out, x.dims(), x.device())?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::max_abs;
    use candle_nn::VarMap;

    #[test]
    fn fused_scaled_softmax_matches_candle() {
        let dev = Device::Cpu;
        for (shape, scale) in [
            ((2, 3, 7, 13), 0.35),
            ((1, 1, 5, 640), 1.0),
            ((2, 1, 3, 1), -2.0),
        ] {
            let x = (Tensor::randn(0f32, 3., shape, &dev).unwrap())
                .contiguous()
                .unwrap();
            let ours = softmax_scaled_last_dim(&x, scale).unwrap();
            let want = candle_nn::ops::softmax_last_dim(&(&x * scale).unwrap()).unwrap();
            let e = max_abs(&ours, &want);
            assert!(e < 1e-6, "{shape:?} scale {scale}: {e}");
        }
    }

    #[test]
    fn fused_geglu_matches_candles_exact_gelu() {
        let dev = Device::Cpu;
        // Whole vectors of 8, and a row with 5 values past them.
        for half in [24, 21] {
            let h = (Tensor::randn(0f32, 2.0, (3, 5, 2 * half), &dev).unwrap() * 2.0).unwrap();
            let fused = geglu(&h).unwrap();
            let (a, g) = (
                h.narrow(2, 0, half).unwrap(),
                h.narrow(2, half, half).unwrap(),
            );
            let reference = (a * g.gelu_erf().unwrap()).unwrap();
            assert_eq!(fused.dims(), &[3, 5, half]);
            let err = max_abs(&fused, &reference);
            assert!(err < 1e-5, "half {half}: max abs error {err}");
        }
    }

    /// Our `Conv2d::forward` (bias included) against candle's convolution plus a bias add, for
    /// `cin -> cout` channels and each (kernel, stride, padding, height, width).
    fn assert_conv_matches_candle(
        cin: usize,
        cout: usize,
        cases: &[(usize, usize, usize, usize, usize)],
    ) {
        assert_conv_runs_like_candle(cin, cout, cases, &|c, x| c.forward(x).unwrap());
    }

    fn assert_conv_runs_like_candle(
        cin: usize,
        cout: usize,
        cases: &[(usize, usize, usize, usize, usize)],
        run: &dyn Fn(&Conv2d, &Tensor) -> Tensor,
    ) {
        let dev = Device::Cpu;
        for &(k, stride, padding, h, w) in cases {
            let x = Tensor::randn(0f32, 1., (2, cin, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (cout, cin, k, k), &dev).unwrap();
            let b = Tensor::randn(0f32, 1., cout, &dev).unwrap();
            let cfg = Conv2dConfig {
                padding,
                stride,
                ..Default::default()
            };
            let plain = x.conv2d(&wt, padding, stride, 1, 1).unwrap();
            let biased = plain
                .broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap())
                .unwrap();
            for (bias, want) in [(Some(b.clone()), biased), (None, plain)] {
                let with_bias = bias.is_some();
                let ours = run(&Conv2d::new(wt.clone(), bias, cfg), &x);
                let case = format!("k{k} s{stride} p{padding} bias {with_bias}");
                assert_eq!(ours.dims(), want.dims(), "{case}");
                // f32 sums of `taps` products of unit normals: the rounding grows with them.
                let tolerance = 1e-4 * (cin * k * k) as f32 / 200.0;
                let e = max_abs(&ours, &want);
                assert!(e < tolerance.max(1e-4), "{case}: {e}");
            }
        }
    }

    #[test]
    fn direct_convolution_matches_candle_for_every_stride_padding_and_kernel() {
        assert_conv_matches_candle(
            5,
            4,
            &[
                (3, 1, 1, 9, 113),
                (3, 2, 0, 10, 120),
                (3, 2, 1, 9, 97),
                (1, 1, 0, 5, 100),
                (3, 1, 1, 1, 1),
            ],
        );
        // A last channel block that is not full, rows that end mid-tile.
        assert_conv_matches_candle(3, 6, &[(3, 1, 1, 11, 100), (3, 2, 1, 9, 101)]);
    }

    /// More than 8 output channels: the wide AVX2 tile where the CPU has it (13 channels are
    /// two full blocks and one of a single channel), 3x3 at strides 1 and 2 and 1x1, rows
    /// shorter than, equal to and longer than a tile, with and without padding, odd and even
    /// widths.
    #[test]
    fn wide_direct_convolution_matches_candle() {
        let shape = |kernel, stride, padding, h, w| ConvShape {
            batch: 2,
            cin: 20,
            cout: 13,
            height: h,
            width: w,
            kernel,
            stride,
            padding,
        };
        let cases = [
            (3, 1, 1, 7, 37),
            (3, 1, 0, 6, 16),
            (3, 1, 1, 1, 1),
            (3, 1, 1, 9, 5),
            (3, 2, 1, 9, 37),
            (3, 2, 0, 10, 40),
            (3, 2, 1, 1, 1),
            (3, 2, 0, 7, 33),
            (1, 1, 0, 7, 37),
            (1, 1, 0, 3, 16),
        ];
        if kernels::has_wide_tile(shape(3, 1, 1, 7, 37)) {
            assert!(cases
                .iter()
                .all(|&(k, st, p, h, w)| kernels::has_wide_tile(shape(k, st, p, h, w))));
        }
        assert_conv_matches_candle(20, 13, &cases);
    }

    /// im2col + gemm (the route of narrow planes of many channels, and of every wide
    /// layer on a CPU without AVX2): the bias folded into the gemm, and (96 x 96 x 9
    /// weights) added after it.
    #[test]
    fn im2col_convolution_matches_candle() {
        let im2col = |c: &Conv2d, x: &Tensor| c.forward_im2col(x).unwrap();
        assert_conv_runs_like_candle(
            20,
            6,
            &[(3, 1, 1, 10, 8), (3, 2, 1, 8, 10), (3, 2, 0, 9, 7)],
            &im2col,
        );
        const { assert!(96 * 96 * 9 > FOLD_BIAS_MAX_WEIGHTS) };
        assert_conv_runs_like_candle(96, 96, &[(3, 1, 1, 6, 5), (3, 2, 1, 7, 6)], &im2col);
    }

    /// Winograd's F(2x2, 3x3) at odd and even sizes, in one band and in bands of two tile
    /// rows (the last one short), with and without a bias.
    #[test]
    fn winograd_convolution_matches_candle() {
        let cases = [(3, 1, 1, 9, 7), (3, 1, 1, 10, 12)];
        assert_conv_runs_like_candle(24, 10, &cases, &|c, x| c.forward_winograd(x).unwrap());
        assert_conv_runs_like_candle(24, 10, &cases, &|c, x| {
            let shape = c.shape_for(x).unwrap();
            c.forward_winograd_bands(x, shape, 2).unwrap()
        });
    }

    /// The inference SiLU against candle's, on a map whose length is not a multiple of the
    /// vector width or of a task's chunk; with a gradient it stays candle's.
    #[test]
    fn inference_silu_matches_candle() {
        let x = Tensor::randn(0f32, 4., (3, 5, 41, 53), &Device::Cpu).unwrap();
        let e = max_abs(&silu(&x).unwrap(), &x.silu().unwrap());
        assert!(e < 1e-5, "{e}");
        let v = candle_core::Var::from_tensor(&x).unwrap();
        let grads = silu(v.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(
            grads.get(v.as_tensor()).is_some(),
            "no gradient through silu"
        );
    }

    /// 1x1 convolutions off the direct kernel's routes are one gemm per sample; a strided
    /// or padded 1x1 goes through candle.
    #[test]
    fn pointwise_convolution_matches_candle() {
        let gemm = |c: &Conv2d, x: &Tensor| c.forward_pointwise(x).unwrap();
        assert_conv_runs_like_candle(20, 6, &[(1, 1, 0, 7, 9)], &gemm);
        assert_conv_matches_candle(20, 6, &[(1, 2, 0, 7, 9), (1, 1, 1, 5, 6)]);
    }

    /// Columns past [`IM2COL_BAND_VALUES`] go band by band: through `forward` (one band per
    /// sample here) and with bands of 3 rows that do not divide the output's height.
    #[test]
    fn banded_im2col_convolution_matches_candle() {
        const { assert!(2 * 32 * 9 * 100 * 80 > IM2COL_BAND_VALUES) };
        assert_conv_matches_candle(32, 8, &[(3, 1, 1, 100, 80)]);
        let cases = [(3, 1, 1, 10, 8), (3, 2, 1, 11, 10), (3, 2, 0, 9, 7)];
        assert_conv_runs_like_candle(20, 6, &cases, &|c, x| {
            let (_, cin, h, w) = x.dims4().unwrap();
            let (cout, _, k, _) = c.weight.dims4().unwrap();
            let shape = ConvShape {
                batch: 2,
                cin,
                cout,
                height: h,
                width: w,
                kernel: k,
                stride: c.config.stride,
                padding: c.config.padding,
            };
            c.forward_im2col_bands(x, shape, 3).unwrap()
        });
    }

    /// The direct op's gradients against candle's own convolution backward.
    #[test]
    fn direct_convolution_gradients_match_candle() {
        let dev = Device::Cpu;
        for (k, stride, padding) in [(3, 1, 1), (3, 2, 0), (1, 1, 0), (3, 2, 1)] {
            let x = candle_core::Var::randn(0f32, 1., (2, 3, 9, 11), &dev).unwrap();
            let w = candle_core::Var::randn(0f32, 1., (5, 3, k, k), &dev).unwrap();
            let b = candle_core::Var::randn(0f32, 1., 5, &dev).unwrap();
            let cfg = Conv2dConfig {
                padding,
                stride,
                ..Default::default()
            };
            let ours = Conv2d::new(w.as_tensor().clone(), Some(b.as_tensor().clone()), cfg)
                .forward(x.as_tensor())
                .unwrap();
            let want = x
                .as_tensor()
                .conv2d(w.as_tensor(), padding, stride, 1, 1)
                .unwrap()
                .broadcast_add(&b.as_tensor().reshape((1, 5, 1, 1)).unwrap())
                .unwrap();
            assert!(max_abs(&ours, &want) < 1e-4);
            let r = Tensor::randn(0f32, 1., want.dims(), &dev).unwrap();
            let g_ours = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let g_want = (want * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &w, &b] {
                let a = g_ours.get(v.as_tensor()).unwrap();
                let b = g_want.get(v.as_tensor()).unwrap();
                let e = max_abs(a, b);
                assert!(
                    e < 1e-3,
                    "k{k} s{stride} p{padding}: gradient differs by {e}"
                );
            }
        }
    }

    #[test]
    fn group_norm_gradients_match_candle() {
        let dev = Device::Cpu;
        let x = candle_core::Var::randn(0f32, 2., (2, 8, 5, 3), &dev).unwrap();
        let w = candle_core::Var::randn(0f32, 1., 8, &dev).unwrap();
        let b = candle_core::Var::randn(0f32, 1., 8, &dev).unwrap();
        let ours = GroupNorm {
            weight: w.as_tensor().clone(),
            bias: b.as_tensor().clone(),
            groups: 2,
            eps: 1e-6,
        };
        let r = Tensor::randn(0f32, 1., (2, 8, 5, 3), &dev).unwrap();
        for silu in [false, true] {
            let y = ours.apply(x.as_tensor(), silu).unwrap();
            let want =
                candle_nn::GroupNorm::new(w.as_tensor().clone(), b.as_tensor().clone(), 8, 2, 1e-6)
                    .unwrap()
                    .forward(x.as_tensor())
                    .unwrap();
            let want = if silu { want.silu().unwrap() } else { want };
            assert!(max_abs(&y, &want) < 1e-5);
            let g1 = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (want * &r).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &w, &b] {
                let e = max_abs(
                    g1.get(v.as_tensor()).unwrap(),
                    g2.get(v.as_tensor()).unwrap(),
                );
                assert!(e < 1e-4, "silu {silu}: gradient differs by {e}");
            }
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
