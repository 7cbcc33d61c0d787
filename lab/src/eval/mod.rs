//! Evaluation: the benchmark metrics and the loop and reports behind `didsee eval`.
//!
//! - [`metrics`]: RMSE / REL / MAE (metres) and delta accuracies per image over a mask, their
//!   mean over images, and per-class IoU / pixel accuracy;
//! - [`predict`]: the methods a run compares (in-process backends, a running daemon);
//! - [`run`]: the loop; [`report`] and [`visual`] write what it measured.
//!
//! The frames come from [`crate::data`].

pub mod metrics;
pub mod predict;
pub mod report;
pub mod run;
pub mod visual;

#[cfg(test)]
mod tests;
