//! Files for people and robot software: 16-bit PNG in millimetres, NPY in metres, a colourised
//! preview, a binary PLY point cloud, and the readers for `didsee complete`'s inputs.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::{bail, Context, Result};
use image::{ImageBuffer, Luma, Rgb};
use npyz::WriterBuilder;

/// Depth as read from a file.
pub enum DepthFile {
    /// 16-bit PNG units (scale given separately).
    U16(Vec<u16>),
    /// .npy float32 metres.
    F32Metres(Vec<f32>),
}

/// Reads an 8-bit RGB (or RGBA, alpha dropped) image: (width, height, RGB bytes).
pub fn read_rgb(path: &Path) -> Result<(u32, u32, Vec<u8>)> {
    let img = image::open(path)
        .with_context(|| format!("--rgb {}: cannot read as an image", path.display()))?;
    let rgb = img.to_rgb8();
    Ok((rgb.width(), rgb.height(), rgb.into_raw()))
}

/// Reads a 16-bit single-channel PNG (units) or a float32 .npy (metres), with its size.
pub fn read_depth(path: &Path) -> Result<(u32, u32, DepthFile)> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    if is_npy {
        let bytes = std::fs::read(path)
            .with_context(|| format!("--depth {}: cannot read", path.display()))?;
        let npy = npyz::NpyFile::new(&bytes[..])
            .with_context(|| format!("--depth {}: not a .npy file", path.display()))?;
        let shape = npy.shape().to_vec();
        if shape.len() != 2 {
            bail!(
                "--depth {}: .npy must be 2-D (height, width), got shape {shape:?}",
                path.display()
            );
        }
        let data: Vec<f32> = npy.into_vec().with_context(|| {
            format!("--depth {}: .npy must hold float32 metres", path.display())
        })?;
        return Ok((shape[1] as u32, shape[0] as u32, DepthFile::F32Metres(data)));
    }
    let img = image::open(path)
        .with_context(|| format!("--depth {}: cannot read as an image", path.display()))?;
    match img {
        image::DynamicImage::ImageLuma16(d) => {
            Ok((d.width(), d.height(), DepthFile::U16(d.into_raw())))
        }
        other => bail!(
            "--depth {}: expected a 16-bit single-channel PNG (or a float32 .npy in metres), \
             got {:?}",
            path.display(),
            other.color()
        ),
    }
}

/// 16-bit PNG, 1 unit = 1 mm, 0 = no depth (the ROS 16UC1 / GraspNet convention).
pub fn write_depth_png_mm(path: &Path, depth_m: &[f32], width: u32, height: u32) -> Result<()> {
    let mm: Vec<u16> = depth_m
        .iter()
        .map(|&d| {
            if d.is_finite() && d > 0.0 {
                (d * 1000.0).round().min(65535.0) as u16
            } else {
                0
            }
        })
        .collect();
    let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(width, height, mm)
        .context("depth buffer does not match width x height")?;
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// float32 metres, shape (height, width), NaN = no depth.
pub fn write_depth_npy(path: &Path, depth_m: &[f32], width: u32, height: u32) -> Result<()> {
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut w = npyz::WriteOptions::<f32>::new()
        .default_dtype()
        .shape(&[height as u64, width as u64])
        .writer(BufWriter::new(file))
        .begin_nd()?;
    w.extend(depth_m.iter().copied())?;
    w.finish()?;
    Ok(())
}

/// Turbo colour map (polynomial fit), `x` in [0, 1].
pub fn turbo(x: f32) -> [u8; 3] {
    let x = x.clamp(0.0, 1.0);
    let poly = |c: [f32; 6]| {
        let v = c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5]))));
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    [
        poly([
            0.135_721_38,
            4.615_392_6,
            -42.660_324,
            132.131_08,
            -152.942_4,
            59.286_38,
        ]),
        poly([
            0.091_402_61,
            2.194_188_4,
            4.842_966_6,
            -14.185_033,
            4.277_298_6,
            2.829_566,
        ]),
        poly([
            0.106_673_3,
            12.641_946,
            -60.582_05,
            110.362_77,
            -89.903_11,
            27.348_25,
        ]),
    ]
}

