//! The `didsee` backend: the DidSee model behind the daemon's backend trait.
//!
//! Preprocessing is the paper's: holes filled with the nearest valid depth (the `fill`
//! backend's code), then the model's own normalisation into the depth range.

use std::time::Instant;

use candle_core::Device;
use didsee_model::folder::ModelSource;
use didsee_model::{DidSee, FrameInput, LoadOptions, Precision};
use didsee_proto::{ColorEncoding, DepthRange};
use tracing::{info, warn};

use crate::backend::{Backend, BackendError, BackendInput, BackendOutput};
use crate::embedded;
use crate::fill::fill_nearest_depth;
use crate::fusion::{fuse, is_untrusted_class, untrusted_surfaces, DepthSource, FusionSettings};
use crate::registry::BackendSpec;

pub struct ModelBackend {
    model: DidSee,
    name: String,
    fusion: FusionSettings,
}

/// The candle device of `--device`: `cpu` (the default), or `cuda` in a binary built with the
/// `cuda` feature.
pub fn device(name: Option<&str>) -> Result<Device, BackendError> {
    match name.unwrap_or("cpu") {
        "cpu" => Ok(Device::Cpu),
        "cuda" => {
            #[cfg(feature = "cuda")]
            {
                Device::new_cuda(0).map_err(|e| BackendError::Failed(format!("--device cuda: {e}")))
            }
            #[cfg(not(feature = "cuda"))]
            {
                Err(BackendError::Failed(
                    "--device cuda: this binary was built without the `cuda` feature \
                     (cargo build --release --features cuda, needs nvcc)"
                        .into(),
                ))
            }
        }
        other => Err(BackendError::Failed(format!(
            "--device {other}: allowed cpu, cuda"
        ))),
    }
}

/// The precision of `--dtype`: `f32` (the default) or `bf16`.
pub fn precision(name: Option<&str>) -> Result<Precision, BackendError> {
    let name = name.unwrap_or("f32");
    Precision::parse(name).ok_or_else(|| {
        BackendError::Failed(format!("--dtype {name}: allowed {}", Precision::NAMES))
    })
}

impl ModelBackend {
    /// The model of `--model DIR`, or the embedded default without it.
    pub fn load(spec: &BackendSpec) -> Result<Self, BackendError> {
        let zero_snr = match spec.schedule.as_deref() {
            None => None,
            Some("zero-snr") => Some(true),
            Some("original") => Some(false),
            Some(other) => {
                return Err(BackendError::Failed(format!(
                    "--schedule {other}: allowed original, zero-snr"
                )))
            }
        };
        let options = LoadOptions {
            steps: spec.steps,
            zero_snr,
            ..Default::default()
        };
        let t = Instant::now();
        let device = device(spec.device.as_deref())?;
        let precision = precision(spec.dtype.as_deref())?;
        let (source, name) = match &spec.model {
            Some(dir) => (ModelSource::Dir(dir), format!("didsee ({})", dir.display())),
            None => (
                embedded::source(),
                "didsee (embedded default model)".to_string(),
            ),
        };
        let mut model = DidSee::load_from(source, &device, &options, None)
            .map_err(|e| BackendError::Failed(format!("loading {name}: {e}")))?;
        model.set_precision(precision).map_err(|e| {
            BackendError::Failed(format!(
                "--dtype {}: {e}; allowed here: f32",
                precision.name()
            ))
        })?;
        info!(model = %name, dtype = precision.name(), secs = t.elapsed().as_secs_f32(), "model loaded");
        if model.class_refiner.is_some() && spec.fusion.class_margin != 0.0 {
            warn!(
                model = %name,
                class_margin = spec.fusion.class_margin,
                "--fusion-class-margin has no effect: this model's class refiner decides the classes (set class_bias in class_refiner/config.json instead)"
            );
        }
        Ok(Self {
            model,
            name,
            fusion: spec.fusion,
        })
    }

    pub fn model(&self) -> &DidSee {
        &self.model
    }
}

/// The depth the model sees for a raw sensor map in metres (NaN = missing): holes filled
/// with the nearest valid depth, as in the paper. Training prepares its inputs with this same
/// function, so the model is served exactly what it learned from.
pub fn model_input_depth(
    raw_m: &[f32],
    width: usize,
    height: usize,
    range: DepthRange,
) -> Vec<f32> {
    let mut depth_m = raw_m.to_vec();
    fill_nearest_depth(&mut depth_m, width, height);
    // No valid pixel at all: the far end of the range is the least harmful prior.
    for d in &mut depth_m {
        if !d.is_finite() {
            *d = range.max_m;
        }
    }
    depth_m
}

/// Which pixels of a raw map (NaN = missing) the sensor measured inside `range`: what the
/// `validity_channel` depth input carries. Training marks the same pixels (it drops depth
/// outside the model's range before filling), so a reading beyond the range counts as a hole.
pub fn measured_pixels(raw_m: &[f32], range: DepthRange) -> Vec<bool> {
    raw_m
        .iter()
        .map(|&d| d >= range.min_m && d <= range.max_m)
        .collect()
}

