//! An estimate of the memory one prediction needs beyond the weights, from the configs and
//! the frame size alone, so a caller can refuse a frame before running out of memory.
//!
//! The terms that grow fastest dominate: the attention score matrices (queries x keys per
//! head, held whole, quadratic in the tokens; the cross-task attention joins both tasks'
//! tokens) and the autoencoder's full-resolution activations (which run one image at a
//! time). A factor covers the temporaries alive next to each.

use crate::pipeline::DidSee;

const F32: u64 = 4;
/// Tensors of one block's size alive at once (input, residual, normalised, output, ...).
const LIVE_ACTIVATIONS: u64 = 6;
/// Score matrix, its softmax and the exponentials in between.
const LIVE_SCORES: u64 = 3;

impl DidSee {
    /// Peak bytes of `frames` frames of `width` x `height` in one `predict` call, weights not
    /// included.
    pub fn estimate_peak_bytes(&self, width: usize, height: usize, frames: usize) -> u64 {
        let c = self.config.context_pad_px.unwrap_or(0);
        let m = self.size_multiple();
        let (w, h) = (
            ((width + 2 * c).div_ceil(m) * m) as u64,
            ((height + 2 * c).div_ceil(m) * m) as u64,
        );
        let n = frames.max(1) as u64;
        let tasks = self.tasks() as u64;

        // Autoencoder, one image at a time: each level's activations, and the mid-block
        // attention (one head over every latent pixel) when the config has it.
        let vae = &self.vae.config;
        let mut vae_peak = 0u64;
        for (level, &ch) in vae.block_out_channels.iter().enumerate() {
            let px = (w >> level) * (h >> level);
            vae_peak = vae_peak.max(ch as u64 * px * F32 * LIVE_ACTIVATIONS);
        }
        let factor = vae.downsampling_factor() as u64;
        let latent_px = (w / factor) * (h / factor);
        if vae.mid_block_add_attention.unwrap_or(true) {
            vae_peak = vae_peak.max(latent_px * latent_px * F32 * LIVE_SCORES);
        }

        // UNet on `tasks * n` samples: every level's skip tensors stay alive until the up
        // path, and each attention level holds its score matrices.
        let unet = &self.unet.config;
        let heads = unet.heads();
        let samples = tasks * n;
        let joint = if self.config.cross_task_attention {
            tasks
        } else {
            1
        };
        let mut skips = 0u64;
        let mut attention = 0u64;
        for (level, &ch) in unet.block_out_channels.iter().enumerate() {
            let tokens = ((w / factor) >> level) * ((h / factor) >> level);
            skips += ch as u64 * tokens * samples * F32 * (unet.layers_per_block as u64 + 1);
            let has_attention = unet
                .down_block_types
                .get(level)
                .is_some_and(|t| t.starts_with("CrossAttn"));
            if has_attention {
                let joint_tokens = tokens * joint;
                let per_group = joint_tokens * joint_tokens * F32 * LIVE_SCORES;
                let groups = samples / joint;
                let h = heads.get(level).copied().unwrap_or(1) as u64;
                attention = attention.max(per_group * groups * h);
            }
        }
        let inputs = n * w * h * F32 * 3 * (2 + tasks);
        inputs + vae_peak.max(skips + attention)
    }
}

#[cfg(test)]
mod tests {
    use crate::{DidSee, LoadOptions};
    use candle_core::Device;

    fn tiny() -> DidSee {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/tiny-didsee");
        DidSee::load(&dir, &Device::Cpu, &LoadOptions::default()).unwrap()
    }

    #[test]
    fn the_estimate_grows_with_pixels_and_frames_and_quadratically_with_attention() {
        let m = tiny();
        let small = m.estimate_peak_bytes(64, 48, 1);
        assert!(small > 0);
        assert!(m.estimate_peak_bytes(64, 48, 2) > small);
        // 4x the pixels: attention at 16x, so well over 4x in all.
        let big = m.estimate_peak_bytes(128, 96, 1);
        assert!(big > 4 * small, "{small} -> {big}");
    }
}
