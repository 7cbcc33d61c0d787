//! Turns one request (header + payload bytes) into a response header and payload, the same way
//! for request-response and for streamed frames.

use std::mem::MaybeUninit;
use std::time::{Duration, Instant};

use didsee_proto::{
    validate_request, DepthRange, DepthView, Limits, ProtocolError, RequestHeader, RequestKind,
    RequestView, ResponseHeader, ResponseLayout, ResponseSections, ResponseWarnings, Status,
    ValidRequest,
};
use tracing::debug;

use didsee_backends::fill::depth_to_metres;
use didsee_backends::{Backend, BackendInput, BackendOutput};

/// Buffers reused across requests so the hot path does not allocate; one slot per request of
/// a batch.
#[derive(Default)]
pub struct Scratch {
    slots: Vec<Slot>,
}

#[derive(Default)]
struct Slot {
    depth_in_m: Vec<f32>,
    output: BackendOutput,
    points_m: Vec<f32>,
}

impl Scratch {
    fn ensure(&mut self, n: usize) {
        if self.slots.len() < n {
            self.slots.resize_with(n, Slot::default);
        }
    }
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
    /// The layout, and the scratch slot holding the data.
    Frame(ResponseLayout, usize),
}

impl Outcome {
    pub fn payload_len(&self) -> usize {
        match &self.body {
            Body::Empty => 0,
            Body::Json(j) => j.len(),
            Body::Frame(layout, _) => layout.total_len,
        }
    }

