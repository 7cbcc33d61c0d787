//! An estimate of the memory one prediction needs beyond the weights, from the configs and
//! the frame size alone, so a caller can refuse a frame before running out of memory.
//!
//! The largest terms: the autoencoder's full-resolution activations (it runs one image at a
//! time) and the UNet's skip tensors. Attention holds no score matrix
//! ([`crate::flash_attention`]), only copies of its queries, keys and values. A factor
//! covers the temporaries alive next to each.

use crate::pipeline::DidSee;

const F32: u64 = 4;
/// Tensors of one block's size alive at once (input, residual, normalised, output, ...);
/// calibrated on peak RSS (docs/measurements.md).
const LIVE_ACTIVATIONS: u64 = 8;
/// Queries, keys and values, each as a tensor and as the attention kernel's copy, the
/// transposed keys and the output.
const LIVE_ATTENTION: u64 = 3;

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
        let channels = &vae.block_out_channels;
        for (level, &ch) in channels.iter().enumerate() {
            // The decoder brings the next level's channels up to this resolution.
            let ch = channels.get(level + 1).map_or(ch, |&up| up.max(ch));
            let px = (w >> level) * (h >> level);
            vae_peak = vae_peak.max(ch as u64 * px * F32 * LIVE_ACTIVATIONS);
        }
        let factor = vae.downsampling_factor() as u64;

        // UNet on `tasks * n` samples: every level's skip tensors stay alive until the up
        // path, next to the largest attention level's working set.
        let unet = &self.unet.config;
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
                // Queries are one sample's tokens, keys the tokens of its task group.
                let qkv = ch as u64 * tokens * samples * F32 * (1 + 2 * joint);
                attention = attention.max(qkv * LIVE_ATTENTION);
            }
        }
        // The class refiner, on every frame at once after decoding: its input, a layer's
        // input and output (twice the width where the coarse branch joins) and the logits.
        let refiner = self.class_refiner.as_ref().map_or(0, |r| {
            let c = &r.config;
            let live = crate::class_refiner::INPUT_CHANNELS + 3 * c.hidden_channels + c.num_classes;
            n * w * h * F32 * live as u64
        });
        let inputs = n * w * h * F32 * 3 * (2 + tasks);
        inputs + vae_peak.max(skips + attention).max(refiner)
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
    fn the_estimate_grows_with_pixels_and_frames_and_linearly_with_attention_tokens() {
        let m = tiny();
        let small = m.estimate_peak_bytes(64, 48, 1);
        assert!(small > 0);
        assert!(m.estimate_peak_bytes(64, 48, 2) > small);
        let big = m.estimate_peak_bytes(128, 96, 1);
        assert!(big > 2 * small, "{small} -> {big}");
        // The tiny model attends at half resolution, and attention holds no score matrix:
        // 100x the pixels of 64x48 take about 100x the memory, not 100^2.
        let large = m.estimate_peak_bytes(640, 480, 1);
        assert!(large < 150 * small && large < 1 << 30, "{small} -> {large}");
    }
}
