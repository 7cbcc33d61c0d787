//! Who completes a bag's frames: a running daemon (what a robot would get) or a backend in
//! this process.

use std::time::{Duration, Instant};

use didsee_backends::{Backend, BackendInput, BackendOutput};
use didsee_client::{Client, ClientError, Frame};
use didsee_proto::{ColorEncoding, DepthRange, DepthRangePreset};

use super::image::{ColourFrame, DepthFrame, DepthUnits};

/// The request settings every frame of a bag is sent with.
#[derive(Debug, Clone, Copy)]
pub struct RequestSettings {
    /// `Auto`: the backend chooses from each frame's own depth.
    pub preset: DepthRangePreset,
    /// With `preset` `Explicit`.
    pub range: Option<DepthRange>,
    pub semantic: bool,
    /// The network's own depth instead of the sensor-trusting fusion.
    pub model_only: bool,
}

impl Default for RequestSettings {
    fn default() -> Self {
        Self {
            preset: DepthRangePreset::Auto,
            range: None,
            semantic: false,
            model_only: false,
        }
    }
}

/// One completed frame.
#[derive(Debug, Clone)]
pub struct Completion {
    pub depth_m: Vec<f32>,
    pub class_map: Option<Vec<u8>>,
    /// Send to answer for a daemon; the backend call in process.
    pub latency: Duration,
}

/// Why a frame was not completed.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameFailure {
    /// This frame only (the daemon refused its content): the bag goes on.
    Skipped(String),
    /// The completer is gone (daemon down, transport broken): the bag stops.
    Fatal(String),
}

pub enum Completer {
    /// Boxed: a client holds its iceoryx2 ports inline.
    Daemon(Box<Client>),
    InProcess {
        backend: Box<dyn Backend>,
        out: BackendOutput,
    },
}

impl Completer {
    pub fn daemon(client: Client) -> Self {
        Self::Daemon(Box::new(client))
    }

    pub fn in_process(backend: Box<dyn Backend>) -> Self {
        Self::InProcess {
            backend,
            out: BackendOutput::default(),
        }
    }

    /// What completes the frames, for the summary.
    pub fn describe(&self) -> String {
        match self {
            Self::Daemon(c) => format!("the daemon on '{}'", c.service()),
            Self::InProcess { backend, .. } => format!("backend {} in process", backend.name()),
        }
    }

    pub fn complete(
        &mut self,
        colour: &ColourFrame,
        depth: &DepthFrame,
        s: &RequestSettings,
    ) -> Result<Completion, FrameFailure> {
        match self {
            Self::Daemon(client) => through_daemon(client, colour, depth, s),
            Self::InProcess { backend, out } => in_process(backend.as_mut(), out, colour, depth, s),
        }
    }
}

fn through_daemon(
    client: &mut Client,
    colour: &ColourFrame,
    depth: &DepthFrame,
    s: &RequestSettings,
) -> Result<Completion, FrameFailure> {
    let (w, h) = (colour.width, colour.height);
    let mut frame = match &depth.units {
        DepthUnits::Millimetres(mm) => Frame::realsense(w, h, &colour.bytes, mm, 1e-3),
        DepthUnits::Metres(m) => Frame::metres(w, h, &colour.bytes, m),
    };
    if colour.bgr {
        frame = frame.bgr();
    }
    frame = match (s.preset, s.range) {
        (DepthRangePreset::Explicit, Some(r)) => frame.with_range_m(r),
        (p, _) => frame.with_preset(p),
    };
    if s.semantic {
        frame = frame.with_semantic();
    }
    if s.model_only {
        frame = frame.with_model_only();
    }
    match client.complete(&frame) {
        Ok(done) => Ok(Completion {
            depth_m: done.depth_m,
            class_map: done.class_map,
            latency: done.round_trip,
        }),
        Err(e @ (ClientError::Rejected { .. } | ClientError::InvalidFrame(_))) => {
            Err(FrameFailure::Skipped(e.to_string()))
        }
        Err(e) => Err(FrameFailure::Fatal(e.to_string())),
    }
}

fn in_process(
    backend: &mut dyn Backend,
    out: &mut BackendOutput,
    colour: &ColourFrame,
    depth: &DepthFrame,
    s: &RequestSettings,
) -> Result<Completion, FrameFailure> {
    let range = match s.preset {
        DepthRangePreset::Explicit => s.range,
        p => p.range(),
    };
    // As the daemon does: depth outside an explicit or preset window is no depth.
    let depth_m = depth.metres(range);
    let input = BackendInput {
        width: colour.width as usize,
        height: colour.height as usize,
        color: &colour.bytes,
        color_encoding: if colour.bgr {
            ColorEncoding::Bgr8
        } else {
            ColorEncoding::Rgb8
        },
        depth_m: &depth_m,
        range,
        want_semantic: s.semantic,
        model_only: s.model_only,
    };
    out.clear();
    let t0 = Instant::now();
    backend
        .complete(&input, out)
        .map_err(|e| FrameFailure::Skipped(format!("{}: {e}", backend.name())))?;
    Ok(Completion {
        depth_m: std::mem::take(&mut out.depth_m),
        class_map: (s.semantic && !out.class_map.is_empty())
            .then(|| std::mem::take(&mut out.class_map)),
        latency: t0.elapsed(),
    })
}
