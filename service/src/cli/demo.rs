//! `didsee demo`: the whole product in one command.

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use didsee_lab::io::read::{depth_file, DepthFile};
use didsee_lab::io::write;
use didsee_lab::synth::demo::{tabletop, SampleFrame};

use super::DaemonChild;

/// How far raw and completed depth are from the sample's ground truth, in millimetres, over
/// all pixels and over the transparent / specular objects.
fn report_against_ground_truth(result: &Path, s: &SampleFrame) -> Result<()> {
    let (_, _, completed) = depth_file(&result.join("depth.npy"))?;
    let DepthFile::F32Metres(done) = completed else {
        bail!("depth.npy is not float32 metres");
    };
    let gt_m = &s.gt_depth_m;
    let mae_mm = |pred: &dyn Fn(usize) -> Option<f32>, objects: bool| {
        let (sum, n) = (0..gt_m.len())
            .filter(|&i| gt_m[i].is_finite() && (!objects || s.object_mask[i]))
            .filter_map(|i| pred(i).map(|p| (p - gt_m[i]).abs()))
            .fold((0.0f64, 0usize), |(a, n), e| (a + e as f64, n + 1));
        (1000.0 * sum / n.max(1) as f64, n)
    };
    let raw = |i: usize| (s.raw_depth_mm[i] > 0).then(|| s.raw_depth_mm[i] as f32 / 1000.0);
    let ours = |i: usize| done[i].is_finite().then_some(done[i]);
    let (raw_mae, raw_n) = mae_mm(&raw, false);
    let (done_mae, done_n) = mae_mm(&ours, false);
    let (raw_obj, _) = mae_mm(&raw, true);
    let (done_obj, _) = mae_mm(&ours, true);
    // The completed depth on the pixels the sensor measured: fusion keeps them.
    let ours_where_raw = |i: usize| raw(i).and(ours(i));
    let (done_on_raw, _) = mae_mm(&ours_where_raw, false);
    println!(
        "vs ground truth: raw depth covers {:.1}% of pixels, MAE {raw_mae:.1} mm (objects {raw_obj:.1} mm where it has depth); completed covers {:.1}%, MAE {done_mae:.1} mm (objects {done_obj:.1} mm), {done_on_raw:.1} mm where the raw depth is valid",
        100.0 * raw_n as f64 / gt_m.len() as f64,
        100.0 * done_n as f64 / gt_m.len() as f64,
    );
    Ok(())
}

/// Runs the demo against the daemon on `service`, or (without one) a daemon of its own
/// running `backend` (default: the embedded model).
pub fn run(out: &Path, backend: Option<&str>, service: Option<&str>) -> Result<()> {
    let exe = std::env::current_exe().context("locating the didsee binary")?;
    let input = out.join("input");
    std::fs::create_dir_all(&input).with_context(|| format!("creating {}", input.display()))?;
    let s = tabletop(320, 240);
    let rgb_path = input.join("rgb.png");
    let depth_path = input.join("depth_raw_mm.png");
    let (w, h) = (s.width as usize, s.height as usize);
    write::rgb8(&rgb_path, w, h, s.rgb.clone())?;
    let raw_m: Vec<f32> = s.raw_depth_mm.iter().map(|&d| d as f32 / 1000.0).collect();
    write::depth_png_mm(&depth_path, &raw_m, w, h)?;
    write::depth_png_mm(&input.join("depth_gt_mm.png"), &s.gt_depth_m, w, h)?;

    let (service, _daemon) = match service {
        Some(service) => {
            println!("using the daemon on service '{service}'");
            (service.to_string(), None)
        }
        None => {
            let backend = backend.unwrap_or("didsee");
            let service = format!("didsee/demo-{}", std::process::id());
            println!("starting daemon (backend {backend}) on service '{service}'");
            let args = ["--backend", backend, "--service", &service].map(String::from);
            let daemon = DaemonChild::start(&args, None, Duration::from_secs(60))?;
            (service, Some(daemon))
        }
    };
    let [fx, fy, cx, cy] = s.intrinsics;
    let k = format!("{fx},{fy},{cx},{cy}");
    let result = out.join("completed");
    println!(
        "completing {} from a separate client process",
        rgb_path.display()
    );
    let status = Command::new(&exe)
        .args(["complete", "--rgb"])
        .arg(&rgb_path)
        .arg("--depth")
        .arg(&depth_path)
        .args(["--intrinsics", &k, "--service", &service, "--out"])
        .arg(&result)
        .status()
        .context("running the client")?;
    if !status.success() {
        bail!("the client failed ({status})");
    }
    let summary = std::fs::read_to_string(result.join("summary.json"))?;
    println!("{summary}");
    report_against_ground_truth(&result, &s)?;
    println!("inputs:  {}", input.display());
    println!(
        "outputs: {} (depth.png mm, depth.npy m, depth_color.png, points.ply, summary.json)",
        result.display()
    );
    Ok(())
}
