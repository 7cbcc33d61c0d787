use std::path::PathBuf;

use super::fusion::FusionArgs;
use crate::daemon::{serve, DaemonConfig};
use anyhow::{anyhow, Result};
use clap::Args;
use didsee_backends::{build, BackendSpec};
use didsee_proto::DEFAULT_SERVICE;

/// Which backend to run and its options (shared by `serve` and `bench model`).
#[derive(Args, Debug, Clone)]
pub struct BackendArgs {
    /// Backend: didsee (the model: the embedded default, or --model DIR), fill (colour-guided
    /// hole filling), nearest (TransCG-style nearest valid pixel), noop (returns the input
    /// depth; transport benchmarks).
    #[arg(long, default_value = "didsee")]
    pub backend: String,
    /// DidSee model folder (diffusers layout: unet/, vae/, scheduler/, didsee.json and the
    /// empty-prompt embedding); default: the model built into this binary.
    #[arg(long, value_name = "DIR")]
    pub model: Option<PathBuf>,
    /// Inference steps (1 = the paper's single step; more runs DDIM, for the ablation).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Noise schedule: original or zero-snr (default: the checkpoint's scheduler config).
    #[arg(long)]
    pub schedule: Option<String>,
    /// cpu, or cuda (needs a binary built with --features cuda).
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Precision of the model's matrix products: f32, or bf16 (bf16 operands, f32 sums; needs
    /// a CPU with AVX512-BF16). The embedded model's layers mostly run in f32 either way.
    #[arg(long, default_value = "f32")]
    pub dtype: String,
    #[command(flatten)]
    pub fusion: FusionArgs,
}

impl BackendArgs {
    pub fn spec(&self) -> BackendSpec {
        BackendSpec {
            name: self.backend.clone(),
            model: self.model.clone(),
            steps: self.steps,
            schedule: self.schedule.clone(),
            device: Some(self.device.clone()),
            dtype: Some(self.dtype.clone()),
            fusion: self.fusion.settings(),
        }
    }
}

#[derive(Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    backend: BackendArgs,
    /// iceoryx2 service name clients connect to.
    #[arg(long, default_value = DEFAULT_SERVICE)]
    service: String,
    /// Most client processes connected at once.
    #[arg(long, default_value_t = 8)]
    max_clients: usize,
    /// Also complete camera frames published on this topic and publish them on TOPIC/completed.
    #[arg(long, value_name = "TOPIC")]
    stream: Option<String>,
    /// The largest frame served, WIDTHxHEIGHT (any shape with at most this many pixels, each
    /// side at most 4096). Shared memory is sized for it at start and never grows, so every
    /// client maps the same, bounded segment; larger requests are refused naming this flag.
    #[arg(long, default_value = "1920x1080", value_name = "WxH")]
    max_frame: String,
    /// Memory a request may need beyond the resident model, in GiB (the backend's estimate
    /// from its config and the frame size): larger frames are refused, batches cut to fit.
    /// Default: half of the memory available when the daemon starts.
    #[arg(long, value_name = "GIB")]
    max_memory: Option<f64>,
    /// Most same-size requests run in one backend call.
    #[arg(long, default_value_t = 4)]
    max_batch: usize,
    /// After each request, poll this many microseconds for the next before sleeping (a
    /// client in a loop is then served without a wake-up; 0 = always sleep).
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(0..=100_000))]
    spin_us: u64,
}

pub fn run(a: ServeArgs) -> Result<()> {
    if a.max_clients == 0 || a.max_clients > 256 {
        return Err(anyhow!(
            "--max-clients {}: must be in 1..=256",
            a.max_clients
        ));
    }
    if a.max_batch == 0 || a.max_batch > 64 {
        return Err(anyhow!("--max-batch {}: must be in 1..=64", a.max_batch));
    }
    let (max_w, max_h) = parse_max_frame(&a.max_frame)?;
    let max_memory = match a.max_memory {
        Some(g) if g.is_finite() && g > 0.0 => (g * f64::from(1u32 << 30)) as u64,
        Some(g) => {
            return Err(anyhow!(
                "--max-memory {g}: must be a positive number of GiB"
            ))
        }
        None => available_memory_bytes()? / 2,
    };
    let backend = build(&a.backend.spec())?;
    let config = DaemonConfig {
        limits: didsee_proto::Limits::with_max_frame(max_w, max_h),
        service: a.service,
        max_clients: a.max_clients,
        stream_topic: a.stream,
        max_batch: a.max_batch,
        max_memory: Some(max_memory),
        spin: std::time::Duration::from_micros(a.spin_us),
        ..Default::default()
    };
    serve(config, backend, || {
        // A line on stdout that scripts and tests can wait for.
        println!("didsee: ready");
    })?;
    Ok(())
}

/// `--max-frame WxH`: both sides in 1..=4096.
fn parse_max_frame(s: &str) -> Result<(u32, u32)> {
    let parsed = s
        .split_once('x')
        .and_then(|(w, h)| Some((w.trim().parse::<u32>().ok()?, h.trim().parse::<u32>().ok()?)));
    match parsed {
        Some((w, h)) if (1..=4096).contains(&w) && (1..=4096).contains(&h) => Ok((w, h)),
        _ => Err(anyhow!(
            "--max-frame {s}: expected WIDTHxHEIGHT with both in 1..=4096, e.g. 1920x1080"
        )),
    }
}

/// MemAvailable of /proc/meminfo, in bytes.
fn available_memory_bytes() -> Result<u64> {
    let info = std::fs::read_to_string("/proc/meminfo")
        .map_err(|e| anyhow!("reading /proc/meminfo for the default --max-memory: {e}"))?;
    info.lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        .map(|kib| kib * 1024)
        .ok_or_else(|| anyhow!("/proc/meminfo has no MemAvailable line: pass --max-memory GIB"))
}
