//! Frames as a caller holds them, and answers as the caller keeps them.

use std::mem::MaybeUninit;
use std::time::Duration;

use didsee_proto::{
    ColorEncoding, DepthEncoding, DepthRange, DepthRangePreset, RequestFlags, RequestHeader,
    RequestLayout, ResponseView, StageTimingsUs,
};

use crate::ClientError;

/// Raw depth as the sensor delivers it.
#[derive(Debug, Clone, Copy)]
pub enum DepthInput<'a> {
    /// u16 units x `scale_m_per_unit` metres, 0 = missing (RealSense z16, ROS 16UC1).
    U16 {
        units: &'a [u16],
        scale_m_per_unit: f32,
    },
    /// f32 metres, NaN/0 = missing (ROS 32FC1).
    F32Metres(&'a [f32]),
}

/// One RGB-D frame to complete: colour and depth of the same size, depth aligned to colour.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    pub width: u32,
    pub height: u32,
    /// H*W*3 interleaved bytes in `color_encoding` order.
    pub color: &'a [u8],
    pub color_encoding: ColorEncoding,
    pub depth: DepthInput<'a>,
    /// fx, fy, cx, cy in pixels.
    pub intrinsics: Option<[f32; 4]>,
    pub range_preset: DepthRangePreset,
    /// Used when `range_preset` is `Explicit`.
    pub range: Option<DepthRange>,
    pub want_semantic: bool,
    pub want_points: bool,
    /// The network's own depth everywhere instead of the default sensor-trusting fusion.
    pub model_only: bool,
    /// Ask for the per-pixel source map (0 sensor, 1 model, 2 classical fill).
    pub want_source: bool,
    pub frame_seq: u64,
    pub capture_time_ns: u64,
}

impl<'a> Frame<'a> {
    /// A frame with u16 depth in `scale_m_per_unit` metres per unit (0.001 for millimetres).
    pub fn realsense(
        width: u32,
        height: u32,
        rgb: &'a [u8],
        depth_units: &'a [u16],
        scale_m_per_unit: f32,
    ) -> Self {
        Self::new(
            width,
            height,
            rgb,
            DepthInput::U16 {
                units: depth_units,
                scale_m_per_unit,
            },
        )
    }

    /// A frame with f32 depth in metres.
    pub fn metres(width: u32, height: u32, rgb: &'a [u8], depth_m: &'a [f32]) -> Self {
        Self::new(width, height, rgb, DepthInput::F32Metres(depth_m))
    }

    pub fn new(width: u32, height: u32, color: &'a [u8], depth: DepthInput<'a>) -> Self {
        Self {
            width,
            height,
            color,
            color_encoding: ColorEncoding::Rgb8,
            depth,
            intrinsics: None,
            range_preset: DepthRangePreset::Auto,
            range: None,
            want_semantic: false,
            want_points: false,
            model_only: false,
            want_source: false,
            frame_seq: 0,
            capture_time_ns: 0,
        }
    }

    pub fn bgr(mut self) -> Self {
        self.color_encoding = ColorEncoding::Bgr8;
        self
    }
    pub fn with_intrinsics(mut self, fx: f32, fy: f32, cx: f32, cy: f32) -> Self {
        self.intrinsics = Some([fx, fy, cx, cy]);
        self
    }
    pub fn with_preset(mut self, preset: DepthRangePreset) -> Self {
        self.range_preset = preset;
        self
    }
    pub fn with_range_m(mut self, range: DepthRange) -> Self {
        self.range_preset = DepthRangePreset::Explicit;
        self.range = Some(range);
        self
    }
    pub fn with_semantic(mut self) -> Self {
        self.want_semantic = true;
        self
    }
    /// The network's own depth at every pixel (the paper's output), not fused with the sensor.
    pub fn with_model_only(mut self) -> Self {
        self.model_only = true;
        self
    }
    /// Also return where each pixel's depth came from.
    pub fn with_source_map(mut self) -> Self {
        self.want_source = true;
        self
    }
    pub fn with_points(mut self) -> Self {
        self.want_points = true;
        self
    }

    pub fn depth_encoding(&self) -> DepthEncoding {
        match self.depth {
            DepthInput::U16 { .. } => DepthEncoding::U16Scaled,
            DepthInput::F32Metres(_) => DepthEncoding::F32Metres,
        }
    }

    pub fn layout(&self) -> RequestLayout {
        RequestLayout::new(
            self.width as usize,
            self.height as usize,
            self.depth_encoding(),
        )
    }

