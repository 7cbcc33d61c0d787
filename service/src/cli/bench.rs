//! `didsee bench transport`: round trips through the daemon with the no-op backend, beside the
//! same copies inside one process (the floor) and over a Unix-domain socket (what a user would
//! otherwise write).

use std::io::{BufRead, BufReader, Read, Write};
use std::mem::MaybeUninit;
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use didsee_client::{Client, ClientOptions, Frame};
use didsee_proto::{Limits, RequestHeader, ResponseHeader, ResponseView};
use didsee_service::backend::NoopBackend;
use didsee_service::daemon::respond::{handle, Scratch};

use super::DaemonChild;

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// No-op round trip: iceoryx2 daemon vs in-process copies vs Unix socket.
    Transport(TransportArgs),
    /// The DidSee model's time per stage (encode, UNet, decode) and per request.
    Model(super::bench_model::ModelArgs),
    /// Round trips through a daemon running a real backend (default: the embedded model).
    Daemon(DaemonArgs),
}

#[derive(Args, Debug)]
pub struct DaemonArgs {
    /// Backend the daemon runs.
    #[arg(long, default_value = "didsee")]
    backend: String,
    /// Model folder for --backend didsee (default: the embedded model).
    #[arg(long)]
    model: Option<std::path::PathBuf>,
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Measured requests (after 3 warm-up ones).
    #[arg(long, default_value_t = 30)]
    requests: usize,
    /// Also ask for the class map (decodes the semantic half too).
    #[arg(long)]
    semantic: bool,
}

#[derive(Args, Debug)]
pub struct TransportArgs {
    /// Concurrent clients (repeatable); default 1 and 4.
    #[arg(long)]
    clients: Vec<usize>,
    /// Frame width (pair with --height, repeatable); default 640x480 and 1280x720.
    #[arg(long)]
    width: Vec<u32>,
    #[arg(long)]
    height: Vec<u32>,
    /// Measured round trips per client (after 20 warm-up ones).
    #[arg(long, default_value_t = 300)]
    requests: usize,
    /// The daemon's and the clients' poll window before they sleep, microseconds (`serve
    /// --spin-us`, `ClientOptions::spin`).
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(0..=100_000))]
    spin_us: u64,
}

pub fn run(cmd: BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Transport(a) => transport(a),
        BenchCommand::Model(a) => super::bench_model::run(a),
        BenchCommand::Daemon(a) => daemon_bench(a),
    }
}

/// One client, sequential requests, through a daemon with a real backend: what a grasping
/// loop sees per frame.
fn daemon_bench(a: DaemonArgs) -> Result<()> {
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

struct Row {
    case: &'static str,
    clients: usize,
    size: String,
    p50_us: f64,
    p99_us: f64,
    per_s: f64,
    /// Daemon-side time (preprocess + model + postprocess) p50, for the iceoryx2 rows.
    daemon_p50_us: Option<f64>,
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i].as_secs_f64() * 1e6
}

fn row(
    case: &'static str,
    clients: usize,
    w: u32,
    h: u32,
    mut lat: Vec<Duration>,
    wall: Duration,
) -> Row {
    lat.sort();
    Row {
        case,
        clients,
        size: format!("{w}x{h}"),
        p50_us: percentile(&lat, 0.5),
        p99_us: percentile(&lat, 0.99),
        per_s: lat.len() as f64 / wall.as_secs_f64(),
        daemon_p50_us: None,
    }
}

/// A synthetic frame: RGB gradient, u16 depth with a few holes.
fn frame_data(w: u32, h: u32) -> (Vec<u8>, Vec<u16>) {
    let n = (w * h) as usize;
    let rgb = (0..n * 3).map(|i| (i % 251) as u8).collect();
    let depth = (0..n)
        .map(|i| {
            if i % 17 == 0 {
                0
            } else {
                500 + (i % 1000) as u16
            }
        })
        .collect();
    (rgb, depth)
}

fn start_daemon(service: &str, max_clients: usize, spin_us: u64) -> Result<DaemonChild> {
    let args = ["--backend", "noop", "--spin-us", &spin_us.to_string()].map(String::from);
    start_daemon_with(service, max_clients, &args)
}

fn start_daemon_with(service: &str, max_clients: usize, extra: &[String]) -> Result<DaemonChild> {
    let exe = std::env::current_exe()?;
    let mut child = Command::new(exe)
        .args(["serve", "--service", service])
        .args(extra)
        .args(["--max-clients", &max_clients.to_string()])
        .stdout(Stdio::piped())
        .env("DIDSEE_LOG", "warn")
        .spawn()
        .context("starting the daemon")?;
    let stdout = child.stdout.take().context("daemon stdout")?;
    let daemon = DaemonChild(child);
    for line in BufReader::new(stdout).lines() {
        if line?.contains("ready") {
            return Ok(daemon);
        }
    }
    bail!("the benchmark daemon exited before it was ready")
}

