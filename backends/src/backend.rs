//! The one small trait every depth-completion backend implements.
//!
//! The daemon converts the request's raw depth to metres (NaN = missing) before calling a
//! backend, and turns the backend's metres into the response afterwards: backends see plain
//! buffers and know nothing about iceoryx2.

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Duration;

use didsee_proto::{ColorEncoding, DepthRange};

/// One frame handed to a backend.
#[derive(Debug, Clone, Copy)]
pub struct BackendInput<'a> {
    pub width: usize,
    pub height: usize,
    /// H*W*3 interleaved.
    pub color: &'a [u8],
    pub color_encoding: ColorEncoding,
    /// Raw depth in metres, NaN where the sensor gave none or it lay outside `range`.
    pub depth_m: &'a [f32],
    /// The request's range; `None` = the backend's default.
    pub range: Option<DepthRange>,
    pub want_semantic: bool,
    /// The network's own depth everywhere (`true`, as the paper evaluates it) instead of the
    /// sensor-trusting fusion (`false`, the default).
    pub model_only: bool,
}

/// A backend's answer. The daemon reuses one across requests (no allocation on the hot path),
/// so a backend overwrites every field it uses: `clear()` first, then fill.
#[derive(Debug, Clone, Default)]
pub struct BackendOutput {
    /// Completed depth in metres, `width * height` values.
    pub depth_m: Vec<f32>,
    /// Class per pixel; empty when the backend predicts none (or it was not asked for).
    pub class_map: Vec<u8>,
    pub num_classes: u32,
    /// Per pixel, where its depth came from ([`crate::fusion::DepthSource`]); empty when the
    /// backend does not say.
    pub source_map: Vec<u8>,
    /// The range the backend worked in, if any.
    pub range: Option<DepthRange>,
    /// Time spent preparing model inputs (inside the backend).
    pub preprocess: Duration,
    pub model: Duration,
}

impl BackendOutput {
    /// Resets to "nothing predicted", keeping the buffers' capacity.
    pub fn clear(&mut self) {
        self.depth_m.clear();
        self.class_map.clear();
        self.num_classes = 0;
        self.source_map.clear();
        self.range = None;
        self.preprocess = Duration::ZERO;
        self.model = Duration::ZERO;
    }
}

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("{0}")]
    Failed(String),
}

pub trait Backend {
    /// Name shown by `didsee status`.
    fn name(&self) -> &str;

    /// A flag another thread raises to stop work in progress: a backend whose calls can run
    /// long checks it and fails the call early. Backends that answer quickly ignore it.
    fn set_interrupt(&mut self, _flag: Arc<AtomicBool>) {}

    /// Peak bytes (beyond what is resident) of one call on `frames` frames of `width` x
    /// `height`, when the backend can tell; the daemon refuses frames over its budget.
    fn estimate_peak_bytes(&self, _width: usize, _height: usize, _frames: usize) -> Option<u64> {
        None
    }

    /// Completes several frames of one size; models batch them into one call. `outs` has one
    /// cleared output per input.
    fn complete_batch(
        &mut self,
        inputs: &[BackendInput<'_>],
        outs: &mut [BackendOutput],
    ) -> Result<(), BackendError> {
        for (input, out) in inputs.iter().zip(outs.iter_mut()) {
            self.complete(input, out)?;
        }
        Ok(())
    }

    /// Completes `input` into `out` (already cleared by the caller).
    fn complete(
        &mut self,
        input: &BackendInput<'_>,
        out: &mut BackendOutput,
    ) -> Result<(), BackendError>;
}
