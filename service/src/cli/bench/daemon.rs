//! `didsee bench daemon`: what a grasping loop sees per frame.

use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use didsee_client::{Client, Frame};

use super::{checksum, frame_data, percentile, start_daemon_with, DaemonArgs};

/// One client, sequential requests, through a daemon with a real backend: what a grasping
/// loop sees per frame.
pub(super) fn run(a: DaemonArgs) -> Result<()> {
    if a.width == 0 || a.height == 0 || a.width > 4096 || a.height > 4096 || a.requests == 0 {
        bail!("--width/--height must be in 1..=4096 and --requests at least 1");
    }
    let service = format!("didsee/bench-daemon-{}", std::process::id());
    let mut extra = vec!["--backend".to_string(), a.backend.clone()];
    if let Some(m) = &a.model {
        extra.push("--model".into());
        extra.push(m.display().to_string());
    }
    let _daemon = start_daemon_with(&service, 1, &extra)?;
    let (rgb, depth) = frame_data(a.width, a.height);
    let mut frame = Frame::realsense(a.width, a.height, &rgb, &depth, 0.001);
    if a.semantic {
        frame = frame.with_semantic();
    }
    let mut client = Client::connect(&service)?;
    let backend = client.status()?.backend;
    let (mut lat, mut model, mut pre, mut post) = (vec![], vec![], vec![], vec![]);
    for i in 0..a.requests + 3 {
        let t = Instant::now();
        let answer = client.send_frame(&frame)?.wait()?;
        std::hint::black_box(checksum(&answer.view()?.depth_m));
        let tm = answer.header().timings;
        drop(answer);
        if i >= 3 {
            lat.push(t.elapsed());
            model.push(Duration::from_micros(u64::from(tm.model_us)));
            pre.push(Duration::from_micros(u64::from(tm.preprocess_us)));
            post.push(Duration::from_micros(u64::from(tm.postprocess_us)));
        }
    }
    for v in [&mut lat, &mut model, &mut pre, &mut post] {
        v.sort();
    }
    let ms = |v: &[Duration], p: f64| percentile(v, p) / 1e3;
    println!(
        "daemon backend: {backend}; {}x{} frames{}, 1 client, {} requests, {} CPU threads",
        a.width,
        a.height,
        if a.semantic { " with class map" } else { "" },
        a.requests,
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!("| stage | p50 (ms) | p99 (ms) |");
    println!("|---|---|---|");
    for (name, v) in [
        ("round trip (client)", &lat),
        ("daemon preprocess", &pre),
        ("daemon model", &model),
        ("daemon postprocess", &post),
    ] {
        println!("| {name} | {:.1} | {:.1} |", ms(v, 0.5), ms(v, 0.99));
    }
    Ok(())
}
