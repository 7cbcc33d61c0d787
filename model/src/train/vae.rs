//! The small AutoencoderKL of the embedded model: reconstruction L1 plus a small KL term
//! towards N(0, 1), on RGB, depth and palette images alike (the one VAE encodes all three).

use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};

use crate::config::VaeConfig;
use crate::error::{ModelError, Result};
use crate::folder::ModelSource;
use crate::vae::Vae;

pub struct VaeLosses {
    pub total: Tensor,
    pub reconstruction: f32,
    pub kl: f32,
}

pub struct VaeTrainer {
    pub vae: Vae,
    pub varmap: VarMap,
    /// Weight of the KL term (small: the latents must stay informative, just bounded).
    pub kl_weight: f64,
}

impl VaeTrainer {
    /// Fresh weights (candle's default initialisers) for `config`.
    pub fn new(config: VaeConfig, device: &Device) -> Result<Self> {
        let varmap = VarMap::new();
        let vae = Vae::new(VarBuilder::from_varmap(&varmap, DType::F32, device), config)?;
        Ok(Self {
            vae,
            varmap,
            kl_weight: 1e-6,
        })
    }

    /// Continues from a model folder's `vae/` (for `--resume`).
    pub fn load(src: ModelSource<'_>, device: &Device) -> Result<Self> {
        Self::load_as(src, None, device)
    }

    /// A model folder's `vae/` weights under `config` (default: the folder's own). A config
    /// may drop parts the folder has (`mid_block_add_attention: false` leaves the attention
    /// weights unread); every tensor it does need must be in the folder.
    pub fn load_as(
        src: ModelSource<'_>,
        config: Option<VaeConfig>,
        device: &Device,
    ) -> Result<Self> {
        let config = match config {
            Some(c) => c,
            None => src.json("vae/config.json")?,
        };
        let t = Self::new(config, device)?;
        let file = src.weights_file("vae")?;
        let tensors = src.tensors(&file, device)?;
        let data = t
            .varmap
            .data()
            .lock()
            .map_err(|_| ModelError::Invalid("weight map lock poisoned".into()))?;
        for (name, var) in data.iter() {
            let w = tensors.get(name).ok_or_else(|| ModelError::File {
                path: src.label(&file),
                message: format!("missing tensor `{name}`"),
            })?;
            if w.shape() != var.shape() {
                return Err(ModelError::File {
                    path: src.label(&file),
                    message: format!(
                        "tensor `{name}`: shape {:?}, but the config wants {:?}",
                        w.dims(),
                        var.dims()
                    ),
                });
            }
            var.set(w)?;
        }
        drop(data);
        Ok(t)
    }

    /// `images` [B, 3, H, W] in [-1, 1]; `noise` like the latent moments' first half
    /// (N(0, 1), drawn by the caller so a run is reproducible).
    pub fn losses(&self, images: &Tensor, noise: &Tensor) -> Result<VaeLosses> {
        let weights = Tensor::ones(images.dim(0)?, DType::F32, images.device())?;
        self.weighted_losses(images, noise, &weights)
    }

    /// As [`Self::losses`], with the reconstruction term a `weights` [B]-weighted mean over
    /// the images (the decoder's capacity can go where inference needs it).
    pub fn weighted_losses(
        &self,
        images: &Tensor,
        noise: &Tensor,
        weights: &Tensor,
    ) -> Result<VaeLosses> {
        let (b, _, h, w) = images.dims4()?;
        let map = weights.reshape((b, 1, 1, 1))?.broadcast_as((b, 1, h, w))?;
        self.pixel_weighted_losses(images, noise, &map)
    }

    /// As [`Self::losses`], with the reconstruction term a `weights` [B, 1, H, W]-weighted
    /// mean over every pixel of every image (channels averaged): faint details that matter
    /// downstream, such as a transparent object in an RGB frame, can be weighted up.
    pub fn pixel_weighted_losses(
        &self,
        images: &Tensor,
        noise: &Tensor,
        weights: &Tensor,
    ) -> Result<VaeLosses> {
        let lat = self.vae.config.latent_channels;
        let moments = self.vae.encode_moments(images)?;
        let mean = moments.narrow(1, 0, lat)?;
        let logvar = moments.narrow(1, lat, lat)?.clamp(-30f32, 20f32)?;
        let z = (&mean + (logvar.affine(0.5, 0.0)?.exp()? * noise)?)?;
        let recon = self.vae.decode(&z)?;
        let per_pixel = (recon - images)?.abs()?.mean_keepdim(1)?;
        let reconstruction = ((per_pixel * weights)?.sum_all()? / weights.sum_all()?)?;
        let kl = ((mean.sqr()? + logvar.exp()?)? - 1.0)?
            .sub(&logvar)?
            .affine(0.5, 0.0)?
            .mean_all()?;
        let (r, k) = (reconstruction.to_scalar::<f32>()?, kl.to_scalar::<f32>()?);
        Ok(VaeLosses {
            total: (reconstruction + (kl * self.kl_weight)?)?,
            reconstruction: r,
            kl: k,
        })
    }

    /// Writes `vae/config.json` and `vae/diffusion_pytorch_model.safetensors` under `dir`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let vae_dir = dir.join("vae");
        std::fs::create_dir_all(&vae_dir).map_err(|e| ModelError::File {
            path: vae_dir.clone(),
            message: format!("cannot create: {e}"),
        })?;
        let json = serde_json::to_string_pretty(&self.vae.config)
            .map_err(|e| ModelError::Invalid(format!("vae config: {e}")))?;
        let cfg = vae_dir.join("config.json");
        std::fs::write(&cfg, json).map_err(|e| ModelError::File {
            path: cfg,
            message: format!("cannot write: {e}"),
        })?;
        self.varmap
            .save(vae_dir.join("diffusion_pytorch_model.safetensors"))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::named_vars;
    use crate::train::optim::{AdamW, AdamWConfig};

