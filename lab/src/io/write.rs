//! Writers: 8/16-bit PNG, 3-channel EXR, JSON, depth as 16-bit PNG millimetres or float32 NPY
//! metres, and binary PLY point clouds. Every error names the file.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use image::{ImageBuffer, Luma, Pixel, Rgb};
use npyz::WriterBuilder;
use serde::Serialize;

use crate::LabError;

fn save<P: Pixel + image::PixelWithColorType>(
    path: &Path,
    width: usize,
    height: usize,
    data: Vec<P::Subpixel>,
) -> Result<(), LabError>
where
    [P::Subpixel]: image::EncodableLayout,
{
    let img: ImageBuffer<P, Vec<P::Subpixel>> =
        ImageBuffer::from_raw(width as u32, height as u32, data)
            .ok_or_else(|| LabError::write(path, "buffer size does not match the image size"))?;
    img.save(path).map_err(|e| LabError::write(path, e))
}

/// 8-bit RGB PNG from `width * height * 3` bytes.
pub fn rgb8(path: &Path, width: usize, height: usize, rgb: Vec<u8>) -> Result<(), LabError> {
    save::<Rgb<u8>>(path, width, height, rgb)
}

/// 8-bit single-channel PNG (class ids, masks).
pub fn gray8(path: &Path, width: usize, height: usize, v: Vec<u8>) -> Result<(), LabError> {
    save::<Luma<u8>>(path, width, height, v)
}

/// 16-bit single-channel PNG (depth units).
pub fn gray16(path: &Path, width: usize, height: usize, v: Vec<u16>) -> Result<(), LabError> {
    save::<Luma<u16>>(path, width, height, v)
}

/// OpenEXR with three identical float channels, as the DREDS renderer writes depth and masks.
pub fn exr_gray(path: &Path, width: usize, height: usize, v: &[f32]) -> Result<(), LabError> {
    save::<Rgb<f32>>(
        path,
        width,
        height,
        v.iter().flat_map(|&x| [x, x, x]).collect(),
    )
}

/// Pretty JSON with a final newline.
pub fn json(path: &Path, value: &impl Serialize) -> Result<(), LabError> {
    let mut text = serde_json::to_string_pretty(value).map_err(|e| LabError::write(path, e))?;
    text.push('\n');
    std::fs::write(path, text).map_err(|e| LabError::write(path, e))
}

/// 16-bit PNG, 1 unit = 1 mm, 0 = no depth (the ROS 16UC1 / GraspNet convention).
pub fn depth_png_mm(
    path: &Path,
    depth_m: &[f32],
    width: usize,
    height: usize,
) -> Result<(), LabError> {
    let mm = depth_m
        .iter()
        .map(|&d| {
            if d.is_finite() && d > 0.0 {
                (d * 1000.0).round().min(65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    gray16(path, width, height, mm)
}

/// A row-major float .npy array of `shape`.
pub fn npy<T: npyz::Serialize + npyz::AutoSerialize + Copy>(
    path: &Path,
    shape: &[u64],
    values: &[T],
) -> Result<(), LabError> {
    let io = |e: std::io::Error| LabError::write(path, e);
    let file = File::create(path).map_err(io)?;
    let mut w = npyz::WriteOptions::<T>::new()
        .default_dtype()
        .shape(shape)
        .writer(BufWriter::new(file))
        .begin_nd()
        .map_err(io)?;
    w.extend(values.iter().copied()).map_err(io)?;
    w.finish().map_err(io)
}

/// float32 metres, shape (height, width), NaN = no depth.
pub fn depth_npy(
    path: &Path,
    depth_m: &[f32],
    width: usize,
    height: usize,
) -> Result<(), LabError> {
    npy(path, &[height as u64, width as u64], depth_m)
}

/// Binary little-endian PLY with `x y z` float (metres, camera optical frame) and `red green
/// blue` uchar, one vertex per finite point. Returns the number of vertices.
pub fn ply(path: &Path, points_m: &[f32], rgb: &[u8]) -> Result<usize, LabError> {
    let io = |e: std::io::Error| LabError::write(path, e);
    let valid: Vec<usize> = (0..points_m.len() / 3)
        .filter(|&i| points_m[3 * i + 2].is_finite())
        .collect();
    let mut f = BufWriter::new(File::create(path).map_err(io)?);
    write!(
        f,
        "ply\nformat binary_little_endian 1.0\ncomment didsee completed depth, metres, x right y down z forward\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        valid.len()
    )
    .map_err(io)?;
    for &i in &valid {
        for c in 0..3 {
            f.write_all(&points_m[3 * i + c].to_le_bytes())
                .map_err(io)?;
        }
        f.write_all(&rgb[3 * i..3 * i + 3]).map_err(io)?;
    }
    f.flush().map_err(io)?;
    Ok(valid.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_mm_and_npy_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let depth = [0.5f32, f32::NAN, 1.2345, 70.0];
        let png = dir.path().join("d.png");
        depth_png_mm(&png, &depth, 2, 2).unwrap();
        let (w, h, d) = crate::io::read::depth_file(&png).unwrap();
        assert_eq!((w, h), (2, 2));
        let crate::io::read::DepthFile::U16(mm) = d else {
            panic!("u16 expected")
        };
        assert_eq!(mm, vec![500, 0, 1235, 65535]);
        let npy = dir.path().join("d.npy");
        depth_npy(&npy, &depth, 2, 2).unwrap();
        let (w, h, d) = crate::io::read::depth_file(&npy).unwrap();
        assert_eq!((w, h), (2, 2));
        let crate::io::read::DepthFile::F32Metres(m) = d else {
            panic!("f32 expected")
        };
        assert_eq!(m[0], 0.5);
        assert!(m[1].is_nan());
    }

    #[test]
    fn ply_skips_missing_points() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.ply");
        let pts = [0.0, 0.0, 1.0, f32::NAN, f32::NAN, f32::NAN];
        assert_eq!(ply(&p, &pts, &[1, 2, 3, 4, 5, 6]).unwrap(), 1);
        let bytes = std::fs::read(&p).unwrap();
        let header_end = bytes
            .windows(11)
            .position(|w| w == b"end_header\n")
            .unwrap()
            + 11;
        assert_eq!(bytes.len() - header_end, 15);
        assert!(String::from_utf8_lossy(&bytes[..header_end]).contains("element vertex 1"));
    }

    #[test]
    fn depth_reader_names_the_file_and_expected_format() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgb.png");
        rgb8(&p, 2, 2, vec![0; 12]).unwrap();
        let e = crate::io::read::depth_file(&p).err().unwrap().to_string();
        assert!(e.contains("rgb.png") && e.contains("16-bit"), "{e}");
    }
}