    /// The header that describes this frame (request id and reply listener left at 0).
    pub fn header(&self) -> RequestHeader {
        let mut h = RequestHeader {
            width: self.width,
            height: self.height,
            color_encoding: self.color_encoding as u32,
            depth_encoding: self.depth_encoding() as u32,
            range_preset: self.range_preset as u32,
            frame_seq: self.frame_seq,
            capture_time_ns: self.capture_time_ns,
            ..Default::default()
        };
        if let DepthInput::U16 {
            scale_m_per_unit, ..
        } = self.depth
        {
            h.depth_scale_m_per_unit = scale_m_per_unit;
        }
        if let Some(r) = self.range {
            h.range_min_m = r.min_m;
            h.range_max_m = r.max_m;
        }
        if let Some([fx, fy, cx, cy]) = self.intrinsics {
            h.set_intrinsics(fx, fy, cx, cy);
        }
        if self.want_semantic {
            h.flags |= RequestFlags::WANT_SEMANTIC;
        }
        if self.want_points {
            h.flags |= RequestFlags::WANT_POINTS;
        }
        if self.model_only {
            h.flags |= RequestFlags::MODEL_ONLY;
        }
        if self.want_source {
            h.flags |= RequestFlags::WANT_SOURCE;
        }
        h
    }

    /// Checks the slices against width and height (the daemon checks the header itself).
    pub fn check(&self) -> Result<(), ClientError> {
        let pixels = self.width as usize * self.height as usize;
        if self.color.len() != pixels * 3 {
            return Err(ClientError::InvalidFrame(format!(
                "color: {} bytes, but {}x{}x3 = {}",
                self.color.len(),
                self.width,
                self.height,
                pixels * 3
            )));
        }
        let depth_len = match self.depth {
            DepthInput::U16 { units, .. } => units.len(),
            DepthInput::F32Metres(m) => m.len(),
        };
        if depth_len != pixels {
            return Err(ClientError::InvalidFrame(format!(
                "depth: {depth_len} pixels, but {}x{} = {pixels}",
                self.width, self.height
            )));
        }
        Ok(())
    }

    /// Writes the payload of `layout()` into `out` (which must be `layout().total_len` long),
    /// initialising every byte, padding included.
    pub fn write_payload(&self, out: &mut [MaybeUninit<u8>]) {
        let l = self.layout();
        debug_assert_eq!(out.len(), l.total_len);
        let depth_bytes: &[u8] = match self.depth {
            DepthInput::U16 { units, .. } => bytemuck::cast_slice(units),
            DepthInput::F32Metres(m) => bytemuck::cast_slice(m),
        };
        write_bytes(
            &mut out[l.color_offset..l.color_offset + l.color_len],
            self.color,
        );
        for b in &mut out[l.color_len..l.depth_offset] {
            b.write(0);
        }
        write_bytes(
            &mut out[l.depth_offset..l.depth_offset + l.depth_len],
            depth_bytes,
        );
    }
}

fn write_bytes(dst: &mut [MaybeUninit<u8>], src: &[u8]) {
    // SAFETY: MaybeUninit<u8> has the layout of u8 and any u8 is a valid value for it; the
    // lengths are equal (asserted), so this is a plain byte copy into uninitialised memory.
    assert_eq!(dst.len(), src.len());
    unsafe {
        core::ptr::copy_nonoverlapping(src.as_ptr(), dst.as_mut_ptr().cast::<u8>(), src.len());
    }
}

/// An answer copied out of shared memory, to keep.
#[derive(Debug, Clone)]
pub struct Completed {
    pub request_id: u64,
    pub width: u32,
    pub height: u32,
    /// Completed depth in metres, row-major.
    pub depth_m: Vec<f32>,
    pub class_map: Option<Vec<u8>>,
    /// Organised cloud, H*W*3 metres (x right, y down, z forward), NaN where depth is NaN.
    pub points_m: Option<Vec<f32>>,
    /// Per pixel: 0 the sensor's depth, 1 the model's, 2 a classical fill.
    pub source_map: Option<Vec<u8>>,
    /// The range the backend normalised into.
    pub range: Option<DepthRange>,
    pub timings: StageTimingsUs,
    /// Send to answer, as the client saw it.
    pub round_trip: Duration,
    pub frame_seq: u64,
    pub capture_time_ns: u64,
    /// The daemon's warning about the input (a depth scale that looks wrong), if any.
    pub warning: Option<String>,
}

impl Completed {
    pub(crate) fn from_view(
        h: &didsee_proto::ResponseHeader,
        v: &ResponseView<'_>,
        round_trip: Duration,
    ) -> Self {
        Self {
            request_id: h.request_id,
            width: h.width,
            height: h.height,
            depth_m: v.depth_m.to_vec(),
            class_map: v.class_map.map(<[u8]>::to_vec),
            points_m: v.points_m.as_ref().map(|p| p.to_vec()),
            source_map: v.source_map.map(<[u8]>::to_vec),
            range: DepthRange::new(h.range_min_m, h.range_max_m).ok(),
            timings: h.timings,
            round_trip,
            frame_seq: h.frame_seq,
            capture_time_ns: h.capture_time_ns,
            warning: h.warning(),
        }
    }
}
