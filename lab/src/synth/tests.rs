//! The generator's promises: determinism, GT in range, consistent labels, and a sensor that
//! sees through glass, measures matte surfaces well and loses depth at edges.

use std::path::Path;

use super::sensor::is_depth_edge;
use super::*;

const SMALL: SynthConfig = SynthConfig {
    seed: 42,
    count: 3,
    width: 64,
    height: 48,
};

/// Every file of a folder, sorted by name, with its bytes.
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            )
        })
        .collect();
    out.sort();
    out
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn synth_same_seed_gives_identical_files_and_seeds_differ() {
    let (a, b, c) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    generate(&SMALL, a.path(), 1, &|_| ()).unwrap();
    let calls = AtomicUsize::new(0);
    generate(&SMALL, b.path(), 3, &|_| {
        calls.fetch_add(1, Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(calls.into_inner(), 3);
    let fa = files(a.path());
    assert_eq!(fa.len(), 1 + 3 * 6);
    assert!(fa == files(b.path()), "thread count changed the output");
    let other = SynthConfig { seed: 43, ..SMALL };
    generate(&SynthConfig { count: 4, ..SMALL }, c.path(), 2, &|_| ()).unwrap();
    // Over an earlier run: the new dataset.json, not the stale one.
    generate(&other, c.path(), 2, &|_| ()).unwrap();
    let fc = files(c.path());
    assert_eq!(fc.len(), 1 + 4 * 6, "frame 3 of the earlier run stays");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(c.path().join("dataset.json")).unwrap()).unwrap();
    assert_eq!(
        (info["seed"].as_u64(), info["count"].as_u64()),
        (Some(43), Some(3))
    );
    let fc: Vec<_> = fc
        .into_iter()
        .filter(|(name, _)| !name.starts_with("000003_"))
        .collect();
    for (x, y) in fa.iter().zip(&fc) {
        assert_eq!(x.0, y.0);
        if x.0.ends_with("_rgb.png") {
            assert_ne!(x.1, y.1, "{} is the same for seeds 42 and 43", x.0);
        }
    }
    // Frame 2 depends on the seed and its index only, not on the count.
    let alone = render_frame(
        &SynthConfig {
            count: 100,
            ..SMALL
        },
        2,
    );
    let again = render_frame(&SMALL, 2);
    assert_eq!(alone.rgb, again.rgb);
    assert_eq!(bits(&alone.raw_m), bits(&again.raw_m));
    assert_eq!(alone.meta, again.meta);
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.path().join("dataset.json")).unwrap()).unwrap();
    assert_eq!(json["format"], "didsee-synthetic");
    assert_eq!(json["depth_scale_m"], 0.0001);
    assert_eq!(json["intrinsics"]["fx"], 60.0);
    assert_eq!(json["classes"][3], "specular");
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(a.path().join("000001_meta.json")).unwrap()).unwrap();
    assert_eq!(meta["index"], 1);
    let objects = meta["objects"].as_array().unwrap();
    assert!((1..=6).contains(&objects.len()));
    assert!(objects
        .iter()
        .all(|o| o["centre_m"].as_array().unwrap().len() == 3 && o["shape"].is_string()));
}

#[test]
fn synth_bad_arguments_name_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    for (cfg, flag, allowed) in [
        (SynthConfig { count: 0, ..SMALL }, "--count 0", "1..="),
        (
            SynthConfig { width: 0, ..SMALL },
            "--width 0",
            "multiple of 8",
        ),
        (
            SynthConfig { width: 65, ..SMALL },
            "--width 65",
            "multiple of 8",
        ),
        (
            SynthConfig {
                height: 4104,
                ..SMALL
            },
            "--height 4104",
            "4096",
        ),
    ] {
        let e = generate(&cfg, dir.path(), 2, &|_| ())
            .unwrap_err()
            .to_string();
        assert!(e.contains(flag) && e.contains(allowed), "{e}");
    }
    assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    let e = generate(&SMALL, dir.path(), 0, &|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("--jobs"), "{e}");
    // A file where the output folder belongs.
    let file = dir.path().join("f");
    std::fs::write(&file, "x").unwrap();
    let e = generate(&SMALL, &file, 1, &|_| ()).unwrap_err().to_string();
    assert!(e.contains("f: cannot write"), "{e}");
}

fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

#[test]
fn synth_frames_have_ranged_gt_labels_and_a_plausible_sensor() {
    let cfg = SynthConfig {
        seed: 5,
        count: 8,
        width: 160,
        height: 120,
    };
    let fb = cfg.intrinsics().fx * sensor::BASELINE_M;
    let (mut glass, mut glass_behind_or_hole) = (0usize, 0usize);
    let mut matte_err = Vec::new();
    let (mut edge, mut edge_holes, mut flat, mut flat_holes) = (0usize, 0usize, 0usize, 0usize);
    let mut classes_seen = [0usize; 4];
    for i in 0..cfg.count {
        let f = render_frame(&cfg, i);
        let n = f.width * f.height;
        assert_eq!((f.rgb.len(), f.raw_m.len(), f.gt_m.len()), (3 * n, n, n));
        let in_range = f
            .gt_m
            .iter()
            .filter(|&&z| (DEPTH_RANGE_M[0]..=DEPTH_RANGE_M[1]).contains(&z))
            .count();
        assert!(
            in_range as f64 >= 0.99 * n as f64,
            "frame {i}: {in_range} of {n} GT pixels in range"
        );
        assert!(f.class.iter().all(|&c| c <= 3));
        assert!(
            f.class.iter().any(|&c| c == 2 || c == 3),
            "frame {i}: no non-Lambertian pixel"
        );
        for p in 0..n {
            let (c, gt, raw) = (f.class[p], f.gt_m[p], f.raw_m[p]);
            classes_seen[c as usize] += 1;
            match c {
                2 => {
                    glass += 1;
                    if raw.is_nan() || raw > gt + 0.003 {
                        glass_behind_or_hole += 1;
                    }
                }
                0 | 1 => {
                    if !raw.is_nan() {
                        matte_err.push((raw - gt).abs());
                    }
                    let (x, y) = (p % f.width, p / f.width);
                    if x < 2 || y < 2 || x + 2 >= f.width || y + 2 >= f.height {
                        continue;
                    }
                    // Edges between matte surfaces (glass edges are seen through).
                    let matte = [p - 1, p + 1, p - f.width, p + f.width]
                        .iter()
                        .all(|&q| f.class[q] <= 1);
                    if !matte {
                        continue;
                    }
                    if is_depth_edge(&f.gt_m, f.width, p, fb) {
                        edge += 1;
                        edge_holes += usize::from(raw.is_nan());
                    } else {
                        flat += 1;
                        flat_holes += usize::from(raw.is_nan());
                    }
                }
                _ => {}
            }
        }
    }
    assert!(classes_seen.iter().all(|&c| c > 0), "{classes_seen:?}");
    assert!(
        glass_behind_or_hole as f64 >= 0.85 * glass as f64,
        "glass: {glass_behind_or_hole} of {glass} pixels missing or behind the glass"
    );
    let med = median(matte_err);
    assert!(med < 0.005, "median |raw - GT| off the objects: {med} m");
    let (edge_rate, flat_rate) = (
        edge_holes as f64 / edge as f64,
        flat_holes as f64 / flat as f64,
    );
    assert!(
        edge > 100 && edge_rate > 0.6 && edge_rate > 5.0 * flat_rate,
        "holes: {edge_holes} of {edge} edge pixels, {flat_holes} of {flat} elsewhere"
    );
}

#[test]
fn synth_specular_pixels_lose_or_misplace_depth() {
    let cfg = SynthConfig {
        seed: 9,
        count: 6,
        width: 96,
        height: 72,
    };
    let (mut metal, mut wrong) = (0usize, 0usize);
    for i in 0..cfg.count {
        let f = render_frame(&cfg, i);
        for p in 0..f.class.len() {
            if f.class[p] == 3 {
                metal += 1;
                let (raw, gt) = (f.raw_m[p], f.gt_m[p]);
                wrong += usize::from(raw.is_nan() || (raw - gt).abs() > 0.01);
            }
        }
    }
    assert!(metal > 0);
    let rate = wrong as f64 / metal as f64;
    assert!(
        (0.3..0.95).contains(&rate),
        "{wrong} of {metal} metal pixels wrong"
    );
}
