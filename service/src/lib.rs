//! didsee: depth completion for transparent and shiny objects, served over iceoryx2.
//!
//! - [`fill`]: classical hole filling (the `fill` backend and the model's preprocessing);
//! - [`backend`]: the trait the daemon drives, with the classical backends;
//! - [`model_backend`]: the DidSee model as a backend; [`embedded`]: the default model;
//! - [`synth`]: the synthetic data generator; [`train`]: training data for `didsee train`;
//! - [`daemon`]: the iceoryx2 server loop;
//! - [`geometry`]: pinhole back-projection;
//! - [`output`]: the files `didsee complete` writes (PNG mm, NPY metres, PLY, JSON);
//! - [`sample`]: the built-in synthetic frame the demo completes;
//! - [`synth`]: the synthetic RGB-D dataset generator behind `didsee synth`.

pub mod backend;
pub mod daemon;
pub mod embedded;
pub mod eval;
pub mod fill;
pub mod geometry;
pub mod model_backend;
pub mod output;
pub mod sample;
pub mod synth;
pub mod train;
