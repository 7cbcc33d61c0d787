//! Between ROS images and didsee frames: colour and depth in (any row padding, either byte
//! order), completed depth, class image and point cloud out.

use std::borrow::Cow;

use didsee_backends::fill::depth_to_metres;
use didsee_proto::{DepthRange, DepthView, Intrinsics};

use super::msgs::{self, CameraInfo, CdrError, Header, Image, PointCloud2, PointField};

/// Colour encodings a frame may have.
pub const COLOUR_ENCODINGS: &str = "rgb8, bgr8";
/// Depth encodings a frame may have.
pub const DEPTH_ENCODINGS: &str = "16UC1 (millimetres, REP 118), 32FC1 (metres)";

/// What an image topic holds, from its encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    Colour,
    Depth,
    /// Any other encoding (mono8, yuv422, rgba8, ...): copied, never completed.
    Other,
}

impl ImageKind {
    pub fn of(encoding: &str) -> Self {
        match encoding {
            "rgb8" | "bgr8" => Self::Colour,
            "16UC1" | "32FC1" => Self::Depth,
            _ => Self::Other,
        }
    }
}

/// A colour frame, rows packed.
#[derive(Debug, Clone)]
pub struct ColourFrame {
    pub width: u32,
    pub height: u32,
    /// `bgr8` on the wire: the daemon takes either order.
    pub bgr: bool,
    pub bytes: Vec<u8>,
}

/// A depth frame, rows packed, in the unit its encoding names.
#[derive(Debug, Clone)]
pub enum DepthUnits {
    /// `16UC1`: millimetres, 0 = no depth.
    Millimetres(Vec<u16>),
    /// `32FC1`: metres, NaN or 0 = no depth.
    Metres(Vec<f32>),
}

#[derive(Debug, Clone)]
pub struct DepthFrame {
    pub width: u32,
    pub height: u32,
    pub units: DepthUnits,
}

impl DepthFrame {
    /// The depth as the daemon's request path sees it.
    pub fn view(&self) -> DepthView<'_> {
        match &self.units {
            DepthUnits::Millimetres(mm) => DepthView::U16 {
                units: Cow::Borrowed(mm),
                scale_m_per_unit: 1e-3,
            },
            DepthUnits::Metres(m) => DepthView::F32Metres(Cow::Borrowed(m)),
        }
    }

    /// Metres, NaN where the sensor gave no depth (or outside `range`), converted as the
    /// daemon converts a request's depth.
    pub fn metres(&self, range: Option<DepthRange>) -> Vec<f32> {
        let mut out = Vec::new();
        depth_to_metres(&self.view(), range, &mut out);
        out
    }
}

/// The packed rows of `img` with `bytes_per_pixel`, or why they cannot be read.
fn packed_rows<'a>(img: &'a Image<'_>, bytes_per_pixel: usize) -> Result<Cow<'a, [u8]>, String> {
    let (w, h) = (img.width as usize, img.height as usize);
    let row = w * bytes_per_pixel;
    let step = img.step as usize;
    if w == 0 || h == 0 {
        return Err(format!("{}x{} image: width and height must be > 0", w, h));
    }
    if step < row {
        return Err(format!(
            "step {step} is less than width {w} x {bytes_per_pixel} bytes per pixel"
        ));
    }
    // The last row may stop at its own end rather than at a full step.
    let needed = step * (h - 1) + row;
    if img.data.len() < needed {
        return Err(format!(
            "data holds {} bytes, {w}x{h} with step {step} needs {needed}",
            img.data.len()
        ));
    }
    if step == row {
        return Ok(Cow::Borrowed(&img.data[..row * h]));
    }
    let mut out = Vec::with_capacity(row * h);
    for y in 0..h {
        out.extend_from_slice(&img.data[y * step..y * step + row]);
    }
    Ok(Cow::Owned(out))
}

/// Reads an `rgb8` / `bgr8` image.
pub fn colour_frame(img: &Image<'_>) -> Result<ColourFrame, String> {
    let bgr = match img.encoding.as_str() {
        "rgb8" => false,
        "bgr8" => true,
        other => {
            return Err(format!(
                "colour encoding '{other}' is not supported (allowed: {COLOUR_ENCODINGS})"
            ))
        }
    };
    Ok(ColourFrame {
        width: img.width,
        height: img.height,
        bgr,
        bytes: packed_rows(img, 3)?.into_owned(),
    })
}

