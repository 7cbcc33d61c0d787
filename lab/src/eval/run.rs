//! The evaluation loop: every sample through every method, metrics per image, means per method.

use std::path::PathBuf;
use std::time::Instant;

use didsee_proto::DepthRange;

use super::metrics::{
    border_masks, image_metrics, masks, ClassMetrics, DepthMetrics, EmptyMask, MeanMetrics,
    BORDER_BAND_PX,
};
use super::predict::{Predictor, RAW_INPUT};
use super::visual;
use crate::data::{Dataset, CLASS_NAMES};
use crate::LabError;
use didsee_backends::BackendOutput;

/// How a run measures.
#[derive(Debug, Clone)]
pub struct Protocol {
    /// Nearest-neighbour resize of every sample before anything runs (TransCG: 320x240).
    pub resize: Option<(usize, usize)>,
    /// GT outside this window is invalid (the paper's per-dataset ranges).
    pub gt_range: Option<DepthRange>,
    pub empty_mask: EmptyMask,
}

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub protocol: Protocol,
    /// Evaluate only the first N samples.
    pub limit: Option<usize>,
    /// Side-by-side PNGs for this many samples (the first ones), per method.
    pub visuals: usize,
    pub out_dir: PathBuf,
}

/// One method's results over the run.
#[derive(Debug, Clone)]
pub struct MethodResult {
    pub name: String,
    /// Every pixel with valid GT.
    pub all: MeanMetrics,
    /// Valid-GT pixels inside the dataset's object mask.
    pub object: MeanMetrics,
    /// Valid-GT pixels within [`BORDER_BAND_PX`] of the image's edges, and the others (not
    /// in per_image.csv).
    pub border: MeanMetrics,
    pub interior: MeanMetrics,
    pub classes: Option<ClassMetrics>,
    /// Mean wall time per frame in this process (for a daemon: the round trip).
    pub mean_ms: f64,
    total_ms: f64,
}

impl MethodResult {
    fn new(name: &str) -> Self {
        Self {
            name: name.to_string(),
            all: MeanMetrics::default(),
            object: MeanMetrics::default(),
            border: MeanMetrics::default(),
            interior: MeanMetrics::default(),
            classes: None,
            mean_ms: 0.0,
            total_ms: 0.0,
        }
    }
}

/// One image, one method, one mask: a line of per_image.csv.
#[derive(Debug, Clone)]
pub struct ImageRow {
    pub index: usize,
    pub id: String,
    pub method: String,
    pub mask: &'static str,
    pub pixels: usize,
    /// `None` for an empty mask.
    pub metrics: Option<DepthMetrics>,
    pub ms: f64,
}

#[derive(Debug, Clone)]
pub struct EvalResult {
    pub dataset: String,
    pub split: String,
    pub root: PathBuf,
    pub samples: usize,
    pub samples_available: usize,
    /// The depth window the backends worked in (the paper's range for the dataset).
    pub backend_range: DepthRange,
    pub protocol: Protocol,
    pub class_names: Option<Vec<&'static str>>,
    pub notes: Vec<String>,
    /// The raw-input baseline first, then each method in command-line order.
    pub methods: Vec<MethodResult>,
    pub rows: Vec<ImageRow>,
    /// Side-by-side PNGs written, relative to the output folder.
    pub visuals: Vec<PathBuf>,
}

/// The per-sample data every method is scored against.
struct Scored<'a> {
    index: usize,
    id: &'a str,
    gt_m: &'a [f32],
    all: &'a [bool],
    object: &'a [bool],
    border: &'a [bool],
    interior: &'a [bool],
}

fn record(
    result: &mut MethodResult,
    rows: &mut Vec<ImageRow>,
    policy: EmptyMask,
    s: &Scored<'_>,
    pred_m: &[f32],
    ms: f64,
) {
    for (name, mask, mean) in [
        ("all", s.all, &mut result.all),
        ("object", s.object, &mut result.object),
    ] {
        let m = image_metrics(pred_m, s.gt_m, mask);
        mean.add(m, policy);
        rows.push(ImageRow {
            index: s.index,
            id: s.id.to_string(),
            method: result.name.clone(),
            mask: name,
            pixels: mask.iter().filter(|&&b| b).count(),
            metrics: m,
            ms,
        });
    }
    for (mask, mean) in [
        (s.border, &mut result.border),
        (s.interior, &mut result.interior),
    ] {
        mean.add(image_metrics(pred_m, s.gt_m, mask), policy);
    }
    result.total_ms += ms;
}

