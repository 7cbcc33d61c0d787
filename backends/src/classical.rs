//! The classical backends: `noop` (the transport alone) and `fill` / `nearest` (hole filling).

use std::time::Instant;

use crate::backend::{Backend, BackendError, BackendInput, BackendOutput};
use crate::fill::{fill_missing_depth, FillMethod};
use crate::fusion::DepthSource;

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
        out.source_map.extend(input.depth_m.iter().map(|d| {
            if d.is_finite() {
                DepthSource::Sensor as u8
            } else {
                DepthSource::Fill as u8
            }
        }));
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
