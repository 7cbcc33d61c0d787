//! `didsee synth` -> `didsee train-vae` -> `didsee init-small` -> `didsee train` (with a
//! resume) end to end, on a few tiny frames: every step's files, the log and the checkpoint
//! index, and that the result loads and serves as a model folder.

use std::path::Path;
use std::process::{Command, Output};

fn didsee(args: &[&str]) -> Output {
    let o = Command::new(env!("CARGO_BIN_EXE_didsee"))
        .args(args)
        .env("DIDSEE_LOG", "warn")
        .output()
        .unwrap();
    o
}

fn ok(args: &[&str]) -> String {
    let o = didsee(args);
    assert!(
        o.status.success(),
        "didsee {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

fn log_lines(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("train_log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// A VAE small enough for a debug-build test (x2 downsampling).
const TINY_VAE: &str = r#"{"block_out_channels": [4, 8], "layers_per_block": 1,
  "norm_num_groups": 4, "latent_channels": 4}"#;

const TINY_UNET: &str = r#"{"in_channels": 12, "out_channels": 4,
  "block_out_channels": [8, 16], "down_block_types": ["DownBlock2D", "CrossAttnDownBlock2D"],
  "up_block_types": ["CrossAttnUpBlock2D", "UpBlock2D"], "layers_per_block": 1,
  "attention_head_dim": [1, 2], "cross_attention_dim": 8, "norm_num_groups": 4,
  "use_linear_projection": true, "class_embed_type": "projection",
  "projection_class_embeddings_input_dim": 4}"#;

#[test]
fn synth_train_vae_init_train_and_resume_make_a_servable_model() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    let data = t.join("data");
    ok(&[
        "synth",
        "--out",
        p(&data),
        "--count",
        "4",
        "--seed",
        "5",
        "--width",
        "64",
        "--height",
        "64",
    ]);
    std::fs::write(t.join("vae.json"), TINY_VAE).unwrap();
    std::fs::write(t.join("unet.json"), TINY_UNET).unwrap();

    let vae_run = t.join("vae-run");
    let out = ok(&[
        "train-vae",
        "--data",
        p(&data),
        "--out",
        p(&vae_run),
        "--config",
        p(&t.join("vae.json")),
        "--steps",
        "2",
        "--batch",
        "1",
        "--crop",
        "64x64",
        "--checkpoint-every",
        "1",
    ]);
    assert!(out.contains("trained 2 steps"), "{out}");
    assert_eq!(log_lines(&vae_run).len(), 2);
    assert!(vae_run
        .join("model/vae/diffusion_pytorch_model.safetensors")
        .exists());

    let init = t.join("init");
    ok(&[
        "init-small",
        "--vae",
        p(&vae_run.join("model")),
        "--unet-config",
        p(&t.join("unet.json")),
        "--out",
        p(&init),
    ]);

    let run = t.join("unet-run");
    let train = |steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--data",
            p(&data),
            "--init",
            p(&init),
            "--out",
            p(&run),
            "--steps",
            steps,
            "--batch",
            "1",
            "--crop",
            "64x64",
            "--checkpoint-every",
            "2",
            "--lr",
            "1e-3",
        ];
        args.extend(extra);
        didsee(&args)
    };
    let o = train("2", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // A second start without --resume refuses to mix two runs in one folder.
    let again = train("3", &[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    // Resumed past two more checkpoints, so pruning deletes the one it started from (the
    // later checkpoints must still get their VAE and configs).
    let o = train("7", &["--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("resuming at step 2"));
    assert!(!run.join("checkpoint-0000002").exists());

    let log = log_lines(&run);
    let steps: Vec<u64> = log.iter().map(|e| e["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, (1..=7).collect::<Vec<u64>>());
    for e in &log {
        for key in [
            "loss",
            "depth_l1",
            "depth_l1_m",
            "semantic_l1",
            "object_rmse_m",
            "lr",
            "step_s",
        ] {
            assert!(e[key].as_f64().is_some_and(f64::is_finite), "{key} in {e}");
        }
    }
    let latest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("latest.json")).unwrap()).unwrap();
    assert_eq!(latest["step"], 7);
    let ckpt = run.join(latest["checkpoint"].as_str().unwrap());
    for f in [
        "optimizer.safetensors",
        "trainer_state.json",
        "unet/config.json",
        "didsee.json",
    ] {
        assert!(ckpt.join(f).exists(), "{f}");
    }
    // The final model/ is a plain model folder: the daemon's loader takes it.
    let model = run.join("model");
    assert!(!model.join("optimizer.safetensors").exists());
    let m = didsee_model::DidSee::load(
        &model,
        &candle_core::Device::Cpu,
        &didsee_model::LoadOptions::default(),
    )
    .unwrap();
    assert_eq!(m.config.palette.len(), 4);

    // On to step 9 with the object RMSE term and three checkpoints kept: 7 (the last one of
    // the run above, which kept two), 8 and 9 (the last step always writes one).
    let o = train(
        "9",
        &[
            "--keep-checkpoints",
            "3",
            "--object-rmse-weight",
            "0.5",
            "--object-crops",
            "1",
            "--resume",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut kept: Vec<String> = std::fs::read_dir(&run)
        .unwrap()
        .flatten()
        .filter_map(|e| e.file_name().to_str().map(String::from))
        .filter(|n| n.starts_with("checkpoint-"))
        .collect();
    kept.sort();
    assert_eq!(
        kept,
        [
            "checkpoint-0000007",
            "checkpoint-0000008",
            "checkpoint-0000009"
        ]
    );
    // The logged loss is depth + 0.1 x semantic + 0.5 x the object RMSE (in normalised units:
    // depth_l1_m / depth_l1 metres per unit), and the object-centred crops hold objects.
    let log = log_lines(&run);
    let mut with_objects = 0;
    for e in &log[7..] {
        let v = |k: &str| e[k].as_f64().unwrap();
        let object = v("object_rmse_m") * v("depth_l1") / v("depth_l1_m");
        let want = v("depth_l1") + 0.1 * v("semantic_l1") + 0.5 * object;
        assert!((v("loss") - want).abs() < 1e-6 * want.max(1.0), "{e}");
        with_objects += usize::from(object > 0.0);
    }
    assert!(with_objects > 0, "{log:?}");

    // Bad input names the flag.
    let refused = |flag: &str, value: &str| {
        let x = t.join("x");
        let bad = didsee(&[
            "train",
            "--data",
            p(&data),
            "--init",
            p(&init),
            "--out",
            p(&x),
            &format!("{flag}={value}"),
        ]);
        assert!(!bad.status.success(), "{flag}={value} was accepted");
        String::from_utf8_lossy(&bad.stderr).into_owned()
    };
    let err = refused("--crop", "60x64");
    assert!(err.contains("--crop 60x64"), "{err}");
    let err = refused("--object-rmse-weight", "-1");
    assert!(
        err.contains("--object-rmse-weight") && err.contains("0 or more"),
        "{err}"
    );

    // The ablation's baseline: diffusion training without the semantic enhancer, on the
    // original schedule; the checkpoints say so and load as such.
    let diffusion_run = t.join("diffusion-run");
    // Two steps of `didsee train` from `init` into `out`, with `extra` options.
    let short_run = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "train",
            "--data",
            p(&data),
            "--init",
            p(&init),
            "--out",
            p(out),
            "--steps",
            "2",
            "--batch",
            "2",
            "--crop",
            "64x64",
        ];
        args.extend(extra);
        didsee(&args)
    };
    let diffusion = |extra: &[&str]| {
        let mut args = vec!["--lr", "1e-3", "--objective", "diffusion"];
        args.extend(extra);
        short_run(&diffusion_run, &args)
    };
    let o = diffusion(&[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--no-semantic"), "{err}");
    let o = diffusion(&["--no-semantic", "--schedule", "original"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for e in log_lines(&diffusion_run) {
        assert!(
            e["v_mse"]
                .as_f64()
                .is_some_and(|v| v.is_finite() && v > 0.0),
            "{e}"
        );
    }
    let model = diffusion_run.join("model");
    let json = |f: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(model.join(f)).unwrap()).unwrap()
    };
    assert_eq!(json("didsee.json")["task_switcher"], false);
    assert_eq!(json("didsee.json")["cross_task_attention"], false);
    assert_eq!(json("didsee.json")["target_input"], "noise");
    assert!(json("unet/config.json")["class_embed_type"].is_null());
    assert_eq!(
        json("scheduler/scheduler_config.json")["rescale_betas_zero_snr"],
        false
    );
    let m = didsee_model::DidSee::load(
        &model,
        &candle_core::Device::Cpu,
        &didsee_model::LoadOptions {
            steps: Some(4),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(m.tasks(), 1);

    // Losses against the encoder's latents: logged as such, refused with the pixel-only term.
    let latent_run = t.join("latent-run");
    let latent = |extra: &[&str]| short_run(&latent_run, extra);
    let o = latent(&["--loss-space", "latent", "--object-rmse-weight", "1"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--loss-space latent"), "{err}");
    let o = latent(&["--loss-space", "decoded"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("pixel") && err.contains("latent"), "{err}");
    let o = latent(&["--loss-space", "latent"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for e in log_lines(&latent_run) {
        for key in ["latent_depth_l1", "latent_semantic_l1"] {
            assert!(
                e[key].as_f64().is_some_and(|v| v.is_finite() && v > 0.0),
                "{key}: {e}"
            );
        }
    }
    didsee_model::DidSee::load(
        &latent_run.join("model"),
        &candle_core::Device::Cpu,
        &Default::default(),
    )
    .unwrap();

    // A class refiner for that model: trained, resumed, and read back with the folder.
    let refiner_run = t.join("refiner-run");
    let refiner = |steps: &str, extra: &[&str]| {
        let mut args = vec![
            "train-refiner",
            "--data",
            p(&data),
            "--init",
            p(&init),
            "--out",
            p(&refiner_run),
            "--steps",
            steps,
            "--batch",
            "2",
            "--crop",
            "32x32",
            "--layers",
            "2",
            "--coarse-layers",
            "1",
            "--checkpoint-every",
            "1",
        ];
        args.extend(extra);
        didsee(&args)
    };
    let o = refiner("2", &["--class-weights", "1,2"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--class-weights") && err.contains("4 classes"),
        "{err}"
    );
    let o = didsee(&[
        "train-refiner",
        "--data",
        p(&data),
        "--init",
        p(&init),
        "--out",
        p(&t.join("refiner-wide-crop")),
        "--crop",
        "96x32",
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("--crop 96x32") && err.contains("64x64"),
        "{err}"
    );
    let o = refiner("2", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = refiner("3", &["--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = log_lines(&refiner_run);
    assert_eq!(
        log.iter().map(|e| e["step"].as_u64()).collect::<Vec<_>>(),
        [Some(1), Some(2), Some(3)]
    );
    for e in &log {
        assert!(
            e["cross_entropy"]
                .as_f64()
                .is_some_and(|v| v.is_finite() && v > 0.0),
            "{e}"
        );
    }
    let m = didsee_model::DidSee::load(
        &refiner_run.join("model"),
        &candle_core::Device::Cpu,
        &Default::default(),
    )
    .unwrap();
    let config = &m.class_refiner.as_ref().expect("class_refiner/").config;
    assert_eq!((config.layers, config.coarse_layers), (2, 1));
}
