//! `didsee bench model`: time per stage of the DidSee pipeline, in-process.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use candle_core::Device;
use clap::Args;
use didsee_model::{DidSee, FrameInput, LoadOptions, Precision};

#[derive(Args, Debug)]
pub struct ModelArgs {
    /// Model folder (default: the embedded model); or --random-sd2 for the SD2-size
    /// architecture with random weights.
    #[arg(long, value_name = "DIR", conflicts_with = "random_sd2")]
    model: Option<PathBuf>,
    /// Build the full SD2-size DidSee (865M-parameter UNet, SD2 VAE) with random weights.
    #[arg(long)]
    random_sd2: bool,
    #[arg(long, default_value_t = 320)]
    width: usize,
    #[arg(long, default_value_t = 240)]
    height: usize,
    /// Requests per call (repeatable); default 1 and 2.
    #[arg(long)]
    batch: Vec<usize>,
    /// Timed calls per batch size, after one untimed warm-up call; each stage reports its
    /// median.
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Also decode the semantic branch (as a request with a class map would).
    #[arg(long)]
    semantic: bool,
    /// Where the model runs: cpu, or cuda (a binary built with `--features cuda`). On cuda
    /// the per-stage times include waits for earlier stages' kernels; the per-call time is
    /// exact (the answer is copied back to the host).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Also run the same frame once on the CPU (the path the parity tests check against
    /// diffusers), print the largest depth difference and the class map's disagreements, and
    /// fail when the depth differs by more than 1e-4 of the range.
    #[arg(long, conflicts_with = "random_sd2")]
    compare_cpu: bool,
    /// Precision of the matrix products: f32, or bf16 (needs a CPU with AVX512-BF16). With
    /// bf16 the same frame also runs once in f32, and the largest depth difference is printed.
    #[arg(long, default_value = "f32")]
    dtype: String,
}

/// The model of the arguments on `device`, and its name for the report.
fn load(a: &ModelArgs, device: &Device) -> Result<(DidSee, String)> {
    Ok(if a.random_sd2 {
        (
            didsee_model::sd2::random_sd2(device)?,
            "SD2-size DidSee, random weights".to_string(),
        )
    } else if let Some(dir) = &a.model {
        (
            DidSee::load(dir, device, &LoadOptions::default())?,
            dir.display().to_string(),
        )
    } else {
        (
            DidSee::load_from(
                didsee_backends::embedded::source(),
                device,
                &LoadOptions::default(),
                None,
            )?,
            "the embedded default model".to_string(),
        )
    })
}

/// The benchmark frame's depth range (its depth lies in 0.5-1.14 m).
const FRAME_RANGE_M: [f32; 2] = [0.3, 1.5];
const RANGE_M: f32 = FRAME_RANGE_M[1] - FRAME_RANGE_M[0];
/// `--compare-cpu` fails above this share of the range, the parity tests' tolerance against
/// diffusers.
const CPU_AGREEMENT: f32 = 1e-4;

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

pub fn run(a: ModelArgs) -> Result<()> {
    if a.width == 0 || a.height == 0 || a.width > 4096 || a.height > 4096 {
        bail!(
            "--width/--height {}x{}: each must be in 1..=4096",
            a.width,
            a.height
        );
    }
    let device = didsee_backends::model::device(Some(&a.device))?;
    let t = Instant::now();
    let precision = didsee_backends::model::precision(Some(&a.dtype))?;
    let (mut model, name) = load(&a, &device)?;
    model
        .set_precision(precision)
        .map_err(|e| anyhow::anyhow!("--dtype {}: {e}; allowed here: f32", a.dtype))?;
    println!(
        "model: {name} (built in {:.1} s)",
        t.elapsed().as_secs_f64()
    );
    println!(
        "input: {}x{} RGB-D, 1 step, {}, {}, {} CPU threads",
        a.width,
        a.height,
        a.device,
        precision.name(),
        rayon_threads()
    );
    let batches = if a.batch.is_empty() {
        vec![1, 2]
    } else {
        a.batch.clone()
    };
    let n = a.width * a.height;
    let rgb: Vec<u8> = (0..n * 3).map(|i| (i % 251) as u8).collect();
    let depth: Vec<f32> = (0..n).map(|i| 0.5 + (i % 640) as f32 / 1000.0).collect();
    println!("| batch | preprocess (ms) | VAE encode (ms) | UNet (ms) | VAE decode (ms) | class refiner (ms) | per call (ms) | per request (ms) |");
    println!("|---|---|---|---|---|---|---|---|");
    let frame = FrameInput {
        width: a.width,
        height: a.height,
        rgb: &rgb,
        depth_m: &depth,
        measured: None,
        range_m: FRAME_RANGE_M,
    };
    for &b in &batches {
        if b == 0 {
            bail!("--batch 0: must be at least 1");
        }
        let frames = vec![frame; b];
        model.predict(&frames, a.semantic)?;
        let mut calls = Vec::with_capacity(a.repeats.max(1));
        for _ in 0..a.repeats.max(1) {
            let t = Instant::now();
            let (_, st) = model.predict(&frames, a.semantic)?;
            calls.push((st, t.elapsed()));
        }
        let per_call = median(calls.iter().map(|c| c.1));
        println!(
            "| {b} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            ms(median(calls.iter().map(|c| c.0.preprocess))),
            ms(median(calls.iter().map(|c| c.0.encode))),
            ms(median(calls.iter().map(|c| c.0.unet))),
            ms(median(calls.iter().map(|c| c.0.decode))),
            ms(median(calls.iter().map(|c| c.0.classes))),
            ms(per_call),
            ms(per_call) / b as f64
        );
    }
    if a.compare_cpu {
        compare_with_cpu(&a, &model, &frame)?;
    }
    if precision != Precision::F32 {
        compare_with_f32(&mut model, &frame)?;
    }
    match peak_rss_kb() {
        Some(kb) => println!("peak RSS of this process: {kb} kB"),
        None => println!("peak RSS of this process: unknown (no /proc/self/status)"),
    }
    Ok(())
}

