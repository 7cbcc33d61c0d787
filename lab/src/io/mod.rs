//! The lab's one file I/O module: [`read`] for images, depth, JSON and NPY; [`write`] for the
//! same and PLY point clouds; [`preview`] for colourised depth. Every error is a
//! [`LabError`](crate::LabError) that names its file.

pub mod preview;
pub mod read;
pub mod write;
