//! `didsee synth`: writes a deterministic synthetic RGB-D dataset (docs/synthetic.md).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use didsee_lab::synth::{generate, SynthConfig};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Args, Debug)]
pub struct SynthArgs {
    /// Output folder (created; an earlier run's files with the same names are overwritten, and
    /// frames beyond --count are ignored by readers).
    #[arg(long)]
    out: PathBuf,
    /// Number of frames, 1..=1000000.
    #[arg(long)]
    count: usize,
    /// Seed: the same seed, count and size give byte-identical files.
    #[arg(long)]
    seed: u64,
    /// Image width in pixels, a multiple of 8 up to 4096.
    #[arg(long, default_value_t = 320)]
    width: usize,
    /// Image height in pixels, a multiple of 8 up to 4096.
    #[arg(long, default_value_t = 240)]
    height: usize,
    /// Worker threads (default: the available cores). The output does not depend on it.
    #[arg(long)]
    jobs: Option<usize>,
}

pub fn run(a: SynthArgs) -> Result<()> {
    let cfg = SynthConfig {
        seed: a.seed,
        count: a.count,
        width: a.width,
        height: a.height,
    };
    cfg.validate()?;
    let jobs = a.jobs.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2)
    });
    let bar = ProgressBar::new(cfg.count as u64);
    if let Ok(style) =
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {elapsed} (eta {eta})")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_prefix("synth");
    let start = Instant::now();
    generate(&cfg, &a.out, jobs, &|done| bar.set_position(done as u64))
        .with_context(|| format!("generating into {}", a.out.display()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    println!(
        "wrote {} frames ({}x{}, seed {}) to {} in {:.1} s ({:.0} frames/min, {} threads)",
        cfg.count,
        cfg.width,
        cfg.height,
        cfg.seed,
        a.out.display(),
        secs,
        cfg.count as f64 / secs.max(1e-9) * 60.0,
        jobs
    );
    Ok(())
}
