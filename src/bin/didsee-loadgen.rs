//! didsee-loadgen: a client process that drives a didsee daemon and checks every answer.
//!
//! The multi-process tests in `tests/` run it as the "other processes"; it is also a quick
//! soak tool (`didsee-loadgen roundtrip --requests 10000`). Each mode prints one line per
//! event on stdout and exits non-zero on the first wrong answer.

use std::io::Write;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use clap::{Parser, Subcommand};
use didsee_client::proto::{DepthEncoding, RequestFlags, RequestKind, RequestLayout, Status};
use didsee_client::{
    Client, ClientError, ClientOptions, CompletedSubscriber, Frame, FramePublisher,
};

#[derive(Parser)]
#[command(about = "Drives a didsee daemon and checks its answers")]
struct Args {
    #[command(subcommand)]
    mode: Mode,
}

#[derive(Subcommand)]
enum Mode {
    /// Sends distinct frames and checks each answer against its own request.
    Roundtrip {
        #[arg(long)]
        service: String,
        #[arg(long, default_value_t = 0)]
        seed: u32,
        #[arg(long, default_value_t = 50)]
        requests: u32,
        #[arg(long, default_value_t = 64)]
        width: u32,
        #[arg(long, default_value_t = 48)]
        height: u32,
    },
    /// Sends one request, prints "sent", then sleeps without reading the answer.
    SendAndHang {
        #[arg(long)]
        service: String,
        #[arg(long, default_value_t = 1024)]
        width: u32,
        #[arg(long, default_value_t = 1024)]
        height: u32,
    },
    /// Sends malformed requests, checks each error status, then a valid one.
    Malformed {
        #[arg(long)]
        service: String,
        /// Sends the whole set this many times (a flood of rejections).
        #[arg(long, default_value_t = 1)]
        rounds: usize,
    },
    /// Completes a frame every 50 ms for `duration` seconds, printing "ok" or "error: ...".
    Survive {
        #[arg(long)]
        service: String,
        #[arg(long, default_value_t = 20.0)]
        duration: f64,
        #[arg(long, default_value_t = 1000)]
        timeout_ms: u64,
    },
    /// Times round trips (frame written into shared memory, answer read in place) and prints a
    /// markdown row `| rust | p50 | p99 |` in microseconds.
    Latency {
        #[arg(long)]
        service: String,
        #[arg(long, default_value_t = 640)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        #[arg(long, default_value_t = 300)]
        requests: usize,
    },
    /// Publishes frames whose depth encodes their sequence number.
    Camera {
        #[arg(long)]
        topic: String,
        #[arg(long, default_value_t = 640)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        #[arg(long, default_value_t = 200.0)]
        rate_hz: f64,
        #[arg(long, default_value_t = 400)]
        count: u64,
    },
    /// Receives completed frames and checks that none is torn: the pixels that kept the sensor's
    /// depth hold the depth of the frame named by `frame_seq` ("unchecked": frames with none).
    Subscribe {
        #[arg(long)]
        topic: String,
        /// Stop after this many seconds without a new frame.
        #[arg(long, default_value_t = 3.0)]
        idle_s: f64,
    },
}

fn say(line: impl AsRef<str>) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{}", line.as_ref());
    let _ = out.flush();
}

/// Depth in mm of pixel `i` of frame (`seed`, `index`); 0 (a hole) on every 13th pixel.
fn depth_mm(seed: u32, index: u32, i: usize) -> u16 {
    if i % 13 == 5 {
        0
    } else {
        400 + ((seed as usize * 7919 + index as usize * 31 + i) % 1000) as u16
    }
}

fn rgb(w: u32, h: u32, seed: u32) -> Vec<u8> {
    (0..(w * h) as usize * 3)
        .map(|i| ((i / 3) as u32 * 7 + seed * 13 + (i % 3) as u32 * 50) as u8)
        .collect()
}

