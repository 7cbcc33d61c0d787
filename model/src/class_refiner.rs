//! The class refiner: a small stack of full-resolution 3x3 convolutions that reads the class
//! map off the decoded semantic image together with the frame itself.
//!
//! Beyond the paper. DidSee reads its class map as the nearest palette colour of the decoded
//! semantic image; a small VAE blurs that image's outlines by several pixels (its latents are
//! 1/8 of the frame), so the objects bleed into the background and, with a grey palette, the
//! blurred rim between a specular object (white) and the table (black) reads as transparent
//! (mid grey). The refiner sees the frame at full resolution (its RGB, its sensor depth and
//! where the sensor measured) next to the network's semantic image and depth, and classifies
//! each pixel. A model folder without `class_refiner/` reads the palette as the paper does.
//!
//! ```text
//! class_refiner/config.json                    ClassRefinerConfig
//! class_refiner/diffusion_pytorch_model.safetensors
//!     layers.N.{weight,bias}   3x3 convolutions, each followed by SiLU
//!     classify.{weight,bias}   1x1 convolution to one logit per class
//! ```

use candle_core::{DType, Tensor};
use candle_nn::{Conv2dConfig, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::layers::{conv2d, silu, Conv2d};

/// Channels the refiner reads per pixel, in this order: the decoded semantic image (3), the
/// decoded depth (1, the mean of its three channels), the RGB frame (3) and the depth image
/// the VAE encoded (3: for `validity_channel` models, depth twice and the validity).
pub const INPUT_CHANNELS: usize = 10;

/// `class_refiner/config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClassRefinerConfig {
    /// Width of every hidden convolution.
    pub hidden_channels: usize,
    /// Number of 3x3 convolutions (the receptive field is 2 x layers + 1 pixels).
    pub layers: usize,
    /// Logits per pixel: the palette's length, in its order.
    pub num_classes: usize,
    /// 3x3 convolutions on a copy of the first layer's output average-pooled by
    /// `coarse_factor`, brought back by nearest upsampling and joined to it before the second
    /// layer: context that a transparent object needs (its refracted background) at little
    /// cost. 0: none.
    #[serde(default)]
    pub coarse_layers: usize,
    #[serde(default = "default_coarse_factor")]
    pub coarse_factor: usize,
    /// Added to each class's logit before the largest is taken (empty: none). Chosen after
    /// training on validation frames: fusion keeps the sensor's depth wherever the class map
    /// says background or diffuse, so a bias towards transparent and specular trades some
    /// IoU for glass whose see-through depth is replaced.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub class_bias: Vec<f32>,
    /// Also classify the frame mirrored left to right and average the two logits (after
    /// mirroring the second back) before `class_bias`: twice the refiner's time, for a class
    /// map that does not depend on which side of a pixel its context lies, nor on where the
    /// coarse branch's pooling grid falls.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub mirror_average: bool,
}

fn default_coarse_factor() -> usize {
    4
}

impl Default for ClassRefinerConfig {
    fn default() -> Self {
        Self {
            hidden_channels: 16,
            layers: 4,
            num_classes: 4,
            coarse_layers: 0,
            coarse_factor: default_coarse_factor(),
            class_bias: Vec::new(),
            mirror_average: false,
        }
    }
}

impl ClassRefinerConfig {
    /// The sizes a refiner can be built with.
    pub fn check(&self) -> Result<()> {
        if self.hidden_channels == 0 || self.hidden_channels > 256 {
            return Err(ModelError::Invalid(format!(
                "class_refiner hidden_channels: {}, allowed 1..=256",
                self.hidden_channels
            )));
        }
        if self.layers == 0 || self.layers > 16 {
            return Err(ModelError::Invalid(format!(
                "class_refiner layers: {}, allowed 1..=16",
                self.layers
            )));
        }
        if self.num_classes < 2 || self.num_classes > 256 {
            return Err(ModelError::Invalid(format!(
                "class_refiner num_classes: {}, allowed 2..=256",
                self.num_classes
            )));
        }
        if !self.class_bias.is_empty()
            && (self.class_bias.len() != self.num_classes
                || self.class_bias.iter().any(|b| !b.is_finite()))
        {
            return Err(ModelError::Invalid(format!(
                "class_refiner class_bias: {} values, allowed none or {} finite ones (one per class)",
                self.class_bias.len(),
                self.num_classes
            )));
        }
        if self.coarse_layers > 16 {
            return Err(ModelError::Invalid(format!(
                "class_refiner coarse_layers: {}, allowed 0..=16",
                self.coarse_layers
            )));
        }
        if self.coarse_layers > 0 && !(2..=16).contains(&self.coarse_factor) {
            return Err(ModelError::Invalid(format!(
                "class_refiner coarse_factor: {}, allowed 2..=16",
                self.coarse_factor
            )));
        }
        if self.coarse_layers > 0 && self.layers < 2 {
            return Err(ModelError::Invalid(format!(
                "class_refiner layers: {} with coarse_layers, allowed 2..=16 (the coarse branch joins before the second)",
                self.layers
            )));
        }
        Ok(())
    }
}

