//! Typed, in-place views of payload bytes.
//!
//! iceoryx2 gives `[u8]` payloads. The sections are 64-byte aligned relative to the payload, and
//! the payload follows 8-aligned headers, so the cast succeeds without a copy in practice; if a
//! transport ever hands over a misaligned buffer the view falls back to one copy rather than fail.

use std::borrow::Cow;

use bytemuck::Pod;

use crate::header::{DepthEncoding, ResponseHeader, ResponseSections};
use crate::layout::{RequestLayout, ResponseLayout};
use crate::validate::{ProtocolError, ValidRequest};
use crate::Status;

fn cast<T: Pod>(bytes: &[u8]) -> Cow<'_, [T]> {
    match bytemuck::try_cast_slice(bytes) {
        Ok(s) => Cow::Borrowed(s),
        Err(_) => Cow::Owned(bytemuck::pod_collect_to_vec(bytes)),
    }
}

/// Raw depth as sent.
#[derive(Debug, Clone)]
pub enum DepthView<'a> {
    U16 {
        units: Cow<'a, [u16]>,
        scale_m_per_unit: f32,
    },
    F32Metres(Cow<'a, [f32]>),
}

impl DepthView<'_> {
    pub fn len(&self) -> usize {
        match self {
            Self::U16 { units, .. } => units.len(),
            Self::F32Metres(m) => m.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Depth of pixel `i` in metres, `None` when the sensor gave none (0, NaN, inf, negative).
    #[inline]
    pub fn metres(&self, i: usize) -> Option<f32> {
        let d = match self {
            Self::U16 {
                units,
                scale_m_per_unit,
            } => units[i] as f32 * scale_m_per_unit,
            Self::F32Metres(m) => m[i],
        };
        (d.is_finite() && d > 0.0).then_some(d)
    }

    /// Writes all pixels as metres, NaN where missing.
    pub fn to_metres(&self, out: &mut [f32]) {
        for (i, o) in out.iter_mut().enumerate().take(self.len()) {
            *o = self.metres(i).unwrap_or(f32::NAN);
        }
    }
}

/// The colour and depth of a validated request.
#[derive(Debug, Clone)]
pub struct RequestView<'a> {
    /// H*W*3 interleaved, in the request's `ColorEncoding` order.
    pub color: &'a [u8],
    pub depth: DepthView<'a>,
}

impl<'a> RequestView<'a> {
    /// `payload` must have the length `validate_request` checked.
    pub fn new(req: &ValidRequest, payload: &'a [u8]) -> Result<Self, ProtocolError> {
        Self::from_layout(&req.layout, req.depth_scale_m_per_unit, payload)
    }

    pub fn from_layout(
        l: &RequestLayout,
        scale_m_per_unit: f32,
        payload: &'a [u8],
    ) -> Result<Self, ProtocolError> {
        if payload.len() != l.total_len {
            return Err(ProtocolError::new(
                Status::PayloadSizeMismatch,
                format!("payload: {} bytes, expected {}", payload.len(), l.total_len),
            ));
        }
        let color = &payload[l.color_offset..l.color_offset + l.color_len];
        let depth_bytes = &payload[l.depth_offset..l.depth_offset + l.depth_len];
        let depth = match l.depth_encoding {
            DepthEncoding::U16Scaled => DepthView::U16 {
                units: cast(depth_bytes),
                scale_m_per_unit,
            },
            DepthEncoding::F32Metres => DepthView::F32Metres(cast(depth_bytes)),
        };
        Ok(Self { color, depth })
    }
}

/// The sections of a successful response.
#[derive(Debug, Clone)]
pub struct ResponseView<'a> {
    pub width: usize,
    pub height: usize,
    /// Completed depth, f32 metres, row-major; NaN where the backend could not fill.
    pub depth_m: Cow<'a, [f32]>,
    /// Class per pixel (0 background, 1 diffuse, 2 transparent, 3 specular by default).
    pub class_map: Option<&'a [u8]>,
    /// Organised cloud, H*W*3 f32 metres (x right, y down, z forward); NaN where depth is NaN.
    pub points_m: Option<Cow<'a, [f32]>>,
    /// Where each pixel's depth came from: 0 sensor, 1 model, 2 classical fill.
    pub source_map: Option<&'a [u8]>,
}

impl<'a> ResponseView<'a> {
    pub fn new(h: &ResponseHeader, payload: &'a [u8]) -> Result<Self, ProtocolError> {
        let (w, ht) = (h.width as usize, h.height as usize);
        let l = ResponseLayout::new(
            w,
            ht,
            h.sections & ResponseSections::CLASS_MAP != 0,
            h.sections & ResponseSections::POINTS != 0,
        )
        .with_source_map(h.sections & ResponseSections::SOURCE_MAP != 0);
        if payload.len() != l.total_len {
            return Err(ProtocolError::new(
                Status::PayloadSizeMismatch,
                format!(
                    "response payload: {} bytes, sections {:#x} of {w}x{ht} need {}",
                    payload.len(),
                    h.sections,
                    l.total_len
                ),
            ));
        }
        Ok(Self {
            width: w,
            height: ht,
            depth_m: cast(&payload[..l.depth_len]),
            class_map: l.class_offset.map(|o| &payload[o..o + l.class_len]),
            points_m: l.points_offset.map(|o| cast(&payload[o..o + l.points_len])),
            source_map: l.source_offset.map(|o| &payload[o..o + l.source_len]),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{validate_request, Limits, RequestHeader};

    #[test]
    fn request_view_reads_u16_depth_in_metres() {
        let h = RequestHeader {
            width: 2,
            height: 1,
            ..Default::default()
        };
        let l = RequestLayout::new(2, 1, DepthEncoding::U16Scaled);
        let mut payload = vec![0u8; l.total_len];
        payload[..6].copy_from_slice(&[1, 2, 3, 4, 5, 6]);
        payload[l.depth_offset..l.depth_offset + 4].copy_from_slice(&[0, 0, 0xe8, 0x03]);
        let v = validate_request(&h, payload.len(), &Limits::default()).unwrap();
        let view = RequestView::new(&v, &payload).unwrap();
        assert_eq!(view.color, &[1, 2, 3, 4, 5, 6]);
        assert_eq!(view.depth.metres(0), None);
        assert_eq!(view.depth.metres(1), Some(1.0));
    }

    #[test]
    fn misaligned_payload_falls_back_to_a_copy() {
        let l = RequestLayout::new(1, 1, DepthEncoding::F32Metres);
        let mut buf = vec![0u8; l.total_len + 1];
        buf[1 + l.depth_offset..1 + l.depth_offset + 4].copy_from_slice(&2.5f32.to_le_bytes());
        let view = RequestView::from_layout(&l, 1.0, &buf[1..]).unwrap();
        assert_eq!(view.depth.metres(0), Some(2.5));
    }

    #[test]
    fn response_view_splits_sections() {
        let h = ResponseHeader {
            width: 5,
            height: 3,
            sections: ResponseSections::DEPTH | ResponseSections::CLASS_MAP,
            ..Default::default()
        };
        let l = ResponseLayout::new(5, 3, true, false);
        let mut p = vec![0u8; l.total_len];
        p[64] = 3;
        let v = ResponseView::new(&h, &p).unwrap();
        assert_eq!(v.depth_m.len(), 15);
        assert_eq!(v.class_map.map(|c| c[0]), Some(3));
        assert!(v.points_m.is_none());
        assert!(ResponseView::new(&h, &p[1..]).is_err());
    }
}
