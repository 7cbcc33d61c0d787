//! How well a model's autoencoder alone reproduces ground-truth depth: every frame's GT depth
//! is normalised by the range, encoded, decoded and compared with itself. This is the floor
//! under the model's accuracy (the UNet's prediction goes through the same decoder), reported
//! on the object mask and on all pixels with valid GT. The same for the class map: each frame's
//! GT class map as a palette image, encoded, decoded and read back by nearest palette colour,
//! with the per-class IoU that is the ceiling of the model's class map. The depth error is
//! also split into the outer 8-pixel band of the image and the interior.
//!
//!     cargo run --release -p didsee-lab --example vae_round_trip -- DATA [N] [MODEL_DIR]
//!
//! DATA is a `didsee synth` folder; MODEL_DIR defaults to the embedded model.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};
use didsee_lab::data as datasets;
use didsee_lab::eval::metrics::ClassMetrics;
use didsee_model::folder::ModelSource;
use didsee_model::pipeline::{DidSee, LoadOptions};

#[derive(Default)]
struct Errors {
    sq: f64,
    abs: f64,
    n: f64,
}

impl Errors {
    fn add(&mut self, e: f64) {
        self.sq += e * e;
        self.abs += e.abs();
        self.n += 1.0;
    }
    fn line(&self, what: &str) -> String {
        let n = self.n.max(1.0);
        format!(
            "{what}: RMSE {:.4} m, MAE {:.4} m over {} px",
            (self.sq / n).sqrt(),
            self.abs / n,
            self.n
        )
    }
}

/// Images encoded and decoded as the pipeline does: padded as the model's `didsee.json` says
/// (context border, size multiple), cropped back after.
fn round_trip(model: &DidSee, images: &Tensor) -> Result<Tensor> {
    let (padded, placement) = model.pad_frames(images)?;
    Ok(placement.crop(&model.decode(&model.encode(&padded)?)?)?)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(data) = args.first().map(PathBuf::from) else {
        bail!("usage: vae_round_trip DATA [N] [MODEL_DIR]");
    };
    let limit: usize = match args.get(1) {
        Some(n) => n
            .parse()
            .with_context(|| format!("N {n:?}: a frame count"))?,
        None => 40,
    };
    let dev = Device::Cpu;
    let opts = LoadOptions::default();
    let model = match args.get(2) {
        Some(dir) => DidSee::load_from(ModelSource::Dir(dir.as_ref()), &dev, &opts, None)?,
        None => DidSee::load_from(didsee_backends::embedded::source(), &dev, &opts, None)?,
    };
    let [lo, hi] = model.config.default_range_m;
    let dataset = datasets::open("synthetic", &data, &datasets::OpenOptions::default())?;
    let (mut object, mut all) = (Errors::default(), Errors::default());
    // The outer 8-pixel band of the image against the interior: whether the autoencoder
    // alone accounts for the model's larger error along the borders.
    let (mut band, mut interior) = (Errors::default(), Errors::default());
    let palette = model.config.palette.clone();
    let mut classes = ClassMetrics::new(palette.len());
    // Mean decoded colour (in [-1, 1]) and pixel count per true class: tells a washed-out
    // decoder (object colours pulled toward black) from one that confuses colours.
    let mut colour_sums = vec![[0f64; 4]; palette.len()];
    for i in 0..limit.min(dataset.len()) {
        let s = dataset.load(i)?;
        let valid = |d: f32| d.is_finite() && (lo..=hi).contains(&d);
        let plane: Vec<f32> = s
            .gt_depth_m
            .iter()
            .map(|&d| {
                if valid(d) {
                    2.0 * (d - lo) / (hi - lo) - 1.0
                } else {
                    0.0
                }
            })
            .collect();
        let image = Tensor::from_vec(plane.repeat(3), (1, 3, s.height, s.width), &dev)?;
        let decoded = round_trip(&model, &image)?.mean_keepdim(1)?;
        let out = decoded.flatten_all()?.to_vec1::<f32>()?;
        let in_band = |i: usize| {
            let (x, y) = (i % s.width, i / s.width);
            x < 8 || y < 8 || x + 8 >= s.width || y + 8 >= s.height
        };
        for (i, ((&gt, &v), &on_object)) in s
            .gt_depth_m
            .iter()
            .zip(&out)
            .zip(&s.object_mask)
            .enumerate()
        {
            if !valid(gt) {
                continue;
            }
            let e = f64::from((v.clamp(-1.0, 1.0) + 1.0) / 2.0 * (hi - lo) + lo - gt);
            all.add(e);
            if in_band(i) {
                band.add(e);
            } else {
                interior.add(e);
            }
            if on_object {
                object.add(e);
            }
        }
        if let Some(truth) = &s.class_map {
            let pixels = s.width * s.height;
            let mut chw = vec![0f32; 3 * pixels];
            for (i, &c) in truth.iter().enumerate() {
                let colour = palette.get(c as usize).copied().unwrap_or([0, 0, 0]);
                for (j, v) in colour.iter().enumerate() {
                    chw[j * pixels + i] = f32::from(*v) / 255.0 * 2.0 - 1.0;
                }
            }
            let image = Tensor::from_vec(chw, (1, 3, s.height, s.width), &dev)?;
            let decoded = round_trip(&model, &image)?.flatten_all()?;
            let decoded = decoded.to_vec1::<f32>()?;
            for (i, &c) in truth.iter().enumerate() {
                if let Some(sum) = colour_sums.get_mut(c as usize) {
                    for j in 0..3 {
                        sum[j] += f64::from(decoded[j * pixels + i]);
                    }
                    sum[3] += 1.0;
                }
            }
            let predicted = model.nearest_palette(&decoded, pixels);
            classes.add(&predicted, truth);
        }
    }
    println!("{}", object.line("object pixels"));
    let names = datasets::CLASS_NAMES;
    for (k, iou) in classes.iou().iter().enumerate() {
        let name = names.get(k).copied().unwrap_or("?");
        match iou {
            Some(v) => {
                let [r, g, b, n] = colour_sums[k];
                let n = n.max(1.0);
                println!(
                    "palette round trip IoU {name}: {v:.3} (mean decoded colour {:.2} {:.2} {:.2} over {n} px)",
                    r / n,
                    g / n,
                    b / n
                )
            }
            None => println!("palette round trip IoU {name}: no pixels"),
        }
    }
    println!("{}", all.line("all valid-GT pixels"));
    println!("{}", band.line("outer 8-pixel band"));
    println!("{}", interior.line("interior"));
    Ok(())
}
