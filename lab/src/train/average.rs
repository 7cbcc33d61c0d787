//! The mean of several checkpoints of one run (stochastic weight averaging, Izmailov et al.
//! 2018): one model folder whose every weight is the mean of that weight over the checkpoints.
//!
//! Checkpoints taken along a run at a constant learning rate scatter around a wide minimum;
//! their mean lies nearer its centre than any one of them, so it behaves like an ensemble of
//! them at the cost of one model. The class refiner's later checkpoints swing from calling
//! too little to too much of a frame glass; their mean does neither.
//!
//! Every `.safetensors` file of the folders is averaged tensor by tensor (in f64, written back
//! in the tensor's own dtype), except `optimizer.safetensors`. A file that is byte-identical in
//! every checkpoint (the frozen UNet and autoencoder of a refiner run) is copied as it is. The
//! other files (configs) come from the last checkpoint given; `trainer_state.json` is left out,
//! so the result is a model folder and not a point to resume from.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};

use super::run::copy_model_folder;
use crate::error::PathContext;
use crate::LabError;

type Result<T> = std::result::Result<T, LabError>;

/// Files of a checkpoint that are training state, not model.
const TRAINING_STATE: [&str; 2] = ["trainer_state.json", "optimizer.safetensors"];

/// Writes to `out` the model folder whose weights are the mean of `checkpoints`' (at least
/// two, all of the same architecture). Returns how many tensors were averaged.
pub fn average_checkpoints(checkpoints: &[PathBuf], out: &Path) -> Result<usize> {
    if checkpoints.len() < 2 {
        return Err(LabError::Options(format!(
            "average-checkpoints: {} checkpoint(s) given, at least 2 needed",
            checkpoints.len()
        )));
    }
    // `out` is replaced: it must not hold any of the checkpoints it is made from.
    let resolved = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    let out_resolved = resolved(out);
    if checkpoints
        .iter()
        .any(|c| resolved(c).starts_with(&out_resolved))
    {
        return Err(LabError::Options(format!(
            "--out {}: is or holds one of the checkpoints; give a new folder",
            out.display()
        )));
    }
    let last = &checkpoints[checkpoints.len() - 1];
    if out.exists() {
        std::fs::remove_dir_all(out).at(out)?;
    }
    // The last checkpoint as a model folder, then each weights file that differs between the
    // checkpoints replaced by the mean.
    copy_model_folder(last, out, &TRAINING_STATE)?;
    let mut weights = Vec::new();
    list_weights(out, Path::new(""), &mut weights)?;
    let mut averaged = 0;
    for rel in weights {
        let paths: Vec<PathBuf> = checkpoints.iter().map(|c| c.join(&rel)).collect();
        if !all_identical(&paths)? {
            averaged += average_file(&paths, &out.join(&rel))?;
        }
    }
    Ok(averaged)
}

/// The `.safetensors` files under `root/rel`, as paths relative to `root`.
fn list_weights(root: &Path, rel: &Path, files: &mut Vec<PathBuf>) -> Result<()> {
    let dir = root.join(rel);
    for e in std::fs::read_dir(&dir).at(&dir)? {
        let path = rel.join(e.at(&dir)?.file_name());
        if root.join(&path).is_dir() {
            list_weights(root, &path, files)?;
        } else if path.extension().is_some_and(|x| x == "safetensors") {
            files.push(path);
        }
    }
    Ok(())
}

/// Whether every file holds the same bytes, compared in chunks (an SD2-size UNet is 3.5 GB).
fn all_identical(paths: &[PathBuf]) -> Result<bool> {
    use std::io::Read;
    const CHUNK: usize = 1 << 20;
    let len = |p: &Path| std::fs::metadata(p).at(p).map(|m| m.len());
    let first_len = len(&paths[0])?;
    for p in &paths[1..] {
        if len(p)? != first_len {
            return Ok(false);
        }
        let mut a = std::fs::File::open(&paths[0]).at(&paths[0])?;
        let mut b = std::fs::File::open(p).at(p)?;
        let (mut ca, mut cb) = (vec![0u8; CHUNK], vec![0u8; CHUNK]);
        let mut left = first_len;
        while left > 0 {
            let n = CHUNK.min(usize::try_from(left).unwrap_or(CHUNK));
            a.read_exact(&mut ca[..n]).at(&paths[0])?;
            b.read_exact(&mut cb[..n]).at(p)?;
            if ca[..n] != cb[..n] {
                return Ok(false);
            }
            left -= n as u64;
        }
    }
    Ok(true)
}

