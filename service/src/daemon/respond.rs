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

/// Buffers reused across requests so the hot path does not allocate.
#[derive(Default)]
pub struct Scratch {
    depth_in_m: Vec<f32>,
    output: BackendOutput,
    points_m: Vec<f32>,
}

/// A computed answer waiting to be written into shared memory (its frame data is in the
/// `Scratch` that `handle` filled).
pub struct Outcome {
    pub header: ResponseHeader,
    pub body: Body,
    /// Started when postprocessing began; `finish_timings` stops it after the payload is written.
    pub postprocess_started: Instant,
}

pub enum Body {
    Empty,
    Json(Vec<u8>),
    Frame(ResponseLayout),
}

impl Outcome {
    pub fn payload_len(&self) -> usize {
        match &self.body {
            Body::Empty => 0,
            Body::Json(j) => j.len(),
            Body::Frame(layout) => layout.total_len,
        }
    }

    /// Initialises every byte of `out` (`payload_len()` long), padding included.
    pub fn write(&self, scratch: &Scratch, out: &mut [MaybeUninit<u8>]) {
        match &self.body {
            Body::Empty => {}
            Body::Json(j) => write_bytes(out, j),
            Body::Frame(layout) => {
                write_bytes(
                    &mut out[..layout.depth_len],
                    bytemuck::cast_slice(&scratch.output.depth_m),
                );
                let mut end = layout.depth_len;
                if let Some(off) = layout.class_offset {
                    zero(&mut out[end..off]);
                    write_bytes(
                        &mut out[off..off + layout.class_len],
                        &scratch.output.class_map,
                    );
                    end = off + layout.class_len;
                }
                if let Some(off) = layout.points_offset {
                    zero(&mut out[end..off]);
                    write_bytes(
                        &mut out[off..off + layout.points_len],
                        bytemuck::cast_slice(&scratch.points_m),
                    );
                }
            }
        }
    }

    pub fn finish_timings(&mut self) {
        self.header.timings.postprocess_us = micros(self.postprocess_started.elapsed());
    }
}

fn zero(out: &mut [MaybeUninit<u8>]) {
    for b in out {
        b.write(0);
    }
}

fn write_bytes(dst: &mut [MaybeUninit<u8>], src: &[u8]) {
    assert_eq!(dst.len(), src.len());
    // SAFETY: MaybeUninit<u8> has u8's layout; equal lengths were asserted; no overlap (the
    // destination is a fresh shared-memory loan or a buffer of the caller's).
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
    depth_to_metres(&view.depth, valid.range, &mut scratch.depth_in_m);
    let preprocess = t0.elapsed();
    let (w, ht) = (valid.layout.width, valid.layout.height);
    let input = BackendInput {
        width: w,
        height: ht,
        color: view.color,
        color_encoding: valid.color_encoding,
        depth_m: &scratch.depth_in_m,
        range: valid.range,
        want_semantic: valid.want_semantic,
    };
    let out = &mut scratch.output;
    out.clear();
    let t1 = Instant::now();
    let result = backend.complete(&input, out);
    let model_wall = t1.elapsed();
    if let Err(e) = result {
        return error_outcome(
            h,
            &ProtocolError::new(Status::BackendError, format!("backend: {e}")),
        );
    }
    let postprocess_started = Instant::now();
    if out.depth_m.len() != w * ht {
        return error_outcome(
            h,
            &ProtocolError::new(
                Status::BackendError,
                format!(
                    "backend {} returned {} depth pixels for {w}x{ht}",
                    backend.name(),
                    out.depth_m.len()
                ),
            ),
        );
    }
    let has_class = valid.want_semantic && out.class_map.len() == w * ht;
    let want_points = valid.want_points && valid.intrinsics.is_some();
    if let Some(k) = valid.intrinsics.filter(|_| want_points) {
        scratch.points_m.resize(w * ht * 3, 0.0);
        PinholeIntrinsics::from(k).organised_cloud(&out.depth_m, w, &mut scratch.points_m);
    }
    let layout = ResponseLayout::new(w, ht, has_class, want_points);
    let mut header = base_header(h);
    header.sections = ResponseSections::DEPTH
        | if has_class {
            ResponseSections::CLASS_MAP
        } else {
            0
        }
        | if want_points {
            ResponseSections::POINTS
        } else {
            0
        };
    header.num_classes = if has_class { out.num_classes } else { 0 };
    if let Some(r) = out.range {
        header.range_min_m = r.min_m;
        header.range_max_m = r.max_m;
    }
    let model = if out.model.is_zero() {
        model_wall
    } else {
        out.model
    };
    header.timings.queue_wait_us = micros(queue_wait);
    header.timings.preprocess_us = micros(preprocess + out.preprocess);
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
        body: Body::Frame(layout),
        postprocess_started,
    }
}