/// The range `auto` normalises with: the model's own training range when the frame's valid
/// depth (1st to 99th percentile) lies inside it, else that percentile span widened by 10 %
/// on each side (and at least 0.2 m wide), so that a frame outside the training range is not
/// clipped into it. Fewer than 1 % valid pixels: the training range.
pub fn auto_range(depth_m: &[f32], trained: DepthRange) -> DepthRange {
    let mut valid: Vec<f32> = depth_m.iter().copied().filter(|d| d.is_finite()).collect();
    if valid.len() * 100 < depth_m.len() || valid.is_empty() {
        return trained;
    }
    let at = |valid: &mut Vec<f32>, q: f64| {
        let k = ((valid.len() - 1) as f64 * q).round() as usize;
        *valid.select_nth_unstable_by(k, f32::total_cmp).1
    };
    let (p1, p99) = (at(&mut valid, 0.01), at(&mut valid, 0.99));
    if p1 >= trained.min_m && p99 <= trained.max_m {
        return trained;
    }
    let margin = ((p99 - p1) * 0.1).max(0.1);
    DepthRange {
        min_m: (p1 - margin).max(0.0),
        max_m: p99 + margin,
    }
}

/// Inputs the model takes: RGB order, holes filled, a range.
struct Prepared {
    rgb: Vec<u8>,
    depth_m: Vec<f32>,
    measured: Vec<bool>,
    range: DepthRange,
}

impl ModelBackend {
    fn prepare(&self, input: &BackendInput<'_>) -> Prepared {
        let rgb = match input.color_encoding {
            ColorEncoding::Rgb8 => input.color.to_vec(),
            ColorEncoding::Bgr8 => input
                .color
                .chunks_exact(3)
                .flat_map(|p| [p[2], p[1], p[0]])
                .collect(),
        };
        let [lo, hi] = self.model.config.default_range_m;
        let trained = DepthRange {
            min_m: lo,
            max_m: hi,
        };
        let range = input
            .range
            .unwrap_or_else(|| auto_range(input.depth_m, trained));
        let depth_m = model_input_depth(input.depth_m, input.width, input.height, range);
        Prepared {
            rgb,
            depth_m,
            measured: measured_pixels(input.depth_m, range),
            range,
        }
    }
}

impl Backend for ModelBackend {
    fn name(&self) -> &str {
        &self.name
    }

    fn estimate_peak_bytes(&self, width: usize, height: usize, frames: usize) -> Option<u64> {
        Some(self.model.estimate_peak_bytes(width, height, frames))
    }

    fn set_interrupt(&mut self, flag: std::sync::Arc<std::sync::atomic::AtomicBool>) {
        self.model
            .set_interrupt(didsee_model::Interrupt::from(flag));
    }

    fn complete(
        &mut self,
        input: &BackendInput<'_>,
        out: &mut BackendOutput,
    ) -> Result<(), BackendError> {
        self.complete_batch(std::slice::from_ref(input), std::slice::from_mut(out))
    }

