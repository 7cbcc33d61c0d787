//! Checks a request header against its payload before anything reads the payload.

use crate::header::{
    ColorEncoding, DepthEncoding, RequestFlags, RequestHeader, RequestKind, Status, MAGIC,
    PROTOCOL_VERSION,
};
use crate::intrinsics::Intrinsics;
use crate::layout::RequestLayout;
use crate::range::{DepthRange, DepthRangePreset};

/// Size limits a daemon enforces.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    pub max_width: u32,
    pub max_height: u32,
    /// The largest frame, as width x height: a frame may have any shape within
    /// `max_width` x `max_height` but at most this many pixels (a 1920x1080 limit also
    /// takes 1080x1920). The daemon sizes its shared memory for it once and never grows it.
    pub max_frame: (u32, u32),
}

impl Limits {
    /// The protocol's bounds, 4096 per side, with `max_frame` as the largest frame.
    pub fn with_max_frame(width: u32, height: u32) -> Self {
        Self {
            max_frame: (width, height),
            ..Self::default()
        }
    }

    pub fn max_pixels(&self) -> u64 {
        u64::from(self.max_frame.0) * u64::from(self.max_frame.1)
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_width: 4096,
            max_height: 4096,
            max_frame: (4096, 4096),
        }
    }
}

/// A rejected request: the status to answer with and a message naming the field.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}")]
pub struct ProtocolError {
    pub status: Status,
    pub message: String,
}

impl ProtocolError {
    pub fn new(status: Status, message: impl Into<String>) -> Self {
        Self {
            status,
            message: message.into(),
        }
    }
}

/// A request whose header is consistent with its payload.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidRequest {
    pub kind: RequestKind,
    pub request_id: u64,
    pub color_encoding: ColorEncoding,
    pub depth_encoding: DepthEncoding,
    /// Metres per unit for u16 depth; 1.0 for f32.
    pub depth_scale_m_per_unit: f32,
    /// `None` = the backend's default range.
    pub range: Option<DepthRange>,
    pub intrinsics: Option<Intrinsics>,
    pub want_semantic: bool,
    pub want_points: bool,
    pub model_only: bool,
    pub want_source: bool,
    pub layout: RequestLayout,
}

fn fail(status: Status, message: String) -> Result<ValidRequest, ProtocolError> {
    Err(ProtocolError { status, message })
}

