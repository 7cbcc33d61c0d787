//! Parity with diffusers: tiny random-weight models and their outputs, written by
//! `tools/make_reference_fixtures.py` (torch + diffusers, developer-side) into tests/fixtures.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use didsee_model::attention::SelfAttentionMode;
use didsee_model::config::{UNetConfig, VaeConfig};
use didsee_model::embeddings::Timesteps;
use didsee_model::folder::{read_json, read_tensors, weights};
use didsee_model::unet::UNet;
use didsee_model::vae::Vae;
use didsee_model::{DidSee, FrameInput, LoadOptions};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

fn reference(name: &str) -> HashMap<String, Tensor> {
    read_tensors(&fixtures().join("reference").join(name), &Device::Cpu).unwrap()
}

/// A `width` x `height` frame of these buffers in the paper's [0.3, 1.5] m range.
fn frame<'a>(width: usize, height: usize, rgb: &'a [u8], depth: &'a [f32]) -> FrameInput<'a> {
    FrameInput {
        width,
        height,
        rgb,
        depth_m: depth,
        measured: None,
        range_m: [0.3, 1.5],
    }
}

/// A fixture's colour image, stored as f32 values of u8.
fn rgb_u8(t: &Tensor) -> Vec<u8> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|&v| v as u8)
        .collect()
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes");
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn unet(dir: &str, mode: SelfAttentionMode) -> UNet {
    let dir = fixtures().join(dir);
    let config: UNetConfig = read_json(&dir.join("unet/config.json")).unwrap();
    let (vb, _) = weights(&dir, "unet", &Device::Cpu).unwrap();
    UNet::new(vb, config, mode).unwrap()
}

#[test]
fn didsee_unet_matches_diffusers() {
    let r = reference("unet_didsee.safetensors");
    let model = unet("tiny-didsee", SelfAttentionMode::CrossTask);
    let out = model
        .forward(
            &r["sample"],
            &r["timestep"],
            Some(&r["class_labels"]),
            &r["encoder_hidden_states"],
        )
        .unwrap();
    let err = max_abs_diff(&out, &r["output"]);
    eprintln!("didsee unet (batch 4, latent 5x7, cross-task attention) max abs error {err:e}");
    assert!(err < 1e-4, "{err}");
    // The cross-task attention is load-bearing: per-sample attention gives another answer.
    let plain = unet("tiny-didsee", SelfAttentionMode::PerSample)
        .forward(
            &r["sample"],
            &r["timestep"],
            Some(&r["class_labels"]),
            &r["encoder_hidden_states"],
        )
        .unwrap();
    assert!(max_abs_diff(&plain, &r["output"]) > 1e-2);
}

#[test]
fn plain_sd2_unet_matches_diffusers() {
    let r = reference("unet_plain.safetensors");
    let model = unet("tiny-sd2-unet", SelfAttentionMode::PerSample);
    let out = model
        .forward(
            &r["sample"],
            &r["timestep"],
            None,
            &r["encoder_hidden_states"],
        )
        .unwrap();
    let err = max_abs_diff(&out, &r["output"]);
    eprintln!("plain unet (batch 2, latent 6x8) max abs error {err:e}");
    assert!(err < 1e-4, "{err}");
}

#[test]
fn vae_encode_mean_and_decode_match_diffusers() {
    let r = reference("vae.safetensors");
    let dir = fixtures().join("tiny-didsee");
    let config: VaeConfig = read_json(&dir.join("vae/config.json")).unwrap();
    let (vb, _) = weights(&dir, "vae", &Device::Cpu).unwrap();
    let vae = Vae::new(vb, config).unwrap();
    let mean = vae.encode_mean(&r["image"]).unwrap();
    let e1 = max_abs_diff(&mean, &r["latent_mean"]);
    let decoded = vae.decode(&r["latent"]).unwrap();
    let e2 = max_abs_diff(&decoded, &r["decoded"]);
    eprintln!("vae encode mean max abs error {e1:e}, decode {e2:e}");
    assert!(e1 < 1e-4 && e2 < 1e-4, "{e1} {e2}");
}

#[test]
fn timestep_embedding_matches_diffusers() {
    let r = reference("timestep_embedding_999.safetensors");
    let e = Timesteps::new(320, true, 0.0)
        .forward(&r["timestep"])
        .unwrap();
    let err = max_abs_diff(&e, &r["embedding"]);
    eprintln!("timestep embedding at 999 max abs error {err:e}");
    assert!(err < 1e-4, "{err}");
}