    fn complete_batch(
        &mut self,
        inputs: &[BackendInput<'_>],
        outs: &mut [BackendOutput],
    ) -> Result<(), BackendError> {
        let t0 = Instant::now();
        let prepared: Vec<Prepared> = inputs.iter().map(|i| self.prepare(i)).collect();
        let frames: Vec<FrameInput<'_>> = inputs
            .iter()
            .zip(&prepared)
            .map(|(i, p)| FrameInput {
                width: i.width,
                height: i.height,
                rgb: &p.rgb,
                depth_m: &p.depth_m,
                measured: Some(&p.measured),
                range_m: [p.range.min_m, p.range.max_m],
            })
            .collect();
        let preprocess = t0.elapsed();
        // Fusion reads the class map to know where the sensor cannot be trusted.
        let want_semantic = inputs.iter().any(|i| i.want_semantic || !i.model_only);
        let t1 = Instant::now();
        let (results, _) = self
            .model
            .predict(&frames, want_semantic)
            .map_err(|e| BackendError::Failed(e.to_string()))?;
        let model = t1.elapsed();
        let num_classes = self.model.config.palette.len() as u32;
        for ((out, result), (input, p)) in outs
            .iter_mut()
            .zip(results)
            .zip(inputs.iter().zip(&prepared))
        {
            let class_map = result.class_map.unwrap_or_default();
            let refined = self.model.class_refiner.is_some();
            let untrusted = match &result.semantic_rgb {
                // The refiner's classes already decide; the margin is the palette readout's.
                Some(_) if refined => class_map.iter().map(|&c| is_untrusted_class(c)).collect(),
                Some(image) => {
                    untrusted_surfaces(image, &self.model.config.palette, self.fusion.class_margin)
                }
                None => class_map.iter().map(|&c| is_untrusted_class(c)).collect(),
            };
            if input.model_only {
                out.depth_m = result.depth_m;
                out.source_map
                    .resize(input.depth_m.len(), DepthSource::Model as u8);
            } else {
                fuse(
                    input.depth_m,
                    &result.depth_m,
                    &untrusted,
                    input.width,
                    &self.fusion,
                    &mut out.depth_m,
                    &mut out.source_map,
                );
            }
            if input.want_semantic && !class_map.is_empty() {
                out.class_map = class_map;
                out.num_classes = num_classes;
            }
            out.range = Some(p.range);
            // The batch shares its time: each request reports the whole call.
            out.preprocess = preprocess;
            out.model = model;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TRAINED: DepthRange = DepthRange {
        min_m: 0.3,
        max_m: 1.5,
    };

    /// The network's own depth for a frame whose every 7th pixel is a hole, once with the
    /// holes missing and once with them already holding the fill's depth, from the embedded
    /// weights with `depth_input` set to `layout`.
    fn with_and_without_holes(layout: &str) -> (Vec<f32>, Vec<f32>) {
        let dir = tempfile::tempdir().unwrap();
        embedded::export(dir.path()).unwrap();
        let path = dir.path().join("didsee.json");
        let mut config: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        config["depth_input"] = layout.into();
        std::fs::write(&path, config.to_string()).unwrap();
        let mut backend = ModelBackend::load(&BackendSpec {
            name: "didsee".into(),
            model: Some(dir.path().to_path_buf()),
            ..Default::default()
        })
        .unwrap();
        let (w, h) = (64, 48);
        let color: Vec<u8> = (0..w * h * 3).map(|i| (i * 37 % 251) as u8).collect();
        let raw: Vec<f32> = (0..w * h)
            .map(|i| {
                if i % 7 == 0 {
                    f32::NAN
                } else {
                    0.5 + (i % w) as f32 * 0.01
                }
            })
            .collect();
        let filled = model_input_depth(&raw, w, h, TRAINED);
        let mut run = |depth_m: &[f32]| {
            let input = BackendInput {
                width: w,
                height: h,
                color: &color,
                color_encoding: ColorEncoding::Rgb8,
                depth_m,
                range: Some(TRAINED),
                want_semantic: false,
                model_only: true,
            };
            let mut out = BackendOutput::default();
            backend.complete(&input, &mut out).unwrap();
            out.depth_m
        };
        (run(&raw), run(&filled))
    }

    #[test]
    fn dtype_takes_f32_or_bf16_where_the_cpu_has_it_and_names_the_flag_otherwise() {
        assert_eq!(precision(None).unwrap(), Precision::F32);
        let unknown = precision(Some("f16")).unwrap_err().to_string();
        assert!(
            unknown.contains("--dtype f16") && unknown.contains("f32, bf16"),
            "{unknown}"
        );
        let loaded = ModelBackend::load(&BackendSpec {
            name: "didsee".into(),
            dtype: Some("bf16".into()),
            ..Default::default()
        });
        match loaded {
            Ok(backend) => {
                assert!(didsee_model::bf16::native_bf16());
                assert_eq!(backend.model().precision(), Precision::Bf16);
            }
            Err(e) => {
                assert!(!didsee_model::bf16::native_bf16());
                let e = e.to_string();
                assert!(
                    e.contains("--dtype bf16") && e.contains("AVX512-BF16"),
                    "{e}"
                );
            }
        }
    }

    #[test]
    fn depth_outside_the_range_counts_as_a_hole_as_in_training() {
        let raw = [f32::NAN, 0.2, 0.3, 1.0, 1.5, 1.6, f32::INFINITY];
        assert_eq!(
            measured_pixels(&raw, TRAINED),
            [false, false, true, true, true, false, false]
        );
    }

    #[test]
    fn the_network_sees_the_holes_only_through_a_validity_channel() {
        let (holes, filled) = with_and_without_holes("replicated");
        assert_eq!(holes, filled, "replicated depth: the fill hides the holes");
        let (holes, filled) = with_and_without_holes("validity_channel");
        let moved = holes.iter().zip(&filled).filter(|(a, b)| a != b).count();
        assert!(
            moved > holes.len() / 2,
            "{moved} of {} pixels moved",
            holes.len()
        );
    }

    #[test]
    fn auto_range_keeps_the_training_range_for_frames_inside_it() {
        let d: Vec<f32> = (0..1000).map(|i| 0.4 + i as f32 * 1e-3).collect();
        assert_eq!(auto_range(&d, TRAINED), TRAINED);
    }

    #[test]
    fn auto_range_follows_a_frame_beyond_the_training_range() {
        // A bookshelf at 1.7-2.5 m with holes: nothing may be clipped to 1.5 m.
        let d: Vec<f32> = (0..1000)
            .map(|i| {
                if i % 9 == 0 {
                    f32::NAN
                } else {
                    1.7 + (i % 800) as f32 * 1e-3
                }
            })
            .collect();
        let r = auto_range(&d, TRAINED);
        assert!(r.min_m < 1.7 && r.max_m > 2.49, "{r:?}");
        // Almost no depth: the training range.
        let mut sparse = vec![f32::NAN; 1000];
        sparse[0] = 3.0;
        assert_eq!(auto_range(&sparse, TRAINED), TRAINED);
    }
}
