//! Opening a dataset by name: each reader lists its samples up front (so a wrong root fails
//! before any work) and loads one sample at a time.

use std::path::Path;

use didsee_proto::DepthRange;

use super::{clearpose, dreds, synthetic, transcg, Sample};
use crate::LabError;

/// The names `--dataset` accepts.
pub const DATASETS: &str = "transcg, clearpose, dreds, std, synthetic";

/// Reader options from the command line; each reader rejects those it has no use for.
#[derive(Debug, Clone, Default)]
pub struct OpenOptions {
    /// Dataset-specific split name (`None` = the reader's default, normally its test split).
    pub split: Option<String>,
    /// TransCG only: `d435`, `l515` or `both` (default).
    pub camera: Option<String>,
}

pub trait Dataset {
    /// Lower-case dataset name, as `--dataset` spells it.
    fn name(&self) -> &'static str;
    /// The split (or folder) being read, for the report.
    fn split(&self) -> String;
    /// The paper's depth range for this dataset: the backend works in it, GT outside is invalid.
    fn range(&self) -> DepthRange;
    /// The resolution the dataset's usual protocol evaluates at (TransCG: 320x240).
    fn protocol_size(&self) -> Option<(usize, usize)> {
        None
    }
    fn has_class_map(&self) -> bool;
    /// Caveats the report repeats (defaults used in place of data that could not be read).
    fn notes(&self) -> Vec<String> {
        Vec::new()
    }
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    fn load(&self, index: usize) -> Result<Sample, LabError>;
}

pub fn open(name: &str, root: &Path, opts: &OpenOptions) -> Result<Box<dyn Dataset>, LabError> {
    if opts.camera.is_some() && !name.eq_ignore_ascii_case("transcg") {
        return Err(LabError::Options(format!(
            "--camera is a TransCG option (d435, l515, both); {name} has one camera"
        )));
    }
    if !root.is_dir() {
        return Err(LabError::Missing {
            path: root.to_path_buf(),
            what: format!("{name} dataset root folder"),
        });
    }
    Ok(match name.to_ascii_lowercase().as_str() {
        "transcg" => Box::new(transcg::TransCg::open(root, opts)?),
        "clearpose" => Box::new(clearpose::ClearPose::open(root, opts)?),
        "dreds" => Box::new(dreds::Dreds::open(root, dreds::Variant::Dreds, opts)?),
        "std" => Box::new(dreds::Dreds::open(root, dreds::Variant::Std, opts)?),
        "synthetic" => Box::new(synthetic::Synthetic::open(root, opts)?),
        _ => {
            return Err(LabError::Options(format!(
                "--dataset {name}: expected one of {DATASETS}"
            )))
        }
    })
}

/// The split names a reader accepts, for its error message.
pub(crate) fn bad_split(dataset: &str, split: &str, allowed: &str) -> LabError {
    LabError::Options(format!("--split {split}: {dataset} splits are {allowed}"))
}