#[test]
fn single_step_pipeline_matches_diffusers() {
    let r = reference("pipeline.safetensors");
    let model = DidSee::load(
        &fixtures().join("tiny-didsee"),
        &Device::Cpu,
        &LoadOptions::default(),
    )
    .unwrap();
    let rgb = rgb_u8(&r["rgb"]);
    let depth: Vec<f32> = r["depth_m"].flatten_all().unwrap().to_vec1().unwrap();
    let (h, w) = (23, 19);
    let frame = frame(w, h, &rgb, &depth);
    let (out, _) = model.predict(&[frame], true).unwrap();
    let pred = Tensor::from_vec(out[0].depth_m.clone(), (h, w), &Device::Cpu).unwrap();
    let e_depth = max_abs_diff(&pred, &r["pred_depth_m"]);
    let sem = Tensor::from_vec(
        out[0].semantic_rgb.clone().unwrap(),
        (3, h, w),
        &Device::Cpu,
    )
    .unwrap();
    // The class image is read clamped to [-1, 1], as diffusers clamps a decoded image.
    let e_sem = max_abs_diff(&sem, &r["semantic_decoded"].clamp(-1f32, 1f32).unwrap());
    eprintln!("pipeline (23x19, padded) depth max abs error {e_depth:e} m, semantic {e_sem:e}");
    assert!(e_depth < 1e-4 && e_sem < 1e-4, "{e_depth} {e_sem}");
    // Batched: two requests in one call give each the same answer as alone.
    let (two, _) = model.predict(&[frame, frame], false).unwrap();
    let again = Tensor::from_vec(two[1].depth_m.clone(), (h, w), &Device::Cpu).unwrap();
    assert!(max_abs_diff(&again, &pred) < 1e-5);
}

#[test]
fn scheduler_matches_diffusers() {
    let text = std::fs::read_to_string(fixtures().join("reference/scheduler.json")).unwrap();
    let j: serde_json::Value = serde_json::from_str(&text).unwrap();
    for (key, rescale) in [
        ("alphas_cumprod_original_float64", false),
        ("alphas_cumprod_rescaled_float64", true),
        ("alphas_cumprod_original", false),
        ("alphas_cumprod_rescaled", true),
    ] {
        let want: Vec<f64> = serde_json::from_value(j[key].clone()).unwrap();
        // The fixture's scheduler config (SD2's), with the rescale switched.
        let mut c = j["config"].clone();
        c["rescale_betas_zero_snr"] = rescale.into();
        let s =
            didsee_model::schedule::NoiseSchedule::from_config(&serde_json::from_value(c).unwrap())
                .unwrap();
        let err = s
            .alphas_cumprod
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        eprintln!("{key}: max abs error {err:e}");
        assert!(err < 1e-6, "{key} {err}");
    }
    for spacing in ["trailing", "leading", "linspace"] {
        let mut c = j["config"].clone();
        c["timestep_spacing"] = spacing.into();
        let s =
            didsee_model::schedule::NoiseSchedule::from_config(&serde_json::from_value(c).unwrap())
                .unwrap();
        let lists = j["timesteps"][spacing].as_object().unwrap();
        for (n, want) in lists {
            let want: Vec<usize> = serde_json::from_value(want.clone()).unwrap();
            assert_eq!(
                s.timesteps(n.parse().unwrap()).unwrap(),
                want,
                "{spacing} {n}"
            );
        }
    }
}

#[test]
fn clip_text_encoder_matches_transformers() {
    let r = reference("clip_text.safetensors");
    let dir = fixtures().join("tiny-sd2-text-encoder/text_encoder");
    let config: didsee_model::clip::ClipTextConfig = read_json(&dir.join("config.json")).unwrap();
    let tensors = read_tensors(&dir.join("model.safetensors"), &Device::Cpu).unwrap();
    let vb = candle_nn::VarBuilder::from_tensors(tensors, candle_core::DType::F32, &Device::Cpu);
    let clip = didsee_model::clip::ClipTextEncoder::new(vb, config).unwrap();
    let ids: Vec<u32> = r["input_ids"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|&v| v as u32)
        .collect();
    let out = clip.forward(&ids, &Device::Cpu).unwrap();
    let err = max_abs_diff(&out, &r["last_hidden_state"]);
    eprintln!("clip text encoder max abs error {err:e}");
    assert!(err < 1e-4, "{err}");
}

