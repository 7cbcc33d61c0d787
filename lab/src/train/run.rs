//! What both training loops share: the output folder's checkpoints and their index, the
//! JSON-lines log, the progress bar, the seeded per-step generator, and the loop itself
//! ([`train_loop`]: resume point, gradient accumulation, optimiser step, log, checkpoint).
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

use candle_core::backprop::GradStore;
use didsee_model::train::accumulate;
use didsee_model::train::optim::AdamW;
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

use super::LoopConfig;
use crate::error::PathContext;
use crate::synth::rng::Rng;
use crate::LabError;

type Result<T> = std::result::Result<T, LabError>;

fn malformed(path: &Path, e: impl std::fmt::Display) -> LabError {
    LabError::malformed(path, format!("malformed: {e}"))
}

fn json_text(path: &Path, v: &impl Serialize) -> Result<String> {
    serde_json::to_string_pretty(v).map_err(|e| LabError::write(path, e))
}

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
    let text = std::fs::read_to_string(&index).at(&index)?;
    let l: Latest = serde_json::from_str(&text).map_err(|e| malformed(&index, e))?;
    let dir = out.join(&l.checkpoint);
    let state_path = dir.join("trainer_state.json");
    let text = std::fs::read_to_string(&state_path).at(&state_path)?;
    let state: TrainerState = serde_json::from_str(&text).map_err(|e| malformed(&state_path, e))?;
    Ok(Some((dir, state)))
}

/// Where a run starts: the latest checkpoint of `out` with `--resume`, or `None` for a fresh
/// start. A resume without a checkpoint, or a fresh start over an existing run, is refused
/// (two runs must not mix their checkpoints and logs).
pub fn resume_point(out: &Path, resume: bool) -> Result<Option<(PathBuf, TrainerState)>> {
    match (resume, latest(out)?) {
        (true, Some(found)) => Ok(Some(found)),
        (true, None) => Err(LabError::Options(format!(
            "--resume: {} holds no checkpoint (latest.json); start without --resume",
            out.display()
        ))),
        (false, Some(_)) => Err(LabError::Options(format!(
            "--out {} already holds a training run; pass --resume to continue it, or choose another --out",
            out.display()
        ))),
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
        std::fs::remove_dir_all(&tmp).at(&tmp)?;
    }
    std::fs::create_dir_all(&tmp).at(&tmp)?;
    write(&tmp)?;
    let state_path = tmp.join("trainer_state.json");
    std::fs::write(&state_path, json_text(&state_path, state)?).at(&state_path)?;
    let dir = out.join(&name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).at(&dir)?;
    }
    std::fs::rename(&tmp, &dir).at(&dir)?;
    let index_tmp = out.join(".latest.json.partial");
    let latest = Latest {
        checkpoint: name,
        step: state.step,
    };
    std::fs::write(&index_tmp, json_text(&index_tmp, &latest)?).at(&index_tmp)?;
    std::fs::rename(&index_tmp, out.join("latest.json")).at(out)?;
    let mut old: Vec<PathBuf> = std::fs::read_dir(out)
        .at(out)?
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
        std::fs::remove_dir_all(&p).at(&p)?;
    }
    Ok(dir)
}

/// The JSON-lines training log, appended to across resumes.
pub struct TrainLog(File, PathBuf);

impl TrainLog {
    pub fn open(out: &Path) -> Result<Self> {
        let path = out.join("train_log.jsonl");
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .at(&path)?;
        Ok(Self(file, path))
    }