fn roundtrip(service: &str, seed: u32, requests: u32, w: u32, h: u32) -> Result<()> {
    let mut client = Client::connect(service)?;
    let color = rgb(w, h, seed);
    for index in 0..requests {
        let depth: Vec<u16> = (0..(w * h) as usize)
            .map(|i| depth_mm(seed, index, i))
            .collect();
        let frame = Frame::realsense(w, h, &color, &depth, 0.001);
        let pending = client.send_frame(&frame)?;
        let sent_id = pending.request_id();
        let done = pending.wait()?.to_completed()?;
        ensure!(
            done.request_id == sent_id,
            "request {sent_id} answered with id {}",
            done.request_id
        );
        ensure!(
            (done.width, done.height) == (w, h),
            "size {}x{}",
            done.width,
            done.height
        );
        for (i, (&d, &units)) in done.depth_m.iter().zip(&depth).enumerate() {
            if units != 0 {
                let want = units as f32 * 0.001;
                ensure!(
                    d == want,
                    "seed {seed} request {index}: pixel {i} is {d} m, its request said {want} m"
                );
            } else {
                ensure!((0.4..=1.4).contains(&d), "hole pixel {i} filled with {d}");
            }
        }
    }
    say(format!("ok {requests}"));
    Ok(())
}

fn send_and_hang(service: &str, w: u32, h: u32) -> Result<()> {
    let mut client = Client::connect(service)?;
    let color = rgb(w, h, 1);
    let depth: Vec<u16> = (0..(w * h) as usize).map(|i| depth_mm(1, 0, i)).collect();
    let pending = client.send_frame(&Frame::realsense(w, h, &color, &depth, 0.001))?;
    say("sent");
    std::thread::sleep(Duration::from_secs(60));
    drop(pending);
    Ok(())
}

fn expect_status(
    client: &mut Client,
    print: bool,
    name: &str,
    len: usize,
    want: Status,
    edit: impl FnOnce(&mut didsee_client::proto::RequestHeader),
) -> Result<()> {
    let mut raw = client.loan_raw(len)?;
    {
        let h = raw.header_mut();
        h.width = 8;
        h.height = 8;
        edit(h);
    }
    let answer = raw.send()?.wait()?;
    let h = answer.header();
    let got = Status::from_wire(h.status);
    if print {
        say(format!("case {name}: {got:?} {}", h.error_message()));
    }
    ensure!(
        got == Some(want),
        "case {name}: expected {want:?}, got {got:?}"
    );
    ensure!(
        !h.error_message().is_empty(),
        "case {name}: empty error message"
    );
    Ok(())
}

