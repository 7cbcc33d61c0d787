//! Depth-completion backends behind one small trait, and the registry that builds them by name.
//!
//! - [`backend`]: the trait the daemon (and the evaluation) drives, with its input and output;
//! - [`registry`]: `--backend NAME` to a boxed backend;
//! - [`classical`]: `fill`, `nearest` and `noop`; [`fill`]: the hole-filling they use;
//! - [`fusion`]: the sensor's depth where it can be trusted, the network's elsewhere;
//! - [`model`] (feature `model`): the DidSee model as a backend; [`embedded`]: the default model.
//!
//! Backends see plain buffers in metres and know nothing about iceoryx2 or the daemon.

pub mod backend;
pub mod classical;
#[cfg(feature = "model")]
pub mod embedded;
pub mod fill;
pub mod fusion;
#[cfg(feature = "model")]
pub mod model;
pub mod registry;

pub use backend::{Backend, BackendError, BackendInput, BackendOutput};
pub use registry::{build, by_name, BackendSpec, BACKENDS};
