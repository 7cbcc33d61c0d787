//! The fixed-size headers that travel beside each payload.
//!
//! Field order is the wire layout (iceoryx2 checks type names and sizes, not field order across
//! languages), so fields are only ever appended, and `PROTOCOL_VERSION` grows when they are.

use iceoryx2::prelude::ZeroCopySend;

/// "DSEE" little-endian: lets the daemon reject a request from a foreign header type early.
pub const MAGIC: u32 = 0x4545_5344;
/// Incremented on every change of a header or payload layout.
pub const PROTOCOL_VERSION: u16 = 1;
/// Bytes reserved for the NUL-padded UTF-8 error message in a response.
pub const ERROR_MESSAGE_LEN: usize = 160;

/// What a request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum RequestKind {
    /// Complete one RGB-D frame.
    Complete = 0,
    /// Report the daemon's state; the response payload is UTF-8 JSON.
    Status = 1,
}

impl RequestKind {
    pub fn from_wire(v: u16) -> Option<Self> {
        match v {
            0 => Some(Self::Complete),
            1 => Some(Self::Status),
            _ => None,
        }
    }
}

/// Pixel order of the colour image (8 bits per channel, interleaved, row-major).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ColorEncoding {
    Rgb8 = 1,
    Bgr8 = 2,
}

impl ColorEncoding {
    pub const ALLOWED: &'static str = "1 (rgb8), 2 (bgr8)";
    pub fn from_wire(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::Rgb8),
            2 => Some(Self::Bgr8),
            _ => None,
        }
    }
}

/// How the raw depth image is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum DepthEncoding {
    /// u16 per pixel, metres = value x `depth_scale_m_per_unit`; 0 = missing (RealSense z16,
    /// ROS 16UC1 with scale 0.001).
    U16Scaled = 1,
    /// f32 metres per pixel; 0, NaN, +-inf and negatives = missing (ROS 32FC1).
    F32Metres = 2,
}

impl DepthEncoding {
    pub const ALLOWED: &'static str = "1 (u16 x depth_scale), 2 (f32 metres)";
    pub fn from_wire(v: u32) -> Option<Self> {
        match v {
            1 => Some(Self::U16Scaled),
            2 => Some(Self::F32Metres),
            _ => None,
        }
    }
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            Self::U16Scaled => 2,
            Self::F32Metres => 4,
        }
    }
}

/// Bits of `RequestHeader::flags`.
pub struct RequestFlags;

impl RequestFlags {
    /// Return the per-pixel class map (u8) as well as depth.
    pub const WANT_SEMANTIC: u32 = 1 << 0;
    /// Return an organised point cloud (needs intrinsics).
    pub const WANT_POINTS: u32 = 1 << 1;
    /// `fx, fy, cx, cy` are set.
    pub const HAS_INTRINSICS: u32 = 1 << 2;
    /// Return the network's own depth at every pixel (the paper's output) instead of the
    /// default fusion, which keeps the sensor's depth where it can be trusted.
    pub const MODEL_ONLY: u32 = 1 << 3;
    /// Return the per-pixel source map (u8: 0 sensor, 1 model, 2 classical fill).
    pub const WANT_SOURCE: u32 = 1 << 4;
    pub const ALL: u32 = Self::WANT_SEMANTIC
        | Self::WANT_POINTS
        | Self::HAS_INTRINSICS
        | Self::MODEL_ONLY
        | Self::WANT_SOURCE;
}

/// Bits of `ResponseHeader::sections`: which optional parts follow the depth map.
pub struct ResponseSections;

impl ResponseSections {
    pub const DEPTH: u32 = 1 << 0;
    pub const CLASS_MAP: u32 = 1 << 1;
    pub const POINTS: u32 = 1 << 2;
    /// The payload is UTF-8 JSON (status responses).
    pub const JSON: u32 = 1 << 3;
    pub const SOURCE_MAP: u32 = 1 << 4;
}

/// Outcome of a request. Everything but `Ok` carries a message naming the field at fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Status {
    Ok = 0,
    /// Magic or protocol version does not match this daemon.
    VersionMismatch = 1,
    /// Unknown request kind.
    UnknownKind = 2,
    /// width/height zero, above the limit, or not matching the payload.
    InvalidDimensions = 3,
    /// colour or depth encoding not one of the allowed values.
    InvalidEncoding = 4,
    /// Payload length differs from the one the header implies.
    PayloadSizeMismatch = 5,
    /// Intrinsics not finite and positive, or points asked for without intrinsics.
    InvalidIntrinsics = 6,
    /// Depth range preset unknown or explicit range not 0 <= min < max, finite.
    InvalidDepthRange = 7,
    /// Depth scale not finite and positive for u16 depth.
    InvalidDepthScale = 8,
    /// Unknown bits in flags.
    InvalidFlags = 9,
    /// The backend failed on a valid request.
    BackendError = 10,
    /// The daemon's queue for this client is full.
    Busy = 11,
    /// The frame would need more memory than the daemon's budget (`didsee serve
    /// --max-memory`); the message gives the estimate and the budget.
    OverMemoryBudget = 12,
}