/// One request of each malformed kind, each answered with its own status (printed when
/// `print`).
fn malformed_set(client: &mut Client, print: bool) -> Result<()> {
    let good = RequestLayout::new(8, 8, DepthEncoding::U16Scaled).total_len;
    expect_status(
        client,
        print,
        "short payload",
        good - 7,
        Status::PayloadSizeMismatch,
        |_| {},
    )?;
    expect_status(
        client,
        print,
        "long payload",
        good + 100,
        Status::PayloadSizeMismatch,
        |_| {},
    )?;
    expect_status(
        client,
        print,
        "zero width",
        good,
        Status::InvalidDimensions,
        |h| h.width = 0,
    )?;
    expect_status(
        client,
        print,
        "huge height",
        good,
        Status::InvalidDimensions,
        |h| h.height = u32::MAX,
    )?;
    expect_status(
        client,
        print,
        "huge both",
        16,
        Status::InvalidDimensions,
        |h| {
            h.width = 1 << 20;
            h.height = 1 << 20;
        },
    )?;
    expect_status(
        client,
        print,
        "unknown colour",
        good,
        Status::InvalidEncoding,
        |h| h.color_encoding = 42,
    )?;
    expect_status(
        client,
        print,
        "unknown depth",
        good,
        Status::InvalidEncoding,
        |h| h.depth_encoding = 0,
    )?;
    expect_status(
        client,
        print,
        "nan fx",
        good,
        Status::InvalidIntrinsics,
        |h| h.set_intrinsics(f32::NAN, 500.0, 4.0, 4.0),
    )?;
    expect_status(
        client,
        print,
        "inf cy",
        good,
        Status::InvalidIntrinsics,
        |h| h.set_intrinsics(500.0, 500.0, 4.0, f32::INFINITY),
    )?;
    expect_status(
        client,
        print,
        "points without intrinsics",
        good,
        Status::InvalidIntrinsics,
        |h| h.flags = RequestFlags::WANT_POINTS,
    )?;
    expect_status(
        client,
        print,
        "nan scale",
        good,
        Status::InvalidDepthScale,
        |h| h.depth_scale_m_per_unit = f32::NAN,
    )?;
    expect_status(
        client,
        print,
        "bad range",
        good,
        Status::InvalidDepthRange,
        |h| {
            h.range_preset = 1;
            h.range_min_m = 3.0;
            h.range_max_m = 1.0;
        },
    )?;
    expect_status(
        client,
        print,
        "unknown flags",
        good,
        Status::InvalidFlags,
        |h| h.flags = 0xff00,
    )?;
    expect_status(
        client,
        print,
        "bad magic",
        good,
        Status::VersionMismatch,
        |h| h.magic = 7,
    )?;
    expect_status(
        client,
        print,
        "unknown kind",
        good,
        Status::UnknownKind,
        |h| h.kind = 77,
    )?;
    expect_status(
        client,
        print,
        "status with payload",
        3,
        Status::PayloadSizeMismatch,
        |h| h.kind = RequestKind::Status as u16,
    )?;
    Ok(())
}

