//! `didsee eval`: backends over a dataset, the paper's metrics, reports and side-by-side PNGs.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use didsee_lab::data::{open, OpenOptions};
use didsee_lab::eval::metrics::EmptyMask;
use didsee_lab::eval::predict::{self, Predictor};
use didsee_lab::eval::report;
use didsee_lab::eval::run::{evaluate, Protocol, RunOptions};
use didsee_proto::DepthRange;
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Dataset layout: transcg, clearpose, dreds, std, synthetic (a folder `didsee synth`
    /// wrote).
    #[arg(long)]
    dataset: String,
    /// Dataset root folder, laid out as the dataset's release ships it.
    #[arg(long)]
    root: PathBuf,
    /// Split. TransCG: test (default), train. ClearPose: test (default: the six test splits),
    /// heavy_occlusion, new_background, opaque_distractor, translucent_cover, non_planar,
    /// filled_liquid, train, all. DREDS / STD: a sub-folder of the root (default: the root).
    /// Synthetic: none (each generated folder is one set).
    #[arg(long)]
    split: Option<String>,
    /// TransCG camera: d435, l515 or both (default).
    #[arg(long)]
    camera: Option<String>,
    /// Evaluate only the first N samples.
    #[arg(long)]
    limit: Option<usize>,
    /// Backend(s) to compare, repeatable or comma-separated: one table row each, plus the raw
    /// input depth as a baseline row. Default: fill (or the daemon's backend with --service).
    /// `didsee` is the fused output (the sensor's depth where it can be trusted);
    /// `didsee:model` is the network's own depth everywhere, as the paper evaluates it.
    #[arg(long = "backend", value_delimiter = ',')]
    backends: Vec<String>,
    /// Model folder for --backend didsee.
    #[arg(long, value_name = "DIR")]
    model: Option<PathBuf>,
    /// Where the model backend runs: cpu or cuda.
    #[arg(long)]
    device: Option<String>,
    /// Precision of the model backend's matrix products: f32 (default) or bf16 (needs a CPU
    /// with AVX512-BF16).
    #[arg(long)]
    dtype: Option<String>,
    /// Inference steps of the model backend (trailing DDIM; default: 1, DidSee's single
    /// step). A model trained with `didsee train --objective diffusion` takes more.
    #[arg(long)]
    steps: Option<usize>,
    #[command(flatten)]
    fusion: super::fusion::FusionArgs,
    /// Evaluate through the daemon serving this iceoryx2 service instead of in-process
    /// (--backend, if given, must be the one it runs).
    #[arg(long)]
    service: Option<String>,
    /// Seconds to wait for each daemon answer.
    #[arg(long, default_value_t = 120.0)]
    timeout: f64,
    /// standard (default) or transcg: TransCG's evaluation exactly (resize to 320x240, GT in
    /// [0.3, 1.5] m, empty masks counted as perfect).
    #[arg(long, default_value = "standard")]
    protocol: String,
    /// Nearest-neighbour resize before evaluating, "WxH" or "none" (default: 320x240 for
    /// TransCG, native otherwise).
    #[arg(long, value_name = "WxH|none")]
    resize: Option<String>,
    /// GT outside "MIN,MAX" metres is invalid, or "none" (default: the dataset's range).
    #[arg(long, value_name = "MIN,MAX|none")]
    gt_range: Option<String>,
    /// Images whose mask is empty: skip (default; counted in the report) or perfect
    /// (TransCG's 0 error / 100 % accuracy).
    #[arg(long)]
    empty_mask: Option<String>,
    /// Side-by-side PNGs for this many samples per backend.
    #[arg(long, default_value_t = 4)]
    visuals: usize,
    /// Output folder for report.md, report.json, per_image.csv and vis/.
    #[arg(long)]
    out: PathBuf,
}

fn parse_resize(s: &str) -> Result<Option<(usize, usize)>> {
    if s == "none" {
        return Ok(None);
    }
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| anyhow!("--resize {s}: expected WxH (e.g. 320x240) or none"))?;
    let (w, h): (usize, usize) = (
        w.parse().with_context(|| format!("--resize {s}: width"))?,
        h.parse().with_context(|| format!("--resize {s}: height"))?,
    );
    if !(1..=4096).contains(&w) || !(1..=4096).contains(&h) {
        bail!("--resize {s}: each side must be 1..=4096 pixels");
    }
    Ok(Some((w, h)))
}

fn parse_range(s: &str) -> Result<Option<DepthRange>> {
    if s == "none" {
        return Ok(None);
    }
    let parts: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--gt-range {s}: expected MIN,MAX in metres or none"))?;
    let [lo, hi] = parts[..] else {
        bail!("--gt-range {s}: expected two numbers, MIN,MAX in metres");
    };
    Ok(Some(
        DepthRange::new(lo, hi).map_err(|e| anyhow!("--gt-range: {e}"))?,
    ))
}