/// Reads a `16UC1` / `32FC1` image.
pub fn depth_frame(img: &Image<'_>) -> Result<DepthFrame, String> {
    let big = img.is_bigendian != 0;
    let units = match img.encoding.as_str() {
        "16UC1" => {
            let rows = packed_rows(img, 2)?;
            DepthUnits::Millimetres(
                rows.chunks_exact(2)
                    .map(|b| {
                        let b = [b[0], b[1]];
                        if big {
                            u16::from_be_bytes(b)
                        } else {
                            u16::from_le_bytes(b)
                        }
                    })
                    .collect(),
            )
        }
        "32FC1" => {
            let rows = packed_rows(img, 4)?;
            DepthUnits::Metres(
                rows.chunks_exact(4)
                    .map(|b| {
                        let b = [b[0], b[1], b[2], b[3]];
                        if big {
                            f32::from_be_bytes(b)
                        } else {
                            f32::from_le_bytes(b)
                        }
                    })
                    .collect(),
            )
        }
        other => {
            return Err(format!(
                "depth encoding '{other}' is not supported (allowed: {DEPTH_ENCODINGS})"
            ))
        }
    };
    Ok(DepthFrame {
        width: img.width,
        height: img.height,
        units,
    })
}

/// The completed depth as an encoded `32FC1` Image in metres (NaN = no depth), little endian.
pub fn depth_image(
    header: &Header,
    width: u32,
    height: u32,
    depth_m: &[f32],
) -> Result<Vec<u8>, CdrError> {
    let img = Image {
        header: header.clone(),
        height,
        width,
        encoding: "32FC1".into(),
        is_bigendian: 0,
        step: width * 4,
        data: Cow::Borrowed(&[]),
    };
    msgs::encode_with_bytes(&img, 0, depth_m.len() * 4, |out| {
        for (z, o) in depth_m.iter().zip(out.chunks_exact_mut(4)) {
            o.copy_from_slice(&z.to_le_bytes());
        }
    })
}

/// The class map as a `mono8` image (0 background, 1 diffuse, 2 transparent, 3 specular).
pub fn class_image(header: &Header, width: u32, height: u32, classes: &[u8]) -> Image<'static> {
    Image {
        header: header.clone(),
        height,
        width,
        encoding: "mono8".into(),
        is_bigendian: 0,
        step: width,
        data: Cow::Owned(classes.to_vec()),
    }
}

/// Pinhole intrinsics of a `width` x `height` image from a CameraInfo's K (scaled when the
/// CameraInfo is for another resolution); `None` when K has no focal length.
pub fn intrinsics(info: &CameraInfo, width: u32, height: u32) -> Option<Intrinsics> {
    let k = &info.k;
    let (fx, fy, cx, cy) = (k[0] as f32, k[4] as f32, k[2] as f32, k[5] as f32);
    if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
        return None;
    }
    let native = Intrinsics { fx, fy, cx, cy };
    let from = (info.width as usize, info.height as usize);
    Some(native.scaled(from, (width as usize, height as usize)))
}