fn iceoryx_round_trips(
    service: &str,
    clients: usize,
    (w, h): (u32, u32),
    n: usize,
    spin: Duration,
) -> Result<Row> {
    let t = Instant::now();
    let handles: Vec<_> = (0..clients)
        .map(|_| {
            let service = service.to_string();
            std::thread::spawn(move || -> Result<(Vec<Duration>, Vec<Duration>)> {
                let (rgb, depth) = frame_data(w, h);
                let frame = Frame::realsense(w, h, &rgb, &depth, 0.001);
                let options = ClientOptions {
                    spin,
                    ..Default::default()
                };
                let mut client = Client::connect_with(&service, options)?;
                let mut lat = Vec::with_capacity(n);
                let mut work = Vec::with_capacity(n);
                for i in 0..n + 20 {
                    let t = Instant::now();
                    let answer = client.send_frame(&frame)?.wait()?;
                    std::hint::black_box(checksum(&answer.view()?.depth_m));
                    let t_us = answer.header().timings;
                    drop(answer);
                    if i >= 20 {
                        lat.push(t.elapsed());
                        work.push(Duration::from_micros(
                            (t_us.preprocess_us + t_us.model_us + t_us.postprocess_us) as u64,
                        ));
                    }
                }
                Ok((lat, work))
            })
        })
        .collect();
    let mut lat = Vec::new();
    let mut work = Vec::new();
    for hnd in handles {
        let (l, wk) = hnd
            .join()
            .map_err(|_| anyhow::anyhow!("client thread panicked"))??;
        lat.extend(l);
        work.extend(wk);
    }
    work.sort();
    let mut r = row("iceoryx2 daemon", clients, w, h, lat, t.elapsed());
    r.daemon_p50_us = Some(percentile(&work, 0.5));
    Ok(r)
}

/// # Safety
/// Every byte of `buf` must be initialised.
unsafe fn assume_init(buf: &[MaybeUninit<u8>]) -> &[u8] {
    // SAFETY: MaybeUninit<u8> has u8's layout; the caller vouches for initialisation.
    unsafe { &*(buf as *const [MaybeUninit<u8>] as *const [u8]) }
}

/// Reads every value of the answer, as a caller would.
fn checksum(depth_m: &[f32]) -> u32 {
    // Integer adds of the bit patterns: a full read at memory speed, no float latency chain.
    bytemuck::cast_slice::<f32, u32>(depth_m)
        .iter()
        .fold(0u32, |a, &b| a.wrapping_add(b))
}

/// The request's bytes written, processed by the same code the daemon runs, the answer written
/// and read: everything but the transport.
fn in_process_floor(w: u32, h: u32, n: usize) -> Row {
    let (rgb, depth) = frame_data(w, h);
    let frame = Frame::realsense(w, h, &rgb, &depth, 0.001);
    let layout = frame.layout();
    let mut request = vec![MaybeUninit::<u8>::uninit(); layout.total_len];
    let mut scratch = Scratch::default();
    let mut backend = NoopBackend;
    let mut response: Vec<MaybeUninit<u8>> = Vec::new();
    let mut lat = Vec::with_capacity(n);
    let t0 = Instant::now();
    for i in 0..n + 20 {
        let t = Instant::now();
        frame.write_payload(&mut request);
        // SAFETY: the buffer was fully written just above.
        let req: &[u8] = unsafe { assume_init(request.as_slice()) };
        let header = frame.header();
        let mut outcome = handle(
            &header,
            req,
            &Limits::default(),
            &mut backend,
            &mut scratch,
            Duration::ZERO,
            Vec::new,
        );
        response.resize(outcome.payload_len(), MaybeUninit::uninit());
        outcome.write(&scratch, &mut response);
        outcome.finish_timings();
        // SAFETY: the buffer was fully written just above.
        let resp: &[u8] = unsafe { assume_init(response.as_slice()) };
        let sum = ResponseView::new(&outcome.header, resp).map(|v| checksum(&v.depth_m));
        std::hint::black_box(sum.ok());
        if i >= 20 {
            lat.push(t.elapsed());
        }
    }
    row("in-process floor", 1, w, h, lat, t0.elapsed())
}

fn uds_server(listener: UnixListener) {
    for stream in listener.incoming() {
        let Ok(mut s) = stream else { return };
        std::thread::spawn(move || {
            let mut scratch = Scratch::default();
            let mut backend = NoopBackend;
            let mut payload = Vec::new();
            let mut hdr = [0u8; size_of::<RequestHeader>()];
            let mut len = [0u8; 8];
            let mut out = Vec::new();
            while s.read_exact(&mut hdr).is_ok() && s.read_exact(&mut len).is_ok() {
                let header: RequestHeader = bytemuck::pod_read_unaligned(&hdr);
                payload.resize(u64::from_le_bytes(len) as usize, 0);
                if s.read_exact(&mut payload).is_err() {
                    return;
                }
                let mut outcome = handle(
                    &header,
                    &payload,
                    &Limits::default(),
                    &mut backend,
                    &mut scratch,
                    Duration::ZERO,
                    Vec::new,
                );
                out.resize(outcome.payload_len(), MaybeUninit::<u8>::uninit());
                outcome.write(&scratch, &mut out);
                outcome.finish_timings();
                // SAFETY: the buffer was fully written just above.
                let out: &[u8] = unsafe { assume_init(out.as_slice()) };
                let ok = s.write_all(bytemuck::bytes_of(&outcome.header)).is_ok()
                    && s.write_all(&(out.len() as u64).to_le_bytes()).is_ok()
                    && s.write_all(out).is_ok();
                if !ok {
                    return;
                }
            }
        });
    }
}

