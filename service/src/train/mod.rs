//! Training data for `didsee train` and `didsee train-vae` (the loops live with the CLI).

pub mod data;

pub use data::{check_crop, TrainingSet};