    /// Initialises every byte of `out` (`payload_len()` long), padding included.
    pub fn write(&self, scratch: &Scratch, out: &mut [MaybeUninit<u8>]) {
        match &self.body {
            Body::Empty => {}
            Body::Json(j) => write_bytes(out, j),
            Body::Frame(layout, slot) => {
                let slot = &scratch.slots[*slot];
                write_bytes(
                    &mut out[..layout.depth_len],
                    bytemuck::cast_slice(&slot.output.depth_m),
                );
                let mut end = layout.depth_len;
                if let Some(off) = layout.class_offset {
                    zero(&mut out[end..off]);
                    write_bytes(
                        &mut out[off..off + layout.class_len],
                        &slot.output.class_map,
                    );
                    end = off + layout.class_len;
                }
                if let Some(off) = layout.points_offset {
                    zero(&mut out[end..off]);
                    write_bytes(
                        &mut out[off..off + layout.points_len],
                        bytemuck::cast_slice(&slot.points_m),
                    );
                    end = off + layout.points_len;
                }
                if let Some(off) = layout.source_offset {
                    zero(&mut out[end..off]);
                    write_bytes(
                        &mut out[off..off + layout.source_len],
                        &slot.output.source_map,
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

/// A validated frame request waiting for the backend.
pub struct FrameJob<'a> {
    header: RequestHeader,
    valid: ValidRequest,
    view: RequestView<'a>,
    preprocess: Duration,
    queue_wait: Duration,
}

impl FrameJob<'_> {
    /// The answer refusing this frame when the backend estimates that it alone needs more
    /// than `budget` bytes.
    pub fn memory_refusal(&self, backend: &dyn Backend, budget: Option<u64>) -> Option<Outcome> {
        let (w, h) = (self.valid.layout.width, self.valid.layout.height);
        let budget = budget?;
        match backend.estimate_peak_bytes(w, h, 1) {
            Some(need) if need > budget => Some(error_outcome(
                &self.header,
                &ProtocolError::new(
                    Status::OverMemoryBudget,
                    format!(
                        "width x height: {w}x{h} needs about {:.2} GiB with this model, more than \
                         the daemon's memory budget of {:.2} GiB (didsee serve --max-memory)",
                        gib(need),
                        gib(budget)
                    ),
                ),
            )),
            _ => None,
        }
    }
}

fn gib(bytes: u64) -> f64 {
    bytes as f64 / f64::from(1u32 << 30)
}

/// How many frames of `width` x `height` may share one backend call within `budget`.
pub fn frames_within_budget(
    backend: &dyn Backend,
    width: usize,
    height: usize,
    max_batch: usize,
    budget: Option<u64>,
) -> usize {
    let Some(budget) = budget else {
        return max_batch;
    };
    (1..=max_batch)
        .take_while(|&n| {
            backend
                .estimate_peak_bytes(width, height, n)
                .is_none_or(|need| need <= budget)
        })
        .last()
        .unwrap_or(1)
}

/// A request after validation: answered already (error, status), or a frame to compute.
pub enum Prepared<'a> {
    Done(Outcome),
    Frame(FrameJob<'a>),
}

/// Validates a request and, for a frame, converts its depth to metres into scratch slot
/// `slot`. `status_json` produces the status payload on demand.
pub fn prepare<'a>(
    h: &RequestHeader,
    payload: &'a [u8],
    limits: &Limits,
    scratch: &mut Scratch,
    slot: usize,
    queue_wait: Duration,
    status_json: impl FnOnce() -> Vec<u8>,
) -> Prepared<'a> {
    let valid = match validate_request(h, payload.len(), limits) {
        Ok(v) => v,
        Err(e) => {
            // Logged by the caller's RejectionLog, which keeps floods to a line per interval.
            return Prepared::Done(error_outcome(h, &e));
        }
    };
    if valid.kind == RequestKind::Status {
        let mut header = base_header(h);
        header.sections = ResponseSections::JSON;
        return Prepared::Done(Outcome {
            header,
            body: Body::Json(status_json()),
            postprocess_started: Instant::now(),
        });
    }
    let t0 = Instant::now();
    let view = match RequestView::new(&valid, payload) {
        Ok(v) => v,
        Err(e) => return Prepared::Done(error_outcome(h, &e)),
    };
    scratch.ensure(slot + 1);
    depth_to_metres(
        &view.depth,
        valid.range,
        &mut scratch.slots[slot].depth_in_m,
    );
    Prepared::Frame(FrameJob {
        header: *h,
        valid,
        view,
        preprocess: t0.elapsed(),
        queue_wait,
    })
}

/// Runs the backend once over `jobs` (slots 0..n of `scratch`, as `prepare` filled them) and
/// builds each answer.
pub fn run_batch(
    jobs: &[FrameJob<'_>],
    backend: &mut dyn Backend,
    scratch: &mut Scratch,
) -> Vec<Outcome> {
    let n = jobs.len();
    scratch.ensure(n);
    let (inputs_part, _) = scratch.slots.split_at_mut(n);
    let mut outs: Vec<BackendOutput> = inputs_part
        .iter_mut()
        .map(|s| {
            let mut o = std::mem::take(&mut s.output);
            o.clear();
            o
        })
        .collect();
    let inputs: Vec<BackendInput<'_>> = jobs
        .iter()
        .zip(inputs_part.iter())
        .map(|(j, s)| BackendInput {
            width: j.valid.layout.width,
            height: j.valid.layout.height,
            color: j.view.color,
            color_encoding: j.valid.color_encoding,
            depth_m: &s.depth_in_m,
            range: j.valid.range,
            want_semantic: j.valid.want_semantic,
            model_only: j.valid.model_only,
        })
        .collect();
    let t1 = Instant::now();
    let result = backend.complete_batch(&inputs, &mut outs);
    let model_wall = t1.elapsed();
    drop(inputs);
    for (slot, o) in scratch.slots.iter_mut().zip(outs) {
        slot.output = o;
    }
    if n > 1 {
        debug!(
            batch = n,
            model_us = micros(model_wall),
            "batched backend call"
        );
    }
    jobs.iter()
        .enumerate()
        .map(|(i, job)| match &result {
            Err(e) => error_outcome(
                &job.header,
                &ProtocolError::new(Status::BackendError, format!("backend: {e}")),
            ),
            Ok(()) => finish(job, i, backend.name(), scratch, model_wall),
        })
        .collect()
}

fn finish(
    job: &FrameJob<'_>,
    slot_index: usize,
    backend: &str,
    scratch: &mut Scratch,
    model_wall: Duration,
) -> Outcome {
    let h = &job.header;
    let valid = &job.valid;
    let postprocess_started = Instant::now();
    let slot = &mut scratch.slots[slot_index];
    let out = &slot.output;
    let (w, ht) = (valid.layout.width, valid.layout.height);
    if out.depth_m.len() != w * ht {
        return error_outcome(
            h,
            &ProtocolError::new(
                Status::BackendError,
                format!(
                    "backend {backend} returned {} depth pixels for {w}x{ht}",
                    out.depth_m.len()
                ),
            ),
        );
    }
    let has_class = valid.want_semantic && out.class_map.len() == w * ht;
    let want_points = valid.want_points && valid.intrinsics.is_some();
    if let Some(k) = valid.intrinsics.filter(|_| want_points) {
        slot.points_m.resize(w * ht * 3, 0.0);
        k.organised_cloud(&out.depth_m, w, &mut slot.points_m);
    }
    let out = &slot.output;
    let has_source = valid.want_source && out.source_map.len() == w * ht;
    let layout = ResponseLayout::new(w, ht, has_class, want_points).with_source_map(has_source);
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
        }
        | if has_source {
            ResponseSections::SOURCE_MAP
        } else {
            0
        };
    header.num_classes = if has_class { out.num_classes } else { 0 };
    if let Some(w) = depth_scale_warning(&slot.depth_in_m, &job.view.depth, valid.range) {
        header.warnings |= ResponseWarnings::DEPTH_SCALE;
        header.set_error_message(&w);
        debug!(request_id = h.request_id, warning = %w, "suspicious input depth");
    }
    if let Some(r) = out.range {
        header.range_min_m = r.min_m;
        header.range_max_m = r.max_m;
    }
    let model = if out.model.is_zero() {
        model_wall
    } else {
        out.model
    };
    header.timings.queue_wait_us = micros(job.queue_wait);
    header.timings.preprocess_us = micros(job.preprocess + out.preprocess);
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
        body: Body::Frame(layout, slot_index),
        postprocess_started,
    }
}

/// Fewer valid pixels than this fraction of the frame make an answer warn.
const MIN_VALID_FRACTION: f64 = 0.02;
/// A median sensor depth outside these metres makes an answer warn: RGB-D cameras (structured
/// light, stereo, time of flight) measure well between about 0.1 and 6 m, and a depth scale
/// off by 10x (0.1 mm read as mm) lands outside.
const PLAUSIBLE_MEDIAN_M: (f32, f32) = (0.1, 6.0);

/// The warning for sensor depth (`depth_in_m`: after the scale and the range, NaN = not
/// valid) that points at a wrong depth scale, if any.
pub fn depth_scale_warning(
    depth_in_m: &[f32],
    depth: &DepthView<'_>,
    range: Option<DepthRange>,
) -> Option<String> {
    if depth_in_m.is_empty() {
        return None;
    }
    let scale = match depth {
        DepthView::U16 {
            scale_m_per_unit, ..
        } => format!("depth_scale_m_per_unit {scale_m_per_unit}"),
        DepthView::F32Metres(_) => "f32 depth in metres".to_string(),
    };
    // Every 7th pixel is plenty for a fraction and a median, and costs little per request.
    let mut sample: Vec<f32> = depth_in_m
        .iter()
        .step_by(7)
        .copied()
        .filter(|d| d.is_finite())
        .collect();
    let fraction = sample.len() as f64 / depth_in_m.len().div_ceil(7) as f64;
    if fraction < MIN_VALID_FRACTION {
        let inside = range.map_or(String::new(), |r| {
            format!(" inside [{}, {}] m", r.min_m, r.max_m)
        });
        return Some(format!(
            "{:.1} % of depth pixels are valid{inside}: is the depth scale right ({scale})?",
            100.0 * fraction
        ));
    }
    let mid = sample.len() / 2;
    let (_, median, _) = sample.select_nth_unstable_by(mid, f32::total_cmp);
    let median = *median;
    (median < PLAUSIBLE_MEDIAN_M.0 || median > PLAUSIBLE_MEDIAN_M.1).then(|| {
        format!(
            "median sensor depth {median:.2} m, outside the {}-{} m RGB-D cameras measure: is \
             the depth scale right ({scale})?",
            PLAUSIBLE_MEDIAN_M.0, PLAUSIBLE_MEDIAN_M.1
        )
    })
}

/// Validates and runs one request (a batch of one), refusing it over `max_memory`.
#[allow(clippy::too_many_arguments)]
pub fn handle(
    h: &RequestHeader,
    payload: &[u8],
    limits: &Limits,
    backend: &mut dyn Backend,
    scratch: &mut Scratch,
    queue_wait: Duration,
    max_memory: Option<u64>,
    status_json: impl FnOnce() -> Vec<u8>,
) -> Outcome {
    match prepare(h, payload, limits, scratch, 0, queue_wait, status_json) {
        Prepared::Done(outcome) => outcome,
        Prepared::Frame(job) => match job.memory_refusal(&*backend, max_memory) {
            Some(refusal) => refusal,
            None => run_batch(std::slice::from_ref(&job), backend, scratch)
                .pop()
                .unwrap_or_else(|| {
                    error_outcome(
                        h,
                        &ProtocolError::new(Status::BackendError, "backend returned no answer"),
                    )
                }),
        },
    }
}

#[cfg(test)]
mod depth_scale_tests {
    use super::*;

