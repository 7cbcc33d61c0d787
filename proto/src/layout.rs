//! Byte layout of the request and response payloads.
//!
//! Each section starts at a multiple of `SECTION_ALIGN` bytes from the payload start, so a
//! receiver can view it as `u16`/`f32` in place when the payload itself is aligned (iceoryx2
//! places it right after the 8-aligned headers).

use crate::header::DepthEncoding;

/// Sections start at multiples of this many bytes.
pub const SECTION_ALIGN: usize = 64;

pub const fn align_up(n: usize, to: usize) -> usize {
    n.div_ceil(to) * to
}

/// Request payload: `[colour: H*W*3 u8][pad][depth: H*W u16 or f32]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestLayout {
    pub width: usize,
    pub height: usize,
    pub depth_encoding: DepthEncoding,
    pub color_offset: usize,
    pub color_len: usize,
    pub depth_offset: usize,
    pub depth_len: usize,
    pub total_len: usize,
}

impl RequestLayout {
    pub fn new(width: usize, height: usize, depth_encoding: DepthEncoding) -> Self {
        let pixels = width * height;
        let color_len = pixels * 3;
        let depth_offset = align_up(color_len, SECTION_ALIGN);
        let depth_len = pixels * depth_encoding.bytes_per_pixel();
        Self {
            width,
            height,
            depth_encoding,
            color_offset: 0,
            color_len,
            depth_offset,
            depth_len,
            total_len: depth_offset + depth_len,
        }
    }
}

/// Response payload: `[depth: H*W f32 metres][pad][class map: H*W u8][pad][points: H*W*3 f32]`.
/// Absent sections take no space; the depth map is always first.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ResponseLayout {
    pub width: usize,
    pub height: usize,
    pub depth_offset: usize,
    pub depth_len: usize,
    pub class_offset: Option<usize>,
    pub class_len: usize,
    pub points_offset: Option<usize>,
    pub points_len: usize,
    /// The source map (u8 per pixel) comes last, so that the other offsets do not depend on it.
    pub source_offset: Option<usize>,
    pub source_len: usize,
    pub total_len: usize,
}

impl ResponseLayout {
    pub fn new(width: usize, height: usize, class_map: bool, points: bool) -> Self {
        let pixels = width * height;
        let depth_len = pixels * 4;
        let mut end = depth_len;
        let (class_offset, class_len) = if class_map {
            let off = align_up(end, SECTION_ALIGN);
            end = off + pixels;
            (Some(off), pixels)
        } else {
            (None, 0)
        };
        let (points_offset, points_len) = if points {
            let off = align_up(end, SECTION_ALIGN);
            end = off + pixels * 12;
            (Some(off), pixels * 12)
        } else {
            (None, 0)
        };
        Self {
            width,
            height,
            depth_offset: 0,
            depth_len,
            class_offset,
            class_len,
            points_offset,
            points_len,
            source_offset: None,
            source_len: 0,
            total_len: end,
        }
    }

    /// The same layout with the source map appended (when `source` is set).
    pub fn with_source_map(mut self, source: bool) -> Self {
        if source && self.source_offset.is_none() {
            let off = align_up(self.total_len, SECTION_ALIGN);
            let pixels = self.width * self.height;
            self.source_offset = Some(off);
            self.source_len = pixels;
            self.total_len = off + pixels;
        }
        self
    }

    /// Layout of the largest answer a request of this size can get.
    pub fn largest(width: usize, height: usize) -> Self {
        Self::new(width, height, true, true).with_source_map(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn request_offsets_match_protocol_md() {
        let l = RequestLayout::new(640, 480, DepthEncoding::U16Scaled);
        assert_eq!(l.color_len, 921_600);
        assert_eq!(l.depth_offset, 921_600);
        assert_eq!(l.total_len, 921_600 + 614_400);
        // 5x3 colour = 45 bytes, depth starts at 64.
        let l = RequestLayout::new(5, 3, DepthEncoding::F32Metres);
        assert_eq!(l.depth_offset, 64);
        assert_eq!(l.total_len, 64 + 60);
    }

    #[test]
    fn response_offsets_match_protocol_md() {
        let l = ResponseLayout::new(5, 3, true, true);
        assert_eq!(l.depth_len, 60);
        assert_eq!(l.class_offset, Some(64));
        assert_eq!(l.points_offset, Some(128));
        assert_eq!(l.total_len, 128 + 180);
        // The source map comes last, so the other offsets stay where they were.
        let s = l.with_source_map(true);
        assert_eq!((s.class_offset, s.points_offset), (Some(64), Some(128)));
        assert_eq!((s.source_offset, s.total_len), (Some(320), 335));
        assert_eq!(
            ResponseLayout::new(5, 3, false, false)
                .with_source_map(true)
                .source_offset,
            Some(64)
        );
        let l = ResponseLayout::new(5, 3, false, true);
        assert_eq!(l.points_offset, Some(64));
        let l = ResponseLayout::new(5, 3, false, false);
        assert_eq!(l.total_len, 60);
    }
}