/// A stock-SD2-shaped folder from the tiny fixtures, converted, then loaded and run.
#[test]
fn init_from_sd2_converts_a_stock_folder() {
    use didsee_model::convert::{init_from_sd2, PromptTokens, TokenIds};
    let tmp = std::env::temp_dir().join(format!("didsee-init-{}", std::process::id()));
    let sd2 = tmp.join("sd2");
    let copy = |from: &Path, to: &Path| {
        std::fs::create_dir_all(to).unwrap();
        for e in std::fs::read_dir(from).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    };
    copy(&fixtures().join("tiny-sd2-unet/unet"), &sd2.join("unet"));
    copy(&fixtures().join("tiny-didsee/vae"), &sd2.join("vae"));
    copy(
        &fixtures().join("tiny-sd2-text-encoder/text_encoder"),
        &sd2.join("text_encoder"),
    );
    std::fs::create_dir_all(sd2.join("scheduler")).unwrap();
    std::fs::write(
        sd2.join("scheduler/scheduler_config.json"),
        r#"{"_class_name": "DDIMScheduler", "beta_schedule": "scaled_linear", "prediction_type": "v_prediction", "timestep_spacing": "leading"}"#,
    )
    .unwrap();
    let ids = TokenIds {
        bos: 14,
        eos: 15,
        pad: 0,
    };
    let clip_ref = reference("clip_text.safetensors");
    for (tokens, t) in [(PromptTokens::Two, 2usize), (PromptTokens::Full, 8)] {
        let out = tmp.join(format!("didsee-{t}"));
        let report = init_from_sd2(&sd2, &out, tokens, ids, 1).unwrap();
        assert_eq!(report.conv_in, (vec![16, 4, 3, 3], vec![16, 12, 3, 3]));
        assert_eq!(report.embedding_shape, vec![1, t, 16]);
        // conv_in: the stock weight repeated three times and divided by 3.
        let before = read_tensors(
            &sd2.join("unet/diffusion_pytorch_model.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        let after = read_tensors(
            &out.join("unet/diffusion_pytorch_model.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        let w0 = &before["conv_in.weight"];
        let w1 = &after["conv_in.weight"];
        for k in 0..3 {
            let part = (w1.narrow(1, 4 * k, 4).unwrap() * 3.0).unwrap();
            assert!(max_abs_diff(&part, w0) < 1e-6);
        }
        assert!(max_abs_diff(&before["conv_in.bias"], &after["conv_in.bias"]) == 0.0);
        assert_eq!(after["class_embedding.linear_1.weight"].dims(), &[64, 4]);
        // The stored embedding is the text encoder's output for [BOS, EOS, pad...].
        let e = read_tensors(
            &out.join("empty_prompt_embedding.safetensors"),
            &Device::Cpu,
        )
        .unwrap();
        let want = clip_ref["last_hidden_state"].narrow(1, 0, t).unwrap();
        assert!(max_abs_diff(&e["empty_prompt_embedding"], &want) < 1e-4);
        // And the result is a loadable, runnable DidSee folder.
        let model = DidSee::load(&out, &Device::Cpu, &LoadOptions::default()).unwrap();
        let rgb = vec![100u8; 16 * 12 * 3];
        let depth = vec![0.8f32; 16 * 12];
        let frame = frame(16, 12, &rgb, &depth);
        let (res, _) = model.predict(&[frame], true).unwrap();
        assert!(res[0].depth_m.iter().all(|d| (0.3..=1.5).contains(d)));
    }
    // Converting twice is refused with the reason.
    let again = init_from_sd2(
        &tmp.join("didsee-2"),
        &tmp.join("x"),
        PromptTokens::Two,
        ids,
        1,
    );
    assert!(format!("{}", again.err().unwrap()).contains("in_channels is 12"));
    let _ = std::fs::remove_dir_all(&tmp);
}

/// A copy of the tiny model folder with `edit` applied (the caller removes it).
fn tiny_copy(edit: impl Fn(&Path)) -> PathBuf {
    let src = fixtures().join("tiny-didsee");
    let dir = std::env::temp_dir().join(format!(
        "didsee-bad-{}-{}",
        std::process::id(),
        rand_suffix()
    ));
    for sub in ["", "unet", "vae", "scheduler"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap() {
            let e = e.unwrap();
            if e.path().is_file() {
                std::fs::copy(e.path(), dir.join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    edit(&dir);
    dir
}

/// A copy of the tiny model folder with `edit` applied, loaded: the error text.
fn load_error(edit: impl Fn(&Path)) -> String {
    let dir = tiny_copy(edit);
    let err = DidSee::load(&dir, &Device::Cpu, &LoadOptions::default())
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    let _ = std::fs::remove_dir_all(&dir);
    err
}

fn rand_suffix() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

#[test]
fn bad_folders_are_clear_errors_naming_the_field_or_tensor() {
    let weights = |dir: &Path, edit: &dyn Fn(&mut HashMap<String, Tensor>)| {
        let p = dir.join("unet/diffusion_pytorch_model.safetensors");
        let mut t = read_tensors(&p, &Device::Cpu).unwrap();
        edit(&mut t);
        candle_core::safetensors::save(&t, &p).unwrap();
    };
    let e = load_error(|d| {
        weights(d, &|t| {
            t.remove("mid_block.attentions.0.transformer_blocks.0.attn1.to_q.weight");
        })
    });
    assert!(
        e.contains("mid_block.attentions.0.transformer_blocks.0.attn1.to_q.weight"),
        "{e}"
    );
    let e = load_error(|d| {
        weights(d, &|t| {
            t.insert(
                "conv_in.weight".into(),
                Tensor::zeros((16, 4, 3, 3), candle_core::DType::F32, &Device::Cpu).unwrap(),
            );
        })
    });
    assert!(e.contains("conv_in.weight") && e.contains("shape"), "{e}");
    let e = load_error(|d| {
        let p = d.join("unet/config.json");
        let s = std::fs::read_to_string(&p)
            .unwrap()
            .replace("\"silu\"", "\"gelu\"");
        std::fs::write(&p, s).unwrap();
    });
    assert!(e.contains("act_fn") && e.contains("silu"), "{e}");
    let e = load_error(|d| {
        let p = d.join("scheduler/scheduler_config.json");
        let s = std::fs::read_to_string(&p)
            .unwrap()
            .replace("v_prediction", "epsilon");
        std::fs::write(&p, s).unwrap();
    });
    assert!(
        e.contains("prediction_type") && e.contains("v_prediction"),
        "{e}"
    );
    let e =
        load_error(|d| std::fs::remove_file(d.join("empty_prompt_embedding.safetensors")).unwrap());
    assert!(e.contains("empty_prompt_embedding.safetensors"), "{e}");
}

/// `didsee.json` with `context_pad_px` set to `px`.
fn with_context_pad(px: usize) -> impl Fn(&Path) {
    move |d: &Path| {
        let p = d.join("didsee.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        v["context_pad_px"] = px.into();
        std::fs::write(&p, v.to_string()).unwrap();
    }
}

#[test]
fn a_context_border_is_added_around_the_frame_and_cropped_back() {
    let plain = DidSee::load(
        &fixtures().join("tiny-didsee"),
        &Device::Cpu,
        &LoadOptions::default(),
    )
    .unwrap();
    let dir = tiny_copy(with_context_pad(16));
    let padded = DidSee::load(&dir, &Device::Cpu, &LoadOptions::default()).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let images = Tensor::randn(0f32, 0.5, (2, 3, 10, 12), &Device::Cpu).unwrap();
    let (big, placement) = padded.pad_frames(&images).unwrap();
    let (_, _, h, w) = big.dims4().unwrap();
    assert!(h >= 10 + 32 && w >= 12 + 32, "{h}x{w}");
    assert_eq!(h % padded.size_multiple(), 0);
    assert_eq!(max_abs_diff(&placement.crop(&big).unwrap(), &images), 0.0);
    // The border replicates the edge pixels.
    let corner = big.narrow(2, 0, 1).unwrap().narrow(3, 0, 1).unwrap();
    let first = images.narrow(2, 0, 1).unwrap().narrow(3, 0, 1).unwrap();
    assert_eq!(max_abs_diff(&corner, &first), 0.0);
    // Both models answer with the frame's size; the border changes what the model sees.
    let rgb: Vec<u8> = (0..120 * 3).map(|i| (i * 7 % 256) as u8).collect();
    let depth: Vec<f32> = (0..120).map(|i| 0.4 + i as f32 / 200.0).collect();
    let f = frame(12, 10, &rgb, &depth);
    let (a, _) = plain.predict(&[f], true).unwrap();
    let (b, _) = padded.predict(&[f], true).unwrap();
    assert_eq!(b[0].depth_m.len(), 120);
    assert_eq!(b[0].class_map.as_ref().map(Vec::len), Some(120));
    assert!(a[0]
        .depth_m
        .iter()
        .zip(&b[0].depth_m)
        .any(|(x, y)| (x - y).abs() > 1e-6));
    // Not a multiple of the VAE factor: refused, naming the field and what is allowed.
    let e = load_error(with_context_pad(3));
    assert!(
        e.contains("context_pad_px") && e.contains("multiple"),
        "{e}"
    );
}

/// `unet/config.json` with `edit` applied to its JSON.
fn unet_config_edit(edit: impl Fn(&mut serde_json::Value)) -> impl Fn(&Path) {
    move |d: &Path| {
        let p = d.join("unet/config.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        edit(&mut v);
        std::fs::write(&p, v.to_string()).unwrap();
    }
}

/// The tiny model with `edit`, its depth on one frame (or the load error).
fn tiny_depth(edit: impl Fn(&Path)) -> Result<Vec<f32>, String> {
    let dir = tiny_copy(edit);
    let model = DidSee::load(&dir, &Device::Cpu, &LoadOptions::default());
    let _ = std::fs::remove_dir_all(&dir);
    let model = model.map_err(|e| e.to_string())?;
    let rgb: Vec<u8> = (0..64 * 3).map(|i| (i * 5 % 256) as u8).collect();
    let depth: Vec<f32> = (0..64).map(|i| 0.4 + i as f32 / 100.0).collect();
    let f = frame(8, 8, &rgb, &depth);
    let (out, _) = model.predict(&[f], false).map_err(|e| e.to_string())?;
    Ok(out[0].depth_m.clone())
}

#[test]
fn per_block_list_spellings_diffusers_accepts_load_as_the_same_model() {
    let plain = tiny_depth(|_| {}).unwrap();
    for (field, list) in [
        ("layers_per_block", serde_json::json!([2, 2, 2])),
        ("cross_attention_dim", serde_json::json!([16, 16, 16])),
        (
            "only_cross_attention",
            serde_json::json!([false, false, false]),
        ),
    ] {
        let listed = tiny_depth(unet_config_edit(|v| v[field] = list.clone()));
        assert_eq!(listed.as_ref(), Ok(&plain), "{field}: {list}");
    }
    // Uneven lists are refused naming the field.
    for (field, list) in [
        ("layers_per_block", serde_json::json!([2, 1, 2])),
        ("cross_attention_dim", serde_json::json!([16, 24, 16])),
        (
            "only_cross_attention",
            serde_json::json!([false, true, false]),
        ),
    ] {
        let e = tiny_depth(unet_config_edit(|v| v[field] = list.clone())).unwrap_err();
        assert!(e.contains(field), "{field}: {e}");
    }
}

#[test]
fn mid_block_type_null_means_no_mid_block() {
    let no_mid = unet_config_edit(|v| v["mid_block_type"] = serde_json::Value::Null);
    // Without the mid block's weights the model loads and runs, and differs from the stock
    // one; weights of a mid block the config does not have are left unused (diffusers warns).
    let ignored = tiny_depth(&no_mid).unwrap();
    let without = tiny_depth(|d: &Path| {
        no_mid(d);
        let p = d.join("unet/diffusion_pytorch_model.safetensors");
        let mut t = read_tensors(&p, &Device::Cpu).unwrap();
        t.retain(|name, _| !name.starts_with("mid_block."));
        candle_core::safetensors::save(&t, &p).unwrap();
    })
    .unwrap();
    assert!(without.iter().all(|d| d.is_finite()));
    assert_eq!(without, ignored);
    assert_ne!(without, tiny_depth(|_| {}).unwrap());
}

#[test]
fn multi_step_ddim_runs_and_differs_from_single_step() {
    let dir = fixtures().join("tiny-didsee");
    let one = DidSee::load(&dir, &Device::Cpu, &LoadOptions::default()).unwrap();
    let four = DidSee::load(
        &dir,
        &Device::Cpu,
        &LoadOptions {
            steps: Some(4),
            zero_snr: Some(false),
            ..Default::default()
        },
    )
    .unwrap();
    let rgb = vec![90u8; 12 * 10 * 3];
    let depth: Vec<f32> = (0..120).map(|i| 0.4 + i as f32 / 200.0).collect();
    let f = frame(12, 10, &rgb, &depth);
    let (a, _) = one.predict(&[f], false).unwrap();
    let (b, _) = four.predict(&[f], false).unwrap();
    assert!(b[0].depth_m.iter().all(|d| d.is_finite()));
    assert!(a[0]
        .depth_m
        .iter()
        .zip(&b[0].depth_m)
        .any(|(x, y)| (x - y).abs() > 1e-4));
}

/// A scheduler folder without `clip_sample` is what diffusers' `DDIMScheduler` makes of it:
/// x0 clamped to [-1, 1] (the project's own folders say `clip_sample: false`).
#[test]
fn a_scheduler_without_clip_sample_clamps_x0_as_diffusers_does() {
    let stock = DidSee::load(
        &fixtures().join("tiny-didsee"),
        &Device::Cpu,
        &LoadOptions::default(),
    )
    .unwrap();
    let dir = tiny_copy(|d| {
        let p = d.join("scheduler/scheduler_config.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        v.as_object_mut().unwrap().remove("clip_sample");
        std::fs::write(&p, v.to_string()).unwrap();
    });
    let clipping = DidSee::load(&dir, &Device::Cpu, &LoadOptions::default()).unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let z_rgb = Tensor::randn(0f32, 3.0, (1, 4, 8, 8), &Device::Cpu).unwrap();
    let z_depth = Tensor::randn(0f32, 3.0, (1, 4, 8, 8), &Device::Cpu).unwrap();
    let free = stock.denoise(&z_rgb, &z_depth).unwrap();
    let clamped = clipping.denoise(&z_rgb, &z_depth).unwrap();
    let largest = max_abs_diff(&free, &free.zeros_like().unwrap());
    assert!(
        largest > 1.0,
        "the test needs x0 outside [-1, 1]: {largest}"
    );
    let e = max_abs_diff(&clamped, &free.clamp(-1f32, 1f32).unwrap());
    assert!(e < 1e-6, "{e}");
}

/// diffusers with no overrides (`tools/make_embedded_fixture.py`: the folder read by
/// `from_pretrained`, x0 from `DDIMScheduler.step`) gives the embedded model's depth to within
/// 1e-4 of the depth range: the folder's scheduler config says what this loader does, and the
/// depth image is laid out as the folder's `depth_input` says (the frame has holes).
#[test]
fn diffusers_reads_the_embedded_folder_as_this_loader_does() {
    let r = reference("embedded_pipeline.safetensors");
    let model = DidSee::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/embedded"),
        &Device::Cpu,
        &LoadOptions::default(),
    )
    .unwrap();
    let (h, w) = r["depth_m"].dims2().unwrap();
    let rgb = rgb_u8(&r["rgb"]);
    let depth: Vec<f32> = r["depth_m"].flatten_all().unwrap().to_vec1().unwrap();
    let range: Vec<f32> = r["range_m"].to_vec1().unwrap();
    let measured: Vec<bool> = r["measured"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|&m| m > 0.5)
        .collect();
    assert!(measured.iter().any(|&m| !m), "the frame has holes");
    let input = FrameInput {
        range_m: [range[0], range[1]],
        measured: Some(&measured),
        ..frame(w, h, &rgb, &depth)
    };
    let (out, _) = model.predict(&[input], false).unwrap();
    let pred = Tensor::from_vec(out[0].depth_m.clone(), (h, w), &Device::Cpu).unwrap();
    let e = max_abs_diff(&pred, &r["pred_depth_m"]);
    let span = range[1] - range[0];
    eprintln!(
        "embedded model ({:?} depth input) {w}x{h}: max abs depth difference to diffusers {e:e} m",
        model.config.depth_input
    );
    assert!(e <= 1e-4 * span, "{e} m > 1e-4 x {span} m");
}
