//! Where the fused output's object error comes from, and what other fusion settings would
//! give: the network runs once per frame (depth and class map), then each setting is applied
//! to the cached outputs, with the model's class map and with the ground-truth one (what a
//! perfect class map would give). Choose settings on a validation folder, never on the
//! held-out one.
//!
//!     cargo run --release -p didsee-lab --example fusion_study -- DATA [N] [MODEL_DIR]

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use didsee_backends::fusion::{fuse, is_untrusted_class, FusionSettings};
use didsee_backends::BackendOutput;
use didsee_lab::data as datasets;
use didsee_lab::eval::metrics::{image_metrics, masks, EmptyMask, MeanMetrics};
use didsee_lab::eval::predict::in_process;

/// The mean over images of RMSE, as `didsee eval` reports it (images with an empty mask are
/// left out, as there).
fn rmse(m: &MeanMetrics) -> f64 {
    m.mean().map_or(0.0, |m| m.rmse_m)
}

struct Frame {
    width: usize,
    input_m: Vec<f32>,
    gt_m: Vec<f32>,
    all: Vec<bool>,
    object: Vec<bool>,
    model_m: Vec<f32>,
    predicted: Vec<bool>,
    truth: Vec<bool>,
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(data) = args.first().map(PathBuf::from) else {
        bail!("usage: fusion_study DATA [N] [MODEL_DIR]");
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
    let n = limit.min(dataset.len());
    let mut frames = Vec::with_capacity(n);
    let mut out = BackendOutput::default();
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
        network.predict(&sample, &input_m, range, true, &mut out)?;
        let (all, object) = masks(&sample.gt_depth_m, &sample.object_mask, None);
        frames.push(Frame {
            width: sample.width,
            input_m,
            gt_m: sample.gt_depth_m.clone(),
            all,
            object,
            model_m: out.depth_m.clone(),
            predicted: out
                .class_map
                .iter()
                .map(|&c| is_untrusted_class(c))
                .collect(),
            truth: classes.iter().map(|&c| is_untrusted_class(c)).collect(),
        });
    }

    // Where the default fusion's object error lies (sums of squared error over all frames).
    let defaults = FusionSettings::default();
    let (mut fused, mut source) = (Vec::new(), Vec::new());
    let mut parts = [(0u64, 0.0f64, 0.0f64); 4];
    let names = [
        "object, sensor kept, class map says trusted",
        "object, sensor kept, see-through test",
        "object, network, sensor had depth",
        "object, network, sensor hole",
    ];
    for f in &frames {
        fuse(
            &f.input_m,
            &f.model_m,
            &f.predicted,
            f.width,
            &defaults,
            &mut fused,
            &mut source,
        );
        for i in 0..f.gt_m.len() {
            if !f.object[i] {
                continue;
            }
            let k = match (source[i], f.input_m[i].is_finite(), f.predicted[i]) {
                (0, _, false) => 0,
                (0, _, true) => 1,
                (_, true, _) => 2,
                _ => 3,
            };
            let e_fused = f64::from(fused[i] - f.gt_m[i]).powi(2);
            let e_model = f64::from(f.model_m[i] - f.gt_m[i]).powi(2);
            parts[k].0 += 1;
            parts[k].1 += e_fused;
            parts[k].2 += e_model;
        }
    }
    println!("{n} frames of {}", data.display());
    println!("| object pixels | count | RMSE fused | RMSE network alone |\n|---|---|---|---|");
    for (name, (c, ef, em)) in names.iter().zip(parts) {
        let c1 = c.max(1) as f64;
        println!(
            "| {name} | {c} | {:.4} | {:.4} |",
            (ef / c1).sqrt(),
            (em / c1).sqrt()
        );
    }

    let mut variants: Vec<(String, FusionSettings)> = vec![("defaults".into(), defaults)];
    for fade_px in [2, 4] {
        variants.push((
            format!("fade over {fade_px} px"),
            FusionSettings {
                fade_px,
                ..defaults
            },
        ));
    }
    variants.push((
        "no frame offset".into(),
        FusionSettings {
            frame_offset: false,
            ..defaults
        },
    ));
    variants.push((
        "no offset at all".into(),
        FusionSettings {
            min_ring_pixels: usize::MAX,
            ..defaults
        },
    ));
    for see in [None, Some(0.01), Some(0.04)] {
        let name = see.map_or("see-through off".to_string(), |m| {
            format!("see-through {m} m")
        });
        variants.push((
            name,
            FusionSettings {
                see_through_m: see,
                ..defaults
            },
        ));
    }
    println!("\n| variant | all, model's classes | objects | all, GT classes | objects |");
    println!("|---|---|---|---|---|");
    let mut model_alone = (MeanMetrics::default(), MeanMetrics::default());
    for f in &frames {
        let (all, object) = &mut model_alone;
        all.add(image_metrics(&f.model_m, &f.gt_m, &f.all), EmptyMask::Skip);
        object.add(
            image_metrics(&f.model_m, &f.gt_m, &f.object),
            EmptyMask::Skip,
        );
    }
    println!(
        "| network alone | {:.4} | {:.4} | | |",
        rmse(&model_alone.0),
        rmse(&model_alone.1)
    );
    for (name, settings) in &variants {
        let mut means = [MeanMetrics::default(); 4];
        for f in &frames {
            for (k, classes) in [&f.predicted, &f.truth].into_iter().enumerate() {
                fuse(
                    &f.input_m,
                    &f.model_m,
                    classes,
                    f.width,
                    settings,
                    &mut fused,
                    &mut source,
                );
                means[2 * k].add(image_metrics(&fused, &f.gt_m, &f.all), EmptyMask::Skip);
                means[2 * k + 1].add(image_metrics(&fused, &f.gt_m, &f.object), EmptyMask::Skip);
            }
        }
        println!(
            "| {name} | {:.4} | {:.4} | {:.4} | {:.4} |",
            rmse(&means[0]),
            rmse(&means[1]),
            rmse(&means[2]),
            rmse(&means[3])
        );
    }
    Ok(())
}
