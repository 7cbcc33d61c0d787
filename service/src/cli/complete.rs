use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use didsee_client::{Client, ClientOptions, Completed, Frame};
use didsee_lab::io::preview::{depth_color_image, finite_range};
use didsee_lab::io::read::{depth_file, rgb8, DepthFile};
use didsee_lab::io::write;
use didsee_proto::{DepthRange, DepthRangePreset, DEFAULT_SERVICE};
use serde_json::json;

#[derive(Args, Debug)]
pub struct CompleteArgs {
    /// Colour image (8-bit PNG/JPEG, RGB).
    #[arg(long)]
    rgb: PathBuf,
    /// Raw depth aligned to the colour image: 16-bit PNG (units x --depth-scale) or float32 .npy
    /// in metres. 0 / NaN = missing.
    #[arg(long)]
    depth: PathBuf,
    /// Metres per unit of a 16-bit depth PNG (0.001 = millimetres, D435; 0.00025 = L515).
    // Negative numbers reach the protocol's validation, which names the allowed values.
    #[arg(long, default_value_t = 0.001, allow_negative_numbers = true)]
    depth_scale: f32,
    /// Camera intrinsics in pixels, "fx,fy,cx,cy"; enables points.ply.
    #[arg(long, value_name = "FX,FY,CX,CY", allow_hyphen_values = true)]
    intrinsics: Option<String>,
    /// Depth range: "MIN,MAX" in metres, or a preset: transcg, clearpose, dreds, std, auto.
    #[arg(long, value_name = "MIN,MAX|PRESET", allow_hyphen_values = true)]
    range: Option<String>,
    /// Also ask for the semantic class map (backends that predict one); writes class.png.
    #[arg(long)]
    semantic: bool,
    /// fused (default): the sensor's depth where it is valid on an opaque surface, the model's
    /// elsewhere (holes shifted to meet the sensor); model: the network's own depth at every pixel.
    #[arg(long, default_value = "fused", value_parser = ["fused", "model"])]
    output: String,
    /// iceoryx2 service name of the daemon.
    #[arg(long, default_value = DEFAULT_SERVICE)]
    service: String,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 120.0)]
    timeout: f64,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
}

fn parse_floats<const N: usize>(flag: &str, s: &str) -> Result<[f32; N]> {
    let v: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{flag} '{s}': expected {N} comma-separated numbers"))?;
    v.try_into().map_err(|v: Vec<f32>| {
        anyhow::anyhow!("{flag} '{s}': expected {N} numbers, got {}", v.len())
    })
}

/// A `--range` value: a preset's name or "MIN,MAX" metres.
pub(crate) enum RangeArg {
    Preset(DepthRangePreset),
    Metres(DepthRange),
}

pub(crate) fn parse_range(s: &str) -> Result<RangeArg> {
    if let Some(p) = DepthRangePreset::from_name(s) {
        return Ok(RangeArg::Preset(p));
    }
    let [lo, hi] = parse_floats::<2>("--range", s)?;
    let r = DepthRange::new(lo, hi).map_err(|e| anyhow::anyhow!("--range: {e}"))?;
    Ok(RangeArg::Metres(r))
}

pub fn run(a: CompleteArgs) -> Result<()> {
    let (w, h, rgb) = rgb8(&a.rgb).context("--rgb")?;
    let (dw, dh, depth) = depth_file(&a.depth).context("--depth")?;
    let (w, h, dw, dh) = (w as u32, h as u32, dw as u32, dh as u32);
    if (dw, dh) != (w, h) {
        bail!(
            "--depth is {dw}x{dh} but --rgb is {w}x{h}: depth must be aligned to the colour image"
        );
    }
    let mut frame = match &depth {
        DepthFile::U16(units) => Frame::realsense(w, h, &rgb, units, a.depth_scale),
        DepthFile::F32Metres(m) => Frame::metres(w, h, &rgb, m),
    };
    if let Some(k) = &a.intrinsics {
        let [fx, fy, cx, cy] = parse_floats::<4>("--intrinsics", k)?;
        frame = frame.with_intrinsics(fx, fy, cx, cy).with_points();
    }
    if let Some(r) = &a.range {
        frame = match parse_range(r)? {
            RangeArg::Preset(p) => frame.with_preset(p),
            RangeArg::Metres(r) => frame.with_range_m(r),
        };
    }
    if a.semantic {
        frame = frame.with_semantic();
    }
    if a.output == "model" {
        frame = frame.with_model_only();
    }
    frame = frame.with_source_map();
    if !(a.timeout.is_finite() && a.timeout > 0.0) {
        bail!(
            "--timeout {}: must be a positive number of seconds",
            a.timeout
        );
    }
    let options = ClientOptions {
        timeout: Duration::from_secs_f64(a.timeout),
        ..Default::default()
    };
    let mut client = Client::connect_with(&a.service, options)?;
    let done = client.complete(&frame)?;
    write_outputs(&a.out, &done, &rgb)?;
    println!("wrote {}", a.out.display());
    if let Some(w) = &done.warning {
        eprintln!("didsee: warning: {w} (set it with --depth-scale, metres per unit)");
    }
    if !done.depth_m.iter().any(|d| d.is_finite()) {
        bail!(
            "the completed depth has no valid pixel (the files in {} say so too): check \
             --depth-scale and --range",
            a.out.display()
        );
    }
    Ok(())
}