/// Runs every sample of `dataset` (up to `limit`) through the raw baseline and `methods`.
/// `progress(done, total)` is called after each sample.
pub fn evaluate(
    dataset: &dyn Dataset,
    methods: &mut [Box<dyn Predictor>],
    opts: &RunOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<EvalResult, LabError> {
    let total = opts.limit.map_or(dataset.len(), |l| l.min(dataset.len()));
    let range = dataset.range();
    let policy = opts.protocol.empty_mask;
    let mut results: Vec<MethodResult> = std::iter::once(RAW_INPUT)
        .chain(methods.iter().map(|m| m.name()))
        .map(MethodResult::new)
        .collect();
    let mut rows = Vec::new();
    let mut visuals = Vec::new();
    let mut out = BackendOutput::default();
    let want_classes = dataset.has_class_map();
    for index in 0..total {
        let mut sample = dataset.load(index)?;
        if let Some((w, h)) = opts.protocol.resize {
            sample = sample.resized(w, h);
        }
        let n = sample.width * sample.height;
        // What the daemon would hand a backend: raw depth, outside the range = missing.
        let input_m: Vec<f32> = sample
            .raw_depth_m
            .iter()
            .map(|&d| if range.contains(d) { d } else { f32::NAN })
            .collect();
        let (all, object) = masks(
            &sample.gt_depth_m,
            &sample.object_mask,
            opts.protocol.gt_range,
        );
        let (border, interior) = border_masks(&all, sample.width, sample.height, BORDER_BAND_PX);
        let scored = Scored {
            index,
            id: &sample.id,
            gt_m: &sample.gt_depth_m,
            all: &all,
            object: &object,
            border: &border,
            interior: &interior,
        };
        record(&mut results[0], &mut rows, policy, &scored, &input_m, 0.0);
        for (mi, method) in methods.iter_mut().enumerate() {
            let t = Instant::now();
            method.predict(&sample, &input_m, range, want_classes, &mut out)?;
            let ms = t.elapsed().as_secs_f64() * 1e3;
            if out.depth_m.len() != n {
                return Err(LabError::Predict {
                    method: method.name().to_string(),
                    reason: format!(
                        "{}: returned {} depth values for a {}x{} frame",
                        sample.id,
                        out.depth_m.len(),
                        sample.width,
                        sample.height
                    ),
                });
            }
            let result = &mut results[mi + 1];
            record(result, &mut rows, policy, &scored, &out.depth_m, ms);
            if let (Some(truth), true) = (&sample.class_map, out.class_map.len() == n) {
                result
                    .classes
                    .get_or_insert_with(|| ClassMetrics::new(CLASS_NAMES.len()))
                    .add(&out.class_map, truth);
            }
            if index < opts.visuals {
                let rel = visual::file_name(index, &sample.id, method.name());
                visual::side_by_side(
                    &opts.out_dir.join(&rel),
                    &sample,
                    &input_m,
                    &out.depth_m,
                    &out.source_map,
                    &all,
                    range,
                )?;
                visuals.push(rel);
            }
        }
        progress(index + 1, total);
    }
    for r in &mut results {
        r.mean_ms = if total > 0 {
            r.total_ms / total as f64
        } else {
            0.0
        };
    }
    Ok(EvalResult {
        dataset: dataset.name().to_string(),
        split: dataset.split(),
        root: PathBuf::new(),
        samples: total,
        samples_available: dataset.len(),
        backend_range: range,
        protocol: opts.protocol.clone(),
        class_names: want_classes.then(|| CLASS_NAMES.to_vec()),
        notes: dataset.notes(),
        methods: results,
        rows,
        visuals,
    })
}
