//! Training: the data ([`data`]), the loop the trainers share ([`run`]), and the trainers: the
//! UNet with the paper's recipe ([`unet`]), the small autoencoder ([`vae`]) and the class
//! refiner ([`refiner`]); and the mean of a run's checkpoints ([`average`]).

pub mod average;
pub mod data;
pub mod refiner;
pub mod run;
pub mod unet;
pub mod vae;

use std::path::PathBuf;

pub use data::{check_crop, TrainingSet};

use crate::LabError;

/// What both trainers take: data, output folder, and the loop's settings.
#[derive(Debug, Clone)]
pub struct LoopConfig {
    /// Dataset root and layout (see [`crate::data::open`]).
    pub data: PathBuf,
    pub dataset: String,
    /// Checkpoints, latest.json, train_log.jsonl and the final model/.
    pub out: PathBuf,
    /// Optimiser steps in total (a resumed run continues up to this count).
    pub steps: u64,
    /// Crops per micro-batch.
    pub batch: usize,
    /// Micro-batches whose gradients are averaged into one optimiser step.
    pub accumulate: usize,
    /// Random crop (width, height) in pixels, multiples of 64.
    pub crop: (usize, usize),
    pub lr: f64,
    pub weight_decay: f64,
    pub checkpoint_every: u64,
    pub keep_checkpoints: usize,
    /// Seed of the crop, flip and frame choices.
    pub seed: u64,
    /// Use only the first N frames of the data.
    pub limit: Option<usize>,
    /// Continue the run in `out` from its latest checkpoint.
    pub resume: bool,
}

impl LoopConfig {
    /// AdamW over `vars` with this run's learning rate and weight decay.
    pub fn optimiser(
        &self,
        vars: &[(String, candle_core::Var)],
    ) -> Result<didsee_model::train::optim::AdamW, LabError> {
        let config = didsee_model::train::optim::AdamWConfig {
            lr: self.lr,
            weight_decay: self.weight_decay,
            ..Default::default()
        };
        Ok(didsee_model::train::optim::AdamW::new(
            vars.to_vec(),
            config,
        )?)
    }

    pub fn check(&self) -> Result<(), LabError> {
        if self.steps == 0
            || self.batch == 0
            || self.accumulate == 0
            || self.checkpoint_every == 0
            || self.keep_checkpoints == 0
        {
            return Err(LabError::Options(
                "--steps, --batch, --accumulate, --checkpoint-every and --keep-checkpoints must be at least 1".into(),
            ));
        }
        std::fs::create_dir_all(&self.out)
            .map_err(|e| LabError::write(&self.out, format!("--out: {e}")))
    }
}