/// Fractions of the frame: valid completed depth, and where it came from.
fn coverage(done: &Completed) -> serde_json::Value {
    let n = done.depth_m.len().max(1) as f64;
    let share = |count: usize| (count as f64 / n * 1e4).round() / 1e4;
    let valid = done.depth_m.iter().filter(|d| d.is_finite()).count();
    let from = |s: u8| {
        done.source_map
            .as_ref()
            .map(|m| share(m.iter().filter(|&&v| v == s).count()))
    };
    let classes = done.class_map.as_ref().map(|m| {
        let count = |c: u8| share(m.iter().filter(|&&v| v == c).count());
        json!({"background": count(0), "diffuse": count(1), "transparent": count(2), "specular": count(3)})
    });
    json!({
        "valid_depth": share(valid),
        "sensor": from(0),
        "model": from(1),
        "fill": from(2),
        "classes": classes,
    })
}

/// Writes depth.png (mm), depth.npy (m), depth_color.png, source.png, class.png, points.ply,
/// summary.json.
pub fn write_outputs(out: &Path, done: &Completed, rgb: &[u8]) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let (w, h) = (done.width as usize, done.height as usize);
    write::depth_png_mm(&out.join("depth.png"), &done.depth_m, w, h)?;
    write::depth_npy(&out.join("depth.npy"), &done.depth_m, w, h)?;
    let (lo, hi) = done
        .range
        .map(|r| (r.min_m, r.max_m))
        .or_else(|| finite_range(&done.depth_m))
        .unwrap_or((0.0, 1.0));
    write::rgb8(
        &out.join("depth_color.png"),
        w,
        h,
        depth_color_image(&done.depth_m, lo, hi),
    )?;
    if let Some(src) = &done.source_map {
        write::gray8(&out.join("source.png"), w, h, src.clone())?;
    }
    if let Some(classes) = &done.class_map {
        write::gray8(&out.join("class.png"), w, h, classes.clone())?;
    }
    let mut points = None;
    if let Some(p) = &done.points_m {
        points = Some(write::ply(&out.join("points.ply"), p, rgb)?);
    }
    let summary = json!({
        "request_id": done.request_id,
        "width": w,
        "height": h,
        "files": {
            "depth.png": "uint16, 1 unit = 1 mm, 0 = no depth",
            "depth.npy": "float32 metres, shape (height, width), NaN = no depth",
            "source.png": if done.source_map.is_some() { "uint8 per pixel: 0 sensor depth kept, 1 model depth, 2 classical fill" } else { "not written: the backend reports no source" },
            "class.png": if done.class_map.is_some() { "uint8 class id per pixel: 0 background, 1 diffuse, 2 transparent, 3 specular" } else { "not written: no --semantic, or the backend predicts no class map" },
            "depth_color.png": format!("turbo colour map over [{lo:.3}, {hi:.3}] m, black = no depth"),
            "points.ply": if points.is_some() { "binary PLY, float x y z metres (x right, y down, z forward), uchar rgb" } else { "not written: no --intrinsics" },
        },
        "points": points,
        "depth_range_m": done.range.map(|r| [r.min_m, r.max_m]),
        "coverage": coverage(done),
        "warning": done.warning,
        "timings_us": {
            "queue_wait": done.timings.queue_wait_us,
            "preprocess": done.timings.preprocess_us,
            "model": done.timings.model_us,
            "postprocess": done.timings.postprocess_us,
            "round_trip": done.round_trip.as_micros() as u64,
        },
    });
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_vec_pretty(&summary)?,
    )
    .with_context(|| format!("writing {}", out.join("summary.json").display()))?;
    Ok(())
}
