//! Readers: each error names the file and what was expected.

use std::path::Path;

use image::DynamicImage;

use crate::LabError;

fn exists(path: &Path, what: &str) -> Result<(), LabError> {
    if path.is_file() {
        Ok(())
    } else {
        Err(LabError::Missing {
            path: path.to_path_buf(),
            what: what.to_string(),
        })
    }
}

fn open_image(path: &Path, what: &str) -> Result<DynamicImage, LabError> {
    exists(path, what)?;
    image::open(path).map_err(|e| LabError::malformed(path, format!("not a readable {what}: {e}")))
}

/// 8-bit colour image as RGB bytes (alpha dropped, grey expanded): (width, height, bytes).
pub fn rgb8(path: &Path) -> Result<(usize, usize, Vec<u8>), LabError> {
    let img = open_image(path, "colour image")?;
    let rgb = img.to_rgb8();
    Ok((rgb.width() as usize, rgb.height() as usize, rgb.into_raw()))
}

/// 16-bit single-channel PNG (depth units): 8-bit or colour depth would be silently wrong.
pub fn depth_u16(path: &Path) -> Result<(usize, usize, Vec<u16>), LabError> {
    match open_image(path, "16-bit depth PNG")? {
        DynamicImage::ImageLuma16(d) => Ok((d.width() as usize, d.height() as usize, d.into_raw())),
        other => Err(LabError::malformed(
            path,
            format!(
                "expected a 16-bit single-channel depth PNG, got {:?}",
                other.color()
            ),
        )),
    }
}

/// Single-channel 8- or 16-bit label / mask image, as integers.
pub fn labels(path: &Path) -> Result<(usize, usize, Vec<u16>), LabError> {
    match open_image(path, "label image")? {
        DynamicImage::ImageLuma8(m) => Ok((
            m.width() as usize,
            m.height() as usize,
            m.into_raw().into_iter().map(u16::from).collect(),
        )),
        DynamicImage::ImageLuma16(m) => Ok((m.width() as usize, m.height() as usize, m.into_raw())),
        other => Err(LabError::malformed(
            path,
            format!(
                "expected a single-channel 8- or 16-bit label PNG, got {:?}",
                other.color()
            ),
        )),
    }
}

/// First channel of an OpenEXR image as f32 (DREDS / STD store depth in R = G = B).
pub fn exr_first_channel(path: &Path) -> Result<(usize, usize, Vec<f32>), LabError> {
    let img = open_image(path, "OpenEXR image")?.to_rgb32f();
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok((w, h, img.pixels().map(|p| p.0[0]).collect()))
}

pub fn json(path: &Path) -> Result<serde_json::Value, LabError> {
    exists(path, "JSON metadata")?;
    let bytes = std::fs::read(path).map_err(|source| LabError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    serde_json::from_slice(&bytes)
        .map_err(|e| LabError::malformed(path, format!("not valid JSON: {e}")))
}

pub fn text(path: &Path, what: &str) -> Result<String, LabError> {
    exists(path, what)?;
    std::fs::read_to_string(path).map_err(|source| LabError::Read {
        path: path.to_path_buf(),
        source,
    })
}

/// A float64 (or float32) .npy array: (shape, values row-major).
pub fn npy_f64(path: &Path) -> Result<(Vec<u64>, Vec<f64>), LabError> {
    exists(path, ".npy array")?;
    let bytes = std::fs::read(path).map_err(|source| LabError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |e: std::io::Error| LabError::malformed(path, format!("not a .npy array: {e}"));
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(bad)?;
    let shape = npy.shape().to_vec();
    let values = match npy.dtype() {
        npyz::DType::Plain(t) if t.type_char() == npyz::TypeChar::Float && t.size_field() == 4 => {
            let v: Vec<f32> = npy.into_vec().map_err(bad)?;
            v.into_iter().map(f64::from).collect()
        }
        _ => npy.into_vec::<f64>().map_err(|e| {
            LabError::malformed(path, format!("expected a float64 .npy array: {e}"))
        })?,
    };
    Ok((shape, values))
}

/// Checks that a per-pixel file matches the sample's size.
pub fn same_size(
    path: &Path,
    what: &str,
    got: (usize, usize),
    want: (usize, usize),
) -> Result<(), LabError> {
    if got == want {
        Ok(())
    } else {
        Err(LabError::malformed(
            path,
            format!(
                "{what} is {}x{} but the colour image is {}x{}: they must be aligned",
                got.0, got.1, want.0, want.1
            ),
        ))
    }
}

/// Depth as read from a file.
pub enum DepthFile {
    /// 16-bit PNG units (scale given separately).
    U16(Vec<u16>),
    /// .npy float32 metres.
    F32Metres(Vec<f32>),
}

/// A 16-bit single-channel PNG (units) or a 2-D float32 .npy (metres): (width, height, depth).
pub fn depth_file(path: &Path) -> Result<(usize, usize, DepthFile), LabError> {
    let is_npy = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    if !is_npy {
        let (w, h, units) = depth_u16(path).map_err(|e| match e {
            LabError::Malformed { path, reason } => LabError::Malformed {
                path,
                reason: format!("{reason} (or a float32 .npy in metres)"),
            },
            e => e,
        })?;
        return Ok((w, h, DepthFile::U16(units)));
    }
    exists(path, ".npy depth")?;
    let bytes = std::fs::read(path).map_err(|source| LabError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |e: std::io::Error| LabError::malformed(path, format!("not a .npy file: {e}"));
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(bad)?;
    let shape = npy.shape().to_vec();
    if shape.len() != 2 {
        return Err(LabError::malformed(
            path,
            format!(".npy must be 2-D (height, width), got shape {shape:?}"),
        ));
    }
    let data: Vec<f32> = npy
        .into_vec()
        .map_err(|e| LabError::malformed(path, format!(".npy must hold float32 metres: {e}")))?;
    Ok((
        shape[1] as usize,
        shape[0] as usize,
        DepthFile::F32Metres(data),
    ))
}
