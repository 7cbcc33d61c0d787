//! What both training commands share: the output folder's checkpoints and their index, the
//! JSON-lines log, the progress bar, and the seeded per-step generator.
//!
//! ```text
//! OUT/train_log.jsonl            one JSON object per optimiser step
//! OUT/checkpoint-NNNNNNN/        a complete model folder (loadable by the daemon) plus
//!     trainer_state.json, optimizer.safetensors
//! OUT/latest.json                {"checkpoint": "checkpoint-NNNNNNN", "step": N}
//! ```

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use didsee_service::synth::rng::Rng;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainerState {
    /// Optimiser steps taken.
    pub step: u64,
    pub seed: u64,
    /// Seconds of training so far, over every run that resumed this one.
    pub elapsed_s: f64,
}

#[derive(Debug, Serialize, Deserialize)]
struct Latest {
    checkpoint: String,
    step: u64,
}

/// The batch generator of step `step`: a pure function of (seed, step), so a resumed run
/// draws exactly the batches the uninterrupted run would have.
pub fn step_rng(seed: u64, step: u64) -> Rng {
    Rng::for_frame(seed ^ 0x7472_6169_6e00_0000, step)
}

/// The newest complete checkpoint of `out`, if any.
pub fn latest(out: &Path) -> Result<Option<(PathBuf, TrainerState)>> {
    let index = out.join("latest.json");
    if !index.exists() {
        return Ok(None);
    }
    let text = std::fs::read_to_string(&index).with_context(|| format!("{}", index.display()))?;
    let l: Latest =
        serde_json::from_str(&text).with_context(|| format!("{}: malformed", index.display()))?;
    let dir = out.join(&l.checkpoint);
    let state_path = dir.join("trainer_state.json");
    let text = std::fs::read_to_string(&state_path)
        .with_context(|| format!("{}", state_path.display()))?;
    let state: TrainerState = serde_json::from_str(&text)
        .with_context(|| format!("{}: malformed", state_path.display()))?;
    Ok(Some((dir, state)))
}

/// Where a run starts: the latest checkpoint of `out` with `--resume`, or `None` for a fresh
/// start. A resume without a checkpoint, or a fresh start over an existing run, is refused
/// (two runs must not mix their checkpoints and logs).
pub fn resume_point(out: &Path, resume: bool) -> Result<Option<(PathBuf, TrainerState)>> {
    match (resume, latest(out)?) {
        (true, Some(found)) => Ok(Some(found)),
        (true, None) => bail!(
            "--resume: {} holds no checkpoint (latest.json); start without --resume",
            out.display()
        ),
        (false, Some(_)) => bail!(
            "--out {} already holds a training run; pass --resume to continue it, or choose another --out",
            out.display()
        ),
        (false, None) => Ok(None),
    }
}

/// Writes a checkpoint with `write` into a temporary folder, renames it into place, points
/// `latest.json` at it and prunes all but the newest `keep`: a crash at any moment leaves the
/// previous checkpoint intact and indexed.
pub fn save_checkpoint(
    out: &Path,
    state: &TrainerState,
    keep: usize,
    write: impl FnOnce(&Path) -> Result<()>,
) -> Result<PathBuf> {
    let name = format!("checkpoint-{:07}", state.step);
    let tmp = out.join(format!(".{name}.partial"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("{}", tmp.display()))?;
    }
    std::fs::create_dir_all(&tmp).with_context(|| format!("{}", tmp.display()))?;
    write(&tmp)?;
    std::fs::write(
        tmp.join("trainer_state.json"),
        serde_json::to_string_pretty(state)?,
    )?;
    let dir = out.join(&name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    std::fs::rename(&tmp, &dir).with_context(|| format!("{}", dir.display()))?;
    let index_tmp = out.join(".latest.json.partial");
    std::fs::write(
        &index_tmp,
        serde_json::to_string(&Latest {
            checkpoint: name,
            step: state.step,
        })?,
    )?;
    std::fs::rename(&index_tmp, out.join("latest.json"))?;
    let mut old: Vec<PathBuf> = std::fs::read_dir(out)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("checkpoint-"))
        })
        .collect();
    old.sort();
    // The one just written always stays.
    let excess = old.len().saturating_sub(keep.max(1));
    for p in old.into_iter().take(excess) {
        std::fs::remove_dir_all(&p).with_context(|| format!("{}", p.display()))?;
    }
    Ok(dir)
}

/// The JSON-lines training log, appended to across resumes.
pub struct TrainLog(File);

impl TrainLog {
    pub fn open(out: &Path) -> Result<Self> {
        let path = out.join("train_log.jsonl");
        Ok(Self(
            OpenOptions::new()
                .create(true)
                .append(true)
                .open(&path)
                .with_context(|| format!("{}", path.display()))?,
        ))
    }

    pub fn write(&mut self, entry: &serde_json::Value) -> Result<()> {
        writeln!(self.0, "{entry}")?;
        Ok(())
    }
}

pub fn progress(total: u64, done: u64, what: &str, unit: &str) -> ProgressBar {
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template(&format!(
            "{what} {{bar:30}} {{pos}}/{{len}} {unit} [{{elapsed_precise}} < {{eta_precise}}] {{msg}}"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_position(done);
    pb
}

/// Copies every file of `from` (recursively) into `to`, except the named top-level entries.
pub fn copy_model_folder(from: &Path, to: &Path, skip: &[&str]) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for e in std::fs::read_dir(from).with_context(|| format!("{}", from.display()))? {
        let e = e?;
        let name = e.file_name();
        if skip.iter().any(|s| name == *s) {
            continue;
        }
        let p = e.path();
        if p.is_dir() {
            copy_model_folder(&p, &to.join(&name), &[])?;
        } else {
            std::fs::copy(&p, to.join(&name)).with_context(|| format!("{}", p.display()))?;
        }
    }
    Ok(())
}