fn methods(a: &EvalArgs) -> Result<Vec<Box<dyn Predictor>>> {
    if let Some(service) = &a.service {
        if a.backends.len() > 1 {
            bail!(
                "--service evaluates the one backend its daemon runs; got --backend {}",
                a.backends.join(",")
            );
        }
        if a.fusion.settings() != didsee_backends::fusion::FusionSettings::default() {
            bail!("--service: the daemon fuses with its own settings; give --fusion-* to `didsee serve`");
        }
        if !(a.timeout.is_finite() && a.timeout > 0.0) {
            bail!(
                "--timeout {}: must be a positive number of seconds",
                a.timeout
            );
        }
        let timeout = Duration::from_secs_f64(a.timeout);
        return Ok(vec![predict::daemon(
            service,
            a.backends.first().map(String::as_str),
            timeout,
        )?]);
    }
    let names = if a.backends.is_empty() {
        vec!["fill".to_string()]
    } else {
        a.backends.clone()
    };
    let is_model = |n: &str| n == "didsee" || n == "didsee:model";
    if a.model.is_some() && !names.iter().any(|n| is_model(n)) {
        bail!("--model is only used by --backend didsee");
    }
    if a.steps.is_some() && !names.iter().any(|n| is_model(n)) {
        bail!("--steps is only used by --backend didsee");
    }
    let mut out = Vec::new();
    for (i, name) in names.iter().enumerate() {
        if names[..i].contains(name) {
            bail!("--backend {name} is given twice");
        }
        // One --model serves the didsee row; the classical rows take none.
        let model = is_model(name).then_some(a.model.as_deref()).flatten();
        let steps = is_model(name).then_some(a.steps).flatten();
        out.push(predict::in_process(
            name,
            model,
            a.device.as_deref(),
            a.dtype.as_deref(),
            steps,
            a.fusion.settings(),
        )?);
    }
    Ok(out)
}

pub fn run(a: EvalArgs) -> Result<()> {
    let opts = OpenOptions {
        split: a.split.clone(),
        camera: a.camera.clone(),
    };
    let dataset = open(&a.dataset, &a.root, &opts)?;
    if dataset.is_empty() {
        bail!(
            "{} ({}): no samples under {}",
            a.dataset,
            dataset.split(),
            a.root.display()
        );
    }
    let transcg = match a.protocol.as_str() {
        "standard" => false,
        "transcg" => true,
        other => bail!("--protocol {other}: expected standard or transcg"),
    };
    let resize = match &a.resize {
        Some(s) => parse_resize(s)?,
        None if transcg => Some((320, 240)),
        None => dataset.protocol_size(),
    };
    let gt_range = match &a.gt_range {
        Some(s) => parse_range(s)?,
        None if transcg => DepthRange::new(0.3, 1.5).ok(),
        None => Some(dataset.range()),
    };
    let empty_mask = match a.empty_mask.as_deref() {
        None if transcg => EmptyMask::Perfect,
        None | Some("skip") => EmptyMask::Skip,
        Some("perfect") => EmptyMask::Perfect,
        Some(other) => bail!("--empty-mask {other}: expected skip or perfect"),
    };
    let mut methods = methods(&a)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let run_opts = RunOptions {
        protocol: Protocol {
            resize,
            gt_range,
            empty_mask,
        },
        limit: a.limit,
        visuals: a.visuals,
        out_dir: a.out.clone(),
    };
    let total = a.limit.map_or(dataset.len(), |l| l.min(dataset.len()));
    let bar = ProgressBar::new(total as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {elapsed} (eta {eta})")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_prefix(format!("eval {}", dataset.name()));
    let mut result = evaluate(dataset.as_ref(), &mut methods, &run_opts, &mut |done, _| {
        bar.set_position(done as u64)
    })?;
    bar.finish_and_clear();
    result.root = a.root.clone();
    report::write_all(&result, &a.out)?;
    for m in &result.methods {
        let line = |mean: Option<didsee_lab::eval::metrics::DepthMetrics>| {
            mean.map_or("-".to_string(), |d| {
                format!(
                    "RMSE {:.3} m, REL {:.3}, d1.05 {:.1} %",
                    d.rmse_m, d.rel, d.delta_pct[0]
                )
            })
        };
        println!(
            "{:<18} all: {}; object: {} ({} images, {} with an empty object mask)",
            m.name,
            line(m.all.mean()),
            line(m.object.mean()),
            m.all.images,
            m.object.skipped_empty + m.object.counted_empty
        );
    }
    println!(
        "wrote {} (report.md, report.json, per_image.csv, {} side-by-side PNGs)",
        a.out.display(),
        result.visuals.len()
    );
    Ok(())
}

/// `didsee eval-examples --out DIR`.
pub fn write_examples(out: &std::path::Path) -> Result<()> {
    use didsee_lab::data::fixture;
    fixture::transcg(&out.join("transcg"))?;
    fixture::clearpose(&out.join("clearpose"))?;
    fixture::dreds(&out.join("dreds"))?;
    fixture::std_dataset(&out.join("std"))?;
    // Four frames of the synthetic layout (`didsee synth`), the one with class maps.
    let synthetic = didsee_lab::synth::SynthConfig {
        seed: 2,
        count: 4,
        width: 160,
        height: 120,
    };
    didsee_lab::synth::generate(&synthetic, &out.join("synthetic"), 1, &|_| {})?;
    // A ROS 2 recording of the same kind of frames, for `didsee bag`.
    let ros2 = out.join("ros2");
    std::fs::create_dir_all(&ros2).with_context(|| ros2.display().to_string())?;
    didsee_lab::ros2::example::write(&ros2.join("tabletop.mcap"), 8, 320, 240, 2)?;
    println!(
        "wrote {}/{{transcg,clearpose,dreds,std,synthetic,ros2}}: try `didsee eval --dataset transcg --root {}/transcg --backend fill --out eval-out` or `didsee bag {}/ros2/tabletop.mcap --backend fill --out completed.mcap`",
        out.display(),
        out.display(),
        out.display()
    );
    Ok(())
}
