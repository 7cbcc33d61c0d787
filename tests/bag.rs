//! `didsee bag` on ROS 2 MCAP recordings: the example recording (RealSense layout) through
//! the fill backend in process and through a daemon on the embedded model, read back with
//! the mcap crate; and bad recordings.

mod common;

use std::borrow::Cow;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::*;
use didsee_lab::ros2::example::{self, COLOUR_TOPIC, DEPTH_INFO_TOPIC, DEPTH_TOPIC};
use didsee_lab::ros2::msgs::{self, Image, PointCloud2};

const W: u32 = 160;
const H: u32 = 120;
const COMPLETED: &str = "/camera/aligned_depth_to_color/completed";
const POINTS: &str = "/camera/aligned_depth_to_color/completed/points";
const CLASSES: &str = "/camera/aligned_depth_to_color/completed/classes";

struct Msg {
    topic: String,
    schema: String,
    log_time: u64,
    data: Vec<u8>,
}

fn read_all(path: &Path) -> Vec<Msg> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            Msg {
                topic: m.channel.topic.clone(),
                schema: m
                    .channel
                    .schema
                    .as_ref()
                    .map_or(String::new(), |s| s.name.clone()),
                log_time: m.log_time,
                data: m.data.into_owned(),
            }
        })
        .collect()
}

fn bag(args: &[&str]) -> Output {
    Command::new(didsee_bin())
        .arg("bag")
        .args(args)
        .env("DIDSEE_LOG", "warn")
        .output()
        .unwrap()
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

fn example_bag(dir: &Path, frames: usize) -> PathBuf {
    let p = dir.join("in.mcap");
    example::write(&p, frames, W, H, 2).unwrap();
    p
}

/// Rewrites `input` into `out`, each message through `f` (None drops it).
fn rewrite(input: &Path, out: &Path, f: impl Fn(&str, Vec<u8>) -> Option<Vec<u8>>) {
    let bytes = std::fs::read(input).unwrap();
    let mut w =
        mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(out).unwrap())).unwrap();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        if let Some(data) = f(&m.channel.topic, m.data.to_vec()) {
            w.write(&mcap::Message {
                data: Cow::Owned(data),
                ..m
            })
            .unwrap();
        }
    }
    w.finish().unwrap();
}

/// The input's depth frames in metres (NaN = no depth), in order.
fn input_depth(messages: &[Msg]) -> Vec<(Image<'static>, Vec<f32>)> {
    messages
        .iter()
        .filter(|m| m.topic == DEPTH_TOPIC)
        .map(|m| {
            let img: Image = msgs::decode(&m.data).unwrap();
            assert_eq!(img.encoding, "16UC1");
            let m: Vec<f32> = img
                .data
                .chunks_exact(2)
                .map(|b| match u16::from_le_bytes([b[0], b[1]]) {
                    0 => f32::NAN,
                    mm => f32::from(mm) * 1e-3,
                })
                .collect();
            (
                Image {
                    data: Cow::Owned(img.data.to_vec()),
                    ..img
                },
                m,
            )
        })
        .collect()
}

