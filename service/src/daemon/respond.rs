//! Turns one request (header + payload bytes) into a response header and payload, the same way
//! for request-response and for streamed frames.

use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use didsee_proto::{
    validate_request, Limits, ProtocolError, RequestHeader, RequestKind, RequestView,
    ResponseHeader, ResponseLayout, ResponseSections, Status,
};
use tracing::{debug, warn};

use crate::backend::{Backend, BackendInput, BackendOutput};
use crate::fill::depth_to_metres;
use crate::geometry::PinholeIntrinsics;

/// A computed answer waiting to be written into shared memory.
pub struct Outcome {
    pub header: ResponseHeader,
    pub body: Body,
    /// Started when postprocessing began; the daemon stops it after writing the payload.
    pub postprocess_started: Instant,
}

pub enum Body {
    Empty,
    Json(Vec<u8>),
    Frame {
        layout: ResponseLayout,
        output: BackendOutput,
        points: Option<Vec<f32>>,
    },
}

impl Outcome {
    pub fn payload_len(&self) -> usize {
        match &self.body {
            Body::Empty => 0,
            Body::Json(j) => j.len(),
            Body::Frame { layout, .. } => layout.total_len,
        }
    }

    /// Initialises every byte of `out` (`payload_len()` long), padding included.
    pub fn write(&self, out: &mut [MaybeUninit<u8>]) {
        match &self.body {
            Body::Empty => {}
            Body::Json(j) => write_bytes(out, j),
            Body::Frame {
                layout,
                output,
                points,
            } => {
                for b in out.iter_mut() {
                    // Padding only in practice; sections overwrite the rest below.
                    b.write(0);
                }
                write_bytes(
                    &mut out[..layout.depth_len],
                    bytemuck::cast_slice(&output.depth_m),
                );
                if let (Some(off), Some(c)) = (layout.class_offset, &output.class_map) {
                    write_bytes(&mut out[off..off + layout.class_len], c);
                }
                if let (Some(off), Some(p)) = (layout.points_offset, points) {
                    write_bytes(
                        &mut out[off..off + layout.points_len],
                        bytemuck::cast_slice(p),
                    );
                }
            }
        }
    }

    pub fn finish_timings(&mut self) {
        self.header.timings.postprocess_us = micros(self.postprocess_started.elapsed());
    }
}

fn write_bytes(dst: &mut [MaybeUninit<u8>], src: &[u8]) {
    assert_eq!(dst.len(), src.len());
    // SAFETY: MaybeUninit<u8> has u8's layout; equal lengths were asserted; no overlap (the
    // destination is a fresh shared-memory loan).
    unsafe {
        core::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr().cast::<u8>(), src.len());
    }
}

pub fn micros(d: Duration) -> u32 {
    d.as_micros().min(u32::MAX as u128) as u32
}

fn base_header(h: &RequestHeader) -> ResponseHeader {
    ResponseHeader {
        kind: h.kind,
        request_id: h.request_id,
        frame_seq: h.frame_seq,
        capture_time_ns: h.capture_time_ns,
        width: h.width,
        height: h.height,
        ..Default::default()
    }
}

pub fn error_outcome(h: &RequestHeader, e: &ProtocolError) -> Outcome {
    let mut header = base_header(h);
    header.status = e.status as u32;
    header.set_error_message(&e.message);
    Outcome {
        header,
        body: Body::Empty,
        postprocess_started: Instant::now(),
    }
}

/// Scratch buffers reused across requests so the hot path does not allocate the input copy.
#[derive(Default)]
pub struct Scratch {
    depth_m: Vec<f32>,
}

/// Validates and runs one request. `status_json` produces the status payload on demand.
pub fn handle(
    h: &RequestHeader,
    payload: &[u8],
    limits: &Limits,
    backend: &mut dyn Backend,
    scratch: &mut Scratch,
    queue_wait: Duration,
    status_json: impl FnOnce() -> Vec<u8>,
) -> Outcome {
    let valid = match validate_request(h, payload.len(), limits) {
        Ok(v) => v,
        Err(e) => {
            warn!(request_id = h.request_id, status = ?e.status, "rejected: {}", e.message);
            return error_outcome(h, &e);
        }
    };
    if valid.kind == RequestKind::Status {
        let mut header = base_header(h);
        header.sections = ResponseSections::JSON;
        return Outcome {
            header,
            body: Body::Json(status_json()),
            postprocess_started: Instant::now(),
        };
    }
    let t0 = Instant::now();
    let view = match RequestView::new(&valid, payload) {
        Ok(v) => v,
        Err(e) => return error_outcome(h, &e),
    };
    depth_to_metres(&view.depth, valid.range, &mut scratch.depth_m);
    let preprocess = t0.elapsed();
    let (w, ht) = (valid.layout.width, valid.layout.height);
    let input = BackendInput {
        width: w,
        height: ht,
        color: view.color,
        color_encoding: valid.color_encoding,
        depth_m: &scratch.depth_m,
        range: valid.range,
        want_semantic: valid.want_semantic,
    };
    let t1 = Instant::now();
    let result = backend.complete(&input);
    let model_wall = t1.elapsed();
    let mut output = match result {
        Ok(o) => o,
        Err(e) => {
            return error_outcome(
                h,
                &ProtocolError::new(Status::BackendError, format!("backend: {e}")),
            )
        }
    };
    let postprocess_started = Instant::now();
    if output.depth_m.len() != w * ht {
        return error_outcome(
            h,
            &ProtocolError::new(
                Status::BackendError,
                format!(
                    "backend {} returned {} depth pixels for {w}x{ht}",
                    backend.name(),
                    output.depth_m.len()
                ),
            ),
        );
    }
    if !valid.want_semantic {
        output.class_map = None;
    }
    let points = valid.intrinsics.filter(|_| valid.want_points).map(|k| {
        let mut p = vec![0f32; w * ht * 3];
        PinholeIntrinsics::from(k).organised_cloud(&output.depth_m, w, &mut p);
        p
    });
    let has_class = output.class_map.as_ref().is_some_and(|c| c.len() == w * ht);
    if !has_class {
        output.class_map = None;
    }
    let layout = ResponseLayout::new(w, ht, has_class, points.is_some());
    let mut header = base_header(h);
    header.sections = ResponseSections::DEPTH
        | if has_class {
            ResponseSections::CLASS_MAP
        } else {
            0
        }
        | if points.is_some() {
            ResponseSections::POINTS
        } else {
            0
        };
    header.num_classes = if has_class { output.num_classes } else { 0 };
    if let Some(r) = output.range {
        header.range_min_m = r.min_m;
        header.range_max_m = r.max_m;
    }
    let model = if output.model.is_zero() {
        model_wall
    } else {
        output.model
    };
    header.timings.queue_wait_us = micros(queue_wait);
    header.timings.preprocess_us = micros(preprocess + output.preprocess);
    header.timings.model_us = micros(model);
    debug!(
        request_id = h.request_id,
        width = w,
        height = ht,
        queue_wait_us = header.timings.queue_wait_us,
        preprocess_us = header.timings.preprocess_us,
        model_us = header.timings.model_us,
        "completed"
    );
    Outcome {
        header,
        body: Body::Frame {
            layout,
            output,
            points,
        },
        postprocess_started,
    }
}