pub struct ClassRefiner {
    layers: Vec<Conv2d>,
    coarse: Vec<Conv2d>,
    classify: Conv2d,
    pub config: ClassRefinerConfig,
}

impl ClassRefiner {
    pub fn new(vb: VarBuilder, config: ClassRefinerConfig) -> Result<Self> {
        config.check()?;
        let same = Conv2dConfig {
            padding: 1,
            ..Default::default()
        };
        let hidden = config.hidden_channels;
        let layers = (0..config.layers)
            .map(|i| {
                let cin = match i {
                    0 => INPUT_CHANNELS,
                    1 if config.coarse_layers > 0 => 2 * hidden,
                    _ => hidden,
                };
                conv2d(
                    cin,
                    config.hidden_channels,
                    3,
                    same,
                    vb.pp(format!("layers.{i}")),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        let coarse = (0..config.coarse_layers)
            .map(|i| conv2d(hidden, hidden, 3, same, vb.pp(format!("coarse.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        let classify = conv2d(
            config.hidden_channels,
            config.num_classes,
            1,
            Conv2dConfig::default(),
            vb.pp("classify"),
        )?;
        Ok(Self {
            layers,
            coarse,
            classify,
            config,
        })
    }

    /// The refiner's input `[B, INPUT_CHANNELS, H, W]` from images `[B, 3, H, W]` in [-1, 1]
    /// (decoded semantic and depth images, RGB frame, encoded depth image).
    pub fn features(
        semantic: &Tensor,
        decoded_depth: &Tensor,
        rgb: &Tensor,
        depth_image: &Tensor,
    ) -> Result<Tensor> {
        let depth = decoded_depth.mean_keepdim(1)?.clamp(-1f32, 1f32)?;
        let semantic = semantic.clamp(-1f32, 1f32)?;
        Ok(Tensor::cat(&[&semantic, &depth, rgb, depth_image], 1)?.contiguous()?)
    }

    /// Logits `[B, num_classes, H, W]` of features `[B, INPUT_CHANNELS, H, W]`.
    pub fn forward(&self, features: &Tensor) -> Result<Tensor> {
        let channels = features.dim(1)?;
        if channels != INPUT_CHANNELS {
            return Err(ModelError::Invalid(format!(
                "class refiner input: {channels} channels, expected {INPUT_CHANNELS}"
            )));
        }
        let mut x = features.clone();
        for (i, layer) in self.layers.iter().enumerate() {
            x = silu(&layer.forward(&x)?)?;
            if i == 0 && !self.coarse.is_empty() {
                x = Tensor::cat(&[&x, &self.context(&x)?], 1)?;
            }
        }
        self.classify.forward(&x)
    }

    /// The coarse branch of `x` `[B, C, H, W]`, back at `H x W`. The frame is padded (edge
    /// pixels replicated) to a multiple of the pooling factor and cropped after.
    fn context(&self, x: &Tensor) -> Result<Tensor> {
        let (_, _, h, w) = x.dims4()?;
        let f = self.config.coarse_factor;
        let (ph, pw) = (h.div_ceil(f) * f, w.div_ceil(f) * f);
        let padded = x.pad_with_same(2, 0, ph - h)?.pad_with_same(3, 0, pw - w)?;
        let mut c = padded.avg_pool2d(f)?;
        for layer in &self.coarse {
            c = silu(&layer.forward(&c)?)?;
        }
        Ok(c.upsample_nearest2d(ph, pw)?
            .narrow(2, 0, h)?
            .narrow(3, 0, w)?
            .contiguous()?)
    }

    /// The class of each pixel of each image of features `[B, INPUT_CHANNELS, H, W]`: the
    /// largest logit (averaged with the mirrored frame's, with `mirror_average`) after
    /// `class_bias`, `B` maps of `H * W`.
    pub fn class_map(&self, features: &Tensor) -> Result<Vec<Vec<u8>>> {
        let logits = if self.config.mirror_average {
            // One pass over both: the convolutions run on a batch twice the size.
            let b = features.dim(0)?;
            let both = Tensor::cat(&[features, &features.flip(&[3])?], 0)?;
            let logits = self.forward(&both)?;
            let mirrored = logits.narrow(0, b, b)?.flip(&[3])?;
            ((logits.narrow(0, 0, b)? + mirrored)? * 0.5)?
        } else {
            self.forward(features)?
        };
        if self.config.class_bias.is_empty() {
            return Self::classes(&logits);
        }
        let k = self.config.class_bias.len();
        let bias = Tensor::from_vec(
            self.config.class_bias.clone(),
            (1, k, 1, 1),
            logits.device(),
        )?;
        Self::classes(&logits.broadcast_add(&bias)?)
    }

    /// The class of each pixel of each image (the largest logit), `B` maps of `H * W`.
    pub fn classes(logits: &Tensor) -> Result<Vec<Vec<u8>>> {
        let ids = logits.argmax(1)?.to_dtype(DType::U8)?.flatten_from(1)?;
        Ok(ids.to_vec2::<u8>()?)
    }
}

/// Mean cross-entropy of `logits` `[B, K, H, W]` against `classes` `[B, H, W]` (u32), each
/// pixel weighted by its true class's entry of `class_weights` (`K` values).
pub fn weighted_cross_entropy(
    logits: &Tensor,
    classes: &Tensor,
    class_weights: &[f32],
) -> Result<Tensor> {
    let (b, k, h, w) = logits.dims4()?;
    if class_weights.len() != k {
        return Err(ModelError::Invalid(format!(
            "class weights: {} values for {k} classes",
            class_weights.len()
        )));
    }
    let log_p = candle_nn::ops::log_softmax(logits, 1)?;
    let target = classes.reshape((b, 1, h, w))?.contiguous()?;
    let picked = log_p.gather(&target, 1)?.squeeze(1)?;
    let table = Tensor::new(class_weights, logits.device())?;
    let weights = table
        .index_select(&classes.flatten_all()?, 0)?
        .reshape((b, h, w))?;
    let total = (picked.neg()? * &weights)?.sum_all()?;
    Ok((total / weights.sum_all()?.clamp(1e-6f32, f32::INFINITY)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use candle_nn::VarMap;

    fn refiner(varmap: &VarMap) -> ClassRefiner {
        ClassRefiner::new(
            VarBuilder::from_varmap(varmap, DType::F32, &Device::Cpu),
            ClassRefinerConfig {
                hidden_channels: 8,
                layers: 2,
                num_classes: 4,
                coarse_layers: 1,
                coarse_factor: 2,
                class_bias: Vec::new(),
                mirror_average: false,
            },
        )
        .expect("valid config")
    }

    #[test]
    fn config_sizes_are_checked_with_their_names() {
        let bad = ClassRefinerConfig {
            num_classes: 1,
            ..Default::default()
        };
        let e = bad.check().expect_err("one class").to_string();
        assert!(e.contains("num_classes") && e.contains("2..=256"), "{e}");
        let bad = ClassRefinerConfig {
            layers: 0,
            ..Default::default()
        };
        assert!(bad.check().is_err());
    }

    #[test]
    fn the_refiner_gives_one_class_per_pixel_and_learns_a_rule() {
        // The class is whether the RGB frame's red channel is bright: a few steps of SGD on
        // the cross-entropy must find that, and the argmax must read it back per pixel.
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let r = refiner(&varmap);
        let (h, w) = (6, 7);
        let red: Vec<f32> = (0..h * w)
            .map(|i| if (i * 7 + 3) % 5 < 2 { 0.9 } else { -0.9 })
            .collect();
        let classes: Vec<u32> = red.iter().map(|&v| u32::from(v > 0.0) * 2).collect();
        let zeros = Tensor::zeros((1, 3, h, w), DType::F32, &dev).expect("zeros");
        let mut rgb = zeros.clone();
        let red_t = Tensor::from_vec(red, (1, 1, h, w), &dev).expect("red");
        rgb = rgb
            .slice_assign(&[0..1, 0..1, 0..h, 0..w], &red_t)
            .expect("assign");
        let x = ClassRefiner::features(&zeros, &zeros, &rgb, &zeros).expect("features");
        assert_eq!(x.dims(), [1, INPUT_CHANNELS, h, w]);
        let target = Tensor::from_vec(classes.clone(), (1, h, w), &dev).expect("classes");
        let mut opt = candle_nn::SGD::new(varmap.all_vars(), 0.5).expect("sgd");
        use candle_nn::Optimizer;
        let first = weighted_cross_entropy(&r.forward(&x).expect("fwd"), &target, &[1.0; 4])
            .expect("loss")
            .to_scalar::<f32>()
            .expect("scalar");
        for _ in 0..200 {
            let loss = weighted_cross_entropy(&r.forward(&x).expect("fwd"), &target, &[1.0; 4])
                .expect("loss");
            opt.backward_step(&loss).expect("step");
        }
        let logits = r.forward(&x).expect("fwd");
        let last = weighted_cross_entropy(&logits, &target, &[1.0; 4])
            .expect("loss")
            .to_scalar::<f32>()
            .expect("scalar");
        assert!(last < 0.1 * first, "loss {first} -> {last}");
        let got = ClassRefiner::classes(&logits).expect("classes");
        let want: Vec<u8> = classes.iter().map(|&c| c as u8).collect();
        assert_eq!(got, vec![want]);
    }

    #[test]
    fn the_class_bias_moves_the_decision() {
        let varmap = VarMap::new();
        let mut r = refiner(&varmap);
        let x = Tensor::randn(0f32, 1f32, (1, INPUT_CHANNELS, 5, 6), &Device::Cpu).expect("x");
        let plain = ClassRefiner::classes(&r.forward(&x).expect("fwd")).expect("classes");
        assert_eq!(r.class_map(&x).expect("map"), plain);
        r.config.class_bias = vec![0.0, 0.0, 1e6, 0.0];
        assert_eq!(r.class_map(&x).expect("map"), vec![vec![2u8; 30]]);
        r.config.class_bias = vec![1.0];
        let e = r
            .config
            .check()
            .expect_err("one bias for 4 classes")
            .to_string();
        assert!(e.contains("class_bias") && e.contains("4 finite"), "{e}");
    }

    #[test]
    fn a_mirror_averaged_class_map_mirrors_with_the_frame() {
        // An odd width puts the coarse branch's pooling grid elsewhere on the mirrored frame.
        let varmap = VarMap::new();
        let mut r = refiner(&varmap);
        r.config.mirror_average = true;
        let x = Tensor::randn(0f32, 1f32, (1, INPUT_CHANNELS, 5, 7), &Device::Cpu).expect("x");
        let mirrored = x
            .flip(&[3])
            .expect("flip")
            .contiguous()
            .expect("contiguous");
        let map = r.class_map(&x).expect("map").remove(0);
        let of_mirrored = r.class_map(&mirrored).expect("map").remove(0);
        for row in 0..5 {
            let a: Vec<u8> = map[row * 7..(row + 1) * 7].iter().rev().copied().collect();
            assert_eq!(a, of_mirrored[row * 7..(row + 1) * 7], "row {row}");
        }
    }

    #[test]
    fn class_weights_scale_each_pixel_by_its_true_class() {
        let dev = Device::Cpu;
        // Two pixels, two classes, logits favouring class 0 at both.
        let logits = Tensor::from_vec(vec![2f32, 2.0, 0.0, 0.0], (1, 2, 1, 2), &dev).expect("l");
        let target = Tensor::from_vec(vec![0u32, 1], (1, 1, 2), &dev).expect("t");
        let nll = |p: f32| -p.ln();
        let p0 = 2f32.exp() / (2f32.exp() + 1.0);
        let even = weighted_cross_entropy(&logits, &target, &[1.0, 1.0])
            .expect("loss")
            .to_scalar::<f32>()
            .expect("scalar");
        assert!(
            (even - 0.5 * (nll(p0) + nll(1.0 - p0))).abs() < 1e-5,
            "{even}"
        );
        let weighted = weighted_cross_entropy(&logits, &target, &[1.0, 3.0])
            .expect("loss")
            .to_scalar::<f32>()
            .expect("scalar");
        let want = (nll(p0) + 3.0 * nll(1.0 - p0)) / 4.0;
        assert!((weighted - want).abs() < 1e-5, "{weighted} vs {want}");
        assert!(weighted_cross_entropy(&logits, &target, &[1.0]).is_err());
    }
}