fn survive(service: &str, duration: f64, timeout_ms: u64) -> Result<()> {
    let options = ClientOptions {
        timeout: Duration::from_millis(timeout_ms),
        ..Default::default()
    };
    let (w, h) = (32, 24);
    let color = rgb(w, h, 3);
    let depth: Vec<u16> = (0..(w * h) as usize).map(|i| depth_mm(3, 0, i)).collect();
    let frame = Frame::realsense(w, h, &color, &depth, 0.001);
    let end = Instant::now() + Duration::from_secs_f64(duration);
    let mut client: Option<Client> = None;
    while Instant::now() < end {
        let result = match client.as_mut() {
            Some(c) => c.complete(&frame).map(|_| ()),
            None => Client::connect_with(service, options.clone()).map(|c| {
                client = Some(c);
            }),
        };
        match result {
            Ok(()) => say("ok"),
            Err(e @ (ClientError::DaemonUnavailable { .. } | ClientError::Timeout { .. })) => {
                say(format!("error: {e}"))
            }
            Err(e) => bail!("unexpected error: {e}"),
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    Ok(())
}

fn latency(service: &str, w: u32, h: u32, requests: usize) -> Result<()> {
    let n = (w * h) as usize;
    // The same frame as python/bench_roundtrip.py.
    let color: Vec<u8> = (0..n * 3).map(|i| (i % 251) as u8).collect();
    let depth: Vec<u16> = (0..n)
        .map(|i| {
            if i % 17 == 0 {
                0
            } else {
                500 + (i % 1000) as u16
            }
        })
        .collect();
    let frame = Frame::realsense(w, h, &color, &depth, 0.001);
    let mut client = Client::connect(service)?;
    let mut lat = Vec::with_capacity(requests);
    for i in 0..requests + 20 {
        let t = Instant::now();
        let answer = client.send_frame(&frame)?.wait()?;
        let view = answer.view()?;
        let sum = view
            .depth_m
            .iter()
            .fold(0u32, |a, d| a.wrapping_add(d.to_bits()));
        std::hint::black_box(sum);
        drop(view);
        drop(answer);
        if i >= 20 {
            lat.push(t.elapsed());
        }
    }
    lat.sort();
    let us = |q: f64| lat[((lat.len() - 1) as f64 * q).round() as usize].as_secs_f64() * 1e6;
    say(format!("| rust | {:.0} | {:.0} |", us(0.5), us(0.99)));
    Ok(())
}

fn camera(topic: &str, w: u32, h: u32, rate_hz: f64, count: u64) -> Result<()> {
    let mut publisher = FramePublisher::new(topic)?;
    let color = rgb(w, h, 5);
    let period = Duration::from_secs_f64(1.0 / rate_hz);
    let start = Instant::now();
    for seq in 1..=count {
        // Uniform depth per frame (with holes): a torn frame would mix two values.
        let mm = 300 + (seq % 1000) as u16;
        let depth: Vec<u16> = (0..(w * h) as usize)
            .map(|i| if i % 29 == 3 { 0 } else { mm })
            .collect();
        // The source map tells a subscriber which pixels hold this frame's own sensor depth.
        let mut frame = Frame::realsense(w, h, &color, &depth, 0.001).with_source_map();
        frame.frame_seq = seq;
        publisher.publish(&frame).context("publish")?;
        let next = start + period * seq as u32;
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    say(format!("published {count}"));
    // Stay connected until the daemon has read the last frame.
    std::thread::sleep(Duration::from_millis(500));
    Ok(())
}

fn subscribe(topic: &str, idle_s: f64) -> Result<()> {
    let sub = CompletedSubscriber::new(topic)?;
    say("subscribed");
    let mut seen = Vec::new();
    let (mut torn, mut unchecked) = (0, 0);
    while let Some(frame) = sub.next_newest(Duration::from_secs_f64(idle_s))? {
        let seq = frame.header().frame_seq;
        let view = frame.view()?;
        let want = (300 + (seq % 1000) as u16) as f32 * 0.001;
        // Pixels whose depth is the sensor's must be this frame's (any backend keeps those
        // exactly); without a source map, every pixel (the identity-like `fill`).
        let kept: Vec<f32> = match view.source_map {
            Some(src) => view
                .depth_m
                .iter()
                .zip(src)
                .filter(|(_, &s)| s == 0)
                .map(|(&d, _)| d)
                .collect(),
            None => view.depth_m.to_vec(),
        };
        if kept.is_empty() {
            unchecked += 1;
        } else if kept.iter().any(|&d| (d - want).abs() > 1e-6) {
            torn += 1;
        }
        seen.push(seq);
    }
    let list: Vec<String> = seen.iter().map(u64::to_string).collect();
    say(format!("seen {}", list.join(" ")));
    say(format!("torn {torn}"));
    say(format!("unchecked {unchecked}"));
    Ok(())
}

fn main() -> Result<()> {
    // iceoryx2 warns that no config file exists; the defaults are what the tests want.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    match Args::parse().mode {
        Mode::Roundtrip {
            service,
            seed,
            requests,
            width,
            height,
        } => roundtrip(&service, seed, requests, width, height),
        Mode::SendAndHang {
            service,
            width,
            height,
        } => send_and_hang(&service, width, height),
        Mode::Malformed { service, rounds } => {
            let mut client = Client::connect(&service)?;
            (0..rounds).try_for_each(|round| malformed_set(&mut client, round == 0))?;
            drop(client);
            // After all of that the daemon still completes a valid frame.
            roundtrip(&service, 99, 1, 8, 8)?;
            say("malformed ok");
            Ok(())
        }
        Mode::Survive {
            service,
            duration,
            timeout_ms,
        } => survive(&service, duration, timeout_ms),
        Mode::Camera {
            topic,
            width,
            height,
            rate_hz,
            count,
        } => camera(&topic, width, height, rate_hz, count),
        Mode::Subscribe { topic, idle_s } => subscribe(&topic, idle_s),
        Mode::Latency {
            service,
            width,
            height,
            requests,
        } => latency(&service, width, height, requests),
    }
}