    fn units(v: &[u16], scale: f32) -> DepthView<'_> {
        DepthView::U16 {
            units: v.into(),
            scale_m_per_unit: scale,
        }
    }

    #[test]
    fn plausible_depth_has_no_warning_implausible_names_the_scale() {
        let mm = vec![800u16; 100];
        let d = |scale: f32| -> Vec<f32> { mm.iter().map(|&u| u as f32 * scale).collect() };
        assert_eq!(
            depth_scale_warning(&d(0.001), &units(&mm, 0.001), None),
            None
        );
        let w = depth_scale_warning(&d(0.01), &units(&mm, 0.01), None).unwrap();
        assert!(
            w.contains("median sensor depth 8.00 m") && w.contains("0.01"),
            "{w}"
        );
        let w = depth_scale_warning(&d(0.0001), &units(&mm, 0.0001), None).unwrap();
        assert!(w.contains("0.08 m"), "{w}");
        let range = DepthRange::new(0.3, 1.5).ok();
        let none = vec![f32::NAN; 100];
        let w = depth_scale_warning(&none, &units(&mm, 0.01), range).unwrap();
        assert!(
            w.starts_with("0.0 % of depth pixels are valid inside [0.3, 1.5] m"),
            "{w}"
        );
        // A frame that is mostly holes but has a few valid pixels (3 %) is not warned about.
        let few: Vec<f32> = (0..700)
            .map(|i| if i % 33 == 0 { 0.8 } else { f32::NAN })
            .collect();
        assert_eq!(depth_scale_warning(&few, &units(&mm, 0.001), None), None);
    }
}