/// `frame` through `model` in its precision and in f32: the largest depth difference.
fn compare_with_f32(model: &mut DidSee, frame: &FrameInput) -> Result<()> {
    let precision = model.precision();
    let (low, _) = model.predict(std::slice::from_ref(frame), false)?;
    model.set_precision(Precision::F32)?;
    let (full, _) = model.predict(std::slice::from_ref(frame), false)?;
    model.set_precision(precision)?;
    let (Some(low), Some(full)) = (low.first(), full.first()) else {
        bail!("the model returned no frame");
    };
    let worst = largest_difference(&low.depth_m, &full.depth_m);
    println!(
        "{} against f32: largest depth difference {worst:.2e} m ({:.2e} of the {RANGE_M} m range) over {} pixels",
        precision.name(),
        worst / RANGE_M,
        low.depth_m.len()
    );
    Ok(())
}

/// The largest absolute difference of two depth maps (NaN on one side only: infinite).
fn largest_difference(x: &[f32], y: &[f32]) -> f32 {
    x.iter()
        .zip(y)
        .map(|(x, y)| match (x.is_nan(), y.is_nan()) {
            (false, false) => (x - y).abs(),
            (true, true) => 0.0,
            _ => f32::INFINITY,
        })
        .fold(0f32, f32::max)
}

/// `--compare-cpu`: `frame` through `model` and through the same model on the CPU.
fn compare_with_cpu(a: &ModelArgs, model: &DidSee, frame: &FrameInput) -> Result<()> {
    let (on_cpu, _) = load(a, &Device::Cpu)?;
    let (device_out, _) = model.predict(std::slice::from_ref(frame), true)?;
    let (cpu_out, _) = on_cpu.predict(std::slice::from_ref(frame), true)?;
    let (Some(here), Some(cpu)) = (device_out.first(), cpu_out.first()) else {
        bail!("the model returned no frame");
    };
    let worst = largest_difference(&here.depth_m, &cpu.depth_m);
    let classes = match (&here.class_map, &cpu.class_map) {
        (Some(x), Some(y)) => x.iter().zip(y).filter(|(x, y)| x != y).count(),
        _ => 0,
    };
    println!(
        "against the CPU: largest depth difference {worst:.2e} m ({:.2e} of the {RANGE_M} m range) over {} pixels; class map differs at {classes} pixels",
        worst / RANGE_M,
        here.depth_m.len()
    );
    if worst > CPU_AGREEMENT * RANGE_M {
        bail!(
            "--compare-cpu: the {} depth is more than {CPU_AGREEMENT:e} of the range from the CPU's",
            a.device
        );
    }
    Ok(())
}

/// The middle value (the upper one of an even count), as the PyTorch peer script reports.
fn median(times: impl Iterator<Item = Duration>) -> Duration {
    let mut v: Vec<Duration> = times.collect();
    v.sort();
    v.get(v.len() / 2).copied().unwrap_or_default()
}

/// The process's peak resident set (`VmHWM`, Linux), model weights included.
fn peak_rss_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

fn rayon_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
