//! `didsee serve --backend didsee --model DIR` end to end: a real daemon with the tiny
//! diffusers-parity model folder, answered through the client library, checked against the
//! pipeline run in this process.

mod common;

use std::path::PathBuf;

use common::*;
use didsee_client::proto::DepthRange;
use didsee_client::{Client, CompletedSubscriber, Frame, FramePublisher};

fn tiny_model() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny-didsee")
}

fn frame_data(w: usize, h: usize, holes: bool) -> (Vec<u8>, Vec<u16>) {
    let rgb = (0..w * h * 3).map(|i| ((i * 37) % 251) as u8).collect();
    let depth = (0..w * h)
        .map(|i| {
            if holes && (i % 11 == 3) {
                0
            } else {
                500 + ((i * 7) % 700) as u16
            }
        })
        .collect();
    (rgb, depth)
}

#[test]
fn daemon_serves_the_model_and_matches_the_pipeline() {
    let service = unique_service("model-backend");
    let model = tiny_model();
    let model_arg = model.to_string_lossy().to_string();
    let _daemon = start_daemon(&service, &["--backend", "didsee", "--model", &model_arg]);
    let (w, h) = (40u32, 30u32);

    // Hole-free input: the daemon's answer must be the pipeline's, bit for bit up to f32 noise.
    let (rgb, depth_mm) = frame_data(w as usize, h as usize, false);
    let range = DepthRange::new(0.3, 1.5).unwrap();
    let frame = Frame::realsense(w, h, &rgb, &depth_mm, 0.001)
        .with_range_m(range)
        .with_semantic()
        .with_model_only();
    let mut client = Client::connect(&service).unwrap();
    let done = client.complete(&frame).unwrap();
    let depth_m: Vec<f32> = depth_mm.iter().map(|&d| d as f32 * 0.001).collect();
    let local =
        didsee_model::DidSee::load(&model, &candle_core::Device::Cpu, &Default::default()).unwrap();
    let input = didsee_model::FrameInput {
        width: w as usize,
        height: h as usize,
        rgb: &rgb,
        depth_m: &depth_m,
        measured: None,
        range_m: [0.3, 1.5],
    };
    let (want, _) = local.predict(&[input], true).unwrap();
    let err = done
        .depth_m
        .iter()
        .zip(&want[0].depth_m)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(err < 1e-5, "daemon vs in-process pipeline: {err}");
    assert_eq!(done.class_map.as_deref(), want[0].class_map.as_deref());
    assert!(done.depth_m.iter().all(|d| (0.3..=1.5).contains(d)));
    assert!(done.timings.model_us > 0);

    // With holes, intrinsics, points and a preset: a complete, finite answer.
    let (rgb, depth_mm) = frame_data(w as usize, h as usize, true);
    let frame = Frame::realsense(w, h, &rgb, &depth_mm, 0.001)
        .with_intrinsics(50.0, 50.0, 20.0, 15.0)
        .with_points()
        .with_preset(didsee_client::proto::DepthRangePreset::TransCg);
    let done = client.complete(&frame).unwrap();
    assert!(done.depth_m.iter().all(|d| d.is_finite()));
    assert_eq!(
        done.points_m.as_ref().map(Vec::len),
        Some((w * h * 3) as usize)
    );
    assert!(done.class_map.is_none());
    let status = client.status().unwrap();
    assert!(status.backend.starts_with("didsee"), "{}", status.backend);
}

/// The default (fused) answer: every pixel whose sensor depth is valid and whose class is
/// background or diffuse comes back with exactly the sensor's depth (u16 in, f32 out); every
/// hole is the model's, and the source map says which is which.
#[test]
fn fused_output_keeps_the_sensor_depth_where_it_can_be_trusted() {
    let service = unique_service("fused");
    let model_arg = tiny_model().to_string_lossy().to_string();
    let _daemon = start_daemon(&service, &["--backend", "didsee", "--model", &model_arg]);
    check_fused_output_keeps_the_sensor_depth(&service);
}

