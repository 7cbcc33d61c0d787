//! Fusion with the ground-truth class map in place of the model's: what a perfect class map
//! would give the fused output, for several `see_through_m` settings (FusionSettings). The
//! network's own depth (`didsee:model`) is computed once per frame and fused each way.
//!
//!     cargo run --release -p didsee-lab --example oracle_fusion -- DATA [N] [MODEL_DIR]
//!
//! DATA is a `didsee synth` folder; MODEL_DIR defaults to the embedded model.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use didsee_backends::fusion::{fuse, is_untrusted_class, FusionSettings};
use didsee_backends::BackendOutput;
use didsee_lab::data as datasets;
use didsee_lab::eval::metrics::{image_metrics, masks, DepthMetrics};
use didsee_lab::eval::predict::in_process;

/// Mean over images of RMSE, as `didsee eval` reports it.
#[derive(Default)]
struct Mean {
    sum: f64,
    images: usize,
}

impl Mean {
    fn add(&mut self, m: Option<DepthMetrics>) {
        if let Some(m) = m {
            self.sum += m.rmse_m;
            self.images += 1;
        }
    }
    fn value(&self) -> f64 {
        self.sum / self.images.max(1) as f64
    }
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(data) = args.first().map(PathBuf::from) else {
        bail!("usage: oracle_fusion DATA [N] [MODEL_DIR]");
    };
    let limit: usize = match args.get(1) {
        Some(n) => n
            .parse()
            .with_context(|| format!("N {n:?}: a frame count"))?,
        None => 50,
    };
    let model_dir = args.get(2).map(PathBuf::from);
    let mut network = in_process(
        "didsee:model",
        model_dir.as_deref(),
        None,
        None,
        None,
        FusionSettings::default(),
    )?;
    let dataset = datasets::open("synthetic", &data, &datasets::OpenOptions::default())?;
    let range = dataset.range();
    let mut rules: Vec<(String, FusionSettings)> = Vec::new();
    for (fade_px, min_ring_pixels) in [(0, 8), (2, 8), (4, 8), (0, usize::MAX)] {
        for t in [None, FusionSettings::default().see_through_m] {
            let align = if min_ring_pixels == usize::MAX {
                "no offset".to_string()
            } else {
                format!("offset fading over {fade_px} px")
            };
            let see = t.map_or("off".to_string(), |m| format!("{m} m at 1 m"));
            let name = format!("{align}, see-through {see}");
            // The ground-truth class map has sharp outlines: nothing to shrink.
            let settings = FusionSettings {
                see_through_m: t,
                fade_px,
                min_ring_pixels,
                erode_px: 0,
                ..FusionSettings::default()
            };
            rules.push((name, settings));
        }
    }
    let mut results: Vec<(Mean, Mean)> = rules.iter().map(|_| Default::default()).collect();
    // The same rules with no class map at all: only the sensor's holes take the network's depth.
    let mut holes_only: Vec<(Mean, Mean)> = rules.iter().map(|_| Default::default()).collect();
    let (mut model_all, mut model_object) = (Mean::default(), Mean::default());
    let mut out = BackendOutput::default();
    let (mut fused, mut source) = (Vec::new(), Vec::new());
    let n = limit.min(dataset.len());
    for index in 0..n {
        let sample = dataset.load(index)?;
        let Some(classes) = &sample.class_map else {
            bail!("{}: frame {index} has no class map", data.display());
        };
        let input_m: Vec<f32> = sample
            .raw_depth_m
            .iter()
            .map(|&d| if range.contains(d) { d } else { f32::NAN })
            .collect();
        network.predict(&sample, &input_m, range, false, &mut out)?;
        let (all, object) = masks(&sample.gt_depth_m, &sample.object_mask, None);
        model_all.add(image_metrics(&out.depth_m, &sample.gt_depth_m, &all));
        model_object.add(image_metrics(&out.depth_m, &sample.gt_depth_m, &object));
        let untrusted: Vec<bool> = classes.iter().map(|&c| is_untrusted_class(c)).collect();
        for (classes, means) in [(&untrusted[..], &mut results), (&[][..], &mut holes_only)] {
            for ((_, settings), (a, o)) in rules.iter().zip(means.iter_mut()) {
                fuse(
                    &input_m,
                    &out.depth_m,
                    classes,
                    sample.width,
                    settings,
                    &mut fused,
                    &mut source,
                );
                a.add(image_metrics(&fused, &sample.gt_depth_m, &all));
                o.add(image_metrics(&fused, &sample.gt_depth_m, &object));
            }
        }
    }
    println!(
        "{n} frames of {}; RMSE (m), mean over images",
        data.display()
    );
    println!("| output | all pixels | objects |\n|---|---|---|");
    println!(
        "| network alone | {:.4} | {:.4} |",
        model_all.value(),
        model_object.value()
    );
    for ((name, _), (a, o)) in rules.iter().zip(&results) {
        println!(
            "| fused, GT class map, {name} | {:.4} | {:.4} |",
            a.value(),
            o.value()
        );
    }
    for ((name, _), (a, o)) in rules.iter().zip(&holes_only) {
        println!(
            "| fused, holes only, {name} | {:.4} | {:.4} |",
            a.value(),
            o.value()
        );
    }
    Ok(())
}