    fn config() -> VaeConfig {
        serde_json::from_str(
            r#"{"block_out_channels": [8, 16], "layers_per_block": 1, "norm_num_groups": 4,
                "latent_channels": 4}"#,
        )
        .unwrap()
    }

    #[test]
    fn vae_training_reduces_reconstruction_error_and_round_trips_through_its_folder() {
        let dev = Device::Cpu;
        let t = VaeTrainer::new(config(), &dev).unwrap();
        let vars = named_vars(&t.varmap).unwrap();
        let x = Tensor::randn(0f32, 0.5, (2, 3, 16, 16), &dev)
            .unwrap()
            .clamp(-1f32, 1f32)
            .unwrap();
        let noise = Tensor::zeros((2, 4, 8, 8), DType::F32, &dev).unwrap();
        let g = t.losses(&x, &noise).unwrap().total.backward().unwrap();
        for (name, v) in &vars {
            let s: f32 = g
                .get(v.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"))
                .abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap();
            assert!(s > 0.0, "{name}: zero gradient");
        }
        let cfg = AdamWConfig {
            lr: 3e-3,
            weight_decay: 0.0,
            ..Default::default()
        };
        let mut opt = AdamW::new(vars, cfg).unwrap();
        let r0 = t.losses(&x, &noise).unwrap().reconstruction;
        for _ in 0..40 {
            let l = t.losses(&x, &noise).unwrap();
            opt.update(&l.total.backward().unwrap()).unwrap();
        }
        let r1 = t.losses(&x, &noise).unwrap().reconstruction;
        assert!(r1 < 0.7 * r0, "reconstruction L1 {r0} -> {r1}");

        let dir = tempfile::tempdir().unwrap();
        t.save(dir.path()).unwrap();
        let back = VaeTrainer::load(ModelSource::Dir(dir.path()), &dev).unwrap();
        let r2 = back.losses(&x, &noise).unwrap().reconstruction;
        assert!((r1 - r2).abs() < 1e-6, "{r1} vs {r2} after reload");
    }

    #[test]
    fn weighted_reconstruction_is_the_weighted_mean_of_the_per_image_errors() {
        let dev = Device::Cpu;
        let t = VaeTrainer::new(config(), &dev).unwrap();
        let x = Tensor::randn(0f32, 0.5, (2, 3, 16, 16), &dev).unwrap();
        let noise = Tensor::zeros((2, 4, 8, 8), DType::F32, &dev).unwrap();
        let one = |i: usize| {
            t.losses(&x.narrow(0, i, 1).unwrap(), &noise.narrow(0, i, 1).unwrap())
                .unwrap()
                .reconstruction
        };
        let w = Tensor::new(&[3f32, 1.0], &dev).unwrap();
        let both = t.weighted_losses(&x, &noise, &w).unwrap().reconstruction;
        let expect = (3.0 * one(0) + one(1)) / 4.0;
        assert!((both - expect).abs() < 1e-5, "{both} vs {expect}");
        // A pixel map that only covers the first image is that image's loss alone.
        let (_, _, h, wd) = x.dims4().unwrap();
        let map = Tensor::cat(
            &[
                Tensor::ones((1, 1, h, wd), DType::F32, &dev).unwrap(),
                Tensor::zeros((1, 1, h, wd), DType::F32, &dev).unwrap(),
            ],
            0,
        )
        .unwrap();
        let first = t.pixel_weighted_losses(&x, &noise, &map).unwrap();
        assert!((first.reconstruction - one(0)).abs() < 1e-5);
        // Against a hand-computed mean: with zero noise the latent is the posterior mean, so
        // the reconstruction is decode(mean); a map that varies inside each image.
        let mean = t.vae.encode_mean(&x).unwrap();
        let recon: Vec<f32> = t
            .vae
            .decode(&mean)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let xs: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let px = h * wd;
        let weight = |b: usize, p: usize| 1.0 + ((b * 7 + p) % 5) as f32;
        let (mut num, mut den) = (0f64, 0f64);
        for b in 0..2 {
            for p in 0..px {
                let err: f32 = (0..3)
                    .map(|c| (recon[(b * 3 + c) * px + p] - xs[(b * 3 + c) * px + p]).abs())
                    .sum::<f32>()
                    / 3.0;
                num += f64::from(err * weight(b, p));
                den += f64::from(weight(b, p));
            }
        }
        let map: Vec<f32> = (0..2 * px).map(|i| weight(i / px, i % px)).collect();
        let map = Tensor::from_vec(map, (2, 1, h, wd), &dev).unwrap();
        let got = t
            .pixel_weighted_losses(&x, &noise, &map)
            .unwrap()
            .reconstruction;
        let want = (num / den) as f32;
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }

    #[test]
    fn a_vae_without_mid_attention_loads_from_one_with_it() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        VaeTrainer::new(config(), &dev)
            .unwrap()
            .save(dir.path())
            .unwrap();
        let mut plain = config();
        plain.mid_block_add_attention = Some(false);
        let t = VaeTrainer::load_as(ModelSource::Dir(dir.path()), Some(plain), &dev).unwrap();
        let names: Vec<String> = named_vars(&t.varmap)
            .unwrap()
            .into_iter()
            .map(|v| v.0)
            .collect();
        assert!(!names.is_empty());
        assert!(names.iter().all(|n| !n.contains("attentions")), "{names:?}");
        let x = Tensor::randn(0f32, 0.5, (1, 3, 16, 16), &dev).unwrap();
        let y = t.vae.decode(&t.vae.encode_mean(&x).unwrap()).unwrap();
        assert_eq!(y.dims(), x.dims());
    }
}
