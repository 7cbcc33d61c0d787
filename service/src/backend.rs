//! The one small trait every depth-completion backend implements, and the two classical ones.
//!
//! The daemon converts the request's raw depth to metres (NaN = missing) before calling a
//! backend, and turns the backend's metres into the response afterwards: backends see plain
//! buffers and know nothing about iceoryx2.

use std::time::{Duration, Instant};

use didsee_proto::{ColorEncoding, DepthRange};

use crate::fill::{fill_missing_depth, FillMethod};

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

/// Returns the raw depth unchanged: measures the transport alone.
#[derive(Debug, Default)]
pub struct NoopBackend;

impl Backend for NoopBackend {
    fn name(&self) -> &str {
        "noop"
    }
    fn complete(
        &mut self,
        input: &BackendInput<'_>,
        out: &mut BackendOutput,
    ) -> Result<(), BackendError> {
        out.depth_m.extend_from_slice(input.depth_m);
        out.range = input.range;
        Ok(())
    }
}

/// Classical baseline: valid depth kept, holes filled from valid neighbours (colour-guided).
#[derive(Debug)]
pub struct FillBackend {
    pub method: FillMethod,
}

impl Default for FillBackend {
    fn default() -> Self {
        Self {
            method: FillMethod::DEFAULT_GUIDED,
        }
    }
}

impl Backend for FillBackend {
    fn name(&self) -> &str {
        "fill"
    }
    fn complete(
        &mut self,
        input: &BackendInput<'_>,
        out: &mut BackendOutput,
    ) -> Result<(), BackendError> {
        let t = Instant::now();
        out.depth_m.extend_from_slice(input.depth_m);
        fill_missing_depth(
            &mut out.depth_m,
            input.color,
            input.width,
            input.height,
            self.method,
        );
        out.range = input.range;
        out.model = t.elapsed();
        Ok(())
    }
}

/// The backends `--backend` accepts.
pub const BACKENDS: &str = "didsee (the embedded model, or --model DIR), fill, nearest, noop";

/// What `--backend` and its options name.
#[derive(Debug, Clone, Default)]
pub struct BackendSpec {
    pub name: String,
    /// Model folder for `didsee`.
    pub model: Option<std::path::PathBuf>,
    /// Inference steps for `didsee` (1 = the paper's single step).
    pub steps: Option<usize>,
    /// `original` or `zero-snr`; `None` = the checkpoint's scheduler config.
    pub schedule: Option<String>,
    /// `cpu` or `cuda`.
    pub device: Option<String>,
}

/// Builds any backend, the model one included.
pub fn build(spec: &BackendSpec) -> Result<Box<dyn Backend>, BackendError> {
    if spec.name == "didsee" {
        return Ok(Box::new(crate::model_backend::ModelBackend::load(spec)?));
    }
    if spec.model.is_some() {
        return Err(BackendError::Failed(format!(
            "--model: only the didsee backend loads a model, not '{}'",
            spec.name
        )));
    }
    by_name(&spec.name).ok_or_else(|| {
        BackendError::Failed(format!(
            "--backend {}: unknown; allowed: {BACKENDS}",
            spec.name
        ))
    })
}

pub fn by_name(name: &str) -> Option<Box<dyn Backend>> {
    match name {
        "fill" => Some(Box::new(FillBackend::default())),
        "nearest" => Some(Box::new(FillBackend {
            method: FillMethod::Nearest,
        })),
        "noop" => Some(Box::new(NoopBackend)),
        _ => None,
    }
}
