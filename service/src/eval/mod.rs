//! Evaluation: the benchmark metrics, readers for the public transparent-object datasets, and
//! the evaluation loop and reports behind `didsee eval`.
//!
//! - [`metrics`]: RMSE / REL / MAE (metres) and delta accuracies per image over a mask, their
//!   mean over images, and per-class IoU / pixel accuracy;
//! - [`sample`]: one evaluation frame (RGB, raw and GT depth in metres, masks, intrinsics);
//! - [`dataset`]: opening a dataset by name, with readers in [`transcg`], [`clearpose`],
//!   [`dreds`] (DREDS and STD share a layout) and [`synthetic`] (what `didsee synth` writes);
//! - [`predict`]: the methods a run compares (in-process backends, a running daemon);
//! - [`run`]: the loop; [`report`] and [`visual`] write what it measured;
//! - [`fixture`]: tiny datasets in each exact on-disk layout, for tests and examples.

pub mod clearpose;
pub mod dataset;
pub mod dreds;
mod error;
pub mod fixture;
mod io;
pub mod metrics;
pub mod predict;
pub mod report;
pub mod run;
pub mod sample;
pub mod synthetic;
pub mod transcg;
pub mod visual;

pub use dataset::{open, Dataset, OpenOptions, DATASETS};
pub use error::EvalError;
pub use sample::{Intrinsics, Sample};
pub use synthetic::{open_synthetic, Synthetic};

#[cfg(test)]
mod tests;