/// The same through the embedded model, whose class map comes from its class refiner.
#[test]
fn fused_output_of_the_embedded_model_keeps_the_sensor_depth_where_it_can_be_trusted() {
    let service = unique_service("fused-embedded");
    let _daemon = start_default_daemon(&service);
    check_fused_output_keeps_the_sensor_depth(&service);
}

fn check_fused_output_keeps_the_sensor_depth(service: &str) {
    let (w, h) = (40u32, 30u32);
    let (rgb, depth_mm) = frame_data(w as usize, h as usize, true);
    let frame = Frame::realsense(w, h, &rgb, &depth_mm, 0.001)
        .with_semantic()
        .with_source_map();
    let mut client = Client::connect(service).unwrap();
    let done = client.complete(&frame).unwrap();
    let classes = done.class_map.as_deref().unwrap();
    let source = done.source_map.as_deref().unwrap();
    let (mut kept, mut inserted) = (0, 0);
    for i in 0..(w * h) as usize {
        let sensor_m = depth_mm[i] as f32 * 0.001;
        assert!(done.depth_m[i].is_finite(), "pixel {i} has no depth");
        if depth_mm[i] == 0 {
            assert_eq!(source[i], 1, "pixel {i}");
            inserted += 1;
        } else if classes[i] <= 1 {
            assert_eq!(done.depth_m[i], sensor_m, "pixel {i}");
            assert_eq!(source[i], 0, "pixel {i}");
            kept += 1;
        } else {
            // Transparent or specular with a reading: the sensor's, unless the network sees a
            // surface in front of it (FusionSettings::see_through_m) and is sure of the class.
            match source[i] {
                0 => assert_eq!(done.depth_m[i], sensor_m, "pixel {i}"),
                1 => {}
                s => panic!("pixel {i}: source {s}"),
            }
        }
    }
    assert!(kept > 0 && inserted > 0, "kept {kept}, inserted {inserted}");
    // Without the source flag there is no source section.
    let done = client
        .complete(&Frame::realsense(w, h, &rgb, &depth_mm, 0.001))
        .unwrap();
    assert!(done.source_map.is_none());
}