impl Status {
    pub fn from_wire(v: u32) -> Option<Self> {
        use Status::*;
        Some(match v {
            0 => Ok,
            1 => VersionMismatch,
            2 => UnknownKind,
            3 => InvalidDimensions,
            4 => InvalidEncoding,
            5 => PayloadSizeMismatch,
            6 => InvalidIntrinsics,
            7 => InvalidDepthRange,
            8 => InvalidDepthScale,
            9 => InvalidFlags,
            10 => BackendError,
            11 => Busy,
            12 => OverMemoryBudget,
            _ => return None,
        })
    }
}

/// Header of a request (and of a frame published in streaming mode).
///
/// 104 bytes, alignment 8. Every field is little-endian on the supported platforms.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("didsee::RequestHeader")]
pub struct RequestHeader {
    /// Must be `MAGIC`.
    pub magic: u32,
    /// Must be `PROTOCOL_VERSION`.
    pub protocol_version: u16,
    /// A `RequestKind`.
    pub kind: u16,
    /// Chosen by the client, echoed in the response.
    pub request_id: u64,
    /// Low and high 64 bits of the iceoryx2 `UniqueListenerId` on which the client waits for its
    /// answer (0, 0 = do not notify: the client polls).
    pub reply_listener_lo: u64,
    pub reply_listener_hi: u64,
    /// Image size in pixels; colour and depth have the same size (depth aligned to colour).
    pub width: u32,
    pub height: u32,
    /// A `ColorEncoding`.
    pub color_encoding: u32,
    /// A `DepthEncoding`.
    pub depth_encoding: u32,
    /// Metres per depth unit for `U16Scaled` (0.001 for mm); ignored for `F32Metres`.
    pub depth_scale_m_per_unit: f32,
    /// A `DepthRangePreset`; `Explicit` uses `range_min_m`/`range_max_m`.
    pub range_preset: u32,
    pub range_min_m: f32,
    pub range_max_m: f32,
    /// Pinhole intrinsics of the (colour-aligned) depth image, in pixels.
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// `RequestFlags` bits.
    pub flags: u32,
    /// Reserved, must be 0 (keeps the u64s below 8-aligned).
    pub reserved: u32,
    /// Frame counter of the camera (streaming); echoed.
    pub frame_seq: u64,
    /// Capture time in nanoseconds in the camera's clock; echoed.
    pub capture_time_ns: u64,
}

impl Default for RequestHeader {
    fn default() -> Self {
        Self {
            magic: MAGIC,
            protocol_version: PROTOCOL_VERSION,
            kind: RequestKind::Complete as u16,
            request_id: 0,
            reply_listener_lo: 0,
            reply_listener_hi: 0,
            width: 0,
            height: 0,
            color_encoding: ColorEncoding::Rgb8 as u32,
            depth_encoding: DepthEncoding::U16Scaled as u32,
            depth_scale_m_per_unit: 0.001,
            range_preset: crate::DepthRangePreset::Auto as u32,
            range_min_m: 0.0,
            range_max_m: 0.0,
            fx: 0.0,
            fy: 0.0,
            cx: 0.0,
            cy: 0.0,
            flags: 0,
            reserved: 0,
            frame_seq: 0,
            capture_time_ns: 0,
        }
    }
}

impl RequestHeader {
    pub fn reply_listener(&self) -> u128 {
        (self.reply_listener_hi as u128) << 64 | self.reply_listener_lo as u128
    }
    pub fn set_reply_listener(&mut self, id: u128) {
        self.reply_listener_lo = id as u64;
        self.reply_listener_hi = (id >> 64) as u64;
    }
    pub fn set_intrinsics(&mut self, fx: f32, fy: f32, cx: f32, cy: f32) {
        self.fx = fx;
        self.fy = fy;
        self.cx = cx;
        self.cy = cy;
        self.flags |= RequestFlags::HAS_INTRINSICS;
    }
}

/// The daemon's time per stage of one request, in microseconds.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[repr(C)]
#[type_name("didsee::StageTimingsUs")]
pub struct StageTimingsUs {
    /// From the daemon taking the request off iceoryx2 to the start of its processing.
    pub queue_wait_us: u32,
    pub preprocess_us: u32,
    pub model_us: u32,
    pub postprocess_us: u32,
}

/// Header of a response (and of a completed frame in streaming mode).
///
/// 240 bytes, alignment 8.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
#[type_name("didsee::ResponseHeader")]
pub struct ResponseHeader {
    pub magic: u32,
    pub protocol_version: u16,
    /// The request's kind, echoed.
    pub kind: u16,
    /// The request's id, echoed.
    pub request_id: u64,
    /// A `Status`.
    pub status: u32,
    /// `ResponseSections` bits present in the payload.
    pub sections: u32,
    pub width: u32,
    pub height: u32,
    /// Depth range in metres the backend used (after resolving the preset).
    pub range_min_m: f32,
    pub range_max_m: f32,
    /// Number of classes in the class map (0 when absent).
    pub num_classes: u32,
    /// `ResponseWarnings` bits; the text of the first is in `error_message` (status Ok).
    pub warnings: u32,
    pub timings: StageTimingsUs,
    /// Echoed from the request.
    pub frame_seq: u64,
    pub capture_time_ns: u64,
    /// NUL-padded UTF-8: the error for a non-Ok status; for `Ok`, the warning when
    /// `warnings` is non-zero, else empty.
    pub error_message: [u8; ERROR_MESSAGE_LEN],
}

