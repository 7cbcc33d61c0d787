//! Frames and datasets.
//!
//! - [`sample`]: one frame (RGB, raw and GT depth in metres, masks, intrinsics) and the class
//!   names of the protocol's class map;
//! - [`dataset`]: opening a dataset by name, with readers in [`transcg`], [`clearpose`],
//!   [`dreds`] (DREDS and STD share a layout) and [`synthetic`] (what `didsee synth` writes, in
//!   the format of [`synthetic_format`]);
//! - [`fixture`]: tiny datasets in each exact on-disk layout, for tests and examples.

pub mod clearpose;
pub mod dataset;
pub mod dreds;
pub mod fixture;
pub mod sample;
pub mod synthetic;
pub mod synthetic_format;
pub mod transcg;

pub use dataset::{open, Dataset, OpenOptions, DATASETS};
pub use sample::{Intrinsics, Sample, CLASS_NAMES};
pub use synthetic::{open_synthetic, Synthetic};