/// Colourised depth: near = blue, far = red over [min_m, max_m]; no depth = black.
pub fn depth_color_image(
    depth_m: &[f32],
    width: u32,
    height: u32,
    min_m: f32,
    max_m: f32,
) -> Vec<u8> {
    let span = (max_m - min_m).max(1e-6);
    let mut out = Vec::with_capacity((width * height * 3) as usize);
    for &d in depth_m {
        if d.is_finite() && d > 0.0 {
            out.extend_from_slice(&turbo((d - min_m) / span));
        } else {
            out.extend_from_slice(&[0, 0, 0]);
        }
    }
    out
}

/// The range of finite positive values (for colourising), or `None` if there are none.
pub fn finite_range(depth_m: &[f32]) -> Option<(f32, f32)> {
    depth_m
        .iter()
        .filter(|d| d.is_finite() && **d > 0.0)
        .fold(None, |acc, &d| match acc {
            None => Some((d, d)),
            Some((lo, hi)) => Some((lo.min(d), hi.max(d))),
        })
}

pub fn write_rgb_png(path: &Path, rgb: Vec<u8>, width: u32, height: u32) -> Result<()> {
    let img: ImageBuffer<Rgb<u8>, Vec<u8>> = ImageBuffer::from_raw(width, height, rgb)
        .context("colour buffer does not match width x height")?;
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Binary little-endian PLY with `x y z` float (metres, camera optical frame) and `red green
/// blue` uchar, one vertex per finite point. Returns the number of vertices.
pub fn write_ply(path: &Path, points_m: &[f32], rgb: &[u8]) -> Result<usize> {
    let valid: Vec<usize> = (0..points_m.len() / 3)
        .filter(|&i| points_m[3 * i + 2].is_finite())
        .collect();
    let mut f =
        BufWriter::new(File::create(path).with_context(|| format!("creating {}", path.display()))?);
    write!(
        f,
        "ply\nformat binary_little_endian 1.0\ncomment didsee completed depth, metres, x right y down z forward\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        valid.len()
    )?;
    for &i in &valid {
        for c in 0..3 {
            f.write_all(&points_m[3 * i + c].to_le_bytes())?;
        }
        f.write_all(&rgb[3 * i..3 * i + 3])?;
    }
    f.flush()?;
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
        write_depth_png_mm(&png, &depth, 2, 2).unwrap();
        let (w, h, d) = read_depth(&png).unwrap();
        assert_eq!((w, h), (2, 2));
        let DepthFile::U16(mm) = d else {
            panic!("u16 expected")
        };
        assert_eq!(mm, vec![500, 0, 1235, 65535]);
        let npy = dir.path().join("d.npy");
        write_depth_npy(&npy, &depth, 2, 2).unwrap();
        let (w, h, d) = read_depth(&npy).unwrap();
        assert_eq!((w, h), (2, 2));
        let DepthFile::F32Metres(m) = d else {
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
        assert_eq!(write_ply(&p, &pts, &[1, 2, 3, 4, 5, 6]).unwrap(), 1);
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
    fn turbo_goes_from_dark_blue_to_dark_red() {
        let lo = turbo(0.1);
        let hi = turbo(0.9);
        assert!(lo[2] > lo[0]);
        assert!(hi[0] > hi[2]);
    }

    #[test]
    fn depth_reader_names_the_flag_and_expected_format() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("rgb.png");
        write_rgb_png(&p, vec![0; 12], 2, 2).unwrap();
        let e = read_depth(&p).err().unwrap().to_string();
        assert!(e.contains("--depth") && e.contains("16-bit"), "{e}");
    }
}
