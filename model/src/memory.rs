//! An estimate of the memory one prediction needs beyond the weights, from the configs and
//! the frame size alone, so a caller can refuse a frame before running out of memory.
//!
//! The largest terms: the autoencoder's full-resolution activations (it runs one image at a
//! time), the UNet's skip tensors, and the attention scores, which are computed a chunk of
//! queries at a time (`attention::SCORE_CHUNK_BYTES`), so they are bounded instead of
//! quadratic in the tokens. A factor covers the temporaries alive next to each.

use crate::attention::SCORE_CHUNK_BYTES;
use crate::pipeline::DidSee;

const F32: u64 = 4;
/// Tensors of one block's size alive at once (input, residual, normalised, output, ...);
/// calibrated on peak RSS (docs/measurements.md).
const LIVE_ACTIVATIONS: u64 = 8;
/// Score matrix, its softmax and the exponentials in between.
const LIVE_SCORES: u64 = 3;

/// Bytes alive for `count` f32 attention scores computed a chunk of queries at a time.
fn scores(count: u64) -> u64 {
    (count * F32).min(SCORE_CHUNK_BYTES as u64) * LIVE_SCORES
}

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
        let latent_px = (w / factor) * (h / factor);
        if vae.mid_block_add_attention.unwrap_or(true) {
            vae_peak = vae_peak.max(scores(latent_px * latent_px));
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
                // Queries are one sample's tokens, keys the tokens of its task group.
                let h = heads.get(level).copied().unwrap_or(1) as u64;
                let qkv = ch as u64 * tokens * samples * F32 * (3 + joint);
                attention = attention.max(scores(tokens * tokens * joint * samples * h) + qkv);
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
    fn the_estimate_grows_with_pixels_and_frames_and_stays_bounded_by_attention_chunks() {
        let m = tiny();
        let small = m.estimate_peak_bytes(64, 48, 1);
        assert!(small > 0);
        assert!(m.estimate_peak_bytes(64, 48, 2) > small);
        let big = m.estimate_peak_bytes(128, 96, 1);
        assert!(big > 2 * small, "{small} -> {big}");
        // The tiny model attends at half resolution; chunked scores keep a 640x480 frame
        // near linear: 100x the pixels of 64x48 within far less than 100^2 the memory.
        let large = m.estimate_peak_bytes(640, 480, 1);
        assert!(large < 200 * small && large < 2 << 30, "{small} -> {large}");
    }
}