    pub fn write(&mut self, entry: &serde_json::Value) -> Result<()> {
        writeln!(self.0, "{entry}").at(&self.1)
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
    std::fs::create_dir_all(to).at(to)?;
    for e in std::fs::read_dir(from).at(from)? {
        let e = e.at(from)?;
        let name = e.file_name();
        if skip.iter().any(|s| name == *s) {
            continue;
        }
        let p = e.path();
        if p.is_dir() {
            copy_model_folder(&p, &to.join(&name), &[])?;
        } else if name == "scheduler_config.json" {
            // Written complete, so diffusers reads it as this project does.
            let text = std::fs::read_to_string(&p).at(&p)?;
            let value: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| LabError::malformed(&p, e.to_string()))?;
            let full = didsee_model::config::SchedulerConfig::completed_json(&value)?;
            let text = serde_json::to_string_pretty(&full)
                .map_err(|e| LabError::malformed(&p, e.to_string()))?;
            let dest = to.join(&name);
            std::fs::write(&dest, text).map_err(|e| LabError::write(&dest, e))?;
        } else {
            std::fs::copy(&p, to.join(&name)).at(&p)?;
        }
    }
    Ok(())
}

/// One optimiser step's micro-batch: its gradients and its losses (already in the log's units).
pub struct MicroBatch {
    pub grads: GradStore,
    /// Named losses, averaged over the step's micro-batches into the log entry.
    pub losses: Vec<(&'static str, f64)>,
}

/// What a model contributes to [`train_loop`].
pub trait TrainTask {
    /// Runs one micro-batch forward and backward.
    fn micro_batch(&mut self, rng: &mut Rng) -> Result<MicroBatch>;
    /// The progress bar's message for a step's averaged losses.
    fn message(&self, losses: &[(&'static str, f64)]) -> String;
    /// Writes everything of a checkpoint but `trainer_state.json` into `dir`, the optimiser's
    /// state included.
    fn save_checkpoint(&mut self, dir: &Path, optimiser: &AdamW) -> Result<()>;
    /// Called after a checkpoint was written and indexed in `dir`.
    fn checkpoint_written(&mut self, _dir: &Path) {}
}

/// The loop both trainers share: from `state` up to `cfg.steps` optimiser steps, each the mean
/// of `cfg.accumulate` micro-batches drawn from the step's own generator; one log line per
/// step, a checkpoint every `cfg.checkpoint_every` steps and at the last.
pub fn train_loop(
    cfg: &LoopConfig,
    task: &mut impl TrainTask,
    optimiser: &mut AdamW,
    state: &mut TrainerState,
    vars: &[(String, candle_core::Var)],
    what: &str,
) -> Result<()> {
    let mut log = TrainLog::open(&cfg.out)?;
    let pb = progress(cfg.steps, state.step, what, "steps");
    let scale = 1.0 / cfg.accumulate as f64;
    while state.step < cfg.steps {
        let t = std::time::Instant::now();
        let mut rng = step_rng(state.seed, state.step);
        let mut grads = None;
        let mut losses: Vec<(&'static str, f64)> = Vec::new();
        for _ in 0..cfg.accumulate {
            let m = task.micro_batch(&mut rng)?;
            accumulate(&mut grads, m.grads, vars, scale)?;
            if losses.is_empty() {
                losses = m.losses.iter().map(|&(k, _)| (k, 0.0)).collect();
            }
            for ((_, sum), (_, v)) in losses.iter_mut().zip(&m.losses) {
                *sum += v * scale;
            }
        }
        if let Some(g) = &grads {
            optimiser.update(g)?;
        }
        state.step += 1;
        let secs = t.elapsed().as_secs_f64();
        state.elapsed_s += secs;
        let mut entry = serde_json::Map::new();
        entry.insert("step".into(), state.step.into());
        for &(k, v) in &losses {
            entry.insert(k.into(), v.into());
        }
        entry.insert("lr".into(), cfg.lr.into());
        entry.insert("step_s".into(), secs.into());
        entry.insert("elapsed_s".into(), state.elapsed_s.into());
        log.write(&serde_json::Value::Object(entry))?;
        pb.set_position(state.step);
        pb.set_message(task.message(&losses));
        if state.step.is_multiple_of(cfg.checkpoint_every) || state.step == cfg.steps {
            let written = save_checkpoint(&cfg.out, state, cfg.keep_checkpoints, |dir| {
                task.save_checkpoint(dir, optimiser)
            })?;
            task.checkpoint_written(&written);
        }
    }
    pb.finish();
    Ok(())
}