/// Validates `h` for a payload of `payload_len` bytes.
pub fn validate_request(
    h: &RequestHeader,
    payload_len: usize,
    limits: &Limits,
) -> Result<ValidRequest, ProtocolError> {
    if h.magic != MAGIC || h.protocol_version != PROTOCOL_VERSION {
        return fail(
            Status::VersionMismatch,
            format!(
                "magic/protocol_version: got {:#x}/{}, this daemon speaks {:#x}/{}",
                h.magic, h.protocol_version, MAGIC, PROTOCOL_VERSION
            ),
        );
    }
    let Some(kind) = RequestKind::from_wire(h.kind) else {
        return fail(
            Status::UnknownKind,
            format!("kind: {} is not one of 0 (complete), 1 (status)", h.kind),
        );
    };
    if h.flags & !RequestFlags::ALL != 0 {
        return fail(
            Status::InvalidFlags,
            format!(
                "flags: unknown bits {:#x}; allowed 0x1 semantic, 0x2 points, 0x4 intrinsics, 0x8 model only, 0x10 source map",
                h.flags & !RequestFlags::ALL
            ),
        );
    }
    if h.reserved != 0 {
        // Rejected now so that a later protocol may give the field a meaning.
        return fail(
            Status::InvalidFlags,
            format!("reserved: {:#x}, must be 0", h.reserved),
        );
    }
    if kind == RequestKind::Status {
        // A status request carries no frame; only its payload length is checked.
        if payload_len != 0 {
            return fail(
                Status::PayloadSizeMismatch,
                format!("payload: status requests carry 0 bytes, got {payload_len}"),
            );
        }
        return Ok(ValidRequest {
            kind,
            request_id: h.request_id,
            color_encoding: ColorEncoding::Rgb8,
            depth_encoding: DepthEncoding::F32Metres,
            depth_scale_m_per_unit: 1.0,
            range: None,
            intrinsics: None,
            want_semantic: false,
            want_points: false,
            model_only: false,
            want_source: false,
            layout: RequestLayout::new(0, 0, DepthEncoding::F32Metres),
        });
    }
    if h.width == 0 || h.width > limits.max_width {
        return fail(
            Status::InvalidDimensions,
            format!("width: {} is not in 1..={}", h.width, limits.max_width),
        );
    }
    if h.height == 0 || h.height > limits.max_height {
        return fail(
            Status::InvalidDimensions,
            format!("height: {} is not in 1..={}", h.height, limits.max_height),
        );
    }
    let pixels = u64::from(h.width) * u64::from(h.height);
    if pixels > limits.max_pixels() {
        let (mw, mh) = limits.max_frame;
        return fail(
            Status::InvalidDimensions,
            format!(
                "width x height: {}x{} = {pixels} pixels, more than this daemon's largest frame \
                 {mw}x{mh} = {} pixels (didsee serve --max-frame)",
                h.width,
                h.height,
                limits.max_pixels()
            ),
        );
    }
    let Some(color_encoding) = ColorEncoding::from_wire(h.color_encoding) else {
        return fail(
            Status::InvalidEncoding,
            format!(
                "color_encoding: {} is not one of {}",
                h.color_encoding,
                ColorEncoding::ALLOWED
            ),
        );
    };
    let Some(depth_encoding) = DepthEncoding::from_wire(h.depth_encoding) else {
        return fail(
            Status::InvalidEncoding,
            format!(
                "depth_encoding: {} is not one of {}",
                h.depth_encoding,
                DepthEncoding::ALLOWED
            ),
        );
    };
    let depth_scale_m_per_unit = match depth_encoding {
        DepthEncoding::U16Scaled => {
            let s = h.depth_scale_m_per_unit;
            if !(s.is_finite() && s > 0.0 && s <= 1.0) {
                return fail(
                    Status::InvalidDepthScale,
                    format!(
                        "depth_scale_m_per_unit: {s} must be finite in (0, 1] metres per unit \
                         (0.001 for millimetres)"
                    ),
                );
            }
            s
        }
        DepthEncoding::F32Metres => 1.0,
    };
    let layout = RequestLayout::new(h.width as usize, h.height as usize, depth_encoding);
    if payload_len != layout.total_len {
        return fail(
            Status::PayloadSizeMismatch,
            format!(
                "payload: {payload_len} bytes, but {}x{} with depth_encoding {} needs {} \
                 (colour {} + pad + depth {} at offset {})",
                h.width,
                h.height,
                h.depth_encoding,
                layout.total_len,
                layout.color_len,
                layout.depth_len,
                layout.depth_offset
            ),
        );
    }
    let range = match DepthRangePreset::from_wire(h.range_preset) {
        None => {
            return fail(
                Status::InvalidDepthRange,
                format!(
                    "range_preset: {} is not one of {}",
                    h.range_preset,
                    DepthRangePreset::ALLOWED
                ),
            )
        }
        Some(DepthRangePreset::Auto) => None,
        Some(DepthRangePreset::Explicit) => match DepthRange::new(h.range_min_m, h.range_max_m) {
            Ok(r) => Some(r),
            Err(m) => return fail(Status::InvalidDepthRange, m),
        },
        Some(p) => p.range(),
    };
    let has_intrinsics = h.flags & RequestFlags::HAS_INTRINSICS != 0;
    let intrinsics = if has_intrinsics {
        for (name, v) in [("fx", h.fx), ("fy", h.fy), ("cx", h.cx), ("cy", h.cy)] {
            if !(v.is_finite() && v > 0.0) {
                return fail(
                    Status::InvalidIntrinsics,
                    format!("{name}: {v} must be a finite positive number of pixels"),
                );
            }
        }
        Some(Intrinsics {
            fx: h.fx,
            fy: h.fy,
            cx: h.cx,
            cy: h.cy,
        })
    } else {
        None
    };
    let want_points = h.flags & RequestFlags::WANT_POINTS != 0;
    if want_points && intrinsics.is_none() {
        return fail(
            Status::InvalidIntrinsics,
            "flags: want_points (0x2) needs intrinsics (flag 0x4 with fx, fy, cx, cy)".into(),
        );
    }
    Ok(ValidRequest {
        kind,
        request_id: h.request_id,
        color_encoding,
        depth_encoding,
        depth_scale_m_per_unit,
        range,
        intrinsics,
        want_semantic: h.flags & RequestFlags::WANT_SEMANTIC != 0,
        want_points,
        model_only: h.flags & RequestFlags::MODEL_ONLY != 0,
        want_source: h.flags & RequestFlags::WANT_SOURCE != 0,
        layout,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good(w: u32, h: u32) -> (RequestHeader, usize) {
        let hdr = RequestHeader {
            width: w,
            height: h,
            ..Default::default()
        };
        let len = RequestLayout::new(w as usize, h as usize, DepthEncoding::U16Scaled).total_len;
        (hdr, len)
    }

    fn status_of(h: &RequestHeader, len: usize) -> (Status, String) {
        let e = validate_request(h, len, &Limits::default()).unwrap_err();
        (e.status, e.message)
    }

    #[test]
    fn accepts_a_consistent_request() {
        let (mut h, len) = good(640, 480);
        h.set_intrinsics(600.0, 600.0, 320.0, 240.0);
        h.flags |= RequestFlags::WANT_POINTS;
        let v = validate_request(&h, len, &Limits::default()).unwrap();
        assert_eq!(v.layout.width, 640);
        assert!(v.want_points && !v.want_semantic);
        assert_eq!(v.range, None);
    }

    #[test]
    fn a_frame_above_the_largest_is_refused_naming_the_limit_in_any_shape() {
        let limits = Limits::with_max_frame(64, 48);
        let (h, len) = good(48, 64);
        assert!(
            validate_request(&h, len, &limits).is_ok(),
            "portrait of the same size"
        );
        let (h, len) = good(64, 49);
        let e = validate_request(&h, len, &limits).unwrap_err();
        assert_eq!(e.status, Status::InvalidDimensions);
        assert!(
            e.message.contains("64x49 = 3136 pixels") && e.message.contains("--max-frame"),
            "{}",
            e.message
        );
    }

    #[test]
    fn rejects_a_nonzero_reserved_field() {
        let (mut h, len) = good(64, 48);
        h.reserved = 1;
        let (s, m) = status_of(&h, len);
        assert_eq!(s, Status::InvalidFlags);
        assert!(
            m.starts_with("reserved: 0x1") && m.contains("must be 0"),
            "{m}"
        );
    }

    #[test]
    fn rejects_wrong_payload_size_naming_the_sizes() {
        let (h, len) = good(64, 48);
        let (s, m) = status_of(&h, len - 1);
        assert_eq!(s, Status::PayloadSizeMismatch);
        assert!(m.contains("payload") && m.contains(&len.to_string()), "{m}");
    }

    #[test]
    fn rejects_zero_and_huge_dimensions() {
        let (mut h, len) = good(64, 48);
        h.width = 0;
        let (s, m) = status_of(&h, len);
        assert_eq!(s, Status::InvalidDimensions);
        assert!(m.starts_with("width: 0"), "{m}");
        h.width = 64;
        h.height = 100_000;
        let (s, m) = status_of(&h, len);
        assert_eq!(s, Status::InvalidDimensions);
        assert!(m.contains("1..=4096"), "{m}");
    }

    #[test]
    fn rejects_unknown_encodings_listing_allowed_values() {
        let (mut h, len) = good(8, 8);
        h.color_encoding = 7;
        let (s, m) = status_of(&h, len);
        assert_eq!(s, Status::InvalidEncoding);
        assert!(m.contains("color_encoding") && m.contains("rgb8"), "{m}");
        h.color_encoding = 2;
        h.depth_encoding = 9;
        let (s, m) = status_of(&h, len);
        assert_eq!(s, Status::InvalidEncoding);
        assert!(m.contains("depth_encoding"), "{m}");
    }

    #[test]
    fn rejects_nan_or_negative_intrinsics() {
        let (mut h, len) = good(8, 8);
        h.set_intrinsics(f32::NAN, 1.0, 1.0, 1.0);
        let (s, m) = status_of(&h, len);
        assert_eq!(s, Status::InvalidIntrinsics);
        assert!(m.starts_with("fx: NaN"), "{m}");
        h.set_intrinsics(1.0, 1.0, -3.0, 1.0);
        assert!(status_of(&h, len).1.starts_with("cx"));
    }

    #[test]
    fn rejects_points_without_intrinsics() {
        let (mut h, len) = good(8, 8);
        h.flags = RequestFlags::WANT_POINTS;
        assert_eq!(status_of(&h, len).0, Status::InvalidIntrinsics);
    }

    #[test]
    fn rejects_bad_scale_range_flags_version_and_kind() {
        let (mut h, len) = good(8, 8);
        h.depth_scale_m_per_unit = 0.0;
        assert_eq!(status_of(&h, len).0, Status::InvalidDepthScale);
        let (mut h, _) = good(8, 8);
        h.range_preset = 1;
        h.range_min_m = 2.0;
        h.range_max_m = 1.0;
        assert_eq!(status_of(&h, len).0, Status::InvalidDepthRange);
        h.range_preset = 99;
        assert!(status_of(&h, len).1.contains("transcg"));
        let (mut h, _) = good(8, 8);
        h.flags = 0x80;
        assert_eq!(status_of(&h, len).0, Status::InvalidFlags);
        let (mut h, _) = good(8, 8);
        h.protocol_version = 99;
        assert_eq!(status_of(&h, len).0, Status::VersionMismatch);
        let (mut h, _) = good(8, 8);
        h.kind = 5;
        assert_eq!(status_of(&h, len).0, Status::UnknownKind);
    }

    #[test]
    fn float_depth_ignores_scale_and_presets_resolve() {
        let mut h = RequestHeader {
            width: 4,
            height: 2,
            depth_encoding: DepthEncoding::F32Metres as u32,
            depth_scale_m_per_unit: f32::NAN,
            range_preset: DepthRangePreset::Dreds as u32,
            ..Default::default()
        };
        let len = RequestLayout::new(4, 2, DepthEncoding::F32Metres).total_len;
        let v = validate_request(&h, len, &Limits::default()).unwrap();
        assert_eq!(v.depth_scale_m_per_unit, 1.0);
        assert_eq!(v.range.map(|r| r.max_m), Some(3.5));
        h.kind = RequestKind::Status as u16;
        assert!(validate_request(&h, 0, &Limits::default()).is_ok());
    }
}
