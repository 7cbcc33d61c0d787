//! ROS 2 recordings: read an MCAP bag's colour, depth and camera-info topics, complete each
//! colour / depth pair, and write the bag back with the completed depth, point cloud and
//! class image added (`didsee bag`, docs/ros2.md).
//!
//! - [`msgs`]: the `sensor_msgs` types and their CDR form;
//! - [`image`]: ROS images to didsee frames and back, point clouds;
//! - [`topics`]: what a recording holds and which topics are paired;
//! - [`pairing`]: colour / depth pairing by header stamp;
//! - [`complete`]: a daemon or an in-process backend completes the pairs;
//! - [`bag`]: the run itself (`output` writes on a thread of its own);
//! - [`example`]: a small synthetic recording laid out as a RealSense driver records it.

pub mod bag;
pub mod complete;
pub mod example;
pub mod image;
pub mod msgs;
mod output;
pub mod pairing;
pub mod topics;

pub use bag::{run, BagOptions, BagSummary, OutputTopics};
pub use complete::{Completer, RequestSettings};
/// Chunk compression of the output.
pub use mcap::Compression;
pub use topics::TopicChoice;
