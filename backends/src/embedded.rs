//! The default model, compiled into the binary: the small DidSee this project trains on its
//! own synthetic data (`models/README.md` records how, and retrains it with one command).
//! `didsee serve` runs it unless `--model DIR` names another folder.

use didsee_model::folder::ModelSource;

macro_rules! model_file {
    ($path:literal) => {
        (
            $path,
            include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/../models/embedded/",
                $path
            )) as &'static [u8],
        )
    };
}

/// The files of `models/embedded/`, by their diffusers-layout paths.
pub static FILES: &[(&str, &[u8])] = &[
    model_file!("class_refiner/config.json"),
    model_file!("class_refiner/diffusion_pytorch_model.safetensors"),
    model_file!("didsee.json"),
    model_file!("empty_prompt_embedding.safetensors"),
    model_file!("model_index.json"),
    model_file!("scheduler/scheduler_config.json"),
    model_file!("unet/config.json"),
    model_file!("unet/diffusion_pytorch_model.safetensors"),
    model_file!("vae/config.json"),
    model_file!("vae/diffusion_pytorch_model.safetensors"),
];

pub fn source() -> ModelSource<'static> {
    ModelSource::Embedded(FILES)
}

/// Writes the embedded model out as a normal model folder (to inspect or fine-tune it).
pub fn export(dir: &std::path::Path) -> std::io::Result<()> {
    for (path, bytes) in FILES {
        let p = dir.join(path);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)?;
        }
        std::fs::write(p, bytes)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use didsee_model::{DidSee, FrameInput, LoadOptions};

    #[test]
    fn the_embedded_model_loads_and_completes_a_frame_like_its_exported_folder() {
        let dev = Device::Cpu;
        let m = DidSee::load_from(source(), &dev, &LoadOptions::default(), None).unwrap();
        let dir = tempfile::tempdir().unwrap();
        export(dir.path()).unwrap();
        let f = DidSee::load(dir.path(), &dev, &LoadOptions::default()).unwrap();
        // Its class map is read by the class refiner (models/README.md, stage I).
        assert!(m.class_refiner.is_some() && f.class_refiner.is_some());
        let (w, h) = (64, 48);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i % 200) as u8).collect();
        let depth: Vec<f32> = (0..w * h).map(|i| 0.6 + (i % w) as f32 * 0.005).collect();
        let frame = FrameInput {
            width: w,
            height: h,
            rgb: &rgb,
            depth_m: &depth,
            measured: None,
            range_m: m.config.default_range_m,
        };
        let (a, _) = m.predict(&[frame], true).unwrap();
        let (b, _) = f.predict(&[frame], true).unwrap();
        assert_eq!(a[0].depth_m, b[0].depth_m);
        assert_eq!(a[0].class_map, b[0].class_map);
        assert!(
            model_size_bytes() <= 20 * 1024 * 1024,
            "{} bytes",
            model_size_bytes()
        );
    }

    fn model_size_bytes() -> usize {
        FILES.iter().map(|(_, b)| b.len()).sum()
    }
}