fn uds_round_trips(
    path: &std::path::Path,
    clients: usize,
    w: u32,
    h: u32,
    n: usize,
) -> Result<Row> {
    let t = Instant::now();
    let handles: Vec<_> = (0..clients)
        .map(|_| {
            let path = path.to_path_buf();
            std::thread::spawn(move || -> Result<Vec<Duration>> {
                let (rgb, depth) = frame_data(w, h);
                let frame = Frame::realsense(w, h, &rgb, &depth, 0.001);
                let mut s = UnixStream::connect(&path)?;
                let mut req = vec![MaybeUninit::<u8>::uninit(); frame.layout().total_len];
                let mut rhdr = [0u8; size_of::<ResponseHeader>()];
                let mut len = [0u8; 8];
                let mut resp = Vec::new();
                let mut lat = Vec::with_capacity(n);
                for i in 0..n + 20 {
                    let t = Instant::now();
                    frame.write_payload(&mut req);
                    // SAFETY: the buffer was fully written just above.
                    let bytes: &[u8] = unsafe { assume_init(req.as_slice()) };
                    s.write_all(bytemuck::bytes_of(&frame.header()))?;
                    s.write_all(&(bytes.len() as u64).to_le_bytes())?;
                    s.write_all(bytes)?;
                    s.read_exact(&mut rhdr)?;
                    s.read_exact(&mut len)?;
                    resp.resize(u64::from_le_bytes(len) as usize, 0);
                    s.read_exact(&mut resp)?;
                    let h: ResponseHeader = bytemuck::pod_read_unaligned(&rhdr);
                    let sum = ResponseView::new(&h, &resp).map(|v| checksum(&v.depth_m));
                    std::hint::black_box(sum.ok());
                    if i >= 20 {
                        lat.push(t.elapsed());
                    }
                }
                Ok(lat)
            })
        })
        .collect();
    let mut lat = Vec::new();
    for hnd in handles {
        lat.extend(
            hnd.join()
                .map_err(|_| anyhow::anyhow!("client thread panicked"))??,
        );
    }
    Ok(row("unix socket", clients, w, h, lat, t.elapsed()))
}

fn transport(a: TransportArgs) -> Result<()> {
    let clients = if a.clients.is_empty() {
        vec![1, 4]
    } else {
        a.clients.clone()
    };
    if a.width.len() != a.height.len() {
        bail!("--width and --height must be given the same number of times");
    }
    let sizes: Vec<(u32, u32)> = if a.width.is_empty() {
        vec![(640, 480), (1280, 720)]
    } else {
        a.width
            .iter()
            .copied()
            .zip(a.height.iter().copied())
            .collect()
    };
    let max_clients = clients.iter().copied().max().unwrap_or(1);
    let service = format!("didsee/bench-{}", std::process::id());
    let _daemon = start_daemon(&service, max_clients, a.spin_us)?;
    let dir = std::env::temp_dir().join(format!("didsee-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let sock = dir.join("uds.sock");
    let _ = std::fs::remove_file(&sock);
    let listener = UnixListener::bind(&sock).context("binding the Unix socket")?;
    std::thread::spawn(move || uds_server(listener));

    let mut rows = Vec::new();
    for &(w, h) in &sizes {
        let n = a.requests;
        let floor = std::thread::spawn(move || {
            in_process_floor(w, h, n);
            in_process_floor(w, h, n)
        });
        rows.push(
            floor
                .join()
                .map_err(|_| anyhow::anyhow!("floor thread panicked"))?,
        );
        for &c in &clients {
            let spin = Duration::from_micros(a.spin_us);
            rows.push(iceoryx_round_trips(&service, c, (w, h), a.requests, spin)?);
            rows.push(uds_round_trips(&sock, c, w, h, a.requests)?);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    println!("| transport | clients | frame | p50 (us) | p99 (us) | aggregate req/s | daemon work p50 (us) |");
    println!("|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {} | {:.0} | {:.0} | {:.0} | {} |",
            r.case,
            r.clients,
            r.size,
            r.p50_us,
            r.p99_us,
            r.per_s,
            r.daemon_p50_us.map_or("-".into(), |d| format!("{d:.0}"))
        );
    }
    Ok(())
}