fn f32s(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// Checks the output against the input; returns the completed depth frames.
fn check_output(input: &[Msg], output: &[Msg], frames: usize) -> Vec<(Image<'static>, Vec<f32>)> {
    // Every input message, unchanged and in order.
    let copied: Vec<&Msg> = output
        .iter()
        .filter(|m| ![COMPLETED, POINTS, CLASSES].contains(&m.topic.as_str()))
        .collect();
    assert_eq!(copied.len(), input.len());
    for (a, b) in input.iter().zip(copied) {
        assert_eq!(
            (&a.topic, &a.schema, a.log_time),
            (&b.topic, &b.schema, b.log_time)
        );
        assert!(a.data == b.data, "{} changed", a.topic);
    }
    let depth_in = input_depth(input);
    let completed: Vec<(Image<'static>, Vec<f32>)> = output
        .iter()
        .filter(|m| m.topic == COMPLETED)
        .map(|m| {
            assert_eq!(m.schema, msgs::IMAGE);
            let img: Image = msgs::decode(&m.data).unwrap();
            let d = f32s(&img.data);
            (
                Image {
                    data: Cow::Owned(img.data.to_vec()),
                    ..img
                },
                d,
            )
        })
        .collect();
    assert_eq!(completed.len(), frames);
    for ((din, _), (dout, _)) in depth_in.iter().zip(&completed) {
        assert_eq!(dout.encoding, "32FC1");
        assert_eq!((dout.width, dout.height, dout.step), (W, H, W * 4));
        assert_eq!(dout.is_bigendian, 0);
        assert_eq!(
            dout.header, din.header,
            "same stamp and frame_id as the depth"
        );
    }
    let clouds: Vec<PointCloud2> = output
        .iter()
        .filter(|m| m.topic == POINTS)
        .map(|m| msgs::decode(&m.data).unwrap())
        .collect();
    assert_eq!(clouds.len(), frames);
    for (c, (dout, d)) in clouds.iter().zip(&completed) {
        assert_eq!(c.header, dout.header);
        assert_eq!((c.width, c.height, c.point_step), (W, H, 16));
        let names: Vec<&str> = c.fields.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["x", "y", "z", "rgb"]);
        let p = f32s(&c.data);
        for (i, &z) in d.iter().enumerate() {
            let pz = p[4 * i + 2];
            assert!(
                pz == z || (pz.is_nan() && z.is_nan()),
                "cloud z is the depth"
            );
        }
    }
    completed
}

#[test]
fn fill_in_process_keeps_the_sensor_and_fills_every_hole() {
    let dir = tempfile::tempdir().unwrap();
    let input = example_bag(dir.path(), 3);
    let out = dir.path().join("out.mcap");
    std::fs::write(&out, b"an earlier run's output").unwrap();
    let o = bag(&[
        input.to_str().unwrap(),
        "--backend",
        "fill",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    assert!(t.contains("paired 3, completed 3"), "{t}");
    assert!(t.contains("p50"), "{t}");
    assert!(!dir.path().join("out.mcap.partial").exists());
    let (input, output) = (read_all(&input), read_all(&out));
    let completed = check_output(&input, &output, 3);
    for ((_, din), (_, dout)) in input_depth(&input).iter().zip(&completed) {
        let holes = din.iter().filter(|z| z.is_nan()).count();
        assert!(holes > 0, "the example has sensor holes");
        for (a, b) in din.iter().zip(dout) {
            assert!(b.is_finite(), "every hole is filled");
            if a.is_finite() {
                assert_eq!(
                    a, b,
                    "16UC1 millimetres in, the same depth in 32FC1 metres out"
                );
            }
        }
    }
}

#[test]
fn the_embedded_model_through_a_daemon_with_class_images() {
    let service = unique_service("bag-model");
    let _daemon = start_default_daemon(&service);
    let dir = tempfile::tempdir().unwrap();
    let input = example_bag(dir.path(), 2);
    let out = dir.path().join("out.mcap");
    let o = bag(&[
        input.to_str().unwrap(),
        "--service",
        &service,
        "--semantic",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let (input, output) = (read_all(&input), read_all(&out));
    let completed = check_output(&input, &output, 2);
    let classes: Vec<Image> = output
        .iter()
        .filter(|m| m.topic == CLASSES)
        .map(|m| msgs::decode(&m.data).unwrap())
        .collect();
    assert_eq!(classes.len(), 2);
    for ((c, (_, din)), (dimg, dout)) in classes.iter().zip(input_depth(&input)).zip(&completed) {
        assert_eq!((c.encoding.as_str(), c.width, c.height), ("mono8", W, H));
        assert_eq!(c.header, dimg.header);
        assert!(c.data.iter().all(|&k| k < 4));
        // Fusion: the sensor's depth, exactly, wherever it is valid on an opaque surface.
        for ((a, b), &k) in din.iter().zip(dout).zip(c.data.iter()) {
            assert!(b.is_finite());
            if a.is_finite() && k <= 1 {
                assert_eq!(a, b);
            }
        }
    }
}

#[test]
fn list_shows_the_topics_and_the_pairing() {
    let dir = tempfile::tempdir().unwrap();
    let input = example_bag(dir.path(), 2);
    let o = bag(&[input.to_str().unwrap(), "--list"]);
    assert!(o.status.success(), "{}", text(&o));
    let t = text(&o);
    for needle in [
        "8 messages",
        COLOUR_TOPIC,
        "rgb8",
        "16UC1",
        "160x120",
        &format!("pairs colour {COLOUR_TOPIC} with depth {DEPTH_TOPIC}; intrinsics from {DEPTH_INFO_TOPIC}"),
    ] {
        assert!(t.contains(needle), "{needle:?} not in\n{t}");
    }
}

fn with_encoding(data: Vec<u8>, encoding: &str) -> Vec<u8> {
    let img: Image = msgs::decode(&data).unwrap();
    msgs::encode(
        &Image {
            encoding: encoding.into(),
            ..img
        },
        data.len(),
    )
    .unwrap()
}

#[test]
fn bad_recordings_say_what_is_wrong_and_keep_what_was_done() {
    let dir = tempfile::tempdir().unwrap();
    let good = example_bag(dir.path(), 6);
    let out = dir.path().join("out.mcap");
    let run = |input: &Path, extra: &[&str]| {
        let mut args = vec![input.to_str().unwrap(), "--backend", "fill"];
        args.extend_from_slice(extra);
        args.extend_from_slice(&["--out", out.to_str().unwrap()]);
        bag(&args)
    };

    // The input itself as the output.
    let o = bag(&[
        good.to_str().unwrap(),
        "--backend",
        "fill",
        "--out",
        good.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(text(&o).contains("is the input recording"), "{}", text(&o));
    assert!(read_all(&good).len() == 24, "the input is untouched");

    // No depth topic.
    let no_depth = dir.path().join("no-depth.mcap");
    rewrite(&good, &no_depth, |t, d| (t != DEPTH_TOPIC).then_some(d));
    let o = run(&no_depth, &[]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(
        t.contains("no depth topic")
            && t.contains("16UC1")
            && t.contains("32FC1")
            && t.contains("(rgb8)"),
        "{t}"
    );
    assert!(!out.exists(), "nothing to write, nothing written");

    // Depth in an encoding didsee does not read.
    let mono16 = dir.path().join("mono16.mcap");
    rewrite(&good, &mono16, |t, d| {
        Some(if t == DEPTH_TOPIC {
            with_encoding(d, "mono16")
        } else {
            d
        })
    });
    let t = text(&run(&mono16, &[]));
    assert!(t.contains(&format!("{DEPTH_TOPIC} (mono16)")), "{t}");
    let t = text(&run(&mono16, &["--depth-topic", DEPTH_TOPIC]));
    assert!(
        t.contains("--depth-topic") && t.contains("mono16") && t.contains("16UC1"),
        "{t}"
    );

    // Depth stamped 1 s off colour: nothing pairs.
    let shifted = dir.path().join("shifted.mcap");
    rewrite(&good, &shifted, |t, d| {
        if t != DEPTH_TOPIC {
            return Some(d);
        }
        let img: Image = msgs::decode(&d).unwrap();
        let mut header = img.header.clone();
        header.stamp.sec += 1;
        Some(msgs::encode(&Image { header, ..img }, d.len()).unwrap())
    });
    let o = run(&shifted, &[]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(
        t.contains("no colour / depth pair") && t.contains("--pair-tolerance-ms"),
        "{t}"
    );
    assert!(t.contains("dropped 6 colour and 6 depth"), "{t}");

    // Truncated part-way: an error, and an output holding the frames before the damage.
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let o = run(&cut, &[]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains("stopped early") && t.contains("cut.mcap"), "{t}");
    let output = read_all(&out);
    let done = output.iter().filter(|m| m.topic == COMPLETED).count();
    assert!((1..6).contains(&done), "{done} frames kept\n{t}");
    assert!(t.contains(&format!("holds the {done} frames")), "{t}");

    // A refused run leaves the earlier output alone.
    assert!(!run(&no_depth, &[]).status.success());
    let kept = read_all(&out);
    assert_eq!(kept.len(), output.len(), "the earlier output is kept");
}

#[test]
fn a_daemon_that_is_not_there_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let input = example_bag(dir.path(), 1);
    let out = dir.path().join("out.mcap");
    let service = unique_service("bag-nobody");
    let o = bag(&[
        input.to_str().unwrap(),
        "--service",
        &service,
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let t = text(&o);
    assert!(t.contains(&service) && t.contains("didsee serve"), "{t}");
}
