//! DidSee: depth completion for transparent and specular objects with a single-step,
//! zero-terminal-SNR Stable-Diffusion-2 UNet (arXiv 2506.21034), in candle.
//!
//! The model is read from a diffusers-layout folder: `unet/`, `vae/`, `scheduler/` with their
//! `config.json` and safetensors, plus `didsee.json` and the empty-prompt embedding (see
//! [`folder`]). Nothing about sizes is hard-coded. This crate knows nothing about daemons.

pub mod attention;
pub mod bf16;
pub mod bf16_layers;
pub mod blocks;
pub mod class_refiner;
pub mod clip;
pub mod config;
pub mod convert;
pub mod embeddings;
pub mod error;
pub mod flash_attention;
pub mod folder;
pub mod interrupt;
pub mod kernels;
pub mod layers;
pub mod memory;
pub mod pipeline;
pub mod precision;
pub mod schedule;
pub mod sd2;
pub mod small;
pub mod train;
pub mod unet;
pub mod vae;
pub mod winograd;

#[cfg(test)]
mod test_util;

pub use error::{ModelError, Result};
pub use interrupt::Interrupt;
pub use pipeline::{DidSee, FrameInput, FrameOutput, LoadOptions, StageTimes};
pub use precision::Precision;
