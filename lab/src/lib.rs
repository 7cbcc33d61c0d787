//! The didsee lab: everything offline around the model.
//!
//! - [`data`]: one frame type ([`data::Sample`]), the dataset readers (TransCG, ClearPose,
//!   DREDS / STD, and the synthetic layout), the synthetic on-disk format, test fixtures and the
//!   demo frame;
//! - [`synth`]: the synthetic RGB-D generator behind `didsee synth`;
//! - [`eval`]: metrics, the evaluation loop and its reports behind `didsee eval`;
//! - [`train`]: training data and the training loops behind `didsee train` / `train-vae`;
//! - [`io`]: reading and writing images, depth, JSON, NPY and PLY;
//! - [`ros2`]: ROS 2 MCAP recordings in and out, behind `didsee bag`.
//!
//! The daemon does not link this crate's code paths; the `didsee` binary's lab commands do.

pub mod data;
mod error;
pub mod eval;
pub mod io;
pub mod ros2;
pub mod synth;
pub mod train;

pub use error::LabError;