/// An encoded organised `PointCloud2` in the depth image's optical frame (x right, y down,
/// z forward, REP 103): fields x, y, z as float32 and, with `rgb`, the colour packed as PCL
/// does (a float32 holding 0x00RRGGBB). NaN points where the depth has none.
pub fn point_cloud(
    header: &Header,
    width: u32,
    height: u32,
    depth_m: &[f32],
    k: Intrinsics,
    rgb: Option<(&[u8], bool)>,
) -> Result<Vec<u8>, CdrError> {
    let point_step: u32 = if rgb.is_some() { 16 } else { 12 };
    let field = |name: &str, offset| PointField {
        name: name.into(),
        offset,
        datatype: PointField::FLOAT32,
        count: 1,
    };
    let mut fields = vec![field("x", 0), field("y", 4), field("z", 8)];
    if rgb.is_some() {
        fields.push(field("rgb", 12));
    }
    let cloud = PointCloud2 {
        header: header.clone(),
        height,
        width,
        fields,
        is_bigendian: false,
        point_step,
        row_step: point_step * width,
        data: Cow::Borrowed(&[]),
        is_dense: depth_m.iter().all(|z| z.is_finite()),
    };
    let (w, step) = (width as usize, point_step as usize);
    // After `data` comes `is_dense`, one byte.
    msgs::encode_with_bytes(&cloud, 1, depth_m.len() * step, |out| {
        // Row by row, with each column's and row's ray slope computed once: no division per
        // point (x may differ from `Intrinsics::back_project` in the last bit).
        let slope_x: Vec<f32> = (0..w).map(|u| (u as f32 - k.cx) / k.fx).collect();
        let rows = depth_m.chunks_exact(w).zip(out.chunks_exact_mut(w * step));
        for (v, (zs, ps)) in rows.enumerate() {
            let slope_y = (v as f32 - k.cy) / k.fy;
            let colour = rgb.map(|(bytes, bgr)| (&bytes[3 * w * v..3 * w * (v + 1)], bgr));
            let points = zs.iter().zip(&slope_x).zip(ps.chunks_exact_mut(step));
            for (u, ((&z, &sx), p)) in points.enumerate() {
                let xyz = if z.is_finite() {
                    [sx * z, slope_y * z, z]
                } else {
                    [f32::NAN; 3]
                };
                p[0..4].copy_from_slice(&xyz[0].to_le_bytes());
                p[4..8].copy_from_slice(&xyz[1].to_le_bytes());
                p[8..12].copy_from_slice(&xyz[2].to_le_bytes());
                if let Some((row, bgr)) = colour {
                    let px = &row[3 * u..3 * u + 3];
                    let (r, g, b) = if bgr {
                        (px[2], px[1], px[0])
                    } else {
                        (px[0], px[1], px[2])
                    };
                    let packed = (u32::from(r) << 16) | (u32::from(g) << 8) | u32::from(b);
                    p[12..16].copy_from_slice(&packed.to_le_bytes());
                }
            }
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros2::msgs::Time;

    fn image(
        encoding: &str,
        w: u32,
        h: u32,
        step: u32,
        data: Vec<u8>,
        big: bool,
    ) -> Image<'static> {
        Image {
            header: Header {
                stamp: Time { sec: 0, nanosec: 0 },
                frame_id: "cam".into(),
            },
            height: h,
            width: w,
            encoding: encoding.into(),
            is_bigendian: u8::from(big),
            step,
            data: Cow::Owned(data),
        }
    }

    #[test]
    fn padded_rows_and_both_byte_orders_are_read() {
        // 2x2 16UC1 with 2 bytes of padding per row, big endian: 1000, 0 / 2000, 65535 mm.
        let data = vec![
            0x03, 0xE8, 0, 0, 0xAA, 0xAA, 0x07, 0xD0, 0xFF, 0xFF, 0xAA, 0xAA,
        ];
        let d = depth_frame(&image("16UC1", 2, 2, 6, data, true)).unwrap();
        let m = d.metres(None);
        assert_eq!(m[0], 1.0);
        assert!(m[1].is_nan());
        assert_eq!(m[2], 2.0);
        assert!((m[3] - 65.535).abs() < 1e-4);
        let f: Vec<u8> = [0.5f32, f32::NAN, 0.0, 3.0]
            .iter()
            .flat_map(|z| z.to_le_bytes())
            .collect();
        let m = depth_frame(&image("32FC1", 2, 2, 8, f, false))
            .unwrap()
            .metres(None);
        assert_eq!(m[0], 0.5);
        assert!(m[1].is_nan() && m[2].is_nan(), "NaN and 0 are no depth");
        assert_eq!(m[3], 3.0);
    }

    #[test]
    fn bad_images_name_what_is_wrong() {
        let e = depth_frame(&image("mono16", 2, 2, 4, vec![0; 8], false)).unwrap_err();
        assert!(
            e.contains("mono16") && e.contains("16UC1") && e.contains("32FC1"),
            "{e}"
        );
        let e = colour_frame(&image("rgba8", 1, 1, 4, vec![0; 4], false)).unwrap_err();
        assert!(e.contains("rgba8") && e.contains("rgb8, bgr8"), "{e}");
        let e = colour_frame(&image("rgb8", 4, 2, 12, vec![0; 20], false)).unwrap_err();
        assert!(e.contains("20 bytes") && e.contains("needs 24"), "{e}");
        let e = colour_frame(&image("rgb8", 4, 2, 8, vec![0; 24], false)).unwrap_err();
        assert!(e.contains("step 8"), "{e}");
    }

    #[test]
    fn the_cloud_follows_the_optical_frame() {
        let header = Header {
            stamp: Time { sec: 1, nanosec: 0 },
            frame_id: "cam".into(),
        };
        let k = Intrinsics {
            fx: 2.0,
            fy: 2.0,
            cx: 0.0,
            cy: 0.0,
        };
        let rgb = [10, 20, 30, 40, 50, 60];
        let bytes = point_cloud(&header, 2, 1, &[1.0, f32::NAN], k, Some((&rgb, true))).unwrap();
        let c: PointCloud2 = msgs::decode(&bytes).unwrap();
        assert_eq!((c.point_step, c.row_step, c.is_dense), (16, 32, false));
        let f = |o: usize| f32::from_le_bytes(c.data[o..o + 4].try_into().unwrap());
        assert_eq!((f(0), f(4), f(8)), (0.0, 0.0, 1.0));
        let packed = u32::from_le_bytes(c.data[12..16].try_into().unwrap());
        assert_eq!(packed, 0x1E140A, "bgr8 10,20,30 is r 30 g 20 b 10");
        assert!(f(16).is_nan());
        let depth = depth_image(&header, 2, 1, &[0.5, f32::NAN]).unwrap();
        let d: Image = msgs::decode(&depth).unwrap();
        assert_eq!((d.encoding.as_str(), d.step), ("32FC1", 8));
        assert_eq!(&d.data[..4], &0.5f32.to_le_bytes());
    }
}
