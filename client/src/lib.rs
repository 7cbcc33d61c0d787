//! Client of the didsee daemon.
//!
//! ```no_run
//! use didsee_client::{Client, Frame};
//! # fn main() -> Result<(), didsee_client::ClientError> {
//! let mut client = Client::connect("didsee/depth")?;
//! let (w, h) = (640, 480);
//! let rgb = vec![0u8; w * h * 3];
//! let depth_mm = vec![0u16; w * h];
//! let frame = Frame::realsense(w as u32, h as u32, &rgb, &depth_mm, 0.001);
//! let completed = client.complete(&frame)?;
//! println!("centre depth {} m", completed.depth_m[h / 2 * w + w / 2]);
//! # Ok(()) }
//! ```
//!
//! For camera callbacks there is a zero-copy path: [`Client::loan`] hands out the shared-memory
//! request to write into, and [`Pending::wait`] returns the answer viewed in place.

mod client;
mod error;
mod frame;
pub mod stream;

pub use client::{Answer, Client, ClientOptions, FrameLoan, Pending, RawLoan};
pub use didsee_proto as proto;
pub use didsee_proto::DaemonStatus;
pub use error::ClientError;
pub use frame::{Completed, DepthInput, Frame};
pub use stream::{CompletedFrame, CompletedSubscriber, FramePublisher};