impl Default for ResponseHeader {
    fn default() -> Self {
        Self {
            magic: MAGIC,
            protocol_version: PROTOCOL_VERSION,
            kind: 0,
            request_id: 0,
            status: Status::Ok as u32,
            sections: 0,
            width: 0,
            height: 0,
            range_min_m: 0.0,
            range_max_m: 0.0,
            num_classes: 0,
            warnings: 0,
            timings: StageTimingsUs::default(),
            frame_seq: 0,
            capture_time_ns: 0,
            error_message: [0; ERROR_MESSAGE_LEN],
        }
    }
}

impl ResponseHeader {
    /// The error message as text (lossy on invalid UTF-8, which a well-behaved daemon never sends).
    pub fn error_message(&self) -> String {
        let end = self
            .error_message
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(ERROR_MESSAGE_LEN);
        String::from_utf8_lossy(&self.error_message[..end]).into_owned()
    }
    pub fn set_error_message(&mut self, msg: &str) {
        self.error_message = fixed_str(msg);
    }
    pub fn status(&self) -> Option<Status> {
        Status::from_wire(self.status)
    }
    /// The warning of a completed answer, if it carries one.
    pub fn warning(&self) -> Option<String> {
        (self.status == Status::Ok as u32 && self.warnings != 0).then(|| self.error_message())
    }
}

/// Bits of `ResponseHeader::warnings`: the answer is valid, but the input looks wrong.
pub struct ResponseWarnings;

impl ResponseWarnings {
    /// Little valid sensor depth, or depth far outside what RGB-D cameras measure: the depth
    /// scale is probably wrong.
    pub const DEPTH_SCALE: u32 = 0x1;
}

/// `msg` truncated at a char boundary to fit `ERROR_MESSAGE_LEN - 1` bytes, NUL-padded.
pub fn fixed_str(msg: &str) -> [u8; ERROR_MESSAGE_LEN] {
    let mut out = [0u8; ERROR_MESSAGE_LEN];
    let mut end = msg.len().min(ERROR_MESSAGE_LEN - 1);
    while !msg.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&msg.as_bytes()[..end]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn request_header_layout_matches_protocol_md() {
        assert_eq!(size_of::<RequestHeader>(), 104);
        assert_eq!(align_of::<RequestHeader>(), 8);
        assert_eq!(offset_of!(RequestHeader, request_id), 8);
        assert_eq!(offset_of!(RequestHeader, reply_listener_lo), 16);
        assert_eq!(offset_of!(RequestHeader, width), 32);
        assert_eq!(offset_of!(RequestHeader, depth_scale_m_per_unit), 48);
        assert_eq!(offset_of!(RequestHeader, fx), 64);
        assert_eq!(offset_of!(RequestHeader, flags), 80);
        assert_eq!(offset_of!(RequestHeader, frame_seq), 88);
        assert_eq!(offset_of!(RequestHeader, capture_time_ns), 96);
    }

    #[test]
    fn response_header_layout_matches_protocol_md() {
        assert_eq!(size_of::<ResponseHeader>(), 240);
        assert_eq!(align_of::<ResponseHeader>(), 8);
        assert_eq!(offset_of!(ResponseHeader, status), 16);
        assert_eq!(offset_of!(ResponseHeader, range_min_m), 32);
        assert_eq!(offset_of!(ResponseHeader, timings), 48);
        assert_eq!(offset_of!(ResponseHeader, frame_seq), 64);
        assert_eq!(offset_of!(ResponseHeader, error_message), 80);
    }

    #[test]
    fn error_message_round_trips_and_truncates_on_char_boundary() {
        let mut h = ResponseHeader::default();
        h.set_error_message("width: 0 is not in 1..=4096");
        assert_eq!(h.error_message(), "width: 0 is not in 1..=4096");
        let long = "é".repeat(200);
        h.set_error_message(&long);
        let back = h.error_message();
        assert!(back.len() < ERROR_MESSAGE_LEN);
        assert!(back.chars().all(|c| c == 'é'));
    }

    #[test]
    fn reply_listener_splits_u128() {
        let mut h = RequestHeader::default();
        let id = 0x0123_4567_89ab_cdef_fedc_ba98_7654_3210u128;
        h.set_reply_listener(id);
        assert_eq!(h.reply_listener(), id);
        assert_eq!(h.reply_listener_lo, 0xfedc_ba98_7654_3210);
    }

    #[test]
    fn wire_enums_round_trip() {
        for v in 0..13 {
            assert_eq!(Status::from_wire(v).map(|s| s as u32), Some(v));
        }
        assert_eq!(Status::from_wire(13), None);
        assert_eq!(ColorEncoding::from_wire(0), None);
        assert_eq!(DepthEncoding::from_wire(3), None);
    }
}