#[test]
fn bad_model_folder_is_refused_with_the_file_named() {
    let dir = std::env::temp_dir().join(format!("didsee-empty-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = std::process::Command::new(didsee_bin())
        .args(["serve", "--backend", "didsee", "--model"])
        .arg(&dir)
        .args(["--service", &unique_service("bad-model")])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("unet/config.json") && err.contains("cannot read"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// With no `--backend` and no `--model`, the daemon runs the model built into the binary: it
/// says so in `status`, and it completes a 320x240 frame inside the depth range.
#[test]
fn default_daemon_serves_the_embedded_model() {
    let service = unique_service("embedded");
    let _daemon = start_default_daemon(&service);
    let (w, h) = (320u32, 240u32);
    let (rgb, depth_mm) = frame_data(w as usize, h as usize, true);
    let frame = Frame::realsense(w, h, &rgb, &depth_mm, 0.001).with_semantic();
    let mut client = Client::connect(&service).unwrap();
    let done = client.complete(&frame).unwrap();
    assert_eq!(done.depth_m.len(), (w * h) as usize);
    assert!(done.depth_m.iter().all(|d| (0.3..=1.5).contains(d)));
    let classes = done.class_map.as_deref().unwrap();
    assert!(classes.iter().all(|&c| c < 4));
    let status = client.status().unwrap();
    assert!(status.backend.contains("embedded"), "{}", status.backend);
}

/// A real 640x480 OpenNI2 frame (an office bookshelf at 1.7-2.5 m, no glass; see
/// tests/fixtures/openni-bookshelf/README.md) through `didsee complete` with default settings
/// against the default daemon: the sensor's depth survives, every hole is filled, and nothing is
/// clipped into the model's 0.3-1.5 m training range.
#[test]
fn real_openni_frame_keeps_the_sensor_depth_and_fills_every_hole() {
    use didsee_lab::io::read::{depth_file, depth_u16, DepthFile};
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/openni-bookshelf");
    let service = unique_service("openni");
    let _daemon = start_default_daemon(&service);
    let out = std::env::temp_dir().join(format!("didsee-openni-{}", std::process::id()));
    let status = std::process::Command::new(didsee_bin())
        .args(["complete", "--rgb"])
        .arg(fixture.join("rgb.png"))
        .arg("--depth")
        .arg(fixture.join("depth_mm.png"))
        .args([
            "--intrinsics",
            "572.883,542.740,314.649,240.160",
            "--semantic",
        ])
        .args(["--service", &service, "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let (_, _, raw_mm) = depth_u16(&fixture.join("depth_mm.png")).unwrap();
    let (w, h, done) = depth_file(&out.join("depth.npy")).unwrap();
    assert_eq!((w, h), (640, 480));
    let DepthFile::F32Metres(done) = done else {
        panic!("depth.npy holds float32 metres")
    };
    let (mut valid, mut changed) = (0usize, 0usize);
    for (&mm, &d) in raw_mm.iter().zip(&done) {
        assert!(d.is_finite() && d > 0.0, "a hole was left unfilled");
        if mm > 0 {
            valid += 1;
            if (d - f32::from(mm) * 0.001).abs() > 0.01 {
                changed += 1;
            }
        }
    }
    let changed_pct = 100.0 * changed as f64 / valid as f64;
    assert!(
        changed_pct <= 2.0,
        "{changed_pct:.2} % of the valid sensor pixels moved by > 1 cm"
    );
    assert!(
        done.iter().any(|&d| d > 2.0),
        "depth was clipped into the training range"
    );
    // --semantic writes the class map: one class id per pixel.
    let (cw, ch, classes) = didsee_lab::io::read::labels(&out.join("class.png")).unwrap();
    assert_eq!((cw, ch), (640, 480));
    assert!(classes.iter().all(|&c| c < 4));
    let summary = std::fs::read_to_string(out.join("summary.json")).unwrap();
    assert!(
        summary.contains("\"points\": 307200"),
        "every pixel has a point: {summary}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// SIGTERM while the embedded model works on a large frame: the running call is interrupted
/// between model blocks and the daemon exits cleanly, instead of finishing the frame first.
#[test]
fn sigterm_during_a_long_request_stops_the_daemon_promptly() {
    let service = unique_service("sigterm-busy");
    let mut daemon = start_default_daemon(&service);
    let mut send = std::process::Command::new(loadgen_bin());
    send.args(["send-and-hang", "--service", &service])
        .args(["--width", "1280", "--height", "720"]);
    let client = Proc::spawn(send);
    client.expect_line("sent", std::time::Duration::from_secs(30));
    // Well inside the request (a 1280x720 frame takes the embedded model many seconds).
    std::thread::sleep(std::time::Duration::from_millis(1500));
    let t = std::time::Instant::now();
    daemon.signal(nix::sys::signal::Signal::SIGTERM);
    let status = daemon
        .wait_exit(std::time::Duration::from_secs(30))
        .expect("the daemon exited");
    let took = t.elapsed();
    eprintln!("daemon exited {took:?} after SIGTERM during a 1280x720 request");
    assert!(status.success(), "{status}");
    // Generous against a loaded CI machine; the request alone runs far longer.
    assert!(took < std::time::Duration::from_secs(5), "{took:?}");
}

/// A frame whose estimated memory exceeds `--max-memory` is refused at once with a message
/// naming the estimate and the budget, and the daemon keeps serving frames that fit. (The
/// tiny model at 1920x1080: about 0.84 GiB, most of it its full-resolution activations.)
#[test]
fn a_frame_over_the_memory_budget_is_refused_at_once() {
    let service = unique_service("budget");
    let model = tiny_model();
    let model = model.to_str().unwrap();
    let _daemon = start_daemon(
        &service,
        &[
            "--backend",
            "didsee",
            "--model",
            model,
            "--max-memory",
            "0.5",
        ],
    );
    let mut client = Client::connect(&service).unwrap();
    let (rgb, depth_mm) = frame_data(1920, 1080, false);
    let t = std::time::Instant::now();
    let err = client
        .complete(&Frame::realsense(1920, 1080, &rgb, &depth_mm, 0.001))
        .unwrap_err()
        .to_string();
    eprintln!("refused in {:?}: {err}", t.elapsed());
    assert!(
        err.contains("OverMemoryBudget")
            && err.contains("GiB")
            && err.contains("0.50 GiB")
            && err.contains("--max-memory"),
        "{err}"
    );
    let (rgb, depth_mm) = frame_data(64, 48, false);
    let done = client
        .complete(&Frame::realsense(64, 48, &rgb, &depth_mm, 0.001))
        .unwrap();
    assert_eq!(done.depth_m.len(), 64 * 48);
}

/// A streamed frame goes through the same budget: refused at once, published with its status,
/// and counted as rejected, not completed.
#[test]
fn a_streamed_frame_over_the_memory_budget_is_refused_at_once() {
    let service = unique_service("budget-stream");
    let topic = format!("{service}/camera");
    let model = tiny_model();
    let model = model.to_str().unwrap();
    let _daemon = start_daemon(
        &service,
        &[
            "--backend",
            "didsee",
            "--model",
            model,
            "--max-memory",
            "0.5",
            "--stream",
            &topic,
        ],
    );
    let subscriber = CompletedSubscriber::new(&topic).unwrap();
    let mut publisher = FramePublisher::new(&topic).unwrap();
    let (rgb, depth_mm) = frame_data(1920, 1080, false);
    let t = std::time::Instant::now();
    publisher
        .publish(&Frame::realsense(1920, 1080, &rgb, &depth_mm, 0.001))
        .unwrap();
    let answer = subscriber
        .next_newest(std::time::Duration::from_secs(30))
        .unwrap()
        .expect("an answer to the streamed frame");
    eprintln!("streamed frame refused in {:?}", t.elapsed());
    let err = match answer.view() {
        Ok(_) => panic!("the streamed frame was not refused"),
        Err(e) => e.to_string(),
    };
    assert!(
        err.contains("OverMemoryBudget") && err.contains("--max-memory"),
        "{err}"
    );
    let (_, text) = status(&service);
    assert!(
        text.contains("0 frames completed, 0 dropped (newest frame won), 1 rejected"),
        "{text}"
    );
}

/// Streaming through the model backend: each completed frame's sensor-kept pixels are its own
/// frame's depth (the subscriber's torn check works for a backend that is not the identity).
#[test]
fn streamed_frames_through_the_model_are_not_torn() {
    let service = unique_service("model-stream");
    let topic = format!("{service}/camera");
    let model = tiny_model();
    let model = model.to_str().unwrap();
    let _daemon = start_daemon(
        &service,
        &["--backend", "didsee", "--model", model, "--stream", &topic],
    );
    let mut sub = Proc::spawn(loadgen(&["subscribe", "--topic", &topic, "--idle-s", "3"]));
    sub.expect_line("subscribed", std::time::Duration::from_secs(10));
    run_ok(loadgen(&[
        "camera",
        "--topic",
        &topic,
        "--width",
        "64",
        "--height",
        "48",
        "--rate-hz",
        "20",
        "--count",
        "20",
    ]));
    let _ = sub.wait_exit(std::time::Duration::from_secs(30));
    let rest = sub.rest();
    let seen = rest
        .iter()
        .find_map(|l| l.strip_prefix("seen "))
        .map_or(0, |l| l.split(' ').count());
    assert!(seen >= 2, "{rest:?}");
    assert!(rest.iter().any(|l| l == "torn 0"), "{rest:?}");
    assert!(rest.iter().any(|l| l == "unchecked 0"), "{rest:?}");
}