/// Averages one weights file over the checkpoints into `dest`; every file must hold the same
/// tensor names with the same shapes and dtypes.
fn average_file(paths: &[PathBuf], dest: &Path) -> Result<usize> {
    let device = Device::Cpu;
    let load = |p: &Path| {
        candle_core::safetensors::load(p, &device)
            .map_err(|e| LabError::malformed(p, e.to_string()))
    };
    let first = load(&paths[0])?;
    let mut sums: HashMap<String, (Tensor, DType)> = HashMap::with_capacity(first.len());
    for (name, t) in &first {
        sums.insert(name.clone(), (t.to_dtype(DType::F64)?, t.dtype()));
    }
    for p in &paths[1..] {
        let tensors = load(p)?;
        if tensors.len() != sums.len() {
            return Err(LabError::malformed(
                p,
                format!(
                    "{} tensors, but {} holds {}: not checkpoints of one model",
                    tensors.len(),
                    paths[0].display(),
                    sums.len()
                ),
            ));
        }
        for (name, t) in tensors {
            let Some((sum, dtype)) = sums.get_mut(&name) else {
                return Err(LabError::malformed(
                    p,
                    format!("tensor {name} is not in {}", paths[0].display()),
                ));
            };
            if t.dims() != sum.dims() || t.dtype() != *dtype {
                return Err(LabError::malformed(
                    p,
                    format!(
                        "tensor {name}: {:?} {:?}, but {:?} {:?} in {}",
                        t.dims(),
                        t.dtype(),
                        sum.dims(),
                        dtype,
                        paths[0].display()
                    ),
                ));
            }
            *sum = (&*sum + t.to_dtype(DType::F64)?)?;
        }
    }
    let n = paths.len() as f64;
    let mut mean = HashMap::with_capacity(sums.len());
    for (name, (sum, dtype)) in sums {
        mean.insert(name, (sum / n)?.to_dtype(dtype)?);
    }
    candle_core::safetensors::save(&mean, dest).map_err(|e| LabError::write(dest, e))?;
    Ok(mean.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn checkpoint(dir: &Path, refiner: &[f32], frozen: &[f32]) -> PathBuf {
        let d = Device::Cpu;
        std::fs::create_dir_all(dir.join("class_refiner")).unwrap();
        std::fs::create_dir_all(dir.join("unet")).unwrap();
        let w = HashMap::from([
            (
                "layers.0.weight".to_string(),
                Tensor::new(refiner, &d).unwrap(),
            ),
            (
                "layers.0.bias".to_string(),
                Tensor::new(&[1f32], &d).unwrap(),
            ),
        ]);
        candle_core::safetensors::save(
            &w,
            dir.join("class_refiner/diffusion_pytorch_model.safetensors"),
        )
        .unwrap();
        let u = HashMap::from([("conv.weight".to_string(), Tensor::new(frozen, &d).unwrap())]);
        candle_core::safetensors::save(&u, dir.join("unet/diffusion_pytorch_model.safetensors"))
            .unwrap();
        std::fs::write(
            dir.join("class_refiner/config.json"),
            dir.to_string_lossy().as_bytes(),
        )
        .unwrap();
        std::fs::write(dir.join("trainer_state.json"), "{}").unwrap();
        std::fs::write(dir.join("optimizer.safetensors"), "state").unwrap();
        dir.to_path_buf()
    }

    fn read(path: &Path, name: &str) -> Vec<f32> {
        let t = candle_core::safetensors::load(path, &Device::Cpu).unwrap();
        t[name].to_vec1::<f32>().unwrap()
    }

    #[test]
    fn the_weights_are_the_mean_and_the_frozen_parts_are_copied() {
        let tmp = tempfile::tempdir().unwrap();
        let frozen = [0.1f32, 0.7, -3.3];
        let a = checkpoint(&tmp.path().join("a"), &[1.0, 2.0], &frozen);
        let b = checkpoint(&tmp.path().join("b"), &[2.0, -2.0], &frozen);
        let c = checkpoint(&tmp.path().join("c"), &[6.0, 3.0], &frozen);
        let out = tmp.path().join("mean");
        let n = average_checkpoints(&[a.clone(), b, c.clone()], &out).unwrap();
        assert_eq!(n, 2);
        let refiner = out.join("class_refiner/diffusion_pytorch_model.safetensors");
        assert_eq!(read(&refiner, "layers.0.weight"), vec![3.0, 1.0]);
        assert_eq!(read(&refiner, "layers.0.bias"), vec![1.0]);
        let unet = "unet/diffusion_pytorch_model.safetensors";
        assert_eq!(
            std::fs::read(out.join(unet)).unwrap(),
            std::fs::read(a.join(unet)).unwrap()
        );
        // Configs from the last checkpoint; no training state.
        assert_eq!(
            std::fs::read_to_string(out.join("class_refiner/config.json")).unwrap(),
            c.to_string_lossy()
        );
        assert!(!out.join("trainer_state.json").exists());
        assert!(!out.join("optimizer.safetensors").exists());
    }

    #[test]
    fn checkpoints_of_different_shapes_are_refused_by_name() {
        let tmp = tempfile::tempdir().unwrap();
        let a = checkpoint(&tmp.path().join("a"), &[1.0, 2.0], &[0.0]);
        let b = checkpoint(&tmp.path().join("b"), &[1.0, 2.0, 3.0], &[0.0]);
        let err = average_checkpoints(&[a, b], &tmp.path().join("mean"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("tensor layers.0.weight: [3]"), "{err}");
    }

    #[test]
    fn one_checkpoint_or_an_output_that_holds_them_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let a = checkpoint(&tmp.path().join("a"), &[1.0], &[0.0]);
        let err = average_checkpoints(std::slice::from_ref(&a), &tmp.path().join("m"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("at least 2"), "{err}");
        let b = checkpoint(&tmp.path().join("b"), &[2.0], &[0.0]);
        let err = average_checkpoints(&[a.clone(), b.clone()], &a)
            .unwrap_err()
            .to_string();
        assert!(err.contains("is or holds one of the checkpoints"), "{err}");
        // Nor the run folder that holds them.
        let err = average_checkpoints(&[a.clone(), b], tmp.path())
            .unwrap_err()
            .to_string();
        assert!(err.contains("is or holds one of the checkpoints"), "{err}");
        assert!(a.join("class_refiner/config.json").exists());
    }
}
